"""Bad (and tricky) scan files built in code, shared by the library-level robustness tests and the
CLI-level tests.

Each ``write_<case>(path) -> Path`` writes one file (or folder) at or under ``path`` and returns
the path to hand to ``read_scan`` / ``deepcloth run``. ``CASES`` maps a case name to
``(writer, expected exit code)``: 65 bad input data, 66 missing input, 0 accepted (the input is
unusual but valid: the pipeline must handle it).

``person_mesh()`` builds a watertight, person-like mesh of human proportions (meters, Z up, feet at
z = 0, facing -Y) from capsules, boxes and a sphere, united with manifold3d.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import trimesh

_ROT_TO_USER = {
    # pipeline (Z up) -> user frame with the given up axis (inverse of deepcloth.scan.frame's)
    "+z": np.eye(3),
    "+y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    "-y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "+x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
    "-x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
    "-z": np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]),
}


def _capsule(a, b, r, sections=16):
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    cap = trimesh.creation.capsule(height=length, radius=r, count=[sections, sections])
    # trimesh's capsule is centred at the origin along Z (hemispherical caps beyond +-height/2)
    z = np.array([0, 0, 1.0])
    axis = d / length
    rot = trimesh.geometry.align_vectors(z, axis)
    cap.apply_transform(rot)
    cap.apply_translation((a + b) / 2)
    return cap


def person_mesh(pose: str = "A", height: float = 1.75, union: bool = True) -> trimesh.Trimesh:
    """A person-like mesh: legs, feet, torso, neck, head and arms in an ``A`` or ``T`` pose."""
    s = height / 1.75
    parts = []
    for side in (-1, 1):
        parts.append(_capsule([0.1 * side, 0, 0.12], [0.1 * side, 0, 0.85], 0.07))  # leg
        foot = trimesh.creation.box(extents=[0.1, 0.26, 0.08])
        foot.apply_translation([0.1 * side, -0.06, 0.04])
        parts.append(foot)
        shoulder = np.array([0.2 * side, 0.0, 1.42])
        hand = np.array([0.45 * side, 0.0, 0.85]) if pose == "A" else np.array([0.86 * side, 0.0, 1.42])
        parts.append(_capsule(shoulder, hand, 0.045))  # arm
    torso = _capsule([0, 0, 0.92], [0, 0, 1.38], 0.16)
    torso.vertices[:, 1] *= 0.7
    parts.append(torso)
    parts.append(_capsule([0, 0, 1.4], [0, 0, 1.56], 0.05))  # neck
    head = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    head.apply_translation([0, 0, 1.65])
    parts.append(head)
    if union:
        body = trimesh.boolean.union(parts, engine="manifold")
    else:
        body = trimesh.util.concatenate(parts)
    body.apply_scale(s)
    body.apply_translation([0, 0, -body.vertices[:, 2].min()])
    return body


def to_user_frame(mesh: trimesh.Trimesh, up: str = "+z", unit_scale: float = 1.0) -> trimesh.Trimesh:
    """A copy of a pipeline-frame mesh expressed in a user frame with ``up`` axis and units
    (``unit_scale`` user units per meter, e.g. 1000 for mm)."""
    out = mesh.copy()
    out.vertices = (np.asarray(mesh.vertices) @ _ROT_TO_USER[up].T) * unit_scale
    return out


# ----------------------------------------------------------------------------------------------
# writers


def _ply_header(fmt: str, nv: int, nf: int | None, extra: str = "") -> bytes:
    h = f"ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n{extra}"
    if nf is not None:
        h += f"element face {nf}\nproperty list uchar int vertex_indices\n"
    return (h + "end_header\n").encode("ascii")


def write_empty(path: Path) -> Path:
    """A 0-byte .ply."""
    p = Path(path) / "empty.ply"
    p.write_bytes(b"")
    return p


def write_header_only(path: Path) -> Path:
    """A PLY header declaring 8 vertices and 12 faces with no body at all."""
    p = Path(path) / "header_only.ply"
    p.write_bytes(_ply_header("binary_little_endian", 8, 12))
    return p


def write_random_bytes(path: Path) -> Path:
    """4 KiB of random bytes with a .ply name."""
    p = Path(path) / "random.ply"
    p.write_bytes(np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return p


def write_nan_coordinates(path: Path) -> Path:
    """An ASCII PLY tetrahedron with one NaN coordinate."""
    p = Path(path) / "nan.ply"
    body = "0 0 0\n1 0 0\nnan 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n"
    p.write_bytes(_ply_header("ascii", 4, 4) + body.encode())
    return p


def write_face_out_of_range(path: Path) -> Path:
    """A binary PLY whose face refers to vertex 99 of 4."""
    p = Path(path) / "bad_index.ply"
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], "<f4").tobytes()
    faces = b"".join(struct.pack("<Biii", 3, *f) for f in [(0, 1, 2), (0, 1, 99)])
    p.write_bytes(_ply_header("binary_little_endian", 4, 2) + verts + faces)
    return p


def write_truncated_binary(path: Path) -> Path:
    """A valid binary PLY person cut in the middle of its face list."""
    p = Path(path) / "truncated.ply"
    m = person_mesh()
    blob = m.export(file_type="ply", encoding="binary")
    p.write_bytes(blob[: len(blob) - len(blob) // 4])
    return p


def write_absurd_count(path: Path) -> Path:
    """A PLY header claiming 2 billion vertices over a tiny body."""
    p = Path(path) / "absurd_count.ply"
    p.write_bytes(_ply_header("binary_little_endian", 2_000_000_000, 0) + b"\x00" * 64)
    return p


def write_bad_list_count(path: Path) -> Path:
    """A binary PLY whose second face claims 2 corners (a face needs at least 3)."""
    p = Path(path) / "bad_list.ply"
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], "<f4").tobytes()
    faces = struct.pack("<Biii", 3, 0, 1, 2) + struct.pack("<Biii", 2, 0, 1, 3)
    p.write_bytes(_ply_header("binary_little_endian", 4, 2) + verts + faces)
    return p


def write_obj_bad_index(path: Path) -> Path:
    """An OBJ with a face referring to vertex 7 of 3."""
    p = Path(path) / "bad_index.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 7\n")
    return p


def write_obj_zero_index(path: Path) -> Path:
    """An OBJ with the invalid index 0."""
    p = Path(path) / "zero_index.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    return p


def write_unknown_extension(path: Path) -> Path:
    """A mesh with an extension deepcloth does not read."""
    p = Path(path) / "scan.fbx"
    p.write_bytes(b"Kaydara FBX Binary  \x00" + b"\x00" * 64)
    return p


def write_missing(path: Path) -> Path:
    """A path that does not exist."""
    return Path(path) / "does_not_exist.ply"


def write_tiny(path: Path) -> Path:
    """A valid mesh 0.1 mm across: not a person in any unit."""
    p = Path(path) / "tiny.obj"
    p.write_text("v 0 0 0\nv 0.0001 0 0\nv 0 0.0001 0\nv 0 0 0.0001\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    return p


def write_points_only_ply(path: Path) -> Path:
    """A binary PLY of 6,000 surface points (with normals) of a person and no faces."""
    p = Path(path) / "points.ply"
    m = person_mesh()
    pts, fi = trimesh.sample.sample_surface_even(m, 6000, seed=3)
    nrm = m.face_normals[fi]
    header = _ply_header(
        "binary_little_endian", len(pts), None, "property float nx\nproperty float ny\nproperty float nz\n"
    )
    p.write_bytes(header + np.concatenate([pts, nrm], axis=1).astype("<f4").tobytes())
    return p


def write_mm_scan(path: Path) -> Path:
    """A person in millimetres, Z up (binary PLY)."""
    p = Path(path) / "person_mm.ply"
    to_user_frame(person_mesh(), "+z", 1000.0).export(p, file_type="ply", encoding="binary")
    return p


def write_y_up_scan(path: Path) -> Path:
    """A person in metres, Y up (OBJ)."""
    p = Path(path) / "person_y_up.obj"
    to_user_frame(person_mesh(), "+y", 1.0).export(p, file_type="obj")
    return p


CASES: dict[str, tuple] = {
    "empty": (write_empty, 65),
    "header_only": (write_header_only, 65),
    "random_bytes": (write_random_bytes, 65),
    "nan_coordinates": (write_nan_coordinates, 65),
    "face_out_of_range": (write_face_out_of_range, 65),
    "truncated_binary": (write_truncated_binary, 65),
    "absurd_count": (write_absurd_count, 65),
    "bad_list_count": (write_bad_list_count, 65),
    "obj_bad_index": (write_obj_bad_index, 65),
    "obj_zero_index": (write_obj_zero_index, 65),
    "unknown_extension": (write_unknown_extension, 65),
    "tiny": (write_tiny, 65),
    "missing": (write_missing, 66),
    "points_only_ply": (write_points_only_ply, 0),
    "mm_scan": (write_mm_scan, 0),
    "y_up_scan": (write_y_up_scan, 0),
}
"""case name -> (writer, expected exit code of ``deepcloth run`` / the error's exit_code)."""


# ----------------------------------------------------------------------------------------------
# small valid files of every format (the fuzz seeds) and the one-line mutations of a minimal PLY

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)

MINIMAL_PLY_LINES = [
    "ply",
    "format ascii 1.0",
    "element vertex 4",
    "property float x",
    "property float y",
    "property float z",
    "element face 4",
    "property list uchar int vertex_indices",
    "end_header",
    "0 0 0",
    "1 0 0",
    "0 1 0",
    "0 0 1",
    "3 0 2 1",
    "3 0 1 3",
    "3 0 3 2",
    "3 1 2 3",
]
"""A minimal valid ASCII PLY tetrahedron, one list entry per line (the mutation corpus edits one)."""


def minimal_ply(replace: dict[int, str] | None = None) -> bytes:
    """``MINIMAL_PLY_LINES`` with the lines at the given 0-based indices replaced."""
    lines = list(MINIMAL_PLY_LINES)
    for i, text in (replace or {}).items():
        lines[i] = text
    return ("\n".join(lines) + "\n").encode("ascii")


def _seed_glb() -> bytes:
    pos = TETRA_V.astype("<f4").tobytes()
    idx = TETRA_F.astype("<u4").tobytes()
    binary = pos + idx
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
            {"buffer": 0, "byteOffset": len(pos), "byteLength": len(idx)},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 1]},
            {"bufferView": 1, "componentType": 5125, "count": 12, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": [{"mesh": 0, "children": [1]}, {"matrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }
    import json

    j = json.dumps(doc).encode()
    j += b" " * (-len(j) % 4)
    body = struct.pack("<II", len(j), 0x4E4F534A) + j + struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def seed_files() -> dict[str, list[bytes]]:
    """Small valid files of every format, keyed by suffix (each reads as the tetrahedron)."""
    v, f = TETRA_V, TETRA_F
    vtxt = "".join(f"{a:g} {b:g} {c:g}\n" for a, b, c in v)
    rgb = (np.arange(12).reshape(4, 3) * 20).astype(np.uint8)
    ply_bin = _ply_header(
        "binary_little_endian", 4, 4, "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    ) + b"".join(struct.pack("<3f3B", *v[i], *rgb[i]) for i in range(4))
    ply_bin += b"".join(struct.pack("<B3i", 3, *t) for t in f)
    ply_big = _ply_header("binary_big_endian", 4, 4) + v.astype(">f4").tobytes()
    ply_big += b"".join(struct.pack(">B3i", 3, *t) for t in f[:3]) + struct.pack(">B4i", 4, 0, 1, 2, 3)
    ply_mixed = _ply_header("ascii", 4, 3) + (vtxt + "3 0 2 1\n4 0 1 3 2\n3 1 2 3\n").encode()
    obj = ("".join(f"v {a:g} {b:g} {c:g} 0.5 0.5 0.5\n" for a, b, c in v) + "vn 0 0 1\nvt 0 0\n").encode()
    obj += "".join(f"f {t[0] + 1}/1/1 {t[1] + 1}//1 {-4 + t[2]}\n" for t in f).encode()
    stl_ascii = "solid t\n" + "".join(
        "facet normal 0 0 0\nouter loop\n"
        + "".join(f"vertex {a:g} {b:g} {c:g}\n" for a, b, c in v[t])
        + "endloop\nendfacet\n"
        for t in f
    )
    stl_ascii += "endsolid t\n"
    stl_bin = b"\x00" * 80 + struct.pack("<I", 4)
    stl_bin += b"".join(struct.pack("<3f9fH", 0, 0, 0, *v[t].ravel(), 0) for t in f)
    off = ("OFF\n# a comment\n4 4 6\n" + vtxt + "".join(f"3 {a} {b} {c}\n" for a, b, c in f)).encode()
    coff = ("COFF\n4 2 0\n" + "".join(f"{a:g} {b:g} {c:g} 255 0 0 255\n" for a, b, c in v)).encode()
    coff += b"3 0 2 1\n4 0 1 3 2\n"
    pcd_head = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
    pcd_head += "WIDTH 4\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\n"
    pcd_ascii = (pcd_head + "DATA ascii\n" + "".join(f"{a:g} {b:g} {c:g} 16711680\n" for a, b, c in v)).encode()
    pcd_bin = (pcd_head + "DATA binary\n").encode() + b"".join(struct.pack("<3fI", *p, 0xFF00) for p in v)
    xyz = vtxt.encode()
    xyzn = "".join(f"{a:g} {b:g} {c:g} 0 0 1\n" for a, b, c in v).encode()
    return {
        ".ply": [minimal_ply(), ply_bin, ply_big, ply_mixed],
        ".obj": [obj],
        ".stl": [stl_ascii.encode(), stl_bin],
        ".off": [off, coff],
        ".glb": [_seed_glb()],
        ".pcd": [pcd_ascii, pcd_bin],
        ".xyz": [xyz, xyzn],
    }


def one_sentence(msg: str) -> None:
    """Assert ``msg`` is one sentence: one line, ending in a full stop, no second sentence."""
    assert "\n" not in msg, msg
    assert msg.endswith("."), msg
    body = msg[:-1]
    # no second sentence (a full stop followed by a space and a capital letter)
    assert not any(body[i] == "." and body[i + 1] == " " and body[i + 2].isupper() for i in range(len(body) - 2)), msg
