"""T-pose garments animated on a fitted body by a motion — the ``lbs`` method (the paper's
non-learned baseline): the clip starts from the scan's fitted pose (``start_from_pose``), every
garment is skinned with weights from the body under it (diffused over the garment, more for
skirts and dresses), then collisions with the posed body are resolved frame by frame
(``deepcloth.garment.collision``)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from deepcloth.body.motion import Motion, load_motion, start_from_pose
from deepcloth.errors import InputError
from deepcloth.garment.collision import CollisionConfig, CollisionStats, resolve_outfit
from deepcloth.garment.skinning import garment_weights, skin, smooth_weights
from deepcloth.garment.types import GarmentType, garment_type


@dataclass
class TposeGarment:
    """A garment in the T-pose of the fitted shape, with its one fixed topology."""

    name: str
    garment_type: str
    vertices: np.ndarray
    faces: np.ndarray


@dataclass
class Animation:
    """Per-frame positions of the body and of every garment (pipeline frame, metres)."""

    fps: float
    body_faces: np.ndarray
    body: np.ndarray
    """(T, V, 3) the posed body."""
    garments: dict[str, np.ndarray]
    """name → (T, N, 3) the garment after collision resolving."""
    skinned: dict[str, np.ndarray]
    """name → (T, N, 3) the garment before collision resolving (straight from skinning, or from
    AnimNet with the ``animnet`` method)."""
    stats: dict[str, list[CollisionStats]]
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per part: motion, body, weights, skinning, collision."""
    motion: Motion | None = None


def scan_motion(
    spec: str,
    body,
    fit,
    *,
    fps: float = 30.0,
    seconds: float | None = 3.0,
    start_seconds: float = 0.0,
    blend_seconds: float = 0.5,
    frames: int = 0,
) -> Motion:
    """A clip (name or file, ``load_motion``) that starts at the scan's fitted pose and position:
    ``seconds`` of it from ``start_seconds`` after a blend of ``blend_seconds`` from the fit, cut to
    ``frames`` frames when that is > 0."""
    m = load_motion(spec, body, fit.shape, fps=fps, seconds=seconds, start_seconds=start_seconds, blend_seconds=0.0)
    if m.num_frames == 0:
        raise InputError(f"The motion {spec!r} has no frames.")
    if not (np.isfinite(m.pose).all() and np.isfinite(m.translation).all()):
        raise InputError(f"The motion {spec!r} has non-finite joint angles or positions.")
    s = float(fit.scale)
    if s != 1.0:  # a scaled fit: the clip's root heights and steps scale with the body
        m = replace(m, translation=m.translation * s, floor_z=m.floor_z * s)
    floor = float(np.min(fit.vertices[:, 2]))
    m = start_from_pose(m, np.asarray(fit.pose), np.asarray(fit.translation), floor, blend_seconds)
    if frames > 0:
        m = m.slice(0, min(frames, m.num_frames))
    return m


def weight_radius(kind: str, radius: float, loose_radius: float) -> float:
    """The diffusion radius of a garment type's skinning weights (skirts and dresses: the loose one)."""
    return loose_radius if garment_type(kind) in (GarmentType.SKIRT, GarmentType.DRESS) else radius


LOOSE_BELOW_HIPS = 0.10
"""A dress takes its loose weights from this far (m) below the hip joints down; above the pelvis
its bodice keeps the tight ones (a smooth ramp between)."""


def garment_weights_for(g: TposeGarment, body, tbv: np.ndarray, radius: float, loose_radius: float, shape=None):
    """Skinning weights of a T-pose garment: the body's, diffused over ``radius`` metres of the
    garment; a skirt's over ``loose_radius`` (it follows both legs instead of tearing between
    them); a dress's blend from the tight weights on the bodice to the loose ones on the skirt,
    by height (a ramp from the root joint down to ``LOOSE_BELOW_HIPS`` below the hip joints)."""
    kind = garment_type(g.garment_type)
    if kind is GarmentType.DRESS:
        from deepcloth.body.base import tpose_joints

        tight = garment_weights(g.vertices, g.faces, tbv, body.faces, body.skin_weights, radius)
        loose = smooth_weights(tight, g.vertices, g.faces, loose_radius)
        sj = body.semantic_joints()
        j = tpose_joints(body, shape)
        top = j[sj["pelvis"], 2]
        bottom = 0.5 * (j[sj["l_hip"], 2] + j[sj["r_hip"], 2]) - LOOSE_BELOW_HIPS
        a = np.clip((top - g.vertices[:, 2]) / max(top - bottom, 1e-3), 0.0, 1.0)
        a = a * a * (3 - 2 * a)
        return (1 - a)[:, None] * tight + a[:, None] * loose
    r = weight_radius(kind.value, radius, loose_radius)
    return garment_weights(g.vertices, g.faces, tbv, body.faces, body.skin_weights, r)


def animate_lbs(
    garments: list[TposeGarment],
    body,
    fit,
    motion: Motion,
    *,
    weight_smoothing: float = 0.03,
    loose_weight_smoothing: float = 0.15,
    collision: CollisionConfig = CollisionConfig(),
    resolve: bool = True,
    progress=None,
) -> Animation:
    """Skin every garment over ``motion`` on the fitted body (its shape and scale) and resolve
    collisions frame by frame. ``progress(n)`` is called per resolved frame and garment."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    shape = np.asarray(fit.shape, dtype=np.float64)
    s = float(fit.scale)
    out = body.forward(motion.pose, shape)
    sk = np.array(out.skinning, dtype=np.float64)
    sk[..., :3, :] *= s
    sk[..., :3, 3] += motion.translation[:, None, :]
    body_frames = s * np.asarray(out.vertices) + motion.translation[:, None, :]
    timings["body"] = time.perf_counter() - t0
    tbv = body.tpose_vertices(shape)
    skinned: dict[str, np.ndarray] = {}
    timings.update(weights=0.0, skinning=0.0, collision=0.0)
    for g in garments:
        t = time.perf_counter()
        w = garment_weights_for(g, body, tbv, weight_smoothing, loose_weight_smoothing, shape)
        timings["weights"] += time.perf_counter() - t
        t = time.perf_counter()
        skinned[g.name] = skin(g.vertices, w, sk)
        timings["skinning"] += time.perf_counter() - t
    return _resolved(garments, skinned, body_frames, body, motion, collision, resolve, progress, timings)


def _resolved(garments, before, body_frames, body, motion, collision, resolve, progress, timings) -> Animation:
    """Resolve every garment's frames ``before`` (name → (T, N, 3)) against the posed body, one
    posed-body scene per frame serving every garment, and gather the ``Animation``."""
    t = time.perf_counter()
    result: dict[str, np.ndarray] = {}
    stats: dict[str, list[CollisionStats]] = {}
    if resolve:
        done = resolve_outfit(
            [(before[g.name], g.faces) for g in garments], body_frames, body.faces, collision, progress
        )
        for g, (frames, st) in zip(garments, done):
            result[g.name], stats[g.name] = frames, st
    else:
        for g in garments:
            result[g.name], stats[g.name] = before[g.name], []
    timings["collision"] = timings.get("collision", 0.0) + time.perf_counter() - t
    return Animation(
        fps=float(motion.fps),
        body_faces=np.asarray(body.faces),
        body=body_frames,
        garments=result,
        skinned=before,
        stats=stats,
        timings=timings,
        motion=motion,
    )


@dataclass
class SkinnedMaps:
    """A garment's maps decoded into their one fixed mesh and skinned over a motion: what AnimNet
    reads (the skinned shift maps, the posed body's maps) and what its output decodes onto."""

    faces: np.ndarray
    """(M, 3) the decoded mesh's triangles (the encode stage's topology)."""
    tpose_vertices: np.ndarray
    """(N, 3) the decoded T-pose garment."""
    texel_vertex: np.ndarray
    """(R*R,) the vertex of each masked texel (``MapMesh.texel_vertices``)."""
    skinned: np.ndarray
    """(T, N, 3) the decoded garment skinned with the body's weights (no collision resolving)."""
    skinned_shift: np.ndarray
    """(T, R, R, 3) the skinned garment read back into shift maps."""
    body_maps: np.ndarray
    """(T, 6, R, R) float32 the posed body on the body atlas (``garment.tensors.body_arrays``)."""
    root: np.ndarray
    """(T, 3) the posed root joint."""
    body_vertices: np.ndarray
    """(T, V, 3) the posed body."""


def skin_maps(
    maps,
    body,
    shape: np.ndarray,
    pose: np.ndarray,
    translation: np.ndarray,
    *,
    weight_smoothing: float = 0.03,
    loose_weight_smoothing: float = 0.15,
) -> SkinnedMaps:
    """Decode ``maps`` into their mesh on the T-posed body ``shape``, skin it over ``pose`` (T, J, 3)
    and root ``translation`` (T, 3) with the weights ``animate_lbs`` uses, and read the skinned
    frames back into shift maps; also the posed body's maps at the maps' resolution."""
    from dataclasses import replace as dc_replace

    from deepcloth.garment.config import DEFAULT_REPRESENTATION
    from deepcloth.garment.maps import vertex_shift_maps
    from deepcloth.garment.mesh_from_map import map_mesh, maps_to_arrays
    from deepcloth.garment.tensors import body_arrays

    shape = np.asarray(shape, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    faces, tv, _ = maps_to_arrays(maps, body, shape)
    texel_vertex = map_mesh(maps, body).texel_vertices()
    tbv = body.tpose_vertices(shape)
    g = TposeGarment("garment", maps.garment_type, tv, faces)
    w = garment_weights_for(g, body, tbv, weight_smoothing, loose_weight_smoothing, shape)
    out = body.forward(pose, shape, translation)
    skinned = skin(tv, w, np.asarray(out.skinning, dtype=np.float64))
    shift = vertex_shift_maps(maps, texel_vertex, skinned, body, out)
    root = np.asarray(out.joints, dtype=np.float64)[:, 0, :]
    rep = dc_replace(DEFAULT_REPRESENTATION, resolution=maps.resolution)
    return SkinnedMaps(
        faces=faces,
        tpose_vertices=tv,
        texel_vertex=texel_vertex,
        skinned=skinned,
        skinned_shift=shift,
        body_maps=body_arrays(body, out.vertices, root, rep),
        root=root,
        body_vertices=np.asarray(out.vertices, dtype=np.float64),
    )


def blend_in(frames: int, blend_frames: int) -> np.ndarray:
    """(T,) weight of AnimNet's correction per frame: 0 at frame 0 (the scan's pose), rising
    smoothly to 1 at the end of the blend into the clip (``Motion.rest_frames``)."""
    n = max(int(blend_frames), 1)
    a = np.clip(np.arange(frames) / n, 0.0, 1.0)
    return a * a * (3 - 2 * a)


def animate_animnet(
    garments: list[TposeGarment],
    maps: list,
    body,
    fit,
    motion: Motion,
    networks: dict,
    *,
    weight_smoothing: float = 0.03,
    loose_weight_smoothing: float = 0.15,
    collision: CollisionConfig = CollisionConfig(),
    resolve: bool = True,
    batch: int = 16,
    progress=None,
) -> Animation:
    """The ``animnet`` method: every garment (decoded from its ``maps``, so it has their mesh's
    vertices) is skinned as ``animate_lbs`` does, AnimNet (``networks[layout]``, from
    ``nets.animnet.load``) corrects the skinned shift maps frame by frame (the correction fading in
    over the blend from the scan's pose, ``blend_in``), the corrected maps are decoded onto the same
    mesh (one topology for every frame) and collisions are resolved. The fit's scale is applied
    after the network, which works on the unscaled body."""
    from deepcloth.garment.mesh_from_map import maps_to_arrays
    from deepcloth.garment.tensors import maps_arrays, shift_to_tensor, tensor_to_shift
    from deepcloth.nets.animnet import Predictor, sequence_inputs

    predictors: dict = {}

    timings: dict[str, float] = dict(body=0.0, weights=0.0, skinning=0.0, network=0.0, decoding=0.0, collision=0.0)
    shape = np.asarray(fit.shape, dtype=np.float64)
    s = float(fit.scale)
    trans = np.asarray(motion.translation, dtype=np.float64) / s
    t0 = time.perf_counter()
    out = body.forward(motion.pose, shape)
    body_frames = s * np.asarray(out.vertices) + motion.translation[:, None, :]
    timings["body"] = time.perf_counter() - t0
    before: dict[str, np.ndarray] = {}
    for g, m in zip(garments, maps):
        net = networks.get(m.layout)
        if net is None:
            raise InputError(f"There is no AnimNet for the {m.layout} layout of the {g.name} garment.")
        if net.cfg.resolution != m.resolution:
            raise InputError(
                f"AnimNet for {m.layout} is trained at R{net.cfg.resolution}, the {g.name} maps are R{m.resolution}."
            )
        t = time.perf_counter()
        sk = skin_maps(
            m,
            body,
            shape,
            motion.pose,
            trans,
            weight_smoothing=weight_smoothing,
            loose_weight_smoothing=loose_weight_smoothing,
        )
        timings["skinning"] += time.perf_counter() - t
        if len(sk.tpose_vertices) != len(g.vertices):
            raise InputError(
                f"The {g.name} garment has {len(g.vertices)} vertices, its maps decode to {len(sk.tpose_vertices)}: "
                "AnimNet needs the garment its maps decode to (encode's or edit's output)."
            )
        t = time.perf_counter()
        if m.layout not in predictors:  # the ONNX export, once per network (not a per-frame cost)
            predictors[m.layout] = Predictor(net)
            timings["network_setup"] = timings.get("network_setup", 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        a = maps_arrays(m)
        x = sequence_inputs(
            a["tpose"],
            a["field"],
            a["mask"],
            sk.body_maps,
            sk.root,
            shift_to_tensor(sk.skinned_shift).numpy(),
            motion.fps,
            net.cfg.dynamics,
        )
        run = predictors[m.layout]
        shifts = np.concatenate([run(x[k : k + batch]) for k in range(0, len(x), batch)])
        # the clip starts at the scan's pose, where skinning reproduces the scanned garment: the
        # network's correction fades in over the blend into the clip
        w = blend_in(len(shifts), motion.rest_frames)[:, None, None, None]
        skinned_t = x[:, net.skinned_channels()]
        shifts = skinned_t + w * (shifts - skinned_t)
        timings["network"] += time.perf_counter() - t
        t = time.perf_counter()
        _, v, _ = maps_to_arrays(
            m,
            body,
            shape,
            motion.pose,
            trans,
            shift=tensor_to_shift(shifts),
            body_vertices=sk.body_vertices,
        )
        timings["decoding"] += time.perf_counter() - t
        before[g.name] = s * v  # "before resolving" is the network's output here
    return _resolved(garments, before, body_frames, body, motion, collision, resolve, progress, timings)
