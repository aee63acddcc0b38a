"""UV layouts of the garment representation: the body model's own UV atlas and the cylinder of
paper section 9.

Texel convention (every map in deepcloth): an ``R x R`` image, texel ``[i, j]`` (row ``i``,
column ``j``) has its centre at ``u = (j + 0.5) / R``, ``v = 1 - (i + 0.5) / R``, so images are
upright when shown with row 0 on top.

``BodyAtlasLayout.rasterize(R)`` gives a :class:`Raster`: for each texel the body triangle that
covers its centre and the barycentrics of the centre in it (cached per body model and ``R``), the
UV island of that triangle, and a *gutter*: for every texel just outside an island, one entry per
neighbouring island with the closest point of that island's border (a point on a body seam). The
gutter is what lets ``mesh_from_map`` reach the seams from both sides and stitch them.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from deepcloth.errors import ConfigError, ModelError
from deepcloth.garment.config import DEFAULT_REPRESENTATION
from deepcloth.geometry import components, one_ring_average, one_ring_matrix, vertex_normals

RESOLUTIONS = (64, 128, 256)
"""Resolutions the representation is tested and benchmarked at (any R >= 16 works)."""


def texel_uv(resolution: int) -> np.ndarray:
    """(R, R, 2) UV coordinates of the texel centres."""
    r = int(resolution)
    j = (np.arange(r) + 0.5) / r
    i = 1.0 - (np.arange(r) + 0.5) / r
    u, v = np.meshgrid(j, i)
    return np.stack([u, v], axis=-1)


def uv_to_pixel(uv: np.ndarray, resolution: int) -> np.ndarray:
    """Continuous (row, col) pixel coordinates of UV points (texel centres at integers)."""
    uv = np.asarray(uv, dtype=np.float64)
    col = uv[..., 0] * resolution - 0.5
    row = (1.0 - uv[..., 1]) * resolution - 0.5
    return np.stack([row, col], axis=-1)


@dataclass
class Raster:
    """Texel -> body surface location for one layout and resolution.

    For the cylinder layout ``face``/``bary`` are unused (-1 / 0): the texel is a direction and a
    height, see :class:`CylinderLayout`.
    """

    resolution: int
    face: np.ndarray
    """(R, R) int64 body triangle covering the texel centre, -1 where none does."""
    bary: np.ndarray
    """(R, R, 3) barycentrics of the texel centre in ``face``."""
    island: np.ndarray
    """(R, R) int64 UV island of ``face`` (-1 where uncovered)."""
    gutter_texel: np.ndarray
    """(G,) flat index of a texel just outside an island (one entry per neighbouring island)."""
    gutter_island: np.ndarray
    """(G,) the island the gutter entry belongs to."""
    gutter_face: np.ndarray
    """(G,) body triangle of the closest border point of that island."""
    gutter_bary: np.ndarray
    """(G, 3) barycentrics of that border point (one of them is 0: it lies on a triangle edge)."""

    @property
    def valid(self) -> np.ndarray:
        """(R, R) bool: texels whose centre lies on the body surface (or the cylinder disk)."""
        return self.island >= 0


# --------------------------------------------------------------------------------------------
# Surface evaluation
# --------------------------------------------------------------------------------------------


def face_tangents(vertices: np.ndarray, faces: np.ndarray, face_uvs: np.ndarray) -> np.ndarray:
    """(F, 3) or (T, F, 3) unit dP/du of every triangle (the UV 'u' direction on the surface)."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[..., faces, :]  # (..., F, 3, 3)
    e1 = tri[..., 1, :] - tri[..., 0, :]
    e2 = tri[..., 2, :] - tri[..., 0, :]
    d1 = face_uvs[:, 1] - face_uvs[:, 0]
    d2 = face_uvs[:, 2] - face_uvs[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = np.where(np.abs(det) < 1e-14, 1e-14, det)
    # dP/du = (e1 * dv2 - e2 * dv1) / det
    t = (e1 * d2[:, 1, None] - e2 * d1[:, 1, None]) / det[:, None]
    return t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)


def surface_frames(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_uvs: np.ndarray,
    face_idx: np.ndarray,
    bary: np.ndarray,
    normals: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface points and local frames at (face, barycentric) locations.

    ``vertices`` (V, 3) or (T, V, 3). Returns ``points`` (..., N, 3) and ``frames`` (..., N, 3, 3)
    whose columns are the tangent (UV 'u' direction projected on the tangent plane), the bitangent
    (normal x tangent) and the unit normal (barycentric blend of area-weighted vertex normals).
    """
    v = np.asarray(vertices, dtype=np.float64)
    face_idx = np.asarray(face_idx, dtype=np.int64)
    bary = np.asarray(bary, dtype=np.float64)
    corners = faces[face_idx]  # (N, 3)
    pts = np.einsum("...nkc,nk->...nc", v[..., corners, :], bary)
    # the vertex normals of the corners asked for only, unless the caller has them all
    vc = vertex_normals(v, faces, at=corners) if normals is None else normals[..., corners, :]
    n = np.einsum("...nkc,nk->...nc", vc, bary)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    used, inv = np.unique(face_idx, return_inverse=True)  # tangents of the faces asked for only
    ft = face_tangents(v, faces[used], face_uvs[used])[..., inv.reshape(-1), :]
    t = ft - np.sum(ft * n, axis=-1, keepdims=True) * n
    tl = np.linalg.norm(t, axis=-1, keepdims=True)
    # a tangent parallel to the normal cannot happen on a non-degenerate UV map; guard anyway
    fallback = np.cross(n, np.array([0.0, 0.0, 1.0]))
    t = np.where(
        tl > 1e-9,
        t / np.maximum(tl, 1e-12),
        fallback / np.maximum(np.linalg.norm(fallback, axis=-1, keepdims=True), 1e-12),
    )
    b = np.cross(n, t)
    return pts, np.stack([t, b, n], axis=-1)


# --------------------------------------------------------------------------------------------
# Atlas rasterisation
# --------------------------------------------------------------------------------------------


def uv_vertex_ids(faces: np.ndarray, face_uvs: np.ndarray) -> np.ndarray:
    """(F, 3) ids of UV vertices: a 3D vertex split at seams gets one id per distinct UV."""
    q = np.round(face_uvs.reshape(-1, 2) * 2**20).astype(np.int64)
    key = np.stack([faces.reshape(-1), q[:, 0], q[:, 1]], axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    return inv.reshape(-1, 3)


def uv_islands(faces: np.ndarray, face_uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected components of the atlas (faces sharing a UV edge).

    Returns ``island`` (F,) and ``border`` (B, 2): (face, local edge k) of every UV edge used by a
    single face (edge k joins corners k and k+1)."""
    uvid = uv_vertex_ids(faces, face_uvs)
    nf = len(faces)
    e = np.stack([uvid[:, [0, 1]], uvid[:, [1, 2]], uvid[:, [2, 0]]], axis=1).reshape(-1, 2)
    es = np.sort(e, axis=1)
    _, inv, cnt = np.unique(es, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    owner = np.repeat(np.arange(nf), 3)
    # faces sharing an edge: sort by edge id, link consecutive owners
    order = np.argsort(inv, kind="stable")
    si, so = inv[order], owner[order]
    same = si[1:] == si[:-1]
    a, b = so[:-1][same], so[1:][same]
    _, island = components(nf, edge_index=np.stack([a, b], axis=1))
    single = cnt[inv] == 1
    fe = np.nonzero(single)[0]
    border = np.stack([fe // 3, fe % 3], axis=1)
    return island.astype(np.int64), border


def rasterize_atlas(faces: np.ndarray, face_uvs: np.ndarray, resolution: int) -> Raster:
    """Rasterise the UV triangles into an ``R x R`` grid (vectorised); see :class:`Raster`."""
    r = int(resolution)
    if r < 16:
        raise ConfigError(f"A UV map needs a resolution of at least 16 texels, got {r}.")
    faces = np.asarray(faces, dtype=np.int64)
    uv = np.asarray(face_uvs, dtype=np.float64)
    if uv.shape != (len(faces), 3, 2) or not np.isfinite(uv).all():
        raise ModelError("The body model's face UVs must be a finite (F, 3, 2) array.")
    px = uv_to_pixel(uv, r)  # (F, 3, 2) as (row, col)
    lo = np.clip(np.ceil(px.min(axis=1) - 1e-9), 0, r - 1).astype(np.int64)
    hi = np.clip(np.floor(px.max(axis=1) + 1e-9), 0, r - 1).astype(np.int64)
    nr = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    nc = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    count = nr * nc
    fid = np.repeat(np.arange(len(faces)), count)
    start = np.repeat(np.cumsum(count) - count, count)
    local = np.arange(count.sum()) - start
    rows = lo[fid, 0] + local // np.maximum(nc[fid], 1)
    cols = lo[fid, 1] + local % np.maximum(nc[fid], 1)
    p = np.stack([rows, cols], axis=1).astype(np.float64)
    a, b, c = px[fid, 0], px[fid, 1], px[fid, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.sum(v0 * v0, 1)
    d01 = np.sum(v0 * v1, 1)
    d11 = np.sum(v1 * v1, 1)
    d20 = np.sum(v2 * v0, 1)
    d21 = np.sum(v2 * v1, 1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-18
    den = np.where(ok, den, 1.0)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    w0 = 1.0 - w1 - w2
    bc = np.stack([w0, w1, w2], axis=1)
    mn = bc.min(axis=1)
    inside = ok & (mn >= -1e-9)
    fid, rows, cols, bc, mn = fid[inside], rows[inside], cols[inside], bc[inside], mn[inside]
    flat = rows * r + cols
    # one triangle per texel: the one that contains the centre most deeply
    order = np.lexsort((-mn, flat))
    flat, fid, bc = flat[order], fid[order], bc[order]
    first = np.ones(len(flat), dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    face_img = np.full(r * r, -1, dtype=np.int64)
    bary_img = np.zeros((r * r, 3))
    face_img[flat[first]] = fid[first]
    bary_img[flat[first]] = np.clip(bc[first], 0.0, 1.0) / np.clip(bc[first], 0.0, 1.0).sum(1, keepdims=True)
    island_f, border = uv_islands(faces, uv)
    isl_img = np.where(face_img >= 0, island_f[np.maximum(face_img, 0)], -1)
    g = _gutter(px, island_f, border, isl_img.reshape(r, r), r)
    return Raster(r, face_img.reshape(r, r), bary_img.reshape(r, r, 3), isl_img.reshape(r, r), *g)


def _gutter(px, island_f, border, isl_img, r):
    """Gutter entries: texels next to an island (8-neighbourhood) that it does not cover, each with
    the closest point of that island's UV border."""
    pad = np.pad(isl_img, 1, constant_values=-1)
    cand_t, cand_i = [], []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            nb = pad[1 + di : 1 + di + r, 1 + dj : 1 + dj + r]
            sel = (nb >= 0) & (nb != isl_img)
            t = np.nonzero(sel.reshape(-1))[0]
            cand_t.append(t)
            cand_i.append(nb.reshape(-1)[t])
    if not cand_t or sum(len(t) for t in cand_t) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, np.zeros((0, 3))
    key = np.unique(np.stack([np.concatenate(cand_t), np.concatenate(cand_i)], axis=1), axis=0)
    tex, isl = key[:, 0], key[:, 1]
    if len(border) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e, np.zeros((0, 3))
    bf, bk = border[:, 0], border[:, 1]
    pa = px[bf, bk]
    pb = px[bf, (bk + 1) % 3]
    bisl = island_f[bf]
    tree = cKDTree(0.5 * (pa + pb))
    q = np.stack([tex // r, tex % r], axis=1).astype(np.float64)
    k = min(24, len(border))
    _, nn = tree.query(q, k=k)
    nn = nn.reshape(len(q), k)
    a, b = pa[nn], pb[nn]  # (G, k, 2)
    ab = b - a
    s = np.clip(np.sum((q[:, None] - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
    cp = a + s[..., None] * ab
    d = np.linalg.norm(cp - q[:, None], axis=-1)
    d = np.where(bisl[nn] == isl[:, None], d, np.inf)
    best = np.argmin(d, axis=1)
    found = np.isfinite(d[np.arange(len(q)), best])
    e = nn[np.arange(len(q)), best]
    s = s[np.arange(len(q)), best]
    gf = bf[e]
    gk = bk[e]
    gb = np.zeros((len(q), 3))
    gb[np.arange(len(q)), gk] = 1.0 - s
    gb[np.arange(len(q)), (gk + 1) % 3] = s
    return tex[found], isl[found], gf[found], gb[found]


# --------------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------------

_RASTER_CACHE: weakref.WeakKeyDictionary[object, dict[int, Raster]] = weakref.WeakKeyDictionary()


class BodyAtlasLayout:
    """The body model's own UV atlas (upper garments, pants, shorts, jumpsuits; paper section 4).

    A texel is a point of the body surface: ``surface(vertices, R)`` gives its position and local
    frame (tangent, bitangent, normal) for any pose and shape of the body.
    """

    name = "body_atlas"

    def __init__(self, body, normal_smoothing: int = 0):
        if normal_smoothing < 0:
            raise ConfigError(f"normal_smoothing must be >= 0, got {normal_smoothing}.")
        self.body = body
        self.faces = np.asarray(body.faces, dtype=np.int64)
        self.face_uvs = np.asarray(body.face_uvs, dtype=np.float64)
        self.normal_smoothing = int(normal_smoothing)
        self._avg = None

    def normals(self, vertices: np.ndarray) -> np.ndarray:
        """Vertex normals (V, 3) or (T, V, 3) of the rays: area-weighted normals, then
        ``normal_smoothing`` rounds of averaging over the one-ring (a smoother 'cage' direction
        field: in concave places such as the crotch or the armpits the rays then leave the body
        downwards instead of crossing towards the other leg or the torso)."""
        n = vertex_normals(vertices, self.faces)
        if self.normal_smoothing == 0:
            return n
        if self._avg is None:
            self._avg = one_ring_matrix(self.faces, n.shape[-2], include_self=True)
        flat = n.reshape((-1,) + n.shape[-2:])
        out = np.empty_like(flat)
        for i, x in enumerate(flat):
            x = one_ring_average(x, iterations=self.normal_smoothing, matrix=self._avg)
            out[i] = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
        return out.reshape(n.shape)

    def rasterize(self, resolution: int = DEFAULT_REPRESENTATION.resolution) -> Raster:
        """Texel -> (body face, barycentrics), cached per body model and resolution."""
        r = int(resolution)
        try:
            per_body = _RASTER_CACHE.setdefault(self.body, {})
        except TypeError:  # a body object that cannot be weakly referenced
            per_body = self.__dict__.setdefault("_cache", {})
        if r not in per_body:
            per_body[r] = rasterize_atlas(self.faces, self.face_uvs, r)
        return per_body[r]

    def surface(self, vertices: np.ndarray, face_idx: np.ndarray, bary: np.ndarray):
        """Points (…, N, 3) and frames (…, N, 3, 3) of body locations, for (V, 3) or (T, V, 3)."""
        # unsmoothed normals are computed at the corners asked for only (surface_frames' default)
        normals = self.normals(vertices) if self.normal_smoothing else None
        return surface_frames(vertices, self.faces, self.face_uvs, face_idx, bary, normals=normals)

    def texel_surface(self, vertices: np.ndarray, resolution: int = DEFAULT_REPRESENTATION.resolution):
        """Per covered texel (row-major order of ``np.nonzero(raster.valid)``): points and frames."""
        ras = self.rasterize(resolution)
        sel = ras.valid
        return self.surface(vertices, ras.face[sel], ras.bary[sel])

    def point_uv(self, face_idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(N, 2) UV coordinates of body locations."""
        return np.einsum("nkc,nk->nc", self.face_uvs[np.asarray(face_idx)], np.asarray(bary))


class CylinderLayout:
    """The cylinder layout of paper section 9 for skirts and dresses (Z is our vertical).

    A point at height ``z`` and angle ``theta = atan2(y, x)`` around the vertical axis through the
    root joint maps to ``uv = 0.5 + s * (z0 - z) * (cos theta, sin theta)`` with ``z0`` = root height
    + ``y0`` and ``s = 0.5 / drop_max`` (so the disk of radius 0.5 reaches ``drop_max`` below
    ``z0``). The texel stores a 3D position (relative to the root joint), in T-pose and posed.
    """

    name = "cylinder"

    def __init__(
        self, y0: float = DEFAULT_REPRESENTATION.cylinder_y0, drop_max: float = DEFAULT_REPRESENTATION.drop_max
    ):
        if not drop_max > 0:
            raise ConfigError(f"The cylinder layout needs drop_max > 0, got {drop_max}.")
        self.y0 = float(y0)
        self.drop_max = float(drop_max)
        self._cache: dict[int, Raster] = {}

    @property
    def scale(self) -> float:
        return 0.5 / self.drop_max

    def rasterize(self, resolution: int = DEFAULT_REPRESENTATION.resolution) -> Raster:
        """All texels of the unit disk are valid (one island, no seam, no gutter)."""
        r = int(resolution)
        if r < 16:
            raise ConfigError(f"A UV map needs a resolution of at least 16 texels, got {r}.")
        if r not in self._cache:
            uv = texel_uv(r)
            inside = np.linalg.norm(uv - 0.5, axis=-1) <= 0.5
            e = np.zeros(0, dtype=np.int64)
            self._cache[r] = Raster(
                r,
                np.full((r, r), -1, dtype=np.int64),
                np.zeros((r, r, 3)),
                np.where(inside, 0, -1).astype(np.int64),
                e,
                e,
                e,
                np.zeros((0, 3)),
            )
        return self._cache[r]

    def to_uv(self, points: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """UV of 3D points (N, 3) around the axis through ``root``; also a bool 'in range' flag."""
        p = np.asarray(points, dtype=np.float64) - np.asarray(root, dtype=np.float64)
        drop = self.y0 - p[:, 2]
        th = np.arctan2(p[:, 1], p[:, 0])
        uv = 0.5 + self.scale * np.clip(drop, 0.0, self.drop_max)[:, None] * np.stack([np.cos(th), np.sin(th)], 1)
        return uv, (drop >= 0) & (drop <= self.drop_max)

    def texel_rays(self, resolution: int, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per texel (R, R): a horizontal ray from the axis at the texel's height, outward along its
        angle. Returns origins (R, R, 3) and unit directions (R, R, 3)."""
        uv = texel_uv(resolution) - 0.5
        drop = np.linalg.norm(uv, axis=-1) / self.scale
        th = np.arctan2(uv[..., 1], uv[..., 0])
        root = np.asarray(root, dtype=np.float64)
        org = np.stack([np.full_like(drop, root[0]), np.full_like(drop, root[1]), root[2] + self.y0 - drop], -1)
        d = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], -1)
        return org, d


def texel_spacing(layout, vertices: np.ndarray, resolution: int) -> float:
    """Median 3D distance between body points of horizontally adjacent texels of one island (the
    size of a texel on the body), in metres."""
    if isinstance(layout, CylinderLayout):
        return 2.0 * layout.drop_max / resolution
    ras = layout.rasterize(resolution)
    f, b, isl = ras.face, ras.bary, ras.island
    ok = (isl[:, :-1] >= 0) & (isl[:, :-1] == isl[:, 1:])
    if not ok.any():
        raise ModelError("The body atlas covers no two neighbouring texels at this resolution.")
    ii, jj = np.nonzero(ok)
    pa, _ = layout.surface(vertices, f[ii, jj], b[ii, jj])
    pb, _ = layout.surface(vertices, f[ii, jj + 1], b[ii, jj + 1])
    return float(np.median(np.linalg.norm(pa - pb, axis=-1)))


def body_surface_maps(
    layout: BodyAtlasLayout, body_vertices: np.ndarray, resolution: int = DEFAULT_REPRESENTATION.resolution
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The body itself as UV maps (AnimNet's pose/shape input): position (…, R, R, 3) and unit
    normal (…, R, R, 3) per covered texel (0 elsewhere), and the (R, R) bool coverage, for body
    vertices (V, 3) or (T, V, 3)."""
    ras = layout.rasterize(resolution)
    r = ras.resolution
    sel = ras.valid.reshape(-1)
    bv = np.asarray(body_vertices, dtype=np.float64)
    batch = bv.shape[:-2]
    pos = np.zeros(batch + (r * r, 3))
    nrm = np.zeros(batch + (r * r, 3))
    p, fr = layout.surface(bv, ras.face.reshape(-1)[sel], ras.bary.reshape(-1, 3)[sel])
    pos[..., sel, :] = p
    nrm[..., sel, :] = fr[..., 2]
    return pos.reshape(batch + (r, r, 3)), nrm.reshape(batch + (r, r, 3)), ras.valid
