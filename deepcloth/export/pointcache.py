"""Vertex point caches: PC2 (Point Cache 2, little-endian) and MDD (big-endian), one (N, 3) block
of float32 positions per frame in the vertex order of the garment's PLY / GLB mesh, so Blender's
Mesh Cache modifier plays them on that mesh.

Layouts, checked against Blender's readers (blender/blender,
``source/blender/modifiers/intern/MOD_meshcache_pc2.cc`` and ``MOD_meshcache_mdd.cc``, 2023+):

- PC2: ``struct PC2Head {char header[12] "POINTCACHE2\\0"; int file_version (1); int verts_tot;
  float start; float sampling; int frame_tot;}`` (32 bytes, read natively on little-endian hosts)
  then ``frame_tot * verts_tot`` float32 xyz; sample ``k`` is read at ``32 + 12 * verts_tot * k``.
  The modifier rejects a header other than "POINTCACHE2", a vertex count other than the mesh's and
  ``frame_tot <= 0``. ``start`` and ``sampling`` are in frames (the 3ds Max PointCache2 spec:
  sample ``k`` is at frame ``start + k * sampling``); Blender's Frame time mode ignores them and
  plays sample ``k`` at scene frame ``frame_start + k``. PC2 holds no frame rate.
- MDD: ``struct MDDHead {int frame_tot; int verts_tot;}`` big-endian, then ``frame_tot`` float32
  times in seconds (used by the Seconds time mode), then ``frame_tot * verts_tot`` float32 xyz,
  sample ``k`` at ``8 + 4 * frame_tot + 12 * verts_tot * k``. Blender's old MDD exporter
  (blender-addons ``io_shape_mdd/export_mdd.py``) wrote one extra rest block before the frames;
  these files do not, as the modifier and ``io_shape_mdd/import_mdd.py`` read exactly ``frame_tot``.

Neither reader changes axes by default (the modifier's forward/up axes are +Y / +Z), so positions
are written as given: deepcloth's frame, +Z up, is Blender's.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError, MissingInputError, StorageError

PC2_MAGIC = b"POINTCACHE2\0"
_PC2_HEAD = struct.Struct("<12siiffi")  # 32 bytes
_MDD_HEAD = struct.Struct(">ii")


def _check_frames(frames, what: str) -> np.ndarray:
    a = np.asarray(frames)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise InputError(f"{what} needs (T >= 1, N >= 1, 3) positions, got shape {a.shape}.")
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise InputError(f"{what} needs real-valued positions, got dtype {a.dtype}.")
    if a.shape[0] * a.shape[1] >= 2**31 or not np.isfinite(a).all() or np.abs(a).max() > 1e30:
        raise InputError(f"{what}: positions are NaN, infinite, too large for float32, or too many for int32 counts.")
    return a


def _write(path, parts: list[bytes | memoryview]) -> Path:
    path = Path(path)
    part = path.with_name(path.name + ".part")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(part, "wb") as fh:
            for p in parts:
                fh.write(p)
        os.replace(part, path)
    except OSError as err:
        part.unlink(missing_ok=True)
        raise StorageError(f"cannot write {path}: {err.strerror or err}.") from err
    return path


def _read(path) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path} does not exist.")
    try:
        return path.read_bytes()
    except OSError as err:
        raise StorageError(f"cannot read {path}: {err.strerror or err}.") from err


def write_pc2(path, frames, *, start_frame: float = 0.0, sample_rate: float = 1.0) -> Path:
    """Write (T, N, 3) ``frames`` as a PC2 file: sample ``k`` at frame ``start_frame + k *
    sample_rate`` (frames between samples; 1.0 is one sample per frame, what Blender's Mesh Cache
    modifier plays in Frame mode). Bad input raises InputError, a failed write StorageError."""
    a = _check_frames(frames, "write_pc2")
    if not (np.isfinite(start_frame) and np.isfinite(sample_rate) and sample_rate > 0):
        raise InputError(f"PC2 start_frame must be finite and sample_rate positive, got {start_frame}, {sample_rate}.")
    t, n = a.shape[:2]
    head = _PC2_HEAD.pack(PC2_MAGIC, 1, n, float(start_frame), float(sample_rate), t)
    return _write(path, [head, memoryview(np.ascontiguousarray(a, dtype="<f4")).cast("B")])


def read_pc2(path) -> tuple[np.ndarray, float, float]:
    """Read a PC2 file: ``(frames (T, N, 3) float32, start_frame, sample_rate)``. A wrong
    signature, version, count or size raises InputError."""
    raw = _read(path)
    if len(raw) < _PC2_HEAD.size:
        raise InputError(f"{path} is too short for a PC2 header ({len(raw)} bytes).")
    magic, version, n, start, rate, t = _PC2_HEAD.unpack_from(raw)
    if magic != PC2_MAGIC or version != 1:
        raise InputError(f"{path} is not a PC2 file (signature {magic!r}, version {version}).")
    if n <= 0 or t <= 0 or len(raw) != _PC2_HEAD.size + 12 * n * t:
        raise InputError(f"{path}: PC2 header says {t} samples of {n} points but the file has {len(raw)} bytes.")
    frames = np.frombuffer(raw, dtype="<f4", offset=_PC2_HEAD.size).reshape(t, n, 3)
    return frames.astype(np.float32), float(start), float(rate)


def write_mdd(path, frames, fps: float) -> Path:
    """Write (T, N, 3) ``frames`` as an MDD file with frame ``k`` at ``k / fps`` seconds. Bad input
    raises InputError, a failed write StorageError."""
    a = _check_frames(frames, "write_mdd")
    if not (np.isscalar(fps) and np.isfinite(fps) and fps > 0):
        raise InputError(f"MDD fps must be a positive finite number, got {fps!r}.")
    t, n = a.shape[:2]
    times = (np.arange(t) / float(fps)).astype(">f4")
    pos = np.ascontiguousarray(a, dtype=">f4")
    return _write(path, [_MDD_HEAD.pack(t, n), times.tobytes(), memoryview(pos).cast("B")])


def read_mdd(path) -> tuple[np.ndarray, np.ndarray]:
    """Read an MDD file: ``(frames (T, N, 3) float32, times (T,) float32 seconds)``. Counts that do
    not match the file's size raise InputError."""
    raw = _read(path)
    if len(raw) < _MDD_HEAD.size:
        raise InputError(f"{path} is too short for an MDD header ({len(raw)} bytes).")
    t, n = _MDD_HEAD.unpack_from(raw)
    if n <= 0 or t <= 0 or len(raw) != _MDD_HEAD.size + 4 * t + 12 * n * t:
        raise InputError(f"{path}: MDD header says {t} frames of {n} points but the file has {len(raw)} bytes.")
    times = np.frombuffer(raw, dtype=">f4", count=t, offset=_MDD_HEAD.size)
    frames = np.frombuffer(raw, dtype=">f4", offset=_MDD_HEAD.size + 4 * t).reshape(t, n, 3)
    return frames.astype(np.float32), times.astype(np.float32)
