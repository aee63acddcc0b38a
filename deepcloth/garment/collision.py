"""Garment–body collision resolving after skinning (the ``animate`` stage), and what is left of
it. Every garment vertex gets its signed distance to the posed body (``deepcloth.geometry``'s
``DeformingScene``: one BVH per sequence, refitted to each frame; the side by pseudonormals); those inside or closer than ``margin`` move out along the body's smooth
normal (interpolated area-weighted vertex normals: they vary continuously across body edges and
creases, where face normals jump and would push neighbouring garment vertices apart or across
each other) to ``margin``; a few passes then blend the displacements toward their one-ring
average, each followed by a re-projection, so the body stays a hard constraint and the last
operation is a projection. Vertices that start farther out than ``margin`` never move, and none
ends deeper than it started (in a gap narrower than two margins a vertex keeps its best verified
position). A posed body that intersects itself (skinned armpits, thighs pressed together) has no
single inside; there the nearest surface decides. :func:`intersection_volume` measures the volume the body shares with the
garment thickened into a closed shell (manifold3d)."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass
from hashlib import blake2b

import numpy as np

from deepcloth.errors import ConfigError, InputError
from deepcloth.geometry import (
    Closest,
    DeformingScene,
    boundary_edges,
    edges,
    one_ring_average,
    one_ring_matrix,
    remove_unused,
    vertex_normals,
)

_TOL = 1e-5
"""m: a vertex counts as on the margin when it is at most this much short of it (float32 BVH
queries are exact to ~0.1 µm at 1 m)."""
_FINAL_STEPS = 4
"""Exact projection steps after the last smoothing pass, at most (one almost always suffices)."""
_MIN_COS = 0.5
"""Below this cosine between the smooth and the triangle normal the push uses the triangle normal."""


@dataclass(frozen=True)
class CollisionConfig:
    """How skinned garments are moved out of the posed body, frame by frame."""

    margin: float = 0.004
    """m: vertices inside the body or closer than this move out to this distance along the body
    normal; vertices farther out never move."""
    smoothing_passes: int = 3
    """Passes that smooth the push-out displacements over the garment, each followed by a
    re-projection onto the margin (the body is a hard constraint); 0 only projects."""
    smoothing_weight: float = 0.5
    """Per pass, how far (0–1) a moved vertex's displacement blends toward the one-ring average."""
    depth: float = 0.002
    """m: a vertex deeper than this inside the body counts as penetrating (the reported figure)."""

    def __post_init__(self):
        if not self.margin > 0:
            raise ConfigError(f"collision.margin must be > 0 m, got {self.margin}.")
        if not self.depth >= 0:
            raise ConfigError(f"collision.depth must be >= 0 m, got {self.depth}.")
        if int(self.smoothing_passes) != self.smoothing_passes or self.smoothing_passes < 0:
            raise ConfigError(f"collision.smoothing_passes must be an integer >= 0, got {self.smoothing_passes}.")
        if not 0.0 <= self.smoothing_weight <= 1.0:
            raise ConfigError(f"collision.smoothing_weight must be in [0, 1], got {self.smoothing_weight}.")


DEFAULT_COLLISION = CollisionConfig()
"""The defaults, written once."""


@dataclass
class CollisionStats:
    """What :func:`resolve` did to one garment in one frame."""

    deep_before: float
    """Fraction of garment vertices deeper than ``depth`` inside the body, before."""
    deep_after: float
    """The same, after."""
    max_depth_before: float
    """m: deepest vertex inside the body before (0 when none is inside)."""
    max_depth_after: float
    """m: the same after."""
    moved: int
    """Vertices that moved."""
    moved_outside_max: float
    """m: largest displacement of a vertex that started farther out than the margin (0 by design)."""

    def to_dict(self) -> dict:
        """Plain floats and ints, for JSON."""
        return {k: (int(v) if k == "moved" else float(v)) for k, v in asdict(self).items()}


# --------------------------------------------------------------------------------------- inputs


def _vertices(v, name: str, n: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"The {name} are not an array of numbers.") from e
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise InputError(f"The {name} must be a non-empty (N, 3) array, got shape {a.shape}.")
    if n is not None and len(a) != n:
        raise InputError(f"The {name} have {len(a)} rows where {n} are expected.")
    if not np.isfinite(a).all():
        raise InputError(f"The {name} contain NaN or infinite coordinates.")
    return a


def _faces(f, n: int, name: str, *, allow_empty: bool = False) -> np.ndarray:
    a = np.asarray(f)
    if a.size == 0 and allow_empty:
        return np.zeros((0, 3), dtype=np.int64)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0 or not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"The {name} must be a non-empty (F, 3) integer array, got {a.dtype} {a.shape}.")
    a = a.astype(np.int64)
    if a.min() < 0 or a.max() >= n:
        raise InputError(f"The {name} index vertices outside [0, {n}).")
    return a


def _frames(x, name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"The {name} are not an array of numbers.") from e
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"The {name} must be a non-empty (T, N, 3) array, got shape {a.shape}.")
    if not np.isfinite(a).all():
        raise InputError(f"The {name} contain NaN or infinite coordinates.")
    return a


_RINGS: OrderedDict[bytes, object] = OrderedDict()


def _ring(faces: np.ndarray, n: int):
    """The garment's one-ring averaging matrix, kept for the last few topologies (it costs more
    than a whole frame to build, and a garment keeps its faces over a sequence)."""
    h = blake2b(digest_size=16)
    h.update(np.asarray([n], np.int64).tobytes())
    h.update(np.ascontiguousarray(faces).tobytes())
    key = h.digest()
    if key not in _RINGS:
        _RINGS[key] = one_ring_matrix(faces, n)
        while len(_RINGS) > 4:
            _RINGS.popitem(last=False)
    _RINGS.move_to_end(key)
    return _RINGS[key]


# --------------------------------------------------------------------------------------- queries


def _signed(scene: DeformingScene, points: np.ndarray, check_below: float) -> tuple[Closest, np.ndarray]:
    """Closest points and signed distances (negative inside). Where the closest point lies inside
    its triangle, that triangle's side is exact. On an edge or a corner it can be wrong at a sharp
    feature (neighbouring normals far apart), so there the feature's angle-weighted pseudonormal
    (``DeformingScene``) decides for every point the side would put below ``check_below`` (those
    that would move or count as inside) and for every point whose offset makes more than 60° with
    the triangle's normal; a point the side puts farther out than that, at less than 60°, is
    trusted (a wrong side needs neighbouring normals over 120° apart)."""
    return scene.closest_signed(points, trust_above=check_below)


def _take(c: Closest, sel) -> Closest:
    return Closest(c.point[sel], c.face[sel], c.bary[sel], c.normal[sel], c.distance[sel], c.side[sel])


class _Body:
    """One posed body: its scene, and smooth normals computed only around the triangles asked for."""

    def __init__(self, scene: DeformingScene):
        self.v, self.f, self.scene = scene.vertices, scene.faces, scene
        self._vn = np.zeros_like(self.v)
        self._have = np.zeros(len(self.v), dtype=bool)

    def smooth_normals(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(K, 3) unit interpolated vertex normals at points of ``face`` with ``bary``. Vertex
        normals are computed on first use for the corners asked for and their one-ring
        (``vertex_normals(at=…)``: the same area-weighted normals as the whole mesh's, from those
        vertices' triangles only) and kept for the later passes, which land nearby."""
        corners = self.f[face]
        need = np.unique(corners)
        need = need[~self._have[need]]
        if len(need):
            ring = self.scene.vertex_faces[need]
            grown = np.unique(self.f[ring[ring >= 0]])
            grown = grown[~self._have[grown]]
            self._vn[grown] = vertex_normals(self.v, self.f, at=grown)
            self._have[grown] = True
        n = np.einsum("kj,kjc->kc", bary, self._vn[corners])
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _push(x: np.ndarray, idx: np.ndarray, c: Closest, d: np.ndarray, body: _Body, margin: float) -> np.ndarray:
    """Move the vertices ``x[idx]`` (closest points ``c``, signed distances ``d``) that are short of
    ``margin`` out along the smooth normal, to the margin plane of their closest triangle. Returns
    the mask (over ``idx``) of those moved."""
    low = d < margin
    if not low.any():
        return low
    ns = body.smooth_normals(c.face[low], c.bary[low])
    nf = c.normal[low]
    cos = np.einsum("kc,kc->k", ns, nf)
    flat = ~(cos >= _MIN_COS)
    ns[flat], cos[flat] = nf[flat], 1.0
    x[idx[low]] += ((margin - d[low]) / cos)[:, None] * ns
    return low


def _resolve(x0: np.ndarray, ring, body: _Body, cfg: CollisionConfig) -> tuple[np.ndarray, CollisionStats]:
    c, d0 = _signed(body.scene, x0, cfg.margin)
    active = d0 < cfg.margin
    idx = np.flatnonzero(active)
    x, d = x0.copy(), d0.copy()
    if len(idx):
        # the best verified position of every moving vertex: where a projection cannot reach the
        # margin (a gap narrower than two margins, e.g. an armpit) the vertex ends there, so no
        # vertex ends deeper than it started
        best_x, best_d = x0[idx].copy(), d0[idx].copy()
        ci, di = _take(c, idx), d0[idx]
        keep = ~active
        for p in range(cfg.smoothing_passes + 1):
            if p > 0:
                u = one_ring_average(x - x0, matrix=ring, lam=cfg.smoothing_weight, keep=keep)
                x[idx] = x0[idx] + u[idx]
                ci, di = _signed(body.scene, x[idx], cfg.margin)
                better = di > best_d
                best_x[better], best_d[better] = x[idx[better]], di[better]
            low = _push(x, idx, ci, di, body, cfg.margin)
        d[idx] = di
        todo = np.flatnonzero(low)  # positions in idx
        for k in range(_FINAL_STEPS + 1):
            if not len(todo):
                break
            ct, dt = _signed(body.scene, x[idx[todo]], cfg.margin)
            d[idx[todo]] = dt
            better = dt > best_d[todo]
            best_x[todo[better]], best_d[todo[better]] = x[idx[todo[better]]], dt[better]
            short = dt < cfg.margin - _TOL
            if k == _FINAL_STEPS or not short.any():
                break
            _push(x, idx[todo[short]], _take(ct, short), dt[short], body, cfg.margin)
            todo = todo[short]
        worse = (d[idx] < cfg.margin - _TOL) & (best_d > d[idx])
        x[idx[worse]], d[idx[worse]] = best_x[worse], best_d[worse]
    shift = np.linalg.norm(x - x0, axis=1)
    outside = shift[~active]
    stats = CollisionStats(
        deep_before=float(np.mean(d0 < -cfg.depth)),
        deep_after=float(np.mean(d < -cfg.depth)),
        max_depth_before=float(max(0.0, -d0.min())),
        max_depth_after=float(max(0.0, -d.min())),
        moved=int(np.count_nonzero(np.any(x != x0, axis=1))),
        moved_outside_max=float(outside.max()) if len(outside) else 0.0,
    )
    return x, stats


# --------------------------------------------------------------------------------------- public


def resolve(
    garment_v, garment_f, body_v, body_f, cfg: CollisionConfig = DEFAULT_COLLISION, scene: DeformingScene | None = None
) -> tuple[np.ndarray, CollisionStats]:
    """Move the garment's vertices (N, 3) out of the closed body mesh (see the module text): those
    inside or closer than ``cfg.margin`` end at the margin, the others do not move. ``scene`` is a
    :class:`DeformingScene` already at the body's vertices when the caller has one. Returns the
    new (N, 3) vertices and what changed."""
    gv = _vertices(garment_v, "garment vertices")
    gf = _faces(garment_f, len(gv), "garment faces", allow_empty=True)
    bv = _vertices(body_v, "body vertices")
    bf = _faces(body_f, len(bv), "body faces")
    body = _Body(scene if scene is not None else DeformingScene(bf, bv))
    return _resolve(gv, _ring(gf, len(gv)), body, cfg)


def resolve_sequence(
    frames, garment_f, body_frames, body_f, cfg: CollisionConfig = DEFAULT_COLLISION, progress=None
) -> tuple[np.ndarray, list[CollisionStats]]:
    """:func:`resolve` on every frame of a garment (T, N, 3) skinned onto a body (T, V, 3) with
    fixed topologies; one body scene refitted per frame, the garment's one-ring matrix built once.
    ``progress(1)`` is called after each frame when given. Returns (T, N, 3) and T stats."""
    return resolve_outfit([(frames, garment_f)], body_frames, body_f, cfg, progress)[0]


def resolve_outfit(
    garments, body_frames, body_f, cfg: CollisionConfig = DEFAULT_COLLISION, progress=None
) -> list[tuple[np.ndarray, list[CollisionStats]]]:
    """:func:`resolve_sequence` for several garments (a list of (frames (T, N, 3), faces)) on one
    body: the body's scene is built once, refitted to each frame and serves every garment. ``progress(1)`` is
    called per garment and frame. Returns, per garment, (T, N, 3) and T stats."""
    b = _frames(body_frames, "body frames")
    bf = _faces(body_f, b.shape[1], "body faces")
    items = []
    for frames, garment_f in garments:
        g = _frames(frames, "garment frames")
        if len(g) != len(b):
            raise InputError(f"The garment has {len(g)} frames but the body {len(b)}.")
        gf = _faces(garment_f, g.shape[1], "garment faces", allow_empty=True)
        items.append((g, _ring(gf, g.shape[1]), np.empty_like(g), []))
    scene = DeformingScene(bf)  # one BVH for the sequence, refitted to every frame
    for t in range(len(b)):
        body = _Body(scene.update(b[t]))
        for g, ring, out, stats in items:
            out[t], s = _resolve(g[t], ring, body, cfg)
            stats.append(s)
            if progress is not None:
                progress(1)
    return [(out, stats) for _, _, out, stats in items]


def penetration(garment_v, body_v, body_f, depth: float = DEFAULT_COLLISION.depth) -> tuple[float, float]:
    """(fraction of the garment's vertices deeper than ``depth`` m inside the closed body, depth
    in m of the deepest one, 0 when none is inside)."""
    gv = _vertices(garment_v, "garment vertices")
    bv = _vertices(body_v, "body vertices")
    bf = _faces(body_f, len(bv), "body faces")
    _, d = _signed(DeformingScene(bf, bv), gv, 0.0)
    return float(np.mean(d < -depth)), float(max(0.0, -d.min()))


def garment_shell(garment_v, garment_f, thickness: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """The open garment surface thickened into a closed, outward-oriented triangle mesh: copies
    offset ±thickness/2 along the vertex normals (the inner one with reversed triangles), joined
    by a wall of two triangles along every boundary edge. Unused vertices are dropped first.
    Returns (2N, 3) vertices (outer, then inner) and the triangles."""
    gv = _vertices(garment_v, "garment vertices")
    gf = _faces(garment_f, len(gv), "garment faces")
    if not thickness > 0:
        raise InputError(f"The shell thickness must be > 0 m, got {thickness}.")
    v, f = remove_unused(gv, gf)
    n = len(v)
    off = 0.5 * thickness * vertex_normals(v, f)
    be = boundary_edges(f)
    a, b = be[:, 0], be[:, 1]
    wall = np.concatenate([np.stack([b, a, a + n], 1), np.stack([b, a + n, b + n], 1)])
    return np.concatenate([v + off, v - off]), np.concatenate([f, f[:, ::-1] + n, wall])


def _manifold(v: np.ndarray, f: np.ndarray, what: str):
    import manifold3d

    try:
        m = manifold3d.Manifold(
            manifold3d.Mesh64(
                vert_properties=np.ascontiguousarray(v, dtype=np.float64),
                tri_verts=np.ascontiguousarray(f, dtype=np.uint32),
            )
        )
    except manifold3d.ManifoldError as e:
        raise InputError(
            f"The {what} is not a closed, consistently oriented 2-manifold ({e}); manifold3d cannot measure volumes with it."
        ) from e
    if m.status() != manifold3d.Error.NoError:
        raise InputError(f"The {what} was refused by manifold3d ({m.status()}).")
    return m


def intersection_volume(garment_v, garment_f, body_v, body_f, thickness: float = 0.002) -> float:
    """m³ shared by the closed body and the garment thickened by ``thickness`` m
    (:func:`garment_shell`), by manifold3d's exact booleans. The garment must be an oriented
    manifold surface (every edge in one or two triangles, wound consistently), else InputError.
    manifold3d checks the shell's topology, not its geometry: where the shell overlaps itself (a
    fold tighter than the thickness) the overlap inside the body counts once per layer, as two
    garment layers would."""
    sv, sf = garment_shell(garment_v, garment_f, thickness)
    _, counts = edges(sf, counts=True)
    if len(counts) and counts.max() > 2:
        raise InputError(
            "The garment has edges shared by more than two triangles; it cannot be thickened into a shell."
        )
    bv = _vertices(body_v, "body vertices")
    bf = _faces(body_f, len(bv), "body faces")
    body = _manifold(bv, bf, "body mesh")
    shell = _manifold(sv, sf, "thickened garment")
    return float((body ^ shell).volume())
