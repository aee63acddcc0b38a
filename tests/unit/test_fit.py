"""Body alignment (deepcloth.body.fit): recovery of a known Anny pose and shape, robustness to the
scan's frame, units, facing and missing surface, and refusal of scans that are not a person."""

from __future__ import annotations

import numpy as np
import pytest

from deepcloth.body import load_body
from deepcloth.body.fit import FitConfig, check_person, fit_body, vertex_error_mm
from deepcloth.errors import InputError


@pytest.fixture(scope="module")
def body():
    return load_body("anny")


def _known(body, yaw: float):
    sj = body.semantic_joints()
    pose = np.zeros((len(body.bone_names), 3))
    pose[0] = [0.0, 0.0, yaw]
    pose[sj["l_shoulder"]] = [0.1, 1.05, 0.0]
    pose[sj["r_shoulder"]] = [0.0, -0.95, 0.1]
    pose[sj["l_elbow"]] = [0.0, 0.0, 0.4]
    pose[sj["r_knee"]] = [0.15, 0.0, 0.0]
    shape = np.array([0.3, 0.5, 0.6, 0.4, 0.65, 0.5])
    out = body.forward(pose=pose, shape=shape)
    v = out.vertices.copy()
    shift = np.array([-0.5 * (v[:, 0].min() + v[:, 0].max()), -0.5 * (v[:, 1].min() + v[:, 1].max()), -v[:, 2].min()])
    return v + shift, out.joints + shift


def _joint_error(body, fit, joints):
    idx = np.array(list(body.semantic_joints().values()))
    return float(np.linalg.norm(fit.joints[idx] - joints[idx], axis=1).mean() * 1000)


def test_recovers_known_pose_and_shape_facing_backwards(body):
    v, joints = _known(body, yaw=2.6)  # faces away from the default direction
    fit = fit_body(body, v, body.faces)
    assert vertex_error_mm(fit.vertices, v) < 20.0
    assert _joint_error(body, fit, joints) < 25.0
    assert fit.metrics["residual_mean_mm"] < 8.0
    assert abs(fit.metrics["scale"] - 1.0) < 0.03
    assert fit.metrics["arms"] in ("down", "A")


def test_survives_y_up_millimetres_through_cleanup(body):
    from deepcloth.scan import io, repair

    v, _ = _known(body, yaw=-0.8)
    to_user = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # Z up -> Y up
    user = (v @ to_user.T) * 1000.0  # millimetres
    scan = io.Scan(vertices=user, faces=body.faces.copy(), kind="mesh", source=io.Path("synthetic.ply"), format="ply")
    cleaned = repair.clean(scan, target_faces=0)
    assert cleaned.frame.units == "mm" and cleaned.frame.up == "+y"
    truth = cleaned.frame.apply(user)
    fit = fit_body(body, cleaned.vertices, cleaned.faces)
    assert vertex_error_mm(fit.vertices, truth) < 25.0


def test_survives_twenty_percent_missing(body):
    v, joints = _known(body, yaw=1.2)
    f = body.faces
    rng = np.random.default_rng(1)
    centres = v[f].mean(1)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    keep = np.ones(len(f), bool)
    # cut holes around random seeds until 20 % of the area is gone
    while area[~keep].sum() < 0.2 * area.sum():
        seed = centres[rng.integers(len(f))]
        keep &= np.linalg.norm(centres - seed, axis=1) > 0.08
    sub = f[keep]
    used = np.unique(sub)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    fit = fit_body(body, v[used], remap[sub])
    assert vertex_error_mm(fit.vertices, v) < 30.0
    assert _joint_error(body, fit, joints) < 35.0


def _cube():
    import trimesh

    m = trimesh.creation.box(extents=(1.7, 1.7, 1.7))
    m.vertices[:, 2] -= m.vertices[:, 2].min()
    return trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 0.2)


def _plane(vertical: bool):
    n = 30
    a, b = np.meshgrid(np.linspace(-0.85, 0.85, n), np.linspace(0, 1.7, n))
    pts = (
        np.stack([a.ravel(), np.zeros(n * n), b.ravel()], 1)
        if vertical
        else np.stack([a.ravel(), b.ravel() - 0.85, np.zeros(n * n)], 1)
    )
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            k = i * n + j
            faces += [(k, k + 1, k + n), (k + 1, k + n + 1, k + n)]
    return pts, np.array(faces)


@pytest.mark.parametrize("shape", ["cube", "vertical plane", "floor plane"])
def test_refuses_what_is_not_a_person(body, shape):
    v, f = _cube() if shape == "cube" else _plane(shape == "vertical plane")
    with pytest.raises(InputError):
        check_person(v)
    with pytest.raises(InputError, match="person|flat|block|tall"):
        fit_body(body, v, f, FitConfig(steps=(5, 5, 5)))


def test_refuses_a_person_sized_box_by_its_residual(body):
    """A 0.5 x 0.3 x 1.7 m box passes the size checks; the body cannot explain it."""
    import trimesh

    m = trimesh.creation.box(extents=(0.5, 0.3, 1.7))
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 0.1)
    v[:, 2] -= v[:, 2].min()
    check_person(v)
    with pytest.raises(InputError, match="does not look like a person"):
        fit_body(body, v, f, FitConfig(max_residual_mm=15.0))


def test_falls_back_to_the_models_own_forward(body, monkeypatch):
    """A body model the fast subset skinning cannot reproduce (e.g. SMPL's pose correctives) is
    fitted through its own differentiable forward pass."""
    import torch

    from deepcloth.body import fit as F

    idx = np.arange(0, len(body.skin_weights), 7)
    full = F._FullSkinner(body, idx, body.default_shape())
    pose = np.random.default_rng(0).normal(0, 0.1, (len(body.bone_names), 3))
    with torch.no_grad():
        pts, joints = full(
            torch.tensor(pose, dtype=torch.float32),
            torch.tensor(body.default_shape(), dtype=torch.float32),
            torch.zeros(3),
        )
    ref = body.forward(pose=pose, shape=body.default_shape())
    assert np.abs(pts.numpy() - ref.vertices[idx]).max() < 1e-4
    assert np.abs(joints.numpy() - ref.joints).max() < 1e-4

    fast_call = F._Skinner.__call__
    monkeypatch.setattr(
        F._Skinner, "__call__", lambda self, *a: (fast_call(self, *a)[0] + 0.01, fast_call(self, *a)[1])
    )
    v, _ = _known(body, yaw=0.3)
    fit = fit_body(body, v, body.faces, FitConfig(steps=(3, 3, 3), init_steps=3, max_residual_mm=1e3))
    assert fit.metrics["skinning"] == "full"
    assert np.isfinite(fit.vertices).all()


def test_fit_result_reads_back_what_it_writes(body, tmp_path):
    import json

    from deepcloth.body.fit import FitResult

    pose = np.random.default_rng(2).normal(0, 0.2, (len(body.bone_names), 3))
    shape = np.array([0.3, 0.5, 0.6, 0.4, 0.65, 0.5])
    out = body.forward(pose=pose, shape=shape)
    tr = np.array([0.1, -0.2, 0.9])
    fit = FitResult(pose, shape, tr, 1.0, out.vertices + tr, out.joints + tr, {"residual_mean_mm": 3.5})
    path = tmp_path / "fit.json"
    path.write_text(json.dumps(fit.to_json(body)))
    for source in (path, str(path), json.loads(path.read_text())):
        back = FitResult.from_json(source, body)
        assert np.array_equal(back.pose, pose) and np.array_equal(back.shape, shape)
        assert np.array_equal(back.translation, tr) and back.scale == 1.0
        assert np.abs(back.vertices - fit.vertices).max() < 1e-9
        assert np.abs(back.joints - fit.joints).max() < 1e-9
        assert back.metrics == {"residual_mean_mm": 3.5}


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "not json",
        "a list",
        "no pose",
        "short shape",
        "text pose",
        "other skeleton",
        "other model",
        "bad scale",
    ],
)
def test_fit_result_refuses_a_bad_fit_json(body, tmp_path, case):
    import json

    from deepcloth.body.fit import FitResult

    doc = {
        "body": body.name,
        "pose": np.zeros((len(body.bone_names), 3)).tolist(),
        "shape": list(map(float, body.default_shape())),
        "translation": [0.0, 0.0, 0.0],
        "scale": 1.0,
        "bone_names": list(body.bone_names),
    }
    path = tmp_path / "fit.json"
    text = {"not json": "{ pose: [", "a list": "[1, 2]"}.get(case)
    if case == "no pose":
        del doc["pose"]
    elif case == "short shape":
        doc["shape"] = doc["shape"][:-1]
    elif case == "text pose":
        doc["pose"] = "zero"
    elif case == "other skeleton":
        doc["bone_names"] = doc["bone_names"][:-1]
    elif case == "other model":
        doc["body"] = "smpl"
    elif case == "bad scale":
        doc["scale"] = -1
    if case != "missing":
        path.write_text(text if text is not None else json.dumps(doc))
    with pytest.raises(InputError, match="body fit"):
        FitResult.from_json(path, body)


# ------------------------------------------------------------------ every limb explained (R: no silent lost arm)
def test_unexplained_counts_far_scan_around_the_arms_and_chest_only():
    """Scan points far from the body count when their nearest body point is an arm or the trunk
    above the pelvis, on the side they lie; far cloth around the legs (a skirt) and near points do not."""
    from scipy.spatial.transform import Rotation

    from deepcloth.body.base import REGIONS
    from deepcloth.body.fit import unexplained

    reg = {name: REGIONS.index(name) for name in REGIONS}
    body_pts = np.array([[0.3, 0, 1.3], [0.0, 0, 1.2], [0.0, 0, 0.8], [0.1, 0, 0.5], [-0.3, 0, 1.3]])
    regions = np.array([reg["upper_arm"], reg["torso"], reg["torso"], reg["thigh"], reg["forearm"]])
    pelvis = np.array([0.0, 0.0, 0.95])
    cfg = FitConfig()
    near = body_pts + [0, 0.02, 0]
    lost_arm = np.array([[0.3, 0.15, 1.3]] * 3)  # 15 cm off the +X upper arm
    skirt = np.array([[0.1, 0.12, 0.5], [0.0, 0.12, 0.8]])  # far from a thigh and the trunk below the pelvis
    chest = np.array([[-0.01, 0.2, 1.2]])  # 20 cm in front of the chest, just on the -X side
    points = np.vstack([near, lost_arm, skirt, chest])
    u = unexplained(points, body_pts, None, regions, pelvis, Rotation.identity(), cfg)
    n = len(points)
    assert u["share"] == pytest.approx(4 / n)
    assert u["l"] == pytest.approx(3 / n) and u["r"] == pytest.approx(1 / n)
    turned = unexplained(points, body_pts, None, regions, pelvis, Rotation.from_rotvec([0, 0, np.pi]), cfg)
    assert turned["l"] == pytest.approx(1 / n) and turned["r"] == pytest.approx(3 / n)
    assert unexplained(near, body_pts, None, regions, pelvis, Rotation.identity(), cfg)["share"] == 0.0


def test_unexplained_distance_scales_down_with_a_short_scan():
    """A child's arm lost along a dress lies 3-4 cm from its hips, not 6: below 1.7 m the distance
    shrinks with the scan's height; above it, and without a height, it stays."""
    from scipy.spatial.transform import Rotation

    from deepcloth.body.base import REGIONS
    from deepcloth.body.fit import unexplained, unexplained_mm

    cfg = FitConfig()
    assert unexplained_mm(cfg) == unexplained_mm(cfg, 1.9) == 60.0
    assert unexplained_mm(cfg, 0.85) == pytest.approx(30.0)
    body_pts = np.array([[0.15, 0, 0.65], [0.0, 0, 0.6]])
    regions = np.array([REGIONS.index("forearm"), REGIONS.index("torso")])
    points = np.array([[0.15, 0.04, 0.65], [0.0, 0.01, 0.6]])  # 4 cm off the forearm, 1 cm off the chest
    args = (points, body_pts, None, regions, np.array([0.0, 0.0, 0.45]), Rotation.identity(), cfg)
    assert unexplained(*args)["share"] == 0.0
    assert unexplained(*args, 1.75)["share"] == 0.0
    assert unexplained(*args, 0.85)["share"] == pytest.approx(0.5)


def test_refuses_a_fit_that_leaves_the_scan_beside_the_chest_unexplained(body):
    """A body with a ball held 14-32 cm in front of (or behind) its chest: no arm pose explains the
    ball, so the fit is refused with one sentence rather than passed on."""
    import trimesh

    v, _ = _known(body, yaw=0.0)
    chest_z = float(v[:, 2].max()) * 0.72
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.09)
    bv = np.asarray(ball.vertices) + [0.0, 0.35, chest_z]
    verts = np.vstack([v, bv])
    faces = np.vstack([body.faces, np.asarray(ball.faces) + len(v)])
    with pytest.raises(InputError, match=r"more than 60 mm from the body around .*refused rather than passed on"):
        fit_body(body, verts, faces)
    # the same scan is accepted (with the ball unexplained) when the check is switched off
    fit = fit_body(body, verts, faces, FitConfig(max_unexplained=1.0))
    assert fit.metrics["unexplained_share"] > 0.01


def _apose_scan(body):
    """A virtual scan of Anny in an A-pose (arms 38 degrees below horizontal) in a MakeHuman suit
    on which the fit used to choose the arms-down start and leave the left arm inside the trunk
    (body vertex error 63 mm, accepted without a word)."""
    from deepcloth.synth import virtual_scan as vs

    scan = vs.apose_scan(body, "mh_male_casualsuit02", seed=3)
    truth = scan.truth
    return scan.vertices, scan.faces, np.asarray(truth["body_vertices"])


def _arm_errors_mm(body, fit, truth) -> list[float]:
    from deepcloth.body.base import REGIONS

    rest_x = body.tpose_vertices(body.default_shape())[:, 0]
    arms = np.isin(body.regions, [REGIONS.index(r) for r in ("upper_arm", "forearm", "hand")])
    return [
        float(np.linalg.norm(fit.vertices[m] - truth[m], axis=1).mean() * 1000)
        for m in (arms & (rest_x > 0), arms & (rest_x < 0))
    ]


def test_an_arm_the_fit_would_lose_is_fitted_outside_the_trunk_or_refused(body):
    v, f, truth = _apose_scan(body)
    lost = fit_body(body, v, f, FitConfig(max_unexplained=1.0))  # the check off: the old behaviour
    lost_arm = max(_arm_errors_mm(body, lost, truth)) > 60.0  # so far on every run
    if lost_arm:  # the measure sees it
        assert lost.metrics["unexplained_share"] > 0.03
    try:
        fit = fit_body(body, v, f)
    except InputError as e:
        assert "refused rather than passed on" in str(e)
        return
    assert fit.metrics["restarted"] == int(lost_arm)
    # a restarted fit must explain the scan clearly: at most a quarter of the threshold is left
    limit = FitConfig().max_unexplained / (4 if fit.metrics["restarted"] else 1)
    assert fit.metrics["unexplained_share"] <= limit
    assert max(_arm_errors_mm(body, fit, truth)) < 35.0
    assert vertex_error_mm(fit.vertices, truth) < 25.0


def test_head_turn_limits_cover_the_neck_and_the_trunk(body):
    """The head-turn limits: from the neck joint to the head (80 degrees) and from above the pelvis
    to the head (115 degrees); a fit of a known pose stays inside them."""
    from deepcloth.body.fit import TURN_LIMITS, _turn_chains

    sj = body.semantic_joints()
    names = body.bone_names
    chains = _turn_chains(np.asarray(body.bone_parents), sj)
    assert [limit for _, limit in chains] == [limit for _, limit in TURN_LIMITS]
    neck = {names[i] for i in chains[0][0].tolist()}
    trunk = {names[i] for i in chains[1][0].tolist()}
    assert names[sj["head"]] in neck and names[sj["neck"]] in neck and names[sj["spine"]] not in neck
    assert neck < trunk and names[sj["spine"]] in trunk and names[sj["pelvis"]] not in trunk
    v, _ = _known(body, yaw=0.4)
    fit = fit_body(body, v, body.faces)
    for chain, limit in chains:
        assert np.linalg.norm(fit.pose[chain.numpy()].sum(0)) <= limit + 0.05
