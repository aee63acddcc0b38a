"""Pictures of the garment representation: UV maps as PNG panels, and a reconstructed garment over
the body (ray-cast with ``deepcloth.render.offscreen``, no GPU or display needed).

Panels (cv2 colour maps, upright UV, texel ``[0, 0]`` top left): the mask over the atlas coverage,
the bi-distance field (blue outside, red inside, white at the border), the normal-distance map
(body atlas; viridis, mm scale in the label) or the radial distance from the axis (cylinder), and
optionally the three channels of a shift map.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from deepcloth.errors import StorageError

PANEL = 256
"""Pixel size of one map panel."""


def _up(img: np.ndarray, size: int = PANEL) -> np.ndarray:
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((22, img.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(bar, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def _colormap(values: np.ndarray, valid: np.ndarray, lo: float, hi: float, cmap: int) -> np.ndarray:
    x = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = cv2.applyColorMap((x * 255).astype(np.uint8), cmap)[..., ::-1]
    out = np.full(values.shape + (3,), 235, dtype=np.uint8)
    out[valid] = rgb[valid]
    return out


def field_image(field: np.ndarray) -> np.ndarray:
    """RGB image of a bi-distance field: diverging blue (outside) - white (border) - red (inside)."""
    f = np.asarray(field, dtype=np.float64)
    s = max(np.abs(f).max(), 1e-12)
    x = f / s
    r = np.where(x > 0, 1.0, 1.0 + x)
    b = np.where(x < 0, 1.0, 1.0 - x)
    g = 1.0 - np.abs(x)
    return (np.stack([r, g, b], -1) * 255).astype(np.uint8)


def map_images(maps, valid: np.ndarray | None = None, shift: np.ndarray | None = None) -> list[tuple[str, np.ndarray]]:
    """(title, RGB image R x R) panels of a :class:`GarmentMaps` (``valid``: the layout's covered
    texels, drawn light grey; ``shift``: an (R, R, 3) shift map to show as well)."""
    m = np.asarray(maps.mask, dtype=bool)
    v = np.ones_like(m) if valid is None else np.asarray(valid, dtype=bool)
    mask_img = np.full(m.shape + (3,), 255, dtype=np.uint8)
    mask_img[v] = 200
    mask_img[m] = (30, 30, 30)
    out = [(f"mask ({int(m.sum())} texels)", mask_img), ("bi-distance field", field_image(maps.field))]
    if maps.layout == "body_atlas":
        d = maps.tpose[..., 0]
        lo, hi = (float(d[m].min()), float(d[m].max())) if m.any() else (0.0, 1.0)
        out.append((f"distance {1000 * lo:.0f}..{1000 * hi:.0f} mm", _colormap(d, m, lo, hi, cv2.COLORMAP_VIRIDIS)))
    else:
        rad = np.hypot(maps.tpose[..., 0], maps.tpose[..., 1])
        lo, hi = (float(rad[m].min()), float(rad[m].max())) if m.any() else (0.0, 1.0)
        out.append((f"radius {1000 * lo:.0f}..{1000 * hi:.0f} mm", _colormap(rad, m, lo, hi, cv2.COLORMAP_VIRIDIS)))
    if shift is not None:
        s = np.asarray(shift, dtype=np.float64)
        for c, name in enumerate("xyz" if maps.layout == "cylinder" else ("tangent", "bitangent", "normal")):
            ch = s[..., c]
            a = float(np.abs(ch[m]).max()) if m.any() else 1.0
            out.append((f"shift {name} +-{1000 * a:.0f} mm", _colormap(ch, m, -a, a, cv2.COLORMAP_JET)))
    return out


def save_map_png(maps, path: str | Path, valid: np.ndarray | None = None, shift: np.ndarray | None = None) -> Path:
    """Write the panels of :func:`map_images` side by side into one PNG; returns its path."""
    from PIL import Image

    panels = [_label(_up(img), title) for title, img in map_images(maps, valid, shift)]
    sep = np.full((panels[0].shape[0], 6, 3), 255, dtype=np.uint8)
    row = [panels[0]]
    for p in panels[1:]:
        row += [sep, p]
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.concatenate(row, axis=1)).save(p)
    except OSError as err:
        raise StorageError(f"Cannot write the map picture {p}: {err.strerror or err}.") from err
    return p


def save_garment_over_body_png(
    garment_mesh, body_mesh, path: str | Path, views=("front", "side", "back"), size: int = 400
) -> Path:
    """Render a garment (blue) over the body (skin) from ``views`` into one PNG."""
    from deepcloth.render.offscreen import render_views
    from deepcloth.render.palette import PALETTE

    p = Path(path)
    try:
        return render_views([(body_mesh, PALETTE[0]), (garment_mesh, PALETTE[1])], p, views=views, size=size)
    except OSError as err:
        raise StorageError(f"Cannot write the garment picture {p}: {err.strerror or err}.") from err
