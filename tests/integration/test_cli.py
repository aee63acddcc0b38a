"""The command line as a user drives it: exit codes, one-sentence errors, crash safety, status,
show, Snakemake."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import EXAMPLE_RUN, EXAMPLE_SCAN, REPO
from tests.robustness import corpus

DEEPCLOTH = [sys.executable, "-m", "deepcloth.cli"]


def dc(*args, env=None, cwd=None, timeout=600):
    e = {**os.environ, "WARP_QUIET": "1", **(env or {})}
    return subprocess.run(
        [*DEEPCLOTH, *map(str, args)], capture_output=True, text=True, env=e, cwd=cwd or REPO, timeout=timeout
    )


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("scan")
    p = d / "person.ply"
    corpus.person_mesh().export(p, file_type="ply", encoding="binary")
    return p


# ------------------------------------------------------------------ help and usage
@pytest.mark.parametrize(
    "cmd",
    [
        [],
        ["run"],
        ["stage"],
        ["status"],
        ["show"],
        ["config"],
        ["doctor"],
        ["garment"],
        ["garment", "maps"],
        ["body"],
        ["body", "convert"],
    ],
)
def test_help_of_every_command(cmd):
    r = dc(*cmd, "--help")
    assert r.returncode == 0, r.stderr
    assert "Usage" in r.stdout


def test_sub_apps_help():
    for sub in ("synth", "motion"):
        r = dc(sub, "--help")
        assert r.returncode == 0, f"deepcloth {sub} --help: {r.stderr}"
        assert "Usage" in r.stdout, r.stdout


def test_usage_errors_exit_64():
    r = dc("run")
    assert r.returncode == 64 and "Traceback" not in r.stderr
    r = dc("frobnicate")
    assert r.returncode == 64
    r = dc("stage", "nosuchstage", "--run", "/tmp/nowhere")
    assert r.returncode == 64 and "unknown stage" in r.stderr


def test_config_error_exit_78(tmp_path, small_scan):
    r = dc("run", small_scan, "--out", tmp_path / "r", "--set", "cleanup.nosuch=1")
    assert r.returncode == 78 and "cleanup.nosuch" in r.stderr and "Traceback" not in r.stderr
    r = dc("run", small_scan, "--out", tmp_path / "r", "--set", "cleanup.target_faces=many")
    assert r.returncode == 78 and "cleanup.target_faces" in r.stderr


# ------------------------------------------------------------------ bad input corpus
@pytest.mark.parametrize("case", sorted(corpus.CASES))
def test_bad_input_corpus_through_the_cli(case, tmp_path):
    writer, code = corpus.CASES[case]
    src = tmp_path / "in"
    src.mkdir()
    path = writer(src)
    run_dir = tmp_path / "run"
    r = dc("-q", "run", path, "--out", run_dir, "--until", "cleanup")
    assert r.returncode == code, (case, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    if code == 0:
        frame = json.loads((run_dir / "cleanup" / "frame.json").read_text())
        if case == "mm_scan":
            assert frame["units"] == "mm"
        if case == "y_up_scan":
            assert frame["up"] == "+y"
        return
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert lines and lines[0].startswith("error:"), r.stderr
    assert len(" ".join(lines)) < 400  # one sentence, not a dump
    # nothing corrupt is cached
    assert not (run_dir / "cleanup").exists()
    assert not list(run_dir.glob(".tmp-*")) if run_dir.exists() else True


# ------------------------------------------------------------------ crash safety
@pytest.mark.parametrize("point", ["after-outputs", "mid-manifest", "mid-swap"])
def test_sigkill_while_writing_never_leaves_a_readable_partial_entry(point, tmp_path, small_scan):
    run_dir = tmp_path / "run"
    if point == "mid-swap":  # a good entry exists; the forced rewrite dies between the renames
        assert dc("-q", "run", small_scan, "--out", run_dir, "--until", "cleanup").returncode == 0
    r = dc(
        "-q",
        "run",
        small_scan,
        "--out",
        run_dir,
        "--until",
        "cleanup",
        "--force",
        env={"DEEPCLOTH_FAULT": f"cleanup:{point}"},
    )
    assert r.returncode == -9, (r.returncode, r.stderr)
    st = dc("status", run_dir, "--json")
    assert st.returncode == 0, st.stderr
    rows = {row["stage"]: row for row in json.loads(st.stdout)}
    assert rows["cleanup"]["state"] == "missing"
    assert list(run_dir.glob(".tmp-*")) or list(run_dir.glob(".old-*")) or not (run_dir / "cleanup").exists()
    r = dc("run", small_scan, "--out", run_dir, "--until", "cleanup")
    assert r.returncode == 0, r.stderr
    assert "computed" in r.stderr
    assert not list(run_dir.glob(".tmp-*")) and not list(run_dir.glob(".old-*"))
    rows = {row["stage"]: row for row in json.loads(dc("status", run_dir, "--json").stdout)}
    assert rows["cleanup"]["state"] == "done"


# ------------------------------------------------------------------ the example, end to end
def test_rerun_is_cached_and_fast(example_run):
    t = time.perf_counter()
    r = dc("run", EXAMPLE_SCAN, "--out", example_run)
    wall = time.perf_counter() - t
    assert r.returncode == 0, r.stderr
    assert "computed" not in r.stderr and "cached" in r.stderr
    # a fraction of the first run (both measured on the same, possibly busy, machine; the
    # interpreter start and the imports are counted too)
    assert wall < 0.25 * EXAMPLE_RUN["wall"], (wall, EXAMPLE_RUN["wall"])
    # the summary: garments and types, fit error, penetration after resolving, where the animation is
    text = " ".join(r.stderr.split())
    assert "garments: upper:upper, lower:pants" in text and "mm mean scan-to-body distance" in text
    assert "animation.glb" in text and "preview.mp4" in text and "0 after" in text
    rows = json.loads(dc("status", example_run, "--json").stdout)
    assert rows and all(row["state"] == "done" for row in rows)
    assert all(len(row["key"]) == 64 for row in rows)


def test_global_flags_after_the_subcommand(example_run):
    r = dc("run", EXAMPLE_SCAN, "--out", example_run, "-q")
    assert r.returncode == 0, r.stderr
    assert "cached" not in r.stderr and "stages" not in r.stderr  # quiet: no log lines, no table
    r = dc("status", example_run, "--debug", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)


def test_status_reports_stale_after_a_config_change(example_run):
    r = dc("status", example_run, "--json", "--set", "cleanup.target_faces=1000")
    rows = {row["stage"]: row["state"] for row in json.loads(r.stdout)}
    assert rows["cleanup"] == "stale"
    assert all(state == "stale" for s, state in rows.items() if s != "cleanup")


def test_show_writes_a_png(example_run, tmp_path):
    out = tmp_path / "cleanup.png"
    r = dc("show", example_run, "--stage", "cleanup", "--out", out)
    assert r.returncode == 0, r.stderr
    from PIL import Image

    img = Image.open(out)
    assert img.size[0] > 300 and len(set(img.convert("L").getdata())) > 10


def test_show_writes_where_its_help_says(example_run):
    r = dc("show", example_run, "--stage", "animate")
    assert r.returncode == 0, r.stderr
    target = example_run / "show-animate.png"
    assert target.is_file() and str(target) in "".join(r.stdout.split())
    assert "<run>/show-<stage>.png" in " ".join(dc("show", "--help").stdout.split())
    target.unlink()


def test_show_of_a_stage_that_has_not_run(tmp_path, small_scan):
    run_dir = tmp_path / "run"
    assert dc("-q", "run", small_scan, "--out", run_dir, "--until", "cleanup").returncode == 0
    r = dc("show", run_dir, "--stage", list_stages()[-1]) if len(list_stages()) > 1 else None
    if r is None:
        pytest.skip("only one stage is registered")
    assert r.returncode == 66 and "run it first" in " ".join(r.stderr.split())  # rich wraps long paths


def list_stages():
    from deepcloth.pipeline import registry

    return list(registry.stages())


def test_status_of_a_folder_that_is_no_run():
    r = dc("status", "/tmp")
    assert r.returncode == 66 and "not a deepcloth run folder" in r.stderr


# ------------------------------------------------------------------ snakemake
def _snakemake(*args, cwd):
    exe = shutil.which("snakemake") or str(Path(sys.executable).parent / "snakemake")
    return subprocess.run(
        [exe, "-s", str(REPO / "Snakefile"), *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
        env={**os.environ, "WARP_QUIET": "1"},
    )


def test_snakefile_dry_run_lists_one_job_per_stage_and_scan(tmp_path, small_scan):
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("a", "b"):
        shutil.copy(small_scan, scans / f"{name}.ply")
    r = _snakemake("-n", "--config", f"scans={scans}/*.ply", f"results={tmp_path}/results", cwd=tmp_path)
    assert r.returncode == 0, r.stderr + r.stdout
    text = r.stdout + r.stderr
    for stage in list_stages():
        assert any(line.split()[:2] == [stage, "2"] for line in text.splitlines()), (stage, text)


def test_snakefile_runs_cleanup_and_reruns_on_config_change(tmp_path, small_scan):
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(small_scan, scans / "a.ply")
    common = ["--config", f"scans={scans}/*.ply", f"results={tmp_path}/results", "until=cleanup"]
    r = _snakemake("-j", "1", *common, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "results" / "a" / "cleanup" / "manifest.json").exists()
    r = _snakemake("-n", *common, cwd=tmp_path)
    assert "Nothing to be done" in r.stdout + r.stderr
    cfg = tmp_path / "c.yaml"
    cfg.write_text("cleanup:\n  target_faces: 5000\n")
    r = _snakemake("-n", *common, f"deepcloth_config={cfg}", cwd=tmp_path)
    assert "cleanup" in r.stdout and "params" in (r.stdout + r.stderr).lower()


def test_garment_maps_and_show_write_maps_and_pictures(tmp_path):
    r = dc("garment", "maps", "--makehuman", "female_sportsuit01", "--out", tmp_path, "--resolution", "64")
    assert r.returncode == 0, r.stderr
    maps = sorted(tmp_path.glob("*.npz"))
    assert [m.stem for m in maps] == ["female_sportsuit01_pants", "female_sportsuit01_upper"]
    import numpy as np

    with np.load(maps[0], allow_pickle=False) as z:
        assert z["mask"].shape == (64, 64) and z["mask"].sum() > 100
    r = dc("garment", "show", maps[1], "--out", tmp_path / "pic")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "pic_maps.png").stat().st_size > 1000
    assert (tmp_path / "pic_garment.png").stat().st_size > 1000
    r = dc("garment", "maps", "--makehuman", "nosuchoutfit", "--out", tmp_path)
    assert r.returncode == 65 and "unknown MakeHuman outfit" in r.stderr


def test_synth_scans_with_colour_writes_a_coloured_scan(tmp_path):
    import trimesh

    from deepcloth.synth.virtual_scan import read_scan_colours

    out = tmp_path / "scans"
    args = ("synth", "scans", out, "--count", "1", "--cameras", "3", "--poisson-depth", "6")
    r = dc(*args, "--colour", "--outfits", "tight_tank_shorts")
    assert r.returncode == 0, r.stderr
    colours = read_scan_colours(out / "scan_000")
    mesh = trimesh.load(out / "scan_000" / "scan.ply", process=False, force="mesh")
    assert colours is not None and colours.shape == (len(mesh.vertices), 3) and colours.std(0).max() > 0.05
    meta = json.loads((out / "scan_000" / "truth.json").read_text())
    assert meta["colour"] is True and meta["outfit"] == "tight_tank_shorts"
    # the same folder asked for without colour is made again, not kept
    r = dc(*args, "--outfits", "tight_tank_shorts")
    assert r.returncode == 0, r.stderr
    assert read_scan_colours(out / "scan_000") is None
    r = dc(*args, "--outfits", "no_such_outfit")
    assert r.returncode != 0 and "Unknown outfit" in (r.stderr + r.stdout) and "Traceback" not in r.stderr
