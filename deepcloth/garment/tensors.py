"""Garment maps <-> batches of torch tensors, the form every network reads and writes.

Layout of a batch (channel-first, float32, ``R`` the representation's resolution):

============  ==============  ============================================================
name          shape           content
============  ==============  ============================================================
``tpose``     (B, C, R, R)    T-pose map: C = 1 normal distance (body atlas), C = 3 position
                              relative to the root joint (cylinder); 0 outside the mask
``field``     (B, 1, R, R)    bi-distance field of the mask (decoding takes ``field > 0``)
``mask``      (B, 1, R, R)    the mask as 0/1 (the loss weight of Eq. 2 and Eq. 4)
``shift``     (T, 3, R, R)    shift map per frame (body frame on the atlas, world on the cylinder)
``body``      (T, 6, R, R)    posed body per body-atlas texel (for garments of both layouts):
                              position relative to the posed root joint (3) and unit normal (3);
                              0 outside the atlas
============  ==============  ============================================================

``tensors_to_maps`` turns network outputs back into :class:`GarmentMaps` (no correspondence), which
``maps_to_mesh`` decodes without any source garment.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from deepcloth.errors import ConfigError
from deepcloth.garment.config import DEFAULT_REPRESENTATION, RepresentationConfig
from deepcloth.garment.layout import body_surface_maps
from deepcloth.garment.maps import GarmentMaps, make_layout
from deepcloth.garment.types import GarmentType, Layout, garment_type


def _torch():
    import torch

    return torch


def _chw(a: np.ndarray) -> np.ndarray:
    """(..., R, R, C) -> (..., C, R, R) float32."""
    return np.ascontiguousarray(np.moveaxis(np.asarray(a, dtype=np.float32), -1, -3))


def _hwc(t) -> np.ndarray:
    """(..., C, R, R) tensor or array -> (..., R, R, C) float64 array."""
    a = t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)
    return np.moveaxis(a.astype(np.float64), -3, -1)


def tpose_channels(layout: str) -> int:
    """Channels of the T-pose map of a layout family (1 on the body atlas, 3 on the cylinder)."""
    return 1 if layout == Layout.BODY_ATLAS.value else 3


def maps_arrays(maps: GarmentMaps) -> dict[str, np.ndarray]:
    """One garment's maps as channel-first float32 arrays ``tpose`` (C, R, R), ``field`` (1, R, R)
    and ``mask`` (1, R, R)."""
    return dict(tpose=_chw(maps.tpose), field=_chw(maps.field[..., None]), mask=_chw(maps.mask[..., None]))


def maps_to_tensors(maps: Sequence[GarmentMaps]) -> dict:
    """A batch of maps of one layout family and resolution -> ``tpose``, ``field``, ``mask`` tensors."""
    torch = _torch()
    if not maps:
        raise ConfigError("maps_to_tensors needs at least one garment's maps.")
    layouts = {m.layout for m in maps}
    sizes = {m.resolution for m in maps}
    if len(layouts) > 1 or len(sizes) > 1:
        raise ConfigError(f"A batch holds maps of one layout and resolution, got {sorted(layouts)} at {sorted(sizes)}.")
    arrays = [maps_arrays(m) for m in maps]
    return {k: torch.from_numpy(np.stack([a[k] for a in arrays])) for k in ("tpose", "field", "mask")}


def tensors_to_maps(
    tpose,
    field,
    *,
    kind: GarmentType | str,
    shape: np.ndarray,
    body=None,
    config: RepresentationConfig = DEFAULT_REPRESENTATION,
) -> list[GarmentMaps]:
    """Network outputs -> maps: ``tpose`` (B, C, R, R) and ``field`` (B, 1, R, R) tensors or arrays of
    garments of type ``kind`` on the body ``shape`` (S,) or (B, S). The mask is ``field > 0`` on
    the layout's valid texels (``body`` is needed for the body atlas), the T-pose map is zeroed
    outside it, and the field is kept as predicted. The maps have no correspondence.

    On the cylinder ``tpose`` may also have one channel, the distance along each texel's ray (what
    ParamNet writes): a T-pose cylinder texel stores its ray's hit, so the position is the point at
    that distance on the ray of this garment type's layout."""
    gt = garment_type(kind)
    tp, fd = _hwc(tpose), _hwc(field)[..., 0]
    if tp.ndim != 4 or fd.ndim != 3 or tp.shape[:3] != fd.shape:
        raise ConfigError(f"tensors_to_maps needs (B, C, R, R) and (B, 1, R, R), got {tp.shape} and {fd.shape}.")
    b, r = tp.shape[0], tp.shape[1]
    atlas = gt.layout == Layout.BODY_ATLAS.value
    if tp.shape[-1] != tpose_channels(gt.layout) and (atlas or tp.shape[-1] != 1):
        raise ConfigError(f"{gt.value} maps have {tpose_channels(gt.layout)} T-pose channel(s), got {tp.shape[-1]}.")
    y0 = config.y0(gt)
    lo = make_layout(gt.layout, body, y0=y0, drop_max=config.drop_max, normal_smoothing=config.normal_smoothing)
    valid = lo.rasterize(r).valid
    if tp.shape[-1] == 1 and not atlas:
        org, d = lo.texel_rays(r, np.zeros(3))
        tp = org[None] + tp * d[None]
    shapes = np.broadcast_to(np.asarray(shape, dtype=np.float64), (b, np.asarray(shape).shape[-1]))
    out = []
    for i in range(b):
        mask = (fd[i] > 0) & valid
        out.append(
            GarmentMaps(
                garment_type=gt.value,
                layout=gt.layout,
                resolution=r,
                mask=mask,
                tpose=np.where(mask[..., None], tp[i], 0.0),
                field=fd[i].copy(),
                shape=shapes[i].copy(),
                field_variant=config.field_variant,
                field_tau=config.field_tau,
                y0=config.cylinder_y0 if atlas else y0,
                drop_max=config.drop_max,
                max_distance=config.max_distance_for(gt),
                normal_smoothing=config.normal_smoothing if atlas else 0,
            )
        )
    return out


def shift_to_tensor(shift: np.ndarray):
    """(T, R, R, 3) or (R, R, 3) shift maps -> (T, 3, R, R) / (3, R, R) float32 tensor."""
    return _torch().from_numpy(_chw(shift))


def tensor_to_shift(tensor) -> np.ndarray:
    """(T, 3, R, R) / (3, R, R) tensor or array -> (T, R, R, 3) / (R, R, 3) float64 shift maps."""
    return _hwc(tensor)


def body_arrays(
    body, body_vertices: np.ndarray, root: np.ndarray, config: RepresentationConfig = DEFAULT_REPRESENTATION
) -> np.ndarray:
    """(T, 6, R, R) float32 posed-body maps on the body atlas (for every garment layout: they
    describe the body): the body point of each texel relative to the posed root joint ``root``
    (T, 3), and its unit normal; 0 outside the atlas. ``body_vertices`` (T, V, 3) are the posed
    bodies."""
    bv = np.asarray(body_vertices, dtype=np.float64)
    if bv.ndim == 2:
        bv = bv[None]
    lo = make_layout(Layout.BODY_ATLAS.value, body, normal_smoothing=config.normal_smoothing)
    pos, nrm, valid = body_surface_maps(lo, bv, config.resolution)
    pos = np.where(valid[..., None], pos - np.asarray(root, dtype=np.float64).reshape(-1, 1, 1, 3), 0.0)
    return _chw(np.concatenate([pos, nrm], axis=-1))
