"""Fuzz every scan reader (hypothesis, on bytes): only InputError, with one sentence, may come out.

Each example starts from a small valid file of the format (``corpus.seed_files``, built in code) and
applies a few mutations: byte flips, insertions, deletions, truncations, repeated slices, and the
replacement of one text token by a hostile one (``inf``, ``nan``, a 20-digit index, the vertex
count...). A pure random byte string is drawn too. RecursionError, MemoryError, IndexError,
ValueError, OverflowError... escaping a reader fail the test.

The default run is bounded (``FAST_EXAMPLES`` per format, derandomized: the same examples every
run, no deadline); the long run is marked ``slow`` (``pytest -m slow tests/robustness/test_fuzz.py``,
``DEEPCLOTH_FUZZ_EXAMPLES`` examples per format, random, so each run explores new inputs).
"""

from __future__ import annotations

import os
import re
import struct

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from deepcloth.errors import InputError  # noqa: E402
from deepcloth.scan.io import read_scan  # noqa: E402
from tests.robustness import corpus  # noqa: E402

SEEDS = corpus.seed_files()
FORMATS = sorted(SEEDS)
FAST_EXAMPLES = 1000
SLOW_EXAMPLES = int(os.environ.get("DEEPCLOTH_FUZZ_EXAMPLES", "20000"))

HOSTILE_NUMBERS = [
    b"inf",
    b"-inf",
    b"nan",
    b"-1",
    b"0",
    b"1",
    b"2",
    b"3",
    b"4",
    b"5",
    b"255",
    b"256",
    b"65536",
    b"2147483648",
    b"4294967296",
    b"2000000000",
    b"99999999999999999999",
    b"-99999999999999999999",
    b"1e300",
    b"-1e300",
    b"1e-300",
    b"2.5",
    b"-0",
]
HOSTILE_WORDS = [
    b"0x10",
    b"1_0",
    b"\xb2",
    b"",
    b"\x00",
    b"\n",
    b"#",
    b"/",
    b"//",
    b"list",
    b"uchar",
    b"double",
    b"element",
    b"vertex",
    b"face",
    b"end_header",
    b"ascii",
    b"binary",
    b"binary_big_endian",
    b"{}",
    b"[]",
    b"null",
    b'"',
    b"[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[",
]
HOSTILE = HOSTILE_NUMBERS + HOSTILE_WORDS
_TOKEN = re.compile(rb"[^\s,\[\]{}:/]+")
_NUMBER = re.compile(rb"-?[0-9][0-9.e+-]*")


@st.composite
def mutated(draw, seeds: list[bytes]) -> bytes:
    if draw(st.integers(0, 19)) == 0:
        return draw(st.binary(min_size=1, max_size=512))
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.sampled_from([1, 1, 1, 2, 2, 3, 4]))):
        op = draw(
            st.sampled_from(["number", "number", "number", "token", "flip", "insert", "delete", "truncate", "repeat"])
        )
        n = len(data)
        if op in ("number", "token"):
            spans = [m.span() for m in (_NUMBER if op == "number" else _TOKEN).finditer(data)]
            if not spans:
                continue
            a, b = draw(st.sampled_from(spans))
            data[a:b] = draw(st.sampled_from(HOSTILE_NUMBERS if op == "number" else HOSTILE))
        elif op == "flip" and n:
            data[draw(st.integers(0, n - 1))] = draw(st.integers(0, 255))
        elif op == "insert":
            at = draw(st.integers(0, n))
            data[at:at] = draw(st.binary(min_size=1, max_size=8) | st.sampled_from(HOSTILE))
        elif op == "delete" and n:
            at = draw(st.integers(0, n - 1))
            del data[at : at + draw(st.integers(1, 16))]
        elif op == "truncate" and n:
            del data[draw(st.integers(0, n - 1)) :]
        elif op == "repeat" and n:
            at = draw(st.integers(0, n - 1))
            piece = data[at : at + draw(st.integers(1, 64))]
            data[at:at] = piece * draw(st.integers(1, 3))
    return bytes(data)


def _only_input_error(path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        read_scan(path)
    except InputError as err:
        corpus.one_sentence(str(err))


def _fuzz_format(tmp_dir, suffix: str, examples: int, derandomize: bool) -> None:
    path = tmp_dir / f"fuzz{suffix}"

    @settings(
        max_examples=examples,
        derandomize=derandomize,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(mutated(SEEDS[suffix]))
    def run(data):
        _only_input_error(path, data)

    with np.errstate(all="ignore"):
        run()


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@pytest.mark.parametrize("suffix", FORMATS)
def test_fuzz_reader(fuzz_dir, suffix):
    _fuzz_format(fuzz_dir, suffix, FAST_EXAMPLES, derandomize=True)


@pytest.mark.slow
@pytest.mark.parametrize("suffix", FORMATS)
def test_fuzz_reader_long(fuzz_dir, suffix):
    _fuzz_format(fuzz_dir, suffix, SLOW_EXAMPLES, derandomize=False)


# ----------------------------------------------------------------------------------------------
# COLMAP sparse models: one of the three files mutated


def _colmap_seed(folder, text: bool):
    """A tiny sparse model (1 camera, 1 image observing 2 of 4 points) in .bin or .txt."""
    folder.mkdir(parents=True, exist_ok=True)
    pts = corpus.TETRA_V
    if text:
        (folder / "cameras.txt").write_text("# cams\n1 SIMPLE_PINHOLE 64 48 40 32 24\n")
        (folder / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n10 10 1 11 12 2\n")
        rows = [f"{i + 1} {x:g} {y:g} {z:g} 10 20 30 0.5" for i, (x, y, z) in enumerate(pts)]
        rows[0] += " 1 0"
        rows[1] += " 1 1"
        (folder / "points3D.txt").write_text("\n".join(rows) + "\n")
        return
    cams = struct.pack("<Q", 1) + struct.pack("<IiQQ", 1, 0, 64, 48) + struct.pack("<3d", 40, 32, 24)
    img = struct.pack("<I7dI", 1, 1, 0, 0, 0, 0, 0, 0, 1) + b"a.png\x00" + struct.pack("<Q", 2)
    img += struct.pack("<2dQ", 10, 10, 1) + struct.pack("<2dQ", 11, 12, 2)
    points = struct.pack("<Q", 4)
    for i, p in enumerate(pts):
        track = [(1, i)] if i < 2 else []
        points += struct.pack("<Q3d3BdQ", i + 1, *p, 10, 20, 30, 0.5, len(track))
        points += b"".join(struct.pack("<II", *t) for t in track)
    (folder / "cameras.bin").write_bytes(cams)
    (folder / "images.bin").write_bytes(struct.pack("<Q", 1) + img)
    (folder / "points3D.bin").write_bytes(points)


def _fuzz_colmap(tmp_dir, text: bool, examples: int, derandomize: bool) -> None:
    pytest.importorskip("pycolmap")
    ext = ".txt" if text else ".bin"
    good = tmp_dir / f"good{ext[1:]}"
    _colmap_seed(good, text)
    assert read_scan(good).n_vertices == 4
    blobs = {n: (good / f"{n}{ext}").read_bytes() for n in ("cameras", "images", "points3D")}
    model = tmp_dir / f"model{ext[1:]}"
    model.mkdir(exist_ok=True)

    @settings(
        max_examples=examples,
        derandomize=derandomize,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(st.sampled_from(sorted(blobs)), st.data())
    def run(which, data):
        for n, b in blobs.items():
            (model / f"{n}{ext}").write_bytes(b)
        (model / f"{which}{ext}").write_bytes(data.draw(mutated([blobs[which]])))
        try:
            read_scan(model)
        except InputError as err:
            corpus.one_sentence(str(err))

    with np.errstate(all="ignore"):
        run()


@pytest.mark.parametrize("text", [False, True])
def test_fuzz_colmap(fuzz_dir, text):
    _fuzz_colmap(fuzz_dir, text, FAST_EXAMPLES // 4, derandomize=True)


@pytest.mark.slow
@pytest.mark.parametrize("text", [False, True])
def test_fuzz_colmap_long(fuzz_dir, text):
    _fuzz_colmap(fuzz_dir, text, SLOW_EXAMPLES // 4, derandomize=False)
