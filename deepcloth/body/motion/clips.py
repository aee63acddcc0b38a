"""Clips and their time: ``SourceClip`` (a clip on its own skeleton, as a reader returns it) and
``Motion`` (the same clip retargeted onto one body model and shape), the conversions between world
rotations and the adapter's pose, resampling, trimming, sampling at fractional frames, the blend
from the rest pose, looping, and the arm clearance that lifts arms out of the torso. See the package
docstring (``deepcloth.body.motion``) for the frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from deepcloth.body.base import tpose_joints
from deepcloth.errors import InputError, ModelError

# ------------------------------------------------------------------------------------------------
# Source clips


@dataclass
class SourceClip:
    """A motion on its own skeleton, as read from a file."""

    name: str
    joint_names: list[str]
    parents: np.ndarray
    """(J,) int64, -1 for the root; parents come before children."""
    offsets: np.ndarray
    """(J, 3) rest offset of each joint from its parent, file units and axes."""
    end_offsets: np.ndarray
    """(J, 3) offset of a joint's end site (NaN where the joint has none)."""
    local_rotations: np.ndarray
    """(T, J, 3, 3) rotation of each joint relative to its parent, in the rest frame."""
    root_positions: np.ndarray
    """(T, 3) root joint position, file units and axes."""
    fps: float
    to_world: np.ndarray
    """(3, 3) rotation from the file's axes to deepcloth's (Z up, facing -Y, left +X)."""
    scheme: str
    """Joint naming scheme, a key of ``JOINT_MAPS``."""
    unit_m: float = float("nan")
    """Length of one file unit in metres where known (informational; retargeting rescales anyway)."""
    loop: bool = False

    @property
    def num_frames(self) -> int:
        return int(self.local_rotations.shape[0])

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions in the rest pose (all rotations identity), file units and axes."""
        pos = np.zeros((len(self.joint_names), 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] if p < 0 else pos[p] + self.offsets[j]
        return pos

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (T, J, 3, 3) and joint positions (T, J, 3), file units and axes."""
        t, j = self.local_rotations.shape[:2]
        rot = np.zeros((t, j, 3, 3))
        pos = np.zeros((t, j, 3))
        for k, p in enumerate(self.parents):
            if p < 0:
                rot[:, k] = self.local_rotations[:, k]
                pos[:, k] = self.root_positions
            else:
                rot[:, k] = rot[:, p] @ self.local_rotations[:, k]
                pos[:, k] = pos[:, p] + np.einsum("tab,b->ta", rot[:, p], self.offsets[k])
        return rot, pos


# ------------------------------------------------------------------------------------------------
# Retargeted motions


@dataclass
class Motion:
    """A clip on one body model and shape (see the package docstring for the frames)."""

    name: str
    fps: float
    pose: np.ndarray
    """(T, J, 3) axis-angle per bone relative to the T-pose (the body adapter's convention)."""
    translation: np.ndarray
    """(T, 3) world position of the root head, drape frame."""
    bone_names: list[str]
    floor_z: float = float("nan")
    """Height of the floor in the drape frame (the T-posed body's lowest point)."""
    rest_frames: int = 0
    """Leading frames that blend from the rest (T-)pose into the clip."""
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.pose.shape[0])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps

    def slice(self, start: int, stop: int) -> Motion:
        return replace(
            self,
            pose=self.pose[start:stop].copy(),
            translation=self.translation[start:stop].copy(),
            rest_frames=max(0, min(self.rest_frames, stop) - start),
        )


def world_deltas_to_pose(deltas: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(T, J, 3, 3) world rotations relative to the T-pose → (T, J, 3) pose axis-angles in the
    adapter convention ``G_c = G_parent @ R(pose[c])``."""
    par = np.asarray(parents)
    local = np.swapaxes(deltas[:, np.maximum(par, 0)], -1, -2) @ deltas
    local[:, par < 0] = deltas[:, par < 0]
    return Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(deltas.shape[:2] + (3,))


def pose_to_world_deltas(pose: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Inverse of ``world_deltas_to_pose``."""
    t, j = pose.shape[:2]
    local = Rotation.from_rotvec(pose.reshape(-1, 3)).as_matrix().reshape(t, j, 3, 3)
    out = np.zeros_like(local)
    for k, p in enumerate(parents):
        out[:, k] = local[:, k] if p < 0 else out[:, p] @ local[:, k]
    return out


def fk_joints(deltas: np.ndarray, parents: np.ndarray, tpose_joints: np.ndarray, root: np.ndarray) -> np.ndarray:
    """(T, J, 3) joint positions from world deltas, the T-pose heads and root positions (T, 3)."""
    t, j = deltas.shape[:2]
    out = np.zeros((t, j, 3))
    for k, p in enumerate(parents):
        if p < 0:
            out[:, k] = root
        else:
            out[:, k] = out[:, p] + np.einsum("tab,b->ta", deltas[:, p], tpose_joints[k] - tpose_joints[p])
    return out


def cmu_bones(body) -> dict[str, tuple[int, ...]]:
    """CMU bone name → the indices of ``body``'s bones that play it: the body's own table
    (``AnnyBody.cmu_bones``: Anny's rig maps each CMU bone to its counterpart), or its bone names
    themselves when they are CMU names."""
    table = getattr(body, "cmu_bones", None)
    if table is not None:
        return table
    return {n: (i,) for i, n in enumerate(body.bone_names)}


def bone_index(body, name: str) -> int:
    """Index of the (first) bone of ``body`` that plays the CMU bone ``name``; ModelError if none."""
    bones = cmu_bones(body).get(name)
    if not bones:
        raise ModelError(
            f"The body rig has no bone for the CMU bone {name!r}: motions play on Anny's rigs "
            f"('default', 'cmu_mb'); SMPL bodies cannot be retargeted yet."
        )
    return bones[0]


def _subtree(parents: np.ndarray, root: int) -> np.ndarray:
    out = [root]
    for k in range(len(parents)):
        a = parents[k]
        while a >= 0 and k not in out:
            if a == root:
                out.append(k)
                break
            a = parents[a]
    return np.array(sorted(out))


def arm_clearance(
    motion: Motion,
    body,
    shape: np.ndarray | None = None,
    clearance: float = 0.02,
    max_degrees: float = 30.0,
    step: float = 3.0,
) -> Motion:
    """Lift the arms away from the torso where a clip presses them into it (another subject's
    proportions: a heavier body's hanging arms go through its hips and waist). Per frame and side,
    the smallest abduction about the chest's forward axis (``step`` degrees at a time, at most
    ``max_degrees``) that leaves ``clearance`` metres between the arm (its vertices more than 8 cm
    from the shoulder joint in the T-pose) and the torso, widened and smoothed over time so the arm
    does not jitter. Cloth needs that room: two layers of it lie between arm and torso."""
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d
    from scipy.spatial import cKDTree

    from deepcloth.body.base import REGIONS

    parents = np.asarray(body.bone_parents)
    deltas = pose_to_world_deltas(motion.pose, parents)
    reg = np.asarray(body.regions)
    tv = body.tpose_vertices(shape)
    tj = tpose_joints(body, shape)
    torso = reg == REGIONS.index("torso")
    limb = np.isin(reg, [REGIONS.index(r) for r in ("upper_arm", "forearm", "hand")])
    chest = bone_index(body, "Spine1")
    sides = []
    for name in ("LeftArm", "RightArm"):
        k = bone_index(body, name)
        verts = limb & (np.sign(tv[:, 0]) == np.sign(tj[k, 0])) & (np.linalg.norm(tv - tj[k], axis=1) > 0.08)
        # a rotation about -Y lifts the +X arm in the T-pose frame (see `procedural`)
        sides.append((_subtree(parents, k), verts, -1.0 if tj[k, 0] > 0 else 1.0))
    axis = deltas[:, chest] @ np.array([0.0, 1.0, 0.0])  # the chest's Y axis per frame

    def posed(angles):  # angles (2, T) degrees → pose
        d = deltas.copy()
        for (bones, _, sign), a in zip(sides, angles):
            r = Rotation.from_rotvec(axis * (sign * np.radians(a))[:, None]).as_matrix()
            d[:, bones] = np.einsum("tab,tjbc->tjac", r, d[:, bones])
        return world_deltas_to_pose(d, parents)

    t = motion.num_frames
    base = body.forward(motion.pose, shape, motion.translation).vertices
    trees = [cKDTree(base[f, torso]) for f in range(t)]
    need = np.full((2, t), np.nan)
    for a in np.arange(0.0, max_degrees + 1e-9, step):
        v = body.forward(posed(np.full((2, t), a)), shape, motion.translation).vertices
        for s, (_, verts, _) in enumerate(sides):
            gap = np.array([trees[f].query(v[f, verts])[0].min() for f in range(t)])
            need[s] = np.where(np.isnan(need[s]) & (gap >= clearance), a, need[s])
        if not np.isnan(need).any():
            break
    need = np.nan_to_num(need, nan=max_degrees)
    if not need.any():
        return motion
    need = gaussian_filter1d(maximum_filter1d(need, size=5, axis=1, mode="nearest"), 1.5, axis=1, mode="nearest")
    meta = dict(
        motion.meta or {},
        arm_clearance=dict(clearance=clearance, max_degrees=float(need.max()), mean_degrees=float(need.mean())),
    )
    return replace(motion, pose=posed(need), meta=meta)


# ------------------------------------------------------------------------------------------------
# Time: resampling, trimming, blending from the rest pose


def resample(motion: Motion, fps: float) -> Motion:
    """Resample to ``fps`` (slerp of every bone's local rotation, linear root translation)."""
    if not fps > 0:
        raise InputError(f"The frame rate must be positive, got {fps}.")
    n_old = motion.num_frames
    t_old = np.arange(n_old) / motion.fps
    n_new = max(1, int(np.floor(t_old[-1] * fps + 1e-9)) + 1)
    t_new = np.arange(n_new) / fps
    if n_old == 1:
        return replace(motion, fps=float(fps))
    j = motion.pose.shape[1]
    pose = np.zeros((n_new, j, 3))
    for k in range(j):
        sl = Slerp(t_old, Rotation.from_rotvec(motion.pose[:, k]))
        pose[:, k] = sl(np.clip(t_new, 0, t_old[-1])).as_rotvec()
    trans = np.stack([np.interp(t_new, t_old, motion.translation[:, a]) for a in range(3)], axis=1)
    rest = int(round(motion.rest_frames * fps / motion.fps))
    return replace(motion, fps=float(fps), pose=pose, translation=trans, rest_frames=rest)


def trim(motion: Motion, seconds: float | None = None, start_seconds: float = 0.0) -> Motion:
    """Keep ``seconds`` of the clip from ``start_seconds`` on (all of it when None)."""
    a = int(round(start_seconds * motion.fps))
    b = motion.num_frames if seconds is None else min(motion.num_frames, a + int(round(seconds * motion.fps)) + 1)
    if a >= b:
        raise InputError(f"The clip {motion.name!r} is shorter than the requested start time.")
    m = motion.slice(a, b)
    # re-anchor the root above the origin at the new first frame
    m.translation = m.translation - np.array([m.translation[0, 0], m.translation[0, 1], 0.0])
    return m


def sample_frames(motion: Motion, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (len(u), J, 3) and root translation (len(u), 3) of a clip at fractional frame indices
    ``u`` (per-joint slerp and a lerp between neighbouring frames; clamped to the clip)."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, motion.num_frames - 1)
    i0 = (
        np.minimum(np.floor(u).astype(np.int64), motion.num_frames - 2)
        if motion.num_frames > 1
        else np.zeros(len(u), np.int64)
    )
    i1 = np.minimum(i0 + 1, motion.num_frames - 1)
    a = (u - i0)[:, None]
    j = motion.pose.shape[1]
    pose = np.zeros((len(u), j, 3))
    for k in range(j):
        r0 = Rotation.from_rotvec(motion.pose[i0, k])
        r1 = Rotation.from_rotvec(motion.pose[i1, k])
        pose[:, k] = (r0 * Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * a)).as_rotvec()
    trans = motion.translation[i0] * (1 - a) + motion.translation[i1] * a
    return pose, trans


def blend_from_rest(motion: Motion, seconds: float = 0.5, hold_seconds: float = 0.0) -> Motion:
    """Ease from the rest (T-)pose into a clip: prepend ``hold_seconds`` of rest (root at the
    origin), then over ``seconds`` blend (smoothstep) every joint's slerp and the root's lerp from
    rest to the clip while the clip starts playing — its playback rate ramps from 0 to 1 (smoothstep)
    over the blend, so the body leaves rest, ends the blend at the clip's own pose and velocity, and
    accelerates smoothly on the way. (Holding the clip's first frame until the blend ends started a
    run at 5 m/s in one frame: a jolt that tore every garment over a run.) The blend uses the clip's
    first ``seconds / 2``; the rest of the clip follows at normal speed, resampled half a frame off
    when that is fractional."""
    n_hold = int(round(hold_seconds * motion.fps))
    n_blend = max(1, int(round(seconds * motion.fps)))
    t = np.arange(n_blend + 1) / n_blend
    rate = t * t * (3 - 2 * t)  # playback rate at each blend frame
    u_blend = np.concatenate([[0.0], np.cumsum((rate[1:] + rate[:-1]) / 2)])  # clip frame under each
    n_after = int(np.floor(motion.num_frames - 1 - u_blend[-1]))
    u = np.concatenate([u_blend[:-1], u_blend[-1] + np.arange(max(n_after, 0) + 1)])
    pose, trans = sample_frames(motion, u)
    w = np.zeros(len(u))
    w[:n_blend] = rate[:n_blend]
    w[n_blend:] = 1.0
    # slerp from identity by w: exp(w · log(pose))
    pose = pose * w[:, None, None]
    trans = trans * w[:, None]
    pose = np.concatenate([np.zeros((n_hold,) + pose.shape[1:]), pose])
    trans = np.concatenate([np.zeros((n_hold, 3)), trans])
    return replace(
        motion,
        pose=pose,
        translation=trans,
        rest_frames=n_hold + n_blend + max(0, motion.rest_frames - int(u_blend[-1])),
    )


def _facing_yaw(root_rotvec: np.ndarray) -> float:
    """Heading (radians about +Z) of a root rotation: where the body's front (-Y) points."""
    f = Rotation.from_rotvec(root_rotvec).apply([0.0, -1.0, 0.0])
    return float(np.arctan2(f[1], f[0]))


def start_from_pose(motion: Motion, pose: np.ndarray, root: np.ndarray, floor_z: float, seconds: float = 0.5) -> Motion:
    """The clip played from a given body pose (e.g. a scan's fitted pose): the clip is turned about
    the vertical so its first frame faces where ``pose``'s root faces, moved so that frame's root is
    above ``root`` and its floor at ``floor_z``, and prepended by a blend of ``seconds`` from
    ``pose`` / ``root`` (smoothstep slerp per joint, lerp of the root) to the clip's first frame.
    Frame 0 is exactly ``pose`` at ``root``; ``rest_frames`` counts the blend."""
    p0 = np.asarray(pose, dtype=np.float64)
    r0 = np.asarray(root, dtype=np.float64)
    if p0.shape != motion.pose.shape[1:] or r0.shape != (3,):
        raise InputError(f"A start pose must be {motion.pose.shape[1:]} with a (3,) root, got {p0.shape}, {r0.shape}.")
    yaw = _facing_yaw(p0[0]) - _facing_yaw(motion.pose[0, 0])
    turn = Rotation.from_rotvec([0.0, 0.0, yaw])
    clip_pose = motion.pose.copy()
    clip_pose[:, 0] = (turn * Rotation.from_rotvec(motion.pose[:, 0])).as_rotvec()
    rel = motion.translation - motion.translation[:1]
    trans = turn.apply(rel) + np.array([r0[0], r0[1], motion.translation[0, 2]])
    ground = motion.floor_z if np.isfinite(motion.floor_z) else 0.0
    trans[:, 2] += floor_z - ground
    n_blend = int(round(seconds * motion.fps))
    if n_blend > 0:
        t = np.arange(n_blend) / n_blend
        w = t * t * (3 - 2 * t)
        j = p0.shape[0]
        blend = np.zeros((n_blend, j, 3))
        for k in range(j):
            a = Rotation.from_rotvec(np.repeat(p0[k][None], n_blend, 0))
            b = Rotation.from_rotvec(np.repeat(clip_pose[0, k][None], n_blend, 0))
            blend[:, k] = (a * Rotation.from_rotvec((a.inv() * b).as_rotvec() * w[:, None])).as_rotvec()
        btrans = r0[None] * (1 - w[:, None]) + trans[:1] * w[:, None]
        clip_pose = np.concatenate([blend, clip_pose])
        trans = np.concatenate([btrans, trans])
    return replace(
        motion,
        pose=clip_pose,
        translation=trans,
        floor_z=float(floor_z),
        rest_frames=n_blend,
        meta={**motion.meta, "start_yaw_deg": round(float(np.degrees(yaw)), 2)},
    )


def loop_clip(clip: SourceClip, min_seconds: float) -> SourceClip:
    """Repeat a looping clip (its last frame equals its first) until it lasts ``min_seconds``; the
    root advances by one cycle's horizontal displacement per repeat."""
    n = clip.num_frames
    if not clip.loop or n < 3 or (n - 1) / clip.fps >= min_seconds:
        return clip
    reps = int(np.ceil(min_seconds * clip.fps / (n - 1))) + 1
    up = int(np.argmax(np.abs(clip.to_world[2])))  # the file axis that becomes world Z
    step = clip.root_positions[-1] - clip.root_positions[0]
    step[up] = 0.0
    rots = [clip.local_rotations[:-1]] * reps + [clip.local_rotations[-1:]]
    roots = [clip.root_positions[:-1] + k * step for k in range(reps)] + [clip.root_positions[-1:] + (reps - 1) * step]
    return replace(clip, local_rotations=np.concatenate(rots), root_positions=np.concatenate(roots))
