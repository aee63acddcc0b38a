"""STL (binary or ASCII triangle soup; identical corners are welded) and OFF (text polygons,
optionally coloured)."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError
from deepcloth.scan.io.common import (
    MAX_FACES,
    MAX_POLYGON,
    MAX_VERTICES,
    Scan,
    check_declared,
    check_memory,
    finish,
    floats,
    is_count,
    is_text,
    triangulate,
)

# ----------------------------------------------------------------------------------------------
# STL (binary or ASCII triangle soup; identical corners are welded)


def read_stl(data: bytes, path: Path) -> Scan:
    n = len(data)
    if n >= 84:
        count = struct.unpack_from("<I", data, 80)[0]
        if n == 84 + 50 * count:
            if count == 0:
                raise InputError(f"Scan {path} is a binary STL with 0 triangles.")
            check_declared(path, "triangles", count, MAX_FACES)
            check_memory(path, count, count)  # corners weld to fewer vertices than triangles
            dt = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
            tri = np.frombuffer(data, dtype=dt, count=count, offset=84)["v"].astype(np.float64)
            return _weld(tri.reshape(-1, 3), path)
    if data.lstrip()[:5].lower() == b"solid" and is_text(data):
        text = data.decode("latin-1")
        nums = re.findall(r"vertex\s+(\S+)\s+(\S+)\s+(\S+)", text)
        if not nums:
            raise InputError(f"Scan {path} is an ASCII STL without any 'vertex' lines.")
        if len(nums) % 3:
            raise InputError(f"Scan {path} is an ASCII STL whose vertex count {len(nums)} is not a multiple of 3.")
        corners = floats([x for t in nums for x in t], path, "vertex data").reshape(-1, 3)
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
    return finish(path, "stl", v, faces, None, None, {"welded_corners": int(len(corners) - len(v))})


# ----------------------------------------------------------------------------------------------
# OFF


def read_off(data: bytes, path: Path) -> Scan:
    if not is_text(data):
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
    if len(counts) < 2 or not all(is_count(c) for c in counts[:2]):
        raise InputError(f"Scan {path} has no valid 'vertices faces edges' count line.")
    nv, nf = int(counts[0]), int(counts[1])
    if nv == 0:
        raise InputError(f"Scan {path} declares 0 vertices.")
    check_declared(path, "vertices", nv, MAX_VERTICES)
    check_declared(path, "faces", nf, MAX_FACES)
    check_memory(path, nv, nf)
    if len(rest) < nv + nf:
        raise InputError(
            f"Scan {path} is truncated: it declares {nv:,} vertices and {nf:,} faces but holds {len(rest):,} data lines."
        )
    vrows = rest[:nv]
    if any(len(r) < 3 for r in vrows):
        raise InputError(f"Scan {path} has a vertex line with fewer than 3 coordinates.")
    v = floats([x for r in vrows for x in r[:3]], path, "vertex data").reshape(-1, 3)
    colors = None
    if key.startswith("C"):
        start = 6 if key == "CNOFF" else 3
        if all(len(r) >= start + 3 for r in vrows):
            colors = floats([x for r in vrows for x in r[start : start + 3]], path, "vertex colours").reshape(-1, 3)
            if colors.size and colors.max() > 1.0:
                colors = colors / 255.0
    polys = []
    for i, r in enumerate(rest[nv : nv + nf]):
        try:
            k = int(r[0])
            if k < 3 or k > MAX_POLYGON or len(r) < 1 + k:
                raise InputError(f"Scan {path} has a bad corner count in face {i}.")
            idx = [int(t) for t in r[1 : 1 + k]]
        except ValueError:
            raise InputError(f"Scan {path} has a non-integer index in face {i}.") from None
        if min(idx) < 0:
            raise InputError(f"Scan {path} has a negative vertex index in face {i}.")
        if max(idx) >= nv:
            raise InputError(f"Scan {path} has face {i} referring to vertex {max(idx)} but only {nv:,} vertices exist.")
        polys.append(idx)
    faces = triangulate(polys, path) if polys else None
    return finish(path, "off", v, faces, colors, None, {})


# ----------------------------------------------------------------------------------------------
