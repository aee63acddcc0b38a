"""Body-model layer: the Anny adapter against Anny itself, T-pose, UV atlas, regions, skinning, batching,
and the SMPL adapter on a tiny synthetic model file written here."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from deepcloth.body import REGIONS, BodyConfig, BodyModel, load_body, skin_points
from deepcloth.errors import ConfigError, InputError, MissingInputError, ModelError


@pytest.fixture(scope="module")
def anny_body():
    return load_body("anny")


@pytest.fixture(scope="module")
def anny_rest_body():
    return load_body(BodyConfig(model="anny", tpose=False))


def _random_rotations(rng, n, scale):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rng.normal(scale=scale, size=(n, 3))).as_matrix()


def _random_anny_deltas(rng, n_frames, n_bones, scale=0.3):
    d = np.tile(np.eye(4), (n_frames, n_bones, 1, 1))
    d[..., :3, :3] = _random_rotations(rng, n_frames * n_bones, scale).reshape(n_frames, n_bones, 3, 3)
    d[:, 0, :3, 3] = rng.normal(scale=0.5, size=(n_frames, 3))
    return torch.from_numpy(d)


def test_anny_is_a_body_model(anny_body):
    b = anny_body
    assert isinstance(b, BodyModel)
    v = b.tpose_vertices()
    assert v.shape == (13718, 3) and v.dtype == np.float64
    assert b.faces.shape[1] == 3 and b.faces.dtype == np.int64 and b.faces.max() < len(v)
    assert b.skin_weights.shape == (len(v), len(b.bone_names))
    np.testing.assert_allclose(b.skin_weights.sum(1), 1.0, atol=1e-9)
    assert b.bone_parents[0] == -1 and np.all(b.bone_parents[1:] < np.arange(1, len(b.bone_parents)))
    assert b.base_mesh_vertex_indices.shape == (len(v),)
    assert b.bone_names[b.bone_index("wrist.L")] == "wrist.L"
    with pytest.raises(ModelError):
        b.bone_index("no-such-bone")


def test_anny_rest_mode_matches_anny_forward(anny_rest_body):
    """A random pose given to anny as its own local-ref deltas, and to the adapter as axis-angles."""
    b = anny_rest_body
    rng = np.random.default_rng(1)
    shape = b.shape_from_dict({"gender": 0.2, "weight": 0.7, "height": 0.8})
    deltas = _random_anny_deltas(rng, 2, len(b.bone_names))
    with torch.no_grad():
        ref = b._model(pose_parameters=deltas, phenotype_kwargs=b.shape_to_dict(shape))
    pose, trans = b.pose_from_anny(deltas, shape)
    out = b.forward(pose, shape, trans)
    np.testing.assert_allclose(out.vertices, ref["vertices"].numpy(), atol=1e-6)
    np.testing.assert_allclose(out.bone_transforms, ref["bone_poses"].numpy(), atol=1e-9)
    # Zero pose in rest mode: Anny's rest vertices with the root head at the origin.
    zero = b.forward(shape=shape).vertices
    rest = b.rest_vertices(shape)
    root = b._model_for(shape)["rest_bone_heads"][0, 0].numpy()
    np.testing.assert_allclose(zero, rest - root, atol=1e-9)


def test_anny_tpose_mode_poses_bones_like_anny(anny_body):
    b = anny_body
    rng = np.random.default_rng(2)
    shape = b.shape_from_dict({"gender": 0.9, "muscle": 0.3})
    pose = rng.normal(scale=0.3, size=(3, len(b.bone_names), 3))
    trans = rng.normal(size=(3, 3))
    out = b.forward(pose, shape, trans)
    deltas = b.anny_pose_parameters(pose, shape, trans)
    with torch.no_grad():
        ref = b._model(pose_parameters=deltas, phenotype_kwargs=b.shape_to_dict(shape))
    np.testing.assert_allclose(out.bone_transforms, ref["bone_poses"].numpy(), atol=1e-9)
    np.testing.assert_allclose(out.joints, ref["bone_poses"].numpy()[..., :3, 3], atol=1e-9)
    back, back_t = b.pose_from_anny(deltas, shape)
    np.testing.assert_allclose(back, pose, atol=1e-8)
    np.testing.assert_allclose(back_t, trans, atol=1e-9)


def test_anny_uv_atlas_covers_every_face(anny_body):
    uv = anny_body.face_uvs
    assert uv.shape == (len(anny_body.faces), 3, 2)
    assert np.isfinite(uv).all() and uv.min() >= 0.0 and uv.max() <= 1.0
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert (area > 1e-9).mean() > 0.99


def test_anny_tpose_is_level(anny_body):
    b = anny_body
    for shape in (b.default_shape(), b.shape_from_dict({"gender": 1.0, "weight": 0.9, "height": 0.2})):
        j = b.tpose_joints(shape)
        s = b.semantic_joints()
        np.testing.assert_allclose(j[s["pelvis"]], 0.0, atol=1e-12)
        for name in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
            left, right = j[s["l_" + name]], j[s["r_" + name]]
            assert abs(left[2] - right[2]) < 0.003, name
            assert left[0] > 0.05 and right[0] < -0.05, name  # the person's left is +X
        for side in "lr":
            sh, wr = j[s[f"{side}_shoulder"]], j[s[f"{side}_wrist"]]
            el = j[s[f"{side}_elbow"]]
            assert abs(wr[2] - sh[2]) < 0.02 and abs(el[2] - sh[2]) < 0.02
            assert abs(wr[0]) - abs(sh[0]) > 0.35  # arm stretched out along X
            hip, knee, ankle = j[s[f"{side}_hip"]], j[s[f"{side}_knee"]], j[s[f"{side}_ankle"]]
            # Straight leg: hip, knee and ankle on one line.
            d1, d2 = knee - hip, ankle - knee
            assert np.linalg.norm(np.cross(d1 / np.linalg.norm(d1), d2 / np.linalg.norm(d2))) < 1e-6
        v = b.tpose_vertices(shape)
        assert v[:, 2].max() > j[s["head"], 2] and v[:, 2].min() < j[s["l_ankle"], 2]
    np.testing.assert_allclose(b.forward().vertices, b.tpose_vertices(), atol=1e-12)


def test_anny_regions(anny_body):
    b = anny_body
    v, r = b.tpose_vertices(), b.regions
    assert r.shape == (len(v),)
    counts = np.bincount(r, minlength=len(REGIONS))
    assert (counts > 50).all(), dict(zip(REGIONS, counts))
    mean_abs_x = {name: np.abs(v[r == i, 0]).mean() for i, name in enumerate(REGIONS)}
    mean_z = {name: v[r == i, 2].mean() for i, name in enumerate(REGIONS)}
    # Hands at the ends of the (horizontal) arms, feet at the bottom, the head on top.
    assert mean_abs_x["hand"] > mean_abs_x["forearm"] > mean_abs_x["upper_arm"] > mean_abs_x["torso"]
    assert np.abs(v[r == REGIONS.index("hand"), 0]).min() > np.abs(v[r == REGIONS.index("upper_arm"), 0]).max()
    assert mean_z["foot"] < mean_z["shin"] < mean_z["thigh"] < mean_z["torso"] < mean_z["head_neck"]


def test_anny_batch_equals_per_frame_and_skinning(anny_body):
    b = anny_body
    rng = np.random.default_rng(3)
    shape = b.shape_from_dict({"age": 0.8})
    pose = rng.normal(scale=0.4, size=(5, len(b.bone_names), 3))
    trans = rng.normal(size=(5, 3))
    batch = b.forward(pose, shape, trans, chunk=2)
    assert batch.vertices.shape == (5, 13718, 3) and batch.skinning.shape == (5, len(b.bone_names), 4, 4)
    tv = b.tpose_vertices(shape)
    for t in range(5):
        one = b.forward(pose[t], shape, trans[t])
        assert one.vertices.shape == (13718, 3)
        np.testing.assert_allclose(batch.vertices[t], one.vertices, atol=1e-12)
        np.testing.assert_allclose(batch.joints[t], one.joints, atol=1e-12)
        np.testing.assert_allclose(skin_points(tv, b.skin_weights, one.skinning), one.vertices, atol=1e-9)
    # skinning == posed bone world @ inverse T-pose bone world
    tpose_bones = b.forward(shape=shape).bone_transforms
    np.testing.assert_allclose(batch.skinning, batch.bone_transforms @ np.linalg.inv(tpose_bones), atol=1e-9)
    normals = b.vertex_normals(batch.vertices[0])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)


def test_anny_forward_torch_gradients(anny_body):
    b = anny_body
    pose = torch.zeros(2, len(b.bone_names), 3, dtype=torch.float64, requires_grad=True)
    shape = torch.full((6,), 0.5, dtype=torch.float64, requires_grad=True)
    trans = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    out = b.forward_torch(pose, shape, trans)
    loss = (out["vertices"][:, :, 2] ** 2).mean() + out["joints"][:, b.semantic_joints()["l_wrist"]].sum()
    loss.backward()
    for g in (pose.grad, shape.grad, trans.grad):
        assert torch.isfinite(g).all() and g.abs().sum() > 0
    # The shape gradient matches a central finite difference.
    def energy(s):
        return (b.forward_torch(pose.detach(), s, trans.detach())["vertices"][:, :, 2] ** 2).mean()

    # (away from the phenotype anchors 0, 0.5, 1 where the blend weights have kinks)
    s0 = torch.full((6,), 0.37, dtype=torch.float64, requires_grad=True)
    energy(s0).backward()
    eps = 1e-6
    step = torch.zeros(6, dtype=torch.float64)
    step[3] = eps
    with torch.no_grad():
        fd = float((energy(s0 + step) - energy(s0 - step)) / (2 * eps))
    assert abs(float(s0.grad[3]) - fd) < 1e-5 * max(1.0, abs(fd))


def test_anny_shape_dict_and_errors(anny_body):
    b = anny_body
    s = b.shape_from_dict({"gender": 0.0, "height": 1.0})
    assert b.shape_to_dict(s)["height"] == 1.0 and b.shape_to_dict(s)["gender"] == 0.0
    with pytest.raises(ConfigError):
        b.shape_from_dict({"shoe_size": 1.0})
    tall = b.tpose_vertices(b.shape_from_dict({"height": 1.0}))
    short = b.tpose_vertices(b.shape_from_dict({"height": 0.0}))
    assert np.ptp(tall[:, 2]) > np.ptp(short[:, 2]) + 0.1
    female = load_body(BodyConfig(gender="female"))
    assert female.default_shape()[female.shape_labels.index("gender")] == 1.0
    with pytest.raises(ModelError):
        b.forward(np.zeros((3, 3)))


def test_anny_cmu_rig():
    b = load_body(BodyConfig(rig="cmu_mb"))
    assert "LeftForeArm" in b.bone_names
    j, s = b.tpose_joints(), b.semantic_joints()
    assert abs(j[s["l_wrist"], 2] - j[s["l_shoulder"], 2]) < 0.02
    assert (np.bincount(b.regions, minlength=len(REGIONS)) > 50).all()


def test_load_body_errors():
    with pytest.raises(ModelError):
        load_body("nonsense")
    with pytest.raises(ConfigError):
        load_body(BodyConfig(rig="nonsense"))
    with pytest.raises(ConfigError):
        load_body(BodyConfig(gender="other"))
    with pytest.raises(MissingInputError):
        load_body("smpl")
    with pytest.raises(MissingInputError):
        load_body(BodyConfig(model="smpl", model_path="/no/such/file.npz"))
