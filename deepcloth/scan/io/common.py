"""What every scan reader shares: the :class:`Scan` type, the limits a user file must stay within
and the final validation (:func:`finish`) every format ends in, plus small parsing helpers."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError

MAX_VERTICES = 50_000_000
"""More vertices than this is refused (no scan of one person needs it)."""
MAX_FACES = 100_000_000
"""More faces than this is refused."""
MAX_FILE_BYTES = 8 * 1024**3
"""Files above 8 GiB are refused before reading."""
MAX_POLYGON = 1024
"""A face (polygon) with more corners than this is treated as corrupt."""
MIN_DIAGONAL = 1e-3
"""Bounding-box diagonal below this (in file units) cannot be a person in any plausible unit (1 mm)."""
MAX_DIAGONAL = 1e6
"""Bounding-box diagonal above this (in file units) cannot be a person in any plausible unit
(1 km even when read as millimetres)."""

MAX_HEADER = 1 << 20
"""PLY and PCD headers must end within their first MiB."""

MAX_SCAN_BYTES = 6 * 1024**3
"""The memory (6 GiB) the arrays of one scan may take while it is read, estimated from the counts a
header declares before anything is allocated (:func:`check_declared`): ``BYTES_PER_VERTEX`` per
vertex and ``BYTES_PER_FACE`` per triangle. 5 M vertices and 10 M faces need about 0.8 GiB."""
BYTES_PER_VERTEX = 72
"""float64 positions, normals and colours of one vertex."""
BYTES_PER_FACE = 48
"""int64 corners of one triangle, plus the triangulation's copy."""


@dataclass
class Scan:
    """A validated scan in the user's own frame and units (nothing is converted here)."""

    vertices: np.ndarray
    """(N, 3) float64 positions, finite."""
    faces: np.ndarray
    """(F, 3) int64 triangle indices into ``vertices``; shape (0, 3) for a point cloud."""
    kind: str
    """``"mesh"`` (has faces) or ``"points"`` (a point cloud)."""
    source: Path
    """The file or folder it was read from."""
    format: str
    """``ply``, ``obj``, ``stl``, ``off``, ``glb``, ``pcd``, ``xyz`` or ``colmap``."""
    colors: np.ndarray | None = None
    """(N, 3) float64 vertex colours in [0, 1], or None."""
    normals: np.ndarray | None = None
    """(N, 3) float64 vertex normals (as stored in the file, not renormalised), or None."""
    notes: dict = field(default_factory=dict)
    """What reading dropped or decided, e.g. ``{"degenerate_faces_dropped": 3}``."""

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))


# ----------------------------------------------------------------------------------------------
# common validation


def finish(path: Path, fmt: str, vertices, faces=None, colors=None, normals=None, notes: dict | None = None) -> Scan:
    """Checks shared by every format; builds the Scan."""
    notes = dict(notes or {})
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"Scan {path} does not hold 3D vertex positions.")
    n = len(v)
    if n == 0:
        raise InputError(f"Scan {path} holds no vertices.")
    if n > MAX_VERTICES:
        raise InputError(f"Scan {path} has {n:,} vertices, above the limit of {MAX_VERTICES:,}.")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"Scan {path} has {int(bad.sum()):,} vertices with NaN or infinite coordinates (first: vertex {first})."
        )
    f = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces)
    if f.size == 0:
        f = np.zeros((0, 3), np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"Scan {path} has faces that are not triangles after triangulation.")
    if len(f) > MAX_FACES:
        raise InputError(f"Scan {path} has {len(f):,} faces, above the limit of {MAX_FACES:,}.")
    if len(f):
        if f.dtype.kind not in "iuf":
            raise InputError(f"Scan {path} has face indices that are not numbers.")
        if f.dtype.kind == "f":
            if not np.isfinite(f).all() or (f != np.round(f)).any():
                raise InputError(f"Scan {path} has face indices that are not whole numbers.")
        # range checks in the indices' own type, before any cast (1e300 must not wrap to a negative)
        if f.min() < 0:
            row = int(np.flatnonzero((f < 0).any(axis=1))[0])
            raise InputError(f"Scan {path} has a negative vertex index in face {row}.")
        if f.max() >= n:
            row = int(np.flatnonzero((f >= n).any(axis=1))[0])
            raise InputError(
                f"Scan {path} has face {row} referring to vertex {index_text(f[row].max())} "
                f"but only {n:,} vertices exist."
            )
        f = f.astype(np.int64)
        degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
        if degenerate.any():
            notes["degenerate_faces_dropped"] = int(degenerate.sum())
            f = f[~degenerate]
    c = None
    if colors is not None:
        c = np.asarray(colors, dtype=np.float64)
        if c.shape != (n, 3) or not np.isfinite(c).all():
            notes["colors_ignored"] = "malformed"
            c = None
        else:
            c = np.clip(c, 0.0, 1.0)
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != (n, 3) or not np.isfinite(nrm).all():
            notes["normals_ignored"] = "malformed or non-finite"
            nrm = None
    if len(f) and f.size:
        used = np.unique(f)
        ext_pts = v[used]
    else:
        ext_pts = v
    with np.errstate(over="ignore", invalid="ignore"):
        diag = float(np.linalg.norm(ext_pts.max(axis=0) - ext_pts.min(axis=0)))
    if diag < MIN_DIAGONAL:
        raise InputError(
            f"Scan {path} is {diag:.3g} units across, too small to be a person in any unit (m, dm, cm, mm)."
        )
    if not diag <= MAX_DIAGONAL:
        raise InputError(
            f"Scan {path} is {diag:.3g} units across, too large to be a person in any unit (m, dm, cm, mm)."
        )
    kind = "mesh" if len(f) else "points"
    if faces is not None and np.asarray(faces).size and not len(f):
        notes["all_faces_degenerate"] = True
    return Scan(vertices=v, faces=f, kind=kind, source=path, format=fmt, colors=c, normals=nrm, notes=notes)


def check_declared(path: Path, what: str, count: int, limit: int, room: int | None = None, each: int = 1) -> None:
    """Refuse a count a header declares before anything is allocated for it: above ``limit``, or
    more than ``room`` bytes of the file can hold at ``each`` bytes per item at least."""
    if count > limit:
        raise InputError(f"Scan {path} declares {count:,} {what}, above the limit of {limit:,}.")
    if room is not None and count * each > room:
        raise InputError(
            f"Scan {path} declares {count:,} {what} but its {room:,} bytes of data can hold at most "
            f"{room // max(each, 1):,}."
        )


def check_memory(path: Path, n_vertices: int, n_faces: int) -> None:
    """Refuse declared counts whose arrays would not fit in :data:`MAX_SCAN_BYTES`."""
    need = n_vertices * BYTES_PER_VERTEX + n_faces * BYTES_PER_FACE
    if need > MAX_SCAN_BYTES:
        raise InputError(
            f"Scan {path} declares {n_vertices:,} vertices and {n_faces:,} faces, which need about "
            f"{need / 1024**3:.1f} GiB to read, above the limit of {MAX_SCAN_BYTES // 1024**3} GiB."
        )


def is_count(tok: str) -> bool:
    """A non-negative decimal integer written with ASCII digits only (``str.isdigit`` accepts '²')."""
    return tok.isascii() and tok.isdigit()


def triangulate(polys: list[list[int]], path: Path) -> np.ndarray:
    """Fan-triangulate polygons given as index lists (each already checked to have >= 3 corners)."""
    tris: list[tuple[int, int, int]] = []
    for p in polys:
        a = p[0]
        for i in range(1, len(p) - 1):
            tris.append((a, p[i], p[i + 1]))
    if not tris:
        return np.zeros((0, 3), np.int64)
    # ints stay int64, floats stay float64 (finish checks they are whole); beyond int64 is refused
    arr = np.asarray(tris)
    if arr.dtype.kind not in "iuf":
        raise InputError(f"Scan {path} has face indices beyond the 64-bit integer range.")
    return arr.reshape(-1, 3)


def index_text(x) -> str:
    """A vertex index for a message: exact when it is whole and below 1e15, else in short form."""
    if np.asarray(x).dtype.kind != "f":
        return str(int(x))
    return f"{float(x):.0f}" if abs(float(x)) < 1e15 else f"{float(x):.3g}"


def fan(faces_fixed: np.ndarray) -> np.ndarray:
    """Fan-triangulate an (F, k) array of k-gons."""
    k = faces_fixed.shape[1]
    if len(faces_fixed) == 0 or k < 3:
        return np.zeros((0, 3), faces_fixed.dtype)
    if k == 3:
        return faces_fixed
    parts = [faces_fixed[:, [0, i, i + 1]] for i in range(1, k - 1)]
    return np.stack(parts, axis=1).reshape(-1, 3)


def is_text(data: bytes) -> bool:
    return b"\x00" not in data[:65536]


def floats(tokens: list[str], path: Path, what: str) -> np.ndarray:
    try:
        return np.asarray(tokens, dtype=np.float64)
    except ValueError:
        bad = next((t for t in tokens if not is_number(t)), "?")
        raise InputError(f"Scan {path} has a non-numeric value '{bad[:20]}' in its {what}.") from None


def is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False
