"""Point clouds: XYZ (text rows ``x y z [nx ny nz | r g b] [...]``) and PCD (ascii and binary;
binary_compressed is refused)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepcloth.errors import InputError
from deepcloth.scan.io.common import (
    MAX_HEADER,
    MAX_VERTICES,
    Scan,
    check_declared,
    check_memory,
    finish,
    floats,
    is_text,
)

# ----------------------------------------------------------------------------------------------
# XYZ (whitespace separated rows: x y z [nx ny nz | r g b] [...])


def read_xyz(data: bytes, path: Path) -> Scan:
    if not is_text(data):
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
    arr = floats([x for r in rows for x in r], path, "point data").reshape(-1, w)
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
    scan = finish(path, "xyz", v, None, colors, normals, notes)
    return scan


# ----------------------------------------------------------------------------------------------
# PCD (ascii and binary; binary_compressed is refused)

_PCD_TYPES = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("I", 8): "i8",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("U", 8): "u8",
}


def read_pcd(data: bytes, path: Path) -> Scan:
    hdr: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = data.find(b"\n", pos, MAX_HEADER)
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
    check_declared(path, "points", npts, MAX_VERTICES)
    check_memory(path, npts, 0)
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
        flat = floats(tok[: npts * per], path, "point data").reshape(npts, per)
        arr = {}
        col = 0
        for name, c in zip(fields, counts_i):
            arr[name] = flat[:, col] if c == 1 else flat[:, col : col + c]
            col += c
    elif mode == "binary_compressed":
        raise InputError(
            f"Scan {path} is a binary_compressed PCD, which is not supported; save it as binary or ascii PCD."
        )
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
    return finish(path, "pcd", v, None, colors, normals, notes)
