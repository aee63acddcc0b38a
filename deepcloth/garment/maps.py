"""Garment mesh -> UV maps (paper sections 4, 7 and 9).

``tpose_maps`` turns a T-posed garment into its :class:`GarmentMaps` — the image part a network
reads or writes: the mask, the T-pose map (1-channel normal distance on the body atlas, 3-channel
position on the cylinder), the bi-distance field of the mask, and the layout settings needed to
decode them — plus the :class:`Correspondence` with the source garment mesh that stays fixed for
every pose:

- per texel, the garment point its ray hit (garment triangle + barycentrics), so that any posed copy
  of the same garment mesh gives the texel's posed position (``shift_maps``);
- per garment vertex, its body "sub-vertex" (body triangle + barycentrics) and UV coordinate.

Maps decoded from a network have no correspondence (``maps.correspondence is None``); they decode
to a mesh of their own (``deepcloth.garment.mesh_from_map``) without any source garment.

Garment vertices that no body ray reaches (a flared cuff beyond the wrist, a hem hanging below the
last body point whose normal meets it) get the nearest body point as sub-vertex; they are flagged
in ``Correspondence.vertex_reached`` and the round-trip bench reports their share and their error.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, InputError, StorageError
from deepcloth.garment.config import DEFAULT_REPRESENTATION, RepresentationConfig
from deepcloth.garment.layout import BodyAtlasLayout, CylinderLayout
from deepcloth.garment.masks import FieldVariant, bidistance
from deepcloth.garment.types import GarmentType, Layout, garment_type
from deepcloth.geometry import MeshScene, boundary_vertices, closest_points

FORMAT_VERSION = 2
REACH_ANGLE_DEG = 15.0
"""A garment vertex counts as reached by a body ray when its offset from its closest body point is
within this angle of the body's smooth normal there."""


@dataclass
class Correspondence:
    """Texel <-> vertex links between a garment's maps and the garment mesh they were made from."""

    texel_face: np.ndarray
    """(R, R) int64 garment triangle hit by the texel's ray (-1 outside the mask)."""
    texel_bary: np.ndarray
    """(R, R, 3) barycentrics of that hit in the garment triangle."""
    vertex_uv: np.ndarray
    """(N, 2) UV coordinate of each garment vertex (its sub-vertex), fixed for all poses."""
    vertex_body_face: np.ndarray
    """(N,) body triangle of the sub-vertex (-1 on the cylinder layout)."""
    vertex_body_bary: np.ndarray
    """(N, 3) barycentrics of the sub-vertex."""
    vertex_reached: np.ndarray
    """(N,) bool: the vertex lies on a ray of the layout (False: nearest-point fallback)."""


@dataclass
class GarmentMaps:
    """The T-pose UV maps of one garment: what a network reads or writes, and how to decode it."""

    garment_type: str
    layout: str
    """'body_atlas' or 'cylinder'."""
    resolution: int
    mask: np.ndarray
    """(R, R) bool: texels the garment covers."""
    tpose: np.ndarray
    """(R, R, C): body atlas C = 1, the normal distance (m) from the T-posed body along its normal;
    cylinder C = 3, the garment position relative to the root joint (m). 0 outside the mask."""
    field: np.ndarray
    """(R, R) bi-distance field of ``mask`` (Eq. 1; variant in ``field_variant``)."""
    shape: np.ndarray
    """(S,) body shape the garment was encoded on."""
    field_variant: str = "plain"
    field_tau: float = DEFAULT_REPRESENTATION.field_tau
    """Truncation width of the truncated and cosine field variants (UV units)."""
    y0: float = DEFAULT_REPRESENTATION.cylinder_y0
    """Cylinder layout only: disk centre height above the root joint (m)."""
    drop_max: float = DEFAULT_REPRESENTATION.drop_max
    """Cylinder layout only: height range (m) mapped to the disk radius."""
    max_distance: float = DEFAULT_REPRESENTATION.max_distance
    """Largest normal distance searched (m)."""
    normal_smoothing: int = DEFAULT_REPRESENTATION.normal_smoothing
    """Body atlas only: rounds of one-ring averaging of the body normals that give the ray (and
    decoding) directions (see ``BodyAtlasLayout.normals``)."""
    correspondence: Correspondence | None = None
    """Links to the source garment mesh (``tpose_maps``); None for maps a network produced."""

    @property
    def distance(self) -> np.ndarray:
        """(R, R) the 1-channel normal-distance map (body atlas layout)."""
        if self.layout != Layout.BODY_ATLAS.value:
            raise ConfigError("Only body-atlas maps have a normal-distance channel; cylinder maps store positions.")
        return self.tpose[..., 0]

    def with_mask(self, mask: np.ndarray) -> GarmentMaps:
        """A copy with another mask (e.g. decoded from a predicted field), field recomputed."""
        m = np.asarray(mask, dtype=bool)
        return replace(self, mask=m, field=bidistance(m, self.field_variant, self.field_tau))

    def images_only(self) -> GarmentMaps:
        """The same maps without the link to a source garment (what a network output looks like)."""
        return replace(self, correspondence=None)

    def require_correspondence(self) -> Correspondence:
        """The correspondence, or a ConfigError saying these maps have none."""
        if self.correspondence is None:
            raise ConfigError(
                "These garment maps have no correspondence with a garment mesh (network output); "
                "posing a garment mesh needs the maps it was encoded to."
            )
        return self.correspondence


def make_layout(
    kind: str,
    body=None,
    y0: float = DEFAULT_REPRESENTATION.cylinder_y0,
    drop_max: float = DEFAULT_REPRESENTATION.drop_max,
    normal_smoothing: int = DEFAULT_REPRESENTATION.normal_smoothing,
):
    """The layout object of a layout name ('body_atlas' needs the body model)."""
    if kind == Layout.BODY_ATLAS.value:
        if body is None:
            raise ConfigError("The body-atlas layout needs a body model.")
        return BodyAtlasLayout(body, normal_smoothing)
    if kind == Layout.CYLINDER.value:
        return CylinderLayout(y0=y0, drop_max=drop_max)
    raise ConfigError(f"Unknown UV layout {kind!r}; choose body_atlas or cylinder.")


def maps_layout(maps: GarmentMaps, body=None):
    """The layout object a :class:`GarmentMaps` was made with."""
    return make_layout(maps.layout, body, maps.y0, maps.drop_max, maps.normal_smoothing)


def _garment_arrays(garment) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(garment.vertices, dtype=np.float64)
    f = np.asarray(garment.faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError("A garment mesh needs vertices (N, 3) and triangles (F, 3).")
    if not np.isfinite(v).all():
        raise InputError("The garment mesh has non-finite vertex coordinates.")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError("The garment mesh has faces that index missing vertices.")
    return v, f


def tpose_maps(
    garment,
    body,
    shape: np.ndarray | None = None,
    *,
    kind: GarmentType | str = GarmentType.UPPER,
    config: RepresentationConfig = DEFAULT_REPRESENTATION,
    resolution: int | None = None,
    layout: str | None = None,
    max_distance: float | None = None,
    field_variant: FieldVariant | str | None = None,
    normal_smoothing: int | None = None,
    fill_missed: int | None = None,
    body_vertices: np.ndarray | None = None,
) -> GarmentMaps:
    """The T-pose maps (with their correspondence) of a T-posed garment mesh (trimesh-like:
    ``vertices``, ``faces``) on ``body``.

    Settings come from ``config`` (the ``representation:`` section); the keyword arguments
    ``resolution``, ``max_distance``, ``field_variant``, ``normal_smoothing`` and ``fill_missed``
    override single ones. ``kind`` picks the layout (its ``GarmentType.layout``) unless ``layout``
    overrides it (e.g. a skirt on the body atlas, the paper's SMPL-UV ablation). Body-atlas rays
    start ``config.back_offset`` behind the body surface (garments that sink slightly into the body
    are still found), run along the normal up to the type's max distance and take the first hit,
    front or back face; then up to ``fill_missed`` passes of the texel-side nearest-point fallback
    (``_fill_missed``) close the gaps where rays miss a garment that is there. Cylinder rays run
    horizontally outward from the body axis and take the outermost hit. ``body_vertices``
    overrides the T-posed body of ``shape`` (tests use it for analytic bodies)."""
    gt = garment_type(kind)
    lay = layout or gt.layout
    dmax = float(max_distance if max_distance is not None else config.max_distance_for(gt))
    if not dmax > 0:
        raise ConfigError(f"max_distance must be > 0, got {dmax}.")
    back_offset = float(config.back_offset)
    passes = int(config.fill_missed if fill_missed is None else fill_missed)
    shp = np.asarray(body.default_shape() if shape is None else shape, dtype=np.float64)
    bv = np.asarray(body.tpose_vertices(shp) if body_vertices is None else body_vertices, dtype=np.float64)
    gv, gf = _garment_arrays(garment)
    r = int(config.resolution if resolution is None else resolution)
    ns = int(config.normal_smoothing if normal_smoothing is None else normal_smoothing)
    y0 = config.y0(gt)
    lo = make_layout(lay, body, y0=y0, drop_max=config.drop_max, normal_smoothing=ns)
    ras = lo.rasterize(r)
    scene = MeshScene(gv, gf)
    mask = np.zeros((r, r), dtype=bool)
    texel_face = np.full((r, r), -1, dtype=np.int64)
    texel_bary = np.zeros((r, r, 3))
    sel = np.nonzero(ras.valid.reshape(-1))[0]
    atlas = lay == Layout.BODY_ATLAS.value
    if atlas:
        tpose = np.zeros((r, r, 1))
        pts, frames = lo.surface(bv, ras.face.reshape(-1)[sel], ras.bary.reshape(-1, 3)[sel])
        n = frames[..., 2]
        ray, t, prim, bu, bvv = scene.cast_all(pts - back_offset * n, n, dmax + back_offset)
        first = np.ones(len(ray), dtype=bool)
        first[1:] = ray[1:] != ray[:-1]
        ray, t, prim, bu, bvv = ray[first], t[first], prim[first], bu[first], bvv[first]
        flat = sel[ray]
        mask.reshape(-1)[flat] = True
        tpose.reshape(-1)[flat] = t - back_offset
        root = np.zeros(3)
    else:
        tpose = np.zeros((r, r, 3))
        root = root_joint(body, shp)
        org, d = lo.texel_rays(r, root)
        o, dd = org.reshape(-1, 3)[sel], d.reshape(-1, 3)[sel]
        ray, t, prim, bu, bvv = scene.cast_all(o, dd, 2.0)
        last = np.ones(len(ray), dtype=bool)
        last[:-1] = ray[1:] != ray[:-1]
        ray, t, prim, bu, bvv = ray[last], t[last], prim[last], bu[last], bvv[last]
        flat = sel[ray]
        mask.reshape(-1)[flat] = True
        tpose.reshape(-1, 3)[flat] = o[ray] + t[:, None] * dd[ray] - root
    texel_face.reshape(-1)[flat] = prim
    texel_bary.reshape(-1, 3)[flat] = np.stack([1.0 - bu - bvv, bu, bvv], axis=1)
    if atlas and passes > 0:
        _fill_missed(lo, ras, bv, gv, gf, mask, tpose, texel_face, texel_bary, dmax, passes)
    # per-vertex sub-vertex
    if atlas:
        cl = closest_points(bv, lo.faces, gv)
        vf, vb, cp = cl.face, cl.bary, cl.point
        _, fr = lo.surface(bv, vf, vb)
        off = gv - cp
        dist = np.linalg.norm(off, axis=1)
        cosang = np.sum(off * fr[..., 2], axis=1) / np.maximum(dist, 1e-12)
        # a ray reaches the vertex when the offset runs along the smooth normal (within 15 degrees)
        # inside the ray range: outward up to max_distance, inward (a garment sunk into the body)
        # up to back_offset; or when the vertex sits on the body (offset below 1 mm)
        c = np.cos(np.radians(REACH_ANGLE_DEG))
        reached = ((cosang > c) & (dist <= dmax)) | ((cosang < -c) & (dist <= back_offset)) | (dist < 1e-3)
        vuv = lo.point_uv(vf, vb)
    else:
        vuv, reached = lo.to_uv(gv, root)
        vf = np.full(len(gv), -1, dtype=np.int64)
        vb = np.zeros((len(gv), 3))
    fv = FieldVariant(config.field_variant if field_variant is None else field_variant)
    return GarmentMaps(
        garment_type=gt.value,
        layout=lay,
        resolution=r,
        mask=mask,
        tpose=tpose,
        field=bidistance(mask, fv, config.field_tau),
        shape=shp,
        field_variant=fv.value,
        field_tau=float(config.field_tau),
        y0=y0 if not atlas else DEFAULT_REPRESENTATION.cylinder_y0,
        drop_max=float(config.drop_max) if not atlas else DEFAULT_REPRESENTATION.drop_max,
        max_distance=dmax,
        normal_smoothing=ns if atlas else 0,
        correspondence=Correspondence(
            texel_face=texel_face,
            texel_bary=texel_bary,
            vertex_uv=vuv,
            vertex_body_face=vf,
            vertex_body_bary=vb,
            vertex_reached=np.asarray(reached, dtype=bool),
        ),
    )


def _fill_missed(lo, ras, bv, gv, gf, mask, tpose, texel_face, texel_bary, dmax, passes):
    """Texel-side nearest-point fallback: grow the mask into texels whose ray missed, that are
    mostly surrounded by the mask (at least 60 % of their valid neighbours), and whose closest
    garment point is within range, outside the body and away from the garment's edges (a trouser
    crotch, where body normals diverge and rays leave between the legs). The texel stores the
    distance to that point and takes it as its garment correspondence."""
    import cv2

    # faces touching a boundary vertex count as the garment's edge
    near_rim = boundary_vertices(gf, len(gv))[gf].any(1)
    valid = ras.valid
    kernel = np.ones((3, 3), np.float32)
    kernel[1, 1] = 0.0
    nvalid = cv2.filter2D(valid.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
    for _ in range(passes):
        # only texels mostly surrounded by the mask: holes and notches fill, straight hems never grow
        nmask = cv2.filter2D(mask.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grown = (nmask >= 3) & (nmask >= 0.6 * nvalid)
        cand = np.nonzero((grown & valid & ~mask).reshape(-1))[0]
        if len(cand) == 0:
            break
        p, fr = lo.surface(bv, ras.face.reshape(-1)[cand], ras.bary.reshape(-1, 3)[cand])
        cl = closest_points(gv, gf, p)
        q, dist, tri = cl.point, cl.distance, cl.face
        height = np.sum((q - p) * fr[..., 2], axis=1)
        ok = (dist <= dmax) & (height > 0) & ~near_rim[tri]
        if not ok.any():
            break
        c = cand[ok]
        mask.reshape(-1)[c] = True
        tpose.reshape(-1)[c] = dist[ok]
        texel_face.reshape(-1)[c] = tri[ok]
        texel_bary.reshape(-1, 3)[c] = cl.bary[ok]


def root_joint(body, shape) -> np.ndarray:
    """Root joint position of the T-posed body (the model promises the origin; ask anyway)."""
    try:
        return np.asarray(body.forward(shape=shape).joints[0], dtype=np.float64)
    except (AttributeError, TypeError, IndexError):
        return np.zeros(3)


def posed_body_frames(maps: GarmentMaps, body, body_vertices: np.ndarray):
    """Per texel of the layout: posed body points (..., R, R, 3) and frames (..., R, R, 3, 3)."""
    lo = maps_layout(maps, body)
    ras = lo.rasterize(maps.resolution)
    r = maps.resolution
    sel = ras.valid.reshape(-1)
    bv = np.asarray(body_vertices, dtype=np.float64)
    batch = bv.shape[:-2]
    pts = np.zeros(batch + (r * r, 3))
    frames = np.broadcast_to(np.eye(3), batch + (r * r, 3, 3)).copy()
    p, fr = lo.surface(bv, ras.face.reshape(-1)[sel], ras.bary.reshape(-1, 3)[sel])
    pts[..., sel, :] = p
    frames[..., sel, :, :] = fr
    return pts.reshape(batch + (r, r, 3)), frames.reshape(batch + (r, r, 3, 3))


def shift_maps(
    maps: GarmentMaps,
    garment_vertices: np.ndarray,
    body,
    pose: np.ndarray | None = None,
    shape: np.ndarray | None = None,
    translation: np.ndarray | None = None,
    *,
    garment_faces: np.ndarray | None = None,
    body_output=None,
) -> np.ndarray:
    """The 3-channel shift map (R, R, 3) — or (T, R, R, 3) for (T, N, 3) garment vertices — of a
    posed copy of the encoded garment (same vertex order), with the correspondence fixed at T-pose.

    Body atlas: posed garment point of the texel minus the posed body point, expressed in the
    posed body's local frame (tangent, bitangent, normal). Cylinder: the posed garment point
    relative to the posed root joint (world axes). 0 outside the mask. ``garment_faces`` are the
    garment triangles the maps were encoded with (needed to find the texels' garment points);
    ``body_output`` reuses a ``body.forward`` result."""
    if garment_faces is None:
        raise ConfigError("shift_maps needs the garment triangles the maps were encoded with.")
    corr = maps.require_correspondence()
    gv = np.asarray(garment_vertices, dtype=np.float64)
    gf = np.asarray(garment_faces, dtype=np.int64)
    if gv.shape[-1] != 3 or not np.isfinite(gv).all():
        raise InputError("Posed garment vertices must be a finite (N, 3) or (T, N, 3) array.")
    if corr.texel_face.max() >= len(gf) or gf.max() >= gv.shape[-2]:
        raise InputError("The posed garment does not have the topology the maps were encoded with.")
    shp = maps.shape if shape is None else np.asarray(shape, dtype=np.float64)
    out = body_output if body_output is not None else body.forward(pose, shp, translation)
    m = maps.mask.reshape(-1)
    tf = corr.texel_face.reshape(-1)[m]
    tb = corr.texel_bary.reshape(-1, 3)[m]
    gpts = np.einsum("...nkc,nk->...nc", gv[..., gf[tf], :], tb)
    return _points_to_shift(maps, body, out, gpts, m)


def _points_to_shift(maps: GarmentMaps, body, out, gpts: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Shift maps (..., R, R, 3) from posed garment points ``gpts`` (..., n, 3) of the texels ``m``
    (flat bool, n true) on the posed body ``out`` (a ``body.forward`` result)."""
    r = maps.resolution
    batch = gpts.shape[:-2]
    shift = np.zeros(batch + (r * r, 3))
    if maps.layout == Layout.BODY_ATLAS.value:
        pts, frames = posed_body_frames(maps, body, out.vertices)
        pts = pts.reshape(pts.shape[:-3] + (r * r, 3))[..., m, :]
        frames = frames.reshape(frames.shape[:-4] + (r * r, 3, 3))[..., m, :, :]
        shift[..., m, :] = np.einsum("...nab,...na->...nb", frames, gpts - pts)
    else:
        root = np.asarray(out.joints, dtype=np.float64)[..., 0, :]
        shift[..., m, :] = gpts - root[..., None, :]
    return shift.reshape(batch + (r, r, 3))


def vertex_shift_maps(
    maps: GarmentMaps, texel_vertex: np.ndarray, vertices: np.ndarray, body, body_output
) -> np.ndarray:
    """Shift maps (T, R, R, 3) of posed copies (T, N, 3) of the maps' own decoded mesh (the
    ``MapMesh`` whose ``texel_vertices()`` is ``texel_vertex``): each masked texel takes the posed
    point of its vertex, so decoding the result gives those vertices back at the texels. This is
    how a skinned garment becomes the skinned shift map AnimNet corrects."""
    r = maps.resolution
    tv = np.asarray(texel_vertex, dtype=np.int64).reshape(r, r).copy()
    lost = maps.mask & (tv < 0)  # a texel whose entry no triangle kept: the nearest kept texel's vertex
    if lost.any() and (tv >= 0).any():
        from scipy.ndimage import distance_transform_edt

        _, (ii, jj) = distance_transform_edt(tv < 0, return_indices=True)
        tv[lost] = tv[ii[lost], jj[lost]]
    tv = tv.reshape(-1)
    m = maps.mask.reshape(-1) & (tv >= 0)
    v = np.asarray(vertices, dtype=np.float64)
    return _points_to_shift(maps, body, body_output, v[..., tv[m], :], m)


# --------------------------------------------------------------------------------------------
# Storage (.npz, never pickled)
# --------------------------------------------------------------------------------------------

_ARRAYS = ("mask", "tpose", "field", "shape")
_CORR = tuple(f.name for f in fields(Correspondence))
_SCALARS = (
    "garment_type",
    "layout",
    "resolution",
    "field_variant",
    "field_tau",
    "y0",
    "drop_max",
    "max_distance",
    "normal_smoothing",
)


def save_maps(maps: GarmentMaps, path: str | Path) -> None:
    """Write maps (and their correspondence, if any) as an object-free .npz (loadable with
    allow_pickle=False)."""
    p = Path(path)
    arrays = {k: np.asarray(getattr(maps, k)) for k in _ARRAYS}
    arrays["format_version"] = np.array(FORMAT_VERSION)
    for k in _SCALARS:
        arrays[k] = np.array(getattr(maps, k))
    if maps.correspondence is not None:
        arrays.update({k: np.asarray(getattr(maps.correspondence, k)) for k in _CORR})
    try:
        with open(p, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    except OSError as err:
        raise StorageError(f"Cannot write garment maps to {p}: {err.strerror or err}.") from err


def load_maps(path: str | Path) -> GarmentMaps:
    """Read maps written by :func:`save_maps` (validated; no pickle)."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError as err:
        from deepcloth.errors import MissingInputError

        raise MissingInputError(f"Garment maps file {p} does not exist.") from err
    except (OSError, ValueError) as err:
        raise InputError(f"{p} is not a readable garment maps .npz file.") from err
    version = int(data["format_version"]) if "format_version" in data else 0
    if version != FORMAT_VERSION:
        raise InputError(
            f"{p} holds garment maps of format {version}; this deepcloth reads format "
            f"{FORMAT_VERSION} (write them again with `deepcloth garment maps`)."
        )
    missing = [k for k in _ARRAYS + _SCALARS if k not in data]
    if missing:
        raise InputError(f"{p} lacks the garment map entries {', '.join(missing)}.")
    kw = {k: data[k] for k in _ARRAYS}
    kw["mask"] = kw["mask"].astype(bool)
    for k in ("garment_type", "layout", "field_variant"):
        kw[k] = str(data[k])
    kw["resolution"] = int(data["resolution"])
    kw["normal_smoothing"] = int(data["normal_smoothing"])
    for k in ("field_tau", "y0", "drop_max", "max_distance"):
        kw[k] = float(data[k])
    r = kw["resolution"]
    if kw["mask"].shape != (r, r) or kw["tpose"].shape[:2] != (r, r) or not np.isfinite(kw["tpose"]).all():
        raise InputError(f"{p} holds garment maps of inconsistent shape or with non-finite values.")
    garment_type(kw["garment_type"])
    if all(k in data for k in _CORR):
        c = {k: data[k] for k in _CORR}
        c["vertex_reached"] = c["vertex_reached"].astype(bool)
        if c["texel_face"].shape != (r, r):
            raise InputError(f"{p} holds a garment correspondence of inconsistent shape.")
        kw["correspondence"] = Correspondence(**c)
    return GarmentMaps(**kw)
