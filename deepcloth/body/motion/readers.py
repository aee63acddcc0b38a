"""Motion file readers: BVH (any channel order, End Sites) and DeepMimic (JSON frames with its
character file), each into a ``SourceClip`` in the file's own units and axes plus the rotation
``to_world`` into deepcloth's (Z up, the person faces -Y, the left side at +X).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from deepcloth.body.motion.clips import SourceClip
from deepcloth.body.motion.retargeting import JOINT_MAPS, detect_scheme
from deepcloth.errors import InputError, MissingInputError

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
                names.append(tokens[i + 1].rsplit(":", 1)[-1])  # "mixamorig:Hips" -> "Hips"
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
                vals = [float(v) for v in tokens[i + 1 : i + 4]]
                if stack and stack[-1] == -2:
                    end_offsets[stack[-2]] = vals
                else:
                    offsets[stack[-1]] = vals
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                channels[stack[-1]] = tokens[i + 2 : i + 2 + n]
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
    body = motion[m_time.end() :]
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
        name=name,
        joint_names=names,
        parents=np.array(parents, dtype=np.int64),
        offsets=offs,
        end_offsets=np.array(end_offsets),
        local_rotations=local,
        root_positions=root_pos,
        fps=1.0 / frame_time,
        to_world=BVH_TO_WORLD.copy(),
        scheme=scheme,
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
    ("chest", 4),
    ("neck", 4),
    ("right_hip", 4),
    ("right_knee", 1),
    ("right_ankle", 4),
    ("right_shoulder", 4),
    ("right_elbow", 1),
    ("left_hip", 4),
    ("left_knee", 1),
    ("left_ankle", 4),
    ("left_shoulder", 4),
    ("left_elbow", 1),
)
# End sites DeepMimic's skeleton file does not carry (metres, its axes): the foot points forward (+X).
_DM_ENDS = {
    "right_ankle": (0.16, -0.06, 0.0),
    "left_ankle": (0.16, -0.06, 0.0),
    "right_wrist": (0.0, -0.09, 0.0),
    "left_wrist": (0.0, -0.09, 0.0),
    "neck": (0.0, 0.2, 0.0),
}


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
            local[:, index[jn]] = quat(frames[:, col : col + 4])
        else:  # revolute about the joint's local Z
            local[:, index[jn]] = Rotation.from_rotvec(np.outer(frames[:, col], [0, 0, 1.0])).as_matrix()
        col += n
    dt = float(np.median(frames[:, 0]))
    if not dt > 0:
        raise InputError(f"{path.name} has a non-positive frame duration.")
    return SourceClip(
        name=name or path.stem.replace("humanoid3d_", ""),
        joint_names=names,
        parents=parents,
        offsets=offsets,
        end_offsets=ends,
        local_rotations=local,
        root_positions=frames[:, 1:4].copy(),
        fps=1.0 / dt,
        to_world=DEEPMIMIC_TO_WORLD.copy(),
        scheme="deepmimic",
        unit_m=1.0,
        loop=str(mot.get("Loop", "")).lower() == "wrap",
    )


def read_clip(path: str | Path) -> SourceClip:
    """Read a BVH or DeepMimic file by its content."""
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        return read_bvh(path)
    if path.suffix.lower() in (".txt", ".json"):
        return read_deepmimic(path)
    raise InputError(f"Unknown motion format {path.suffix!r}: use .bvh or a DeepMimic .txt/.json clip.")
