"""`deepcloth retarget`: the example's garments on a much larger body and on another run's body —
nothing inside the new body, outputs a viewer reads, a clear error for what cannot be done, and a
stranger's folder never written into."""

from __future__ import annotations

import json

import numpy as np

from deepcloth.body import load_body
from deepcloth.garment.collision import penetration
from deepcloth.scan import io
from tests.conftest import run_cli


def test_a_much_larger_body_leaves_no_vertex_inside_it(example_run, tmp_path):
    out = tmp_path / "big"
    r = run_cli(
        "-q",
        "retarget",
        example_run,
        "--shape",
        "weight=1,muscle=1",
        "--shape",
        "height=0.95",
        "--out",
        out,
        "--frames",
        "6",
        "--set",
        "animate.video_size=0",
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "retarget.json").read_text())
    assert doc["target_shape"]["weight"] == 1.0 and doc["target_shape"]["height"] == 0.95
    assert doc["source_shape"]["age"] == doc["target_shape"]["age"]  # unnamed values kept
    body = load_body("anny")
    tb = io.read_scan(out / "tpose" / "body.ply")
    src = io.read_scan(example_run / "align" / "body.ply")
    fitted_shape = np.asarray(json.loads((example_run / "align" / "fit.json").read_text())["shape"])
    box = lambda v: float(np.prod(np.ptp(v, axis=0)))  # noqa: E731
    assert box(tb.vertices) > 1.15 * box(body.tpose_vertices(fitted_shape))  # a much larger body
    for name in ("upper", "lower"):
        g = io.read_scan(out / "tpose" / f"{name}.ply")
        share, depth = penetration(g.vertices, tb.vertices, body.faces, depth=0.0)
        assert share == 0.0, (name, share, depth)
        st = doc["garments"][name]
        assert st["inside_after"] == 0.0 and st["matched_edges"] > 0.95
        assert 1.0 < st["stretch_median"] < 1.4 and st["area_ratio"] > 1.05  # it grew with the body
    anim = doc["animation"]
    assert anim["frames"] == 6 and anim["penetrating_frames_after"] == 0
    for name in ("body", "upper", "lower"):
        assert (out / f"{name}.pc2").is_file()
    assert (out / "animation.glb").stat().st_size > 10_000
    assert src.n_vertices == tb.n_vertices
    # a second retarget into the same folder replaces it
    r = run_cli(
        "-q",
        "retarget",
        example_run,
        "--shape",
        "weight=0.2",
        "--out",
        out,
        "--frames",
        "3",
        "--set",
        "animate.video_size=0",
    )
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "retarget.json").read_text())["target_shape"]["weight"] == 0.2


def test_another_runs_body_and_clear_errors(example_run, tmp_path):
    # the run's own body: the garments land where they were (no stretch)
    out = tmp_path / "same"
    r = run_cli(
        "-q",
        "retarget",
        example_run,
        "--shape",
        example_run,
        "--out",
        out,
        "--frames",
        "2",
        "--set",
        "animate.video_size=0",
    )
    assert r.returncode == 0, r.stderr
    st = json.loads((out / "retarget.json").read_text())["garments"]["upper"]
    assert abs(st["stretch_median"] - 1.0) < 1e-6
    stranger = tmp_path / "mine"
    stranger.mkdir()
    (stranger / "thesis.tex").write_text("x")
    r = run_cli("-q", "retarget", example_run, "--shape", "weight=1", "--out", stranger)
    assert r.returncode == 74 and "not written by" in " ".join(r.stderr.split())
    assert (stranger / "thesis.tex").read_text() == "x" and len(list(stranger.iterdir())) == 1
    for bad, code in (
        (["--shape", "waistline=0.3"], 78),
        (["--shape", "weight=7"], 78),
        (["--shape", str(tmp_path / "nowhere")], 66),
    ):
        r = run_cli("-q", "retarget", example_run, *bad, "--out", tmp_path / "x")
        assert r.returncode == code, (bad, r.returncode, r.stderr)
        assert r.stderr.count("error:") == 1 and "Traceback" not in r.stderr
    r = run_cli("-q", "retarget", tmp_path, "--shape", "weight=1")
    assert r.returncode == 66 and "not a deepcloth run folder" in " ".join(r.stderr.split())
