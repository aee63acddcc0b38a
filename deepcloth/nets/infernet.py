"""3DInferNet (paper section 6, Eq. 3, Fig. 6): a posed, possibly partial garment scan → its latent code z.

Two PointNet branches read point sets in the posed body's root frame (the fit's root transform,
scale and translation undone, so a turned or shifted scan reads like an upright one):

- the garment branch: a fixed number of points sampled evenly from the segmented garment (voxel
  thinned first, so the density of the scanner or of the mesh does not matter), each with its
  position and its offset to the nearest posed body point (how far the cloth stands off the body:
  looseness is read directly, not learnt from absolute positions);
- the body branch: a fixed, seeded subset of the posed body's vertices (the same ids for every
  garment, so the branch sees the pose and the shape).

Each branch is a shared MLP and a max-pool; the two codes are concatenated and fully connected
layers give z (standardised inside the network by the training codes' per-dimension mean and spread,
kept as buffers). The loss is Eq. 3: L1 between predicted and true code (in those standardised units,
so that every latent dimension counts alike). The code decodes with ParamNet into complete T-pose maps
(``nets.space.GarmentSpace.decode``): what the scanner did not see comes from what garments look like.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, ModelError
from deepcloth.garment.types import Layout
from deepcloth.nets.weights import config_from_json

VOXEL = 0.01
"""Voxel size (m) the garment points are thinned with before sampling (even density)."""


@dataclass(frozen=True)
class Config:
    """InferNet's shape (stored in the weights file's metadata)."""

    layout: str = Layout.BODY_ATLAS.value
    """Layout family whose ParamNet code it predicts: 'body_atlas' or 'cylinder'."""
    latent: int = 256
    """Size of z (ParamNet's latent)."""
    points: int = 1024
    """Garment points per scan."""
    body_points: int = 1024
    """Body vertices read (a fixed, seeded subset)."""
    width: int = 64
    """Channels of each branch's first layer (the pooled codes have 4 × width)."""

    def validate(self) -> None:
        if self.layout not in (Layout.BODY_ATLAS.value, Layout.CYLINDER.value):
            raise ConfigError(f"Unknown layout {self.layout!r}; choose body_atlas or cylinder.")
        if self.width < 4 or self.points < 16 or self.body_points < 16 or self.latent < 1:
            raise ConfigError("InferNet needs a width ≥ 4, ≥ 16 garment and body points and a latent ≥ 1.")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_json(text: str) -> Config:
        return config_from_json(Config, text, "InferNet")


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------


def root_frame(points: np.ndarray, root_transform: np.ndarray) -> np.ndarray:
    """Points (…, 3) in the posed root's frame: the inverse of the root joint's skinning transform
    (rotation, the fit's scale and translation) applied to them."""
    m = np.asarray(root_transform, dtype=np.float64)
    a = m[:3, :3]
    return (np.asarray(points, dtype=np.float64) - m[:3, 3]) @ np.linalg.inv(a).T


def body_point_ids(n_vertices: int, count: int) -> np.ndarray:
    """The fixed, seeded subset of body vertices the body branch reads."""
    rng = np.random.default_rng(1)
    return np.sort(rng.choice(n_vertices, size=min(count, n_vertices), replace=False))


def thin_points(points: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    """One point per occupied voxel (open3d's voxel average): density no longer depends on where
    the cameras stood or how finely the mesh is triangulated."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pcd.voxel_down_sample(float(voxel)).points)


def piece_points(vertices: np.ndarray, faces: np.ndarray, n: int = 20_000, seed: int = 0) -> np.ndarray:
    """Area-uniform samples of a segmented scan garment (a mesh), as the scanner's points stand in."""
    from deepcloth.geometry import surface_samples

    return surface_samples(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), n, seed)


def make_inputs(
    garment_points: np.ndarray,
    body_vertices: np.ndarray,
    root_transform: np.ndarray,
    cfg: Config,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(garment features (P, 6), body points (B, 3)) float32 of one posed garment: the garment points
    (scan frame) thinned and resampled to ``cfg.points``, each with its position in the root frame and
    its offset to the nearest of the body points; the body's fixed vertex subset in the root frame."""
    from scipy.spatial import cKDTree

    gp = thin_points(garment_points)
    if len(gp) < 8:
        raise ModelError("InferNet needs at least 8 voxels of garment points; this garment is almost empty.")
    pick = rng.choice(len(gp), size=cfg.points, replace=len(gp) < cfg.points)
    g = root_frame(gp[pick], root_transform)
    bv = np.asarray(body_vertices, dtype=np.float64)
    b = root_frame(bv[body_point_ids(len(bv), cfg.body_points)], root_transform)
    dense = root_frame(bv, root_transform)
    _, idx = cKDTree(dense).query(g)
    feats = np.concatenate([g, g - dense[idx]], axis=1)
    return feats.astype(np.float32), b.astype(np.float32)


# --------------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------------


def _module_class():
    import torch
    from torch import nn

    def branch(cin: int, w: int):
        return nn.Sequential(
            nn.Linear(cin, w), nn.ReLU(), nn.Linear(w, 2 * w), nn.ReLU(), nn.Linear(2 * w, 4 * w), nn.ReLU()
        )

    class InferNet(nn.Module):
        """Garment branch + body branch (shared MLPs, max-pooled), fused by fully connected layers → z."""

        def __init__(self, cfg: Config):
            super().__init__()
            cfg.validate()
            self.cfg = cfg
            w = cfg.width
            self.garment = branch(6, w)
            self.body = branch(3, w)
            self.fuse = nn.Sequential(
                nn.Linear(8 * w, 8 * w), nn.ReLU(), nn.Linear(8 * w, 8 * w), nn.ReLU(), nn.Linear(8 * w, cfg.latent)
            )
            self.register_buffer("garment_scale", torch.ones(6))
            self.register_buffer("body_scale", torch.ones(3))
            self.register_buffer("z_mean", torch.zeros(cfg.latent))
            self.register_buffer("z_scale", torch.ones(cfg.latent))

        def set_normalisation(self, garment, body, z) -> None:
            """Input scales and the code's mean and spread, measured on the training set."""
            self.garment_scale.copy_(garment.reshape(-1, 6).std(0).clamp_min(1e-4))
            self.body_scale.copy_(body.reshape(-1, 3).std(0).clamp_min(1e-4))
            self.z_mean.copy_(z.mean(0))
            self.z_scale.copy_(z.std(0).clamp_min(1e-4))

        def forward(self, garment, body):
            """(B, P, 6) garment features, (B, Q, 3) body points → (B, latent) standardised code."""
            g = self.garment(garment / self.garment_scale).max(dim=1).values
            b = self.body(body / self.body_scale).max(dim=1).values
            return self.fuse(torch.cat([g, b], dim=1))

        def predict(self, garment, body):
            """The code z itself (ParamNet's units)."""
            return self(garment, body) * self.z_scale + self.z_mean

        def loss(self, garment, body, z):
            """Eq. 3: L1 between the predicted and the true code (standardised units)."""
            return (self(garment, body) - (z - self.z_mean) / self.z_scale).abs().mean()

    return InferNet


_CLASS = None


def network_class():
    """The torch module class (built on first use: importing this module needs no torch)."""
    global _CLASS
    if _CLASS is None:
        _CLASS = _module_class()
    return _CLASS


def create(cfg: Config = Config(), seed: int = 0):
    """A fresh InferNet with seeded initial weights."""
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        return network_class()(cfg)


def default_weights(layout: str) -> Path:
    from deepcloth.nets.space import WEIGHTS_DIR

    return WEIGHTS_DIR / f"infernet_{layout}.safetensors"


def stored_config(path: str | Path) -> Config:
    from deepcloth.nets.weights import read_metadata

    meta = read_metadata(path)
    if meta.get("network") != "infernet" or "config" not in meta:
        raise ModelError(f"{str(path)!r} does not hold InferNet weights (its metadata names no infernet config).")
    return Config.from_json(meta["config"])


def load(path: str | Path):
    """The network (eval mode) of a weights file written by :func:`save`, every tensor checked."""
    from deepcloth.nets.weights import load_tensors

    net = create(stored_config(path))
    tensors, _ = load_tensors(path, expected={k: tuple(v.shape) for k, v in net.state_dict().items()})
    net.load_state_dict(tensors)
    net.eval()
    return net


def save(path: str | Path, net, metadata: dict[str, str] | None = None) -> None:
    from deepcloth.nets.weights import save_tensors

    save_tensors(path, dict(net.state_dict()), {"network": "infernet", "config": net.cfg.to_json(), **(metadata or {})})


def predict_code(net, garment_points, body_vertices, root_transform, draws: int = 4, seed: int = 0) -> np.ndarray:
    """z (latent,) of one scanned garment: the mean prediction over ``draws`` resamplings of its
    points (the sampling's noise averages out)."""
    import torch

    rng = np.random.default_rng(seed)
    ins = [make_inputs(garment_points, body_vertices, root_transform, net.cfg, rng) for _ in range(max(1, draws))]
    g = torch.from_numpy(np.stack([a for a, _ in ins]))
    b = torch.from_numpy(np.stack([c for _, c in ins]))
    with torch.no_grad():
        return net.predict(g, b).double().numpy().mean(0)
