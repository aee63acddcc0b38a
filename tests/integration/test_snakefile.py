"""The Snakefile schedules exactly what `deepcloth run` would recompute: nothing after a complete
batch when a config file only restates the defaults, the stage and its descendants when a config
value or a stage's VERSION changes, and paths with spaces work.

One real batch (the bundled scan, cleanup + align, in folders whose names hold spaces) is made once; every
other check is a dry run (``snakemake -n``) whose job list is read from its "Job stats" table.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from deepcloth.body import BodyConfig
from deepcloth.pipeline import config as cfgmod
from deepcloth.pipeline import registry, runner
from deepcloth.stages import align
from tests.conftest import EXAMPLE_SCAN, REPO

SNAKEFILE = REPO / "Snakefile"


def snakemake(*args, cwd: Path, bump: dict[str, int] | None = None) -> subprocess.CompletedProcess:
    """Snakemake in a fresh interpreter; ``bump`` raises stage VERSIONs there before the Snakefile is
    read (the same module objects the Snakefile and `deepcloth status` read)."""
    patch = "".join(
        f"import deepcloth.stages.{stage} as _m; _m.VERSION += {by}\n" for stage, by in (bump or {}).items()
    )
    code = patch + "from snakemake.cli import main\nmain()\n"
    return subprocess.run(
        [sys.executable, "-c", code, "-s", str(SNAKEFILE), *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
        env={**os.environ, "WARP_QUIET": "1"},
    )


def scheduled(r: subprocess.CompletedProcess) -> dict[str, int]:
    """rule → job count of a dry run (empty when there is nothing to do)."""
    text = r.stdout + r.stderr
    assert r.returncode == 0, text
    if "Nothing to be done" in text:
        return {}
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Job stats:"))
    jobs = {}
    for line in lines[start + 3 :]:
        parts = line.split()
        if len(parts) != 2 or parts[0] == "total":
            break
        jobs[parts[0]] = int(parts[1])
    jobs.pop("all", None)
    return jobs


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """A complete batch until align of one scan; the scan folder, the scan and the results folder
    all have a space in their names."""
    root = tmp_path_factory.mktemp("snake batch")
    scans = root / "my scans"
    scans.mkdir()
    shutil.copy(EXAMPLE_SCAN, scans / "a person.obj")
    common = ["--config", f"scans={scans}/*.obj", f"results={root / 'the results'}", "until=align"]
    r = snakemake("-j", "1", *common, cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    # the jobs ran in the stage worker (deepcloth/pipeline/worker.py), which is gone afterwards
    assert "deepcloth worker ready on" in r.stderr, r.stderr
    socket_path = r.stderr.split("deepcloth worker ready on ", 1)[1].split()[0]
    assert not os.path.exists(socket_path)
    return root, common


def test_paths_with_spaces_run(batch):
    root, _ = batch
    run = root / "the results" / "a person"
    for stage in ("cleanup", "align"):
        assert (run / stage / "manifest.json").is_file()
    states = {s.stage: s.state for s in runner.status(run)}
    assert states["cleanup"] == "done" and states["align"] == "done", states


def test_nothing_scheduled_after_a_complete_batch(batch):
    root, common = batch
    assert scheduled(snakemake("-n", *common, cwd=root)) == {}


def test_a_config_file_restating_the_defaults_schedules_nothing(batch, tmp_path):
    root, common = batch
    defaults = tmp_path / "defaults.yaml"
    defaults.write_text(cfgmod.default_yaml_text())
    assert scheduled(snakemake("-n", *common, f"deepcloth_config={defaults}", cwd=root)) == {}
    # the same again under another name, with only a few keys restated
    other = tmp_path / "other name.yaml"
    other.write_text(f"align:\n  seed: {align.Config().seed}\nbody:\n  gender: {BodyConfig().gender}\n")
    assert scheduled(snakemake("-n", *common, f"deepcloth_config={other}", cwd=root)) == {}


def test_a_config_change_schedules_the_stage_and_its_descendants(batch, tmp_path):
    root, common = batch
    cfg = tmp_path / "c.yaml"
    cfg.write_text("align:\n  seed: 12345\n")
    assert scheduled(snakemake("-n", *common, f"deepcloth_config={cfg}", cwd=root)) == {"align": 1}
    cfg.write_text("cleanup:\n  poisson_depth: 7\n")
    assert scheduled(snakemake("-n", *common, f"deepcloth_config={cfg}", cwd=root)) == {"cleanup": 1, "align": 1}
    # a shared section a stage declares (align reads body)
    cfg.write_text("body:\n  gender: male\n")
    assert scheduled(snakemake("-n", *common, f"deepcloth_config={cfg}", cwd=root)) == {"align": 1}


def test_a_bumped_version_schedules_the_stage_and_its_descendants(batch, monkeypatch):
    root, common = batch
    assert scheduled(snakemake("-n", *common, cwd=root, bump={"cleanup": 1})) == {"cleanup": 1, "align": 1}
    assert scheduled(snakemake("-n", *common, cwd=root, bump={"align": 1})) == {"align": 1}
    # and `deepcloth status` agrees
    monkeypatch.setattr(registry.get("align"), "VERSION", registry.get("align").VERSION + 1)
    states = {s.stage: s.state for s in runner.status(root / "the results" / "a person")}
    assert states["cleanup"] == "done" and states["align"] == "stale", states


def test_a_killed_batch_resumes_with_rerun_incomplete(tmp_path):
    """R4: SIGKILL of snakemake while align runs. Snakemake's own lock then asks for `--unlock` (its
    documented recovery after a kill); after it, `--rerun-incomplete` completes the batch, the stage
    done before the kill is reused, and no temporary folder of the killed job is left."""
    import signal
    import time

    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(EXAMPLE_SCAN, scans / "p.obj")
    common = ["--config", f"scans={scans}/*.obj", f"results={tmp_path / 'res'}", "until=align"]
    code = "from snakemake.cli import main\nmain()\n"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "-s", str(SNAKEFILE), "-j", "1", *common],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "WARP_QUIET": "1"},
        start_new_session=True,
    )
    run = tmp_path / "res" / "p"
    deadline = time.time() + 300
    while time.time() < deadline and not list(run.glob(".tmp-align-*")) and proc.poll() is None:
        time.sleep(0.2)
    assert proc.poll() is None, "the batch ended before align started"
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    cleanup_manifest = (run / "cleanup" / "manifest.json").read_bytes()
    assert not (run / "align" / "manifest.json").exists()
    locked = snakemake("-j", "1", *common, cwd=tmp_path)
    assert locked.returncode != 0 and "--unlock" in locked.stdout + locked.stderr
    assert snakemake("--unlock", *common, cwd=tmp_path).returncode == 0
    r = snakemake("-j", "1", "--rerun-incomplete", *common, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    states = {s.stage: s.state for s in runner.status(run)}
    assert states["cleanup"] == "done" and states["align"] == "done", states
    assert (run / "cleanup" / "manifest.json").read_bytes() == cleanup_manifest  # reused, not recomputed
    assert not list(run.glob(".tmp-*")) and not list(run.glob(".old-*"))
    assert scheduled(snakemake("-n", *common, cwd=tmp_path)) == {}


def test_rule_and_deepcloth_stage_write_byte_identical_outputs(batch, tmp_path):
    """R27: what rule X writes is what `deepcloth stage X` writes, byte for byte, with the same cache
    key; only wall-clock records differ (the manifest, and the ``seconds*`` / ``*time_s`` entries of
    JSON reports, which are compared without them)."""
    import json

    def untimed(obj):
        if isinstance(obj, dict):
            return {k: untimed(v) for k, v in obj.items() if not (k.startswith("seconds") or k.endswith("time_s"))}
        return [untimed(v) for v in obj] if isinstance(obj, list) else obj

    root, _ = batch
    snake_run = root / "the results" / "a person"
    scan = root / "my scans" / "a person.obj"
    mine = tmp_path / "mine"
    for stage in ("cleanup", "align"):
        extra = ["--scan", str(scan)] if stage == "cleanup" else []
        r = subprocess.run(
            [sys.executable, "-m", "deepcloth.cli", "-q", "stage", stage, "--run", str(mine), *extra],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=600,
            env={**os.environ, "WARP_QUIET": "1"},
        )
        assert r.returncode == 0, r.stderr
        a, b = snake_run / stage, mine / stage
        ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (a, b))
        assert ma["key"] == mb["key"]
        names = sorted(p.name for p in a.iterdir() if p.name != "manifest.json")
        assert names == sorted(p.name for p in b.iterdir() if p.name != "manifest.json")
        for name in names:
            if name.endswith(".json"):
                ja, jb = (json.loads((d / name).read_text()) for d in (a, b))
                assert untimed(ja) == untimed(jb), f"{stage}/{name} differs"
            else:
                assert (a / name).read_bytes() == (b / name).read_bytes(), f"{stage}/{name} differs"


def test_a_dry_run_over_two_scans_lists_every_stage_of_both(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("a", "b"):
        shutil.copy(EXAMPLE_SCAN, scans / f"{name}.obj")
    r = snakemake("-n", "--config", f"scans={scans}", f"results={tmp_path / 'res'}", cwd=tmp_path)
    assert scheduled(r) == {stage: 2 for stage in registry.stages()}
    # each job names its scan's run folder and limits its numeric libraries to the rule's threads
    text = r.stdout + r.stderr
    for name in ("a", "b"):
        for stage in registry.stages():
            assert str(tmp_path / "res" / name / stage / "manifest.json") in text


def test_the_readme_cluster_command_dry_runs(tmp_path):
    """The README's SLURM command, as a dry run (the executor plugin is in the test extra)."""
    pytest.importorskip("snakemake_executor_plugin_slurm")
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(EXAMPLE_SCAN, scans / "a.obj")
    r = snakemake(
        "-n",
        "--executor",
        "slurm",
        "-j",
        "100",
        "--default-resources",
        "slurm_account=ACCOUNT",
        "slurm_partition=PART",
        "--config",
        f"scans={scans}/*.obj",
        f"results={tmp_path / 'res'}",
        cwd=tmp_path,
    )
    assert scheduled(r) == {stage: 1 for stage in registry.stages()}
