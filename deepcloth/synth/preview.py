"""Pictures of the training data: contact sheets of garments and bodies, videos of sequences.

Software rendering with OpenCV (flat-shaded triangles in painter's order, orthographic), so it works
headless on any machine; videos through OpenCV's VideoWriter (mp4v).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deepcloth.errors import StorageError

BODY_COLOR = (0.80, 0.72, 0.65)
GARMENT_COLORS = {
    "upper": (0.25, 0.45, 0.80), "pants": (0.30, 0.55, 0.35), "skirt": (0.75, 0.30, 0.45),
    "dress": (0.60, 0.35, 0.70), "jumpsuit": (0.85, 0.55, 0.20),
}
_LIGHT = np.array([0.35, -0.75, 0.55]) / np.linalg.norm([0.35, -0.75, 0.55])


def _view_rotation(view: str) -> np.ndarray:
    az = {"front": 0.0, "side": np.pi / 2, "front34": np.pi / 5, "back": np.pi}[view]
    return np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1.0]])


def render(meshes, size: int = 320, view: str = "front", bounds: np.ndarray | None = None,
           title: str = "") -> np.ndarray:
    """RGB image (size, size, 3) uint8 of ``meshes`` [(vertices (N,3), faces (F,3), rgb)]:
    orthographic, seen from the front (-Y), the side (+X), three-quarter ('front34') or the back;
    flat shading, painter's order (OpenCV polygon fill). ``bounds`` (2, 2) fixes the framed
    (horizontal, vertical) window, e.g. for the frames of a video."""
    import cv2

    rot = _view_rotation(view)
    polys, colors, depth = [], [], []
    for v, f, rgb in meshes:
        p = np.asarray(v, dtype=np.float64) @ rot.T
        tri = p[np.asarray(f)]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = np.abs(n @ _LIGHT) * 0.7 + 0.3
        shade = np.where(n[:, 1] < 0, shade, shade * 0.65)  # inner sides darker
        polys.append(tri[:, :, [0, 2]])
        colors.append(np.clip(np.outer(shade, rgb), 0, 1))
        depth.append(tri[:, :, 1].mean(axis=1))
    polys = np.concatenate(polys)
    colors = np.concatenate(colors)
    depth = np.concatenate(depth)
    if bounds is None:
        allp = polys.reshape(-1, 2)
        bounds = np.array([allp.min(0), allp.max(0)])
    c = np.asarray(bounds).mean(0)
    half = (np.asarray(bounds)[1] - np.asarray(bounds)[0]).max() / 2 * 1.06
    scale = size / (2 * half)
    px = np.empty_like(polys)
    px[..., 0] = (polys[..., 0] - c[0]) * scale + size / 2
    px[..., 1] = size / 2 - (polys[..., 1] - c[1]) * scale
    img = np.full((size, size, 3), 255, np.uint8)
    order = np.argsort(-depth)  # far (large y) first
    pts = np.round(px[order] * 4).astype(np.int32)
    cols = (colors[order] * 255).astype(np.uint8)
    for tri, col in zip(pts, cols):
        cv2.fillConvexPoly(img, tri, (int(col[0]), int(col[1]), int(col[2])), lineType=cv2.LINE_AA, shift=2)
    if title:
        cv2.putText(img, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def contact_sheet(items, path: str | Path, cols: int = 5, view: str = "front", cell: int = 300) -> Path:
    """A grid of pictures written as PNG; ``items`` [(title, meshes)] with meshes as in ``render``."""
    import cv2

    path = Path(path)
    n = len(items)
    cols = max(1, min(cols, n))
    rows = int(np.ceil(n / cols))
    sheet = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    for i, (title, meshes) in enumerate(items):
        r, c = divmod(i, cols)
        sheet[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = render(meshes, cell, view, title=title)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        ok = cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    except OSError as err:
        raise StorageError(f"Cannot write the picture {str(path)!r}: {err}.") from err
    if not ok:
        raise StorageError(f"Cannot write the picture {str(path)!r}.")
    return path


def render_frames(frames, size: int = 480, view: str = "front34", titles=None) -> list[np.ndarray]:
    """RGB images of a list of mesh lists, all framed by one window (for a video)."""
    rot = _view_rotation(view)
    allp = np.concatenate([(np.asarray(v) @ rot.T)[:, [0, 2]] for meshes in frames for v, _, _ in meshes])
    bounds = np.array([allp.min(0), allp.max(0)])
    return [render(meshes, size, view, bounds=bounds, title=titles[i] if titles else "")
            for i, meshes in enumerate(frames)]


def write_video(images, path: str | Path, fps: float = 30.0) -> Path:
    """Write RGB frames to an .mp4 (mp4v) with OpenCV."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = images[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not vw.isOpened():
        raise StorageError(f"Cannot open a video writer for {str(path)!r}.")
    for img in images:
        vw.write(cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
    vw.release()
    if not path.is_file() or path.stat().st_size == 0:
        raise StorageError(f"Writing the video {str(path)!r} failed.")
    return path
