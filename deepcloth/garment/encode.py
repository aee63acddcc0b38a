"""The ``direct`` encode of a segmented scan garment (paper Fig. 6, without a network): un-pose it
to the T-pose of the fitted body by inverse skinning, decide its type, map it into its UV layout,
fill what the scanner could not see from the map's own neighbourhood, and decode the filled maps
into the T-pose garment mesh every later frame shares.

The fill works in the image: holes of the mask that the garment encloses (texels of one layout
island that no ray reached — an armpit, the crotch, a patch the scanner missed) are added to the
mask, and their values are grown inward from the garment texels around them by normalised
convolution, pass by pass. Openings (neck, cuffs, hems, an open front) reach the island border or
the disk centre and are kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from deepcloth.errors import InputError
from deepcloth.garment.config import DEFAULT_REPRESENTATION, RepresentationConfig
from deepcloth.garment.maps import GarmentMaps, maps_layout, tpose_maps
from deepcloth.garment.masks import bidistance
from deepcloth.garment.mesh_from_map import maps_to_arrays
from deepcloth.garment.skinning import garment_weights, skin, unpose
from deepcloth.garment.types import GarmentType, Layout
from deepcloth.geometry import closest_points, edge_manifold_faces, face_normals, surface_samples


@dataclass(frozen=True)
class EncodeConfig:
    """The direct encode's settings (the ``encode:`` section holds them)."""

    unpose_smoothing: float = 0.02
    """Metres over which the skinning weights read from the fitted body are diffused across the
    scanned garment before it is un-posed (0: the closest body point's weights as they are)."""
    match_normals: bool = True
    """Un-pose with the weights of body points that face the way the garment does (an arm hanging
    against the torso does not carry the side of a shirt); False: the closest body point's."""
    max_hole_fraction: float = 0.08
    """Largest enclosed hole of the mask that is filled, as a fraction of the garment's texels
    (bigger ones are taken to be openings)."""
    close_texels: int = 0
    """Radius (texels) of a morphological closing (island by island) that joins ragged mask edges
    before holes are found; 0 (default): none — a closing of 1 texel capped trouser cuffs where the
    hem meets the ankle's UV seam (bench/encode.py, ``closed``)."""
    min_distance: float = 0.002
    """Body atlas: texels whose garment lies closer to the fitted T-pose body than this (m), or
    inside it (fit error: the body too wide there), are set to this distance, so the T-pose garment
    never starts inside the body (0: keep the distances as measured)."""
    shorts_knee_margin: float = 0.03
    """A lower garment whose hem stays this far (m) above the knee joints or higher is shorts."""


@dataclass
class EncodedGarment:
    """A scan garment in the garment space: its type, T-pose maps and the mesh they decode to."""

    label: str
    garment_type: str
    maps: GarmentMaps
    """The filled T-pose maps (no correspondence: the decoded mesh is the garment from here on)."""
    vertices: np.ndarray
    """(N, 3) the decoded T-pose garment (pipeline frame, T-pose of the fitted shape)."""
    faces: np.ndarray
    uv: np.ndarray
    unposed: np.ndarray
    """(M, 3) the scan piece's vertices un-posed (same order as the piece)."""
    metrics: dict = field(default_factory=dict)


def fitted_skinning(body, pose: np.ndarray, shape: np.ndarray, translation: np.ndarray, scale: float):
    """(skinning (J, 4, 4), body vertices (V, 3)) of a fit, the fit's scale and translation folded
    into the transforms so that ``skin(tpose_points, w, skinning)`` lands in the scan's frame."""
    out = body.forward(pose, shape)
    s = np.array(out.skinning, dtype=np.float64)
    s[:, :3, :] *= float(scale)
    s[:, :3, 3] += np.asarray(translation, dtype=np.float64)
    return s, float(scale) * out.vertices + np.asarray(translation, dtype=np.float64)


def decide_type(label: str, tpose_vertices: np.ndarray, body, shape: np.ndarray, dress: bool, cfg: EncodeConfig) -> str:
    """The garment type of a segmented piece from its label and its T-pose extent: ``upper``;
    ``pants`` or ``shorts`` (hem relative to the knees); ``skirt`` or ``dress`` (segment's flag)."""
    if label == "upper":
        return GarmentType.UPPER.value
    if label == "skirt":
        return (GarmentType.DRESS if dress else GarmentType.SKIRT).value
    if label == "lower":
        from deepcloth.body.base import tpose_joints

        sj = body.semantic_joints()
        j = tpose_joints(body, shape)
        knee = 0.5 * (j[sj["l_knee"], 2] + j[sj["r_knee"], 2])
        hem = float(np.percentile(np.asarray(tpose_vertices)[:, 2], 2))
        return (GarmentType.SHORTS if hem >= knee + cfg.shorts_knee_margin else GarmentType.PANTS).value
    raise InputError(f"Segment label {label!r} is not a garment (garments: upper, lower, skirt).")


def enclosed_holes(
    mask: np.ndarray,
    valid: np.ndarray,
    max_fraction: float,
    keep: np.ndarray | None = None,
    island: np.ndarray | None = None,
):
    """(R, R) bool: the texels of holes in ``mask`` the garment encloses — 4-connected components of
    valid, unmasked texels whose every 4-neighbour is a masked texel of their own UV ``island``
    (none off the layout, on the image border, on another island or in ``keep``), holding at most
    ``max_fraction`` of the mask's texel count. A gap next to an island border (a cuff at the
    leg/foot seam) is an opening, not a hole."""
    import cv2

    free = valid & ~mask
    n, comp = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    if n <= 1:
        return np.zeros_like(mask)
    isl = np.where(valid, 0, -1) if island is None else np.asarray(island)
    blocked = np.zeros(n, dtype=bool)
    pad_comp = np.pad(comp, 1)
    pad_free = np.pad(free, 1)
    pad_mask = np.pad(mask, 1)
    pad_isl = np.pad(isl, 1, constant_values=-1)
    inner = (slice(1, -1), slice(1, -1))
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = (slice(1 + dy, pad_comp.shape[0] - 1 + dy), slice(1 + dx, pad_comp.shape[1] - 1 + dx))
        # a free texel whose neighbour is neither garment nor on its own island opens its component
        bad = pad_free[inner] & ~(pad_mask[nb] | pad_free[nb])
        bad |= pad_free[inner] & (pad_isl[nb] != pad_isl[inner])
        blocked[np.unique(pad_comp[inner][bad])] = True
    if keep is not None:
        blocked[np.unique(comp[keep & free])] = True
    sizes = np.bincount(comp.reshape(-1), minlength=n)
    blocked |= sizes > max_fraction * max(int(mask.sum()), 1)
    blocked[0] = True
    return (~blocked)[comp]


def grow_values(values: np.ndarray, known: np.ndarray, target: np.ndarray, max_passes: int = 256) -> np.ndarray:
    """``values`` (R, R, C) with the ``target`` texels filled from the ``known`` ones by normalised
    convolution (a 3×3 mean over known neighbours), one ring per pass, newly filled texels joining
    the known ones."""
    import cv2

    v = np.array(values, dtype=np.float64)
    k = known.copy()
    todo = target & ~k
    for _ in range(max_passes):
        if not todo.any():
            break
        kf = k.astype(np.float64)
        den = cv2.boxFilter(kf, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        ready = todo & (den > 0)
        if not ready.any():
            break
        for c in range(v.shape[-1]):
            num = cv2.boxFilter(v[..., c] * kf, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
            v[..., c][ready] = num[ready] / den[ready]
        k |= ready
        todo &= ~ready
    return v


def fill_maps(maps: GarmentMaps, body, cfg: EncodeConfig) -> tuple[GarmentMaps, int]:
    """The maps with their enclosed holes filled (:func:`enclosed_holes`, :func:`grow_values`), and
    the number of texels added."""
    import cv2

    lo = maps_layout(maps, body)
    ras = lo.rasterize(maps.resolution)
    valid, island = ras.valid, ras.island
    mask = maps.mask.copy()
    if cfg.close_texels > 0:  # island by island: a closing never joins texels across a UV seam
        k = np.ones((2 * cfg.close_texels + 1,) * 2, np.uint8)
        for i in np.unique(island[mask]):
            own = island == i
            closed = cv2.morphologyEx((mask & own).astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
            mask |= closed & own
    keep = None
    if maps.layout == Layout.CYLINDER.value:  # the disk centre is above the waist: an opening
        r = maps.resolution
        keep = np.zeros((r, r), dtype=bool)
        keep[r // 2 - 1 : r // 2 + 1, r // 2 - 1 : r // 2 + 1] = True
    mask |= enclosed_holes(mask, valid, cfg.max_hole_fraction, keep, island)
    added = mask & ~maps.mask
    if not added.any():
        return maps.images_only(), 0
    tpose = grow_values(maps.tpose, maps.mask, added)
    tpose[~mask] = 0.0
    filled = replace(
        maps,
        mask=mask,
        tpose=tpose,
        field=bidistance(mask, maps.field_variant, maps.field_tau),
        correspondence=None,
    )
    return filled, int(added.sum())


def clean_topology(
    vertices: np.ndarray, faces: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray
) -> np.ndarray:
    """The decoded garment's faces made edge-manifold (an edge of three triangles left by seam
    stitching keeps two), consistently wound (trimesh's ``fix_winding``) and facing away from the
    body (normals along the body's outward direction on most of the area), so that the garment
    closes into a shell (collision volumes) and shades right in every viewer."""
    import trimesh

    f = np.asarray(faces, dtype=np.int64)[edge_manifold_faces(faces)]
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), f, process=False)
    trimesh.repair.fix_winding(mesh)
    f = np.asarray(mesh.faces, dtype=np.int64)
    centres = np.asarray(vertices)[f].mean(axis=1)
    cl = closest_points(body_vertices, body_faces, centres)
    out = centres - cl.point
    fn = face_normals(np.asarray(vertices, dtype=np.float64), f, unit=False)
    if np.sum(np.einsum("ij,ij->i", fn, out)) < 0:
        f = f[:, [0, 2, 1]]
    return f


def decode_garment(
    maps: GarmentMaps, body, shape: np.ndarray, label: str = ""
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, uv) of the T-pose garment mesh that ``maps`` decode to on body ``shape``,
    with :func:`clean_topology`'s faces (InputError when they decode to nothing)."""
    faces, verts, uv = maps_to_arrays(maps, body, shape)
    if len(faces) == 0:
        raise InputError(f"The {label or maps.garment_type} garment's maps decode to no triangles.")
    faces = clean_topology(verts, faces, body.tpose_vertices(shape), body.faces)
    return verts, faces, uv


def _surface_distances(a_v, a_f, b_v, b_f, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Distances from area-uniform samples of surface a to surface b, and of b to a."""
    pa = surface_samples(a_v, a_f, n, seed)
    pb = surface_samples(b_v, b_f, n, seed + 1)
    return closest_points(b_v, b_f, pa).distance, closest_points(a_v, a_f, pb).distance


def encode_direct(
    piece_vertices: np.ndarray,
    piece_faces: np.ndarray,
    label: str,
    body,
    fit,
    *,
    dress: bool = False,
    representation: RepresentationConfig = DEFAULT_REPRESENTATION,
    cfg: EncodeConfig = EncodeConfig(),
    samples: int = 20_000,
) -> EncodedGarment:
    """Encode one segmented scan garment (pipeline frame) with the body ``fit`` (a ``FitResult``):
    un-pose, type, maps, fill, decode. Metrics compare the decoded garment, skinned back into the
    scan's pose, with the scan piece: area-uniform distances both ways (mean, p99 in mm) and the
    share of the piece within 1 cm of the decoded garment (``coverage``)."""
    pv = np.asarray(piece_vertices, dtype=np.float64)
    pf = np.asarray(piece_faces, dtype=np.int64)
    if pv.ndim != 2 or pv.shape[1] != 3 or len(pf) == 0 or not np.isfinite(pv).all():
        raise InputError(f"The {label} garment from segment is not a usable triangle mesh.")
    shape = np.asarray(fit.shape, dtype=np.float64)
    skinning, fitted_v = fitted_skinning(body, fit.pose, shape, fit.translation, fit.scale)
    w = garment_weights(
        pv, pf, fitted_v, body.faces, body.skin_weights, cfg.unpose_smoothing, match_normals=cfg.match_normals
    )
    tv = unpose(pv, w, skinning)
    kind = decide_type(label, tv, body, shape, dress, cfg)

    class _Mesh:
        vertices, faces = tv, pf

    maps = tpose_maps(_Mesh, body, shape, kind=kind, config=representation)
    if not maps.mask.any():
        raise InputError(f"The {label} garment does not cover the fitted body anywhere the {kind} layout looks.")
    filled, added = fill_maps(maps, body, cfg)
    return garment_from_maps(filled, label, body, fit, pv, pf, cfg, filled_texels=added, unposed=tv, samples=samples)


def garment_from_maps(
    maps: GarmentMaps,
    label: str,
    body,
    fit,
    piece_vertices: np.ndarray,
    piece_faces: np.ndarray,
    cfg: EncodeConfig = EncodeConfig(),
    *,
    filled_texels: int = 0,
    unposed: np.ndarray | None = None,
    samples: int = 20_000,
) -> EncodedGarment:
    """The T-pose garment that complete maps give (body atlas: texels nearer the fitted body than
    ``cfg.min_distance`` raised to it), decoded, and measured against the scan piece it stands
    for: the decoded garment skinned back into the scan's pose, area-uniform distances both ways
    (mean, p99 in mm) and the share of the piece within 1 cm of it (``coverage``)."""
    pv = np.asarray(piece_vertices, dtype=np.float64)
    pf = np.asarray(piece_faces, dtype=np.int64)
    shape = np.asarray(fit.shape, dtype=np.float64)
    skinning, _ = fitted_skinning(body, fit.pose, shape, fit.translation, fit.scale)
    filled, kind = maps, maps.garment_type
    total = int(filled.mask.sum())
    sunk = 0
    if filled.layout == Layout.BODY_ATLAS.value and cfg.min_distance > 0:
        # a scan garment inside the fitted body is fit error (the body too wide there): the T-pose
        # garment starts min_distance out, in the maps themselves, so maps and mesh agree
        d = filled.tpose[..., 0]
        low = filled.mask & (d < cfg.min_distance)
        sunk = int(low.sum())
        if sunk:
            tpose = filled.tpose.copy()
            tpose[..., 0][low] = cfg.min_distance
            filled = replace(filled, tpose=tpose)
    verts, faces, uv = decode_garment(filled, body, shape, label)
    tbv = body.tpose_vertices(shape)
    # the decoded garment back in the scan's pose, against the scan piece
    wd = garment_weights(verts, faces, tbv, body.faces, body.skin_weights, cfg.unpose_smoothing)
    posed = skin(verts, wd, skinning)
    d_piece, d_dec = _surface_distances(pv, pf, posed, faces, samples)
    metrics = {
        "type": kind,
        "texels": total,
        "filled_texels": int(filled_texels),
        "filled_share": round(int(filled_texels) / max(total, 1), 4),
        "raised_share": round(sunk / max(total, 1), 4),
        "vertices": int(len(verts)),
        "faces": int(len(faces)),
        "piece_to_decoded_mean_mm": round(1e3 * float(d_piece.mean()), 2),
        "piece_to_decoded_p99_mm": round(1e3 * float(np.percentile(d_piece, 99)), 2),
        "decoded_to_piece_mean_mm": round(1e3 * float(d_dec.mean()), 2),
        "decoded_to_piece_p99_mm": round(1e3 * float(np.percentile(d_dec, 99)), 2),
        "coverage": round(float((d_piece < 0.01).mean()), 4),
    }
    tv = np.zeros((0, 3)) if unposed is None else unposed
    return EncodedGarment(label, kind, filled, verts, faces, uv, tv, metrics)


def scan_coverage(direct_mask: np.ndarray, inferred_mask: np.ndarray) -> float:
    """Share of the garment InferNet expects (its decoded mask) that the scan's own map covers:
    ``|direct ∩ inferred| / |inferred|`` (1 when InferNet expects nothing)."""
    inferred = np.asarray(inferred_mask, dtype=bool)
    n = int(inferred.sum())
    return 1.0 if n == 0 else float((inferred & np.asarray(direct_mask, dtype=bool)).sum() / n)


SEEN_RADIUS = 0.025
"""A garment point of InferNet's decode this close (m, posed) to scan surface that segment called
skin, shoes or hair was seen not to be cloth: completion never adds it."""


def seen_not_cloth(maps: GarmentMaps, body, fit, points: np.ndarray, radius: float = SEEN_RADIUS) -> np.ndarray:
    """(R, R) bool: texels of ``maps`` whose decoded garment point, skinned into the scan's pose,
    lies within ``radius`` of ``points`` (the scan's skin, shoes and hair)."""
    from scipy.spatial import cKDTree

    from deepcloth.garment.mesh_from_map import map_mesh

    r = maps.resolution
    out = np.zeros((r, r), dtype=bool)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0 or not maps.mask.any():
        return out
    shape = np.asarray(fit.shape, dtype=np.float64)
    faces, verts, _ = maps_to_arrays(maps, body, shape)
    which = map_mesh(maps, body, body_vertices=body.tpose_vertices(shape) if maps.layout == "body_atlas" else None)
    idx = which.texel_vertices().reshape(r, r)
    skinning, _ = fitted_skinning(body, fit.pose, shape, fit.translation, fit.scale)
    tbv = body.tpose_vertices(shape)
    posed = skin(verts, garment_weights(verts, faces, tbv, body.faces, body.skin_weights, 0.02), skinning)
    near = cKDTree(pts).query(posed, distance_upper_bound=radius)[0] < radius
    has = idx >= 0
    out[has] = near[idx[has]]
    return out


def complete_maps(
    direct: GarmentMaps, inferred: GarmentMaps, seen: np.ndarray | None = None, trim: int = 0
) -> tuple[GarmentMaps, int]:
    """The direct maps where the scan saw the garment, InferNet's decode where it did not: texels of
    the inferred mask that the direct mask lacks (and ``seen`` does not mark as seen to be something
    else) are added with InferNet's values shifted by the two maps' difference at the nearest texels
    both have (grown outwards, :func:`grow_values`), so seen and inferred cloth meet without a step.
    With ``trim`` > 0 the direct map's last ``trim`` texels next to an added region (a scan's torn
    border) take the shifted inferred values too; off by default: ``trim=2`` smoothed the seam on the
    procedural pair it was tried on but made the held-out MakeHuman outfits and the composites worse
    (docs/pipeline.md). Returns the maps and the number of texels added."""
    import cv2

    add = inferred.mask & ~direct.mask
    if seen is not None:
        add &= ~np.asarray(seen, dtype=bool)
    if not add.any():
        return direct, 0
    border = np.zeros_like(add)
    if trim > 0:
        grown = cv2.dilate(add.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=int(trim)).astype(bool)
        border = grown & direct.mask & inferred.mask
    both = direct.mask & inferred.mask & ~border
    diff = np.where(both[..., None], direct.tpose - inferred.tpose, 0.0)
    offset = grow_values(diff, both, add | border) if both.any() else np.zeros_like(diff)
    tpose = np.array(direct.tpose, dtype=np.float64)
    new = add | border
    tpose[new] = inferred.tpose[new] + offset[new]
    mask = direct.mask | add
    done = replace(
        direct,
        mask=mask,
        tpose=tpose,
        field=bidistance(mask, direct.field_variant, direct.field_tau),
        correspondence=None,
    )
    return done, int(add.sum())


def infer_maps(piece_vertices, piece_faces, kind: str, body, fit, net, space, representation=DEFAULT_REPRESENTATION):
    """(maps, z) of a scan piece through 3DInferNet (paper section 6): points sampled from the piece
    and the fitted posed body → the ParamNet code z → complete T-pose maps of type ``kind`` on the
    fitted shape (``nets.space.GarmentSpace.decode``)."""
    from deepcloth.nets.infernet import piece_points, predict_code

    shape = np.asarray(fit.shape, dtype=np.float64)
    skinning, fitted_v = fitted_skinning(body, fit.pose, shape, fit.translation, fit.scale)
    z = predict_code(net, piece_points(piece_vertices, piece_faces), fitted_v, skinning[0])
    return space.decode(z[None], kind, shape, body, representation)[0], z


def encode_infernet(
    piece_vertices: np.ndarray,
    piece_faces: np.ndarray,
    label: str,
    kind: str,
    body,
    fit,
    net,
    space,
    *,
    representation: RepresentationConfig = DEFAULT_REPRESENTATION,
    cfg: EncodeConfig = EncodeConfig(),
    samples: int = 20_000,
) -> tuple[EncodedGarment, np.ndarray]:
    """(garment, z) of a scan piece through 3DInferNet: :func:`infer_maps`, then the garment those
    maps decode to (:func:`garment_from_maps`)."""
    maps, z = infer_maps(piece_vertices, piece_faces, kind, body, fit, net, space, representation)
    if not maps.mask.any():
        raise InputError(f"InferNet's code of the {label} garment decodes to an empty map.")
    e = garment_from_maps(maps, label, body, fit, piece_vertices, piece_faces, cfg, samples=samples)
    return e, z
