"""Measured properties of the representation: round-trip distances and seam tears."""

from __future__ import annotations

import numpy as np

from deepcloth.geometry import boundary_edges, closest_points


def surface_distances(a, b) -> np.ndarray:
    """Distance (m) of every vertex of mesh ``a`` to the surface of mesh ``b`` (trimesh meshes)."""
    return closest_points(np.asarray(b.vertices), np.asarray(b.faces), np.asarray(a.vertices)).distance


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
    e = boundary_edges(mesh.faces)
    return np.asarray(mesh.vertices)[e].reshape(-1, 2, 3)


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
    e = boundary_edges(f)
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


def open_seam_edges(reconstructed, seam_vertex: np.ndarray, spacing: float, tolerance: float = 0.5) -> int:
    """Stitching failures proper: boundary edges with both ends on a body seam that run alongside
    the other side of the same seam, left unjoined (a seam vertex of another part of the boundary
    lies within ``tolerance`` texels of ``spacing`` m of the edge). A garment boundary that merely
    runs along a seam (a hem on the leg/foot island border) has no such partner and is not counted."""
    from scipy.spatial import cKDTree

    f = np.asarray(reconstructed.faces, dtype=np.int64)
    if len(f) == 0:
        return 0
    sv = np.asarray(seam_vertex, dtype=bool)
    e = boundary_edges(f)
    se = e[sv[e[:, 0]] & sv[e[:, 1]]]
    if len(se) == 0:
        return 0
    v = np.asarray(reconstructed.vertices)
    nb: dict[int, set] = {}
    for a, b in e:
        nb.setdefault(int(a), set()).add(int(b))
        nb.setdefault(int(b), set()).add(int(a))
    cand = np.unique(se)
    tree = cKDTree(v[cand])
    tol = tolerance * spacing
    count = 0
    for a, b in se:
        p, q = v[a], v[b]
        near = cand[tree.query_ball_point(0.5 * (p + q), 0.5 * np.linalg.norm(q - p) + tol)]
        skip = {int(a), int(b)} | nb[int(a)] | nb[int(b)]
        near = np.array([x for x in near if int(x) not in skip], dtype=np.int64)
        if len(near) == 0:
            continue
        ab = q - p
        t = np.clip((v[near] - p) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0)
        if (np.linalg.norm(v[near] - (p + t[:, None] * ab), axis=1) < tol).any():
            count += 1
    return count
