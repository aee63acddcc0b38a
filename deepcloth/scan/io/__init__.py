"""The scan front door: read a user's scan into one validated :class:`Scan`.

Every byte of a user file is parsed and checked here, in Python and numpy, before any native
library (open3d, pymeshlab, pycolmap) sees it: a crafted or broken file ends in an
:class:`~deepcloth.errors.InputError` (or :class:`~deepcloth.errors.MissingInputError`) whose
message is one sentence naming the file and the problem, never in a crash of native code.

Accepted inputs (see docs/formats.md): meshes ``.ply .obj .stl .off .glb``, point clouds ``.ply``
(no faces) ``.pcd .xyz``, and a COLMAP workspace folder (``dense/fused.ply`` if present, else the
sparse model) or a sparse model folder such as ``sparse/0``.

This module dispatches on the file (:func:`read_scan`) and writes meshes (:func:`write_mesh`); one
module per format family does the reading: ``ply``, ``obj``, ``stl_off``, ``glb``, ``points`` (PCD,
XYZ) and ``colmap``, all ending in the shared validation of ``common`` (the :class:`Scan` type, the
limits, :func:`~deepcloth.scan.io.common.finish`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepcloth.errors import InputError, MissingInputError, StorageError
from deepcloth.scan.io.colmap import read_colmap, workspace_files
from deepcloth.scan.io.common import (
    MAX_DIAGONAL,
    MAX_FACES,
    MAX_FILE_BYTES,
    MAX_POLYGON,
    MAX_SCAN_BYTES,
    MAX_VERTICES,
    MIN_DIAGONAL,
    Scan,
)
from deepcloth.scan.io.glb import read_glb
from deepcloth.scan.io.obj import read_obj
from deepcloth.scan.io.ply import parse_ply_header, read_ply
from deepcloth.scan.io.points import read_pcd, read_xyz
from deepcloth.scan.io.stl_off import read_off, read_stl

__all__ = [
    "MAX_DIAGONAL",
    "MAX_FACES",
    "MAX_FILE_BYTES",
    "MAX_POLYGON",
    "MAX_SCAN_BYTES",
    "MAX_VERTICES",
    "MESH_SUFFIXES",
    "MIN_DIAGONAL",
    "POINT_SUFFIXES",
    "SUFFIXES",
    "Scan",
    "parse_ply_header",
    "read_scan",
    "write_mesh",
]

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb")
POINT_SUFFIXES = (".pcd", ".xyz", ".xyzn", ".xyzrgb")
SUFFIXES = MESH_SUFFIXES + POINT_SUFFIXES

_READERS = {
    ".ply": read_ply,
    ".obj": read_obj,
    ".stl": read_stl,
    ".off": read_off,
    ".glb": read_glb,
    ".pcd": read_pcd,
    ".xyz": read_xyz,
    ".xyzn": read_xyz,
    ".xyzrgb": read_xyz,
}
"""File suffix (lower case) -> reader of the file's bytes."""


def check_scan_file(path: Path) -> Path:
    """The cheap checks of a scan file before anything reads it: a regular file with a known
    suffix, not empty, not above ``MAX_FILE_BYTES`` (InputError otherwise)."""
    if not path.is_file():
        raise InputError(f"Scan {path} is not a regular file.")
    if path.suffix.lower() not in SUFFIXES:
        raise InputError(
            f"Scan {path} has the unknown extension '{path.suffix}' "
            f"(accepted: {', '.join(SUFFIXES)} or a COLMAP folder)."
        )
    size = path.stat().st_size
    if size == 0:
        raise InputError(f"Scan {path} is empty (0 bytes).")
    if size > MAX_FILE_BYTES:
        raise InputError(f"Scan {path} is {size / 1024**3:.1f} GiB, above the {MAX_FILE_BYTES // 1024**3} GiB limit.")
    return path


def scan_files(path: str | Path) -> list[Path]:
    """The files ``read_scan`` will read for ``path`` (a scan file, or the files of a COLMAP
    workspace), checked cheaply first, so that a wrong path fails fast and nothing else is read."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"Scan {path} does not exist.")
    if path.is_dir():
        return workspace_files(path)
    return [check_scan_file(path)]


def read_scan(path: str | Path) -> Scan:
    """Read and validate a scan file (or COLMAP folder); raise InputError/MissingInputError."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"Scan {path} does not exist.")
    if path.is_dir():
        return read_colmap(path)
    suffix = check_scan_file(path).suffix.lower()
    try:
        data = path.read_bytes()
    except OSError as err:
        raise StorageError(f"Cannot read scan {path}: {err.strerror or err}.") from err
    return _READERS[suffix](data, path)


def write_mesh(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> Path:
    """Write a triangle mesh as binary little-endian PLY (via trimesh); colours in [0, 1]."""
    import trimesh

    path = Path(path)
    kwargs = {}
    if normals is not None:
        kwargs["vertex_normals"] = np.asarray(normals, dtype=np.float64)
    if colors is not None:
        rgb = np.clip(np.round(np.asarray(colors, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        kwargs["vertex_colors"] = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(
        np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False, **kwargs
    )
    try:
        blob = mesh.export(file_type="ply", encoding="binary", include_attributes=False)
        path.write_bytes(blob)
    except OSError as err:
        raise StorageError(f"Cannot write mesh {path}: {err.strerror or err}.") from err
    return path
