"""The run folder as a user meets it (issue #13): a user's folder is never written into or cleaned
up, a refused concurrent run changes nothing, every committed file is checked before it is served,
a folder given as the scan is refused before it is read."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deepcloth.pipeline import store
from tests.conftest import EXAMPLE_SCAN, REPO
from tests.robustness import corpus

DEEPCLOTH = [sys.executable, "-m", "deepcloth.cli"]


def dc(*args, timeout=600):
    env = {**os.environ, "WARP_QUIET": "1"}
    return subprocess.run(
        [*DEEPCLOTH, *map(str, args)], capture_output=True, text=True, env=env, cwd=REPO, timeout=timeout
    )


def listing(root: Path) -> dict[str, bytes | None]:
    return {p.relative_to(root).as_posix(): (p.read_bytes() if p.is_file() else None) for p in root.rglob("*")}


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("scan") / "person.ply"
    corpus.person_mesh().export(p, file_type="ply", encoding="binary")
    return p


def test_a_users_folder_is_refused_and_nothing_in_it_changes(tmp_path):
    """The command of issue #13.1: a non-empty folder that is not a run folder -> exit 74, untouched."""
    u = tmp_path / "u"
    (u / "cleanup").mkdir(parents=True)
    (u / "cleanup" / "thesis.tex").write_text("x\n")
    (u / ".tmp-notes").write_text("x\n")
    (u / "config.yaml").write_text("mine\n")
    before = listing(u)
    r = dc("run", EXAMPLE_SCAN, "--out", u, "--until", "cleanup")
    assert r.returncode == 74, r.stderr
    assert "not a deepcloth run folder" in " ".join(r.stderr.split()) and "Traceback" not in r.stderr
    assert listing(u) == before  # no file deleted, none overwritten, none added (not even .lock or logs/)
    r = dc("stage", "cleanup", "--run", u, "--scan", EXAMPLE_SCAN)
    assert r.returncode == 74 and listing(u) == before


def test_a_refused_concurrent_run_leaves_the_folder_as_it_was(tmp_path, small_scan):
    """Issue #13.2: the second writer exits 74 before it writes run.json, config.yaml or a log."""
    run_dir = tmp_path / "R"
    assert dc("-q", "run", small_scan, "--out", run_dir, "--until", "cleanup").returncode == 0
    other = tmp_path / "other.ply"
    other.write_bytes(small_scan.read_bytes() + b"\n")  # another scan
    with store.run_lock(run_dir):  # this test process is the writer in progress
        before = listing(run_dir)
        r = dc("run", other, "--out", run_dir, "--until", "cleanup", "--set", "cleanup.target_faces=1234")
        assert r.returncode == 74 and "in use by another deepcloth process" in " ".join(r.stderr.split())
        r2 = dc("stage", "cleanup", "--run", run_dir, "--scan", other, "--lock-timeout", "0")
        assert r2.returncode == 74, r2.stderr
        assert listing(run_dir) == before
    assert json.loads((run_dir / "run.json").read_text())["scan"] == str(small_scan.resolve())
    rows = json.loads(dc("status", run_dir, "--json").stdout)
    assert rows[0]["stage"] == "cleanup" and rows[0]["state"] == "done"
    r = dc("stage", "cleanup", "--run", run_dir)
    assert r.returncode == 0 and "cached" in r.stderr, r.stderr


@pytest.fixture(scope="module")
def example_segment(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("example") / "R"
    r = dc("-q", "run", EXAMPLE_SCAN, "--out", run_dir, "--until", "segment")
    assert r.returncode == 0, r.stderr
    return run_dir


def test_a_truncated_garment_file_is_recomputed(example_segment):
    """Issue #13.3: `truncate -s 0 R/segment/upper.ply`, then a rerun must recompute segment."""
    run_dir = example_segment
    manifest = json.loads((run_dir / "segment" / "manifest.json").read_text())
    written = {p.relative_to(run_dir / "segment").as_posix() for p in (run_dir / "segment").rglob("*") if p.is_file()}
    listed = {f["path"] for f in manifest["files"].values()} | set(manifest["extra_files"])
    assert written - listed == {"manifest.json", store.MARKER}  # every file the stage wrote is listed
    upper = run_dir / "segment" / "upper.ply"
    assert manifest["extra_files"]["upper.ply"]["sha256"] == store.sha256_file(upper)
    os.truncate(upper, 0)
    rows = {row["stage"]: row["state"] for row in json.loads(dc("status", run_dir, "--json").stdout)}
    assert rows["cleanup"] == rows["align"] == "done" and rows["segment"] == "missing"
    r = dc("run", EXAMPLE_SCAN, "--out", run_dir, "--until", "segment")
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stderr.split())
    assert "cleanup: cached" in text and "align: cached" in text and "segment: computing" in text, r.stderr
    assert upper.stat().st_size > 0


def test_a_folder_that_is_no_scan_is_refused_without_reading_it(tmp_path):
    """Issue #13.8: `deepcloth run .venv` exits 65 at once (the folder's files are not hashed)."""
    folder = tmp_path / "venv"
    (folder / "lib").mkdir(parents=True)
    with open(folder / "lib" / "huge.so", "wb") as f:  # 8 GB, sparse: hashing it would take a minute
        f.truncate(8 << 30)
    t = time.perf_counter()
    r = dc("run", folder, "--out", tmp_path / "R", timeout=60)
    wall = time.perf_counter() - t
    assert r.returncode == 65, r.stderr
    assert "neither a COLMAP workspace" in " ".join(r.stderr.split())
    assert wall < 20, wall
    assert not (tmp_path / "R").exists()
