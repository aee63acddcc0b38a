"""Topology and per-vertex quantities of triangle meshes (numpy / scipy only).

Faces are ``(F, 3)`` integer arrays; vertices ``(V, 3)`` or a batch ``(T, V, 3)`` where a function
says so. Every helper here is the one the rest of deepcloth uses."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components


def _faces(faces) -> np.ndarray:
    return np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def _half_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) directed edges in face order: all first edges (0,1), then (1,2), then (2,0)."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def edges(faces, *, counts: bool = False):
    """(E, 2) unique undirected edges, ``i < j``, sorted; degenerate (i == i) edges are dropped.
    With ``counts`` also (E,) how many triangles use each edge (1 on a boundary, 2 inside a
    manifold, more at a non-manifold edge)."""
    f = _faces(faces)
    e = np.sort(_half_edges(f), axis=1)
    e = e[e[:, 0] != e[:, 1]]
    if len(e) == 0:
        out = np.zeros((0, 2), dtype=np.int64)
        return (out, np.zeros(0, dtype=np.int64)) if counts else out
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    return (uniq, cnt) if counts else uniq


def edge_lengths(vertices: np.ndarray, edge_index: np.ndarray) -> np.ndarray:
    """(E,) or (T, E) lengths of ``edge_index`` (E, 2) on (V, 3) or (T, V, 3) vertices."""
    v = np.asarray(vertices, dtype=np.float64)
    e = np.asarray(edge_index, dtype=np.int64)
    return np.linalg.norm(v[..., e[:, 0], :] - v[..., e[:, 1], :], axis=-1)


def edge_manifold_faces(faces) -> np.ndarray:
    """(F,) bool: the faces that remain when every edge used by more than two triangles keeps only
    the first two (in face order) — an edge-manifold subset, e.g. before closing a surface into a
    solid."""
    f = _faces(faces)
    keep = np.ones(len(f), dtype=bool)
    if len(f) == 0:
        return keep
    e = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)  # half-edge k is in face k // 3
    _, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    ranks = np.empty(len(inv), dtype=np.int64)
    sorted_ids = inv[order]
    starts = np.r_[0, np.nonzero(np.diff(sorted_ids))[0] + 1]
    run_start = np.repeat(starts, np.diff(np.r_[starts, len(inv)]))
    ranks[order] = np.arange(len(inv)) - run_start
    keep[np.unique(np.nonzero(ranks >= 2)[0] // 3)] = False
    return keep


def boundary_edges(faces) -> np.ndarray:
    """(B, 2) edges used by exactly one triangle, directed as in that triangle (so a loop can be
    followed, and the garment side is on the left)."""
    f = _faces(faces)
    if len(f) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    e = _half_edges(f)
    _, inv, cnt = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True, return_counts=True)
    return e[cnt[inv.reshape(-1)] == 1]


def boundary_vertices(faces, n: int | None = None) -> np.ndarray:
    """(V,) bool: vertices on a boundary edge (``n`` vertices; default ``faces.max() + 1``)."""
    f = _faces(faces)
    nv = int(f.max()) + 1 if n is None else int(n)
    out = np.zeros(nv, dtype=bool)
    out[boundary_edges(f).ravel()] = True
    return out


def boundary_loops(faces) -> list[np.ndarray]:
    """Boundary loops as ordered vertex arrays, following the boundary edges' direction. Vertices
    where two loops touch (more than one outgoing boundary edge) end a walk; such loops and open
    chains are returned only when they close (manifold boundaries always do)."""
    be = boundary_edges(faces)
    nxt: dict[int, int] = {}
    bad = set()
    for a, b in be.tolist():
        if a in nxt:
            bad.add(a)
        nxt[a] = b
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen or start in bad:
            continue
        loop, v = [], start
        while v not in seen and v in nxt and v not in bad:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if v == start and len(loop) >= 3:
            loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def vertex_adjacency(faces, n: int, *, edge_index: np.ndarray | None = None) -> sp.csr_matrix:
    """(n, n) symmetric 0/1 adjacency of the mesh's vertices (from ``faces`` or ``edge_index``)."""
    e = edges(faces) if edge_index is None else np.asarray(edge_index, dtype=np.int64)
    if len(e) == 0:
        return sp.csr_matrix((n, n))
    e = np.concatenate([e, e[:, ::-1]])
    adj = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    adj.data[:] = 1.0
    return adj


def components(
    n: int, faces=None, *, edge_index: np.ndarray | None = None, mask: np.ndarray | None = None
) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` vertices joined by the mesh's edges (or ``edge_index``),
    optionally only through edges whose both ends are in ``mask``: (count, (n,) labels).
    Isolated vertices are components of their own."""
    e = edges(faces) if edge_index is None else np.asarray(edge_index, dtype=np.int64).reshape(-1, 2)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        e = e[m[e[:, 0]] & m[e[:, 1]]]
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    count, lab = connected_components(g, directed=False)
    return int(count), lab


def remove_unused(vertices: np.ndarray, faces) -> tuple[np.ndarray, np.ndarray]:
    """Drop the vertices no face uses; faces re-indexed."""
    f = _faces(faces)
    used = np.unique(f)
    remap = -np.ones(len(vertices), np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(vertices)[used], remap[f]


def largest_component(vertices: np.ndarray, faces) -> tuple[np.ndarray, np.ndarray]:
    """The connected component (vertices joined by edges) with the most faces, unused vertices
    dropped."""
    f = _faces(faces)
    if len(f) == 0:
        return np.asarray(vertices)[:0], f
    _, lab = components(len(vertices), f)
    face_lab = lab[f[:, 0]]
    best = np.bincount(face_lab).argmax()
    return remove_unused(vertices, f[face_lab == best])


def one_ring_matrix(faces, n: int, *, include_self: bool = False) -> sp.csr_matrix:
    """(n, n) row-stochastic sparse matrix that averages a per-vertex quantity over each vertex's
    one-ring (and the vertex itself with ``include_self``); rows of isolated vertices are 0 (or the
    identity with ``include_self``)."""
    adj = vertex_adjacency(faces, n)
    if include_self:
        adj = (adj + sp.identity(n, format="csr")).tocsr()
        adj.data[:] = 1.0
    deg = np.asarray(adj.sum(1)).ravel()
    return (sp.diags(1.0 / np.maximum(deg, 1)) @ adj).tocsr()


def one_ring_average(
    values: np.ndarray,
    faces=None,
    iterations: int = 1,
    *,
    matrix: sp.spmatrix | None = None,
    lam: float = 1.0,
    keep: np.ndarray | None = None,
    include_self: bool = False,
) -> np.ndarray:
    """``iterations`` rounds of x ← x + lam·(one-ring mean − x) on per-vertex ``values`` (V,) or
    (V, C) (lam = 1: plain one-ring averaging, i.e. umbrella Laplacian smoothing; with
    ``include_self`` the mean counts the vertex too). ``matrix`` reuses a :func:`one_ring_matrix`.
    Vertices without neighbours, and those where ``keep`` is True, keep their value."""
    x = np.array(values, dtype=np.float64)
    n = x.shape[0]
    w = one_ring_matrix(faces, n, include_self=include_self) if matrix is None else sp.csr_matrix(matrix)
    fixed = np.diff(w.indptr) == 0
    if keep is not None:
        fixed = fixed | np.asarray(keep, dtype=bool)
    if lam == 1.0 and not fixed.any():
        for _ in range(int(iterations)):
            x = w @ x
        return x
    move = ~fixed
    for _ in range(int(iterations)):
        nb = w @ x
        x[move] = x[move] + lam * (nb[move] - x[move])
    return x


def taubin_smooth(faces, positions: np.ndarray, iterations: int = 0, lam: float = 0.5, mu: float = -0.53) -> np.ndarray:
    """Taubin smoothing (a shrink-free λ|μ pair of one-ring steps per iteration) of (…, N, 3)
    positions on a fixed triangulation."""
    f = _faces(faces)
    if iterations <= 0 or len(f) == 0:
        return positions
    n = positions.shape[-2]
    w = one_ring_matrix(f, n)
    p = np.array(positions, dtype=np.float64)
    flat = p.reshape(-1, n, 3)
    for i in range(flat.shape[0]):
        x = flat[i]
        for _ in range(int(iterations)):
            x = x + lam * (w @ x - x)
            x = x + mu * (w @ x - x)
        flat[i] = x
    return flat.reshape(p.shape)


def face_normals(vertices: np.ndarray, faces, *, unit: bool = True) -> np.ndarray:
    """(…, F, 3) triangle normals of (V, 3) or (T, V, 3) vertices (unit, or area-scaled ×2)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = _faces(faces)
    a, b, c = v[..., f[:, 0], :], v[..., f[:, 1], :], v[..., f[:, 2], :]
    e1, e2 = b - a, c - a
    # the cross product by components (np.cross costs three times as much on large batches)
    fn = np.stack(
        [
            e1[..., 1] * e2[..., 2] - e1[..., 2] * e2[..., 1],
            e1[..., 2] * e2[..., 0] - e1[..., 0] * e2[..., 2],
            e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0],
        ],
        axis=-1,
    )
    if unit:
        fn = fn / np.maximum(np.linalg.norm(fn, axis=-1, keepdims=True), 1e-12)
    return fn


def vertex_normals(
    vertices: np.ndarray, faces, *, default: tuple[float, float, float] | None = None, at=None
) -> np.ndarray:
    """Area-weighted unit vertex normals; (V, 3) or (T, V, 3) vertices (a batch is one sparse
    product, no loop over frames). A vertex whose triangles have no area has no usable normal: it
    gets ~0, or ``default`` when given (e.g. +Z for scans). With ``at`` (an integer array of
    vertex indices, any shape) only those vertices' normals are computed, from their own
    triangles (the same values as the whole mesh's, at a fraction of the cost when few are asked
    for), and returned as (…, *at.shape, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = _faces(faces)
    n_v = v.shape[-2]
    rows = f
    if at is not None:
        at = np.asarray(at, dtype=np.int64)
        want, inv = np.unique(at, return_inverse=True)
        pos = np.full(n_v, -1, dtype=np.int64)
        pos[want] = np.arange(len(want))
        rows = pos[f]  # (F, 3): each corner's row among the wanted vertices, -1 if not wanted
        keep = (rows[:, 0] >= 0) | (rows[:, 1] >= 0) | (rows[:, 2] >= 0)  # (.any(axis=1) is 10x slower)
        f, rows = f[keep], rows[keep]
        n_v = len(want)
    fn = face_normals(v, f, unit=False)  # (..., F, 3)
    n_f = len(f)
    r = rows.ravel()
    use = r >= 0
    incidence = sp.csr_matrix((np.ones(int(use.sum())), (r[use], np.repeat(np.arange(n_f), 3)[use])), shape=(n_v, n_f))
    if v.ndim == 2:
        n = incidence @ fn
    else:
        n = (incidence @ np.moveaxis(fn, 0, 1).reshape(n_f, -1)).reshape(n_v, v.shape[0], 3)
        n = np.moveaxis(n, 1, 0)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    if default is not None:
        n[np.einsum("...i,...i->...", n, n) < 0.25] = default
    if at is not None:
        n = n[..., inv.reshape(at.shape), :]
    return n


def face_areas(vertices: np.ndarray, faces) -> np.ndarray:
    """(F,) triangle areas."""
    return 0.5 * np.linalg.norm(face_normals(vertices, faces, unit=False), axis=-1)


def vertex_areas(vertices: np.ndarray, faces) -> np.ndarray:
    """(V,) a third of the area of each vertex's triangles (the barycentric dual area)."""
    f = _faces(faces)
    a = face_areas(vertices, f)
    return np.bincount(f.ravel(), weights=np.repeat(a / 3.0, 3), minlength=len(vertices))


def area_sample(vertices: np.ndarray, faces, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` vertices drawn without replacement with probability ∝ vertex area (all
    vertices equally likely without faces)."""
    if faces is None or len(faces) == 0:
        w = np.ones(len(vertices))
    else:
        w = vertex_areas(vertices, faces) + 1e-12
    n = min(n, int((w > 1e-10).sum()), len(vertices))
    return np.sort(rng.choice(len(vertices), size=n, replace=False, p=w / w.sum()))


def surface_samples(vertices: np.ndarray, faces: np.ndarray | None, n: int, seed: int = 0) -> np.ndarray:
    """Area-uniform samples of a mesh (or a random subset of a point cloud), at most ``n``."""
    rng = np.random.default_rng(seed)
    v = np.asarray(vertices, dtype=np.float64)
    if faces is None or len(faces) == 0:
        if len(v) <= n:
            return v
        return v[rng.choice(len(v), n, replace=False)]
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = face_areas(v, f)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        return surface_samples(v[np.unique(f)], None, n, seed)
    idx = rng.choice(len(f), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    return a[idx] * w0[:, None] + b[idx] * w1[:, None] + c[idx] * w2[:, None]
