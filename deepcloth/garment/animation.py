"""T-pose garments animated on a fitted body by a motion — the ``lbs`` method (the paper's
non-learned baseline): the clip starts from the scan's fitted pose (``start_from_pose``), every
garment is skinned with weights from the body under it (diffused over the garment, more for
skirts and dresses), then collisions with the posed body are resolved frame by frame
(``deepcloth.garment.collision``)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from deepcloth.body.motion import Motion, load_motion, start_from_pose
from deepcloth.errors import InputError
from deepcloth.garment.collision import CollisionConfig, CollisionStats, resolve_sequence
from deepcloth.garment.skinning import garment_weights, skin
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
    """name → (T, N, 3) the garment straight from skinning (before resolving)."""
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
    floor = float(np.min(fit.vertices[:, 2]))
    m = start_from_pose(m, np.asarray(fit.pose), np.asarray(fit.translation), floor, blend_seconds)
    if frames > 0:
        m = m.slice(0, min(frames, m.num_frames))
    return m


def weight_radius(kind: str, radius: float, loose_radius: float) -> float:
    """The diffusion radius of a garment type's skinning weights (skirts and dresses: the loose one)."""
    return loose_radius if garment_type(kind) in (GarmentType.SKIRT, GarmentType.DRESS) else radius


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
    result: dict[str, np.ndarray] = {}
    skinned: dict[str, np.ndarray] = {}
    stats: dict[str, list[CollisionStats]] = {}
    timings.update(weights=0.0, skinning=0.0, collision=0.0)
    for g in garments:
        t = time.perf_counter()
        r = weight_radius(g.garment_type, weight_smoothing, loose_weight_smoothing)
        w = garment_weights(g.vertices, g.faces, tbv, body.faces, body.skin_weights, r)
        timings["weights"] += time.perf_counter() - t
        t = time.perf_counter()
        frames = skin(g.vertices, w, sk)
        timings["skinning"] += time.perf_counter() - t
        skinned[g.name] = frames
        t = time.perf_counter()
        if resolve:
            result[g.name], stats[g.name] = resolve_sequence(
                frames, g.faces, body_frames, body.faces, collision, progress
            )
        else:
            result[g.name], stats[g.name] = frames, []
        timings["collision"] += time.perf_counter() - t
    return Animation(
        fps=float(motion.fps),
        body_faces=np.asarray(body.faces),
        body=body_frames,
        garments=result,
        skinned=skinned,
        stats=stats,
        timings=timings,
        motion=motion,
    )
