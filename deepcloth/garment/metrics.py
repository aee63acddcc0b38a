"""Measured properties of the representation: how far a reconstructed garment lies from the original.

Two families. The vertex-based measures (``roundtrip_error``, ``seam_tears``, ``open_seam_edges``)
are the first ones the bench reported; they are kept beside the surface-sampled ones
(``surface_error``, ``spurious_boundary_edges``, ``longest_edge_mm``, ``bridging_triangles``), which
weigh every part of both surfaces by its area and count every boundary edge the original lacks, so a
long triangle bridging a fold or a tear off a seam cannot hide between vertices that lie right."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from deepcloth.errors import InputError
from deepcloth.geometry import boundary_edges, closest_points, edge_lengths, edges, face_areas, surface_samples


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


# --------------------------------------------------------------------------------------------
# Surface-sampled measures (the honest ones: every part of both surfaces counts by its area)
# --------------------------------------------------------------------------------------------

DEFAULT_SAMPLES = 100_000
"""Area-uniform samples per surface in :func:`surface_error` (p99 to ~0.1 mm on a garment)."""


def _arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)


@dataclass
class SampledDistances:
    """Area-uniform samples of two surfaces ``a`` and ``b`` and the distance of each to the other."""

    a_points: np.ndarray
    """(n, 3) samples of ``a``."""
    a_to_b: np.ndarray
    """(n,) their distance (m) to the surface of ``b``."""
    b_points: np.ndarray
    """(n, 3) samples of ``b``."""
    b_to_a: np.ndarray
    """(n,) their distance (m) to the surface of ``a``."""
    a_vertex_to_b: np.ndarray
    """(Va,) distance (m) of every vertex of ``a`` to ``b`` (only the maxima use them)."""
    b_vertex_to_a: np.ndarray
    """(Vb,) distance (m) of every vertex of ``b`` to ``a``."""


def sampled_surface_distances(
    a_v: np.ndarray, a_f: np.ndarray, b_v: np.ndarray, b_f: np.ndarray, n: int = DEFAULT_SAMPLES, seed: int = 0
) -> SampledDistances:
    """``n`` area-uniform samples on each of the surfaces ``a`` and ``b`` (seeded, so repeatable) and
    their point-to-surface distances to the other one, plus those of the vertices. Raises
    :class:`InputError` for a surface without area."""
    av, af = np.asarray(a_v, dtype=np.float64), np.asarray(a_f, dtype=np.int64).reshape(-1, 3)
    bv, bf = np.asarray(b_v, dtype=np.float64), np.asarray(b_f, dtype=np.int64).reshape(-1, 3)
    for name, v, f in (("first", av, af), ("second", bv, bf)):
        if len(f) == 0 or not face_areas(v, f).sum() > 0:
            raise InputError(f"The {name} surface has no area to sample.")
    used_a, used_b = np.unique(af), np.unique(bf)
    pa = surface_samples(av, af, int(n), seed)
    pb = surface_samples(bv, bf, int(n), seed + 1)
    return SampledDistances(
        a_points=pa,
        a_to_b=closest_points(bv, bf, pa).distance,
        b_points=pb,
        b_to_a=closest_points(av, af, pb).distance,
        a_vertex_to_b=closest_points(bv, bf, av[used_a]).distance,
        b_vertex_to_a=closest_points(av, af, bv[used_b]).distance,
    )


def surface_error(
    a_v: np.ndarray,
    a_f: np.ndarray,
    b_v: np.ndarray,
    b_f: np.ndarray,
    n: int = DEFAULT_SAMPLES,
    seed: int = 0,
    off_mm: float = 5.0,
) -> dict[str, float]:
    """Surface-to-surface distances in mm between an original ``a`` and a reconstruction ``b``, from
    ``n`` area-uniform samples on each: ``to_rec_*`` (samples of ``a`` to ``b``: what the
    reconstruction lost), ``to_orig_*`` (samples of ``b`` to ``a``: what it invented), each
    ``mean``/``p99``/``max``, and ``surface_*`` of both directions pooled (equal sample counts, so
    each direction weighs half). Maxima also take every vertex of both meshes. ``area_off_5mm``
    (the key follows ``off_mm``): share of area farther than ``off_mm`` from the other surface,
    ``to_orig_`` for the reconstruction's area, ``to_rec_`` for the original's, plain for both
    pooled (their mean)."""
    return distance_summary(sampled_surface_distances(a_v, a_f, b_v, b_f, n, seed), off_mm)


def distance_summary(s: SampledDistances, off_mm: float = 5.0) -> dict[str, float]:
    """The numbers of :func:`surface_error` from already sampled distances (``a`` the original)."""
    lost, inv = 1000.0 * s.a_to_b, 1000.0 * s.b_to_a
    both = np.concatenate([lost, inv])
    tag = f"area_off_{off_mm:g}mm"
    out: dict[str, float] = {}
    for prefix, d, vmax in (
        ("surface", both, 1000.0 * max(s.a_vertex_to_b.max(), s.b_vertex_to_a.max())),
        ("to_rec", lost, 1000.0 * s.a_vertex_to_b.max()),
        ("to_orig", inv, 1000.0 * s.b_vertex_to_a.max()),
    ):
        out[f"{prefix}_mean"] = float(d.mean())
        out[f"{prefix}_p99"] = float(np.percentile(d, 99))
        out[f"{prefix}_max"] = float(max(d.max(), vmax))
    out[f"to_rec_{tag}"] = float((lost > off_mm).mean())
    out[f"to_orig_{tag}"] = float((inv > off_mm).mean())
    out[tag] = float((both > off_mm).mean())
    return out


def boundary_distance(original, points: np.ndarray) -> np.ndarray:
    """(N,) distance (m) of ``points`` to the nearest boundary edge of the mesh ``original`` (inf when
    it has none)."""
    return _point_segment_distance(np.asarray(points, dtype=np.float64).reshape(-1, 3), boundary_segments(original))


def spurious_edges(original, reconstructed, tolerance) -> np.ndarray:
    """Boundary edges (B, 2, 3) of ``reconstructed`` that do not lie along a boundary of ``original``:
    one of their two ends or their midpoint is farther than ``tolerance`` from every boundary edge
    of the original. ``tolerance`` (m) is one number (e.g. two median texel spacings) or one per
    vertex of ``reconstructed`` (e.g. two local texel sizes; an edge takes the larger of its ends').
    Each is a tear, whatever its cause (an unstitched seam, a missed texel, a notch where a hem
    crosses a seam)."""
    rv, rf = _arrays(reconstructed)
    if len(rf) == 0:
        return np.zeros((0, 2, 3))
    be = boundary_edges(rf)
    seg = rv[be]
    if len(seg) == 0:
        return seg.reshape(0, 2, 3)
    tol = np.asarray(tolerance, dtype=np.float64)
    if tol.ndim:
        if tol.shape != (len(rv),):
            raise InputError(f"tolerance must be one number or one per vertex ({len(rv)}), got shape {tol.shape}.")
        tol = tol[be].max(1)
    probe = np.stack([seg[:, 0], seg.mean(1), seg[:, 1]], axis=1)
    d = boundary_distance(original, probe.reshape(-1, 3)).reshape(-1, 3).max(1)
    return seg[d > tol]


def spurious_boundary_edges(original, reconstructed, tolerance) -> int:
    """Number of :func:`spurious_edges` (goal 0)."""
    return int(len(spurious_edges(original, reconstructed, tolerance)))


def longest_edge_mm(mesh) -> float:
    """Length (mm) of the longest edge of a mesh (0 for a mesh without edges)."""
    v, f = _arrays(mesh)
    e = edges(f)
    return float(1000.0 * edge_lengths(v, e).max()) if len(e) else 0.0


def texel_spacing_at(layout, body_vertices: np.ndarray, resolution: int, uv: np.ndarray) -> np.ndarray:
    """(N,) local size (m) of a texel on the body at UV points ``uv`` (N, 2): for the valid texel
    nearest each point, the largest distance between its body point and those of its four
    neighbours on the same island. The body atlas packs its islands at different scales (at R = 128
    a texel spans 5 to 22 mm of Anny's T-pose), so edge lengths are judged against this rather than
    the median :func:`deepcloth.garment.layout.texel_spacing`. The cylinder's texels all have the
    same size."""
    from deepcloth.garment.layout import CylinderLayout, texel_spacing, uv_to_pixel

    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if isinstance(layout, CylinderLayout):
        return np.full(len(uv), texel_spacing(layout, body_vertices, resolution))
    r = int(resolution)
    bv = np.asarray(body_vertices, dtype=np.float64)
    key = (type(layout).__name__, getattr(layout, "normal_smoothing", None), r, hashlib.sha1(bv.tobytes()).digest())
    if key not in _SPACING_CACHE:
        _SPACING_CACHE[key] = _texel_size_field(layout, bv, r)
        while len(_SPACING_CACHE) > 4:
            _SPACING_CACHE.popitem(last=False)
    _SPACING_CACHE.move_to_end(key)
    size, tree = _SPACING_CACHE[key]
    _, k = tree.query(uv_to_pixel(uv, r))
    return size[k]


_SPACING_CACHE: OrderedDict = OrderedDict()
"""(layout kind, normal smoothing, R, body) → the texel sizes of the valid texels and a KD-tree over
their pixels: the same body and resolution are asked again for every garment decoded on them."""


def _texel_size_field(layout, body_vertices: np.ndarray, r: int):
    """(sizes (K,) of the valid texels with a same-island neighbour, a cKDTree over their pixels)."""
    ras = layout.rasterize(r)
    pos = np.zeros((r, r, 3))
    pos[ras.valid], _ = layout.surface(body_vertices, ras.face[ras.valid], ras.bary[ras.valid])
    field = _neighbour_spacing(pos, ras.valid, ras.island)
    if field is None:
        raise InputError("The layout covers no two neighbouring texels at this resolution.")
    return field


def _neighbour_spacing(points: np.ndarray, have: np.ndarray, island: np.ndarray):
    """Over a texel grid of ``points`` (R, R, 3) present where ``have``: for each present texel with
    a present 4-neighbour on its ``island``, the largest distance to such a neighbour. Returns
    (sizes (K,), cKDTree over those texels' pixels) or None when no texel has such a neighbour."""
    from scipy.spatial import cKDTree

    r = points.shape[0]
    size = np.zeros((r, r))
    for di, dj in ((0, 1), (1, 0)):
        lo, hi = (slice(0, r - di), slice(0, r - dj)), (slice(di, r), slice(dj, r))
        ok = have[lo] & have[hi] & (island[lo] == island[hi])
        d = np.where(ok, np.linalg.norm(np.nan_to_num(points[hi] - points[lo]), axis=-1), 0.0)
        size[lo] = np.maximum(size[lo], d)
        size[hi] = np.maximum(size[hi], d)
    ii, jj = np.nonzero(have & (size > 0))
    if len(ii) == 0:
        return None
    return size[ii, jj], cKDTree(np.stack([ii, jj], 1))


def sample_spacing_at(points: np.ndarray, island: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) spacing (m) of a map's own samples at UV points ``uv`` (N, 2): ``points`` (R, R, 3) are
    the decoded garment points of the masked texels (NaN elsewhere), ``island`` (R, R) the layout's
    island of each texel; for the masked texel nearest each point, the largest distance from its
    point to those of its four neighbours on the same island. Where loose cloth stands off a thin
    limb (a trouser hem round the ankle) neighbouring samples lie several body texels apart on the
    garment; a triangle between them is coarse sampling, not a bridge: :func:`bridging_faces`
    judges edges against the larger of this and the body's texel size."""
    from deepcloth.garment.layout import uv_to_pixel

    p = np.asarray(points, dtype=np.float64)
    field = _neighbour_spacing(p, np.isfinite(p).all(-1), np.asarray(island))
    if field is None:
        raise InputError("The map has no two neighbouring samples to measure a spacing on.")
    size, tree = field
    _, k = tree.query(uv_to_pixel(np.asarray(uv, dtype=np.float64).reshape(-1, 2), p.shape[0]))
    return size[k]


def bridging_faces(reconstructed, texel_spacing, k: float = 2.0) -> np.ndarray:
    """(F,) bool: triangles of ``reconstructed`` with an edge longer than ``k`` texel sizes.
    ``texel_spacing`` (m) is one number (e.g. ``deepcloth.garment.layout.texel_spacing``) or one per
    vertex (:func:`texel_spacing_at` of the vertices' UVs; a triangle is judged by the largest of
    its corners'). A triangle of the texel grid has sides of one texel and a diagonal of about 1.4;
    a longer one bridges texels the mask does not hold (a fold, the crotch, two sides of a seam
    left apart, a hem cut across)."""
    v, f = _arrays(reconstructed)
    h = np.asarray(texel_spacing, dtype=np.float64)
    if h.ndim == 0:
        h = np.full(len(v), float(h))
    if h.shape != (len(v),):
        raise InputError(f"texel_spacing must be one number or one per vertex ({len(v)}), got shape {h.shape}.")
    if not (h > 0).all():
        raise InputError("The texel spacing must be > 0.")
    if len(f) == 0:
        return np.zeros(0, dtype=bool)
    longest = np.max([edge_lengths(v, f[:, [i, (i + 1) % 3]]) for i in range(3)], axis=0)
    return longest > k * h[f].max(1)


def bridging_triangles(reconstructed, texel_spacing: float, k: float = 2.0) -> int:
    """Number of :func:`bridging_faces` (goal 0 at ``k`` about 2)."""
    return int(bridging_faces(reconstructed, texel_spacing, k).sum())


def triangle_max_distance(
    original, reconstructed, faces: np.ndarray | None = None, n: int = 32, seed: int = 0
) -> np.ndarray:
    """(K,) largest distance (m) to the surface of ``original`` over each selected triangle of
    ``reconstructed`` (``faces``: indices or a bool mask, default all): its corners, its edge
    midpoints and ``n`` random points inside it (the same barycentrics for every triangle). Tells a
    long triangle that lies on the garment (a steep or loose part, sampled coarsely) from one that
    bridges off it."""
    ov, of = _arrays(original)
    rv, rf = _arrays(reconstructed)
    sel = rf if faces is None else rf[np.asarray(faces)]
    if len(sel) == 0:
        return np.zeros(0)
    w = np.random.default_rng(seed).dirichlet(np.ones(3), int(n))
    w = np.vstack([np.eye(3), [[0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]], w])
    pts = np.einsum("kc,fcd->fkd", w, rv[sel])
    return closest_points(ov, of, pts.reshape(-1, 3)).distance.reshape(len(sel), -1).max(1)
