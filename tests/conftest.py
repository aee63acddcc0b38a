"""Shared fixtures. Tests build their inputs in code; ../shared/data is optional (skip if absent)."""

from __future__ import annotations

import os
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
