"""Pictures of the training data: contact sheets of garments and bodies, frame sequences for videos.

Drawn by the one renderer (``deepcloth.render.offscreen``: open3d ray casting, orthographic, Lambert
shading), so it works headless on any machine. A mesh list is ``[(vertices (N, 3), faces (F, 3),
rgb)]``; views are the names of ``offscreen.VIEWS`` ('front', 'front34', 'side', 'back', ...).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepcloth.render.offscreen import VIEWS, MeshView, render_array, view_frame
from deepcloth.render.video import write_png


def _scene(meshes):
    return [(MeshView(np.asarray(v), np.asarray(f)), rgb) for v, f, rgb in meshes]


def render(
    meshes, size: int = 320, view: str = "front", frame: tuple[np.ndarray, float] | None = None, title: str = ""
) -> np.ndarray:
    """RGB image (size, size, 3) uint8 of ``meshes`` seen from ``view``, tightly framed (or in
    ``frame``, ``offscreen.view_frame``, e.g. one window for every frame of a video), with an
    optional title in the top left corner."""
    import cv2

    direction = VIEWS[view]
    if frame is None:
        frame = view_frame([v for v, _, _ in meshes], direction)
    img = render_array(_scene(meshes), direction, size, frame=frame)
    if title:
        cv2.putText(img, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def contact_sheet(items, path: str | Path, cols: int = 5, view: str = "front", cell: int = 300) -> Path:
    """A grid of pictures written as PNG; ``items`` [(title, meshes)] with meshes as in ``render``."""
    n = len(items)
    cols = max(1, min(cols, n))
    rows = int(np.ceil(n / cols))
    sheet = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    for i, (title, meshes) in enumerate(items):
        r, c = divmod(i, cols)
        sheet[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell] = render(meshes, cell, view, title=title)
    return write_png(path, sheet)


def render_frames(frames, size: int = 480, view: str = "front34", titles=None) -> list[np.ndarray]:
    """RGB images of a list of mesh lists, all framed by one window (for a video)."""
    frame = view_frame([v for meshes in frames for v, _, _ in meshes], VIEWS[view])
    return [
        render(meshes, size, view, frame=frame, title=titles[i] if titles else "") for i, meshes in enumerate(frames)
    ]
