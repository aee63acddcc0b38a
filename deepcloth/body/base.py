"""The body-model protocol every part of deepcloth talks to.

A body model is a skinned template mesh with a UV atlas. Conventions everywhere in deepcloth:
meters, Z up, the body faces -Y (Anny's frame), float64 numpy arrays on the library side (torch
tensors only inside fitting and networks, via ``forward_torch``).

Shapes: V vertices, F triangles, J bones. ``pose`` is a (J, 3) array of axis-angle rotations, one
per bone, *relative to the model's T-pose* (all zeros = T-pose), in the SMPL convention for every
adapter: with G_c the world rotation of bone c relative to the T-pose, G_c = G_parent @ R(pose[c]) and
G_root = R(pose[0]), i.e. each axis-angle is in the world axes of the T-pose as carried by the parent
bone; each bone rotates about its own head. ``shape`` is the model's own shape vector (Anny: its 6
phenotype values in [0, 1]; SMPL: betas). ``translation`` (3,) is the world position of the root
bone's head (at the origin in the zero pose). See docs/body.md.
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


SEMANTIC_JOINTS: tuple[str, ...] = (
    "pelvis",
    "spine",
    "neck",
    "head",
    "l_shoulder",
    "r_shoulder",
    "l_elbow",
    "r_elbow",
    "l_wrist",
    "r_wrist",
    "l_hip",
    "r_hip",
    "l_knee",
    "r_knee",
    "l_ankle",
    "r_ankle",
)
"""Semantic joints every body model maps to one of its bones (align and retargeting use them);
``l_`` is the person's left (+X)."""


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


@runtime_checkable
class ArticulatedBodyModel(BodyModel, Protocol):
    """What the real adapters (Anny, SMPL / SMPL-X) offer beyond ``BodyModel``; fitting, retargeting
    and synthesis may rely on it (simple test bodies need only ``BodyModel``)."""

    bone_regions: np.ndarray
    """(J,) index into ``REGIONS`` of each bone."""

    def rest_vertices(self, shape: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) the model's own rest pose (Anny: its A-pose in Anny's frame; SMPL: the T-pose)."""

    def tpose_joints(self, shape: np.ndarray | None = None) -> np.ndarray:
        """(J, 3) bone heads in the zero pose (root at the origin)."""

    def forward_torch(self, pose=None, shape=None, translation=None) -> dict:
        """``forward`` on torch float64 tensors with autograd: a dict with vertices (B, V, 3), joints
        (B, J, 3), bone_transforms and skinning (B, J, 4, 4), tpose_vertices."""

    def semantic_joints(self) -> dict[str, int]:
        """Bone index of pelvis, spine, neck, head, l/r_shoulder, l/r_elbow, l/r_wrist, l/r_hip,
        l/r_knee, l/r_ankle (``l_`` = the person's left, +X)."""

    def bone_index(self, name: str) -> int:
        """Index of a bone by name (ModelError when absent)."""

    def shape_from_dict(self, values: dict[str, float]) -> np.ndarray:
        """Shape vector from named values (Anny: phenotypes; SMPL: beta0, beta1, ...)."""

    def vertex_normals(self, vertices: np.ndarray) -> np.ndarray:
        """(V, 3) or (T, V, 3) unit normals of posed vertices."""


def tpose_joints(body, shape=None) -> np.ndarray:
    """(J, 3) joint heads of ``body`` in its T-pose for ``shape`` (the model's own method when it
    has one, else a forward pass at the zero pose)."""
    if hasattr(body, "tpose_joints"):
        return body.tpose_joints(shape)
    return body.forward(None, shape).joints


def skin_points(points: np.ndarray, weights: np.ndarray, skinning: np.ndarray) -> np.ndarray:
    """Linear-blend-skin T-pose ``points`` (N, 3) with per-point bone ``weights`` (N, J) by the
    ``skinning`` transforms (J, 4, 4) of a ``BodyOutput``."""
    m = np.einsum("nj,jab->nab", weights, skinning)
    return np.einsum("nab,nb->na", m[:, :3, :3], points) + m[:, :3, 3]


def regions_from_weights(skin_weights: np.ndarray, bone_regions: np.ndarray) -> np.ndarray:
    """Body-region label per vertex: sum the (V, J) skinning weights over the bones of each region
    (``bone_regions`` (J,) gives each bone's index into ``REGIONS``) and take the argmax."""
    w = np.asarray(skin_weights, dtype=np.float64)
    per_region = np.zeros((w.shape[0], len(REGIONS)))
    for r in range(len(REGIONS)):
        per_region[:, r] = w[:, np.asarray(bone_regions) == r].sum(axis=1)
    return np.argmax(per_region, axis=1).astype(np.int64)


# --- shared kinematics (torch; used by the adapters' forward_torch) -------------------------------


def rotvec_to_rotmat_torch(rotvec):
    """(..., 3) axis-angle → (..., 3, 3) rotation matrices (Rodrigues), smooth at zero."""
    import torch

    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-12
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    # sin(t)/t and (1 - cos t)/t^2 with their Taylor series near zero.
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def rotmat_to_rotvec(rotmats: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 3) axis-angle (numpy, via scipy)."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotmats, dtype=np.float64)
    return Rotation.from_matrix(r.reshape(-1, 3, 3)).as_rotvec().reshape(r.shape[:-2] + (3,))


class KinematicTree:
    """Bones grouped by depth so that forward kinematics is one batched product per depth level."""

    def __init__(self, parents: np.ndarray):
        parents = np.asarray(parents, dtype=np.int64)
        roots = np.flatnonzero(parents < 0)
        if len(roots) != 1 or roots[0] != 0:
            raise ValueError("expected a single root bone at index 0")
        depth = np.zeros(len(parents), dtype=np.int64)
        for j in range(1, len(parents)):
            if parents[j] >= j:
                raise ValueError("bone parents must come before their children")
            depth[j] = depth[parents[j]] + 1
        self.parents = parents
        self.levels = [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]
        order = np.concatenate(self.levels)
        self.inverse_order = np.argsort(order)
        # Position of each bone's parent inside the previous level's block.
        self.parent_local = []
        for d in range(1, len(self.levels)):
            prev = {int(b): i for i, b in enumerate(self.levels[d - 1])}
            self.parent_local.append(np.array([prev[int(parents[b])] for b in self.levels[d]]))

    def chain(self, local_rot, offsets, root_position):
        """World rotations and heads from local rotations.

        ``local_rot`` (..., J, 3, 3): R_c with G_c = G_p R_c (G_0 = R_0); ``offsets`` (..., J, 3):
        head offsets from the parent's head in the parent's unrotated frame (h_c = h_p + G_p o_c);
        ``root_position`` (..., 3). Returns G (..., J, 3, 3) and heads (..., J, 3)."""
        import torch

        g_levels = [local_rot[..., self.levels[0], :, :]]
        h_levels = [root_position[..., None, :]]
        for d in range(1, len(self.levels)):
            idx = self.levels[d]
            pl = self.parent_local[d - 1]
            g_p = g_levels[-1][..., pl, :, :]
            h_p = h_levels[-1][..., pl, :]
            g_levels.append(g_p @ local_rot[..., idx, :, :])
            h_levels.append(h_p + (g_p @ offsets[..., idx, :, None])[..., 0])
        g = torch.cat(g_levels, dim=-3)[..., self.inverse_order, :, :]
        h = torch.cat(h_levels, dim=-2)[..., self.inverse_order, :]
        return g, h


def lbs_premultiply(points, weights):
    """[w_vj * (p_v, 1)_k] as a dense (V, 4J) matrix: reuse it in ``lbs_torch(..., premultiplied=)``
    when the same points are skinned many times."""
    import torch

    p = points.reshape(-1, 3)
    ph = torch.cat([p, torch.ones(p.shape[0], 1, dtype=p.dtype, device=p.device)], dim=1)
    w = weights.to_dense() if weights.is_sparse else weights
    return (w[:, :, None] * ph[:, None, :]).reshape(p.shape[0], -1)


def lbs_torch(points, weights, rotations, translations, premultiplied=None):
    """Linear-blend skinning, batched: ``points`` (V, 3) shared by the batch or (B, V, 3), ``weights``
    (V, J) dense or a torch sparse COO matrix, ``rotations`` (B, J, 3, 3), ``translations``
    (B, J, 3) → (B, V, 3). Shared points: one matrix product for the whole batch,
    [w_vj p_vk] (V, 4J) @ [M_bjak] (4J, 3B), so no per-vertex matrices are formed;
    ``premultiplied`` is that (V, 4J) matrix from ``lbs_premultiply`` when already known."""
    import torch

    b, j = rotations.shape[:2]
    m = torch.cat([rotations, translations[..., None]], dim=-1)  # (B, J, 3, 4)
    shared = points.dim() == 2 or points.shape[0] == 1
    if shared and (premultiplied is not None or b > 4):  # small batches: per-vertex blend is cheaper
        p = points.reshape(-1, 3)
        n_v = p.shape[0]
        ph = torch.cat([p, torch.ones(n_v, 1, dtype=p.dtype, device=p.device)], dim=1)  # (V, 4)
        mt = m.permute(1, 3, 0, 2).reshape(j * 4, b * 3)
        if premultiplied is not None:
            out = premultiplied @ mt
        elif weights.is_sparse:
            w = weights.coalesce()
            (rows, cols), vals = w.indices(), w.values()
            k = torch.arange(4, device=p.device)
            idx = torch.stack([rows[:, None].expand(-1, 4).reshape(-1), (cols[:, None] * 4 + k).reshape(-1)])
            wp = torch.sparse_coo_tensor(
                idx, (vals[:, None] * ph[rows]).reshape(-1), (n_v, j * 4), check_invariants=False
            )
            out = torch.sparse.mm(wp, mt)
        else:
            out = (weights[:, :, None] * ph[:, None, :]).reshape(n_v, j * 4) @ mt
        return out.reshape(n_v, b, 3).permute(1, 0, 2)
    if shared:
        points = points.reshape(1, -1, 3)
    m = m.reshape(b, j, 12).permute(1, 0, 2).reshape(j, b * 12)
    blended = torch.sparse.mm(weights, m) if weights.is_sparse else weights @ m
    blended = blended.reshape(-1, b, 3, 4).permute(1, 0, 2, 3)  # (B, V, 3, 4)
    return (blended[..., :3] * points[..., None, :]).sum(-1) + blended[..., 3]
