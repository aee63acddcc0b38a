"""The body-model protocol every part of deepcloth talks to.

A body model is a skinned template mesh with a UV atlas. Conventions everywhere in deepcloth:
meters, Z up, the body faces -Y (Anny's frame), float64 numpy arrays on the library side (torch
tensors only inside fitting and networks, via ``forward_torch``).

Shapes: V vertices, F triangles, J bones. ``pose`` is a (J, 3) array of axis-angle rotations, one
per bone, *relative to the model's T-pose* (all zeros = T-pose), expressed in each bone's rest frame
convention of the adapter. ``shape`` is the model's own shape vector (Anny: its 6 phenotype values
in [0, 1]; SMPL: betas). ``translation`` (3,) moves the root.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

# Body regions, derived from the skinning weights (one label per vertex). The integer of a region
# is its index in this tuple; the same names are used by segment, synth and the representation.
REGIONS: tuple[str, ...] = (
    "torso",
    "upper_arm",
    "forearm",
    "hand",
    "thigh",
    "shin",
    "foot",
    "head_neck",
)


@dataclass
class BodyOutput:
    """Result of one forward pass (a single pose or a batch of T poses)."""

    vertices: np.ndarray
    """(V, 3) or (T, V, 3) posed vertex positions, meters."""
    bone_transforms: np.ndarray
    """(J, 4, 4) or (T, J, 4, 4) world transforms of the bones."""
    joints: np.ndarray
    """(J, 3) or (T, J, 3) world positions of the bone heads."""
    skinning: np.ndarray = field(default=None)  # type: ignore[assignment]
    """(J, 4, 4) or (T, J, 4, 4): the transforms that skinning applies to T-pose points
    (posed bone world transform @ inverse T-pose bone world transform). Use this to move any point
    that is rigidly attached near the body: ``skin_points``."""


@runtime_checkable
class BodyModel(Protocol):
    name: str
    """'anny', 'smpl', 'smplx' ..."""
    faces: np.ndarray
    """(F, 3) int64 triangles."""
    face_uvs: np.ndarray
    """(F, 3, 2) float64 per-face-corner UV coordinates in [0, 1] (the UV atlas; seams allowed)."""
    bone_names: list[str]
    bone_parents: np.ndarray
    """(J,) int64, -1 for the root."""
    skin_weights: np.ndarray
    """(V, J) float64 dense linear-blend-skinning weights, rows sum to 1."""
    regions: np.ndarray
    """(V,) int64 index into ``REGIONS`` per vertex."""
    shape_size: int
    """Length of the shape vector."""

    def default_shape(self) -> np.ndarray:
        """The model's neutral shape vector."""

    def tpose_vertices(self, shape: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) vertices in the T-pose (arms horizontal, legs straight), root at the origin."""

    def forward(
        self,
        pose: np.ndarray | None = None,
        shape: np.ndarray | None = None,
        translation: np.ndarray | None = None,
    ) -> BodyOutput:
        """Pose the body. ``pose`` (J, 3) or (T, J, 3) axis-angle relative to the T-pose."""


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh; (V, 3) or (T, V, 3) vertices."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim == 3:
        return np.stack([vertex_normals(frame, faces) for frame in v])
    tri = v[faces]  # (F, 3, 3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def skin_points(points: np.ndarray, weights: np.ndarray, skinning: np.ndarray) -> np.ndarray:
    """Linear-blend-skin T-pose ``points`` (N, 3) with per-point bone ``weights`` (N, J) by the
    ``skinning`` transforms (J, 4, 4) of a ``BodyOutput``."""
    m = np.einsum("nj,jab->nab", weights, skinning)
    return np.einsum("nab,nb->na", m[:, :3, :3], points) + m[:, :3, 3]
