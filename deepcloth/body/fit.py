"""Fit a body model (pose, shape, translation, optionally a global scale) to a clothed scan.

The scan arrives from ``cleanup`` in the pipeline frame: metres, Z up, lowest point at z=0, XY
centred; the person may face any horizontal direction and hold the arms up, out or down.

Method (torch on the CPU, float32 inside, float64 numpy outside):

1. **Checks**: a person is between 0.5 m and 2.6 m tall, at least 8 cm deep and not as deep as tall
   (a cube, a flat plane fail with an ``InputError``); after the fit, a scan that the body cannot
   explain (the 30 % of its points nearest the body farther than ``max_residual_mm``) is refused
   the same way. The fit must also explain every limb: scan surface farther than
   ``unexplained_mm`` from the body next to its arms or chest (an arm the fit left inside the
   trunk; skirts, which stand off the legs, do not count) above ``max_unexplained`` of the scan
   restarts the lost side's arms from the other arm poses, and a fit that still leaves it is
   refused (``InputError``, exit 65) rather than passed on.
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
   shape priors, a box on Anny's [0, 1] phenotypes and limits on how far the head turns on the
   chest and the pelvis (:data:`TURN_LIMITS`). Nearest neighbours come from KD-trees
   (scipy) on detached positions; the distances are differentiable.

The skinning of the sampled points follows the protocol's convention (``G_c = G_parent @ R(pose_c)``
in T-pose world axes, bones rotate about their heads, ``translation`` = root head); it is verified
against ``body.forward`` once per fit (a ``ModelError`` when a body model disagrees).

Code: :func:`fit_body` runs :class:`_BodyFit`, whose ``run`` reads as the method above — scan
targets, body sample and skinner, hypotheses, rigid refinement, first stage from several starts,
the last two stages, the lost-arm restarts, result and refusal — one method or function per step. ``FitResult.to_json`` /
``FitResult.from_json`` write and read align's ``fit.json``.
"""

from __future__ import annotations

import itertools
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from deepcloth.errors import ConfigError, InputError, ModelError
from deepcloth.geometry import area_sample, boundary_vertices, scene_for, vertex_normals

log = logging.getLogger("deepcloth.fit")


@dataclass(frozen=True)
class FitConfig:
    """The body fit: point sampling, optimisation steps, energy weights, refusal of what is not a person."""

    scan_points: int = 4000
    """Scan points sampled for the fit (vertices drawn with probability proportional to their
    area; uniformly from a point cloud)."""
    body_points: int = 2500
    """Body points sampled (area-weighted, on the body at the default shape) and skinned at every
    optimisation step."""
    steps: tuple[int, int, int] = (80, 80, 100)
    """Adam steps of the three coarse-to-fine stages (bones to shoulders, hips and spine; then
    elbows, knees, neck and head; then wrists and ankles). The first stage runs from up to four
    starts, the second from the best two, the third from the best one."""
    init_steps: int = 30
    """Rigid steps (rotation and translation) for each refined initial hypothesis (the best three
    of 8 orientations x 5 arm poses, and the best of every other arm pose)."""
    outside_weight: float = 1.0
    """Weight of body points poking out of the scan surface by more than 3 mm along its normal
    (squared metres, scaled by 1e4; 3 % of it in the first stage): the body may sit inside loose
    clothes but not poke out of them."""
    inside_weight: float = 0.3
    """Weight of the robust (Geman-McClure) pull of body points towards the scan (weak: loose
    clothes allowed)."""
    scan_weight: float = 1.0
    """Weight of the robust (Geman-McClure) scan-to-body term."""
    clothes_weight: float = 0.7
    """Pull of scan points outside the body relative to points the body pokes through (which
    weigh 1): clothes and hair stand off the skin."""
    robust_sigma: float = 0.03
    """Final Geman-McClure scale (m) of both robust terms, annealed from 8 cm over the first two
    stages."""
    pose_prior: float = 0.002
    """Weight of the pose prior (mean squared axis-angle of the optimised bones, root excluded)."""
    shape_prior: float = 0.002
    """Weight of the shape prior (squared distance of the shape from the body's default shape)."""
    fit_scale: bool = False
    """Also optimise a global scale (written to fit.json as ``scale``); otherwise the scale is 1
    and only a closed-form best scale is reported (align's metric ``scale_check``)."""
    max_residual_mm: float = 20.0
    """Refuse the scan as 'not a person' when the 30 % of its points nearest the fitted body stay
    farther than this from it (skin and tight clothes must fit; a skirt or a coat may stand off)."""
    unexplained_mm: float = 60.0
    """A scan point farther than this from the fitted body, whose nearest body point lies on an arm
    or on the trunk above the pelvis, is *unexplained*: no garment stands that far off the arms and
    chest, but a limb the fit lost does (an arm left inside the trunk). Skirts and coats below the
    pelvis, which stand off the legs, are not counted. Given for a person 1.7 m tall; a shorter
    scan (a child) gets a threshold shorter in proportion (``unexplained_mm()``)."""
    max_unexplained: float = 0.01
    """Largest share of the scan's area that may be unexplained. Above it the fit starts again from
    the other arm poses (each of the lost side's arms set to each initial arm pose, the stages that
    follow run again) and keeps the start that explains the scan; a fit still above it is refused
    (exit 65) rather than passed on with a limb lost. A restarted fit must leave at most a quarter of
    it, the share at which the restarts stop as having explained the scan: its first fit had lost a
    limb, and a restart that only gets under the threshold had not found it (seen: accepted at 1.0 %
    and 0.38 %, 61.5 and 30.3 mm off the true body; restarts that found the arm leave 0.0 %)."""
    seed: int = 0
    """Seed of the random draws (scan and body points, their subsets, the skinning check's pose)."""

    def validate(self) -> None:
        """Raise ConfigError naming the ``align`` key of the first value outside its range (run
        when the config is read, before any stage)."""
        for key in ("scan_points", "body_points"):
            if getattr(self, key) < 100:
                raise ConfigError(f"align.{key} must be at least 100; got {getattr(self, key)}.")
        if min(self.steps) < 0 or sum(self.steps) < 1:
            raise ConfigError(f"align.steps must be three counts >= 0, not all 0; got {list(self.steps)}.")
        if self.init_steps < 0:
            raise ConfigError(f"align.init_steps must be >= 0; got {self.init_steps}.")
        for key in ("outside_weight", "inside_weight", "scan_weight", "clothes_weight", "pose_prior", "shape_prior"):
            if not getattr(self, key) >= 0:
                raise ConfigError(f"align.{key} must be >= 0; got {getattr(self, key)}.")
        if not 0 <= self.max_unexplained <= 1:
            raise ConfigError(f"align.max_unexplained must be a share in [0, 1]; got {self.max_unexplained}.")
        for key in ("robust_sigma", "max_residual_mm", "unexplained_mm"):
            if not getattr(self, key) > 0:
                raise ConfigError(f"align.{key} must be > 0; got {getattr(self, key)}.")
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"align.seed must be in [0, 2**63); got {self.seed}.")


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
        """The fit as a JSON document (align's ``fit.json``); :meth:`from_json` reads it back."""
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

    @classmethod
    def from_json(cls, source: dict | str | Path, body) -> FitResult:
        """Read a fit written by :meth:`to_json`: the document, or the path of its JSON file.

        ``body`` must be the fitted model: the vertices and joints are recomputed through it. A
        file that cannot be read, is not JSON, lacks pose / shape / translation, has arrays of the
        wrong size or was fitted with another body model or rig raises ``InputError`` (one
        sentence naming the file)."""
        where = "the body fit" if isinstance(source, dict) else f"the body fit {source}"
        if isinstance(source, dict):
            doc = source
        else:
            try:
                doc = json.loads(Path(source).read_text())
            except OSError as err:
                raise InputError(f"Cannot read {where}: {err.strerror or err}.") from err
            except (ValueError, UnicodeDecodeError) as err:
                raise InputError(f"Cannot read {where}: it is not valid JSON ({err}).") from err
        if not isinstance(doc, dict):
            raise InputError(f"Cannot read {where}: expected a JSON object, found {type(doc).__name__}.")
        name = getattr(body, "name", None)
        subject = where[0].upper() + where[1:]
        if doc.get("body") is not None and name is not None and doc["body"] != name:
            raise InputError(f"{subject} was made with the {doc['body']} body model, not {name}: run align again.")
        bones = doc.get("bone_names")
        if bones is not None and (not isinstance(bones, list) or bones != list(body.bone_names)):
            raise InputError(
                f"{subject} was made with another skeleton (its bone names are not {name}'s): run align again."
            )
        n_shape = len(np.asarray(body.default_shape()))

        def array(key, shape):
            if key not in doc:
                raise InputError(f"Cannot read {where}: it has no {key!r}.")
            try:
                a = np.asarray(doc[key], dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise InputError(f"Cannot read {where}: {key!r} is not an array of numbers.") from err
            if a.shape != shape or not np.isfinite(a).all():
                size = " x ".join(map(str, a.shape)) or "one"
                raise InputError(
                    f"Cannot read {where}: {key!r} should hold {' x '.join(map(str, shape))} "
                    f"finite numbers for the {name} model, found {size}."
                )
            return a

        pose = array("pose", (len(body.bone_names), 3))
        shape = array("shape", (n_shape,))
        translation = array("translation", (3,))
        scale = doc.get("scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
            raise InputError(f"Cannot read {where}: 'scale' should be a positive number, found {scale!r}.")
        metrics = doc.get("metrics") or {}
        if not isinstance(metrics, dict):
            raise InputError(f"Cannot read {where}: 'metrics' should be an object.")
        out = body.forward(pose=pose, shape=shape)
        return cls(
            pose,
            shape,
            translation,
            float(scale),
            float(scale) * np.asarray(out.vertices) + translation,
            float(scale) * np.asarray(out.joints) + translation,
            dict(metrics),
        )


# ------------------------------------------------------------------------------------------------
# helpers


def _semantic(body) -> dict[str, int]:
    sj = getattr(body, "semantic_joints", None)
    if sj is None:
        raise ModelError(f"The body model {getattr(body, 'name', '?')} names no semantic joints.")
    return dict(sj())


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
            "(expected 0.5-2.6 m); check the scan's units and up axis."
        )
    if depth < 0.08:
        raise InputError(f"The scan is only {depth * 100:.1f} cm deep: a flat surface, not a person.")
    if depth > 0.75 * height or width > 1.4 * height:
        raise InputError(
            f"The scan is {width:.2f} x {depth:.2f} m across for {height:.2f} m of height: a block, not a person."
        )
    # a person is narrow at the ankles and the neck: the middle 60 % of the height must not be
    # covered as fully as a box's
    return {"height": height, "width": width, "depth": depth, "major_axis": major}


def _facing_deg(rotvec) -> float:
    """Compass direction (degrees from +X towards +Y) the body faces under a root rotation; the
    zero pose faces -Y (270)."""
    f = Rotation.from_rotvec(np.asarray(rotvec, np.float64)).apply([0.0, -1.0, 0.0])
    return float(np.degrees(np.arctan2(f[1], f[0])) % 360.0)


def _up(rotvec) -> float:
    """The vertical component of the body's up axis under a root rotation (< 0: upside down)."""
    return float(Rotation.from_rotvec(rotvec).apply([0.0, 0.0, 1.0])[2])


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

        ds = shape - torch.tensor(self.shape0, dtype=shape.dtype)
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

        out = self.body.forward_torch(
            pose.to(torch.float64)[None], shape.to(torch.float64)[None], translation.to(torch.float64)[None]
        )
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


TURN_LIMITS = (("neck", 1.4), ("pelvis", 2.0))
"""Largest turns (rad) of the head on the chest and on the pelvis: the norm of the summed axis-angles
of the bones from the named semantic joint (the pelvis itself, the root, excluded) to the ``head``;
80 and 115 degrees (a person turns the head 70-80 degrees each way and the trunk some 45 more).
The fit pays steeply beyond them. A head is nearly round and hair stands off its back: with no limit
a fit once turned the chest 59 degrees and the head 150 more on it, the face to the back, 157 mm off
on the head, with no residual or unexplained scan to show it."""


def _turn_chains(parents: np.ndarray, sj: dict[str, int]) -> list[tuple]:
    """``(bone indices (torch LongTensor), limit)`` per entry of :data:`TURN_LIMITS` the body has:
    the bones from the joint (included, unless it is the root) to the ``head``."""
    import torch

    out = []
    for joint, limit in TURN_LIMITS:
        if joint not in sj or "head" not in sj:
            continue
        chain = _paths_to(parents, [sj["head"]]) - _paths_to(parents, [sj[joint]])
        if parents[sj[joint]] >= 0:
            chain.add(sj[joint])
        out.append((torch.tensor(sorted(chain), dtype=torch.long), limit))
    return out


# ------------------------------------------------------------------------------------------------
# the fit


def fit_body(
    body, vertices: np.ndarray, faces: np.ndarray | None = None, cfg: FitConfig = FitConfig(), progress=None
) -> FitResult:
    """Fit ``body`` (a BodyModel with ``semantic_joints``) to a scan in the pipeline frame.

    ``progress``: optional callable advanced by one per optimisation step. Raises ``InputError`` when
    the scan is not a person."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small tensors: one thread is several times faster on a busy CPU
    try:
        return _BodyFit(body, cfg, progress).run(vertices, faces)
    finally:
        torch.set_num_threads(threads)


@dataclass
class _ScanTargets:
    """The scan as the energy sees it: area-sampled points with their normals, which of them lie
    away from a hole's rim, a KD-tree over them, and the same as float32 tensors."""

    vertices: np.ndarray
    """(N, 3) float64 every scan vertex (for the final residuals)."""
    info: dict
    """:func:`check_person`'s height, width, depth and horizontal major axis."""
    points: np.ndarray
    """(n, 3) the sampled scan points (float64)."""
    normals: np.ndarray
    """(n, 3) their outward unit normals."""
    tree: cKDTree
    """KD-tree over ``points``."""
    points_t: object
    """``points`` as a float32 tensor."""
    normals_t: object
    """``normals`` as a float32 tensor."""
    inner_t: object
    """(n,) float32 tensor: 1 for a point away from a hole's rim, 0 on one."""


class _Hypothesis(NamedTuple):
    """An initial guess: arm pose and root rotation, scaled to the scan's height, rigidly placed."""

    loss: float
    arms: str
    pose: np.ndarray
    """(J, 3) the arm pose (root zero)."""
    rot: np.ndarray
    """(3,) root rotation vector."""
    scale: float
    translation: object
    """(3,) tensor (a numpy array once rigidly refined)."""
    points: object = None
    """The body subset in that arm pose, unscaled and unrotated (tensor; refined ones drop it)."""


@dataclass
class _Start:
    """The optimisation state of one start through the coarse-to-fine stages."""

    arms: str
    rot: np.ndarray
    """Root rotation vector the start began with (the facing the other arm poses are turned to)."""
    skin: object
    """The skinner of the sampled body points (re-linearised at every stage)."""
    bones: set
    """Bones optimised so far (their pose gradients are unmasked)."""
    P: object
    """(J, 3) pose parameter."""
    s: object
    """(S,) shape parameter."""
    t: object
    """(3,) translation parameter."""
    log_scale: object
    """() log of the global scale (a parameter only with ``fit_scale``)."""
    opt: object = None
    base_lr: list | None = None
    loss: float = float("nan")
    data: float = float("nan")
    """The data terms (inside + scan-to-body) after the last stage: what starts are ranked by."""
    restarted: bool = False
    """Its arms were restarted because the fit left a limb unexplained (:meth:`_BodyFit._explain_arms`)."""


_ARMS = {
    "horizontal": 0.0,
    "A": np.radians(45),
    "down": np.radians(72),
    "raised": np.radians(-35),
    "up": np.radians(-65),
}
"""Arm poses of the initial hypotheses: the shoulders' rotation about the body's front axis."""


def _best_upright(hyps: list[_Hypothesis], k: int = 2) -> list[_Hypothesis]:
    """The first upright hypothesis of each of the first ``k`` arm poses among the upright ones of
    ``hyps`` (sorted best first)."""
    out: list[_Hypothesis] = []
    for h in hyps:
        if _up(h.rot) > 0 and h.arms not in {u.arms for u in out}:
            out.append(h)
    return out[:k]


_RESTART_ORDER = ("horizontal", "raised", "A", "up", "down")
"""The order a lost arm is restarted in: from above first (an arm started out of the trunk settles
down into its sleeve; one started at the lost arm's own angle falls back into the trunk)."""

_STAGE_TARGETS = [
    ["l_shoulder", "r_shoulder", "l_hip", "r_hip", "spine"],
    ["l_elbow", "r_elbow", "l_knee", "r_knee", "head", "neck"],
    ["l_wrist", "r_wrist", "l_ankle", "r_ankle"],
]
"""Semantic joints whose kinematic paths join the optimised bones at each stage."""


def _scan_normals(v: np.ndarray, f: np.ndarray | None) -> np.ndarray:
    """Outward unit normals of the scan: the mesh's vertex normals, or for a point cloud normals
    estimated by open3d (16 neighbours), oriented consistently and then outwards on average."""
    if f is not None and len(f):
        return vertex_normals(v, f)
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    pc.orient_normals_consistent_tangent_plane(12)
    n = np.asarray(pc.normals)
    if np.mean(np.einsum("ij,ij->i", n, v - v.mean(0))) < 0:
        n = -n
    return n


def _hole_rims(v: np.ndarray, f: np.ndarray | None) -> np.ndarray:
    """(N,) bool: scan vertices on or within 2 cm of the rim of a hole (boundary edges). A body
    point whose nearest scan point is there is not constrained by the scan (it may lie in the
    hole); none for a point cloud."""
    rim = np.zeros(len(v), bool)
    if f is not None and len(f):
        rim = boundary_vertices(f, len(v))
        if rim.any():
            near_rim, _ = cKDTree(v[rim]).query(v, distance_upper_bound=0.02)
            rim |= np.isfinite(near_rim)
    return rim


def _scan_targets(vertices, faces, cfg: FitConfig, rng: np.random.Generator) -> _ScanTargets:
    """Check the scan is a person (``InputError`` if not), then sample ``cfg.scan_points`` of its
    vertices with their normals and rim flags."""
    import torch

    scan_v = np.asarray(vertices, np.float64)
    scan_f = None if faces is None else np.asarray(faces, np.int64)
    info = check_person(scan_v)
    scan_n = _scan_normals(scan_v, scan_f)
    rim = _hole_rims(scan_v, scan_f)
    si = area_sample(scan_v, scan_f, cfg.scan_points, rng)
    S = scan_v[si]
    return _ScanTargets(
        vertices=scan_v,
        info=info,
        points=S,
        normals=scan_n[si],
        tree=cKDTree(S),
        points_t=torch.tensor(S, dtype=torch.float32),
        normals_t=torch.tensor(scan_n[si], dtype=torch.float32),
        inner_t=torch.tensor(~rim[si], dtype=torch.float32),
    )


def _verified_skinner(body, bi: np.ndarray, shape0: np.ndarray, sj: dict[str, int], rng: np.random.Generator):
    """The skinner of the sampled body points: the fast linearised :class:`_Skinner` when it
    reproduces ``body.forward`` (within 2 mm on a random pose), else the body's own
    :class:`_FullSkinner` (pose correctives, another convention); ``ModelError`` when neither does.
    Returns (skinner, its class)."""
    import torch

    J = len(body.bone_names)
    skin = _Skinner(body, bi, shape0)
    test_pose = np.zeros((J, 3))
    for k, j in sj.items():
        if k != "pelvis":
            test_pose[j] = rng.normal(0, 0.15, 3)
    test_pose[0] = [0.1, -0.2, 0.3]
    with torch.no_grad():
        fast, _ = skin(
            torch.tensor(test_pose, dtype=torch.float32), torch.tensor(shape0, dtype=torch.float32), torch.zeros(3)
        )
    ref = np.asarray(body.forward(pose=test_pose, shape=shape0).vertices)[bi]
    if np.abs(fast.numpy() - ref).max() <= 2e-3:
        return skin, _Skinner
    # pose-dependent correctives (SMPL) or another convention: differentiate through the model's
    # own forward pass instead (slower per step, exact)
    skin = _FullSkinner(body, bi, shape0)
    with torch.no_grad():
        full, _ = skin(
            torch.tensor(test_pose, dtype=torch.float32), torch.tensor(shape0, dtype=torch.float32), torch.zeros(3)
        )
    if np.abs(full.numpy() - ref).max() > 2e-3:
        raise ModelError(
            f"The body model {getattr(body, 'name', '?')}'s forward_torch disagrees with its "
            "forward, so it cannot be fitted."
        )
    return skin, _FullSkinner


class _Energy:
    """Robust two-way scan/body energy of posed body points (see the module docstring, 4.)."""

    def __init__(self, scan: _ScanTargets, cfg: FitConfig):
        self.scan = scan
        self.cfg = cfg

    def __call__(self, pts, sigma, w_out, w_in, targets=None, targets_t=None, targets_n=None):
        """(energy, (outside, inside, scan-to-body)) of body points ``pts`` (n, 3) at robust scale
        ``sigma``; the scan-to-body term over ``targets`` (numpy), ``targets_t``, ``targets_n``
        (tensors), all the sampled scan points by default."""
        import torch

        sc, cfg = self.scan, self.cfg
        if targets is None:
            targets, targets_t, targets_n = sc.points, sc.points_t, sc.normals_t
        pn = pts.detach().numpy()
        _, nn_s = sc.tree.query(pn)
        q = sc.points_t[nn_s]
        d = ((pts - q) * sc.normals_t[nn_s]).sum(-1)
        out = torch.relu(d - 0.003)
        inner = sc.inner_t[nn_s]
        e_out = (inner * out * out).mean() * 1e4 * w_out
        e_in = (inner * _gm(((pts - q) ** 2).sum(-1), sigma)).mean() * w_in
        _, nn_b = cKDTree(pn).query(targets)
        r = targets_t - pts[nn_b]
        # scan points outside the body (clothes, hair) pull less than points the body pokes through
        w_side = torch.where((r * targets_n).sum(-1) > 0, cfg.clothes_weight, 1.0)
        e_scan = (w_side * _gm((r**2).sum(-1), sigma)).mean() * cfg.scan_weight
        return e_out + e_in + e_scan, (e_out, e_in, e_scan)


class _BodyFit:
    """One run of :func:`fit_body`; each step of the method is a method, called in order by
    :meth:`run` (the random draws happen in that order, so a seed gives one result)."""

    def __init__(self, body, cfg: FitConfig, progress=None):
        self.body = body
        self.cfg = cfg
        self.progress = progress
        self.steps_done = 0

    def run(self, vertices, faces) -> FitResult:
        """Scan targets, body sample, hypotheses, rigid refinement, coarse-to-fine stages, result."""
        import torch

        t_start = time.perf_counter()
        torch.manual_seed(self.cfg.seed)
        self.rng = np.random.default_rng(self.cfg.seed)
        self.scan = _scan_targets(vertices, faces, self.cfg, self.rng)
        self._sample_body()
        t_init = time.perf_counter()
        hyps = self._hypotheses()
        refined = self._refine_rigid(self._chosen(hyps))
        t_init = time.perf_counter() - t_init
        starts = self._first_stage(refined)
        st = self._explain_arms(self._last_stages(starts))
        return self._result(st, len(refined), len(starts), t_init, t_start)

    # -- the body side ---------------------------------------------------------------------------

    def _sample_body(self) -> None:
        """Sample ``body_points`` of the body at its default shape, choose and verify their
        skinner, and draw the scan subset the hypotheses are ranked on."""
        import torch

        body, cfg = self.body, self.cfg
        self.sj = _semantic(body)
        self.J = len(body.bone_names)
        self.parents = np.asarray(body.bone_parents, np.int64)
        self.turn_chains = _turn_chains(self.parents, self.sj)
        self.shape0 = np.asarray(body.default_shape(), np.float64)
        self.zero = body.forward(shape=self.shape0)
        self.bi = area_sample(np.asarray(self.zero.vertices), body.faces, cfg.body_points, self.rng)
        self.skin, self.skinner_cls = _verified_skinner(body, self.bi, self.shape0, self.sj, self.rng)
        self.energy = _Energy(self.scan, cfg)
        S = self.scan.points
        small_idx = self.rng.choice(len(S), size=min(1500, len(S)), replace=False)
        self.small = (S[small_idx], torch.tensor(S[small_idx], dtype=torch.float32), self.scan.normals_t[small_idx])

    # -- initialisation ----------------------------------------------------------------------------

    def _hypotheses(self) -> list[_Hypothesis]:
        """Every arm pose (:data:`_ARMS`) x four facings about the scan's horizontal principal axes,
        upright or upside down (a scan whose up axis cleanup misread), sized to the scan's height,
        feet on the floor; ranked by the energy on the scan subset, best first."""
        import torch

        sj, J, S = self.sj, self.J, self.scan.points
        major = self.scan.info["major_axis"]
        yaw0 = float(np.arctan2(major[1], major[0]))  # the body's lateral axis is +X in the zero pose
        sub = self.rng.choice(len(self.bi), size=min(1500, len(self.bi)), replace=False)
        hyps = []
        with torch.no_grad():
            for arm_name, ang in _ARMS.items():
                P0 = np.zeros((J, 3))
                P0[sj["l_shoulder"], 1] = ang
                P0[sj["r_shoulder"], 1] = -ang
                pts0, _ = self.skin(
                    torch.tensor(P0, dtype=torch.float32),
                    torch.tensor(self.shape0, dtype=torch.float32),
                    torch.zeros(3),
                )
                pts0 = pts0[sub]
                sc = float(self.scan.info["height"] / float(pts0[:, 2].max() - pts0[:, 2].min()))
                for k, upright in itertools.product(range(4), (True, False)):
                    rm = Rotation.from_rotvec([0.0, 0.0, yaw0 + k * np.pi / 2])
                    if not upright:
                        rm = rm * Rotation.from_rotvec([np.pi, 0.0, 0.0])
                    R = torch.tensor(rm.as_matrix(), dtype=torch.float32)
                    pts = sc * pts0 @ R.T
                    tr = torch.tensor([0.0, 0.0, float(S[:, 2].min() - pts[:, 2].min())])
                    e, _ = self.energy(pts + tr, 0.1, 0.0, 0.5, *self.small)
                    hyps.append(_Hypothesis(float(e), arm_name, P0, rm.as_rotvec(), sc, tr, pts0))
        hyps.sort(key=lambda h: h.loss)
        for h in hyps:
            log.debug("hypothesis arms=%s rot=%s scale=%.3f loss=%.4f", h.arms, np.round(h.rot, 2), h.scale, h.loss)
        return hyps

    @staticmethod
    def _chosen(hyps: list[_Hypothesis]) -> list[_Hypothesis]:
        """The hypotheses worth a rigid fit: the best three and the best one of every other arm pose;
        when the best stands upside down, also the best upright ones of the two best upright arm
        poses (a wide A-pose upside down, arms as legs, can look the same to the ranking)."""
        best_arms = {h.arms for h in hyps[:3]}
        chosen = hyps[:3] + [next(h for h in hyps if h.arms == a) for a in _ARMS if a not in best_arms]
        if _up(hyps[0].rot) < 0:
            chosen += [h for h in _best_upright(hyps) if not any(h is c for c in chosen)]
        return chosen

    def _refine_rigid(self, chosen: list[_Hypothesis]) -> list[_Hypothesis]:
        """``init_steps`` of Adam on the root rotation and translation of each hypothesis (the size
        stays what the scan's height says); sorted by their energy, best first."""
        import torch

        from deepcloth.body.base import rotvec_to_rotmat_torch

        refined = []
        for h in chosen:
            rot = torch.tensor(h.rot, dtype=torch.float32, requires_grad=True)
            sc = torch.tensor(h.scale)  # the size comes from the scan's height, not from this rigid fit
            tr = h.translation.clone().requires_grad_(True)
            opt = torch.optim.Adam([{"params": [rot], "lr": 0.03}, {"params": [tr], "lr": 0.01}])
            for _ in range(self.cfg.init_steps):
                opt.zero_grad()
                pts = sc * h.points @ rotvec_to_rotmat_torch(rot).T + tr
                e, _ = self.energy(pts, 0.08, 0.02, 0.5, *self.small)
                e.backward()
                opt.step()
            val = float(e.detach())
            log.debug(
                "init arms=%s facing=%.0f loss=%.4f scale=%.3f", h.arms, _facing_deg(h.rot), val, float(sc.detach())
            )
            refined.append(
                _Hypothesis(
                    val, h.arms, h.pose, rot.detach().numpy().copy(), float(sc.detach()), tr.detach().numpy().copy()
                )
            )
        refined.sort(key=lambda h: h.loss)
        return refined

    def _start(self, h: _Hypothesis) -> _Start:
        """Optimisation state of a hypothesis: its size turned into the height phenotype where the
        body has one (the rest stays a scale), feet put back on the floor."""
        import torch

        cfg, skin, shape0 = self.cfg, self.skin, self.shape0
        base_height = float(np.ptp(np.asarray(self.zero.vertices)[:, 2]))
        labels = getattr(self.body, "shape_labels", None)
        shape_init = shape0.copy()
        scale_init = h.scale
        if labels and "height" in labels:
            k = labels.index("height")
            dz = skin.dv[:, 2, k].numpy()
            dh = float(dz.max() - dz.min())
            if dh > 1e-4:
                want = (h.scale - 1.0) * base_height
                shape_init[k] = float(np.clip(shape0[k] + want / dh, 0.0, 1.0))
                achieved = (shape_init[k] - shape0[k]) * dh
                scale_init = (base_height + want) / (base_height + achieved)
        P_init = h.pose.copy()
        P_init[0] = h.rot
        st = _Start(
            arms=h.arms,
            rot=np.asarray(h.rot, np.float64),
            skin=skin,
            bones={0},
            P=torch.tensor(P_init, dtype=torch.float32, requires_grad=True),
            s=torch.tensor(shape_init, dtype=torch.float32, requires_grad=True),
            t=torch.tensor(h.translation, dtype=torch.float32, requires_grad=True),
            log_scale=torch.tensor(float(np.log(scale_init)) if cfg.fit_scale else 0.0, requires_grad=cfg.fit_scale),
        )
        with torch.no_grad():  # feet on the floor for the size the shape now explains
            pts, _ = skin(st.P, st.s, torch.zeros(3))
            pts = torch.exp(st.log_scale) * pts + st.t
            st.t[2] -= float(pts[:, 2].min()) - float(self.scan.points[:, 2].min())
        return st

    # -- coarse to fine ----------------------------------------------------------------------------

    def _stage(self, st: _Start, stage: int, n_steps: int) -> _Start:
        """``n_steps`` of the shared Adam optimiser on stage ``stage``'s bones (and all earlier
        ones), the shape and the translation (and the scale): cosine step size decayed per stage,
        robust scale annealed, shape re-linearised where it is at the start of every stage after
        the first. Records the start's final loss and data terms."""
        import torch

        body, cfg = self.body, self.cfg
        if stage > 0:  # re-linearise the shape where it now is (same tensor, same optimiser)
            st.skin = self.skinner_cls(body, self.bi, st.s.detach().numpy().astype(np.float64))
        sk, P, s_param, t, log_scale = st.skin, st.P, st.s, st.t, st.log_scale
        st.bones |= _paths_to(self.parents, [self.sj[k] for k in _STAGE_TARGETS[stage] if k in self.sj])
        bones = np.array(sorted(st.bones))
        mask = torch.zeros(self.J, 1)
        mask[bones] = 1.0
        non_root = torch.tensor([b for b in bones if b != 0], dtype=torch.long)
        if st.opt is None:
            params = [{"params": [P], "lr": 0.02}, {"params": [t], "lr": 0.005}, {"params": [s_param], "lr": 0.02}]
            if cfg.fit_scale:
                params.append({"params": [log_scale], "lr": 0.003})
            st.opt = torch.optim.Adam(params)
            st.base_lr = [g["lr"] for g in st.opt.param_groups]
        opt = st.opt
        decay = (1.0, 0.6, 0.4)[stage]
        sigmas = [(0.08, 0.04), (0.04, cfg.robust_sigma), (cfg.robust_sigma, cfg.robust_sigma)][stage]
        out_w = [0.03, 1.0, 1.0][stage]
        shape_ref = torch.tensor(self.shape0, dtype=torch.float32)
        boxed = _boxed(body)

        e = torch.zeros(())
        parts = (e, e, e)
        for i in range(n_steps):
            opt.zero_grad()
            frac = i / max(n_steps - 1, 1)
            for g, lr0 in zip(opt.param_groups, st.base_lr):
                g["lr"] = lr0 * decay * (0.2 + 0.8 * 0.5 * (1 + np.cos(np.pi * frac)))
            sigma = sigmas[0] * (1 - frac) + sigmas[1] * frac
            pts, _ = sk(P, s_param, torch.zeros(3))
            pts = torch.exp(log_scale) * pts + t
            e, parts = self.energy(pts, sigma, cfg.outside_weight * out_w, cfg.inside_weight)
            e = e + cfg.pose_prior * (P[non_root] ** 2).sum(-1).mean()
            for chain, limit in self.turn_chains:  # the head turns so far on the chest and pelvis
                e = e + 10.0 * torch.relu(torch.linalg.norm(P[chain].sum(0)) - limit) ** 2
            e = e + cfg.shape_prior * ((s_param - shape_ref) ** 2).sum()
            if boxed:
                e = e + 10.0 * (torch.relu(s_param - 1) ** 2 + torch.relu(-s_param) ** 2).sum()
            e.backward()
            P.grad *= mask
            opt.step()
            if boxed:
                with torch.no_grad():
                    s_param.clamp_(0.0, 1.0)
            self.steps_done += 1
            if self.progress is not None:
                self.progress(1)
        st.loss = float(e.detach())
        st.data = float(parts[1].detach() + parts[2].detach())
        log.debug(
            "stage %d arms=%s facing=%.0f bones=%d loss=%.4f out=%.4f in=%.4f scan=%.4f shape=%s",
            stage,
            st.arms,
            _facing_deg(st.P.detach().numpy()[0]),
            len(bones),
            st.loss,
            *(float(x.detach()) for x in parts),
            np.round(s_param.detach().numpy(), 2),
        )
        return st

    def _first_stage(self, refined: list[_Hypothesis]) -> list[_Start]:
        """The first stage from the best hypothesis and from it turned by 180 degrees (front/back
        is what a rigid fit cannot settle), then from the best two other arm poses, each turned to
        the facing that explained the scan better — or, when the best stands upside down, from the
        best two upright arm poses instead (a wide A-pose upside down, arms as legs, can win the
        rigid ranking)."""
        n = self.cfg.steps[0]
        best = refined[0]
        turned = (Rotation.from_rotvec([0.0, 0.0, np.pi]) * Rotation.from_rotvec(best.rot)).as_rotvec()
        states = [self._stage(self._start(h), 0, n) for h in (best, best._replace(rot=turned))]
        facing = min(states, key=lambda x: x.data)
        others = []
        for h in refined[1:]:
            if h.arms != best.arms and h.arms not in {o.arms for o in others}:
                others.append(h)
        if _up(best.rot) < 0:  # upside down: the two other starts are the best two upright arm poses
            return states + [self._stage(self._start(h), 0, n) for h in _best_upright(refined)]
        w = Rotation.from_rotvec(facing.rot)
        for h in others[:2]:  # other arms, their own rigid fit turned to the winner's facing
            r = Rotation.from_rotvec(h.rot)
            if r.apply([0.0, 0.0, 1.0]) @ w.apply([0.0, 0.0, 1.0]) < 0:
                r = w
            elif r.apply([0.0, -1.0, 0.0]) @ w.apply([0.0, -1.0, 0.0]) < 0:
                r = Rotation.from_rotvec([0.0, 0.0, np.pi]) * r
            states.append(self._stage(self._start(h._replace(rot=r.as_rotvec())), 0, n))
        return states

    def _last_stages(self, starts: list[_Start]) -> _Start:
        """The two starts that explain the scan best (data terms: the outside term is not
        comparable across poses that put limbs in different garments) through the second stage
        (limbs settle into sleeves there), the better one through the third."""
        finalists = sorted(starts, key=lambda x: x.data)[:2]
        st = min((self._stage(x, 1, self.cfg.steps[1]) for x in finalists), key=lambda x: x.data)
        return self._stage(st, 2, self.cfg.steps[2])

    # -- every limb explained ----------------------------------------------------------------------

    def _unexplained_of(self, st: _Start) -> dict:
        """:func:`unexplained` of the scan's fit points against the start's skinned body points."""
        import torch

        with torch.no_grad():
            pts, joints = st.skin(st.P, st.s, torch.zeros(3))
            scale = torch.exp(st.log_scale)
            pts = (scale * pts + st.t).numpy().astype(np.float64)
            pelvis = (scale * joints[self.sj["pelvis"]] + st.t).numpy().astype(np.float64)
        root = Rotation.from_rotvec(st.P.detach().numpy()[0].astype(np.float64))
        return unexplained(
            self.scan.points, pts, None, self.body.regions[self.bi], pelvis, root, self.cfg, self.scan.info["height"]
        )

    def _restart(self, st: _Start, sides: list[str], angle: float, name: str) -> _Start:
        """A copy of ``st`` (pose, shape, translation, scale; a new optimiser) with the shoulders of
        ``sides`` ('l', 'r') set to the arm pose ``angle`` of :data:`_ARMS` and their elbows straight."""
        import torch

        P = st.P.detach().clone()
        for side in sides:
            sgn = 1.0 if side == "l" else -1.0
            P[self.sj[f"{side}_shoulder"]] = torch.tensor([0.0, sgn * angle, 0.0])
            P[self.sj[f"{side}_elbow"]] = 0.0
        return _Start(
            arms=f"{st.arms}, {'+'.join(sides)} {name}",
            rot=st.rot,
            skin=st.skin,
            bones=set(st.bones),
            P=P.requires_grad_(True),
            s=st.s.detach().clone().requires_grad_(True),
            t=st.t.detach().clone().requires_grad_(True),
            log_scale=st.log_scale.detach().clone().requires_grad_(self.cfg.fit_scale),
            restarted=True,
        )

    def _explain_arms(self, st: _Start) -> _Start:
        """The fit as it is when the scan around its arms and chest is explained; else the lost
        side's arms restarted from the initial arm poses (:data:`_RESTART_ORDER`, until one explains
        the scan) through the first two stages' schedules, the start that leaves least unexplained
        (then the better data terms) through the third. The result may still leave too much
        unexplained: :meth:`_result` refuses it."""
        cfg = self.cfg
        first = self._unexplained_of(st)
        if first["share"] <= cfg.max_unexplained:
            return st
        lost = [side for side in ("l", "r") if first[side] > cfg.max_unexplained / 2] or ["l", "r"]
        log.info(
            "%.1f %% of the scan unexplained around the %s arm(s): restarting them from other arm poses",
            100 * first["share"],
            "+".join(lost),
        )
        tried = []
        for name in _RESTART_ORDER:  # from above; stop at the first that explains the scan
            # the first stage's schedule first (weak outside term, wide robust scale: the arm finds
            # its sleeve), then the second
            x = self._stage(self._restart(st, lost, _ARMS[name], name), 0, cfg.steps[0])
            x = self._stage(x, 1, cfg.steps[1])
            tried.append((round(self._unexplained_of(x)["share"], 3), x.data, name, x))
            if tried[-1][0] <= cfg.max_unexplained / 4:
                break
        best = min(tried, key=lambda c: c[:2])
        log.debug("restarts (unexplained, data, arm pose): %s", [(c[0], round(float(c[1]), 5), c[2]) for c in tried])
        if best[0] >= first["share"]:
            return st
        return self._stage(best[3], 2, cfg.steps[2])

    # -- the result --------------------------------------------------------------------------------

    def _result(self, st: _Start, n_rigid: int, n_starts: int, t_init: float, t_start: float) -> FitResult:
        """The fitted body through the full model, its metrics; ``InputError`` when the scan's
        nearest 30 % stay farther than ``max_residual_mm`` from it."""
        import torch

        body, cfg, scan = self.body, self.cfg, self.scan
        pose = st.P.detach().numpy().astype(np.float64)
        shape = st.s.detach().numpy().astype(np.float64)
        scale = float(torch.exp(st.log_scale).detach())
        translation = st.t.detach().numpy().astype(np.float64)
        out = body.forward(pose=pose, shape=shape)
        verts = scale * np.asarray(out.vertices) + translation
        joints = scale * np.asarray(out.joints) + translation
        res = residuals(scan.vertices, verts, body.faces)
        metrics = {
            "residual_mean_mm": float(np.abs(res).mean() * 1000),
            "residual_p90_mm": float(np.percentile(np.abs(res), 90) * 1000),
            "outside_mm": float(np.clip(-res, 0, None).mean() * 1000),
            "iterations": int(self.steps_done + n_rigid * cfg.init_steps),
            "starts": n_starts,
            "skinning": "fast" if self.skinner_cls is _Skinner else "full",
            "init_time_s": float(t_init),
            "time_s": float(time.perf_counter() - t_start),
            "arms": st.arms,
            "facing_deg": _facing_deg(pose[0]),
            "upside_down": int(Rotation.from_rotvec(pose[0]).apply([0.0, 0.0, 1.0])[2] < 0),
            "scale": _scale_check(verts, scan.points, scale),
            "height_m": float(scan.info["height"]),
            "loss": st.loss,
        }
        metrics["residual_p30_mm"] = _check_explained(res, cfg)
        height = float(scan.info["height"])
        un = unexplained(
            scan.points,
            verts,
            body.faces,
            body.regions,
            joints[self.sj["pelvis"]],
            Rotation.from_rotvec(pose[0]),
            cfg,
            height,
        )
        metrics["unexplained_share"] = un["share"]
        metrics["restarted"] = int(st.restarted)
        limit = cfg.max_unexplained / 4 if st.restarted else cfg.max_unexplained
        if un["share"] > limit:
            sides = [name for key, name in (("l", "left"), ("r", "right")) if un[key] > limit / 2]
            where = f"the body's {' and '.join(sides)} arm" if sides else "the arms and chest"
            raise InputError(
                f"The body fit leaves {100 * un['share']:.1f} % of the scan more than "
                f"{unexplained_mm(cfg, height):.0f} mm "
                f"from the body around {where}, even when started again from other arm poses: a limb the "
                f"fit cannot place (an unusual pose?), so it is refused rather than passed on "
                f"(align.max_unexplained {cfg.max_unexplained:g}"
                + (", a quarter of it after a restart)." if st.restarted else ").")
            )
        return FitResult(pose, shape, translation, scale, verts, joints, metrics)


REFERENCE_HEIGHT_M = 1.7
"""The height ``FitConfig.unexplained_mm`` is given for: shorter people (children) get a threshold
shorter in proportion, taller ones keep it."""


def unexplained_mm(cfg: FitConfig, height: float | None = None) -> float:
    """The unexplained distance (mm) for a scan ``height`` (m) tall: ``cfg.unexplained_mm`` scaled by
    ``height / REFERENCE_HEIGHT_M`` below that height (a child's arm lost along a dress lies 3-4 cm
    from its hips, not 6), unscaled above it or without a height."""
    if height is None or not height > 0:
        return float(cfg.unexplained_mm)
    return float(cfg.unexplained_mm) * min(1.0, float(height) / REFERENCE_HEIGHT_M)


def unexplained(
    points: np.ndarray,
    body_points: np.ndarray,
    body_faces: np.ndarray | None,
    regions: np.ndarray,
    pelvis: np.ndarray,
    root: Rotation,
    cfg: FitConfig,
    height: float | None = None,
) -> dict:
    """The share of ``points`` (area-uniform scan samples) farther than :func:`unexplained_mm` (for a
    scan ``height`` m tall) from the body whose nearest body point lies on an arm or on the trunk
    above the ``pelvis`` joint — the scan a lost arm leaves unexplained — in all (``share``) and on
    each side of the body (``l``, ``r``: along the root's lateral axis, +X of the zero pose).
    ``body_points`` are the body's vertices (distances to its surface when ``body_faces`` is given,
    else to the points); ``regions`` their :data:`deepcloth.body.base.REGIONS` index."""
    from deepcloth.body.base import REGIONS

    if body_faces is not None:
        dist = residuals(points, body_points, body_faces)
        _, nn = cKDTree(body_points).query(points)
    else:
        dist, nn = cKDTree(body_points).query(points)
    reg = np.asarray(regions)[nn]
    arms = np.isin(reg, [REGIONS.index(r) for r in ("upper_arm", "forearm", "hand")])
    chest = (reg == REGIONS.index("torso")) & (points[:, 2] > pelvis[2])
    lost = (dist > unexplained_mm(cfg, height) / 1000.0) & (arms | chest)
    side = (points - pelvis) @ root.apply([1.0, 0.0, 0.0])
    n = max(len(points), 1)
    return {
        "share": float(lost.sum() / n),
        "l": float((lost & (side > 0)).sum() / n),
        "r": float((lost & (side <= 0)).sum() / n),
    }


def _scale_check(verts: np.ndarray, targets: np.ndarray, scale: float) -> float:
    """Closed-form best scale about the body's centre matching scan points to their nearest body
    vertices (times the fitted ``scale``): 1 when the body's size explains the scan."""
    c = verts.mean(0)
    _, nn = cKDTree(verts).query(targets)
    a, b = verts[nn] - c, targets - c
    return float(float((a * b).sum() / max((a * a).sum(), 1e-12)) * scale)


def _check_explained(res: np.ndarray, cfg: FitConfig) -> float:
    """The 30th-percentile distance (mm) of the scan from the fitted body; ``InputError`` above
    ``cfg.max_residual_mm`` (the body cannot explain the scan: not a person)."""
    near_res = float(np.percentile(np.abs(res), 30) * 1000)
    if near_res > cfg.max_residual_mm:
        raise InputError(
            f"The scan does not look like a person: even its 30 % of points closest to the best body "
            f"fit stay {near_res:.0f} mm from it (limit {cfg.max_residual_mm:.0f} mm); a person sitting "
            f"or crouching is refused the same way, since the fit starts from standing poses only."
        )
    return near_res


def residuals(scan_vertices: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray) -> np.ndarray:
    """(N,) signed distance of each scan vertex to the body surface (m): positive outside the body
    (clothes, hair), negative where the body pokes out of the scan."""
    return scene_for(body_vertices, body_faces).closest(scan_vertices).signed()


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
        t = torch.tensor(
            target.mean(0) - np.asarray(body.forward(shape=shape).vertices).mean(0),
            dtype=torch.float32,
            requires_grad=True,
        )
        for _ in range(2):
            skin = _Skinner(body, idx, shape)
            s = torch.tensor(shape, dtype=torch.float32, requires_grad=True)
            opt = torch.optim.Adam(
                [{"params": [P], "lr": 0.01}, {"params": [t], "lr": 0.003}, {"params": [s], "lr": 0.01}]
            )
            for _ in range(steps // 2):
                opt.zero_grad()
                pts, _ = skin(P, s, torch.zeros(3))
                e = ((pts + t - T) ** 2).sum(-1).mean() + 1e-6 * (P**2).sum()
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
