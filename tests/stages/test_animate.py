"""animate (lbs): the example's garments played by a motion, collisions resolved, outputs in the
user's frame that real clients read; bad motions are clear errors that cache nothing."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from deepcloth.export.gltf import read_animated_glb
from deepcloth.export.pointcache import read_mdd, read_pc2
from deepcloth.geometry import closest_points, surface_samples
from deepcloth.pipeline import registry
from deepcloth.scan import io
from deepcloth.stages import animate
from tests.conftest import EXAMPLE_SCAN, run_cli


def dc(*args):
    return run_cli(*args)


def test_contract():
    assert registry.get("animate") is animate
    assert animate.INPUTS["garments"] == "edit.garments"
    assert "motion" in animate.FILE_FIELDS


def test_every_output_is_written_and_consistent(example_run):
    d = example_run / "animate"
    metrics = json.loads((d / "metrics.json").read_text())
    for key in ("frames", "penetrating_frames_before", "penetrating_frames_after", "ms_per_frame"):
        assert key in metrics
    t = metrics["frames"]
    assert t > 60  # blend + 3 s at 30 fps
    names = ["body"] + [g["name"] for g in metrics["garments"]]
    assert names == ["body", "upper", "lower"]
    glb = read_animated_glb(d / "animation.glb", y_up=True)
    assert list(glb) == names
    for name in names:
        rest = io.read_scan(d / f"{name}.ply")
        pc2, _, _ = read_pc2(d / f"{name}.pc2")
        mdd, times = read_mdd(d / f"{name}.mdd")
        assert glb[name].shape == (t, rest.n_vertices, 3) == pc2.shape == mdd.shape
        assert np.abs(glb[name] - pc2).max() < 1e-4 and np.abs(pc2[0] - rest.vertices).max() < 1e-5
        assert np.isclose(times[1] - times[0], 1 / metrics["fps"])
    for g in metrics["garments"]:
        assert len(list((d / "frames").glob(f"{g['name']}_*.ply"))) == t
    assert (d / "preview.mp4").stat().st_size > 10_000 and (d / "frames.png").stat().st_size > 10_000
    import cv2

    cap = cv2.VideoCapture(str(d / "preview.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == t
    cap.release()


def test_resolving_leaves_no_penetrating_frame(example_run):
    metrics = json.loads((example_run / "animate" / "metrics.json").read_text())
    assert metrics["penetrating_frames_after"] == 0
    assert metrics["penetrating_frames_before"] >= metrics["penetrating_frames_after"]
    after = [f["deep_after"] for f in metrics["per_frame"]]
    assert max(after) <= animate.PENETRATING_SHARE
    assert all(f["moved_outside_max"] == 0 for f in metrics["per_frame"])


def test_first_frame_overlays_the_input_scan(example_run):
    """In the user's frame (the scan's own units and axes): frame 0's garments lie on the scan."""
    scan = io.read_scan(EXAMPLE_SCAN)
    for name in ("upper", "lower"):
        g = io.read_scan(example_run / "animate" / f"{name}.ply")
        d = closest_points(scan.vertices, scan.faces, surface_samples(g.vertices, g.faces, 20_000)).distance
        assert np.mean(d) < 0.01 and np.percentile(d, 90) < 0.02, (name, np.mean(d), np.percentile(d, 90))


def test_glb_passes_the_khronos_validator(example_run):
    from deepcloth.errors import MissingInputError
    from deepcloth.export.gltf import validate_glb

    try:
        report = validate_glb(example_run / "animate" / "animation.glb")
    except MissingInputError as err:
        pytest.skip(str(err))
    assert report["numErrors"] == 0, report


def _bvh(frames: list[str], hierarchy_end: str = "}\n") -> str:
    return (
        "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        " JOINT LeftUpLeg\n {\n  OFFSET 0.1 0 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n"
        "  End Site\n  {\n   OFFSET 0 -0.4 0\n  }\n }\n" + hierarchy_end + "MOTION\n"
        f"Frames: {len(frames)}\nFrame Time: 0.033333\n" + "".join(f + "\n" for f in frames)
    )


@pytest.mark.parametrize(
    "name, text",
    [
        ("broken_hierarchy", _bvh(["0 0.9 0 0 0 0 0 0 0"] * 3, hierarchy_end="")),
        ("nan_channels", _bvh(["0 0.9 0 0 0 0 0 nan 0"] * 3)),
        ("zero_frames", _bvh([])),
    ],
)
def test_bad_motions_exit_65_and_cache_nothing(example_run, tmp_path, name, text):
    run_dir = tmp_path / "run"
    shutil.copytree(example_run, run_dir)
    clip = tmp_path / f"{name}.bvh"
    clip.write_text(text)
    before = sorted(p.name for p in (run_dir / "animate").iterdir())
    r = dc("stage", "animate", "--run", run_dir, "--set", f"animate.motion={clip}")
    assert r.returncode == 65, r.stderr
    assert "Traceback" not in r.stderr and clip.name in "".join(r.stderr.split())  # rich wraps long paths
    assert "removing" not in r.stderr  # the cached entry was sound and stays
    rows = {
        row["stage"]: row["state"]
        for row in json.loads(dc("status", run_dir, "--json", "--set", f"animate.motion={clip}").stdout)
    }
    assert rows["animate"] != "done"
    assert sorted(p.name for p in (run_dir / "animate").iterdir()) == before
    assert not list(run_dir.glob("animate*/.tmp-*")) and not list(run_dir.glob(".tmp-*"))


def test_unknown_motion_name_lists_the_clips(example_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(example_run, run_dir)
    r = dc("stage", "animate", "--run", run_dir, "--set", "animate.motion=moonwalk")
    assert r.returncode == 66, r.stderr
    assert "deepmimic_walk" in r.stderr and "cmu_131_01" in r.stderr


def _keys(run_dir, *sets):
    args = [a for s in sets for a in ("--set", s)]
    rows = json.loads(dc("status", run_dir, "--json", *args).stdout)
    return {row["stage"]: row["key"] for row in rows}


def test_animnet_method_animates_the_decoded_garments_with_its_own_cache_key(example_run, tmp_path):
    """animate.method=animnet with an untrained network (whose output is skinning's, by design of
    the residual) animates the same vertices as lbs; method and weights file are in the cache key;
    missing weights are a clear error (exit 66)."""
    pytest.importorskip("torch")
    from deepcloth.nets import animnet as an

    run_dir = tmp_path / "run"
    shutil.copytree(example_run, run_dir)
    w = tmp_path / "untrained.safetensors"
    an.save(w, an.create(an.Config(resolution=128, width=4, blocks=(1, 1))))
    short = ["animate.frames=12", "animate.video_size=0", "animate.frame_plys=false"]
    anim = [*short, "animate.method=animnet", f"animate.weights_body_atlas={w}"]
    k_lbs, k_anim = _keys(run_dir, *short), _keys(run_dir, *anim)
    assert k_lbs["edit"] == k_anim["edit"] and k_lbs["animate"] != k_anim["animate"]
    r = dc("stage", "animate", "--run", run_dir, *[a for s in short for a in ("--set", s)])
    assert r.returncode == 0, r.stderr
    lbs = {n: read_pc2(run_dir / "animate" / f"{n}.pc2")[0] for n in ("upper", "lower")}
    r = dc("stage", "animate", "--run", run_dir, *[a for s in anim for a in ("--set", s)])
    assert r.returncode == 0, r.stderr
    metrics = json.loads((run_dir / "animate" / "metrics.json").read_text())
    assert metrics["method"] == "animnet" and metrics["frames"] == 12
    for n in ("upper", "lower"):
        a = read_pc2(run_dir / "animate" / f"{n}.pc2")[0]
        assert a.shape == lbs[n].shape
        d = np.linalg.norm(a - lbs[n], axis=-1)
        assert np.median(d) < 1e-4 and d.mean() < 0.003, (n, d.mean())  # seam vertices average both sides
    an.save(w, an.create(an.Config(resolution=128, width=4, blocks=(1, 1)), seed=1))
    assert _keys(run_dir, *anim)["animate"] != k_anim["animate"]  # the weights' content is in the key
    r = dc(
        "stage",
        "animate",
        "--run",
        run_dir,
        "--set",
        "animate.method=animnet",
        "--set",
        f"animate.weights_body_atlas={tmp_path / 'none.safetensors'}",
        "--set",
        "animate.frames=4",
    )
    assert r.returncode == 66 and "none.safetensors" in "".join(r.stderr.split()) and "Traceback" not in r.stderr
