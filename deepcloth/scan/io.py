"""The scan front door: read a user's scan into one validated :class:`Scan`.

Every byte of a user file is parsed and checked here, in Python and numpy, before any native
library (open3d, pymeshlab, pycolmap) sees it: a crafted or broken file ends in an
:class:`~deepcloth.errors.InputError` (or :class:`~deepcloth.errors.MissingInputError`) whose
message is one sentence naming the file and the problem, never in a crash of native code.

Accepted inputs (see docs/formats.md): meshes ``.ply .obj .stl .off .glb``, point clouds ``.ply``
(no faces) ``.pcd .xyz``, and a COLMAP workspace folder (``dense/fused.ply`` if present, else the
sparse model) or a sparse model folder such as ``sparse/0``.
"""
from __future__ import annotations

import io as _io
import json
import re
import shutil
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError, MissingInputError, StorageError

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

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb")
POINT_SUFFIXES = (".pcd", ".xyz", ".xyzn", ".xyzrgb")
SUFFIXES = MESH_SUFFIXES + POINT_SUFFIXES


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
# entry point


def read_scan(path: str | Path) -> Scan:
    """Read and validate a scan file (or COLMAP folder); raise InputError/MissingInputError."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"Scan {path} does not exist.")
    if path.is_dir():
        return _read_colmap(path)
    if not path.is_file():
        raise InputError(f"Scan {path} is not a regular file.")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(
            f"Scan {path} has the unknown extension '{path.suffix}' "
            f"(accepted: {', '.join(SUFFIXES)} or a COLMAP folder)."
        )
    size = path.stat().st_size
    if size == 0:
        raise InputError(f"Scan {path} is empty (0 bytes).")
    if size > MAX_FILE_BYTES:
        raise InputError(f"Scan {path} is {size / 1024**3:.1f} GiB, above the {MAX_FILE_BYTES // 1024**3} GiB limit.")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise StorageError(f"Cannot read scan {path}: {err.strerror or err}.") from err
    reader = {
        ".ply": _read_ply,
        ".obj": _read_obj,
        ".stl": _read_stl,
        ".off": _read_off,
        ".glb": _read_glb,
        ".pcd": _read_pcd,
        ".xyz": _read_xyz,
        ".xyzn": _read_xyz,
        ".xyzrgb": _read_xyz,
    }[suffix]
    return reader(data, path)


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray,
               normals: np.ndarray | None = None, colors: np.ndarray | None = None) -> Path:
    """Write a triangle mesh as binary little-endian PLY (via trimesh); colours in [0, 1]."""
    import trimesh

    path = Path(path)
    kwargs = {}
    if normals is not None:
        kwargs["vertex_normals"] = np.asarray(normals, dtype=np.float64)
    if colors is not None:
        rgb = np.clip(np.round(np.asarray(colors, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        kwargs["vertex_colors"] = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64),
                           process=False, **kwargs)
    try:
        blob = mesh.export(file_type="ply", encoding="binary", include_attributes=False)
        path.write_bytes(blob)
    except OSError as err:
        raise StorageError(f"Cannot write mesh {path}: {err.strerror or err}.") from err
    return path


# ----------------------------------------------------------------------------------------------
# common validation


def _finish(path: Path, fmt: str, vertices, faces=None, colors=None, normals=None,
            notes: dict | None = None) -> Scan:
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
        if f.dtype.kind == "f":
            if not np.isfinite(f).all() or (f != np.round(f)).any():
                raise InputError(f"Scan {path} has face indices that are not whole numbers.")
        f = f.astype(np.int64)
        lo, hi = int(f.min()), int(f.max())
        if lo < 0:
            row = int(np.flatnonzero((f < 0).any(axis=1))[0])
            raise InputError(f"Scan {path} has a negative vertex index in face {row}.")
        if hi >= n:
            row = int(np.flatnonzero((f >= n).any(axis=1))[0])
            raise InputError(
                f"Scan {path} has face {row} referring to vertex {int(f[row].max())} but only {n:,} vertices exist."
            )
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


def _triangulate(polys: list[list[int]], path: Path) -> np.ndarray:
    """Fan-triangulate polygons given as index lists (each already checked to have >= 3 corners)."""
    tris: list[tuple[int, int, int]] = []
    for p in polys:
        a = p[0]
        for i in range(1, len(p) - 1):
            tris.append((a, p[i], p[i + 1]))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _fan(faces_fixed: np.ndarray) -> np.ndarray:
    """Fan-triangulate an (F, k) array of k-gons."""
    k = faces_fixed.shape[1]
    if k == 3:
        return faces_fixed
    parts = [faces_fixed[:, [0, i, i + 1]] for i in range(1, k - 1)]
    return np.stack(parts, axis=1).reshape(-1, 3)


def _is_text(data: bytes) -> bool:
    return b"\x00" not in data[:65536]


def _floats(tokens: list[str], path: Path, what: str) -> np.ndarray:
    try:
        return np.asarray(tokens, dtype=np.float64)
    except ValueError:
        bad = next((t for t in tokens if not _is_number(t)), "?")
        raise InputError(f"Scan {path} has a non-numeric value '{bad[:20]}' in its {what}.") from None


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


# ----------------------------------------------------------------------------------------------
# PLY (own strict reader: ascii, binary little and big endian)

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_MAX_HEADER = 1 << 20


@dataclass
class _PlyProp:
    name: str
    dtype: str            # numpy code of the value (items for lists)
    count_dtype: str | None = None   # numpy code of the list count, None for scalars


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[_PlyProp] = field(default_factory=list)


def parse_ply_header(data: bytes, path: Path) -> tuple[str, list[_PlyElement], int]:
    """Parse a PLY header; return (format, elements, byte offset of the body)."""
    if not data.startswith(b"ply"):
        raise InputError(f"Scan {path} is not a PLY file (it does not start with 'ply').")
    end = data.find(b"end_header", 0, _MAX_HEADER)
    if end < 0:
        raise InputError(f"Scan {path} has no 'end_header' line in its first {_MAX_HEADER // 1024} KiB.")
    body = end + len(b"end_header")
    if data[body:body + 2] == b"\r\n":
        body += 2
    elif data[body:body + 1] in (b"\n", b"\r"):
        body += 1
    elif body != len(data):
        raise InputError(f"Scan {path} has a malformed 'end_header' line.")
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise InputError(f"Scan {path} has non-ASCII bytes in its PLY header.") from None
    fmt = None
    elements: list[_PlyElement] = []
    for lineno, raw in enumerate(header.splitlines()[1:], start=2):
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        key = tok[0]
        if key == "format":
            if len(tok) != 3 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(f"Scan {path} has an unknown PLY format line '{raw.strip()[:60]}'.")
            fmt = tok[1]
        elif key == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise InputError(f"Scan {path} has a malformed PLY element line {lineno}: '{raw.strip()[:60]}'.")
            elements.append(_PlyElement(tok[1], int(tok[2])))
        elif key == "property":
            if not elements:
                raise InputError(f"Scan {path} declares a PLY property before any element (line {lineno}).")
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES or _PLY_TYPES[tok[2]][0] == "f":
                    raise InputError(f"Scan {path} has a PLY list property with bad types on line {lineno}.")
                elements[-1].props.append(_PlyProp(tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1].props.append(_PlyProp(tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise InputError(f"Scan {path} has a malformed PLY property line {lineno}: '{raw.strip()[:60]}'.")
        else:
            raise InputError(f"Scan {path} has an unknown PLY header line {lineno}: '{raw.strip()[:60]}'.")
    if fmt is None:
        raise InputError(f"Scan {path} has no 'format' line in its PLY header.")
    for el in elements:
        if not el.props:
            raise InputError(f"Scan {path} declares PLY element '{el.name}' without properties.")
    return fmt, elements, body


def _read_ply(data: bytes, path: Path) -> Scan:
    fmt, elements, body_at = parse_ply_header(data, path)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise InputError(f"Scan {path} has no 'vertex' element in its PLY header.")
    vert_el = elements[names.index("vertex")]
    if vert_el.count == 0:
        raise InputError(f"Scan {path} declares 0 vertices.")
    if vert_el.count > MAX_VERTICES:
        raise InputError(f"Scan {path} declares {vert_el.count:,} vertices, above the limit of {MAX_VERTICES:,}.")
    for el in elements:
        if el.name == "face" and el.count > MAX_FACES:
            raise InputError(f"Scan {path} declares {el.count:,} faces, above the limit of {MAX_FACES:,}.")
    body = memoryview(data)[body_at:]
    nbody = len(body)
    if nbody == 0:
        raise InputError(f"Scan {path} is a header-only PLY: it declares {vert_el.count:,} vertices but holds no data.")
    # reject absurd counts before allocating anything
    need = 0
    for el in elements:
        if fmt == "ascii":
            need += el.count * 2 * len(el.props)
        else:
            need += el.count * sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in el.props)
    if need > nbody + 1:
        raise InputError(
            f"Scan {path} is truncated or its header is wrong: the declared elements need at least "
            f"{need:,} bytes but the body holds {nbody:,}."
        )
    if fmt == "ascii":
        try:
            text = bytes(body).decode("ascii")
        except UnicodeDecodeError:
            raise InputError(f"Scan {path} declares ASCII PLY but its body holds non-ASCII bytes.") from None
        tables = _ply_ascii(text.split(), elements, path)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        tables = _ply_binary(body, elements, order, path)
    # only scalar vertex properties carry positions, normals and colours
    scalar = {p.name for p in vert_el.props if p.count_dtype is None}
    vt = {k: val for k, val in tables["vertex"].items() if k in scalar}
    for axis in ("x", "y", "z"):
        if axis not in vt:
            raise InputError(f"Scan {path} has no '{axis}' property on its PLY vertices.")
    v = np.stack([np.asarray(vt[a], np.float64) for a in ("x", "y", "z")], axis=1)
    normals = None
    if all(k in vt for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vt[k], np.float64) for k in ("nx", "ny", "nz")], axis=1)
    colors = None
    for keys in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(k in vt for k in keys):
            raw = [vt[k] for k in keys]
            c = np.stack([np.asarray(x, np.float64) for x in raw], axis=1)
            if np.asarray(raw[0]).dtype.kind in "iu" or (c.size and c.max() > 1.0):
                c = c / 255.0
            colors = c
            break
    faces = None
    notes: dict = {}
    if "face" in tables and tables["face"]:
        ft = tables["face"]
        key = "vertex_indices" if "vertex_indices" in ft else ("vertex_index" if "vertex_index" in ft else None)
        if key is None:
            raise InputError(f"Scan {path} has a PLY face element without a 'vertex_indices' list.")
        faces = ft[key]
    other = [e.name for e in elements if e.name not in ("vertex", "face")]
    if other:
        notes["ignored_elements"] = other
    return _finish(path, "ply", v, faces, colors, normals, notes)


def _ply_check_counts(counts: np.ndarray, el: _PlyElement, prop: _PlyProp, path: Path) -> None:
    if counts.size == 0:
        return
    if el.name == "face" and prop.name in ("vertex_indices", "vertex_index"):
        bad = (counts < 3) | (counts > MAX_POLYGON)
    else:
        bad = (counts < 0) | (counts > 1 << 16)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"Scan {path} has a bad list length {int(counts[row])} in PLY {el.name} {row} (property '{prop.name}')."
        )


def _ply_ascii(tokens: list[str], elements: list[_PlyElement], path: Path) -> dict[str, dict]:
    pos = 0
    out: dict[str, dict] = {}
    nt = len(tokens)
    for el in elements:
        keep = el.name in ("vertex", "face")
        if all(p.count_dtype is None for p in el.props):
            k = len(el.props)
            if pos + el.count * k > nt:
                raise InputError(
                    f"Scan {path} is truncated: its ASCII PLY body ends inside the '{el.name}' element."
                )
            if keep:
                arr = _floats(tokens[pos:pos + el.count * k], path, f"PLY {el.name} data").reshape(el.count, k)
                out[el.name] = {p.name: _cast_ascii(arr[:, i], p, path, el) for i, p in enumerate(el.props)}
            pos += el.count * k
            continue
        # elements with lists: try the fixed-length fast path, else walk row by row
        row_len = _ascii_fixed_row(tokens, pos, el, path)
        table = None
        if row_len is not None and pos + el.count * row_len <= nt:
            arr = _floats(tokens[pos:pos + el.count * row_len], path, f"PLY {el.name} data").reshape(el.count, row_len)
            table, ok = _ascii_fixed_table(arr, el, path)
            if ok:
                pos += el.count * row_len
            else:
                table = None
        if table is None:
            table, pos = _ascii_walk(tokens, pos, el, path)
        if keep:
            out[el.name] = table
    return out


def _cast_ascii(col: np.ndarray, p: _PlyProp, path: Path, el: _PlyElement) -> np.ndarray:
    if np.dtype(p.dtype).kind in "iu":
        if (col != np.round(col)).any():
            raise InputError(f"Scan {path} has a non-integer value for integer property '{p.name}' of PLY {el.name}.")
        info = np.iinfo(np.dtype(p.dtype))
        if col.size and (col.min() < info.min or col.max() > info.max):
            raise InputError(f"Scan {path} has an out-of-range value for property '{p.name}' of PLY {el.name}.")
        return col.astype(p.dtype)
    return col


def _ascii_fixed_row(tokens, pos, el, path) -> int | None:
    n = 0
    for p in el.props:
        if p.count_dtype is None:
            n += 1
        else:
            if pos + n >= len(tokens):
                return None
            try:
                c = int(float(tokens[pos + n]))
            except ValueError:
                raise InputError(f"Scan {path} has a non-numeric list length in PLY {el.name} 0.") from None
            if c < 0 or c > MAX_POLYGON * 64:
                return None
            n += 1 + c
    return n


def _ascii_fixed_table(arr: np.ndarray, el: _PlyElement, path: Path):
    table = {}
    col = 0
    for p in el.props:
        if p.count_dtype is None:
            table[p.name] = _cast_ascii(arr[:, col], p, path, el)
            col += 1
        else:
            counts = arr[:, col]
            c0 = int(counts[0]) if len(counts) else 0
            if (counts != c0).any():
                return None, False
            _ply_check_counts(counts.astype(np.int64), el, p, path)
            items = arr[:, col + 1: col + 1 + c0]
            if np.dtype(p.dtype).kind in "iu" and (items != np.round(items)).any():
                raise InputError(f"Scan {path} has non-integer list items in PLY {el.name} property '{p.name}'.")
            if el.name == "face" and p.name in ("vertex_indices", "vertex_index"):
                table[p.name] = _fan(items)
            else:
                table[p.name] = items
            col += 1 + c0
    return table, True


def _ascii_walk(tokens, pos, el, path):
    nt = len(tokens)
    scal: dict[str, list] = {p.name: [] for p in el.props if p.count_dtype is None}
    polys: dict[str, list] = {p.name: [] for p in el.props if p.count_dtype is not None}
    try:
        for row in range(el.count):
            for p in el.props:
                if pos >= nt:
                    raise InputError(f"Scan {path} is truncated: its ASCII PLY body ends inside {el.name} {row}.")
                if p.count_dtype is None:
                    scal[p.name].append(float(tokens[pos]))
                    pos += 1
                else:
                    c = float(tokens[pos])
                    if c != int(c):
                        raise InputError(f"Scan {path} has a non-integer list length in PLY {el.name} {row}.")
                    c = int(c)
                    _ply_check_counts(np.array([c]), el, p, path)
                    if pos + 1 + c > nt:
                        raise InputError(f"Scan {path} is truncated: its ASCII PLY body ends inside {el.name} {row}.")
                    items = [float(t) for t in tokens[pos + 1: pos + 1 + c]]
                    if any(x != int(x) for x in items) and np.dtype(p.dtype).kind in "iu":
                        raise InputError(f"Scan {path} has non-integer list items in PLY {el.name} {row}.")
                    polys[p.name].append([int(x) for x in items] if np.dtype(p.dtype).kind in "iu" else items)
                    pos += 1 + c
    except ValueError:
        raise InputError(f"Scan {path} has a non-numeric value in its PLY {el.name} data.") from None
    table = {k: np.asarray(v, np.float64) for k, v in scal.items()}
    for k, v in polys.items():
        if el.name == "face" and k in ("vertex_indices", "vertex_index"):
            table[k] = _triangulate(v, path)
        else:
            table[k] = v
    return table, pos


def _ply_binary(body: memoryview, elements: list[_PlyElement], order: str, path: Path) -> dict[str, dict]:
    pos = 0
    nbody = len(body)
    out: dict[str, dict] = {}
    for el in elements:
        keep = el.name in ("vertex", "face")
        if all(p.count_dtype is None for p in el.props):
            dt = np.dtype([(f"p{i}", order + p.dtype) for i, p in enumerate(el.props)])
            nbytes = el.count * dt.itemsize
            if pos + nbytes > nbody:
                raise InputError(
                    f"Scan {path} is truncated: its '{el.name}' element needs {nbytes:,} bytes but only "
                    f"{max(nbody - pos, 0):,} remain."
                )
            if keep:
                arr = np.frombuffer(body, dtype=dt, count=el.count, offset=pos)
                out[el.name] = {p.name: arr[f"p{i}"].astype(p.dtype) for i, p in enumerate(el.props)}
            pos += nbytes
            continue
        table, pos = _ply_binary_lists(body, pos, el, order, path)
        if keep:
            out[el.name] = table
    return out


def _ply_binary_lists(body: memoryview, pos: int, el: _PlyElement, order: str, path: Path):
    nbody = len(body)
    if el.count == 0:
        return {}, pos
    # fast path: every row has the same list lengths as the first row
    fields = []
    p0 = pos
    fixed = True
    for i, p in enumerate(el.props):
        if p.count_dtype is None:
            fields.append((f"p{i}", order + p.dtype))
            p0 += np.dtype(p.dtype).itemsize
        else:
            cs = np.dtype(p.count_dtype).itemsize
            if p0 + cs > nbody:
                raise InputError(f"Scan {path} is truncated: its body ends inside PLY {el.name} 0.")
            c = int(np.frombuffer(body, order + p.count_dtype, 1, p0)[0])
            _ply_check_counts(np.array([c]), el, p, path)
            fields.append((f"c{i}", order + p.count_dtype))
            if c:
                fields.append((f"p{i}", order + p.dtype, (c,)))
            p0 += cs + c * np.dtype(p.dtype).itemsize
    dt = np.dtype(fields)
    if pos + el.count * dt.itemsize <= nbody:
        arr = np.frombuffer(body, dtype=dt, count=el.count, offset=pos)
        table = {}
        for i, p in enumerate(el.props):
            if p.count_dtype is None:
                table[p.name] = arr[f"p{i}"].astype(p.dtype)
            else:
                counts = arr[f"c{i}"].astype(np.int64)
                if (counts != counts[0]).any():
                    fixed = False
                    break
                items = arr[f"p{i}"].astype(np.int64 if np.dtype(p.dtype).kind in "iu" else np.float64)
                items = items.reshape(el.count, -1)
                table[p.name] = _fan(items) if el.name == "face" and p.name in ("vertex_indices", "vertex_index") else items
        if fixed:
            return table, pos + el.count * dt.itemsize
    # slow path: walk row by row (variable-length lists, e.g. mixed triangles and quads)
    scal: dict[str, list] = {p.name: [] for p in el.props if p.count_dtype is None}
    polys: dict[str, list] = {p.name: [] for p in el.props if p.count_dtype is not None}
    fmts = {p.name: (order + struct_code(p.dtype), np.dtype(p.dtype).itemsize) for p in el.props}
    cfmts = {p.name: (order + struct_code(p.count_dtype), np.dtype(p.count_dtype).itemsize)
             for p in el.props if p.count_dtype is not None}
    for row in range(el.count):
        for p in el.props:
            if p.count_dtype is None:
                f, s = fmts[p.name]
                if pos + s > nbody:
                    raise InputError(f"Scan {path} is truncated: its body ends inside PLY {el.name} {row}.")
                scal[p.name].append(struct.unpack_from(f, body, pos)[0])
                pos += s
            else:
                cf, cs = cfmts[p.name]
                if pos + cs > nbody:
                    raise InputError(f"Scan {path} is truncated: its body ends inside PLY {el.name} {row}.")
                c = struct.unpack_from(cf, body, pos)[0]
                pos += cs
                if c < 0 or c > 1 << 16 or (
                    el.name == "face" and p.name in ("vertex_indices", "vertex_index") and (c < 3 or c > MAX_POLYGON)
                ):
                    raise InputError(
                        f"Scan {path} has a bad list length {c} in PLY {el.name} {row} (property '{p.name}')."
                    )
                f, s = fmts[p.name]
                if pos + c * s > nbody:
                    raise InputError(f"Scan {path} is truncated: its body ends inside PLY {el.name} {row}.")
                polys[p.name].append(list(struct.unpack_from(order + f"{c}" + f[1:], body, pos)))
                pos += c * s
    table = {k: np.asarray(v) for k, v in scal.items()}
    for k, v in polys.items():
        if el.name == "face" and k in ("vertex_indices", "vertex_index"):
            table[k] = _triangulate(v, path)
        else:
            table[k] = v
    return table, pos


def struct_code(np_code: str) -> str:
    return {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}[np_code]


# ----------------------------------------------------------------------------------------------
# OBJ


def _read_obj(data: bytes, path: Path) -> Scan:
    if not _is_text(data):
        raise InputError(f"Scan {path} is not a text OBJ file (it holds binary data).")
    text = data.decode("latin-1")
    vlines: list[list[str]] = []
    polys: list[list[int]] = []
    poly_lines: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line or line[0] not in "vf":
            continue
        tok = line.split()
        if not tok:
            continue
        key = tok[0]
        if key == "v":
            if len(tok) < 4:
                raise InputError(f"Scan {path} has a vertex with fewer than 3 coordinates on line {lineno}.")
            vlines.append(tok[1:7] if len(tok) >= 7 else tok[1:4])
        elif key == "f":
            if len(tok) < 4:
                raise InputError(f"Scan {path} has a face with fewer than 3 corners on line {lineno}.")
            if len(tok) - 1 > MAX_POLYGON:
                raise InputError(f"Scan {path} has a face with {len(tok) - 1} corners on line {lineno}.")
            idx = []
            nv = len(vlines)
            for t in tok[1:]:
                head = t.split("/", 1)[0]
                try:
                    i = int(head)
                except ValueError:
                    raise InputError(f"Scan {path} has a malformed face index '{t[:20]}' on line {lineno}.") from None
                if i == 0:
                    raise InputError(f"Scan {path} has the invalid face index 0 on line {lineno} (OBJ counts from 1).")
                i = i - 1 if i > 0 else nv + i
                if i < 0:
                    raise InputError(
                        f"Scan {path} has a relative face index '{t[:20]}' on line {lineno} pointing before the first vertex."
                    )
                idx.append(i)
            polys.append(idx)
            poly_lines.append(lineno)
    if not vlines:
        raise InputError(f"Scan {path} holds no vertices ('v' lines).")
    widths = {len(t) for t in vlines}
    colors = None
    if widths == {6}:
        arr = _floats([x for t in vlines for x in t], path, "vertex data").reshape(-1, 6)
        v = arr[:, :3]
        colors = arr[:, 3:]
        if colors.size and colors.max() > 1.0:
            colors = colors / 255.0
    else:
        v = _floats([x for t in vlines for x in t[:3]], path, "vertex data").reshape(-1, 3)
    nv = len(vlines)
    for p, lineno in zip(polys, poly_lines):
        if max(p) >= nv:
            raise InputError(
                f"Scan {path} has a face on line {lineno} referring to vertex {max(p) + 1} but only {nv:,} vertices exist."
            )
    if polys:
        lens = {len(p) for p in polys}
        if len(lens) == 1:
            faces = _fan(np.asarray(polys, dtype=np.int64))
        else:
            faces = _triangulate(polys, path)
    else:
        faces = None
    return _finish(path, "obj", v, faces, colors, None, {})


# ----------------------------------------------------------------------------------------------
# STL (binary or ASCII triangle soup; identical corners are welded)


def _read_stl(data: bytes, path: Path) -> Scan:
    n = len(data)
    if n >= 84:
        count = struct.unpack_from("<I", data, 80)[0]
        if n == 84 + 50 * count:
            if count == 0:
                raise InputError(f"Scan {path} is a binary STL with 0 triangles.")
            if count > MAX_FACES:
                raise InputError(f"Scan {path} has {count:,} triangles, above the limit of {MAX_FACES:,}.")
            dt = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
            tri = np.frombuffer(data, dtype=dt, count=count, offset=84)["v"].astype(np.float64)
            return _weld(tri.reshape(-1, 3), path)
    if data.lstrip()[:5].lower() == b"solid" and _is_text(data):
        text = data.decode("latin-1")
        nums = re.findall(r"vertex\s+(\S+)\s+(\S+)\s+(\S+)", text)
        if not nums:
            raise InputError(f"Scan {path} is an ASCII STL without any 'vertex' lines.")
        if len(nums) % 3:
            raise InputError(f"Scan {path} is an ASCII STL whose vertex count {len(nums)} is not a multiple of 3.")
        corners = _floats([x for t in nums for x in t], path, "vertex data").reshape(-1, 3)
        return _weld(corners, path)
    if n >= 84:
        count = struct.unpack_from("<I", data, 80)[0]
        raise InputError(
            f"Scan {path} is neither ASCII STL nor a complete binary STL ({count:,} triangles need "
            f"{84 + 50 * count:,} bytes, the file has {n:,})."
        )
    raise InputError(f"Scan {path} is too short ({n} bytes) to be an STL file.")


def _weld(corners: np.ndarray, path: Path) -> Scan:
    if not np.isfinite(corners).all():
        raise InputError(f"Scan {path} has triangles with NaN or infinite coordinates.")
    v, inverse = np.unique(corners, axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3).astype(np.int64)
    return _finish(path, "stl", v, faces, None, None, {"welded_corners": int(len(corners) - len(v))})


# ----------------------------------------------------------------------------------------------
# OFF


def _read_off(data: bytes, path: Path) -> Scan:
    if not _is_text(data):
        raise InputError(f"Scan {path} is not a text OFF file (it holds binary data).")
    lines = []
    for raw in data.decode("latin-1").splitlines():
        s = raw.split("#", 1)[0].strip()
        if s:
            lines.append(s.split())
    if not lines:
        raise InputError(f"Scan {path} holds no data.")
    head = lines[0]
    key = head[0].upper()
    if not key.endswith("OFF") or key not in ("OFF", "COFF", "NOFF", "CNOFF"):
        raise InputError(f"Scan {path} does not start with an OFF header (found '{head[0][:20]}').")
    counts = head[1:] if len(head) > 1 else (lines[1] if len(lines) > 1 else [])
    rest = lines[1:] if len(head) > 1 else lines[2:]
    if len(counts) < 2 or not all(c.isdigit() for c in counts[:2]):
        raise InputError(f"Scan {path} has no valid 'vertices faces edges' count line.")
    nv, nf = int(counts[0]), int(counts[1])
    if nv == 0:
        raise InputError(f"Scan {path} declares 0 vertices.")
    if nv > MAX_VERTICES or nf > MAX_FACES:
        raise InputError(f"Scan {path} declares {nv:,} vertices and {nf:,} faces, above the limits.")
    if len(rest) < nv + nf:
        raise InputError(
            f"Scan {path} is truncated: it declares {nv:,} vertices and {nf:,} faces but holds {len(rest):,} data lines."
        )
    vrows = rest[:nv]
    if any(len(r) < 3 for r in vrows):
        raise InputError(f"Scan {path} has a vertex line with fewer than 3 coordinates.")
    v = _floats([x for r in vrows for x in r[:3]], path, "vertex data").reshape(-1, 3)
    colors = None
    if key.startswith("C"):
        start = 6 if key == "CNOFF" else 3
        if all(len(r) >= start + 3 for r in vrows):
            colors = _floats([x for r in vrows for x in r[start:start + 3]], path, "vertex colours").reshape(-1, 3)
            if colors.size and colors.max() > 1.0:
                colors = colors / 255.0
    polys = []
    for i, r in enumerate(rest[nv:nv + nf]):
        try:
            k = int(r[0])
            if k < 3 or k > MAX_POLYGON or len(r) < 1 + k:
                raise InputError(f"Scan {path} has a bad corner count in face {i}.")
            polys.append([int(t) for t in r[1:1 + k]])
        except ValueError:
            raise InputError(f"Scan {path} has a non-integer index in face {i}.") from None
    faces = _triangulate(polys, path) if polys else None
    return _finish(path, "off", v, faces, colors, None, {})


# ----------------------------------------------------------------------------------------------
# XYZ (whitespace separated rows: x y z [nx ny nz | r g b] [...])


def _read_xyz(data: bytes, path: Path) -> Scan:
    if not _is_text(data):
        raise InputError(f"Scan {path} is not a text XYZ file (it holds binary data).")
    rows = [ln.replace(",", " ").split() for ln in data.decode("latin-1").splitlines()]
    rows = [r for r in rows if r and not r[0].startswith(("#", "//"))]
    if not rows:
        raise InputError(f"Scan {path} holds no points.")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise InputError(f"Scan {path} has rows with different numbers of columns ({sorted(widths)[:4]}).")
    w = widths.pop()
    if w < 3:
        raise InputError(f"Scan {path} has fewer than 3 columns per point.")
    arr = _floats([x for r in rows for x in r], path, "point data").reshape(-1, w)
    v = arr[:, :3]
    normals = colors = None
    notes: dict = {}
    if w >= 6:
        extra = arr[:, 3:6]
        norms = np.linalg.norm(extra, axis=1)
        if np.isfinite(norms).all() and np.abs(norms - 1.0).max() < 1e-2:
            normals = extra
            if w >= 9:
                colors = arr[:, 6:9]
        elif np.isfinite(extra).all() and extra.min() >= 0 and extra.max() <= 255:
            colors = extra / 255.0 if extra.max() > 1.0 else extra
        else:
            notes["ignored_columns"] = w - 3
    if colors is not None and colors.size and colors.max() > 1.0:
        colors = colors / 255.0
    scan = _finish(path, "xyz", v, None, colors, normals, notes)
    return scan


# ----------------------------------------------------------------------------------------------
# PCD (ascii and binary; binary_compressed is refused)

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(data: bytes, path: Path) -> Scan:
    hdr: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = data.find(b"\n", pos, _MAX_HEADER)
        if nl < 0:
            raise InputError(f"Scan {path} has no 'DATA' line in its PCD header.")
        try:
            line = data[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(f"Scan {path} has non-ASCII bytes in its PCD header.") from None
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        hdr[tok[0].upper()] = tok[1:]
        if tok[0].upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in hdr:
            raise InputError(f"Scan {path} has no '{key}' line in its PCD header.")
    fields = hdr["FIELDS"]
    sizes, types = hdr["SIZE"], hdr["TYPE"]
    counts = hdr.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise InputError(f"Scan {path} has PCD FIELDS/SIZE/TYPE/COUNT lines of different lengths.")
    try:
        sizes_i = [int(s) for s in sizes]
        counts_i = [int(c) for c in counts]
        if "POINTS" in hdr:
            npts = int(hdr["POINTS"][0])
        else:
            npts = int(hdr["WIDTH"][0]) * int(hdr.get("HEIGHT", ["1"])[0])
    except (ValueError, IndexError, KeyError):
        raise InputError(f"Scan {path} has non-integer sizes or counts in its PCD header.") from None
    dt_fields = []
    for name, s, t, c in zip(fields, sizes_i, types, counts_i):
        code = _PCD_TYPES.get((t.upper(), s))
        if code is None or c < 1 or c > 4096:
            raise InputError(f"Scan {path} has an unsupported PCD field '{name}' (type {t}, size {s}, count {c}).")
        dt_fields.append((name, "<" + code, (c,)) if c > 1 else (name, "<" + code))
    if len({f[0] for f in dt_fields}) != len(dt_fields):
        raise InputError(f"Scan {path} has repeated PCD field names.")
    dt = np.dtype(dt_fields)
    if npts <= 0:
        raise InputError(f"Scan {path} declares {npts} points.")
    if npts > MAX_VERTICES:
        raise InputError(f"Scan {path} declares {npts:,} points, above the limit of {MAX_VERTICES:,}.")
    mode = hdr["DATA"][0].lower() if hdr["DATA"] else ""
    body = data[pos:]
    if mode == "binary":
        if len(body) < npts * dt.itemsize:
            raise InputError(
                f"Scan {path} is truncated: {npts:,} PCD points need {npts * dt.itemsize:,} bytes but {len(body):,} remain."
            )
        arr = np.frombuffer(body, dtype=dt, count=npts)
    elif mode == "ascii":
        if len(body) < npts * 2 * len(fields):
            raise InputError(f"Scan {path} is truncated: it declares {npts:,} points but its body is too short.")
        try:
            text = body.decode("ascii")
        except UnicodeDecodeError:
            raise InputError(f"Scan {path} declares ASCII PCD data but holds non-ASCII bytes.") from None
        per = sum(counts_i)
        tok = text.split()
        if len(tok) < npts * per:
            raise InputError(f"Scan {path} is truncated: it declares {npts:,} points but holds {len(tok) // per:,}.")
        flat = _floats(tok[:npts * per], path, "point data").reshape(npts, per)
        arr = {}
        col = 0
        for name, c in zip(fields, counts_i):
            arr[name] = flat[:, col] if c == 1 else flat[:, col:col + c]
            col += c
    elif mode == "binary_compressed":
        raise InputError(f"Scan {path} is a binary_compressed PCD, which is not supported; save it as binary or ascii PCD.")
    else:
        raise InputError(f"Scan {path} has the unknown PCD DATA mode '{mode[:20]}'.")
    for k in ("x", "y", "z"):
        if k not in fields:
            raise InputError(f"Scan {path} has no '{k}' field in its PCD header.")
    v = np.stack([np.asarray(arr[k], np.float64) for k in ("x", "y", "z")], axis=1)
    # PCD writes NaN for invalid points of organised clouds: those are dropped, not an error
    finite = np.isfinite(v).all(axis=1)
    notes: dict = {}
    if not finite.all():
        notes["invalid_points_dropped"] = int((~finite).sum())
    normals = None
    if all(k in fields for k in ("normal_x", "normal_y", "normal_z")):
        normals = np.stack([np.asarray(arr[k], np.float64) for k in ("normal_x", "normal_y", "normal_z")], axis=1)
    colors = None
    for key in ("rgb", "rgba"):
        if key in fields:
            raw = np.asarray(arr[key])
            if mode == "ascii" and types[fields.index(key)].upper() == "F":
                raw = raw.astype("<f4")
            packed = np.ascontiguousarray(raw).view("<u4") if raw.dtype.itemsize == 4 else raw.astype("<u4")
            packed = packed.reshape(-1)
            colors = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1) / 255.0
            break
    keep = finite
    if not keep.any():
        raise InputError(f"Scan {path} holds no finite points.")
    v = v[keep]
    normals = normals[keep] if normals is not None else None
    colors = colors[keep] if colors is not None and len(colors) == len(keep) else None
    return _finish(path, "pcd", v, None, colors, normals, notes)


# ----------------------------------------------------------------------------------------------
# GLB (binary glTF 2.0): container and accessors checked here, textures stripped, trimesh decodes

_GLTF_COMPONENT = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _read_glb(data: bytes, path: Path) -> Scan:
    n = len(data)
    if n < 20 or data[:4] != b"glTF":
        raise InputError(f"Scan {path} is not a binary glTF file (no 'glTF' magic).")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise InputError(f"Scan {path} is glTF version {version}; only version 2 is supported.")
    if length != n:
        raise InputError(f"Scan {path} is truncated or padded: its header says {length:,} bytes, the file has {n:,}.")
    pos = 12
    doc = None
    binchunk = b""
    while pos < n:
        if pos + 8 > n:
            raise InputError(f"Scan {path} ends inside a GLB chunk header.")
        clen, ctype = struct.unpack_from("<II", data, pos)
        if pos + 8 + clen > n:
            raise InputError(f"Scan {path} has a GLB chunk of {clen:,} bytes running past the end of the file.")
        chunk = data[pos + 8: pos + 8 + clen]
        if ctype == 0x4E4F534A and doc is None:
            try:
                doc = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
                raise InputError(f"Scan {path} has a GLB JSON chunk that is not valid JSON.") from None
        elif ctype == 0x004E4942 and not binchunk:
            binchunk = chunk
        pos += 8 + clen
    if not isinstance(doc, dict):
        raise InputError(f"Scan {path} has no glTF JSON chunk.")
    _check_gltf(doc, len(binchunk), path)
    # drop everything that would make trimesh decode images or follow external references
    for key in ("images", "textures", "samplers", "materials"):
        doc.pop(key, None)
    for mesh in doc.get("meshes", []):
        for prim in mesh.get("primitives", []):
            prim.pop("material", None)
            attrs = prim.get("attributes", {})
            for a in [a for a in attrs if a.startswith("TEXCOORD_")]:
                attrs.pop(a)
    jbytes = json.dumps(doc).encode("utf-8")
    jbytes += b" " * (-len(jbytes) % 4)
    bbytes = binchunk + b"\x00" * (-len(binchunk) % 4)
    parts = [struct.pack("<II", len(jbytes), 0x4E4F534A), jbytes]
    if bbytes:
        parts += [struct.pack("<II", len(bbytes), 0x004E4942), bbytes]
    total = 12 + sum(len(p) for p in parts)
    clean = struct.pack("<4sII", b"glTF", 2, total) + b"".join(parts)
    import trimesh

    try:
        scene = trimesh.load(_io.BytesIO(clean), file_type="glb", process=False, force="scene")
    except Exception as err:  # trimesh is pure Python here; any failure means a malformed file
        raise InputError(f"Scan {path} is a malformed GLB ({type(err).__name__}: {str(err)[:80]}).") from None
    verts, faces, cols, points = [], [], [], []
    offset = 0
    try:
        for node in scene.graph.nodes_geometry:
            transform, gname = scene.graph[node]
            geom = scene.geometry[gname]
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                v = trimesh.transform_points(np.asarray(geom.vertices, np.float64), transform)
                verts.append(v)
                faces.append(np.asarray(geom.faces, np.int64) + offset)
                offset += len(v)
                vc = None
                if geom.visual is not None and getattr(geom.visual, "kind", None) == "vertex":
                    vc = np.asarray(geom.visual.vertex_colors, np.float64)[:, :3] / 255.0
                cols.append(vc)
            elif isinstance(geom, trimesh.PointCloud) or (isinstance(geom, trimesh.Trimesh) and len(geom.vertices)):
                points.append(trimesh.transform_points(np.asarray(geom.vertices, np.float64), transform))
    except Exception as err:
        raise InputError(f"Scan {path} is a malformed GLB ({type(err).__name__}: {str(err)[:80]}).") from None
    if verts:
        colors = np.concatenate(cols) if all(c is not None for c in cols) else None
        return _finish(path, "glb", np.concatenate(verts), np.concatenate(faces), colors, None,
                       {"glb_meshes": len(verts)})
    if points:
        return _finish(path, "glb", np.concatenate(points), None, None, None, {"glb_point_sets": len(points)})
    raise InputError(f"Scan {path} holds no triangle mesh or points in its glTF scene.")


def _check_gltf(doc: dict, binlen: int, path: Path) -> None:
    def bad(msg: str):
        raise InputError(f"Scan {path} {msg}.")

    required = doc.get("extensionsRequired", [])
    if required:
        bad(f"requires glTF extensions that are not supported ({', '.join(map(str, required))[:80]})")
    buffers = doc.get("buffers", [])
    views = doc.get("bufferViews", [])
    accessors = doc.get("accessors", [])
    if not all(isinstance(x, list) for x in (buffers, views, accessors)):
        bad("has a malformed glTF document (buffers, bufferViews or accessors is not a list)")
    buf_len = []
    for i, b in enumerate(buffers):
        if not isinstance(b, dict):
            bad(f"has a malformed glTF buffer {i}")
        if "uri" in b:
            bad(f"references an external or embedded buffer URI in buffer {i}; a GLB must carry its data in its BIN chunk")
        length = b.get("byteLength")
        if not isinstance(length, int) or length < 0 or length > binlen:
            bad(f"declares glTF buffer {i} of {length} bytes but its BIN chunk holds {binlen:,}")
        buf_len.append(length)
    view_len = []
    for i, v in enumerate(views):
        if not isinstance(v, dict):
            bad(f"has a malformed glTF bufferView {i}")
        bi, off, ln = v.get("buffer"), v.get("byteOffset", 0), v.get("byteLength")
        stride = v.get("byteStride", 0)
        if not (isinstance(bi, int) and 0 <= bi < len(buf_len)):
            bad(f"has glTF bufferView {i} pointing at a missing buffer")
        if not (isinstance(off, int) and isinstance(ln, int) and off >= 0 and ln >= 0 and off + ln <= buf_len[bi]):
            bad(f"has glTF bufferView {i} running past the end of its buffer")
        if not (isinstance(stride, int) and 0 <= stride <= 252):
            bad(f"has glTF bufferView {i} with a bad byteStride")
        view_len.append((ln, stride))
    for i, a in enumerate(accessors):
        if not isinstance(a, dict):
            bad(f"has a malformed glTF accessor {i}")
        if "sparse" in a:
            bad(f"uses a sparse glTF accessor ({i}), which is not supported")
        ct, typ, count = a.get("componentType"), a.get("type"), a.get("count")
        if ct not in _GLTF_COMPONENT or typ not in _GLTF_TYPE:
            bad(f"has glTF accessor {i} with an unknown component type or type")
        if not isinstance(count, int) or count < 0 or count > 4 * MAX_FACES:
            bad(f"has glTF accessor {i} with a bad count")
        if "bufferView" not in a:
            bad(f"has glTF accessor {i} without a bufferView")
        vi, off = a["bufferView"], a.get("byteOffset", 0)
        if not (isinstance(vi, int) and 0 <= vi < len(view_len)) or not (isinstance(off, int) and off >= 0):
            bad(f"has glTF accessor {i} pointing at a missing bufferView")
        elem = _GLTF_COMPONENT[ct] * _GLTF_TYPE[typ]
        vlen, stride = view_len[vi]
        step = stride or elem
        need = off + (step * (count - 1) + elem if count else 0)
        if need > vlen:
            bad(f"has glTF accessor {i} needing {need:,} bytes from a bufferView of {vlen:,}")
    meshes = doc.get("meshes", [])
    if not isinstance(meshes, list):
        bad("has a malformed glTF meshes list")
    for mi, m in enumerate(meshes):
        prims = m.get("primitives", []) if isinstance(m, dict) else None
        if not isinstance(prims, list):
            bad(f"has a malformed glTF mesh {mi}")
        for p in prims:
            if not isinstance(p, dict) or not isinstance(p.get("attributes", {}), dict):
                bad(f"has a malformed primitive in glTF mesh {mi}")
            refs = list(p.get("attributes", {}).values()) + ([p["indices"]] if "indices" in p else [])
            for t in p.get("targets", []) or []:
                refs += list(t.values()) if isinstance(t, dict) else [None]
            for r in refs:
                if not (isinstance(r, int) and 0 <= r < len(accessors)):
                    bad(f"has a primitive in glTF mesh {mi} pointing at a missing accessor")
            pos_acc = p.get("attributes", {}).get("POSITION")
            if pos_acc is None:
                bad(f"has a primitive in glTF mesh {mi} without POSITION")
            if accessors[pos_acc].get("componentType") != 5126 or accessors[pos_acc].get("type") != "VEC3":
                bad(f"has glTF POSITION data in mesh {mi} that is not float VEC3")
            if "indices" in p:
                ia = accessors[p["indices"]]
                if ia.get("componentType") not in (5121, 5123, 5125) or ia.get("type") != "SCALAR":
                    bad(f"has glTF indices in mesh {mi} that are not unsigned integers")
    nodes = doc.get("nodes", [])
    if not isinstance(nodes, list):
        bad("has a malformed glTF nodes list")
    for ni, node in enumerate(nodes):
        if not isinstance(node, dict):
            bad(f"has a malformed glTF node {ni}")
        if "mesh" in node and not (isinstance(node["mesh"], int) and 0 <= node["mesh"] < len(meshes)):
            bad(f"has glTF node {ni} pointing at a missing mesh")
        for c in node.get("children", []) or []:
            if not (isinstance(c, int) and 0 <= c < len(nodes)) or c == ni:
                bad(f"has glTF node {ni} with a bad child index")
        mat = node.get("matrix")
        if mat is not None and (not isinstance(mat, list) or len(mat) != 16
                                or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in mat)):
            bad(f"has glTF node {ni} with a malformed matrix")
    _check_gltf_tree(nodes, path)


def _check_gltf_tree(nodes: list, path: Path) -> None:
    """Refuse cycles in the node graph (a crafted file could make scene traversal loop forever)."""
    parent = {}
    for ni, node in enumerate(nodes):
        for c in node.get("children", []) or []:
            if c in parent:
                raise InputError(f"Scan {path} has glTF node {c} with more than one parent.")
            parent[c] = ni
    for start in range(len(nodes)):
        seen = set()
        n = start
        while n in parent:
            if n in seen:
                raise InputError(f"Scan {path} has a cycle in its glTF node graph.")
            seen.add(n)
            n = parent[n]


# ----------------------------------------------------------------------------------------------
# COLMAP (workspace folder or sparse model folder), checked in Python before pycolmap reads it

_COLMAP_FILES = ("cameras", "images", "points3D")
_INVALID_POINT3D = (1 << 64) - 1


def _find_sparse(folder: Path) -> Path | None:
    def is_model(p: Path) -> bool:
        return all((p / f"{n}.bin").is_file() for n in _COLMAP_FILES) or all(
            (p / f"{n}.txt").is_file() for n in _COLMAP_FILES)

    for cand in (folder, folder / "sparse" / "0", folder / "sparse", folder / "0"):
        if cand.is_dir() and is_model(cand):
            return cand
    sp = folder / "sparse"
    if sp.is_dir():
        for sub in sorted(p for p in sp.iterdir() if p.is_dir()):
            if is_model(sub):
                return sub
    return None


def _read_colmap(folder: Path) -> Scan:
    fused = folder / "dense" / "fused.ply"
    if not fused.is_file() and (folder / "fused.ply").is_file():
        fused = folder / "fused.ply"
    if fused.is_file():
        scan = read_scan(fused)
        scan.format = "colmap"
        scan.notes["colmap"] = "dense fused point cloud"
        return scan
    model = _find_sparse(folder)
    if model is None:
        raise InputError(
            f"Scan {folder} is a folder but neither a COLMAP workspace (dense/fused.ply or sparse/0) "
            f"nor a COLMAP sparse model (cameras, images, points3D)."
        )
    binary = all((model / f"{n}.bin").is_file() for n in _COLMAP_FILES)
    ext = ".bin" if binary else ".txt"
    blobs = {}
    for n in _COLMAP_FILES:
        p = model / f"{n}{ext}"
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise InputError(f"Scan {p} is {size / 1024**3:.1f} GiB, above the limit.")
        blobs[n] = p.read_bytes()
    if binary:
        cams = _colmap_cameras_bin(blobs["cameras"], model / "cameras.bin")
        imgs, refs = _colmap_images_bin(blobs["images"], model / "images.bin")
        point_ids = _colmap_points_bin(blobs["points3D"], model / "points3D.bin", imgs)
    else:
        cams = _colmap_cameras_txt(blobs["cameras"], model / "cameras.txt")
        imgs, refs = _colmap_images_txt(blobs["images"], model / "images.txt")
        point_ids = _colmap_points_txt(blobs["points3D"], model / "points3D.txt", imgs)
    for iid, (cid, _) in imgs.items():
        if cid not in cams:
            raise InputError(f"Scan {model} has image {iid} referring to the missing camera {cid}.")
    missing = refs - point_ids
    if missing:
        raise InputError(f"Scan {model} has images observing {len(missing):,} 3D points that do not exist.")
    if not point_ids:
        raise InputError(f"Scan {model} is a COLMAP sparse model without any 3D points.")
    import pycolmap

    # pycolmap reads only the three files validated above, from a private copy
    with tempfile.TemporaryDirectory(prefix="deepcloth-colmap-") as tmp:
        for n in _COLMAP_FILES:
            shutil.copyfile(model / f"{n}{ext}", Path(tmp) / f"{n}{ext}")
        try:
            rec = pycolmap.Reconstruction(tmp)
        except Exception as err:
            raise InputError(f"Scan {model} could not be read by pycolmap ({str(err)[:80]}).") from None
        pts = list(rec.points3D.values())
        if not pts:
            raise InputError(f"Scan {model} is a COLMAP sparse model without any 3D points.")
        v = np.array([p.xyz for p in pts], dtype=np.float64)
        c = np.array([p.color for p in pts], dtype=np.float64) / 255.0
    return _finish(model, "colmap", v, None, c, None, {"colmap": "sparse model", "colmap_cameras": len(cams),
                                                       "colmap_images": len(imgs)})


def _camera_param_counts() -> dict[int, int]:
    import pycolmap

    out = {}
    for name, mid in pycolmap.CameraModelId.__members__.items():
        if name == "INVALID":
            continue
        try:
            out[int(mid)] = len(pycolmap.Camera.create_from_model_id(1, mid, 1.0, 10, 10).params)
        except Exception:
            continue
    return out


class _Reader:
    def __init__(self, data: bytes, path: Path):
        self.data, self.pos, self.path = data, 0, path

    def take(self, fmt: str):
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise InputError(f"Scan {self.path} is truncated (COLMAP binary data ends early).")
        vals = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return vals

    def skip(self, nbytes: int):
        if nbytes < 0 or self.pos + nbytes > len(self.data):
            raise InputError(f"Scan {self.path} is truncated (COLMAP binary data ends early).")
        self.pos += nbytes

    def count(self, what: str, min_bytes_each: int) -> int:
        (n,) = self.take("<Q")
        if n * min_bytes_each > len(self.data) - self.pos:
            raise InputError(f"Scan {self.path} declares {n:,} {what} but is too short to hold them.")
        return n


def _colmap_cameras_bin(data: bytes, path: Path) -> dict[int, int]:
    counts = _camera_param_counts()
    r = _Reader(data, path)
    cams = {}
    for _ in range(r.count("cameras", 24)):
        cid, model, w, h = r.take("<IiQQ")
        if model not in counts:
            raise InputError(f"Scan {path} has camera {cid} with the unknown model id {model}.")
        _add_camera(cams, cid, model, w, h, r.take(f"<{counts[model]}d"), path)
    return cams


def _add_camera(cams: dict[int, int], cid: int, model: int, w: int, h: int, params, path: Path) -> None:
    """The checks every COLMAP camera entry passes (binary or text), then record it."""
    if not (0 < w < 1 << 20 and 0 < h < 1 << 20):
        raise InputError(f"Scan {path} has camera {cid} with the bad size {w}x{h}.")
    if not np.isfinite(params).all():
        raise InputError(f"Scan {path} has camera {cid} with non-finite parameters.")
    if cid in cams:
        raise InputError(f"Scan {path} lists camera {cid} twice.")
    cams[cid] = model


def _colmap_images_bin(data: bytes, path: Path) -> tuple[dict[int, tuple[int, int]], set[int]]:
    r = _Reader(data, path)
    imgs: dict[int, tuple[int, int]] = {}
    refs: set[int] = set()
    for _ in range(r.count("images", 73)):
        vals = r.take("<I7dI")
        iid, pose, cid = vals[0], vals[1:8], vals[8]
        if not np.isfinite(pose).all():
            raise InputError(f"Scan {path} has image {iid} with a non-finite pose.")
        end = data.find(b"\x00", r.pos, r.pos + 4096)
        if end < 0:
            raise InputError(f"Scan {path} has image {iid} with an unterminated name.")
        r.skip(end + 1 - r.pos)
        (n2d,) = r.take("<Q")
        if n2d * 24 > len(data) - r.pos:
            raise InputError(f"Scan {path} declares {n2d:,} 2D points for image {iid} but is too short to hold them.")
        xy_id = np.frombuffer(data, dtype=np.dtype([("xy", "<f8", 2), ("id", "<u8")]), count=n2d, offset=r.pos)
        if n2d and not np.isfinite(xy_id["xy"]).all():
            raise InputError(f"Scan {path} has image {iid} with non-finite 2D points.")
        r.skip(24 * n2d)
        if n2d:
            ids = xy_id["id"]
            refs.update(int(x) for x in np.unique(ids[ids != _INVALID_POINT3D]))
        if iid in imgs:
            raise InputError(f"Scan {path} lists image {iid} twice.")
        imgs[iid] = (cid, n2d)
    return imgs, refs


def _colmap_points_bin(data: bytes, path: Path, imgs: dict[int, tuple[int, int]]) -> set[int]:
    r = _Reader(data, path)
    n = r.count("3D points", 51)
    seen = set()
    for _ in range(n):
        vals = r.take("<Q3d3BdQ")
        pid, xyz, tl = vals[0], vals[1:4], vals[8]
        if not np.isfinite(xyz).all():
            raise InputError(f"Scan {path} has 3D point {pid} with NaN or infinite coordinates.")
        if pid in seen or pid == _INVALID_POINT3D:
            raise InputError(f"Scan {path} has the repeated or invalid 3D point id {pid}.")
        seen.add(pid)
        if tl * 8 > len(data) - r.pos:
            raise InputError(f"Scan {path} declares a track of {tl:,} for 3D point {pid} but is too short.")
        track = np.frombuffer(data, dtype="<u4", count=2 * tl, offset=r.pos).reshape(-1, 2)
        r.skip(8 * tl)
        for iid, idx in track:
            info = imgs.get(int(iid))
            if info is None or int(idx) >= info[1]:
                raise InputError(f"Scan {path} has 3D point {pid} observed in a missing image or 2D point.")
    return seen


def _txt_rows(data: bytes, path: Path) -> list[list[str]]:
    if not _is_text(data):
        raise InputError(f"Scan {path} is not a text COLMAP file (it holds binary data).")
    return [ln.split() for ln in data.decode("latin-1").splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def _colmap_cameras_txt(data: bytes, path: Path) -> dict[int, int]:
    import pycolmap

    counts = _camera_param_counts()
    names = {k: int(v) for k, v in pycolmap.CameraModelId.__members__.items()}
    cams = {}
    for row in _txt_rows(data, path):
        try:
            cid, model, w, h = int(row[0]), names.get(row[1], -1), int(row[2]), int(row[3])
            params = [float(x) for x in row[4:]]
        except (ValueError, IndexError):
            raise InputError(f"Scan {path} has a malformed camera line.") from None
        if model not in counts or len(params) != counts[model]:
            raise InputError(f"Scan {path} has camera {cid} with an unknown model or wrong parameter count.")
        _add_camera(cams, cid, model, w, h, params, path)
    return cams


def _colmap_images_txt(data: bytes, path: Path) -> tuple[dict[int, tuple[int, int]], set[int]]:
    if not _is_text(data):
        raise InputError(f"Scan {path} is not a text COLMAP file (it holds binary data).")
    lines = [ln for ln in data.decode("latin-1").splitlines() if not ln.lstrip().startswith("#")]
    while lines and not lines[-1].strip():
        lines.pop()
    # two lines per image; the second (points) may be empty
    i = 0
    while i < len(lines) and not lines[i].strip():
        i += 1
    imgs: dict[int, tuple[int, int]] = {}
    refs: set[int] = set()
    while i < len(lines):
        head = lines[i].split()
        pts = lines[i + 1].split() if i + 1 < len(lines) else []
        i += 2
        try:
            iid = int(head[0])
            pose = [float(x) for x in head[1:8]]
            cid = int(head[8])
            if len(head) < 10 or len(pose) != 7:
                raise IndexError
            vals = [float(x) for x in pts]
        except (ValueError, IndexError):
            raise InputError(f"Scan {path} has a malformed image entry.") from None
        if len(vals) % 3 or not np.isfinite(pose).all() or not np.isfinite(vals).all():
            raise InputError(f"Scan {path} has image {iid} with malformed or non-finite data.")
        if iid in imgs:
            raise InputError(f"Scan {path} lists image {iid} twice.")
        imgs[iid] = (cid, len(vals) // 3)
        for pid3 in vals[2::3]:
            if pid3 != -1:
                if pid3 != int(pid3) or pid3 < 0:
                    raise InputError(f"Scan {path} has image {iid} with a bad 3D point id.")
                refs.add(int(pid3))
    return imgs, refs


def _colmap_points_txt(data: bytes, path: Path, imgs: dict[int, tuple[int, int]]) -> set[int]:
    seen: set[int] = set()
    for row in _txt_rows(data, path):
        try:
            pid = int(row[0])
            xyz = [float(x) for x in row[1:4]]
            rgb = [int(x) for x in row[4:7]]
            float(row[7])
            track = [int(x) for x in row[8:]]
        except (ValueError, IndexError):
            raise InputError(f"Scan {path} has a malformed 3D point line.") from None
        if not np.isfinite(xyz).all():
            raise InputError(f"Scan {path} has 3D point {pid} with NaN or infinite coordinates.")
        if any(not 0 <= c <= 255 for c in rgb) or len(track) % 2 or pid in seen or pid < 0:
            raise InputError(f"Scan {path} has a malformed 3D point {pid}.")
        seen.add(pid)
        for iid, idx in zip(track[::2], track[1::2]):
            info = imgs.get(iid)
            if info is None or not 0 <= idx < info[1]:
                raise InputError(f"Scan {path} has 3D point {pid} observed in a missing image or 2D point.")
    return seen
