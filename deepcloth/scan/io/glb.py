"""GLB (binary glTF 2.0): the container and every accessor are checked here, textures and
materials are stripped, and trimesh decodes what is left."""

from __future__ import annotations

import io as _io
import json
import struct
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError
from deepcloth.scan.io.common import MAX_FACES, Scan, finish

_GLTF_COMPONENT = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def read_glb(data: bytes, path: Path) -> Scan:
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
        chunk = data[pos + 8 : pos + 8 + clen]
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
        return finish(
            path, "glb", np.concatenate(verts), np.concatenate(faces), colors, None, {"glb_meshes": len(verts)}
        )
    if points:
        return finish(path, "glb", np.concatenate(points), None, None, None, {"glb_point_sets": len(points)})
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
            bad(
                f"references an external or embedded buffer URI in buffer {i}; a GLB must carry its data in its BIN chunk"
            )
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
        if mat is not None and (
            not isinstance(mat, list)
            or len(mat) != 16
            or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in mat)
        ):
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
