"""Measured properties of the representation: round-trip distances and seam tears."""
from __future__ import annotations

import numpy as np

from deepcloth.garment.mesh_from_map import _boundary_edges


def surface_distances(a, b) -> np.ndarray:
    """Distance (m) of every vertex of mesh ``a`` to the surface of mesh ``b`` (trimesh meshes)."""
    import trimesh

    return np.abs(trimesh.proximity.closest_point(b, np.asarray(a.vertices))[1])


def roundtrip_error(original, reconstructed) -> dict[str, float]:
    """Point-to-surface distances in mm both ways: original vertices -> reconstruction (``to_rec``:
    what the map lost) and reconstruction vertices -> original (``to_orig``: what it invented).
    ``mean`` and ``p99`` are those of the worse direction (so neither vertex count dominates)."""
    d1 = surface_distances(original, reconstructed) * 1000.0
    d2 = surface_distances(reconstructed, original) * 1000.0
    return {
        "mean": float(max(d1.mean(), d2.mean())),
        "p99": float(max(np.percentile(d1, 99), np.percentile(d2, 99))),
        "to_rec_mean": float(d1.mean()),
        "to_rec_p99": float(np.percentile(d1, 99)),
        "to_orig_mean": float(d2.mean()),
        "to_orig_p99": float(np.percentile(d2, 99)),
    }


def boundary_segments(mesh) -> np.ndarray:
    """(B, 2, 3) boundary edges of a mesh as segments."""
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 2, 3))
    e = _boundary_edges(f)
    return np.asarray(mesh.vertices)[e]


def _point_segment_distance(p: np.ndarray, seg: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(seg) == 0:
        return np.full(len(p), np.inf)
    mids = seg.mean(1)
    k = min(16, len(seg))
    _, nn = cKDTree(mids).query(p, k=k)
    nn = nn.reshape(len(p), k)
    a, b = seg[nn, 0], seg[nn, 1]
    ab = b - a
    t = np.clip(np.sum((p[:, None] - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-18), 0, 1)
    return np.linalg.norm(a + t[..., None] * ab - p[:, None], axis=-1).min(1)


def tear_edges(original, reconstructed, tolerance: float, seam_vertex: np.ndarray | None = None) -> np.ndarray:
    """Boundary edges (B, 2, 3) of the reconstruction beyond the garment's own boundary: their
    midpoint is farther than ``tolerance`` (m; ~2 texels) from every boundary edge of the original.
    With ``seam_vertex`` (the reconstruction's per-vertex 'on a body seam' flags) only edges with
    both ends on a seam count: the tears of seam stitching, as opposed to places where the mask
    border itself strays from the garment's hem (a representation limit measured by the round trip)."""
    f = np.asarray(reconstructed.faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 2, 3))
    e = _boundary_edges(f)
    if seam_vertex is not None:
        sv = np.asarray(seam_vertex, dtype=bool)
        e = e[sv[e[:, 0]] & sv[e[:, 1]]]
    rb = np.asarray(reconstructed.vertices)[e]
    if len(rb) == 0:
        return rb
    d = _point_segment_distance(rb.mean(1), boundary_segments(original))
    return rb[d > tolerance]


def seam_tears(original, reconstructed, tolerance: float, seam_vertex: np.ndarray | None = None) -> int:
    """Number of :func:`tear_edges` (goal 0)."""
    return int(len(tear_edges(original, reconstructed, tolerance, seam_vertex)))


def open_seam_edges(reconstructed, seam_vertex: np.ndarray, spacing: float, reach: float = 6.0) -> int:
    """Stitching failures proper: boundary edges with both ends on a body seam that lie farther than
    ``reach`` texels (``spacing`` m each) from every mask-border vertex of the reconstruction, i.e.
    a seam left open inside the garment rather than a notch where a hem crosses a seam."""
    from scipy.spatial import cKDTree

    f = np.asarray(reconstructed.faces, dtype=np.int64)
    if len(f) == 0:
        return 0
    sv = np.asarray(seam_vertex, dtype=bool)
    e = _boundary_edges(f)
    bv = np.unique(e)
    border = bv[~sv[bv]]
    se = e[sv[e[:, 0]] & sv[e[:, 1]]]
    if len(se) == 0:
        return 0
    v = np.asarray(reconstructed.vertices)
    if len(border) == 0:
        return int(len(se))
    d, _ = cKDTree(v[border]).query(v[se].mean(1))
    return int(np.sum(d > reach * spacing))
