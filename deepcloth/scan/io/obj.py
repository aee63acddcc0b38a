"""OBJ (text): ``v`` lines (optionally with colours) and ``f`` lines (polygons, fan-triangulated);
everything else is ignored."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepcloth.errors import InputError
from deepcloth.scan.io.common import MAX_POLYGON, Scan, fan, finish, floats, is_text, triangulate


def read_obj(data: bytes, path: Path) -> Scan:
    if not is_text(data):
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
        arr = floats([x for t in vlines for x in t], path, "vertex data").reshape(-1, 6)
        v = arr[:, :3]
        colors = arr[:, 3:]
        if colors.size and colors.max() > 1.0:
            colors = colors / 255.0
    else:
        v = floats([x for t in vlines for x in t[:3]], path, "vertex data").reshape(-1, 3)
    nv = len(vlines)
    for p, lineno in zip(polys, poly_lines):
        if max(p) >= nv:
            raise InputError(
                f"Scan {path} has a face on line {lineno} referring to vertex {max(p) + 1} but only {nv:,} vertices exist."
            )
    if polys:
        lens = {len(p) for p in polys}
        if len(lens) == 1:
            faces = fan(np.asarray(polys, dtype=np.int64))
        else:
            faces = triangulate(polys, path)
    else:
        faces = None
    return finish(path, "obj", v, faces, colors, None, {})
