"""Every config value is validated when the config is read, before any stage runs (issue #13,
item 6): types, Literal choices, finite numbers, ranges and model names are a ConfigError (exit 78)
naming the key and what is allowed; a run folder that cannot be written is exit 74, not 70."""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import shutil
import subprocess
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from deepcloth.errors import ConfigError, StorageError
from deepcloth.pipeline import config as cfgmod
from deepcloth.pipeline import registry
from tests.conftest import EXAMPLE_SCAN, REPO
from tests.robustness import corpus

DEEPCLOTH = [sys.executable, "-m", "deepcloth.cli"]


def dc(*args, timeout=600):
    env = {**os.environ, "WARP_QUIET": "1"}
    return subprocess.run(
        [*DEEPCLOTH, *map(str, args)], capture_output=True, text=True, env=env, cwd=REPO, timeout=timeout
    )


def resolve(*sets: str):
    return cfgmod.resolve(registry.section_classes(), None, list(sets))


def _float_keys():
    out = []
    for section, cls in registry.section_classes().items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if hints[f.name] is float or "float" in str(hints[f.name]):
                out.append(f"{section}.{f.name}")
    return out


# ------------------------------------------------------------------ the resolver
def test_the_defaults_are_valid():
    plain = cfgmod.to_plain(resolve())
    assert plain["align"]["clothes_weight"] == 0.7 and plain["body"]["model"] == "anny"


@pytest.mark.parametrize("key", _float_keys())
@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf"])
def test_no_number_may_be_nan_or_infinite(key, value):
    with pytest.raises(ConfigError, match=rf"config key {key} must be a finite number"):
        resolve(f"{key}={value}")


def test_the_float_keys_are_found():
    keys = _float_keys()
    assert {"align.clothes_weight", "segment.skirt_fraction", "cleanup.merge_distance_mm"} <= set(keys)


def test_huge_integers_for_a_float_are_refused():
    with pytest.raises(ConfigError, match=r"align.clothes_weight must be a finite number"):
        resolve(f"align.clothes_weight={10**400}")


@pytest.mark.parametrize(
    "item, message",
    [
        ("align.scan_points=-5", r"align.scan_points must be at least 100; got -5"),
        ("align.body_points=0", r"align.body_points must be at least 100"),
        ("align.steps=[10, -1, 10]", r"align.steps must be three counts >= 0"),
        ("align.steps=[0, 0, 0]", r"align.steps must be three counts >= 0, not all 0"),
        ("align.init_steps=-1", r"align.init_steps must be >= 0"),
        ("align.clothes_weight=-0.1", r"align.clothes_weight must be >= 0"),
        ("align.pose_prior=-1", r"align.pose_prior must be >= 0"),
        ("align.robust_sigma=0", r"align.robust_sigma must be > 0"),
        ("align.max_residual_mm=-3", r"align.max_residual_mm must be > 0"),
        ("align.seed=-1", r"align.seed must be in \[0, 2\*\*63\)"),
        ("body.model=foo", r"body.model must be one of anny, smpl, smplx; got 'foo'"),
        ("body.gender=other", r"body.gender must be one of neutral, female, male"),
        ("body.rig=cmu", r"body.rig must be one of default, cmu_mb"),
        ("body.num_betas=0", r"body.num_betas must be at least 1"),
        ("segment.skirt_fraction=1.5", r"segment.skirt_fraction must be in \[0, 1\]"),
        ("segment.hem_min_fraction=-0.1", r"segment.hem_min_fraction must be in \[0, 1\]"),
        ("segment.hem_lip_tilt=3", r"segment.hem_lip_tilt must be in \[0, 2\]"),
        ("segment.cloth_ramp_mm=0", r"segment.cloth_ramp_mm must be > 0"),
        ("segment.chain_step=0", r"segment.chain_step must be > 0"),
        ("segment.min_component=-1", r"segment.min_component must be >= 0"),
        ("segment.min_garment_faces=-1", r"segment.min_garment_faces must be >= 0"),
        ("segment.smoothness=-1", r"segment.smoothness must be >= 0"),
        ("cleanup.poisson_depth=30", r"cleanup.poisson_depth must be in \[5, 12\]"),
        ("cleanup.units=inch", r"config key cleanup.units must be one of"),
        ("representation.resolution=8", r"representation.resolution must be at least 16"),
        ("representation.field_variant=wavy", r"config key representation.field_variant must be one of"),
        ("align.scan_points=.nan", r"config key align.scan_points must be an integer"),
        ("align.fit_scale=maybe", r"config key align.fit_scale must be true or false"),
    ],
)
def test_out_of_range_values_name_the_key_and_what_is_allowed(item, message):
    with pytest.raises(ConfigError, match=message):
        resolve(item)


@pytest.mark.parametrize(
    "item",
    [
        "align.clothes_weight=0",
        "align.scan_points=100",
        "align.steps=[0, 0, 1]",
        "align.seed=12345",
        "segment.skirt_fraction=1",
        "segment.hem_min_fraction=0",
        "body.model=smpl",
        "body.gender=female",
        "body.rig=cmu_mb",
        "cleanup.target_faces=0",
    ],
)
def test_values_at_the_edge_of_their_range_are_accepted(item):
    resolve(item)


@dataclass(frozen=True)
class _Toy:
    weight: float = 1.0
    limit: float = field(default=math.inf, metadata={"allow_nonfinite": True})
    count: int = 3

    def validate(self) -> None:
        if self.count < 1:
            raise ConfigError(f"toy.count must be at least 1; got {self.count}.")


@dataclass(frozen=True)
class _ToyPost:
    ratio: float = 0.5

    def __post_init__(self):
        if not 0 <= self.ratio <= 1:
            raise ValueError(f"toy.ratio must be in [0, 1], got {self.ratio}")


def test_a_field_may_opt_out_of_the_finite_check():
    assert cfgmod.build_section(_Toy, {"limit": math.inf}, "toy").limit == math.inf
    with pytest.raises(ConfigError, match="toy.weight must be a finite number"):
        cfgmod.build_section(_Toy, {"weight": math.nan}, "toy")


def test_validate_and_post_init_are_run_and_reported_as_config_errors():
    with pytest.raises(ConfigError, match="toy.count must be at least 1"):
        cfgmod.build_section(_Toy, {"count": 0}, "toy")
    with pytest.raises(ConfigError, match=r"config section toy is invalid: toy.ratio must be in \[0, 1\]"):
        cfgmod.build_section(_ToyPost, {"ratio": 2.0}, "toy")


# ------------------------------------------------------------------ the command line: 78 before any stage
@pytest.mark.parametrize(
    "item, key",
    [
        ("align.clothes_weight=.nan", "align.clothes_weight"),
        ("align.scan_points=-5", "align.scan_points"),
        ("body.model=foo", "body.model"),
    ],
)
def test_run_refuses_a_bad_value_before_any_stage(tmp_path, item, key):
    run_dir = tmp_path / "run"
    r = dc("run", EXAMPLE_SCAN, "--out", run_dir, "--set", item)
    assert r.returncode == 78, r.stderr
    assert key in r.stderr and "internal error" not in r.stderr
    assert len(r.stderr.strip().splitlines()) <= 2, r.stderr  # one sentence (rich may wrap it)
    assert not run_dir.exists()  # nothing ran, nothing was written


def test_stage_and_config_refuse_a_bad_value(tmp_path):
    r = dc("stage", "cleanup", "--run", tmp_path / "run", "--scan", EXAMPLE_SCAN, "--set", "align.clothes_weight=.inf")
    assert r.returncode == 78 and "align.clothes_weight" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()
    r = dc("config", "--resolved", "--set", "segment.skirt_fraction=2")
    assert r.returncode == 78 and "segment.skirt_fraction must be in [0, 1]" in r.stderr, r.stderr


# ------------------------------------------------------------------ the command line: 74 for a read-only run folder
@pytest.fixture(scope="module")
def done_run(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("ro")
    scan = d / "person.ply"
    corpus.person_mesh().export(scan, file_type="ply", encoding="binary")
    r = dc("-q", "run", scan, "--out", d / "run", "--until", "cleanup")
    assert r.returncode == 0, r.stderr
    return scan, d / "run"


def _read_only(run_dir: Path, blocker: str) -> Path:
    """A copy of ``run_dir`` that cannot be written: read-only for a normal user; as root (who
    writes anywhere) ``blocker`` is put in the way (``logs`` as a file, a preview path as a folder)."""
    ro = run_dir.with_name(run_dir.name + f"-ro-{blocker}")
    if ro.exists():
        shutil.rmtree(ro)
    shutil.copytree(run_dir, ro)
    if os.geteuid() == 0:
        target = ro / blocker
        if target.is_dir():
            shutil.rmtree(target)
            target.write_text("not a folder\n")
        else:
            target.mkdir()
    else:
        for p in sorted(ro.rglob("*"), reverse=True) + [ro]:
            if p.is_dir():
                p.chmod(0o555)
    return ro


def _writable_again(ro: Path) -> None:
    for p in [ro, *ro.rglob("*")]:
        if p.is_dir():
            p.chmod(0o755)


def test_a_read_only_run_folder_is_exit_74(done_run):
    scan, run_dir = done_run
    ro = _read_only(run_dir, "logs")
    try:
        r = dc("-q", "run", scan, "--out", ro, "--until", "cleanup")
    finally:
        _writable_again(ro)
    assert r.returncode == 74, r.stderr
    assert "internal error" not in r.stderr and "cannot" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) <= 3, r.stderr


def test_show_into_a_read_only_run_folder_is_exit_74(done_run):
    _, run_dir = done_run
    ro = _read_only(run_dir, "show-cleanup.png")
    try:
        r = dc("show", ro, "--stage", "cleanup")
    finally:
        _writable_again(ro)
    assert r.returncode == 74, r.stderr
    assert "internal error" not in r.stderr and "cannot" in r.stderr, r.stderr


def test_the_log_file_error_is_a_storage_error(tmp_path, monkeypatch):
    from deepcloth import cli

    def refuse(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "logs" / "x.log"))

    monkeypatch.setattr(cli.logging, "FileHandler", refuse)
    with pytest.raises(StorageError, match=r"cannot write the log file in .*logs \(Permission denied\)"):
        cli.setup_logging(tmp_path)


@pytest.mark.parametrize(
    "err, code",
    [
        (PermissionError(errno.EACCES, "Permission denied", "/r/x"), 74),
        (OSError(errno.EROFS, "Read-only file system", "/r/x"), 74),
        (OSError(errno.ENOSPC, "No space left on device", "/r/x"), 74),
        (FileNotFoundError(errno.ENOENT, "No such file or directory", "/r/x"), 70),
    ],
)
def test_main_maps_storage_oserrors_to_74(monkeypatch, capsys, err, code):
    from deepcloth import cli

    def app(**kwargs):
        raise err

    monkeypatch.setattr(cli, "app", app)
    assert cli.main([]) == code
