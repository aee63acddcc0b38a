"""The one-line mutation corpus (as pytorch3d tests its PLY reader): each case changes one line of a
minimal valid ASCII PLY (``corpus.MINIMAL_PLY_LINES``) and pins the EXACT message the reader gives
(a regex, matched in full after ``Scan <path> ``). A few OFF/OBJ and declared-count cases follow.
Every case must end in InputError (exit 65), never in another exception (exit 70)."""

from __future__ import annotations

import re
import struct

import pytest

from deepcloth.errors import InputError
from deepcloth.scan.io import MAX_FACES, MAX_SCAN_BYTES, MAX_VERTICES, read_scan
from tests.robustness import corpus

_TRUNC = r"is truncated: its ASCII PLY body ends inside face 4\."
_AFTER = (
    r"holds {} after the last element its PLY header declares \(the header's element counts do not match the data\)\."
)
_NONINT_ITEMS = r"has non-integer list items in PLY face property 'vertex_indices'\."

# name -> ({line index: new line}, regex of the message after "Scan <path> ")
PLY_MUTATIONS: dict[str, tuple[dict[int, str], str]] = {
    "magic": ({0: "plx"}, r"is not a PLY file \(it does not start with 'ply'\)\."),
    "format": (
        {1: "format binary_middle_endian 1.0"},
        r"has an unknown PLY format line 'format binary_middle_endian 1\.0'\.",
    ),
    "count_word": ({2: "element vertex four"}, r"has a malformed PLY element line 3: 'element vertex four'\."),
    "count_negative": ({2: "element vertex -4"}, r"has a malformed PLY element line 3: 'element vertex -4'\."),
    "vertex_zero": ({2: "element vertex 0"}, r"declares 0 vertices\."),
    "vertex_absurd": (
        {2: "element vertex 2000000000"},
        r"declares 2,000,000,000 vertices, above the limit of 50,000,000\.",
    ),
    "vertex_one_more": (
        {2: "element vertex 5"},
        r"has a bad list length 1 in PLY face 0 \(property 'vertex_indices'\)\.",
    ),
    "property_type": ({3: "property float128 x"}, r"has a malformed PLY property line 4: 'property float128 x'\."),
    "list_float_count": (
        {7: "property list float int vertex_indices"},
        r"has a PLY list property with bad types on line 8\.",
    ),
    "no_x": ({3: "property float w"}, r"has no 'x' property on its PLY vertices\."),
    "property_first": ({2: "comment no element"}, r"declares a PLY property before any element \(line 4\)\."),
    "no_end_header": ({8: "end_head"}, r"has no 'end_header' line in its first 1024 KiB\."),
    "no_vertex_element": ({2: "element point 4"}, r"has no 'vertex' element in its PLY header\."),
    "element_without_properties": (
        {3: "element extra 1"},
        r"declares PLY element 'vertex' without properties\.",
    ),
    "nan_coordinate": ({10: "nan 0 0"}, r"has 1 vertices with NaN or infinite coordinates \(first: vertex 1\)\."),
    "inf_coordinate": ({10: "inf 0 0"}, r"has 1 vertices with NaN or infinite coordinates \(first: vertex 1\)\."),
    "word_coordinate": ({10: "1 zero 0"}, r"has a non-numeric value 'zero' in its PLY vertex data\."),
    "short_vertex": ({12: "0 0"}, r"has a bad list length 0 in PLY face 0 \(property 'vertex_indices'\)\."),
    # issue 13 item 5: these escaped as OverflowError / ValueError (exit 70)
    "face_count_inf": ({13: "inf 0 1 2"}, r"has a non-integer list length 'inf' in PLY face 0\."),
    "face_count_inf_later": ({15: "inf 0 3 2"}, r"has a non-integer list length 'inf' in PLY face 2\."),
    "face_count_nan": ({13: "nan 0 1 2"}, r"has a non-integer list length 'nan' in PLY face 0\."),
    "face_count_fraction": ({13: "2.5 0 1"}, r"has a non-integer list length '2\.5' in PLY face 0\."),
    "face_count_two": ({13: "2 0 1"}, r"has a bad list length 2 in PLY face 0 \(property 'vertex_indices'\)\."),
    "face_count_1025": (
        {13: "1025 " + " ".join(["0"] * 1025)},
        r"has a bad list length 1025 in PLY face 0 \(property 'vertex_indices'\)\.",
    ),
    # issue 13 item 11: an index EQUAL to the vertex count (one past the end)
    "index_equal_count": ({16: "3 1 2 4"}, r"has face 3 referring to vertex 4 but only 4 vertices exist\."),
    "index_far": ({16: "3 1 2 99"}, r"has face 3 referring to vertex 99 but only 4 vertices exist\."),
    "index_negative": ({16: "3 1 2 -1"}, r"has a negative vertex index in face 3\."),
    "index_huge": (
        {16: "3 1 2 99999999999999999999"},
        r"has list items out of range for type i4 in PLY face property 'vertex_indices'\.",
    ),
    "index_1e300": (
        {16: "3 1 2 1e300"},
        r"has list items out of range for type i4 in PLY face property 'vertex_indices'\.",
    ),
    "index_fraction": ({16: "3 1 2 2.5"}, _NONINT_ITEMS),
    "index_inf": ({16: "3 1 2 inf"}, _NONINT_ITEMS),
    "index_nan": ({16: "3 1 2 nan"}, _NONINT_ITEMS),
    "index_uint_negative": (
        {7: "property list uchar uint vertex_indices", 16: "3 1 2 -1"},
        r"has list items out of range for type u4 in PLY face property 'vertex_indices'\.",
    ),
    "index_short_overflow": (
        {7: "property list uchar short vertex_indices", 16: "3 1 2 40000"},
        r"has list items out of range for type i2 in PLY face property 'vertex_indices'\.",
    ),
    # issue 13 item 5: 'element face 0' followed by face data escaped as ValueError (exit 70)
    "face_zero_with_data": ({6: "element face 0"}, _AFTER.format("16 values")),
    "face_one_fewer": ({6: "element face 3"}, _AFTER.format("4 values")),
    "face_one_more": ({6: "element face 5"}, _TRUNC),
    "face_extra_value": ({16: "3 1 2 3 7"}, _AFTER.format("1 value")),
}


def _message(path, data: bytes) -> str:
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        read_scan(path)
    msg = str(info.value)
    corpus.one_sentence(msg)
    return msg


def _assert_message(path, data: bytes, pattern: str) -> None:
    msg = _message(path, data)
    prefix = f"Scan {path} "
    assert msg.startswith(prefix), msg
    assert re.fullmatch(pattern, msg[len(prefix) :]), msg


def test_minimal_ply_is_valid(tmp_path):
    p = tmp_path / "m.ply"
    p.write_bytes(corpus.minimal_ply())
    scan = read_scan(p)
    assert scan.n_vertices == 4 and scan.n_faces == 4 and not scan.notes


@pytest.mark.parametrize("name", sorted(PLY_MUTATIONS))
def test_ply_one_line_mutation(tmp_path, name):
    replace, pattern = PLY_MUTATIONS[name]
    _assert_message(tmp_path / "m.ply", corpus.minimal_ply(replace), pattern)


def test_ply_non_ascii_count(tmp_path):
    """'4²' passes str.isdigit() but not int(): it must be a malformed line, not a ValueError."""
    data = corpus.minimal_ply().replace(b"element vertex 4\n", "element vertex 4\u00b2\n".encode("latin-1"))
    _assert_message(tmp_path / "m.ply", data, r"has non-ASCII bytes in its PLY header\.")


def test_element_face_zero_without_data_is_a_point_cloud(tmp_path):
    lines = corpus.MINIMAL_PLY_LINES
    p = tmp_path / "m.ply"
    p.write_bytes(("\n".join(lines[:6] + ["element face 0"] + lines[7:13]) + "\n").encode())
    scan = read_scan(p)
    assert scan.kind == "points" and scan.n_vertices == 4


def test_binary_empty_first_list_of_other_property(tmp_path):
    """A non-face list property whose first row is empty (binary fast path) used to raise ValueError."""
    header = corpus._ply_header("binary_little_endian", 4, 0, "property list uchar int tags\n")
    p = tmp_path / "m.ply"
    verts = b"".join(struct.pack("<3fB", *v, 0) for v in corpus.TETRA_V)
    p.write_bytes(header + verts)
    assert read_scan(p).n_vertices == 4


# ----------------------------------------------------------------------------------------------
# OFF and OBJ

_OFF = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"

TEXT_MUTATIONS: dict[str, tuple[str, str, str, str]] = {
    # name -> (suffix, old line, new line, regex after "Scan <path> ")
    "off_index_20_digits": (
        ".off",
        "3 1 2 3",
        "3 0 1 99999999999999999999",
        r"has face 3 referring to vertex 99999999999999999999 but only 4 vertices exist\.",
    ),
    "off_index_equal_count": (
        ".off",
        "3 1 2 3",
        "3 1 2 4",
        r"has face 3 referring to vertex 4 but only 4 vertices exist\.",
    ),
    "off_index_negative": (".off", "3 1 2 3", "3 1 2 -1", r"has a negative vertex index in face 3\."),
    "off_index_word": (".off", "3 1 2 3", "3 1 2 x", r"has a non-integer index in face 3\."),
    "off_count_inf": (".off", "3 1 2 3", "inf 1 2 3", r"has a non-integer index in face 3\."),
    "off_counts_superscript": (".off", "4 4 0", "4\u00b2 4 0", r"has no valid 'vertices faces edges' count line\."),
    "off_vertices_absurd": (
        ".off",
        "4 4 0",
        "2000000000 4 0",
        r"declares 2,000,000,000 vertices, above the limit of 50,000,000\.",
    ),
    "off_faces_absurd": (
        ".off",
        "4 4 0",
        "4 200000000 0",
        r"declares 200,000,000 faces, above the limit of 100,000,000\.",
    ),
    "obj_index_equal_count": (
        ".obj",
        "f 2 3 4",
        "f 2 3 5",
        r"has a face on line 8 referring to vertex 5 but only 4 vertices exist\.",
    ),
    "obj_index_20_digits": (
        ".obj",
        "f 2 3 4",
        "f 2 3 99999999999999999999",
        r"has a face on line 8 referring to vertex 99999999999999999999 but only 4 vertices exist\.",
    ),
}


@pytest.mark.parametrize("name", sorted(TEXT_MUTATIONS))
def test_text_one_line_mutation(tmp_path, name):
    suffix, old, new, pattern = TEXT_MUTATIONS[name]
    base = _OFF if suffix == ".off" else _OBJ
    assert old in base
    _assert_message(tmp_path / f"m{suffix}", base.replace(old, new, 1).encode("latin-1"), pattern)


# ----------------------------------------------------------------------------------------------
# declared counts that cannot fit: refused before anything is allocated, the limit named


def test_declared_counts_above_memory_limit(tmp_path):
    """40 M vertices and 90 M faces pass the count limits but need ~6.7 GiB: refused from the header alone."""
    nv, nf = 40_000_000, 90_000_000
    assert nv <= MAX_VERTICES and nf <= MAX_FACES
    data = corpus._ply_header("binary_little_endian", nv, nf) + b"\x00" * 64
    limit = MAX_SCAN_BYTES // 1024**3
    _assert_message(
        tmp_path / "big.ply",
        data,
        rf"declares 40,000,000 vertices and 90,000,000 faces, which need about 6\.7 GiB to read, "
        rf"above the limit of {limit} GiB\.",
    )


def test_declared_counts_above_file_size(tmp_path):
    data = corpus._ply_header("binary_little_endian", 1_000_000, 0) + b"\x00" * 64
    _assert_message(
        tmp_path / "short.ply",
        data,
        r"is truncated or its header is wrong: the declared elements need at least 12,000,000 bytes but the body holds 64\.",
    )


def test_pcd_and_stl_counts_name_the_limit(tmp_path):
    pcd = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 60000000\nDATA binary\n" + b"\x00" * 12
    _assert_message(tmp_path / "p.pcd", pcd, r"declares 60,000,000 points, above the limit of 50,000,000\.")
    pcd = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1000\nDATA binary\n" + b"\x00" * 12
    _assert_message(tmp_path / "q.pcd", pcd, r"is truncated: 1,000 PCD points need 12,000 bytes but 12 remain\.")
