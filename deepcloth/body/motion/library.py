"""The built-in motion library: procedural clips (coverage of poses real clips rarely reach), the
real clips committed under ``deepcloth/data/motions`` by name, and ``load_motion``, which turns a
name or a file into a ready-to-simulate clip (retargeted, resampled, trimmed, blended from rest).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from deepcloth.body.motion.clips import (
    Motion,
    arm_clearance,
    blend_from_rest,
    bone_index,
    loop_clip,
    resample,
    trim,
)
from deepcloth.body.motion.readers import read_clip
from deepcloth.body.motion.retargeting import finish_motion, retarget
from deepcloth.errors import InputError, MissingInputError

# ------------------------------------------------------------------------------------------------
# Procedural clips (world-axis rotations in the T-pose frame, applied bone by bone)


PROCEDURAL_SECONDS = 4.0
"""Length of one cycle of a procedural clip."""

PROCEDURAL = ("arm_raise", "arms_forward", "squat", "torso_twist", "leg_raise")
"""Names of the procedural clips (coverage of poses real clips rarely reach)."""


def procedural(
    name: str, body, shape: np.ndarray | None = None, fps: float = 30.0, seconds: float = 4.0, amplitude: float = 1.0
) -> Motion:
    """A procedural clip on ``body``'s CMU-named rig: 'arm_raise' (arms down to the sides then up),
    'arms_forward' (arms swing to the front), 'squat', 'torso_twist', 'leg_raise' (alternating
    forward leg raises). ``amplitude`` scales the joint angles."""
    if name not in PROCEDURAL:
        raise InputError(f"Unknown procedural clip {name!r}; choose one of {', '.join(PROCEDURAL)}.")
    n = max(2, int(round(seconds * fps)) + 1)
    t = np.arange(n) / fps
    j = len(body.bone_names)
    a = float(amplitude)
    local = {}  # bone → (T, 3) world-axis rotation vector applied at that bone

    def rot(axis, ang):
        return np.outer(np.radians(ang), axis)

    bi = lambda nm: bone_index(body, nm)  # noqa: E731
    X, Y, Z = np.eye(3)
    if name == "arm_raise":
        phase = np.sin(2 * np.pi * t / seconds) ** 2  # 0 → 1 → 0 twice
        lift = np.where(t < seconds / 2, -75 * a * phase, 60 * a * phase)
        local[bi("LeftArm")] = rot(Y, -lift)  # +X arm: rotation about -Y lifts it
        local[bi("RightArm")] = rot(Y, lift)
        local[bi("LeftForeArm")] = rot(Z, -20 * a * np.abs(np.sin(np.pi * t / seconds)))
        local[bi("RightForeArm")] = rot(Z, 20 * a * np.abs(np.sin(np.pi * t / seconds)))
    elif name == "arms_forward":
        ang = 80 * a * np.sin(np.pi * t / seconds * 2) ** 2
        local[bi("LeftArm")] = rot(Z, -ang) + rot(Y, 30 * a * np.sin(np.pi * t / seconds) ** 2)
        local[bi("RightArm")] = rot(Z, ang) + rot(Y, -30 * a * np.sin(np.pi * t / seconds) ** 2)
        local[bi("LeftForeArm")] = rot(Z, -40 * a * np.sin(np.pi * t / seconds * 2) ** 2)
        local[bi("RightForeArm")] = rot(Z, 40 * a * np.sin(np.pi * t / seconds * 2) ** 2)
    elif name == "squat":
        d = np.sin(np.pi * t / seconds * 2) ** 2  # two squats
        local[bi("LeftUpLeg")] = rot(X, -95 * a * d)
        local[bi("RightUpLeg")] = rot(X, -95 * a * d)
        local[bi("LeftLeg")] = rot(X, 110 * a * d)
        local[bi("RightLeg")] = rot(X, 110 * a * d)
        local[bi("LeftFoot")] = rot(X, -20 * a * d)
        local[bi("RightFoot")] = rot(X, -20 * a * d)
        local[bi("LowerBack")] = rot(X, 35 * a * d)
        local[bi("LeftArm")] = rot(Z, -60 * a * d)
        local[bi("RightArm")] = rot(Z, 60 * a * d)
    elif name == "torso_twist":
        ang = 35 * a * np.sin(2 * np.pi * t / seconds)
        local[bi("LowerBack")] = rot(Z, ang * 0.4)
        local[bi("Spine")] = rot(Z, ang * 0.3)
        local[bi("Spine1")] = rot(Z, ang * 0.3)
        drop = 50 * a * np.sin(np.pi * t / seconds) ** 2
        local[bi("LeftArm")] = rot(Y, drop)
        local[bi("RightArm")] = rot(Y, -drop)
    elif name == "leg_raise":
        half = t < seconds / 2
        lift = 70 * a * np.sin(2 * np.pi * t / seconds) ** 2
        local[bi("LeftUpLeg")] = rot(X, -lift * half)
        local[bi("RightUpLeg")] = rot(X, -lift * (~half))
        local[bi("LeftLeg")] = rot(X, 60 * a * np.sin(2 * np.pi * t / seconds) ** 2 * half)
        local[bi("RightLeg")] = rot(X, 60 * a * np.sin(2 * np.pi * t / seconds) ** 2 * (~half))
        local[bi("LeftArm")] = rot(Y, 60 * a * np.ones_like(t) * np.sin(np.pi * np.minimum(t / 0.8, 0.5)))
        local[bi("RightArm")] = rot(Y, -60 * a * np.ones_like(t) * np.sin(np.pi * np.minimum(t / 0.8, 0.5)))
    parents = np.asarray(body.bone_parents)
    deltas = np.zeros((n, j, 3, 3))
    for k in range(j):
        e = Rotation.from_rotvec(local[k]).as_matrix() if k in local else np.tile(np.eye(3), (n, 1, 1))
        deltas[:, k] = e if parents[k] < 0 else deltas[:, parents[k]] @ e
    root = np.zeros((n, 3))
    return finish_motion(body, shape, name, fps, deltas, root, dict(source="procedural", amplitude=a), ground="frame")


# ------------------------------------------------------------------------------------------------
# Built-in clips (committed under deepcloth/data/motions)

MOTIONS_DIR = Path(__file__).resolve().parents[2] / "data" / "motions"


def builtin_clips() -> dict[str, Path]:
    """Built-in real clips by name (file stem), e.g. 'cmu_131_01', 'deepmimic_walk'."""
    out = {}
    if MOTIONS_DIR.is_dir():
        for p in sorted(MOTIONS_DIR.iterdir()):
            if p.suffix == ".bvh" or (p.suffix == ".txt" and p.stem.startswith("humanoid3d_")):
                key = ("deepmimic_" + p.stem.replace("humanoid3d_", "")) if p.suffix == ".txt" else "cmu_" + p.stem
                out[key] = p
    return out


def motion_names() -> list[str]:
    """Every clip name ``load_motion`` accepts besides file paths."""
    return sorted(builtin_clips()) + [f"procedural:{n}" for n in PROCEDURAL]


def resolve_motion_name(spec: str) -> str:
    """A clip name as ``load_motion`` takes it: a full name (``deepmimic_walk``), a file path, or a
    short name that ends exactly one full name (``walk`` → ``deepmimic_walk``, ``squat`` →
    ``procedural:squat``); anything else is a MissingInputError that lists every name."""
    names = motion_names()
    if spec in names or Path(spec).is_file():
        return spec
    hits = [n for n in names if n.endswith(f"_{spec}") or n.endswith(f":{spec}")]
    if len(hits) == 1:
        return hits[0]
    if len(hits) > 1:
        raise MissingInputError(f"The motion name {spec!r} is ambiguous: {', '.join(hits)}.")
    raise MissingInputError(
        f"No motion {spec!r}: give a .bvh, DeepMimic .txt or pose .npz file, or one of {', '.join(names)}."
    )


POSE_FILE_KEYS = ("pose", "translation")
"""Arrays of a pose file (``.npz``): ``pose`` (T, J, 3) axis-angle per bone of the body adapter
(relative to its T-pose, ``Motion.pose``), ``translation`` (T, 3) root positions (m, Z up); an
optional scalar ``fps`` (default 30)."""


def read_pose_file(path: str | Path, body) -> Motion:
    """A motion stored as per-frame poses of ``body`` (see ``POSE_FILE_KEYS``), validated."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in POSE_FILE_KEYS if k not in z.files]
            if missing:
                raise InputError(f"The pose file {path} lacks {', '.join(missing)} (it needs pose and translation).")
            pose = np.asarray(z["pose"], dtype=np.float64)
            trans = np.asarray(z["translation"], dtype=np.float64)
            fps = float(z["fps"]) if "fps" in z.files else 30.0
    except (OSError, ValueError, EOFError) as err:
        raise InputError(f"Cannot read the pose file {path}: {err}.") from None
    j = len(body.bone_names)
    if pose.ndim != 3 or pose.shape[1:] != (j, 3) or trans.shape != (len(pose), 3):
        raise InputError(
            f"The pose file {path} has pose {pose.shape} and translation {trans.shape}; "
            f"this body needs (T, {j}, 3) and (T, 3)."
        )
    if len(pose) == 0:
        raise InputError(f"The pose file {path} has no frames.")
    if not (np.isfinite(pose).all() and np.isfinite(trans).all() and np.isfinite(fps) and fps > 0):
        raise InputError(f"The pose file {path} holds non-finite values or a non-positive fps.")
    return Motion(
        name=path.stem,
        fps=fps,
        pose=pose,
        translation=trans - np.array([trans[0, 0], trans[0, 1], 0.0]),
        bone_names=list(body.bone_names),
        floor_z=float(body.tpose_vertices()[:, 2].min()),
        meta={"source": "pose file"},
    )


def blend_root_accel(motion: Motion) -> float:
    """The largest horizontal acceleration (m/s²) of the root over a motion's rest and blend frames
    (``Motion.rest_frames``), from second differences of its translation."""
    n = min(motion.num_frames, motion.rest_frames + 2)
    if n < 3:
        return 0.0
    xy = motion.translation[:n, :2]
    return float(np.linalg.norm(np.diff(xy, 2, axis=0), axis=1).max() * motion.fps**2)


def blend_seconds_for(
    motion: Motion, start_seconds: float, seconds: float, max_accel: float, hold_seconds: float = 0.0
) -> float:
    """The shortest blend from rest, from ``seconds`` up in steps of 0.25 s to 2 s, with which the
    root's horizontal acceleration into the clip (``blend_root_accel`` of ``blend_from_rest``) stays
    under ``max_accel`` m/s², or under the clip's own largest one over the same stretch when that is
    higher (a run's strides accelerate the root too); 2 s when none does. ``motion`` is the whole
    clip, before trimming."""
    if max_accel <= 0:
        return seconds
    for b in np.arange(seconds, 2.0 + 1e-9, 0.25):
        lead = b / 2
        start = max(0.0, min(start_seconds, motion.duration - lead - 0.2))
        part = trim(motion, lead + 0.2, start)
        m = blend_from_rest(part, float(b), hold_seconds)
        own = blend_root_accel(replace(part, rest_frames=part.num_frames))
        if blend_root_accel(m) <= max(max_accel, own):
            return float(b)
    return 2.0


def load_motion(
    spec: str,
    body,
    shape: np.ndarray | None = None,
    fps: float = 30.0,
    seconds: float | None = None,
    start_seconds: float = 0.0,
    blend_seconds: float = 0.5,
    hold_seconds: float = 0.0,
    amplitude: float = 1.0,
    clearance: float | None = None,
    max_blend_accel: float | None = None,
) -> Motion:
    """A ready-to-simulate clip: a built-in name, ``procedural:NAME`` or a file path; retargeted,
    resampled to ``fps``, trimmed and blended from the rest pose (``blend_seconds`` 0: no blend).
    The excerpt is ``blend_seconds / 2 + seconds`` of the clip from ``start_seconds``: the blend
    plays its first half-blend while easing in (``blend_from_rest``), ``seconds`` follow at speed.
    ``max_blend_accel`` (m/s²) lengthens the blend into a fast clip (``blend_seconds_for``)."""
    spec = resolve_motion_name(spec)
    if spec.startswith("procedural:"):
        # generated at their natural pace (one 4 s cycle), then cut like a real clip
        m = procedural(spec.split(":", 1)[1], body, shape, fps=fps, seconds=PROCEDURAL_SECONDS, amplitude=amplitude)
    else:
        clips = builtin_clips()
        path = clips.get(spec, Path(spec))
        if path.suffix.lower() == ".npz":
            m = resample(read_pose_file(path, body), fps)
        else:
            longest = 2.0 if max_blend_accel else max(blend_seconds, 1.0 / fps)
            clip = loop_clip(read_clip(path), start_seconds + (seconds or 0.0) + longest / 2)
            m = resample(retarget(clip, body, shape), fps)
    if max_blend_accel and blend_seconds > 0:
        blend_seconds = blend_seconds_for(m, start_seconds, blend_seconds, max_blend_accel, hold_seconds)
    blend = max(blend_seconds, 1.0 / fps) if (blend_seconds > 0 or hold_seconds > 0) else 0.0
    lead = blend / 2  # the blend plays the clip's first half-blend (``blend_from_rest``)
    if seconds is not None or start_seconds:
        # a clip too short for the excerpt starts earlier (never before its first frame)
        span = None if seconds is None else seconds + lead
        start = max(0.0, min(start_seconds, m.duration - (span or 0.0)))
        m = trim(m, span, start)
    m.name = spec
    if clearance:
        m = arm_clearance(m, body, shape, clearance)
    if blend:
        m = blend_from_rest(m, blend, hold_seconds)
        m.meta = {**m.meta, "blend_seconds": round(float(blend), 4)}
    return m
