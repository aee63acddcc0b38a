"""Motions: BVH / DeepMimic parsing of the real files, retargeting onto the one rig (Anny's own),
procedural clips, resampling and the blend from the rest pose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deepcloth.body import motion as M
from deepcloth.errors import InputError, MissingInputError

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "mocap"


def _shared(rel: str) -> Path:
    p = SHARED / rel
    if not p.is_file():
        pytest.skip(f"third-party mocap {rel} not found beside the checkout ({SHARED})")
    return p


@pytest.fixture(scope="module")
def body():
    from deepcloth.body import BodyConfig, load_body

    return load_body(BodyConfig())  # the one rig


@pytest.mark.parametrize("name,frames", [("01_01", 2752), ("131_01", 994), ("131_03", 1102)])
def test_bvh_parses_real_cmu_files(name, frames):
    clip = M.read_bvh(_shared(f"cmu/{name}.bvh"))
    assert len(clip.joint_names) == 31
    assert clip.joint_names[0] == "Hips"
    assert clip.num_frames == frames
    assert clip.fps == pytest.approx(120.0, rel=1e-3)
    assert clip.scheme == ("cmu_mb" if name == "01_01" else "cmu_asf")
    # CMU length unit is ~0.056 m: the leg-length estimate must land near it
    assert 0.045 < clip.unit_m < 0.07
    rot, pos = clip.world()
    assert rot.shape == (frames, 31, 3, 3) and np.all(np.isfinite(pos))


def test_builtin_clips_are_committed_at_30fps():
    clips = M.builtin_clips()
    for key in ("cmu_01_01", "cmu_131_01", "cmu_131_03", "deepmimic_walk", "deepmimic_dance_a"):
        assert key in clips
    c = M.read_clip(clips["cmu_131_01"])
    assert c.fps == pytest.approx(30.0, rel=1e-3) and c.num_frames == 249
    assert (M.MOTIONS_DIR / "CMU_USAGE.txt").is_file() and (M.MOTIONS_DIR / "LICENSE_DEEPMIMIC_MIT").is_file()


def test_bvh_rejects_malformed_text():
    with pytest.raises(InputError):
        M.parse_bvh("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0\n", source="bad.bvh")
    with pytest.raises(InputError):
        M.parse_bvh("not a bvh at all")
    good = "HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}\nMOTION\nFrames: 2\nFrame Time: 0.5\n0 0 0\nnan 0 0\n"
    with pytest.raises(InputError):
        M.parse_bvh(good)
    with pytest.raises(MissingInputError):
        M.read_bvh("/nonexistent/clip.bvh")


def test_bvh_channel_order_and_positions():
    text = (
        "HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        "JOINT Knee\n{\nOFFSET 0 -1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\nOFFSET 0 -1 0\n}\n}\n}\n"
        "MOTION\nFrames: 1\nFrame Time: 0.1\n1 2 3 90 0 0 0 0 0\n"
    )
    c = M.parse_bvh(text)
    assert c.root_positions[0].tolist() == [1, 2, 3]
    _, pos = c.world()
    # Z rotation by 90 degrees turns the (0,-1,0) offset into (+1,0,0)
    assert np.allclose(pos[0, 1], [2, 2, 3], atol=1e-9)
    assert np.allclose(c.end_offsets[1], [0, -1, 0])


def test_deepmimic_reader():
    clip = M.read_deepmimic(_shared("deepmimic/humanoid3d_walk.txt"))
    assert len(clip.joint_names) == 15 and clip.num_frames == 39
    assert clip.fps == pytest.approx(30.0, rel=1e-3) and clip.loop
    longer = M.loop_clip(clip, 5.0)
    assert (longer.num_frames - 1) / longer.fps >= 5.0
    # the root keeps advancing over the repeats (a walk goes somewhere)
    assert abs(longer.root_positions[-1, 0] - longer.root_positions[0, 0]) > 2 * abs(
        clip.root_positions[-1, 0] - clip.root_positions[0, 0]
    )


def _feet(body):
    """Every bone playing a CMU foot or toe bone (Anny's rig has five toes a foot)."""
    bones = M.cmu_bones(body)
    return sorted({k for n in ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase") for k in bones[n]})


def _joint(body, name):
    return M.bone_index(body, name)  # CMU names, played by the one rig's bones


@pytest.mark.parametrize("spec", ["cmu_131_01", "cmu_01_01", "deepmimic_walk"])
def test_retarget_keeps_bone_lengths_and_feet_on_the_floor(body, spec):
    m = M.load_motion(spec, body, None, fps=30, seconds=3.0, blend_seconds=0)
    out = body.forward(m.pose, None, m.translation)
    tj = body.tpose_joints()
    for a, b in (("LeftUpLeg", "LeftLeg"), ("LeftLeg", "LeftFoot"), ("RightArm", "RightForeArm"), ("Spine1", "Neck")):
        ia, ib = _joint(body, a), _joint(body, b)
        rest = np.linalg.norm(tj[ia] - tj[ib])
        posed = np.linalg.norm(out.joints[:, ia] - out.joints[:, ib], axis=1)
        assert np.allclose(posed, rest, atol=1e-6)
    feet = _feet(body)
    lowest = out.joints[:, feet, 2].min(axis=1)
    rest_foot = tj[feet, 2].min()
    assert lowest.min() == pytest.approx(rest_foot, abs=0.03)  # grounded (over the whole clip, exactly)
    assert np.median(lowest) - rest_foot < 0.08  # a foot is near the floor most of the time
    hips = out.joints[:, 0, 2]
    assert np.all(hips > rest_foot + 0.45) and np.all(hips < 0.45)  # upright, plausible hip height
    assert np.all(out.vertices[:, :, 2].min(axis=1) > m.floor_z - 0.05)


def test_retarget_aligns_rest_poses(body):
    """01_01 starts in a T-pose (like the target); 131_01 rests with the arms down."""
    lh, la = _joint(body, "LeftHand"), _joint(body, "LeftArm")
    t = body.forward(M.load_motion("cmu_01_01", body, fps=30, seconds=0.1, blend_seconds=0).pose[:1], None).joints[0]
    assert abs(t[lh, 2] - t[la, 2]) < 0.08
    d = body.forward(M.load_motion("cmu_131_01", body, fps=30, seconds=0.1, blend_seconds=0).pose[:1], None).joints[0]
    assert d[la, 2] - d[lh, 2] > 0.3
    # the walk heads towards -Y (the body's front) after the heading normalisation
    for spec, secs in (("cmu_131_01", None), ("deepmimic_walk", 3.0)):
        w = M.load_motion(spec, body, fps=30, seconds=secs, blend_seconds=0)
        assert w.translation[-1, 1] < -1.5
        assert abs(w.translation[-1, 0]) < 0.7 * abs(w.translation[-1, 1])


def test_resample_and_blend(body):
    m = M.retarget(M.read_clip(M.builtin_clips()["deepmimic_walk"]), body)
    r = M.resample(m, 60.0)
    assert r.fps == 60.0 and r.duration == pytest.approx(m.duration, abs=1 / 60)
    assert r.num_frames == pytest.approx(2 * m.num_frames, abs=2)
    b = M.blend_from_rest(r, 0.5, hold_seconds=0.1)
    # the clip starts playing during the blend (rate 0 → 1): 6 rest frames, 30 blend frames over
    # the clip's first 15, then the clip at normal speed
    assert b.rest_frames == 36 and b.num_frames == r.num_frames + 21
    assert np.allclose(b.pose[:6], 0) and np.allclose(b.translation[:6], 0)
    assert np.allclose(b.pose[b.rest_frames :], r.pose[15:], atol=1e-6)
    step = np.abs(np.diff(b.pose[: b.rest_frames + 1], axis=0)).max()
    assert step < 0.2  # smooth blend, no jump into the clip


def test_the_blend_into_a_fast_clip_is_longer(body):
    """``max_blend_accel``: the jog (16 m/s² into it with 0.5 s) gets a longer blend that keeps its
    root under 10 m/s²; a walk keeps the plain 0.5 s; without the option nothing changes."""
    from deepcloth.body.motion.library import blend_root_accel

    kw = dict(fps=30, seconds=1.0, start_seconds=0.5, blend_seconds=0.5, hold_seconds=2 / 30)
    plain = M.load_motion("deepmimic_jog", body, **kw)
    assert blend_root_accel(plain) > 10.0 and plain.meta["blend_seconds"] == 0.5
    jog = M.load_motion("deepmimic_jog", body, max_blend_accel=10.0, **kw)
    assert jog.meta["blend_seconds"] > 0.5 and blend_root_accel(jog) <= 10.0
    assert jog.num_frames > plain.num_frames and jog.rest_frames > plain.rest_frames
    walk = M.load_motion("deepmimic_walk", body, max_blend_accel=10.0, **kw)
    assert walk.meta["blend_seconds"] == 0.5


def test_blend_reaches_a_run_at_speed_without_a_jolt(body):
    """The body accelerates into a run during the blend; it must not start at full speed in one frame."""
    m = M.load_motion("deepmimic_run", body, fps=30, seconds=1.0, blend_seconds=0.5, hold_seconds=2 / 30)
    assert m.num_frames == 2 + 46 and m.rest_frames == 17
    speed = np.linalg.norm(np.diff(m.translation[:, :2], axis=0), axis=1) * 30  # horizontal root speed, m/s
    assert speed[:2].max() < 1e-9 and speed[-10:].mean() > 2.5  # from standstill to a run
    accel = np.abs(np.diff(speed)) * 30
    assert accel.max() < 25.0  # m/s² (the old blend: ~150, 0 to 5 m/s in one frame)


@pytest.mark.parametrize("name", M.PROCEDURAL)
def test_procedural_clips(body, name):
    m = M.procedural(name, body, fps=15, seconds=2.0)
    assert m.num_frames == 31 and np.all(np.isfinite(m.pose))
    assert np.abs(m.pose).max() > 0.3  # it moves
    out = body.forward(m.pose, None, m.translation)
    feet = _feet(body)
    lowest = out.joints[:, feet, 2].min(axis=1)
    assert np.allclose(lowest, body.tpose_joints()[feet, 2].min(), atol=1e-6)  # stands on the floor every frame


def test_unknown_motion_names(body):
    with pytest.raises(MissingInputError):
        M.load_motion("no_such_clip", body)
    with pytest.raises(InputError):
        M.procedural("moonwalk", body)


def test_motion_show_writes_a_contact_sheet_and_a_video(tmp_path):
    import cv2
    from typer.testing import CliRunner

    from deepcloth.commands.motion import app

    runner = CliRunner()
    png, mp4 = tmp_path / "walk.png", tmp_path / "walk.mp4"
    r = runner.invoke(
        app, ["show", "deepmimic_walk", "--out", str(png), "--seconds", "0.5", "--frames", "3", "--size", "120"]
    )
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(png))
    assert img.shape == (120, 360, 3) and (img < 250).any()  # three frames with a body drawn
    r = runner.invoke(app, ["show", "procedural:squat", "--out", str(mp4), "--seconds", "0.3", "--size", "96"])
    assert r.exit_code == 0, r.output
    cap = cv2.VideoCapture(str(mp4))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10


def test_arm_clearance_lifts_arms_pressed_into_the_torso(body):
    from scipy.spatial import cKDTree

    from deepcloth.body import REGIONS
    from deepcloth.body.motion import arm_clearance, bone_index, load_motion

    heavy = body.shape_from_dict(dict(weight=0.9, muscle=0.5))
    m = load_motion("cmu_131_01", body, heavy, fps=30, seconds=0.3, blend_seconds=0)
    lifted = arm_clearance(m, body, heavy, clearance=0.02)
    reg = np.asarray(body.regions)
    tv, tj = body.tpose_vertices(heavy), body.tpose_joints(heavy)
    arm = np.isin(reg, [REGIONS.index("upper_arm"), REGIONS.index("forearm"), REGIONS.index("hand")])
    arm &= np.minimum(*(np.linalg.norm(tv - tj[bone_index(body, n)], axis=1) for n in ("LeftArm", "RightArm"))) > 0.08
    torso = reg == REGIONS.index("torso")

    def gap(motion):
        v = body.forward(motion.pose, heavy, motion.translation).vertices
        return np.array([cKDTree(f[torso]).query(f[arm])[0].min() for f in v])

    before, after = gap(m), gap(lifted)
    # a heavy body's hanging arms sit in its sides; lifted (by at most 30°) they clear it by centimetres
    assert np.median(before) < 0.005 and np.median(after) > np.median(before) + 0.008
    assert 0 < lifted.meta["arm_clearance"]["mean_degrees"] <= 30
    slim = load_motion("cmu_131_01", body, None, fps=30, seconds=0.3, blend_seconds=0)
    assert arm_clearance(slim, body, None).meta["arm_clearance"]["mean_degrees"] > 0
    legs = [bone_index(body, n) for n in ("LeftUpLeg", "RightLeg", "Hips", "Spine")]
    assert np.allclose(lifted.pose[:, legs], m.pose[:, legs]) and np.array_equal(lifted.translation, m.translation)
    # arms held up in the T-pose are already clear: nothing changes
    still = load_motion("procedural:arm_raise", body, None, fps=30, seconds=0.1, blend_seconds=0)
    assert np.allclose(arm_clearance(still, body, None).pose, still.pose)


def test_a_fitted_body_plays_a_cmu_clip():
    """One rig (docs/body.md): the body align fits (the default body config) is the body a CMU clip
    is retargeted to. Fit it to a posed body of another shape, retarget a shipped CMU BVH onto the
    fitted shape and check that the posed body follows the clip."""
    from deepcloth.body import BodyConfig, load_body
    from deepcloth.body.fit import fit_to_vertices

    body = load_body(BodyConfig())  # the one rig: what align fits, what motions and data use
    rng = np.random.default_rng(3)
    shape = body.default_shape().copy()
    for k, v in dict(height=0.7, weight=0.65, muscle=0.4, gender=0.2).items():
        shape[body.shape_labels.index(k)] = v
    sj = body.semantic_joints()
    pose = np.zeros((len(body.bone_names), 3))
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        pose[sj[f"{side}_shoulder"]] = [0.0, sgn * 1.1, 0.0]  # arms down
        pose[sj[f"{side}_elbow"]] = [0.0, 0.0, sgn * 0.3]
        pose[sj[f"{side}_knee"]] = [0.15, 0.0, 0.0]
    pose[sj["spine"]] = rng.normal(0, 0.05, 3)
    target = body.forward(pose, shape, np.array([0.1, -0.2, 0.05])).vertices
    fit = fit_to_vertices(body, target)
    assert fit.metrics["vertex_error_mm"] < 10.0
    assert np.abs(fit.shape - body.default_shape()).max() > 0.1  # a shape of its own, not the default

    clip = M.read_bvh(M.builtin_clips()["cmu_01_01"])  # ships with the package (30 fps excerpt)
    m = M.retarget(clip, body, fit.shape)
    assert m.bone_names == list(body.bone_names) and m.num_frames == clip.num_frames
    out = body.forward(m.pose, fit.shape, m.translation)
    assert np.all(np.isfinite(out.vertices)) and np.all(np.isfinite(out.joints))

    # limbs point where the source's do: the tilt from the vertical of every mapped limb bone is
    # independent of the heading retargeting turns the clip to
    src_rot, src_pos = clip.world()
    src_pos = src_pos @ clip.to_world.T
    table = M.JOINT_MAPS[clip.scheme]
    src = {n: clip.joint_names.index(n) for n in clip.joint_names}
    bi = lambda n: M.bone_index(body, n)  # noqa: E731
    for side in ("Left", "Right"):
        for a, b in (("UpLeg", "Leg"), ("Leg", "Foot"), ("Arm", "ForeArm"), ("ForeArm", "Hand")):
            t_dir = out.joints[:, bi(side + b)] - out.joints[:, bi(side + a)]
            s_dir = src_pos[:, src[table[side + b]]] - src_pos[:, src[table[side + a]]]
            tz = t_dir[:, 2] / np.linalg.norm(t_dir, axis=1)
            sz = s_dir[:, 2] / np.linalg.norm(s_dir, axis=1)
            assert np.abs(tz - sz).mean() < 0.05, (side + a, np.abs(tz - sz).mean())
    # the root travels as the source's does (scaled by the leg ratio), the feet step and stay on the floor
    s_path = np.linalg.norm(np.diff(src_pos[:, src["Hips"]][:, :2], axis=0), axis=1).sum()
    t_path = np.linalg.norm(np.diff(m.translation[:, :2], axis=0), axis=1).sum()
    assert t_path == pytest.approx(s_path * m.meta["scale"], rel=1e-6) and t_path > 1.0
    feet = out.joints[:, [bi("LeftFoot"), bi("RightFoot")]]
    assert np.ptp(feet[:, :, 0], axis=0).min() > 0.3 or np.ptp(feet[:, :, 1], axis=0).min() > 0.3
    assert np.ptp(feet[:, :, 2], axis=0).min() > 0.05  # the feet lift
    assert out.vertices[..., 2].min() > m.floor_z - 0.03  # nothing sinks far into the floor


def test_retargeting_names_the_rig_it_needs():
    from types import SimpleNamespace

    from deepcloth.errors import ModelError

    smpl_like = SimpleNamespace(bone_names=["pelvis", "left_hip", "right_hip"], bone_parents=np.array([-1, 0, 0]))
    clip = M.read_bvh(M.builtin_clips()["cmu_01_01"])
    with pytest.raises(ModelError, match=r"no bone for the CMU bone 'Hips'.*Anny's rigs"):
        M.retarget(clip, smpl_like)


@pytest.mark.parametrize("name", ["cmu_01_01", "cmu_131_01", "deepmimic_run", "deepmimic_dance_a"])
def test_both_anny_rigs_follow_the_source_limbs(name):
    """Anny's own rig (the one rig) plays CMU-named motions through its CMU bone table as faithfully as
    the CMU-named rig: every mapped limb bone and the trunk tilt as the source's do."""
    from deepcloth.body import BodyConfig, load_body

    clip = M.read_clip(M.builtin_clips()[name])
    src_pos = clip.world()[1] @ clip.to_world.T
    table = M.JOINT_MAPS[clip.scheme]
    src = {n: i for i, n in enumerate(clip.joint_names)}
    pairs = [
        (s + a, s + b) for s in ("Left", "Right") for a, b in (("UpLeg", "Leg"), ("Leg", "Foot"), ("Arm", "ForeArm"))
    ]
    trunk = ("Hips", "Neck")
    pairs.append(trunk)
    for rig in ("default", "cmu_mb"):
        body = load_body(BodyConfig(rig=rig))
        m = M.retarget(clip, body)
        out = body.forward(m.pose, None, m.translation)
        for a, b in pairs:
            t = out.joints[:, M.bone_index(body, b)] - out.joints[:, M.bone_index(body, a)]
            s = src_pos[:, src[table[b]]] - src_pos[:, src[table[a]]]
            tilt = np.degrees(
                np.arcsin(t[:, 2] / np.linalg.norm(t, axis=1)) - np.arcsin(s[:, 2] / np.linalg.norm(s, axis=1))
            )
            # limbs to 2 degrees; the trunk runs through bones no source joint maps (Anny's rig has five
            # spine bones, CMU three), so its tilt may differ by a few degrees on either rig
            assert np.abs(tilt).mean() < (8.0 if (a, b) == trunk else 2.0), (rig, a, b, np.abs(tilt).mean())
