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

Modules: ``clips`` (the two clip types, pose conversions, resampling / trimming / blending, looping,
arm clearance), ``readers`` (BVH, DeepMimic), ``retargeting`` (joint maps, ``retarget``) and
``library`` (procedural clips, the built-in clips by name, ``load_motion``). Every public name is
importable from ``deepcloth.body.motion``. Motions are written in CMU bone names and play on any rig
that maps them (``cmu_bones``): Anny's own rig, the one rig (docs/body.md, "One rig"), and ``cmu_mb``.
"""

from __future__ import annotations

from deepcloth.body.motion.clips import (
    Motion,
    SourceClip,
    arm_clearance,
    blend_from_rest,
    bone_index,
    cmu_bones,
    fk_joints,
    loop_clip,
    pose_to_world_deltas,
    resample,
    sample_frames,
    start_from_pose,
    trim,
    world_deltas_to_pose,
)
from deepcloth.body.motion.library import (
    MOTIONS_DIR,
    PROCEDURAL,
    PROCEDURAL_SECONDS,
    builtin_clips,
    load_motion,
    motion_names,
    procedural,
    read_pose_file,
    resolve_motion_name,
)
from deepcloth.body.motion.readers import (
    BVH_TO_WORLD,
    DEEPMIMIC_TO_WORLD,
    parse_bvh,
    read_bvh,
    read_clip,
    read_deepmimic,
)
from deepcloth.body.motion.retargeting import JOINT_MAPS, detect_scheme, finish_motion, retarget

__all__ = [
    "BVH_TO_WORLD",
    "DEEPMIMIC_TO_WORLD",
    "JOINT_MAPS",
    "MOTIONS_DIR",
    "PROCEDURAL",
    "PROCEDURAL_SECONDS",
    "Motion",
    "SourceClip",
    "arm_clearance",
    "blend_from_rest",
    "bone_index",
    "cmu_bones",
    "builtin_clips",
    "detect_scheme",
    "finish_motion",
    "fk_joints",
    "load_motion",
    "loop_clip",
    "motion_names",
    "parse_bvh",
    "pose_to_world_deltas",
    "procedural",
    "read_pose_file",
    "resolve_motion_name",
    "read_bvh",
    "read_clip",
    "read_deepmimic",
    "resample",
    "retarget",
    "sample_frames",
    "start_from_pose",
    "trim",
    "world_deltas_to_pose",
]
