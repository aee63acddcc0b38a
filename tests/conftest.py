"""Shared fixtures. Tests build their inputs in code; ../shared/data is optional (skip if absent)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("WARP_QUIET", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
EXAMPLE_SCAN = REPO / "examples" / "scan_casualsuit.obj"


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"third-party data folder {SHARED_DATA} is absent")
    return SHARED_DATA


EXAMPLE_RUN: dict = {}
"""Wall time of the session's one full run of the bundled example (``example_run``)."""


@pytest.fixture(scope="session")
def example_run(tmp_path_factory) -> Path:
    """The bundled example through every stage with the default config (once per session): the
    run folder. Tests that change it work on a copy."""
    run_dir = tmp_path_factory.mktemp("example") / "run"
    t = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "deepcloth.cli", "-q", "run", str(EXAMPLE_SCAN), "--out", str(run_dir)],
        capture_output=True,
        text=True,
        env={**os.environ, "WARP_QUIET": "1"},
        cwd=REPO,
        timeout=1200,
    )
    assert r.returncode == 0, r.stderr
    EXAMPLE_RUN["wall"] = time.perf_counter() - t
    return run_dir


def run_cli(*args, timeout: float = 900) -> subprocess.CompletedProcess:
    """``python -m deepcloth.cli ARGS`` in the repository, output captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "deepcloth.cli", *map(str, args)],
        capture_output=True,
        text=True,
        env={**os.environ, "WARP_QUIET": "1"},
        cwd=REPO,
        timeout=timeout,
    )
