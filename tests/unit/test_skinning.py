"""Garment skinning: weights from the body under a garment, skinning over a motion, inverse skinning
(the direct encode's un-pose), and the clip that starts from a scan's fitted pose."""

from __future__ import annotations

import numpy as np
import pytest

from deepcloth.errors import InputError, MissingInputError
from deepcloth.garment.skinning import garment_weights, skin, smooth_weights, smoothing_iterations, unpose


@pytest.fixture(scope="module")
def anny():
    from deepcloth.body import load_body

    return load_body("anny")


def _shell(body, offset=0.01):
    v = body.tpose_vertices()
    return v + offset * body.vertex_normals(v), np.asarray(body.faces)


def _pose(body, seed=0, scale=0.35):
    p = np.random.default_rng(seed).normal(0, scale, (len(body.bone_names), 3))
    p[0] = [0.1, -0.2, 0.3]
    return p


def test_skin_reproduces_the_body_model_and_batches_frames(anny):
    tv = anny.tpose_vertices()
    poses = np.stack([_pose(anny, s) for s in range(3)])
    out = anny.forward(poses)
    frames = skin(tv, anny.skin_weights, out.skinning)
    assert frames.shape == (3, len(tv), 3)
    assert np.abs(frames - out.vertices).max() < 1e-9
    assert np.abs(skin(tv, anny.skin_weights, out.skinning[1]) - out.vertices[1]).max() < 1e-9


def test_unpose_then_skin_returns_the_posed_garment(anny):
    gv, gf = _shell(anny)
    out = anny.forward(_pose(anny))
    w = garment_weights(gv, gf, anny.tpose_vertices(), anny.faces, anny.skin_weights, radius=0.02)
    posed = skin(gv, w, out.skinning)
    back = unpose(posed, w, out.skinning)
    assert np.abs(back - gv).max() < 1e-8
    assert np.abs(skin(back, w, out.skinning) - posed).max() < 1e-8


def test_weights_read_in_the_pose_unpose_a_garment_close_to_its_tpose(anny):
    """The encode case: weights are read from the posed body, not the T-pose one."""
    gv, gf = _shell(anny, 0.015)
    pose = np.zeros((len(anny.bone_names), 3))  # a scan-like pose: the major joints only
    rng = np.random.default_rng(3)
    for name in (
        "spine",
        "neck",
        "l_shoulder",
        "r_shoulder",
        "l_elbow",
        "r_elbow",
        "l_hip",
        "r_hip",
        "l_knee",
        "r_knee",
    ):
        pose[anny.semantic_joints()[name]] = rng.normal(0, 0.25, 3)
    out = anny.forward(pose)
    w_true = garment_weights(gv, gf, anny.tpose_vertices(), anny.faces, anny.skin_weights, radius=0.0)
    posed = skin(gv, w_true, out.skinning)
    w_posed = garment_weights(posed, gf, out.vertices, anny.faces, anny.skin_weights, radius=0.0)
    err = np.linalg.norm(unpose(posed, w_posed, out.skinning) - gv, axis=1)
    assert np.median(err) < 1e-4 and np.percentile(err, 99) < 0.01, (np.median(err), np.percentile(err, 99))


def test_weights_are_normalised_and_smoothing_spreads_them(anny):
    gv, gf = _shell(anny)
    w0 = garment_weights(gv, gf, anny.tpose_vertices(), anny.faces, anny.skin_weights, radius=0.0)
    w1 = smooth_weights(w0, gv, gf, 0.08)
    assert np.allclose(w0.sum(1), 1) and np.allclose(w1.sum(1), 1)
    assert (w1 >= -1e-12).all()
    # diffusion spreads weight over more bones and lowers the largest weight per vertex
    assert (w1 > 1e-3).sum(1).mean() > (w0 > 1e-3).sum(1).mean()
    assert w1.max(1).mean() < w0.max(1).mean()
    assert smoothing_iterations(gv, gf, 0.0) == 0
    assert smoothing_iterations(gv, gf, 0.1) > smoothing_iterations(gv, gf, 0.05) > 0


def test_bad_input_is_an_input_error(anny):
    gv, gf = _shell(anny)
    out = anny.forward(_pose(anny))
    w = anny.skin_weights
    with pytest.raises(InputError):
        skin(gv[:10], w, out.skinning)
    bad = gv.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError):
        unpose(bad, w, out.skinning)


# ------------------------------------------------------------------ motions played from a scan's pose
def test_start_from_pose_begins_at_the_fit_and_faces_its_way(anny):
    from scipy.spatial.transform import Rotation

    from deepcloth.body.motion import load_motion, start_from_pose

    m = load_motion("deepmimic_walk", anny, fps=30, seconds=1.0, blend_seconds=0.0)
    pose = _pose(anny, 5, 0.1)
    pose[0] = [0.0, 0.0, np.radians(70)]  # the scan faces 70 degrees away from -Y
    root = np.array([0.3, -0.2, 0.9])
    s = start_from_pose(m, pose, root, floor_z=0.02, seconds=0.5)
    assert s.num_frames == m.num_frames + 15 and s.rest_frames == 15
    assert np.allclose(s.pose[0], pose) and np.allclose(s.translation[0], root)
    # after the blend: the clip's own joint angles, turned by 70 degrees about Z
    assert np.allclose(s.pose[15:, 1:], m.pose[:, 1:])
    f0 = Rotation.from_rotvec(s.pose[15, 0]).apply([0, -1, 0])
    fm = Rotation.from_rotvec(m.pose[0, 0]).apply([0, -1, 0])
    turned = np.degrees(np.arctan2(f0[1], f0[0]) - np.arctan2(fm[1], fm[0]))
    assert abs((turned - 70 + 180) % 360 - 180) < 1.0
    # the clip's floor moved to the fit's floor
    assert np.isclose(s.translation[15, 2] - m.translation[0, 2], 0.02 - m.floor_z)


def test_motion_names_short_names_and_errors(tmp_path, anny):
    from deepcloth.body.motion import read_pose_file, resolve_motion_name

    assert resolve_motion_name("walk") == "deepmimic_walk"
    assert resolve_motion_name("squat") == "procedural:squat"
    with pytest.raises(MissingInputError, match="deepmimic_walk"):
        resolve_motion_name("moonwalk")
    j = len(anny.bone_names)
    good = tmp_path / "p.npz"
    np.savez(good, pose=np.zeros((4, j, 3)), translation=np.zeros((4, 3)), fps=np.array(24.0))
    m = read_pose_file(good, anny)
    assert m.num_frames == 4 and m.fps == 24.0
    for name, arrays in {
        "nan": dict(pose=np.full((4, j, 3), np.nan), translation=np.zeros((4, 3))),
        "empty": dict(pose=np.zeros((0, j, 3)), translation=np.zeros((0, 3))),
        "shape": dict(pose=np.zeros((4, 7, 3)), translation=np.zeros((4, 3))),
        "missing": dict(pose=np.zeros((4, j, 3))),
    }.items():
        p = tmp_path / f"{name}.npz"
        np.savez(p, **arrays)
        with pytest.raises(InputError):
            read_pose_file(p, anny)


def test_a_mixamo_named_bvh_plays_like_its_cmu_original(tmp_path, anny):
    """Another common naming: the CMU clip renamed the way Mixamo rigs name bones (namespace
    prefix, Spine/Spine1/Spine2 up the back) is detected as such and moves the body the same way."""
    import re

    from deepcloth.body.motion import fk_joints, load_motion, read_clip
    from deepcloth.body.motion.library import builtin_clips

    text = builtin_clips()["cmu_01_01"].read_text()
    rename = {"LowerBack": "Spine", "Spine": "Spine1", "Spine1": "Spine2"}
    text = re.sub(r"(ROOT|JOINT) (\S+)", lambda m: f"{m.group(1)} mixamorig:{rename.get(m.group(2), m.group(2))}", text)
    path = tmp_path / "mixamo_01_01.bvh"
    path.write_text(text)
    assert read_clip(path).scheme == "mixamo"
    a = load_motion("cmu_01_01", anny, fps=30, seconds=1.0, blend_seconds=0.0)
    b = load_motion(str(path), anny, fps=30, seconds=1.0, blend_seconds=0.0)
    from deepcloth.body.motion import pose_to_world_deltas

    parents = np.asarray(anny.bone_parents)
    tj = anny.tpose_joints()
    ja = fk_joints(pose_to_world_deltas(a.pose, parents), parents, tj, a.translation)
    jb = fk_joints(pose_to_world_deltas(b.pose, parents), parents, tj, b.translation)
    sj = anny.semantic_joints()
    idx = [sj[n] for n in ("l_knee", "r_knee", "l_ankle", "r_ankle", "l_wrist", "r_wrist", "head")]
    err = np.linalg.norm(ja[:, idx] - jb[:, idx], axis=-1)
    # the hip joints and second neck bone CMU has and Mixamo lacks follow their parents: a few cm
    assert err.mean() < 0.015 and err.max() < 0.05, (err.mean(), err.max())
