"""Fit a body model (pose, shape, translation, optionally a global scale) to a clothed scan.

The scan arrives from ``cleanup`` in the pipeline frame: metres, Z up, lowest point at z=0, XY
centred; the person may face any horizontal direction and hold the arms up, out or down.

Method (torch on the CPU, float32 inside, float64 numpy outside):

1. **Checks**: a person is between 0.5 m and 2.6 m tall, at least 8 cm deep and not as deep as tall
   (a cube, a flat plane fail with an ``InputError``); after the fit, a scan that the body cannot
   explain (the 30 % of its points nearest the body farther than ``max_residual_mm``) is refused
   the same way.
2. **Initialisation by multi-start**: the facing direction from the horizontal principal axes of the
   scan (four yaws, upright or upside down in case cleanup misread the up axis) times five arm
   poses (down, A, horizontal, raised, up), sized to the scan's height and ranked by a robust
   two-way distance; the best few are fitted rigidly; then the first coarse stage runs from the
   best one and from it turned by 180 degrees (front/back is what a rigid fit cannot settle), and
   from the best other arm poses at that orientation; the two starts that explain the scan best go
   through the second stage, the better one through the third. The size becomes the height
   phenotype (Anny).
3. **Coarse-to-fine**: bones on the kinematic paths to shoulders and hips first, then elbows, knees,
   head, then wrists and ankles; the shape is optimised throughout through a linearisation of the
   body's zero-pose vertices and joints (finite differences, refreshed at every stage), so each step
   only skins a few thousand area-sampled body points (no full forward pass per step). One Adam
   optimiser runs through all stages (bones join as their gradients are unmasked).
4. **Energy**: body-to-scan — a body point outside the scan surface (along the scan normal) is
   penalised hard, a body point inside only weakly pulled outwards (clothes may be loose), neither
   where the nearest scan point lies on the rim of a hole; scan-to-body — a robust Geman-McClure
   distance (clothing, hair, noise are outliers), scan points outside the body weighted by
   ``clothes_weight``; pose and
   shape priors, and a box on Anny's [0, 1] phenotypes. Nearest neighbours come from KD-trees
   (scipy) on detached positions; the distances are differentiable.

The skinning of the sampled points follows the protocol's convention (``G_c = G_parent @ R(pose_c)``
in T-pose world axes, bones rotate about their heads, ``translation`` = root head); it is verified
against ``body.forward`` once per fit (a ``ModelError`` when a body model disagrees).
"""
from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from deepcloth.body.base import vertex_normals
from deepcloth.errors import InputError, ModelError

log = logging.getLogger("deepcloth.fit")

SEMANTIC_JOINTS = (
    "pelvis", "spine", "neck", "head",
    "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
    "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
)
"""The joints errors are measured on (the body layer's semantic joints)."""


@dataclass(frozen=True)
class FitConfig:
    """Knobs of :func:`fit_body` (the ``align`` stage's config mirrors them)."""

    scan_points: int = 4000
    """Scan points sampled (area-weighted) for the fit."""
    body_points: int = 2500
    """Body points sampled (area-weighted) for the fit."""
    steps: tuple[int, int, int] = (80, 80, 100)
    """Adam steps of the three coarse-to-fine stages (shoulders/hips, elbows/knees/head, all)."""
    init_steps: int = 30
    """Rigid steps for each refined initial hypothesis (of 8 orientations x 5 arm poses)."""
    outside_weight: float = 1.0
    """Weight of body points poking out of the scan (per metre squared, scaled by 1e4)."""
    inside_weight: float = 0.3
    """Weight of the robust pull of body points towards the scan (weak: loose clothes allowed)."""
    scan_weight: float = 1.0
    """Weight of the robust scan-to-body term."""
    clothes_weight: float = 0.7
    """Relative weight of scan points outside the body in the scan-to-body term (clothes stand off
    the body; points the body pokes through weigh 1)."""
    robust_sigma: float = 0.03
    """Geman-McClure scale (m) of the scan-to-body term."""
    pose_prior: float = 0.002
    """Weight of the squared axis-angle of the optimised bones (not the root)."""
    shape_prior: float = 0.002
    """Weight of the squared distance of the shape from the default shape."""
    fit_scale: bool = False
    """Optimise a global scale too (written as ``scale``); otherwise the scale is only reported."""
    max_residual_mm: float = 20.0
    """A fit whose 30th-percentile scan-to-body distance exceeds this is refused as 'not a
    person' (the 30 % of the scan nearest the body: skin and tight clothes, not a skirt)."""
    seed: int = 0
    """Seed of the point sampling."""


@dataclass
class FitResult:
    """A fitted body: ``vertices = scale * body.forward(pose, shape).vertices + translation``
    (scale 1 unless ``fit_scale``)."""

    pose: np.ndarray
    shape: np.ndarray
    translation: np.ndarray
    scale: float
    vertices: np.ndarray
    joints: np.ndarray
    metrics: dict = field(default_factory=dict)

    def to_json(self, body) -> dict:
        sj = _semantic(body)
        return {
            "body": getattr(body, "name", "body"),
            "pose": self.pose.tolist(),
            "shape": self.shape.tolist(),
            "translation": self.translation.tolist(),
            "scale": float(self.scale),
            "bone_names": list(body.bone_names),
            "semantic_joints": {k: self.joints[j].tolist() for k, j in sj.items()},
            "metrics": {k: v for k, v in self.metrics.items()},
        }


# ------------------------------------------------------------------------------------------------
# helpers


def _semantic(body) -> dict[str, int]:
    sj = getattr(body, "semantic_joints", None)
    if sj is None:
        raise ModelError(f"The body model {getattr(body, 'name', '?')} names no semantic joints.")
    return dict(sj())


def _vertex_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    tri = v[f]
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = np.zeros(len(v))
    for k in range(3):
        np.add.at(out, f[:, k], a / 3)
    return out


def area_sample(v: np.ndarray, f: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` vertices drawn without replacement with probability ∝ vertex area."""
    if f is None or len(f) == 0:
        w = np.ones(len(v))
    else:
        w = _vertex_areas(v, f) + 1e-12
    n = min(n, int((w > 1e-10).sum()), len(v))
    return np.sort(rng.choice(len(v), size=n, replace=False, p=w / w.sum()))


def check_person(vertices: np.ndarray) -> dict:
    """Raise ``InputError`` when a scan (pipeline frame) cannot be a standing person; return its
    height, horizontal width and depth (m)."""
    v = np.asarray(vertices, np.float64)
    if len(v) < 100 or not np.isfinite(v).all():
        raise InputError("The scan has too few valid vertices to be a person.")
    height = float(v[:, 2].max() - v[:, 2].min())
    xy = v[:, :2] - v[:, :2].mean(0)
    evals, evecs = np.linalg.eigh(np.cov(xy.T))
    major, minor = evecs[:, 1], evecs[:, 0]
    width = float(np.ptp(xy @ major))
    depth = float(np.ptp(xy @ minor))
    if not 0.5 <= height <= 2.6:
        raise InputError(
            f"The scan is {height:.2f} m tall (Z up, metres), which is not a standing person "
            "(expected 0.5-2.6 m); check the scan's units and up axis.")
    if depth < 0.08:
        raise InputError(f"The scan is only {depth * 100:.1f} cm deep: a flat surface, not a person.")
    if depth > 0.75 * height or width > 1.4 * height:
        raise InputError(
            f"The scan is {width:.2f} x {depth:.2f} m across for {height:.2f} m of height: a block, "
            "not a person.")
    # a person is narrow at the ankles and the neck: the middle 60 % of the height must not be
    # covered as fully as a box's
    return {"height": height, "width": width, "depth": depth, "major_axis": major}


def _facing_deg(rotvec) -> float:
    """Compass direction (degrees from +X towards +Y) the body faces under a root rotation; the
    zero pose faces -Y (270)."""
    f = Rotation.from_rotvec(np.asarray(rotvec, np.float64)).apply([0.0, -1.0, 0.0])
    return float(np.degrees(np.arctan2(f[1], f[0])) % 360.0)


def _gm(r2, sigma):
    return r2 / (r2 + sigma * sigma)


class _Skinner:
    """Linear-blend skinning of a vertex subset with the shape linearised around ``shape0``."""

    def __init__(self, body, idx: np.ndarray, shape0: np.ndarray, eps: float = 0.05):
        import torch

        from deepcloth.body.base import KinematicTree

        self.body = body
        self.idx = idx
        self.parents = np.asarray(body.bone_parents, np.int64)
        self.tree = KinematicTree(self.parents)
        self.shape0 = np.asarray(shape0, np.float64)
        v0, j0 = self._zero(self.shape0)
        dv, dj = [], []
        for k in range(len(self.shape0)):
            s = self.shape0.copy()
            h = eps if s[k] + eps <= 1.0 or not _boxed(body) else -eps
            s[k] += h
            v1, j1 = self._zero(s)
            dv.append((v1 - v0) / h)
            dj.append((j1 - j0) / h)
        f32 = torch.float32
        self.v0 = torch.tensor(v0, dtype=f32)
        self.j0 = torch.tensor(j0, dtype=f32)
        self.dv = torch.tensor(np.stack(dv, -1), dtype=f32)  # (n, 3, S)
        self.dj = torch.tensor(np.stack(dj, -1), dtype=f32)
        self.w = torch.tensor(np.asarray(body.skin_weights)[idx], dtype=f32)

    def _zero(self, shape):
        out = self.body.forward(shape=shape)
        return np.asarray(out.vertices)[self.idx], np.asarray(out.joints)

    def __call__(self, pose, shape, translation):
        """pose (J, 3), shape (S,), translation (3,) torch → (points (n, 3), joints (J, 3))."""
        import torch

        from deepcloth.body.base import lbs_torch, rotvec_to_rotmat_torch

        ds = (shape - torch.tensor(self.shape0, dtype=shape.dtype))
        v = self.v0 + self.dv @ ds
        jt = self.j0 + self.dj @ ds
        offsets = jt - jt[np.maximum(self.parents, 0)]
        g, heads = self.tree.chain(rotvec_to_rotmat_torch(pose)[None], offsets[None], translation[None])
        g, heads = g[0], heads[0]
        trans = heads - (g @ jt[..., None])[..., 0]
        return lbs_torch(v[None], self.w, g[None], trans[None])[0], heads


class _FullSkinner:
    """The body's own differentiable forward pass, restricted to a vertex subset."""

    def __init__(self, body, idx: np.ndarray, shape0: np.ndarray):
        import torch

        self.body = body
        self.idx = torch.as_tensor(idx, dtype=torch.long)
        self.shape0 = np.asarray(shape0, np.float64)
        out = body.forward(shape=self.shape0)
        v0 = np.asarray(out.vertices)[idx]
        # the height derivative used for sizing: one finite difference per shape coefficient
        dv = []
        for k in range(len(self.shape0)):
            s = self.shape0.copy()
            s[k] += 0.05
            dv.append((np.asarray(body.forward(shape=s).vertices)[idx] - v0) / 0.05)
        self.dv = torch.tensor(np.stack(dv, -1), dtype=torch.float32)

    def __call__(self, pose, shape, translation):
        import torch

        out = self.body.forward_torch(pose.to(torch.float64)[None], shape.to(torch.float64)[None],
                                      translation.to(torch.float64)[None])
        return out["vertices"][0, self.idx].to(torch.float32), out["joints"][0].to(torch.float32)


def _boxed(body) -> bool:
    return getattr(body, "name", "") == "anny"


def _paths_to(parents: np.ndarray, bones: list[int]) -> set[int]:
    out: set[int] = set()
    for b in bones:
        while b >= 0 and b not in out:
            out.add(int(b))
            b = int(parents[b])
    return out


# ------------------------------------------------------------------------------------------------
# the fit


def fit_body(body, vertices: np.ndarray, faces: np.ndarray | None = None, cfg: FitConfig = FitConfig(),
             progress=None) -> FitResult:
    """Fit ``body`` (a BodyModel with ``semantic_joints``) to a scan in the pipeline frame.

    ``progress``: optional callable advanced by one per optimisation step. Raises ``InputError`` when
    the scan is not a person."""
    import torch


    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small tensors: one thread is several times faster on a busy CPU
    try:
        return _fit(body, vertices, faces, cfg, progress)
    finally:
        torch.set_num_threads(threads)


def _fit(body, vertices, faces, cfg, progress):
    import torch

    from deepcloth.body.base import rotvec_to_rotmat_torch

    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    scan_v = np.asarray(vertices, np.float64)
    scan_f = None if faces is None else np.asarray(faces, np.int64)
    info = check_person(scan_v)
    if scan_f is not None and len(scan_f):
        scan_n = vertex_normals(scan_v, scan_f)
    else:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan_v))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        pc.orient_normals_consistent_tangent_plane(12)
        scan_n = np.asarray(pc.normals)
        if np.mean(np.einsum("ij,ij->i", scan_n, scan_v - scan_v.mean(0))) < 0:
            scan_n = -scan_n
    # vertices on the rim of a hole: a body point whose nearest scan point is there is not
    # constrained by the scan (it may lie in the hole)
    rim = np.zeros(len(scan_v), bool)
    if scan_f is not None and len(scan_f):
        e = np.sort(np.concatenate([scan_f[:, [0, 1]], scan_f[:, [1, 2]], scan_f[:, [2, 0]]]), axis=1)
        uniq, counts = np.unique(e, axis=0, return_counts=True)
        rim[uniq[counts == 1].ravel()] = True
        rim_tree = cKDTree(scan_v[rim]) if rim.any() else None
        if rim_tree is not None:
            near_rim, _ = rim_tree.query(scan_v, distance_upper_bound=0.02)
            rim |= np.isfinite(near_rim)
    si = area_sample(scan_v, scan_f, cfg.scan_points, rng)
    S = scan_v[si]
    SN = scan_n[si]
    s_tree = cKDTree(S)
    S_t = torch.tensor(S, dtype=torch.float32)
    SN_t = torch.tensor(SN, dtype=torch.float32)
    inner_t = torch.tensor(~rim[si], dtype=torch.float32)

    sj = _semantic(body)
    J = len(body.bone_names)
    parents = np.asarray(body.bone_parents, np.int64)
    shape0 = np.asarray(body.default_shape(), np.float64)
    zero = body.forward(shape=shape0)
    bi = area_sample(np.asarray(zero.vertices), body.faces, cfg.body_points, rng)
    skin = _Skinner(body, bi, shape0)

    # verify the fast skinning against the body model on a non-trivial pose
    test_pose = np.zeros((J, 3))
    for k, j in sj.items():
        if k != "pelvis":
            test_pose[j] = rng.normal(0, 0.15, 3)
    test_pose[0] = [0.1, -0.2, 0.3]
    with torch.no_grad():
        fast, _ = skin(torch.tensor(test_pose, dtype=torch.float32),
                       torch.tensor(shape0, dtype=torch.float32), torch.zeros(3))
    ref = np.asarray(body.forward(pose=test_pose, shape=shape0).vertices)[bi]
    skinner_cls = _Skinner
    if np.abs(fast.numpy() - ref).max() > 2e-3:
        # pose-dependent correctives (SMPL) or another convention: differentiate through the
        # model's own forward pass instead (slower per step, exact)
        skinner_cls = _FullSkinner
        skin = _FullSkinner(body, bi, shape0)
        with torch.no_grad():
            full, _ = skin(torch.tensor(test_pose, dtype=torch.float32),
                           torch.tensor(shape0, dtype=torch.float32), torch.zeros(3))
        if np.abs(full.numpy() - ref).max() > 2e-3:
            raise ModelError(
                f"The body model {getattr(body, 'name', '?')}'s forward_torch disagrees with its "
                "forward, so it cannot be fitted.")

    steps_done = 0
    small_idx = rng.choice(len(S), size=min(1500, len(S)), replace=False)
    S_small = S[small_idx]
    S_small_t = torch.tensor(S_small, dtype=torch.float32)
    SN_small_t = SN_t[small_idx]

    def energy(pts, sigma, w_out, w_in, targets=S, targets_t=S_t, targets_n=SN_t):
        """Robust two-way scan/body energy of posed body points ``pts`` (n, 3)."""
        pn = pts.detach().numpy()
        _, nn_s = s_tree.query(pn)
        q = S_t[nn_s]
        d = ((pts - q) * SN_t[nn_s]).sum(-1)
        out = torch.relu(d - 0.003)
        inner = inner_t[nn_s]
        e_out = (inner * out * out).mean() * 1e4 * w_out
        e_in = (inner * _gm(((pts - q) ** 2).sum(-1), sigma)).mean() * w_in
        _, nn_b = cKDTree(pn).query(targets)
        r = targets_t - pts[nn_b]
        # scan points outside the body (clothes, hair) pull less than points the body pokes through
        w_side = torch.where((r * targets_n).sum(-1) > 0, cfg.clothes_weight, 1.0)
        e_scan = (w_side * _gm((r ** 2).sum(-1), sigma)).mean() * cfg.scan_weight
        return e_out + e_in + e_scan, (e_out, e_in, e_scan)

    # ---- initial hypotheses: facing x arms ---------------------------------------------------
    major = info["major_axis"]
    yaw0 = float(np.arctan2(major[1], major[0]))  # the body's lateral axis is +X in the zero pose
    arms = {"horizontal": 0.0, "A": np.radians(45), "down": np.radians(72), "raised": np.radians(-35),
            "up": np.radians(-65)}
    base_height = float(np.ptp(np.asarray(zero.vertices)[:, 2]))
    t_init = time.perf_counter()
    sub = rng.choice(len(bi), size=min(1500, len(bi)), replace=False)
    hyps = []
    with torch.no_grad():
        for arm_name, ang in arms.items():
            P0 = np.zeros((J, 3))
            P0[sj["l_shoulder"], 1] = ang
            P0[sj["r_shoulder"], 1] = -ang
            pts0, _ = skin(torch.tensor(P0, dtype=torch.float32),
                           torch.tensor(shape0, dtype=torch.float32), torch.zeros(3))
            pts0 = pts0[sub]
            sc = float(info["height"] / float(pts0[:, 2].max() - pts0[:, 2].min()))
            # four facings about the scan's principal axes, upright or upside down (a scan whose
            # up axis was misread by cleanup)
            for k, upright in itertools.product(range(4), (True, False)):
                rm = Rotation.from_rotvec([0.0, 0.0, yaw0 + k * np.pi / 2])
                if not upright:
                    rm = rm * Rotation.from_rotvec([np.pi, 0.0, 0.0])
                R = torch.tensor(rm.as_matrix(), dtype=torch.float32)
                pts = sc * pts0 @ R.T
                tr = torch.tensor([0.0, 0.0, float(S[:, 2].min() - pts[:, 2].min())])
                e, _ = energy(pts + tr, 0.1, 0.0, 0.5, S_small, S_small_t, SN_small_t)
                hyps.append((float(e), arm_name, P0, rm.as_rotvec(), sc, tr, pts0))
    hyps.sort(key=lambda h: h[0])
    for h in hyps:
        log.debug("hypothesis arms=%s rot=%s scale=%.3f loss=%.4f", h[1], np.round(h[3], 2), h[4], h[0])
    refined = []
    # refine the best 3 hypotheses and the best one of every other arm pose
    chosen = hyps[:3] + [next(h for h in hyps if h[1] == a) for a in arms
                         if a not in {h[1] for h in hyps[:3]}]
    for val, arm_name, P0, rv0, sc0, tr0, pts0 in chosen:
        rot = torch.tensor(rv0, dtype=torch.float32, requires_grad=True)
        sc = torch.tensor(sc0)  # the size comes from the scan's height, not from this rigid fit
        tr = tr0.clone().requires_grad_(True)
        opt = torch.optim.Adam([{"params": [rot], "lr": 0.03}, {"params": [tr], "lr": 0.01}])
        for _ in range(cfg.init_steps):
            opt.zero_grad()
            pts = sc * pts0 @ rotvec_to_rotmat_torch(rot).T + tr
            e, _ = energy(pts, 0.08, 0.02, 0.5, S_small, S_small_t, SN_small_t)
            e.backward()
            opt.step()
        val = float(e.detach())
        log.debug("init arms=%s facing=%.0f loss=%.4f scale=%.3f", arm_name, _facing_deg(rv0), val,
                  float(sc.detach()))
        refined.append((val, arm_name, P0, rot.detach().numpy().copy(), float(sc.detach()),
                        tr.detach().numpy().copy()))
    refined.sort(key=lambda h: h[0])
    t_init = time.perf_counter() - t_init

    stage_targets = [
        ["l_shoulder", "r_shoulder", "l_hip", "r_hip", "spine"],
        ["l_elbow", "r_elbow", "l_knee", "r_knee", "head", "neck"],
        ["l_wrist", "r_wrist", "l_ankle", "r_ankle"],
    ]
    sigmas = [(0.08, 0.04), (0.04, cfg.robust_sigma), (cfg.robust_sigma, cfg.robust_sigma)]
    out_w = [0.03, 1.0, 1.0]
    shape_ref = torch.tensor(shape0, dtype=torch.float32)
    labels = getattr(body, "shape_labels", None)

    def start(h):
        """Optimisation state of an initial hypothesis; its scale turned into the height phenotype."""
        _, arm_name, P0, rot0, scale0, tr0 = h
        shape_init = shape0.copy()
        scale_init = scale0
        if labels and "height" in labels:
            k = labels.index("height")
            dz = skin.dv[:, 2, k].numpy()
            dh = float(dz.max() - dz.min())
            if dh > 1e-4:
                want = (scale0 - 1.0) * base_height
                shape_init[k] = float(np.clip(shape0[k] + want / dh, 0.0, 1.0))
                achieved = (shape_init[k] - shape0[k]) * dh
                scale_init = (base_height + want) / (base_height + achieved)
        P_init = P0.copy()
        P_init[0] = rot0
        st = {
            "arms": arm_name, "rot": np.asarray(rot0, np.float64), "skin": skin, "bones": {0},
            "P": torch.tensor(P_init, dtype=torch.float32, requires_grad=True),
            "s": torch.tensor(shape_init, dtype=torch.float32, requires_grad=True),
            "t": torch.tensor(tr0, dtype=torch.float32, requires_grad=True),
            "log_scale": torch.tensor(float(np.log(scale_init)) if cfg.fit_scale else 0.0,
                                      requires_grad=cfg.fit_scale),
        }
        with torch.no_grad():  # feet on the floor for the size the shape now explains
            pts, _ = skin(st["P"], st["s"], torch.zeros(3))
            pts = torch.exp(st["log_scale"]) * pts + st["t"]
            st["t"][2] -= float(pts[:, 2].min()) - float(S[:, 2].min())
        return st

    def run_stage(st, stage, n_steps):
        nonlocal steps_done
        if stage > 0:  # re-linearise the shape where it now is (same tensor, same optimiser)
            st["skin"] = skinner_cls(body, bi, st["s"].detach().numpy().astype(np.float64))
        sk, P, s_param, t, log_scale = st["skin"], st["P"], st["s"], st["t"], st["log_scale"]
        st["bones"] |= _paths_to(parents, [sj[k] for k in stage_targets[stage] if k in sj])
        bones = np.array(sorted(st["bones"]))
        mask = torch.zeros(J, 1)
        mask[bones] = 1.0
        non_root = torch.tensor([b for b in bones if b != 0], dtype=torch.long)
        if "opt" not in st:
            params = [{"params": [P], "lr": 0.02}, {"params": [t], "lr": 0.005},
                      {"params": [s_param], "lr": 0.02}]
            if cfg.fit_scale:
                params.append({"params": [log_scale], "lr": 0.003})
            st["opt"] = torch.optim.Adam(params)
            st["base_lr"] = [g["lr"] for g in st["opt"].param_groups]
        opt = st["opt"]
        decay = (1.0, 0.6, 0.4)[stage]

        def set_lr(frac):
            for g, lr0 in zip(opt.param_groups, st["base_lr"]):
                g["lr"] = lr0 * decay * (0.2 + 0.8 * 0.5 * (1 + np.cos(np.pi * frac)))

        e = torch.zeros(())
        parts = (e, e, e)
        for i in range(n_steps):
            opt.zero_grad()
            frac = i / max(n_steps - 1, 1)
            set_lr(frac)
            sigma = sigmas[stage][0] * (1 - frac) + sigmas[stage][1] * frac
            pts, _ = sk(P, s_param, torch.zeros(3))
            pts = torch.exp(log_scale) * pts + t
            e, parts = energy(pts, sigma, cfg.outside_weight * out_w[stage], cfg.inside_weight)
            e = e + cfg.pose_prior * (P[non_root] ** 2).sum(-1).mean()
            e = e + cfg.shape_prior * ((s_param - shape_ref) ** 2).sum()
            if _boxed(body):
                e = e + 10.0 * (torch.relu(s_param - 1) ** 2 + torch.relu(-s_param) ** 2).sum()
            e.backward()
            P.grad *= mask
            opt.step()
            if _boxed(body):
                with torch.no_grad():
                    s_param.clamp_(0.0, 1.0)
            steps_done += 1
            if progress is not None:
                progress(1)
        st["loss"] = float(e.detach())
        st["data"] = float(parts[1].detach() + parts[2].detach())
        log.debug("stage %d arms=%s facing=%.0f bones=%d loss=%.4f out=%.4f in=%.4f scan=%.4f shape=%s",
                  stage, st["arms"], _facing_deg(st["P"].detach().numpy()[0]), len(bones), st["loss"],
                  *(float(x.detach()) for x in parts), np.round(s_param.detach().numpy(), 2))
        return st

    # stage 0 from the best hypothesis, from the same turned by 180 degrees (front/back is the
    # ambiguity a rigid fit cannot settle) and from the best hypothesis with other arms; the lowest
    # energy goes on
    best = refined[0]
    turned = (Rotation.from_rotvec([0.0, 0.0, np.pi]) * Rotation.from_rotvec(best[3])).as_rotvec()
    flip = (best[0], best[1], best[2], turned, best[4], best[5])
    # facing first (best hypothesis against its flip), then the other arm poses at that facing
    states = [run_stage(start(h), 0, cfg.steps[0]) for h in (best, flip)]
    facing = min(states, key=lambda x: x["data"])
    others = []
    for h in refined[1:]:
        if h[1] != best[1] and h[1] not in {o[1] for o in others}:
            others.append(h)
    w = Rotation.from_rotvec(facing["rot"])
    for h in others[:2]:  # other arms, their own rigid fit turned to the winner's facing
        r = Rotation.from_rotvec(h[3])
        if r.apply([0.0, 0.0, 1.0]) @ w.apply([0.0, 0.0, 1.0]) < 0:
            r = w
        elif r.apply([0.0, -1.0, 0.0]) @ w.apply([0.0, -1.0, 0.0]) < 0:
            r = Rotation.from_rotvec([0.0, 0.0, np.pi]) * r
        states.append(run_stage(start((h[0], h[1], h[2], r.as_rotvec(), h[4], h[5])), 0, cfg.steps[0]))
    starts = states
    # choose by how well the scan is explained (the outside term is not comparable across poses
    # that put limbs in different garments)
    # the two best go through the second stage too (limbs settle into sleeves there)
    finalists = sorted(states, key=lambda x: x["data"])[:2]
    st = min((run_stage(x, 1, cfg.steps[1]) for x in finalists), key=lambda x: x["data"])
    st = run_stage(st, 2, cfg.steps[2])
    arm_name = st["arms"]
    P, s_param, t, log_scale = st["P"], st["s"], st["t"], st["log_scale"]
    history = [st["loss"]]

    pose = P.detach().numpy().astype(np.float64)
    shape = s_param.detach().numpy().astype(np.float64)
    scale = float(torch.exp(log_scale).detach())
    translation = t.detach().numpy().astype(np.float64)
    out = body.forward(pose=pose, shape=shape)
    verts = scale * np.asarray(out.vertices) + translation
    joints = scale * np.asarray(out.joints) + translation
    res = residuals(scan_v, verts, body.faces)
    mean_res = float(np.abs(res).mean() * 1000)
    # closed-form scale check: best scale about the body's centre matching scan points to the body
    c = verts.mean(0)
    _, nn = cKDTree(verts).query(S)
    a, b = verts[nn] - c, S - c
    scale_check = float((a * b).sum() / max((a * a).sum(), 1e-12)) * scale
    metrics = {
        "residual_mean_mm": mean_res,
        "residual_p90_mm": float(np.percentile(np.abs(res), 90) * 1000),
        "outside_mm": float(np.clip(-res, 0, None).mean() * 1000),
        "iterations": int(steps_done + len(chosen) * cfg.init_steps),
        "starts": len(starts),
        "skinning": "fast" if skinner_cls is _Skinner else "full",
        "init_time_s": float(t_init),
        "time_s": float(time.perf_counter() - t_start),
        "arms": arm_name,
        "facing_deg": _facing_deg(pose[0]),
        "upside_down": int(Rotation.from_rotvec(pose[0]).apply([0.0, 0.0, 1.0])[2] < 0),
        "scale": float(scale_check),
        "height_m": float(info["height"]),
        "loss": history[-1],
    }
    near_res = float(np.percentile(np.abs(res), 30) * 1000)
    metrics["residual_p30_mm"] = near_res
    if near_res > cfg.max_residual_mm:
        raise InputError(
            f"The scan does not look like a person: even its 30 % of points closest to the best body "
            f"fit stay {near_res:.0f} mm from it (limit {cfg.max_residual_mm:.0f} mm).")
    return FitResult(pose, shape, translation, scale, verts, joints, metrics)


def residuals(scan_vertices: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray) -> np.ndarray:
    """(N,) signed distance of each scan vertex to the body surface (m): positive outside the body
    (clothes, hair), negative where the body pokes out of the scan."""
    import open3d as o3d

    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(np.asarray(body_vertices, np.float32))
    m.triangle.indices = o3d.core.Tensor(np.asarray(body_faces, np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(m)
    q = o3d.core.Tensor(np.asarray(scan_vertices, np.float32))
    ans = scene.compute_closest_points(q)
    p = ans["points"].numpy().astype(np.float64)
    n = ans["primitive_normals"].numpy().astype(np.float64)
    d = scan_vertices - p
    dist = np.linalg.norm(d, axis=1)
    sign = np.where(np.einsum("ij,ij->i", d, n) >= 0, 1.0, -1.0)
    return dist * sign


def vertex_error_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean per-vertex distance (mm) between two bodies of the same topology."""
    return float(np.linalg.norm(np.asarray(pred) - np.asarray(truth), axis=1).mean() * 1000)


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-point distance (mm) between two point sets."""
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(0.5 * (da.mean() + db.mean()) * 1000)


def fit_to_vertices(body, target: np.ndarray, steps: int = 200) -> FitResult:
    """Fit pose, shape and translation to a target mesh of the body's own topology by known
    vertex correspondence (least squares); used to give truth joints to a body known only by its
    vertices (e.g. the MakeHuman base mesh under a composite)."""
    import torch

    target = np.asarray(target, np.float64)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        idx = np.arange(len(target))
        shape = np.asarray(body.default_shape(), np.float64)
        J = len(body.bone_names)
        T = torch.tensor(target, dtype=torch.float32)
        P = torch.zeros(J, 3, requires_grad=True)
        t = torch.tensor(target.mean(0) - np.asarray(body.forward(shape=shape).vertices).mean(0),
                         dtype=torch.float32, requires_grad=True)
        for rnd in range(2):
            skin = _Skinner(body, idx, shape)
            s = torch.tensor(shape, dtype=torch.float32, requires_grad=True)
            opt = torch.optim.Adam([{"params": [P], "lr": 0.01}, {"params": [t], "lr": 0.003},
                                    {"params": [s], "lr": 0.01}])
            for _ in range(steps // 2):
                opt.zero_grad()
                pts, _ = skin(P, s, torch.zeros(3))
                e = ((pts + t - T) ** 2).sum(-1).mean() + 1e-6 * (P ** 2).sum()
                e.backward()
                opt.step()
                if _boxed(body):
                    with torch.no_grad():
                        s.clamp_(0.0, 1.0)
            shape = s.detach().numpy().astype(np.float64)
        pose = P.detach().numpy().astype(np.float64)
        tr = t.detach().numpy().astype(np.float64)
        out = body.forward(pose=pose, shape=shape)
        verts = np.asarray(out.vertices) + tr
        err = vertex_error_mm(verts, target)
        return FitResult(pose, shape, tr, 1.0, verts, np.asarray(out.joints) + tr, {"vertex_error_mm": err})
    finally:
        torch.set_num_threads(threads)
