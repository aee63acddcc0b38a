"""Body-model layer: the Anny adapter against Anny itself, T-pose, UV atlas, regions, skinning, batching,
and the SMPL adapter on a tiny synthetic model file written here."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepcloth.body import REGIONS, ArticulatedBodyModel, BodyConfig, BodyModel, load_body, skin_points
from deepcloth.errors import ConfigError, InputError, MissingInputError, ModelError


@pytest.fixture(scope="module", params=["cmu_mb", "default"])
def anny_body(request):
    """The Anny adapter with the one rig (the default, docs/body.md) and with Anny's own rig."""
    return load_body(BodyConfig(rig=request.param))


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
    assert isinstance(b, BodyModel) and isinstance(b, ArticulatedBodyModel)
    v = b.tpose_vertices()
    assert v.shape == (13718, 3) and v.dtype == np.float64
    assert b.faces.shape[1] == 3 and b.faces.dtype == np.int64 and b.faces.max() < len(v)
    assert b.skin_weights.shape == (len(v), len(b.bone_names))
    np.testing.assert_allclose(b.skin_weights.sum(1), 1.0, atol=1e-9)
    assert b.bone_parents[0] == -1 and np.all(b.bone_parents[1:] < np.arange(1, len(b.bone_parents)))
    assert b.base_mesh_vertex_indices.shape == (len(v),)
    wrist = {"cmu_mb": "LeftHand", "default": "wrist.L"}[b.rig]
    assert b.bone_names[b.bone_index(wrist)] == wrist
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
    normals = b.vertex_normals(batch.vertices)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(normals[2], b.vertex_normals(batch.vertices[2]), atol=1e-12)
    # Outward normals: the T-pose mesh normals point away from the body's vertical axis on the torso.
    n0 = b.vertex_normals(tv)
    torso = (b.regions == REGIONS.index("torso")) & (np.abs(tv[:, 2] - 0.25) < 0.1)
    assert (np.einsum("ij,ij->i", n0[torso, :2], tv[torso, :2] - tv[torso, :2].mean(0)) > 0).mean() > 0.9


def test_anny_pose_convention(anny_body):
    """Axis-angles in T-pose world axes carried by the parent, each bone about its own head."""
    b = anny_body
    s = b.semantic_joints()
    j0 = b.tpose_joints()
    pose = np.zeros((len(b.bone_names), 3))
    pose[s["l_knee"]] = [np.pi / 2, 0.0, 0.0]  # +90 degrees about +X: the left heel goes back (+Y)
    j = b.forward(pose).joints
    shin = j0[s["l_ankle"]] - j0[s["l_knee"]]
    np.testing.assert_allclose(j[s["l_knee"]], j0[s["l_knee"]], atol=1e-12)
    np.testing.assert_allclose(j[s["l_ankle"]] - j[s["l_knee"]], [shin[0], -shin[2], shin[1]], atol=1e-9)
    np.testing.assert_allclose(j[s["r_ankle"]], j0[s["r_ankle"]], atol=1e-12)
    # A rotated parent carries the child's axes: shoulder +90 degrees about Y turns the left arm down
    # (-Z); another +90 degrees about Y at the elbow composes to 180 degrees, the forearm along -X.
    pose = np.zeros((len(b.bone_names), 3))
    pose[s["l_shoulder"]] = [0.0, np.pi / 2, 0.0]
    pose[s["l_elbow"]] = [0.0, np.pi / 2, 0.0]
    j = b.forward(pose, translation=[0.0, 0.0, 1.0]).joints
    upper = np.linalg.norm(j0[s["l_elbow"]] - j0[s["l_shoulder"]])
    np.testing.assert_allclose(j[s["l_elbow"]] - j[s["l_shoulder"]], [0.0, 0.0, -upper], atol=1e-9)
    fore = np.linalg.norm(j0[s["l_wrist"]] - j0[s["l_elbow"]])
    np.testing.assert_allclose(j[s["l_wrist"]] - j[s["l_elbow"]], [-fore, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(j[s["pelvis"]], [0.0, 0.0, 1.0], atol=1e-12)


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


def test_one_rig_is_the_default():
    """Align fits, motions drive and the training data use one skeleton (docs/body.md, "One rig")."""
    from deepcloth.body import RIG

    assert RIG == "default" and BodyConfig().rig == RIG
    body = load_body("anny")
    assert body is load_body(BodyConfig(rig="default"))
    assert {"LeftArm", "Hips", "RightToeBase"} <= set(body.cmu_bones)  # motions (CMU names) play on it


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


# --- SMPL adapter on a tiny synthetic model file in SMPL's array layout -------------------------------

_SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
# Stick-figure joints in SMPL's frame (Y up, facing +Z, left at +X), T-pose.
_SMPL_JOINTS = np.array(
    [
        [0, 0, 0],
        [0.1, -0.08, 0],
        [-0.1, -0.08, 0],
        [0, 0.1, 0],
        [0.11, -0.45, 0],
        [-0.11, -0.45, 0],
        [0, 0.22, 0],
        [0.12, -0.85, 0],
        [-0.12, -0.85, 0],
        [0, 0.3, 0],
        [0.12, -0.9, 0.1],
        [-0.12, -0.9, 0.1],
        [0, 0.5, 0],
        [0.08, 0.42, 0],
        [-0.08, 0.42, 0],
        [0, 0.6, 0],
        [0.18, 0.45, 0],
        [-0.18, 0.45, 0],
        [0.45, 0.45, 0],
        [-0.45, 0.45, 0],
        [0.7, 0.45, 0],
        [-0.7, 0.45, 0],
        [0.8, 0.45, 0],
        [-0.8, 0.45, 0],
    ]
)


def _tiny_smpl(rng) -> dict[str, np.ndarray]:
    n_j = 24
    offsets = np.array([[0.02, 0.01, 0.02], [-0.02, -0.01, -0.02]])
    v = (_SMPL_JOINTS[:, None] + offsets[None]).reshape(-1, 3)  # 48 vertices, two per joint
    n_v = len(v)
    owner = np.repeat(np.arange(n_j), 2)
    w = np.zeros((n_v, n_j))
    w[np.arange(n_v), owner] = 0.7
    parent = np.array(_SMPL_PARENTS)[owner]
    w[np.arange(n_v), np.where(parent < 0, owner, parent)] += 0.3
    jr = np.zeros((n_j, n_v))
    jr[owner, np.arange(n_v)] = 0.5
    faces = np.array([[i, (i + 1) % n_v, (i + 2) % n_v] for i in range(0, n_v, 2)], dtype=np.int64)
    return dict(
        v_template=v,
        f=faces.astype(np.uint32),
        shapedirs=rng.normal(scale=0.01, size=(n_v, 3, 10)),
        posedirs=rng.normal(scale=0.005, size=(n_v, 3, 9 * (n_j - 1))),
        J_regressor=jr,
        weights=w,
        kintree_table=np.stack([np.array([2**32 - 1] + _SMPL_PARENTS[1:], dtype=np.int64), np.arange(n_j)]),
    )


@pytest.fixture()
def smpl_file(tmp_path):
    arrays = _tiny_smpl(np.random.default_rng(5))
    path = tmp_path / "SMPL_TINY.npz"
    np.savez(path, **arrays)
    return path, arrays


def test_smpl_adapter_matches_smplx_lbs(smpl_file):
    from smplx.lbs import lbs

    from deepcloth.body.smpl import SMPL_TO_DEEPCLOTH as C
    from deepcloth.body.smpl import SMPLBody

    path, a = smpl_file
    body = load_body(BodyConfig(model="smpl", model_path=str(path)))
    assert len(body.bone_names) == 24 and body.bone_parents[0] == -1
    rng = np.random.default_rng(6)
    betas = rng.normal(size=10)
    pose = rng.normal(scale=0.4, size=(3, 24, 3))
    trans = rng.normal(size=(3, 3))
    out = body.forward(pose, betas, trans)
    assert out.vertices.shape == (3, 48, 3)
    # The same pose in SMPL's own frame through smplx's lbs.
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))  # noqa: E731
    pose_smpl = pose @ C  # rotvec_smpl = C^T rotvec
    v_shaped = a["v_template"] + a["shapedirs"] @ betas
    j0 = (a["J_regressor"] @ v_shaped)[0]
    transl_smpl = trans @ C - j0
    ref, ref_j = lbs(
        t(np.tile(betas, (3, 1))),
        t(pose_smpl.reshape(3, -1)),
        t(a["v_template"]),
        t(a["shapedirs"]),
        t(a["posedirs"].reshape(-1, 207).T),
        t(a["J_regressor"]),
        torch.tensor(_SMPL_PARENTS),
        t(a["weights"]),
    )
    ref = ref.numpy() + transl_smpl[:, None]
    np.testing.assert_allclose(out.vertices, ref @ C.T, atol=1e-9)
    np.testing.assert_allclose(out.joints, (ref_j.numpy() + transl_smpl[:, None]) @ C.T, atol=1e-9)
    np.testing.assert_allclose(out.joints[:, 0], trans, atol=1e-12)  # translation = pelvis position
    # Zero pose = T-pose, pelvis at the origin, Z up: the head joint above the pelvis.
    tv = body.tpose_vertices(betas)
    np.testing.assert_allclose(body.forward(shape=betas).vertices, tv, atol=1e-12)
    np.testing.assert_allclose(tv, (v_shaped - j0) @ C.T, atol=1e-12)
    tj = body.tpose_joints(betas)
    assert tj[body.semantic_joints()["head"], 2] > 0.5 and abs(tj[body.semantic_joints()["head"], 1]) < 0.05
    # Without pose correctives, BodyOutput.skinning reproduces the posed vertices exactly.
    lbs_only = SMPLBody(path, pose_correctives=False)
    o = lbs_only.forward(pose[0], betas, trans[0])
    np.testing.assert_allclose(skin_points(tv, lbs_only.skin_weights, o.skinning), o.vertices, atol=1e-9)
    batch = lbs_only.forward(pose, betas, trans)
    np.testing.assert_allclose(batch.vertices[0], o.vertices, atol=1e-12)
    counts = np.bincount(body.regions, minlength=len(REGIONS))
    assert (counts > 0).all()
    with pytest.raises(ModelError):
        body.face_uvs  # noqa: B018  (no UV file given)


def test_smpl_uv_files(smpl_file, tmp_path):
    from deepcloth.body.smpl import SMPLBody

    path, a = smpl_file
    n_f = len(a["f"])
    vt = np.random.default_rng(7).uniform(size=(3 * n_f, 2))
    ft = np.arange(3 * n_f).reshape(n_f, 3)
    np.savez(tmp_path / "uv.npz", vt=vt, ft=ft)
    body = SMPLBody(path, uv_path=tmp_path / "uv.npz")
    assert isinstance(body, BodyModel) and isinstance(body, ArticulatedBodyModel)
    np.testing.assert_allclose(body.face_uvs, vt[ft])
    obj = (
        ["v 0 0 0"]
        + [f"vt {u} {w}" for u, w in vt]
        + ["f " + " ".join(f"{fv + 1}/{ftv + 1}" for fv, ftv in zip(fa, fb)) for fa, fb in zip(a["f"], ft)]
    )
    (tmp_path / "uv.obj").write_text("\n".join(obj))
    np.testing.assert_allclose(SMPLBody(path, uv_path=tmp_path / "uv.obj").face_uvs, vt[ft])
    np.savez(tmp_path / "bad_uv.npz", vt=vt, ft=ft[:-1])
    with pytest.raises(InputError):
        SMPLBody(path, uv_path=tmp_path / "bad_uv.npz")


def test_smpl_npz_needing_pickle_is_refused(smpl_file, tmp_path):
    _, a = smpl_file
    bad = dict(a)
    bad["J_regressor"] = np.array([a["J_regressor"]], dtype=object)  # what a careless conversion writes
    np.savez(tmp_path / "pickled.npz", **bad)
    with pytest.raises(InputError, match="deepcloth body convert"):
        load_body(BodyConfig(model="smpl", model_path=str(tmp_path / "pickled.npz")))
    (tmp_path / "model.pkl").write_bytes(b"\x80\x02}q\x00.")
    with pytest.raises(InputError, match="deepcloth body convert"):
        load_body(BodyConfig(model="smpl", model_path=str(tmp_path / "model.pkl")))
    np.savez(tmp_path / "partial.npz", v_template=a["v_template"])
    with pytest.raises(InputError):
        load_body(BodyConfig(model="smpl", model_path=str(tmp_path / "partial.npz")))


def test_convert_pkl_to_npz(smpl_file, tmp_path, monkeypatch):
    import pickle
    import sys
    import types

    import scipy.sparse

    from deepcloth.body.smpl import convert_pkl_to_npz

    _, a = smpl_file
    # A pickle like the SMPL website's: chumpy arrays and a scipy.sparse J_regressor.
    chumpy = types.ModuleType("chumpy")
    chumpy_ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    chumpy_ch.Ch = Ch
    monkeypatch.setitem(sys.modules, "chumpy", chumpy)
    monkeypatch.setitem(sys.modules, "chumpy.ch", chumpy_ch)
    data = dict(a)
    data["v_template"] = Ch(a["v_template"])
    data["shapedirs"] = Ch(a["shapedirs"])
    data["J_regressor"] = scipy.sparse.csc_matrix(a["J_regressor"])
    data["bs_style"] = "lbs"
    src = tmp_path / "basicModel_tiny.pkl"
    src.write_bytes(pickle.dumps(data, protocol=2))
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    monkeypatch.delitem(sys.modules, "chumpy")
    dst = convert_pkl_to_npz(src, tmp_path / "converted.npz")
    with np.load(dst, allow_pickle=False) as npz:
        for k in ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table"):
            np.testing.assert_array_equal(npz[k], a[k])
    body = load_body(BodyConfig(model="smpl", model_path=str(dst)))
    assert body.forward().vertices.shape == (48, 3)

    # A pickle that asks for anything else (here os.system) is refused before anything runs.
    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("echo pwned > " + str(tmp_path / "pwned"),))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"v_template": Evil()}, protocol=2))
    with pytest.raises(InputError):
        convert_pkl_to_npz(tmp_path / "evil.pkl", tmp_path / "evil.npz")
    assert not (tmp_path / "pwned").exists() and not (tmp_path / "evil.npz").exists()


def test_smplx_layout_55_joints(tmp_path):
    """SMPL-X files: 55 joints (jaw, eyes, 30 finger joints), 300 shape + 100 expression components."""
    parents = _SMPL_PARENTS[:22] + [15, 15, 15]
    for wrist in (20, 21):
        for _finger in range(5):
            parents += [wrist, len(parents), len(parents) + 1]
    joints = np.concatenate([_SMPL_JOINTS[:22], _SMPL_JOINTS[[15, 15, 15]] + [0, 0.02, 0.05]])
    fingers = [
        _SMPL_JOINTS[w] + [np.sign(_SMPL_JOINTS[w, 0]) * 0.03 * (k + 1), 0, 0.01 * f]
        for w in (20, 21)
        for f in range(5)
        for k in range(3)
    ]
    joints = np.concatenate([joints, np.array(fingers)])
    n_j = 55
    v = np.repeat(joints, 2, axis=0) + np.tile([[0.01, 0.0, 0.01], [-0.01, 0.0, -0.01]], (n_j, 1))
    owner = np.repeat(np.arange(n_j), 2)
    w = np.zeros((len(v), n_j))
    w[np.arange(len(v)), owner] = 1.0
    jr = np.zeros((n_j, len(v)))
    jr[owner, np.arange(len(v))] = 0.5
    rng = np.random.default_rng(8)
    np.savez(
        tmp_path / "SMPLX_TINY.npz",
        v_template=v,
        f=np.array([[0, 1, 2], [2, 3, 4]]),
        shapedirs=rng.normal(scale=0.01, size=(len(v), 3, 400)),
        posedirs=np.zeros((len(v), 3, 9 * 54)),
        J_regressor=jr,
        weights=w,
        kintree_table=np.stack([np.array([-1] + parents[1:]), np.arange(n_j)]),
    )
    body = load_body(BodyConfig(model="smplx", model_path=str(tmp_path / "SMPLX_TINY.npz"), num_betas=400))
    assert body.name == "smplx" and len(body.bone_names) == 55 and body.shape_size == 300
    assert body.bone_names[body.semantic_joints()["l_wrist"]] == "left_wrist"
    hand = REGIONS.index("hand")
    assert body.regions[body.bone_index("left_index1") * 2] == hand
    assert body.regions[body.bone_index("jaw") * 2] == REGIONS.index("head_neck")
    out = body.forward(np.random.default_rng(9).normal(scale=0.3, size=(2, 55, 3)), np.zeros(300))
    assert out.vertices.shape == (2, 110, 3) and np.isfinite(out.vertices).all()
