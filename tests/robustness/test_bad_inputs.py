"""Library-level robustness: every bad scan ends in the right typed error with one sentence, and no
other exception type ever escapes ``read_scan`` (the CLI-level test reuses ``corpus.CASES``)."""

from __future__ import annotations

import importlib.util
import json
import re
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from deepcloth.errors import DeepclothError, InputError, MissingInputError
from deepcloth.scan.io import read_scan
from deepcloth.scan.repair import clean

_spec = importlib.util.spec_from_file_location("deepcloth_test_corpus", Path(__file__).with_name("corpus.py"))
corpus = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("deepcloth_test_corpus", corpus)
_spec.loader.exec_module(corpus)

BAD = {name: case for name, case in corpus.CASES.items() if case[1] != 0}


_one_sentence = corpus.one_sentence


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_case_raises_typed_error(tmp_path, name):
    writer, code = BAD[name]
    path = writer(tmp_path)
    with pytest.raises(DeepclothError) as info:
        read_scan(path)
    err = info.value
    assert err.exit_code == code
    assert isinstance(err, MissingInputError if code == 66 else InputError)
    assert path.name in str(err)
    _one_sentence(str(err))


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="counts open descriptors through /proc")
def test_no_file_handle_leaks_after_bad_inputs(tmp_path):
    """R20: reading every bad case of the corpus (each refused) leaves no descriptor open."""
    import gc
    import os

    paths = [BAD[name][0](tmp_path / name) for name in sorted(BAD) if not (tmp_path / name).mkdir()]
    gc.collect()
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(3):
        for path in paths:
            with pytest.raises(DeepclothError):
                read_scan(path)
    gc.collect()
    assert len(os.listdir("/proc/self/fd")) <= before


def test_expected_messages(tmp_path):
    """The exact message of every bad case (a regex matched in full after ``Scan <path> ``)."""
    cases = {
        "empty": r"is empty \(0 bytes\)\.",
        "header_only": r"is a header-only PLY: it declares 8 vertices but holds no data\.",
        "random_bytes": r"is not a PLY file \(it does not start with 'ply'\)\.",
        "nan_coordinates": r"has 1 vertices with NaN or infinite coordinates \(first: vertex 2\)\.",
        "face_out_of_range": r"has face 1 referring to vertex 99 but only 4 vertices exist\.",
        "truncated_binary": r"is truncated: its body ends inside PLY face \d+\.",
        "absurd_count": r"declares 2,000,000,000 vertices, above the limit of 50,000,000\.",
        "bad_list_count": r"has a bad list length 2 in PLY face 1 \(property 'vertex_indices'\)\.",
        "obj_bad_index": r"has a face on line 5 referring to vertex 7 but only 3 vertices exist\.",
        "obj_zero_index": r"has the invalid face index 0 on line 4 \(OBJ counts from 1\)\.",
        "unknown_extension": r"has the unknown extension '\.fbx' \(accepted: \.ply, \.obj, \.stl, \.off, \.glb, "
        r"\.pcd, \.xyz, \.xyzn, \.xyzrgb or a COLMAP folder\)\.",
        "tiny": r"is 0\.000173 units across, too small to be a person in any unit \(m, dm, cm, mm\)\.",
        "missing": r"does not exist\.",
    }
    assert set(cases) == set(BAD)
    for name, pattern in cases.items():
        case_dir = tmp_path / name
        case_dir.mkdir()
        path = corpus.CASES[name][0](case_dir)
        with pytest.raises(DeepclothError) as info:
            read_scan(path)
        msg, prefix = str(info.value), f"Scan {path} "
        assert msg.startswith(prefix) and re.fullmatch(pattern, msg[len(prefix) :]), (name, msg)


def test_points_only_ply_takes_point_route_and_yields_mesh(tmp_path):
    scan = read_scan(corpus.write_points_only_ply(tmp_path))
    assert scan.kind == "points" and scan.n_faces == 0 and scan.normals is not None
    out = clean(scan, poisson_depth=7)
    assert len(out.faces) > 1000
    assert out.report["steps"]["poisson"]["faces"] > 0
    assert abs(out.report["height_m"] - 1.75) < 0.05


def test_mm_scan_detected_and_converted(tmp_path):
    scan = read_scan(corpus.write_mm_scan(tmp_path))
    assert scan.vertices[:, 2].max() > 1000  # the file really is in millimetres
    out = clean(scan)
    assert out.frame.units == "mm" and out.frame.up == "+z"
    assert abs(out.vertices[:, 2].max() - 1.75) < 1e-3 and abs(out.vertices[:, 2].min()) < 1e-9


def test_y_up_scan_detected(tmp_path):
    out = clean(read_scan(corpus.write_y_up_scan(tmp_path)))
    assert out.frame.up == "+y" and out.frame.units == "m"
    ext = out.vertices.max(axis=0) - out.vertices.min(axis=0)
    assert np.argmax(ext) == 2 and abs(ext[2] - 1.75) < 1e-3


# ----------------------------------------------------------------------------------------------
# fuzzing: only InputError may come out


def _only_input_errors(path: Path) -> None:
    try:
        read_scan(path)
    except InputError as err:
        _one_sentence(str(err))


def test_every_truncation_of_binary_ply(tmp_path):
    good = corpus.person_mesh().export(file_type="ply", encoding="binary")
    p = tmp_path / "cut.ply"
    for cut in np.linspace(1, len(good) - 1, 60).astype(int):
        p.write_bytes(good[:cut])
        with pytest.raises(InputError):
            read_scan(p)


def test_byte_flips_in_ply_header_and_body(tmp_path):
    good = bytearray(corpus.person_mesh().export(file_type="ply", encoding="binary"))
    rng = np.random.default_rng(1)
    p = tmp_path / "flip.ply"
    header_len = good.find(b"end_header") + 11
    for i in range(120):
        bad = bytearray(good)
        lo, hi = (0, header_len) if i % 2 else (header_len, len(good))
        for pos in rng.integers(lo, hi, 4):
            bad[pos] = int(rng.integers(0, 256))
        p.write_bytes(bytes(bad))
        _only_input_errors(p)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl", ".off", ".glb", ".pcd", ".xyz"])
def test_random_bytes_every_format(tmp_path, suffix):
    rng = np.random.default_rng(abs(hash(suffix)) % 1000)
    p = tmp_path / f"junk{suffix}"
    for n in (1, 7, 84, 300, 5000):
        p.write_bytes(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        with pytest.raises(InputError):
            read_scan(p)


def test_text_junk_every_format(tmp_path):
    for suffix in (".ply", ".obj", ".off", ".pcd", ".xyz", ".stl"):
        p = tmp_path / f"words{suffix}"
        p.write_text("solid hello\nv a b c\nf 1 2 3\nOFF\n1 2 3\n")
        with pytest.raises(InputError):
            read_scan(p)


def _glb(doc: dict, binary: bytes) -> bytes:
    j = json.dumps(doc).encode()
    j += b" " * (-len(j) % 4)
    binary += b"\x00" * (-len(binary) % 4)
    body = struct.pack("<II", len(j), 0x4E4F534A) + j + struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _triangle_doc(count=3, uri=None, view_len=36):
    buf = {"byteLength": 36}
    if uri:
        buf["uri"] = uri
    return {
        "asset": {"version": "2.0"},
        "buffers": [buf],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": view_len}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }


def test_crafted_glb_files(tmp_path):
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()
    p = tmp_path / "crafted.glb"
    crafted = {
        "accessor past its view": _glb(_triangle_doc(count=1000), tri),
        "view past its buffer": _glb(_triangle_doc(view_len=4000), tri),
        "external uri": _glb(_triangle_doc(uri="../../etc/passwd"), tri),
        "bad json": b"glTF" + struct.pack("<II", 2, 28) + struct.pack("<II", 8, 0x4E4F534A) + b"{not js}",
        "wrong length": _glb(_triangle_doc(), tri)[:-4],
    }
    for _name, blob in crafted.items():
        p.write_bytes(blob)
        with pytest.raises(InputError) as info:
            read_scan(p)
        _one_sentence(str(info.value))
    cyc = _triangle_doc()
    cyc["nodes"] = [{"mesh": 0, "children": [1]}, {"children": [0]}]
    p.write_bytes(_glb(cyc, tri))
    with pytest.raises(InputError, match="cycle|parent"):
        read_scan(p)


def test_crafted_colmap_models(tmp_path):
    """Sparse models whose records point at missing images or lie about their sizes are refused
    before pycolmap reads them."""
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    cams = struct.pack("<Q", 1) + struct.pack("<IiQQ", 1, 0, 640, 480) + struct.pack("<3d", 500, 320, 240)
    imgs = struct.pack("<Q", 0)
    pt = struct.pack("<Q3d3BdQ", 1, 0.0, 0.0, 0.0, 1, 2, 3, 0.5, 1) + struct.pack("<II", 7, 0)
    (model / "cameras.bin").write_bytes(cams)
    (model / "images.bin").write_bytes(imgs)
    (model / "points3D.bin").write_bytes(struct.pack("<Q", 1) + pt)
    with pytest.raises(InputError, match="missing image"):
        read_scan(tmp_path)
    (model / "points3D.bin").write_bytes(struct.pack("<Q", 10**12) + pt)
    with pytest.raises(InputError, match="too short"):
        read_scan(tmp_path)
    (model / "cameras.bin").write_bytes(struct.pack("<Q", 1) + struct.pack("<IiQQ", 1, 99, 640, 480))
    with pytest.raises(InputError, match="unknown model"):
        read_scan(model)
    empty = tmp_path / "nothing"
    empty.mkdir()
    with pytest.raises(InputError, match="COLMAP"):
        read_scan(empty)


@pytest.mark.parametrize("text", [False, True])
def test_mutated_colmap_models_never_reach_pycolmap_broken(tmp_path, text):
    """Truncated or byte-flipped sparse models end in InputError or read fine; pycolmap (native
    code) must never be handed one that crashes the process."""
    import shutil

    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48, params=[40, 32, 24], camera_id=1))
    for x in corpus.person_mesh().vertices[::60]:
        rec.add_point3D(np.asarray(x, float), pycolmap.Track(), np.array([1, 2, 3], np.uint8))
    good = tmp_path / "good"
    good.mkdir()
    (rec.write_text if text else rec.write)(str(good))
    ext = ".txt" if text else ".bin"
    rng = np.random.default_rng(11)
    outcomes = {"read": 0, "refused": 0}
    for i in range(45):
        model = tmp_path / f"m{i}"
        shutil.copytree(good, model)
        f = (model / str(rng.choice(["cameras", "images", "points3D"]))).with_suffix(ext)
        b = bytearray(f.read_bytes())
        if i % 3 == 0:
            b = b[: int(rng.integers(0, len(b)))]
        else:
            for pos in rng.integers(0, len(b), int(rng.integers(1, 6))):
                b[pos] = int(rng.integers(0, 256)) if i % 3 == 1 else ord(str(rng.choice(list("0123456789-.e "))))
        f.write_bytes(bytes(b))
        try:
            read_scan(model)
            outcomes["read"] += 1
        except InputError as err:
            _one_sentence(str(err))
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0


def test_ply_positions_declared_as_lists_refused(tmp_path):
    p = tmp_path / "listy.ply"
    header = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty list uchar float x\nproperty float y\nproperty float z\nend_header\n"
    p.write_bytes(header + b"2 0 1 0 0\n1 0 0 0\n")
    with pytest.raises(InputError, match="'x'"):
        read_scan(p)


@pytest.mark.parametrize("make", ["write_absurd_count", "write_bad_list_count"])
def test_files_a_native_loader_mishandles_end_in_exit_65_in_a_subprocess(tmp_path, make):
    """R15, PyMeshLab #229-style: files that PyMeshLab's own PLY loader mishandles (it tries to
    allocate 2 billion vertices, or accepts a face of two corners) are refused by deepcloth's
    validation before any native call: `deepcloth run`, in a subprocess, exits 65 with one sentence
    and no traceback. The native loader is run in a subprocess too, to show what validation spares."""
    import os
    import subprocess

    from tests.conftest import REPO
    from tests.robustness import corpus

    path = getattr(corpus, make)(tmp_path)
    native = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, pymeshlab\nms = pymeshlab.MeshSet()\n"
            "try:\n    ms.load_new_mesh(sys.argv[1]); print('loaded', ms.current_mesh().face_number())\n"
            "except BaseException as e:\n    print('raised', type(e).__name__)\n",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    # what the native loader does with it: crash (a signal), exhaust memory, or load it as if valid
    assert native.returncode != 0 or "MemoryError" in native.stdout or "loaded" in native.stdout, native.stdout
    r = subprocess.run(
        [sys.executable, "-m", "deepcloth.cli", "run", str(path), "--out", str(tmp_path / "run"), "--until", "cleanup"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
        env={**os.environ, "WARP_QUIET": "1"},
    )
    assert r.returncode == 65, r.stderr
    assert "Traceback" not in r.stderr and "error:" in r.stderr
