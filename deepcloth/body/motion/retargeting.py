"""Retargeting a ``SourceClip`` onto a body model whose bones play the CMU bones (``clips.cmu_bones``:
Anny's own rig maps each CMU bone to its counterpart, Anny's ``cmu_mb`` rig has the CMU names):
the joint maps per naming scheme (CMU MotionBuilder, CMU ASF, DeepMimic), scheme detection, the
world-rotation transfer with limb alignment, and ``finish_motion`` (heading, root anchor, floor).

Retargeting transfers world-space bone rotations: for every mapped bone, the world rotation of the
source bone relative to its own rest, times a fixed alignment that turns the target's T-pose bone
direction onto the source's rest bone direction (so a source that rests with its arms down, as CMU's
ASF-derived files and DeepMimic do, still drives a T-posed target). Unmapped target bones follow
their parents. The root translation is scaled by the ratio of leg lengths and the clip is put on the
floor (the lowest foot joint over the clip at its T-pose height above the floor).
"""

from __future__ import annotations

import re

import numpy as np
from scipy.spatial.transform import Rotation

from deepcloth.body.base import tpose_joints
from deepcloth.body.motion.clips import Motion, SourceClip, bone_index, cmu_bones, fk_joints, world_deltas_to_pose
from deepcloth.errors import InputError

# ------------------------------------------------------------------------------------------------
# Joint maps: target bone (CMU names, see ``clips.cmu_bones``) → source joint name, per naming scheme.

_SIDES = (("Left", "L", "left"), ("Right", "R", "right"))


def _sided(table: dict[str, str]) -> dict[str, str]:
    out = {}
    for k, v in table.items():
        if "{S}" in k:
            for big, small, low in _SIDES:
                out[k.replace("{S}", big).replace("{s}", small)] = (
                    v.replace("{S}", big).replace("{s}", small).replace("{l}", low)
                )
        else:
            out[k] = v
    return out


JOINT_MAPS: dict[str, dict[str, str]] = {
    # cgspeed's MotionBuilder-friendly CMU conversion (01_01): names as Anny's cmu_mb rig.
    "cmu_mb": _sided(
        {
            "Hips": "Hips",
            "LowerBack": "LowerBack",
            "Spine": "Spine",
            "Spine1": "Spine1",
            "Neck": "Neck",
            "Neck1": "Neck1",
            "Head": "Head",
            "{s}HipJoint": "{s}HipJoint",
            "{S}UpLeg": "{S}UpLeg",
            "{S}Leg": "{S}Leg",
            "{S}Foot": "{S}Foot",
            "{S}ToeBase": "{S}ToeBase",
            "{S}Shoulder": "{S}Shoulder",
            "{S}Arm": "{S}Arm",
            "{S}ForeArm": "{S}ForeArm",
            "{S}Hand": "{S}Hand",
            "{S}FingerBase": "{S}FingerBase",
            "{S}HandFinger1": "{s}Fingers",
        }
    ),
    # CMU ASF-derived names (131_xx): LeftHip/LeftKnee/..., LeftCollar, lowerback, Chest.
    "cmu_asf": _sided(
        {
            "Hips": "Hips",
            "LowerBack": "lowerback",
            "Spine": "Chest",
            "Spine1": "Chest2",
            "Neck": "lowerneck",
            "Neck1": "Neck",
            "Head": "Head",
            "{s}HipJoint": "{s}HipJoint",
            "{S}UpLeg": "{S}Hip",
            "{S}Leg": "{S}Knee",
            "{S}Foot": "{S}Ankle",
            "{S}ToeBase": "{S}Toe",
            "{S}Shoulder": "{S}Collar",
            "{S}Arm": "{S}Shoulder",
            "{S}ForeArm": "{S}Elbow",
            "{S}Hand": "{S}Wrist",
            "{S}FingerBase": "{s}hand",
            "{S}HandFinger1": "{s}Fingers",
        }
    ),
    # Mixamo (and the many rigs that copy it; the "mixamorig:" namespace is dropped on reading):
    # Spine, Spine1, Spine2 up the back, no hip joints, one neck bone.
    "mixamo": _sided(
        {
            "Hips": "Hips",
            "LowerBack": "Spine",
            "Spine": "Spine1",
            "Spine1": "Spine2",
            "Neck": "Neck",
            "Head": "Head",
            "{S}UpLeg": "{S}UpLeg",
            "{S}Leg": "{S}Leg",
            "{S}Foot": "{S}Foot",
            "{S}ToeBase": "{S}ToeBase",
            "{S}Shoulder": "{S}Shoulder",
            "{S}Arm": "{S}Arm",
            "{S}ForeArm": "{S}ForeArm",
            "{S}Hand": "{S}Hand",
        }
    ),
    "deepmimic": _sided(
        {
            "Hips": "root",
            "Spine": "chest",
            "Neck": "neck",
            "{S}UpLeg": "{l}_hip",
            "{S}Leg": "{l}_knee",
            "{S}Foot": "{l}_ankle",
            "{S}Arm": "{l}_shoulder",
            "{S}ForeArm": "{l}_elbow",
            "{S}Hand": "{l}_wrist",
        }
    ),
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
        raise InputError("The motion's skeleton matches no known joint naming (CMU, Mixamo, DeepMimic).")
    return best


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


def _feet(body) -> list[int]:
    return sorted({i for n, ks in cmu_bones(body).items() if re.search(r"(Foot|ToeBase)$", n) for i in ks})


def _floor_z(body, shape) -> float:
    return float(body.tpose_vertices(shape)[:, 2].min())


def finish_motion(body, shape, name, fps, deltas, root, meta, ground: str = "clip") -> Motion:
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
    return Motion(
        name=name,
        fps=float(fps),
        pose=pose,
        translation=root,
        bone_names=list(body.bone_names),
        floor_z=floor,
        meta=meta,
    )


def retarget(clip: SourceClip, body, shape: np.ndarray | None = None) -> Motion:
    """Retarget a source clip onto ``body`` (a BodyModel whose bones play the CMU bones: the one rig,
    ``load_body(BodyConfig())``, or Anny's ``cmu_mb``) for one shape. A source joint played by several
    bones (the five toes of Anny's rig) drives them all; bones no CMU bone maps to (twist bones, the
    extra spine and neck bones, fingers) follow their parents."""
    if clip.scheme not in JOINT_MAPS:
        raise InputError(
            f"The motion {clip.name!r} uses joint names deepcloth cannot map (CMU, Mixamo or DeepMimic names expected)."
        )
    table = JOINT_MAPS[clip.scheme]
    src_index = {n: k for k, n in enumerate(clip.joint_names)}
    bones = cmu_bones(body)
    pairs, cmu_name = {}, {}
    for tgt, src in table.items():
        if src in src_index and tgt in bones:
            for k in bones[tgt]:
                pairs[k] = src_index[src]
                cmu_name[k] = tgt
    for need in ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot"):
        if bone_index(body, need) not in pairs:  # ModelError when the body has no such bone
            raise InputError(f"The motion {clip.name!r} has no joint for the body's {need} bone.")
    parents = np.asarray(body.bone_parents)
    tj = tpose_joints(body, shape)
    c = clip.to_world
    src_rot, src_pos = clip.world()
    rest = clip.rest_positions()
    src_of: dict[int, int] = {}
    for t, s in pairs.items():  # a source joint played by several bones (toes): the first one aims
        src_of.setdefault(s, t)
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
            if _ALIGNED.search(cmu_name[k]):
                tip = src_tip(s)
                if tip is not None:
                    q = _min_rotation(tip[1], tip[0])
            deltas[:, k] = d @ q
        else:
            deltas[:, k] = deltas[:, p] if p >= 0 else np.eye(3)

    # Root translation: scale by leg length ratio.
    def leg(pos_fn, hip, knee, ankle):
        return np.linalg.norm(pos_fn(knee) - pos_fn(hip)) + np.linalg.norm(pos_fn(ankle) - pos_fn(knee))

    s_leg = np.mean(
        [leg(lambda n: rest[src_index[table[n]]], f"{sd}UpLeg", f"{sd}Leg", f"{sd}Foot") for sd in ("Left", "Right")]
    )
    t_leg = np.mean(
        [leg(lambda n: tj[bone_index(body, n)], f"{sd}UpLeg", f"{sd}Leg", f"{sd}Foot") for sd in ("Left", "Right")]
    )
    scale = t_leg / s_leg
    root = (src_pos[:, pairs[bone_index(body, "Hips")]] @ c.T) * scale
    meta = dict(
        source=clip.name, scheme=clip.scheme, scale=float(scale), source_fps=float(clip.fps), unit_m=float(clip.unit_m)
    )
    return finish_motion(body, shape, clip.name, clip.fps, deltas, root, meta)
