"""Body motions: BVH and DeepMimic readers, retargeting onto a body model, procedural clips,
resampling and the blend from the garment's rest pose.

Two levels:

- ``SourceClip``: a clip on its own skeleton (joint names, parents, rest offsets, local rotations per
  frame, root positions), in the file's own units and axes plus the matrix ``to_world`` that turns
  its axes into deepcloth's (Z up, the person faces -Y, the left side at +X).
- ``Motion``: the same clip retargeted onto one body model and shape: ``pose`` (T, J, 3) axis-angle
  in the body adapter's convention (``G_c = G_parent @ R(pose[c])``, relative to the T-pose) and
  ``translation`` (T, 3) of the root head, in the *drape frame*: the first frame's root is above the
  origin, the T-posed body (root at the origin) is the rest pose of the garments, the floor is at
  ``floor_z``.

Retargeting transfers world-space bone rotations: for every mapped bone, the world rotation of the
source bone relative to its own rest, times a fixed alignment that turns the target's T-pose bone
direction onto the source's rest bone direction (so a source that rests with its arms down, as CMU's
ASF-derived files and DeepMimic do, still drives a T-posed target). Unmapped target bones follow
their parents. The root translation is scaled by the ratio of leg lengths and the clip is put on the
floor (the lowest foot joint over the clip at its T-pose height above the floor).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from deepcloth.body.base import tpose_joints
from deepcloth.errors import InputError, MissingInputError, ModelError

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


# deepcloth world from BVH's usual axes (Y up, the actor faces +Z, left +X): x→x, z→-y, y→z.
BVH_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# DeepMimic: Y up, the character faces +X, its right side at +Z: -z→x, -x→y, y→z.
DEEPMIMIC_TO_WORLD = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

_AXES = {"X": 0, "Y": 1, "Z": 2}


def _axis_rotations(axis: str, degrees: np.ndarray) -> np.ndarray:
    return Rotation.from_euler(axis.lower(), np.asarray(degrees)[:, None], degrees=True).as_matrix()


def read_bvh(path: str | Path, name: str | None = None) -> SourceClip:
    """Parse a BVH file (any channel order, position channels on any joint, End Sites).
    Raises MissingInputError if absent, InputError with one sentence if malformed."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"The motion file {str(path)!r} does not exist.")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise InputError(f"Cannot read the motion file {str(path)!r}: {err}.") from err
    return parse_bvh(text, name=name or path.stem, source=str(path))


def parse_bvh(text: str, name: str = "clip", source: str = "<text>") -> SourceClip:
    """Parse BVH text; see ``read_bvh``."""
    head, sep, motion = text.partition("MOTION")
    if not sep or "HIERARCHY" not in head:
        raise InputError(f"{source} is not a BVH file (no HIERARCHY / MOTION sections).")
    tokens = head.split()
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    end_offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    i = tokens.index("HIERARCHY") + 1
    pending: int | None = None
    in_end = False
    try:
        while i < len(tokens):
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                names.append(tokens[i + 1])
                parents.append(stack[-1] if stack else -1)
                offsets.append([0.0, 0.0, 0.0])
                end_offsets.append([np.nan] * 3)
                channels.append([])
                pending = len(names) - 1
                i += 2
            elif tok == "End":
                in_end = True
                i += 2
            elif tok == "{":
                if in_end:
                    stack.append(-2)
                else:
                    if pending is None:
                        raise ValueError("a brace opens without a joint")
                    stack.append(pending)
                    pending = None
                i += 1
            elif tok == "}":
                top = stack.pop()
                if top == -2:
                    in_end = False
                i += 1
            elif tok == "OFFSET":
                vals = [float(v) for v in tokens[i + 1:i + 4]]
                if stack and stack[-1] == -2:
                    end_offsets[stack[-2]] = vals
                else:
                    offsets[stack[-1]] = vals
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                channels[stack[-1]] = tokens[i + 2:i + 2 + n]
                i += 2 + n
            else:
                raise ValueError(f"unexpected token {tok!r}")
    except (ValueError, IndexError) as err:
        raise InputError(f"{source} has a malformed BVH hierarchy ({err}).") from err
    if not names or stack:
        raise InputError(f"{source} has a malformed BVH hierarchy (no joints or unbalanced braces).")

    m_frames = re.search(r"Frames:\s*(\d+)", motion)
    m_time = re.search(r"Frame\s+Time:\s*([0-9.eE+-]+)", motion)
    if not m_frames or not m_time:
        raise InputError(f"{source} has no 'Frames:' / 'Frame Time:' lines.")
    n_frames = int(m_frames.group(1))
    frame_time = float(m_time.group(1))
    if not frame_time > 0:
        raise InputError(f"{source} has a non-positive frame time {frame_time}.")
    body = motion[m_time.end():]
    n_ch = sum(len(c) for c in channels)
    try:
        data = np.array(body.split(), dtype=np.float64)
    except ValueError as err:
        raise InputError(f"{source} has non-numeric motion data.") from err
    if n_ch == 0 or data.size < n_ch:
        raise InputError(f"{source} has no motion data.")
    usable = data.size // n_ch
    if usable < n_frames:
        n_frames = usable  # some exporters write one frame fewer than announced
    data = data[: n_frames * n_ch].reshape(n_frames, n_ch)
    if not np.all(np.isfinite(data)):
        raise InputError(f"{source} has non-finite motion values.")

    j = len(names)
    offs = np.array(offsets)
    local = np.tile(np.eye(3), (n_frames, j, 1, 1))
    root_pos = np.tile(offs[0], (n_frames, 1))
    col = 0
    for k, chans in enumerate(channels):
        rot = np.tile(np.eye(3), (n_frames, 1, 1))
        for c in chans:
            v = data[:, col]
            col += 1
            kind, axis = c[1:], c[0].upper()
            if axis not in _AXES:
                raise InputError(f"{source} has an unknown channel {c!r}.")
            if kind.lower() == "rotation":
                rot = rot @ _axis_rotations(axis, v)
            elif kind.lower() == "position":
                if k == 0:
                    root_pos[:, _AXES[axis]] = offs[0, _AXES[axis]] + v
            else:
                raise InputError(f"{source} has an unknown channel {c!r}.")
        local[:, k] = rot
    try:
        scheme = detect_scheme(names)
    except InputError:
        scheme = "unknown"  # readable, but retargeting will say it cannot map the joints
    clip = SourceClip(
        name=name, joint_names=names, parents=np.array(parents, dtype=np.int64), offsets=offs,
        end_offsets=np.array(end_offsets), local_rotations=local, root_positions=root_pos,
        fps=1.0 / frame_time, to_world=BVH_TO_WORLD.copy(), scheme=scheme,
    )
    clip.unit_m = _guess_unit(clip)
    return clip


def _guess_unit(clip: SourceClip) -> float:
    """Metres per file unit from the leg length (hip to ankle ~0.85 m for an adult)."""
    jm = JOINT_MAPS.get(clip.scheme, {})
    inv = {v: k for k, v in jm.items()}
    try:
        hip = clip.joint_names.index(jm["LeftUpLeg"])
        ankle = clip.joint_names.index(jm["LeftFoot"])
    except (KeyError, ValueError):
        return float("nan")
    del inv
    rest = clip.rest_positions()
    leg = np.linalg.norm(rest[hip] - rest[ankle])
    return float(0.85 / leg) if leg > 0 else float("nan")


# DeepMimic humanoid3d: the frame layout after dt, root position (3) and root quaternion (4).
_DM_LAYOUT = (
    ("chest", 4), ("neck", 4), ("right_hip", 4), ("right_knee", 1), ("right_ankle", 4),
    ("right_shoulder", 4), ("right_elbow", 1), ("left_hip", 4), ("left_knee", 1), ("left_ankle", 4),
    ("left_shoulder", 4), ("left_elbow", 1),
)
# End sites DeepMimic's skeleton file does not carry (metres, its axes): the foot points forward (+X).
_DM_ENDS = {"right_ankle": (0.16, -0.06, 0.0), "left_ankle": (0.16, -0.06, 0.0),
            "right_wrist": (0.0, -0.09, 0.0), "left_wrist": (0.0, -0.09, 0.0), "neck": (0.0, 0.2, 0.0)}


def read_deepmimic(path: str | Path, character: str | Path | None = None, name: str | None = None) -> SourceClip:
    """Read a DeepMimic motion (JSON "Frames": dt, root position, root quaternion w-x-y-z, a
    quaternion per spherical joint, an angle per revolute joint) with its character file
    (``character_humanoid3d.txt`` beside it by default)."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"The motion file {str(path)!r} does not exist.")
    char = Path(character) if character else path.with_name("character_humanoid3d.txt")
    if not char.is_file():
        raise MissingInputError(f"The DeepMimic character file {str(char)!r} does not exist.")
    try:
        mot = json.loads(path.read_text())
        skel = json.loads(char.read_text())["Skeleton"]["Joints"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{path.name} or its character file is not valid DeepMimic JSON ({err}).") from err
    try:
        frames = np.asarray(mot["Frames"], dtype=np.float64)
    except (KeyError, ValueError, TypeError) as err:
        raise InputError(f"{path.name} has no numeric 'Frames' array.") from err
    width = 1 + 3 + 4 + sum(n for _, n in _DM_LAYOUT)
    if frames.ndim != 2 or frames.shape[1] != width or len(frames) < 2 or not np.all(np.isfinite(frames)):
        raise InputError(f"{path.name} frames must be a finite (T>=2, {width}) array, got {frames.shape}.")
    names = [j["Name"] for j in skel]
    index = {n: k for k, n in enumerate(names)}
    parents = np.array([int(j["Parent"]) for j in skel], dtype=np.int64)
    offsets = np.array([[j["AttachX"], j["AttachY"], j["AttachZ"]] for j in skel], dtype=np.float64)
    ends = np.full((len(names), 3), np.nan)
    for n, e in _DM_ENDS.items():
        if n in index:
            ends[index[n]] = e
    t = len(frames)
    local = np.tile(np.eye(3), (t, len(names), 1, 1))

    def quat(q):  # w x y z → matrix
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()

    local[:, 0] = quat(frames[:, 4:8])
    col = 8
    for jn, n in _DM_LAYOUT:
        if jn not in index:
            raise InputError(f"The DeepMimic character has no joint {jn!r}.")
        if n == 4:
            local[:, index[jn]] = quat(frames[:, col:col + 4])
        else:  # revolute about the joint's local Z
            local[:, index[jn]] = Rotation.from_rotvec(np.outer(frames[:, col], [0, 0, 1.0])).as_matrix()
        col += n
    dt = float(np.median(frames[:, 0]))
    if not dt > 0:
        raise InputError(f"{path.name} has a non-positive frame duration.")
    return SourceClip(
        name=name or path.stem.replace("humanoid3d_", ""), joint_names=names, parents=parents,
        offsets=offsets, end_offsets=ends, local_rotations=local, root_positions=frames[:, 1:4].copy(),
        fps=1.0 / dt, to_world=DEEPMIMIC_TO_WORLD.copy(), scheme="deepmimic", unit_m=1.0,
        loop=str(mot.get("Loop", "")).lower() == "wrap",
    )


# ------------------------------------------------------------------------------------------------
# Joint maps: target bone (Anny's cmu_mb rig names) → source joint name, per naming scheme.

_SIDES = (("Left", "L", "left"), ("Right", "R", "right"))


def _sided(table: dict[str, str]) -> dict[str, str]:
    out = {}
    for k, v in table.items():
        if "{S}" in k:
            for big, small, low in _SIDES:
                out[k.replace("{S}", big).replace("{s}", small)] = (
                    v.replace("{S}", big).replace("{s}", small).replace("{l}", low))
        else:
            out[k] = v
    return out


JOINT_MAPS: dict[str, dict[str, str]] = {
    # cgspeed's MotionBuilder-friendly CMU conversion (01_01): names as Anny's cmu_mb rig.
    "cmu_mb": _sided({
        "Hips": "Hips", "LowerBack": "LowerBack", "Spine": "Spine", "Spine1": "Spine1", "Neck": "Neck",
        "Neck1": "Neck1", "Head": "Head", "{s}HipJoint": "{s}HipJoint", "{S}UpLeg": "{S}UpLeg",
        "{S}Leg": "{S}Leg", "{S}Foot": "{S}Foot", "{S}ToeBase": "{S}ToeBase",
        "{S}Shoulder": "{S}Shoulder", "{S}Arm": "{S}Arm", "{S}ForeArm": "{S}ForeArm", "{S}Hand": "{S}Hand",
        "{S}FingerBase": "{S}FingerBase", "{S}HandFinger1": "{s}Fingers",
    }),
    # CMU ASF-derived names (131_xx): LeftHip/LeftKnee/..., LeftCollar, lowerback, Chest.
    "cmu_asf": _sided({
        "Hips": "Hips", "LowerBack": "lowerback", "Spine": "Chest", "Spine1": "Chest2", "Neck": "lowerneck",
        "Neck1": "Neck", "Head": "Head", "{s}HipJoint": "{s}HipJoint", "{S}UpLeg": "{S}Hip",
        "{S}Leg": "{S}Knee", "{S}Foot": "{S}Ankle", "{S}ToeBase": "{S}Toe",
        "{S}Shoulder": "{S}Collar", "{S}Arm": "{S}Shoulder", "{S}ForeArm": "{S}Elbow", "{S}Hand": "{S}Wrist",
        "{S}FingerBase": "{s}hand", "{S}HandFinger1": "{s}Fingers",
    }),
    "deepmimic": _sided({
        "Hips": "root", "Spine": "chest", "Neck": "neck", "{S}UpLeg": "{l}_hip", "{S}Leg": "{l}_knee",
        "{S}Foot": "{l}_ankle", "{S}Arm": "{l}_shoulder", "{S}ForeArm": "{l}_elbow", "{S}Hand": "{l}_wrist",
    }),
}
"""Target bone → source joint per naming scheme; lowercase 'l'/'r' prefixes as in the files."""

# Fix the case of the CMU sided short names ("lFingers" → "LFingers", "lhand" stays lowercase).
for _scheme in ("cmu_mb", "cmu_asf"):
    for _k, _v in list(JOINT_MAPS[_scheme].items()):
        if _v.startswith(("lFingers", "rFingers")):
            JOINT_MAPS[_scheme][_k] = _v[0].upper() + _v[1:]

# Target bones whose T-pose direction is aligned with the source's rest direction (limbs); the
# torso chain keeps identity alignment (both skeletons stand upright and face forward).
_ALIGNED = re.compile(r"(HipJoint|UpLeg|Leg|Foot|Shoulder|Arm|ForeArm|Hand)$")


def detect_scheme(joint_names: list[str]) -> str:
    """The naming scheme of a skeleton (a key of ``JOINT_MAPS``); InputError if none fits."""
    names = set(joint_names)
    best, score = None, 0
    for scheme, table in JOINT_MAPS.items():
        s = sum(v in names for v in table.values()) / len(table)
        if s > score:
            best, score = scheme, s
    if best is None or score < 0.6:
        raise InputError("The motion's skeleton matches no known joint naming (CMU, DeepMimic).")
    return best


# ------------------------------------------------------------------------------------------------
# Retargeted motions


@dataclass
class Motion:
    """A clip on one body model and shape (see the module docstring for the frames)."""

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

    def slice(self, start: int, stop: int) -> "Motion":
        return replace(self, pose=self.pose[start:stop].copy(), translation=self.translation[start:stop].copy(),
                       rest_frames=max(0, min(self.rest_frames, stop) - start))


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation turning direction a onto direction b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()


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


def _bone_index(body, name: str) -> int:
    try:
        return list(body.bone_names).index(name)
    except ValueError:
        raise ModelError(
            f"The body rig has no bone {name!r}: retargeting needs Anny's 'cmu_mb' rig (body.rig: cmu_mb)."
        ) from None


def _feet(body) -> list[int]:
    return [i for i, n in enumerate(body.bone_names) if re.search(r"(Foot|ToeBase)$", n)]


def _floor_z(body, shape) -> float:
    return float(body.tpose_vertices(shape)[:, 2].min())


def _finish(body, shape, name, fps, deltas, root, meta, ground: str = "clip") -> Motion:
    """Heading to -Y at frame 0, root over the origin at frame 0, feet on the floor ('clip': the
    lowest foot joint over the whole clip at its T-pose height; 'frame': in every frame); to pose."""
    parents = np.asarray(body.bone_parents)
    tj = tpose_joints(body, shape)
    fwd = deltas[0, 0] @ np.array([0.0, -1.0, 0.0])
    yaw = np.arctan2(fwd[0], -fwd[1])  # angle of the heading away from -Y, about +Z
    rz = Rotation.from_rotvec([0, 0, -yaw]).as_matrix()
    deltas = np.einsum("ab,tjbc->tjac", rz, deltas)
    root = root @ rz.T
    root = root - np.array([root[0, 0], root[0, 1], 0.0])
    floor = _floor_z(body, shape)
    feet = _feet(body)
    if feet:
        joints = fk_joints(deltas, parents, tj, root)
        lowest = joints[:, feet, 2].min(axis=1)
        rest_lowest = tj[feet, 2].min()
        root[:, 2] += rest_lowest - (lowest if ground == "frame" else lowest.min())
    pose = world_deltas_to_pose(deltas, parents)
    return Motion(name=name, fps=float(fps), pose=pose, translation=root, bone_names=list(body.bone_names),
                  floor_z=floor, meta=meta)


def retarget(clip: SourceClip, body, shape: np.ndarray | None = None) -> Motion:
    """Retarget a source clip onto ``body`` (a BodyModel with the CMU-named rig, e.g.
    ``load_body(BodyConfig(rig="cmu_mb"))``) for one shape."""
    if clip.scheme not in JOINT_MAPS:
        raise InputError(f"The motion {clip.name!r} uses joint names deepcloth cannot map (CMU or DeepMimic names expected).")
    table = JOINT_MAPS[clip.scheme]
    src_index = {n: k for k, n in enumerate(clip.joint_names)}
    pairs = {}
    for tgt, src in table.items():
        if src in src_index and tgt in body.bone_names:
            pairs[_bone_index(body, tgt)] = src_index[src]
    for need in ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot"):
        if _bone_index(body, need) not in pairs:
            raise InputError(f"The motion {clip.name!r} has no joint for the body's {need} bone.")
    parents = np.asarray(body.bone_parents)
    tj = tpose_joints(body, shape)
    c = clip.to_world
    src_rot, src_pos = clip.world()
    rest = clip.rest_positions()
    src_of = {s: t for t, s in pairs.items()}
    children_src = {k: [i for i, p in enumerate(clip.parents) if p == k] for k in range(len(clip.joint_names))}

    def src_tip(s):
        """A (source vector, target vector) pair of the bone from joint s (rest, world axes)."""
        stack = list(children_src[s])
        while stack:
            ch = stack.pop(0)
            if np.linalg.norm(rest[ch] - rest[s]) > 1e-6 and ch in src_of:
                return c @ (rest[ch] - rest[s]), tj[src_of[ch]] - tj[src_of[s]]
            stack = children_src[ch] + stack
        end = clip.end_offsets[s]
        if np.all(np.isfinite(end)) and np.linalg.norm(end) > 1e-6:
            t = src_of[s]
            kids = [i for i, p in enumerate(parents) if p == t]
            for kid in kids:
                kid_chain = [kid]
                while kid_chain:
                    q = kid_chain.pop(0)
                    if np.linalg.norm(tj[q] - tj[t]) > 1e-4:
                        return c @ end, tj[q] - tj[t]
                    kid_chain += [i for i, p in enumerate(parents) if p == q]
        return None

    t_frames = clip.num_frames
    j = len(body.bone_names)
    deltas = np.zeros((t_frames, j, 3, 3))
    c_inv = c.T
    for k in range(j):
        p = parents[k]
        if k in pairs:
            s = pairs[k]
            d = np.einsum("ab,tbc,cd->tad", c, src_rot[:, s], c_inv)
            # world rotation relative to the source's rest orientation (identity rest rotations)
            q = np.eye(3)
            if _ALIGNED.search(body.bone_names[k]):
                tip = src_tip(s)
                if tip is not None:
                    q = _min_rotation(tip[1], tip[0])
            deltas[:, k] = d @ q
        else:
            deltas[:, k] = deltas[:, p] if p >= 0 else np.eye(3)
    # Root translation: scale by leg length ratio.
    def leg(pos_fn, hip, knee, ankle):
        return np.linalg.norm(pos_fn(knee) - pos_fn(hip)) + np.linalg.norm(pos_fn(ankle) - pos_fn(knee))

    s_leg = np.mean([leg(lambda n: rest[src_index[table[n]]], f"{sd}UpLeg", f"{sd}Leg", f"{sd}Foot")
                     for sd in ("Left", "Right")])
    t_leg = np.mean([leg(lambda n: tj[_bone_index(body, n)], f"{sd}UpLeg", f"{sd}Leg", f"{sd}Foot")
                     for sd in ("Left", "Right")])
    scale = t_leg / s_leg
    root = (src_pos[:, pairs[_bone_index(body, "Hips")]] @ c.T) * scale
    meta = dict(source=clip.name, scheme=clip.scheme, scale=float(scale), source_fps=float(clip.fps),
                unit_m=float(clip.unit_m))
    return _finish(body, shape, clip.name, clip.fps, deltas, root, meta)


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


def arm_clearance(motion: Motion, body, shape: np.ndarray | None = None, clearance: float = 0.02,
                  max_degrees: float = 30.0, step: float = 3.0) -> Motion:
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
    chest = _bone_index(body, "Spine1")
    sides = []
    for name in ("LeftArm", "RightArm"):
        k = _bone_index(body, name)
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
    meta = dict(motion.meta or {}, arm_clearance=dict(clearance=clearance, max_degrees=float(need.max()),
                                                      mean_degrees=float(need.mean())))
    return replace(motion, pose=posed(need), meta=meta)


# ------------------------------------------------------------------------------------------------
# Procedural clips (world-axis rotations in the T-pose frame, applied bone by bone)


PROCEDURAL_SECONDS = 4.0
"""Length of one cycle of a procedural clip."""

PROCEDURAL = ("arm_raise", "arms_forward", "squat", "torso_twist", "leg_raise")
"""Names of the procedural clips (coverage of poses real clips rarely reach)."""


def procedural(name: str, body, shape: np.ndarray | None = None, fps: float = 30.0,
               seconds: float = 4.0, amplitude: float = 1.0) -> Motion:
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

    bi = lambda nm: _bone_index(body, nm)  # noqa: E731
    X, Y, Z = np.eye(3)
    if name == "arm_raise":
        phase = np.sin(2 * np.pi * t / seconds) ** 2  # 0 → 1 → 0 twice
        lift = np.where(t < seconds / 2, -75 * a * phase, 60 * a * phase)
        local[bi("LeftArm")] = rot(Y, -lift)   # +X arm: rotation about -Y lifts it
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
        half = (t < seconds / 2)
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
    return _finish(body, shape, name, fps, deltas, root, dict(source="procedural", amplitude=a),
                   ground="frame")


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
    i0 = np.minimum(np.floor(u).astype(np.int64), motion.num_frames - 2) if motion.num_frames > 1 else np.zeros(len(u), np.int64)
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
    return replace(motion, pose=pose, translation=trans,
                   rest_frames=n_hold + n_blend + max(0, motion.rest_frames - int(u_blend[-1])))


# ------------------------------------------------------------------------------------------------
# Built-in clips (committed under deepcloth/data/motions)

MOTIONS_DIR = Path(__file__).resolve().parents[1] / "data" / "motions"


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


def read_clip(path: str | Path) -> SourceClip:
    """Read a BVH or DeepMimic file by its content."""
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        return read_bvh(path)
    if path.suffix.lower() in (".txt", ".json"):
        return read_deepmimic(path)
    raise InputError(f"Unknown motion format {path.suffix!r}: use .bvh or a DeepMimic .txt/.json clip.")


def load_motion(spec: str, body, shape: np.ndarray | None = None, fps: float = 30.0,
                seconds: float | None = None, start_seconds: float = 0.0,
                blend_seconds: float = 0.5, hold_seconds: float = 0.0, amplitude: float = 1.0,
                clearance: float | None = None) -> Motion:
    """A ready-to-simulate clip: a built-in name, ``procedural:NAME`` or a file path; retargeted,
    resampled to ``fps``, trimmed and blended from the rest pose (``blend_seconds`` 0: no blend).
    The excerpt is ``blend_seconds / 2 + seconds`` of the clip from ``start_seconds``: the blend
    plays its first half-blend while easing in (``blend_from_rest``), ``seconds`` follow at speed."""
    blend = max(blend_seconds, 1.0 / fps) if (blend_seconds > 0 or hold_seconds > 0) else 0.0
    lead = blend / 2  # the blend plays the clip's first half-blend (``blend_from_rest``)
    if spec.startswith("procedural:"):
        # generated at their natural pace (one 4 s cycle), then cut like a real clip
        m = procedural(spec.split(":", 1)[1], body, shape, fps=fps, seconds=PROCEDURAL_SECONDS, amplitude=amplitude)
        if seconds is not None or start_seconds:
            span = None if seconds is None else seconds + lead
            start = max(0.0, min(start_seconds, m.duration - (span or 0.0)))
            m = trim(m, span, start)
        m.name = spec
    else:
        clips = builtin_clips()
        path = clips.get(spec, Path(spec))
        if spec not in clips and not Path(spec).is_file():
            raise MissingInputError(
                f"No motion {spec!r}: give a .bvh / DeepMimic file or one of {', '.join(motion_names())}.")
        clip = loop_clip(read_clip(path), start_seconds + (seconds or 0.0) + lead)
        m = resample(retarget(clip, body, shape), fps)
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
    return m
