"""PLY: an own strict reader (ascii, binary little and big endian) of vertices (positions,
normals, colours) and faces (polygons, fan-triangulated)."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError
from deepcloth.scan.io.common import (
    MAX_FACES,
    MAX_HEADER,
    MAX_POLYGON,
    MAX_VERTICES,
    Scan,
    check_declared,
    check_memory,
    fan,
    finish,
    floats,
    is_count,
    triangulate,
)

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass
class _PlyProp:
    name: str
    dtype: str  # numpy code of the value (items for lists)
    count_dtype: str | None = None  # numpy code of the list count, None for scalars


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[_PlyProp] = field(default_factory=list)


def parse_ply_header(data: bytes, path: Path) -> tuple[str, list[_PlyElement], int]:
    """Parse a PLY header; return (format, elements, byte offset of the body)."""
    if not data.startswith(b"ply"):
        raise InputError(f"Scan {path} is not a PLY file (it does not start with 'ply').")
    end = data.find(b"end_header", 0, MAX_HEADER)
    if end < 0:
        raise InputError(f"Scan {path} has no 'end_header' line in its first {MAX_HEADER // 1024} KiB.")
    body = end + len(b"end_header")
    if data[body : body + 2] == b"\r\n":
        body += 2
    elif data[body : body + 1] in (b"\n", b"\r"):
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
            if len(tok) != 3 or not is_count(tok[2]):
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


def read_ply(data: bytes, path: Path) -> Scan:
    fmt, elements, body_at = parse_ply_header(data, path)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise InputError(f"Scan {path} has no 'vertex' element in its PLY header.")
    vert_el = elements[names.index("vertex")]
    if vert_el.count == 0:
        raise InputError(f"Scan {path} declares 0 vertices.")
    check_declared(path, "vertices", vert_el.count, MAX_VERTICES)
    n_faces = 0
    for el in elements:
        if el.name == "face":
            check_declared(path, "faces", el.count, MAX_FACES)
            n_faces += el.count
    check_memory(path, vert_el.count, n_faces)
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
    return finish(path, "ply", v, faces, colors, normals, notes)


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
        if el.count == 0:
            if keep:
                out[el.name] = {}
            continue
        if all(p.count_dtype is None for p in el.props):
            k = len(el.props)
            if pos + el.count * k > nt:
                raise InputError(f"Scan {path} is truncated: its ASCII PLY body ends inside the '{el.name}' element.")
            if keep:
                arr = floats(tokens[pos : pos + el.count * k], path, f"PLY {el.name} data").reshape(el.count, k)
                out[el.name] = {p.name: _cast_ascii(arr[:, i], p, path, el) for i, p in enumerate(el.props)}
            pos += el.count * k
            continue
        # elements with lists: try the fixed-length fast path, else walk row by row
        row_len = _ascii_fixed_row(tokens, pos, el, path)
        table = None
        if row_len is not None and pos + el.count * row_len <= nt:
            arr = floats(tokens[pos : pos + el.count * row_len], path, f"PLY {el.name} data").reshape(el.count, row_len)
            table, ok = _ascii_fixed_table(arr, el, path)
            if ok:
                pos += el.count * row_len
            else:
                table = None
        if table is None:
            table, pos = _ascii_walk(tokens, pos, el, path)
        if keep:
            out[el.name] = table
    if pos < nt:
        raise InputError(
            f"Scan {path} holds {nt - pos:,} value{'s' if nt - pos != 1 else ''} after the last element its PLY "
            f"header declares (the header's element counts do not match the data)."
        )
    return out


def _ascii_count(tok: str, el: _PlyElement, row: int, path: Path) -> int:
    """An ASCII list length: a finite whole number (``inf``, ``nan``, ``2.5`` are refused)."""
    try:
        c = float(tok)
    except ValueError:
        raise InputError(f"Scan {path} has a non-numeric list length '{tok[:20]}' in PLY {el.name} {row}.") from None
    if not math.isfinite(c) or c != int(c):
        raise InputError(f"Scan {path} has a non-integer list length '{tok[:20]}' in PLY {el.name} {row}.")
    return int(c)


def _check_items(items: np.ndarray, el: _PlyElement, p: _PlyProp, path: Path, row: int | None = None) -> None:
    """List items read as floats from ASCII: integer types must hold whole numbers within their
    range (a face's indices must be whole whatever their declared type)."""
    if items.size == 0:
        return
    where = f"PLY {el.name} {row}" if row is not None else f"PLY {el.name} property '{p.name}'"
    kind = np.dtype(p.dtype).kind
    is_index = el.name == "face" and p.name in ("vertex_indices", "vertex_index")
    if kind in "iu" or is_index:
        if not np.isfinite(items).all() or (items != np.round(items)).any():
            raise InputError(f"Scan {path} has non-integer list items in {where}.")
    if kind in "iu":
        info = np.iinfo(np.dtype(p.dtype))
        if items.min() < info.min or items.max() > info.max:
            raise InputError(f"Scan {path} has list items out of range for type {p.dtype} in {where}.")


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
            c = _ascii_count(tokens[pos + n], el, 0, path)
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
            items = arr[:, col + 1 : col + 1 + c0]
            _check_items(items, el, p, path)
            if el.name == "face" and p.name in ("vertex_indices", "vertex_index"):
                table[p.name] = fan(items)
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
                    c = _ascii_count(tokens[pos], el, row, path)
                    _ply_check_counts(np.array([c]), el, p, path)
                    if pos + 1 + c > nt:
                        raise InputError(f"Scan {path} is truncated: its ASCII PLY body ends inside {el.name} {row}.")
                    items = [float(t) for t in tokens[pos + 1 : pos + 1 + c]]
                    _check_items(np.asarray(items, np.float64), el, p, path, row)
                    polys[p.name].append([int(x) for x in items] if np.dtype(p.dtype).kind in "iu" else items)
                    pos += 1 + c
    except ValueError:
        raise InputError(f"Scan {path} has a non-numeric value in its PLY {el.name} data.") from None
    return _element_table({k: np.asarray(v, np.float64) for k, v in scal.items()}, polys, el, path), pos


def _element_table(table: dict, polys: dict, el, path: Path) -> dict:
    """An element's columns: its scalar arrays and its list properties, face lists triangulated."""
    for k, v in polys.items():
        face = el.name == "face" and k in ("vertex_indices", "vertex_index")
        table[k] = triangulate(v, path) if face else v
    return table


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
                if f"p{i}" not in arr.dtype.names:  # every list of this property is empty
                    items = np.zeros((el.count, 0), np.int64)
                else:
                    items = arr[f"p{i}"].astype(np.int64 if np.dtype(p.dtype).kind in "iu" else np.float64)
                    items = items.reshape(el.count, -1)
                table[p.name] = (
                    fan(items) if el.name == "face" and p.name in ("vertex_indices", "vertex_index") else items
                )
        if fixed:
            return table, pos + el.count * dt.itemsize
    # slow path: walk row by row (variable-length lists, e.g. mixed triangles and quads)
    scal: dict[str, list] = {p.name: [] for p in el.props if p.count_dtype is None}
    polys: dict[str, list] = {p.name: [] for p in el.props if p.count_dtype is not None}
    fmts = {p.name: (order + struct_code(p.dtype), np.dtype(p.dtype).itemsize) for p in el.props}
    cfmts = {
        p.name: (order + struct_code(p.count_dtype), np.dtype(p.count_dtype).itemsize)
        for p in el.props
        if p.count_dtype is not None
    }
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
                if (
                    c < 0
                    or c > 1 << 16
                    or (
                        el.name == "face"
                        and p.name in ("vertex_indices", "vertex_index")
                        and (c < 3 or c > MAX_POLYGON)
                    )
                ):
                    raise InputError(
                        f"Scan {path} has a bad list length {c} in PLY {el.name} {row} (property '{p.name}')."
                    )
                f, s = fmts[p.name]
                if pos + c * s > nbody:
                    raise InputError(f"Scan {path} is truncated: its body ends inside PLY {el.name} {row}.")
                polys[p.name].append(list(struct.unpack_from(order + f"{c}" + f[1:], body, pos)))
                pos += c * s
    return _element_table({k: np.asarray(v) for k, v in scal.items()}, polys, el, path), pos


def struct_code(np_code: str) -> str:
    return {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}[np_code]
