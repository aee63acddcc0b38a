"""Simulation: a short newton run on a coarse garment stays stable; the checks catch penetration
and stretch; a resumed dataset run writes the same shards as an uninterrupted one."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepcloth.errors import ConfigError, InputError
from deepcloth.geometry import MeshScene, edges
from deepcloth.synth import dataset as D
from deepcloth.synth import garments as G
from deepcloth.synth import simulate as S

TINY = dict(
    seed=5,
    garments=1,
    kinds=("skirt",),
    sequences_per_garment=1,
    seconds=0.1,
    blend_seconds=0.1,
    fps=30.0,
    garment_vertices=900,
    garment_edge=0.0,
    drape_seconds=0.07,
    substeps=20,
    iterations=5,
    train_motions=("procedural:leg_raise",),
    test_motions=("procedural:squat",),
)


@pytest.fixture(scope="module")
def body():
    from deepcloth.body import BodyConfig, load_body

    b = load_body(BodyConfig())  # the one rig
    return b, b.tpose_vertices(), G.Landmarks.from_body(b)


def test_short_simulation_is_stable(body):
    b, v, lm = body
    g = G.build_garment(
        "upper", {p: 0.5 for p in G.STYLE_PARAMS["upper"]}, v, b.faces, lm, target_vertices=350, voxel=0.016
    )
    cfg = S.SimConfig()
    dr = S.drape(g.vertices, g.faces, v, b.faces, cfg, frames=2)
    assert dr.stable and dr.vertices.shape == (2, len(g.vertices), 3)
    assert (dr.vertices[-1][:, 2] - g.vertices[:, 2]).mean() < 0  # gravity pulls it down
    from deepcloth.body.motion import load_motion

    m = load_motion("procedural:arm_raise", b, fps=30, seconds=0.1, blend_seconds=0)
    frames = b.forward(m.pose[:3], None, m.translation[:3]).vertices
    res = S.simulate_sequence(
        dr.vertices[-1].astype(np.float64), g.faces, np.zeros(0, np.int64), frames, b.faces, None, cfg
    )
    assert res.stable, res.reason
    assert res.vertices.shape == (3, len(g.vertices), 3) and np.all(np.isfinite(res.vertices))
    assert res.stats["stretch_p99_max"] < 1.1 and res.stats["depth_max_max"] < 0.002
    assert res.stats["max_speed"] < 5.0


def test_checks_detect_penetration_and_stretch(body):
    b, v, _ = body
    # a small patch of triangles around a point on the belly, first outside, then pushed inside
    front = v[np.argmin(v[:, 1] + 10 * np.abs(v[:, 2] - 0.1) + 10 * np.abs(v[:, 0]))]
    grid = np.array([[x, 0.0, z] for z in (-0.02, 0.0, 0.02) for x in (-0.02, 0.0, 0.02)]) + front + [0, -0.01, 0]
    faces = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [3, 4, 7], [3, 7, 6], [4, 5, 8], [4, 8, 7]])
    e = edges(faces)
    rl = np.linalg.norm(grid[e[:, 0]] - grid[e[:, 1]], axis=1)
    ok = S.frame_checks(grid, faces, v, b.faces, e, rl)
    assert ok["depth_max"] == 0 and ok["stretch_p99"] == pytest.approx(1.0)
    inside = S.frame_checks(grid + [0, 0.03, 0], faces, v, b.faces, e, rl)
    assert inside["depth_max"] > 0.01
    stretched = S.frame_checks(grid * [1.3, 1, 1.3] - front * [0.3, 0, 0.3], faces, v, b.faces, e, rl)
    assert stretched["stretch_p99"] > 1.2
    good, _ = S.judge([ok], np.array([1.0]), True, S.CheckConfig())
    bad, why = S.judge([inside], np.array([1.0]), True, S.CheckConfig())
    assert good and not bad and why == "penetration"
    assert S.judge([ok], np.array([40.0]), True, S.CheckConfig()) == (False, "explosive_speed")
    assert S.judge([ok], np.array([1.0]), False, S.CheckConfig()) == (False, "nan")


def _hashes(root):
    man = D.build_manifest(root)
    return {s["path"]: s["sha256"] for s in man["shards"]}


def test_resumed_run_matches_uninterrupted(tmp_path):
    plan = D.Plan(**TINY)
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    for root in (full, resumed):
        D.init_dataset(root, plan)
    D.make_garment(full, plan, 0)
    D.make_sequence(full, plan, 0, 0)
    # the resumed run is killed after its garment, leaving a half-written temporary file behind
    D.make_garment(resumed, plan, 0)
    (resumed / "sequences").mkdir(exist_ok=True)
    (resumed / "sequences" / ".g00000_s00.npz.dead.tmp").write_bytes(b"partial")
    mtime = (resumed / "garments" / "g00000.npz").stat().st_mtime_ns
    rec = D.make_garment(resumed, plan, 0)  # finished work is skipped, not redone
    assert (resumed / "garments" / "g00000.npz").stat().st_mtime_ns == mtime
    grown = D.Plan(**dict(TINY, garments=3))  # growing the plan keeps the finished items too
    D.init_dataset(resumed, grown)
    assert D.make_garment(resumed, grown, 0)["spec_hash"] == rec["spec_hash"]
    assert (resumed / "garments" / "g00000.npz").stat().st_mtime_ns == mtime
    with pytest.raises(ConfigError):
        D.init_dataset(resumed, D.Plan(**dict(TINY, garments=3, seconds=0.2)))
    D.make_sequence(resumed, plan, 0, 0)
    a, b = _hashes(full), _hashes(resumed)
    assert a == b and len(a) == 2
    assert rec["status"] == "accepted"
    seq = D.read_shard(full / "sequences" / "g00000_s00.npz")
    n = seq["garment_vertices"].shape[1]
    assert seq["garment_vertices"].shape[0] == seq["pose"].shape[0] and seq["faces"].max() < n
    assert str(seq["kind"]) == "skirt" and seq["style_values"].shape == (3,)
    # the stored sequence starts where the clip plays at speed: the rest and blend frames were
    # simulated (frame 0 of the simulation is the rest shape) but not stored
    srec = D.read_record(full / "sequences" / "g00000_s00.json")
    first = int(seq["first_frame"])
    assert first == srec["rest_frames"] > 0 and int(seq["rest_frames"]) == 0
    assert len(seq["garment_vertices"]) == srec["stored_frames"] == srec["frames"] - first
    assert not np.array_equal(seq["garment_vertices"][0], seq["garment_rest"])
    assert D.verify_manifest(full) == []
    # a small fixed split copied out (what data/synth_test is): its own manifest and hashes, cut frames
    small = D.subset_dataset(full, tmp_path / "small", split="train", max_frames=2)
    assert small["totals"] == dict(garments=1, sequences=1, frames=2)
    assert D.verify_manifest(tmp_path / "small") == []
    cut = D.read_shard(tmp_path / "small" / "sequences" / "g00000_s00.npz")
    assert np.array_equal(cut["garment_vertices"], seq["garment_vertices"][:2]) and len(cut["pose"]) == 2
    with pytest.raises(InputError):
        D.subset_dataset(full, tmp_path / "none", split="test")
    (full / "sequences" / "g00000_s00.npz").write_bytes(b"corrupt")
    assert D.verify_manifest(full) == ["sequences/g00000_s00.npz"]
    assert json.loads((full / "plan.json").read_text())["seed"] == 5
    from deepcloth.synth.report import dataset_stats, format_stats

    st = dataset_stats(full)
    assert st["by_motion"] == {
        "procedural:leg_raise": dict(simulated=1, accepted=1, rejected={}, accepted_splits={"train": 1}, unseen=False)
    }
    assert "procedural:leg_raise: 1/1" in format_stats(st)
    # a record made under other settings or code is stale: left out of the manifest and the stats
    rec_path = full / "sequences" / "g00000_s00.json"
    rec = json.loads(rec_path.read_text())
    rec_path.write_text(json.dumps(dict(rec, spec_hash="0" * 16)))
    man = D.build_manifest(full)
    assert man["stale"] == ["g00000_s00"] and man["totals"]["sequences"] == 0 and man["totals"]["garments"] == 1
    assert dataset_stats(full)["sequences"]["total"] == 0


def test_pinch_zones_find_the_armpits_only_when_the_arms_are_down(body):
    from deepcloth.body import REGIONS
    from deepcloth.body.motion import load_motion

    b, v, _ = body
    assert not S.pinch_zones(v, v).any()  # T-pose: no self-contact
    m = load_motion("cmu_131_01", b, fps=30, seconds=0.1, blend_seconds=0)  # arms hang down
    posed = b.forward(m.pose[0], None, m.translation[0]).vertices
    p = S.pinch_zones(posed, v)
    regions = {REGIONS[r] for r in np.unique(b.regions[p])}
    assert p.sum() > 10 and {"torso", "upper_arm"} <= regions
    # asked about a few vertices only, the fold test gives the same answer as over all pairs
    idx = np.flatnonzero(p)[:5].tolist() + np.flatnonzero(~p)[:5].tolist()
    assert np.array_equal(S.pinch_zones(posed, v, which=np.array(idx))[idx], p[idx])


def test_failed_sequence_stops_at_the_first_failing_frame(body):
    b, v, lm = body
    g = G.build_garment(
        "upper", {p: 0.5 for p in G.STYLE_PARAMS["upper"]}, v, b.faces, lm, target_vertices=350, voxel=0.016
    )
    from deepcloth.body.motion import load_motion

    m = load_motion("procedural:arm_raise", b, fps=30, seconds=0.2, blend_seconds=0)
    frames = b.forward(m.pose[:5], None, m.translation[:5]).vertices
    strict = S.CheckConfig(max_stretch_p99=0.5)  # every frame fails
    res = S.simulate_sequence(g.vertices, g.faces, np.zeros(0, np.int64), frames, b.faces, None, S.SimConfig(), strict)
    assert not res.stable and res.reason == "stretch"
    assert len(res.vertices) == 2 and res.stats["stopped_at"] == 1
    full = S.simulate_sequence(
        g.vertices,
        g.faces,
        np.zeros(0, np.int64),
        frames,
        b.faces,
        None,
        S.SimConfig(),
        S.CheckConfig(max_stretch_p99=0.5, stop_early=False),
    )
    assert not full.stable and full.reason == "stretch" and len(full.vertices) == 5


def test_strain_limit_shortens_overstretched_edges_only():
    rest, e, rl, q, w = _strip()
    lim = S.StrainLimit(e, rl, w, 1.05)

    def worst(x):
        return (np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) / rl).max()

    assert worst(q) > 1.35
    assert worst(q + lim.project(q, 3)) < 1.11 and worst(q + lim.project(q, 20)) < 1.055
    assert np.allclose(lim.project(q, 20)[[0, 11]], 0)  # pins stay
    # edges at or under the limit are left alone: nothing to do for the rest shape or a compressed one
    assert lim.project(rest, 10) is None and lim.project(rest * [0.9, 1, 1], 10) is None


def test_push_out_moves_cloth_out_of_the_body(body):
    b, v, _ = body
    # a patch of cloth half inside the belly: the collision projection puts it back outside
    front = v[np.argmin(v[:, 1] + 10 * np.abs(v[:, 2] - 0.1) + 10 * np.abs(v[:, 0]))]
    grid = np.array([[x, 0.0, z] for z in (-0.02, 0.0, 0.02) for x in (-0.02, 0.0, 0.02)]) + front + [0, 0.006, 0]
    faces = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [3, 4, 7], [3, 7, 6], [4, 5, 8], [4, 8, 7]])
    field = MeshScene(v, b.faces)
    assert field.signed_distance(grid).min() < -0.003
    out = {}
    for push in (0.0, 0.002):
        cfg = S.SimConfig(gravity=0.0, contact_ke=1.0, push_out=push, substeps=2)
        sim = S.ClothSim(grid, faces, v, b.faces, cfg)
        sim.step(v)
        out[push] = field.signed_distance(sim.positions()).min()
    assert out[0.002] > 0.0015 and out[0.0] < 0.0


# ------------------------------------------------------------------ rejections
def _poke_scene():
    """A flat 5x5-vertex patch (10 cm cells, outer side +z) and a fine sphere (r 5 cm) that rises
    from under one of its inner triangles: at frame 0 it is 1 cm below the patch, at the last frame
    its top is 1 cm above it, between the patch's vertices (no garment vertex is inside it)."""
    import trimesh

    xs = np.linspace(-0.2, 0.2, 5)
    grid = np.array([[x, y, 0.0] for y in xs for x in xs])
    faces = []
    for r in range(4):
        for c in range(4):
            a, b, d, e = r * 5 + c, r * 5 + c + 1, (r + 1) * 5 + c, (r + 1) * 5 + c + 1
            faces += [[a, b, e], [a, e, d]]
    faces = np.array(faces)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    centre = np.array([0.0667, 0.0333, 0.0])
    frames = np.stack([sphere.vertices + centre + [0, 0, dz] for dz in (-0.06, -0.05, -0.04)])
    return grid, faces, frames, np.asarray(sphere.faces)


def test_frame_checks_count_body_vertices_poking_through_with_the_configured_margin():
    grid, faces, frames, bf = _poke_scene()
    e = edges(faces)
    rl = np.linalg.norm(grid[e[:, 0]] - grid[e[:, 1]], axis=1)
    below = S.frame_checks(grid, faces, frames[0], bf, e, rl)
    assert below["poke_count"] == 0 and below["depth_max"] == 0
    poking = S.frame_checks(grid, faces, frames[-1], bf, e, rl)
    assert poking["poke_count"] > S.CheckConfig().max_poke_count and poking["depth_max"] == 0
    assert 0.008 < poking["poke_max"] < 0.011  # the sphere's top, 1 cm out
    # max_poke is the margin: 1.2 cm tolerates the 1 cm cap, 0.5 cm only part of it
    assert S.frame_checks(grid, faces, frames[-1], bf, e, rl, max_poke=0.012)["poke_count"] == 0
    some = S.frame_checks(grid, faces, frames[-1], bf, e, rl, max_poke=0.005)["poke_count"]
    assert 0 < some < poking["poke_count"]
    assert S.judge([below], np.array([0.1]), True, S.CheckConfig()) == (True, "")
    assert S.judge([poking], np.array([0.1]), True, S.CheckConfig()) == (False, "body_poke_through")


def test_a_sequence_the_body_pokes_through_is_rejected_and_max_poke_is_read():
    grid, faces, frames, bf = _poke_scene()
    pinned = np.arange(len(grid))  # the patch stays put: only the body moves
    pins = np.repeat(np.eye(4)[None], len(frames), axis=0)
    cfg = S.SimConfig()
    res = S.simulate_sequence(grid, faces, pinned, frames, bf, pins, cfg)
    assert not res.stable and res.reason == "body_poke_through"
    assert res.stats["poke_count_max"] > S.CheckConfig().max_poke_count
    # the same sequence with a margin above the 1 cm cap is accepted: CheckConfig.max_poke is used
    res = S.simulate_sequence(grid, faces, pinned, frames, bf, pins, cfg, S.CheckConfig(max_poke=0.012))
    assert res.stable, res.reason
    assert res.stats["poke_count_max"] == 0


def test_a_drape_that_sinks_into_the_body_is_rejected_for_penetration(tmp_path, monkeypatch):
    plan = D.Plan(**TINY)
    D.init_dataset(tmp_path, plan)
    real = S.drape

    def sunk(garment_v, garment_f, body_v, body_f, cfg, pinned=None, frames=None):
        res = real(garment_v, garment_f, body_v, body_f, cfg, pinned=pinned, frames=1)
        c = res.vertices[-1].mean(0)
        last = (res.vertices[-1] - c) * 0.6 + c  # shrunk towards its own middle: into the hips
        return S.SimResult(vertices=np.stack([res.vertices[0], last]), seconds=0.0, build_seconds=0.0)

    monkeypatch.setattr(S, "drape", sunk)
    rec = D.make_garment(tmp_path, plan, 0)
    assert rec["status"] == "rejected" and rec["reason"] == "penetration", rec.get("reason")
    assert rec["drape_checks"]["depth_max"] > 0.002 and rec["drape_checks"]["stretch_p99"] <= 1.1
    assert not (tmp_path / "garments" / "g00000.npz").exists()
    lines = (tmp_path / "rejected.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["reason"] == "penetration"


def _strip():
    """A strip of 2 x 11 vertices (1 cm cells) torn 40 % open in its middle cell, its left end pinned."""
    xs = np.linspace(0.0, 0.1, 11)
    rest = np.array([[x, 0.0, z] for z in (0.0, 0.01) for x in xs])
    faces = np.array([[i, i + 1, i + 12] for i in range(10)] + [[i, i + 12, i + 11] for i in range(10)])
    e = edges(faces)
    rl = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    q = rest + (rest[:, :1] > 0.055) * [0.004, 0.0, 0.0]
    w = np.ones(len(rest), np.float32)
    w[[0, 11]] = 0.0
    return rest, e, rl, q, w


@pytest.mark.parametrize("per_colour", [False, True])
@pytest.mark.parametrize("iterations", [1, 3, 20])
def test_warp_strain_limit_matches_the_numpy_one(iterations, per_colour):
    """Both ways of the warp strain limit (one thread on the CPU; a launch per colour, the GPU's,
    here run on the CPU device) give the numpy reference's positions."""
    import warp as wp

    rest, e, rl, q, w = _strip()
    lim = S.StrainLimit(e, rl, w, 1.05)
    want = q + lim.project(q, iterations)
    dt = 1.0 / 600
    dev = wp.get_device("cpu")
    wq = wp.array(q.astype(np.float32), dtype=wp.vec3, device=dev)
    v0 = np.tile([0.0, 0.0, -1.0], (len(q), 1)).astype(np.float32)
    wqd = wp.array(v0, dtype=wp.vec3, device=dev)
    S.WarpStrainLimit(lim, dev).project(wq, wqd, iterations, dt, per_colour=per_colour)
    got = wq.numpy()
    assert np.abs(got - want).max() < 1e-6
    # the velocities follow the correction
    assert np.abs(wqd.numpy() - (v0 + (got - q.astype(np.float32)) / dt)).max() < 1e-2
    assert np.allclose(got[[0, 11]], q[[0, 11]])  # pins stay


def test_deep_vertices_are_not_thrown_out_in_one_go(body):
    b, v, _ = body
    # a patch of cloth on the belly, one vertex 3 cm inside the body, one 5 mm inside: the projection
    # puts the shallow one out and moves the deep one out by one step only (in a fold the nearest
    # surface can be the far side of the fold) -- unless it is pinned: the solver cannot move a pin
    front = v[np.argmin(v[:, 1] + 10 * np.abs(v[:, 2] - 0.1) + 10 * np.abs(v[:, 0]))]
    grid = np.array([[x, 0.0, z] for z in (-0.02, 0.0, 0.02) for x in (-0.02, 0.0, 0.02)]) + front + [0, -0.01, 0]
    grid[4, 1] += 0.04  # 3 cm inside
    grid[1, 1] += 0.015  # 5 mm inside
    faces = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [3, 4, 7], [3, 7, 6], [4, 5, 8], [4, 8, 7]])
    field = MeshScene(v, b.faces)
    d0 = field.signed_distance(grid)
    assert d0[4] < -0.02 and -0.008 < d0[1] < -0.002
    out = {}
    for depth, pinned in ((0.0, None), (0.01, None), (0.01, [4])):
        cfg = S.SimConfig(
            gravity=0.0, contact_ke=1.0, strain_limit=0.0, push_out_max_depth=depth, substeps=1, iterations=1
        )
        sim = S.ClothSim(grid, faces, v, b.faces, cfg, pinned=None if pinned is None else np.array(pinned))
        sim.step(v, None if pinned is None else grid[pinned])
        out[depth, pinned is not None] = field.signed_distance(sim.positions())
    assert out[0.0, False][4] > 0.0015 and out[0.0, False][1] > 0.0015  # no limit: both thrown out
    assert out[0.01, False][1] > 0.0015  # the shallow one still goes out
    step = out[0.01, False][4] - d0[4]  # the deep one: one step of push_out_deep_step (1 mm) out
    assert 0.0003 < step < 0.002 and out[0.01, False][4] < -0.02, step
    assert out[0.01, True][4] > 0.0015  # pinned: projected at any depth


def test_the_simulation_device_is_a_gpu_only_where_warp_sees_one(monkeypatch):
    import warp as wp

    assert S.resolve_device("cpu") == "cpu" and S.resolve_device("cuda:1") == "cuda:1"
    monkeypatch.delenv("DEEPCLOTH_SIM_DEVICE", raising=False)
    assert S.resolve_device("auto") == ("cuda" if wp.is_cuda_available() else "cpu")
    monkeypatch.setenv("DEEPCLOTH_SIM_DEVICE", "cpu")
    assert S.resolve_device("auto") == "cpu"
    # the device is not part of a dataset item's key: both run the same simulation
    assert "device" not in S.config_dict(S.SimConfig(device="cuda"))
    assert S.config_dict(S.SimConfig(device="cuda")) == S.config_dict(S.SimConfig(device="cpu"))
