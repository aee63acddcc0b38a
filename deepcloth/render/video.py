"""Picture and video files: PNG (``write_png``) and MP4 (``write_video``, OpenCV's VideoWriter,
mp4v) from RGB uint8 arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepcloth.errors import StorageError


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) RGB uint8 image as PNG (the folder is created); returns its path."""
    import cv2

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        ok = cv2.imwrite(str(path), np.ascontiguousarray(np.asarray(image)[..., ::-1]))
    except OSError as err:
        raise StorageError(f"Cannot write the picture {str(path)!r}: {err.strerror or err}.") from err
    if not ok:
        raise StorageError(f"Cannot write the picture {str(path)!r}.")
    return path


def write_video(images, path: str | Path, fps: float = 30.0) -> Path:
    """Write RGB frames (all of one size) to an .mp4 (mp4v) with OpenCV; returns its path."""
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
