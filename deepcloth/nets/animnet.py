"""AnimNet (paper section 7): a garment's posed shape as a shift map, from its T-pose maps and the
posed body — and the PointNet baseline of the paper's Table 1.

AnimNet reads, per frame and in the garment's UV layout:

- the garment: its T-pose map (normal distance on the body atlas, position on the cylinder), its
  bi-distance field and mask;
- the posed body on the body atlas: position relative to the root joint and unit normal
  (``garment.tensors.body_arrays``; a cylinder garment reads the same atlas maps: much of a skirt's
  cylinder has no body under it, and its skinned shift map below carries the pose in its own layout);
- the garment skinned with the body's weights, read back into a shift map
  (``garment.animation.skin_maps``): the network predicts the correction of skinning (the residual),
  so an untrained or silent network is the skinning baseline and the loss spends its capacity on
  what skinning gets wrong (hanging, folds, swing);
- dynamics: the body's velocity over the last ``dynamics`` frames (world position differences of
  the body-atlas texels times the frame rate), so cloth can lag behind a body that stops.

It is a U-Net with ResNet basic blocks in the encoder (paper section 10: a ResNet-18 encoder with skip
connections; ``blocks`` and ``width`` set how much of it): a thin convolution at full resolution
(w/2 channels: full-resolution layers are what a CPU pays for), four stages at 1/2 … 1/16 (widths
w, 2w, 4w, 8w), a decoder of ×2 up-sampling, concatenation with the encoder's feature map of that
size and two convolutions (one thin one at full resolution), and a 3-channel head. The loss is Eq. 4's masked L1 on
the shift map (in units of the training set's residual scale).

All inputs and outputs are normalised inside the network (offsets and scales measured on the
training set, kept as buffers so they travel with the weights); callers give metres.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, ModelError
from deepcloth.garment.tensors import tpose_channels
from deepcloth.garment.types import Layout
from deepcloth.nets.weights import config_from_json


@dataclass(frozen=True)
class Config:
    """AnimNet's shape. Everything here is stored in the weights file's metadata."""

    layout: str = Layout.BODY_ATLAS.value
    """Layout family: 'body_atlas' or 'cylinder' (one network each)."""
    resolution: int = 128
    """Map size R (a power of two ≥ 32)."""
    width: int = 16
    """Channels of the first encoder stage (ResNet-18 has 64)."""
    blocks: tuple[int, ...] = (1, 1, 1, 1)
    """Residual blocks per encoder stage (ResNet-18: 2, 2, 2, 2)."""
    dynamics: int = 2
    """Frames of body velocity history the network reads (0: a static network, the ablation)."""
    residual: bool = True
    """Predict the correction of the skinned shift map (False: the shift map itself)."""

    def validate(self) -> None:
        if self.layout not in (Layout.BODY_ATLAS.value, Layout.CYLINDER.value):
            raise ConfigError(f"Unknown layout {self.layout!r}; choose body_atlas or cylinder.")
        r = int(self.resolution)
        if r < 32 or r & (r - 1):
            raise ConfigError(f"AnimNet's resolution must be a power of two ≥ 32, got {r}.")
        if self.width < 4 or not self.blocks or min(self.blocks) < 1 or len(self.blocks) > 5:
            raise ConfigError("AnimNet needs a width ≥ 4 and 1–5 stages of ≥ 1 block.")
        if r // 2 ** len(self.blocks) < 2:
            raise ConfigError(
                f"AnimNet with {len(self.blocks)} stages needs a resolution ≥ {2 ** (len(self.blocks) + 1)}."
            )
        if not 0 <= int(self.dynamics) <= 4:
            raise ConfigError(f"AnimNet's dynamics is 0–4 frames of history, got {self.dynamics}.")

    @property
    def garment_channels(self) -> int:
        return tpose_channels(self.layout) + 2

    @property
    def in_channels(self) -> int:
        """T-pose map + field + mask, body position + normal, skinned shift, velocity history."""
        return self.garment_channels + 6 + 3 + 3 * int(self.dynamics)

    def to_json(self) -> str:
        d = asdict(self)
        d["blocks"] = list(self.blocks)
        return json.dumps(d, sort_keys=True)

    @staticmethod
    def from_json(text: str) -> Config:
        return config_from_json(Config, text, "AnimNet")


# --------------------------------------------------------------------------------------------
# inputs (numpy, shared by training, the animate stage and the benchmark)
# --------------------------------------------------------------------------------------------


def velocity_maps(body: np.ndarray, root: np.ndarray, fps: float, history: int) -> np.ndarray:
    """(T, 3·history, R, R) body velocity maps: for k = 1 … history, the world position of every
    body-atlas texel at frame t−k+1 minus at t−k, times ``fps`` (m/s). Frames before the first
    repeat it (no velocity known)."""
    body = np.asarray(body, dtype=np.float32)
    t = body.shape[0]
    if history <= 0:
        return np.zeros((t, 0) + body.shape[2:], dtype=np.float32)
    valid = (np.abs(body[:, 3:6]).sum(1, keepdims=True) > 0).astype(np.float32)
    world = (body[:, :3] + np.asarray(root, dtype=np.float32)[:, :, None, None]) * valid
    out = []
    for k in range(1, history + 1):
        a = np.clip(np.arange(t) - k + 1, 0, None)
        b = np.clip(np.arange(t) - k, 0, None)
        out.append((world[a] - world[b]) * float(fps))
    return np.concatenate(out, axis=1).astype(np.float32)


def sequence_inputs(
    tpose: np.ndarray,
    field: np.ndarray,
    mask: np.ndarray,
    body: np.ndarray,
    root: np.ndarray,
    skinned_shift: np.ndarray,
    fps: float,
    dynamics: int,
) -> np.ndarray:
    """(T, C_in, R, R) float32 AnimNet inputs of one garment over T frames: ``tpose`` (C, R, R),
    ``field`` and ``mask`` (1, R, R), ``body`` (T, 6, R, R), ``root`` (T, 3), ``skinned_shift``
    (T, 3, R, R) channel-first (``skin_maps`` gives it channel-last; ``shift_to_tensor`` turns it)."""
    t = body.shape[0]
    garment = np.concatenate([tpose * mask, field, mask], axis=0).astype(np.float32)
    parts = [
        np.broadcast_to(garment, (t,) + garment.shape),
        np.asarray(body, dtype=np.float32),
        np.asarray(skinned_shift, dtype=np.float32) * mask[None],
        velocity_maps(body, root, fps, dynamics),
    ]
    return np.ascontiguousarray(np.concatenate(parts, axis=1))


# --------------------------------------------------------------------------------------------
# the networks
# --------------------------------------------------------------------------------------------


def _torch():
    import torch
    from torch import nn

    return torch, nn


def _module_classes():
    torch, nn = _torch()
    from deepcloth.nets.paramnet import basic_block, group_norm  # one ResNet block for both nets

    def conv_block(cin, cout):
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, 1, 1, bias=False),
            group_norm(nn, cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
            group_norm(nn, cout),
            nn.ReLU(inplace=True),
        )

    class AnimNet(nn.Module):
        """The network; :func:`create` and :func:`load` make one."""

        def __init__(self, cfg: Config):
            super().__init__()
            cfg.validate()
            self.cfg = cfg
            w, cin = cfg.width, cfg.in_channels
            s = max(w // 2, 4)  # the full-resolution layers are the costly ones on a CPU: keep them thin
            self.stem = nn.Sequential(nn.Conv2d(cin, s, 3, 1, 1), nn.ReLU(inplace=True))
            widths = [w * 2**i for i in range(len(cfg.blocks))]
            self.stages = nn.ModuleList()
            c = s
            for cout, n in zip(widths, cfg.blocks):
                blocks = [basic_block(nn, c, cout, 2)] + [basic_block(nn, cout, cout, 1) for _ in range(n - 1)]
                self.stages.append(nn.Sequential(*blocks))
                c = cout
            self.ups = nn.ModuleList()
            for skip in reversed(widths[:-1]):
                self.ups.append(conv_block(c + skip, skip))
                c = skip
            self.ups.append(nn.Sequential(nn.Conv2d(c + s, s, 3, 1, 1), nn.ReLU(inplace=True)))
            c = s
            self.head = nn.Conv2d(c, 3, 3, 1, 1)
            nn.init.zeros_(self.head.weight)  # starts as the skinning baseline (residual 0)
            nn.init.zeros_(self.head.bias)
            self.register_buffer("in_offset", torch.zeros(cin))
            self.register_buffer("in_scale", torch.ones(cin))
            self.register_buffer("out_scale", torch.ones(3))

        def set_normalisation(self, inputs, target, mask) -> None:
            """Per-channel offset and scale of the inputs (B, C_in, R, R) over the texels where a
            channel is not zero, and the scale of the target residual (B, 3, R, R) over the mask."""
            off, sc = [], []
            for k in range(inputs.shape[1]):
                v = inputs[:, k]
                v = v[v != 0]
                off.append(v.mean() if v.numel() > 1 else torch.zeros(()))
                sc.append(v.std() if v.numel() > 1 else torch.ones(()))
            self.in_offset.copy_(torch.stack(off))
            self.in_scale.copy_(torch.stack(sc).clamp_min(1e-4))
            m = mask.bool().expand_as(target)
            r = self.residual_of(inputs, target)
            self.out_scale.copy_(torch.stack([r[:, k][m[:, k]].abs().mean() for k in range(3)]).clamp_min(1e-4))

        def skinned_channels(self) -> slice:
            """Where the skinned shift map lies among the input channels."""
            g = self.cfg.garment_channels + 6
            return slice(g, g + 3)

        def skinned(self, inputs):
            return inputs[:, self.skinned_channels()]

        def residual_of(self, inputs, shift):
            return shift - self.skinned(inputs) if self.cfg.residual else shift

        def mask_of(self, inputs):
            g = self.cfg.garment_channels
            return inputs[:, g - 1 : g]

        def forward(self, inputs):
            """(B, C_in, R, R) inputs in metres → (B, 3, R, R) normalised residual (or shift)."""
            nz = (inputs != 0).to(inputs.dtype)
            x = (inputs - self.in_offset.view(1, -1, 1, 1)) / self.in_scale.view(1, -1, 1, 1) * nz
            feats = [self.stem(x)]
            for st in self.stages:
                feats.append(st(feats[-1]))
            h = feats[-1]
            for up, skip in zip(self.ups, reversed(feats[:-1])):
                h = nn.functional.interpolate(h, size=skip.shape[-2:], mode="bilinear", align_corners=False)
                h = up(torch.cat([h, skip], dim=1))
            return self.head(h)

        def predict(self, inputs):
            """(B, C_in, R, R) inputs → (B, 3, R, R) shift maps in metres (0 outside the mask)."""
            out = self(inputs) * self.out_scale.view(1, 3, 1, 1)
            if self.cfg.residual:
                out = out + self.skinned(inputs)
            return out * self.mask_of(inputs)

        def loss(self, inputs, shift):
            """Eq. 4: masked L1 between predicted and simulated shift maps (normalised units)."""
            mask = self.mask_of(inputs)
            gt = self.residual_of(inputs, shift) / self.out_scale.view(1, 3, 1, 1)
            n = (mask.sum() * 3).clamp_min(1.0)
            return ((self(inputs) - gt).abs() * mask).sum() / n

    class PointNet(nn.Module):
        """The paper's Table 1 baseline: per-vertex displacements from garment and body points. A
        shared MLP over the posed body's points (position relative to the root, velocity history)
        max-pooled into one body code; per garment vertex an MLP of its skinned position, its T-pose
        position and the body code predicts its correction of skinning (world axes, metres)."""

        def __init__(self, cfg: PointNetConfig):
            super().__init__()
            cfg.validate()
            self.cfg = cfg
            w = cfg.width
            bin_ = 3 + 3 * cfg.dynamics
            self.body_mlp = nn.Sequential(
                nn.Linear(bin_, w), nn.ReLU(), nn.Linear(w, 2 * w), nn.ReLU(), nn.Linear(2 * w, 4 * w)
            )
            self.vertex_mlp = nn.Sequential(
                nn.Linear(6 + 4 * w, 4 * w), nn.ReLU(), nn.Linear(4 * w, 2 * w), nn.ReLU(), nn.Linear(2 * w, 3)
            )
            nn.init.zeros_(self.vertex_mlp[-1].weight)
            nn.init.zeros_(self.vertex_mlp[-1].bias)
            self.register_buffer("body_scale", torch.ones(bin_))
            self.register_buffer("vertex_scale", torch.ones(6))
            self.register_buffer("out_scale", torch.ones(3))

        def set_normalisation(self, body_pts, vertex_feats, residual) -> None:
            self.body_scale.copy_(body_pts.reshape(-1, body_pts.shape[-1]).std(0).clamp_min(1e-4))
            self.vertex_scale.copy_(vertex_feats.reshape(-1, 6).std(0).clamp_min(1e-4))
            self.out_scale.copy_(residual.reshape(-1, 3).abs().mean(0).clamp_min(1e-4))

        def forward(self, body_pts, vertex_feats):
            """(B, P, 3+3d) body points, (B, N, 6) vertex features → (B, N, 3) normalised residual."""
            code = self.body_mlp(body_pts / self.body_scale).max(dim=1).values
            code = code[:, None, :].expand(-1, vertex_feats.shape[1], -1)
            return self.vertex_mlp(torch.cat([vertex_feats / self.vertex_scale, code], dim=-1))

        def predict(self, body_pts, vertex_feats):
            """Skinned positions (world, relative to the root) + the predicted correction."""
            return vertex_feats[..., :3] + self(body_pts, vertex_feats) * self.out_scale

        def loss(self, body_pts, vertex_feats, target):
            gt = (target - vertex_feats[..., :3]) / self.out_scale
            return (self(body_pts, vertex_feats) - gt).abs().mean()

    return AnimNet, PointNet


@dataclass(frozen=True)
class PointNetConfig:
    """The PointNet baseline's shape (stored with its weights)."""

    layout: str = Layout.BODY_ATLAS.value
    width: int = 64
    """Channels of the first layer (the body code has 4 × width)."""
    dynamics: int = 2
    """Frames of body velocity history per body point."""
    body_points: int = 1024
    """Body vertices sampled (a fixed, seeded subset) for the body code."""

    def validate(self) -> None:
        if self.layout not in (Layout.BODY_ATLAS.value, Layout.CYLINDER.value):
            raise ConfigError(f"Unknown layout {self.layout!r}; choose body_atlas or cylinder.")
        if self.width < 4 or self.body_points < 16 or not 0 <= int(self.dynamics) <= 4:
            raise ConfigError("PointNet needs a width ≥ 4, ≥ 16 body points and 0–4 frames of history.")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_json(text: str) -> PointNetConfig:
        return config_from_json(PointNetConfig, text, "PointNet")


def body_point_ids(n_vertices: int, count: int) -> np.ndarray:
    """The fixed, seeded subset of body vertices the PointNet reads."""
    rng = np.random.default_rng(0)
    return np.sort(rng.choice(n_vertices, size=min(count, n_vertices), replace=False))


def pointnet_inputs(
    body_vertices: np.ndarray,
    root: np.ndarray,
    skinned: np.ndarray,
    tpose_vertices: np.ndarray,
    fps: float,
    cfg: PointNetConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """(body points (T, P, 3+3d), vertex features (T, N, 6)) float32 of one garment over T frames:
    posed body vertices (T, V, 3) relative to the root (T, 3) with their velocity history, and per
    garment vertex its skinned position relative to the root and its T-pose position."""
    bv = np.asarray(body_vertices, dtype=np.float64)
    t = bv.shape[0]
    ids = body_point_ids(bv.shape[1], cfg.body_points)
    pts = bv[:, ids]
    root = np.asarray(root, dtype=np.float64)
    parts = [pts - root[:, None]]
    for k in range(1, int(cfg.dynamics) + 1):
        a = np.clip(np.arange(t) - k + 1, 0, None)
        b = np.clip(np.arange(t) - k, 0, None)
        parts.append((pts[a] - pts[b]) * float(fps))
    body = np.concatenate(parts, axis=-1).astype(np.float32)
    tp = np.broadcast_to(np.asarray(tpose_vertices, dtype=np.float64), (t,) + np.shape(tpose_vertices))
    vert = np.concatenate([np.asarray(skinned) - root[:, None], tp], axis=-1).astype(np.float32)
    return body, vert


_CLASSES = None


def network_classes():
    """(AnimNet, PointNet) torch module classes (built on first use: importing needs no torch)."""
    global _CLASSES
    if _CLASSES is None:
        _CLASSES = _module_classes()
    return _CLASSES


NETWORKS = {"animnet": Config, "pointnet": PointNetConfig}


def create(cfg: Config | PointNetConfig = Config(), seed: int = 0):
    """A fresh AnimNet (or PointNet, for a ``PointNetConfig``) with seeded initial weights."""
    torch, _ = _torch()
    anim, point = network_classes()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        return point(cfg) if isinstance(cfg, PointNetConfig) else anim(cfg)


def network_name(net) -> str:
    return "pointnet" if isinstance(net.cfg, PointNetConfig) else "animnet"


def stored_config(path: str | Path, network: str = "animnet"):
    """The config a weights file of ``network`` ('animnet' or 'pointnet') was written with."""
    from deepcloth.nets.weights import read_metadata

    meta = read_metadata(path)
    if meta.get("network") != network or "config" not in meta:
        raise ModelError(f"{str(path)!r} does not hold {network} weights (its metadata names no {network} config).")
    return NETWORKS[network].from_json(meta["config"])


def load(path: str | Path, network: str = "animnet"):
    """The network (eval mode) of a weights file written by :func:`save`; every tensor is checked
    by name and shape (a wrong or damaged file is a ModelError naming the tensor)."""
    from deepcloth.nets.weights import load_tensors

    cfg = stored_config(path, network)
    net = create(cfg)
    tensors, _ = load_tensors(path, expected={k: tuple(v.shape) for k, v in net.state_dict().items()})
    net.load_state_dict(tensors)
    net.eval()
    return net


def save(path: str | Path, net, metadata: dict[str, str] | None = None) -> None:
    """Write the network as one safetensors file (its config in the metadata)."""
    from deepcloth.nets.weights import save_tensors

    meta = {"network": network_name(net), "config": net.cfg.to_json(), **(metadata or {})}
    save_tensors(path, dict(net.state_dict()), meta)


def parameter_count(net) -> int:
    return int(sum(p.numel() for p in net.parameters()))


class Predictor:
    """AnimNet's forward pass for inference, batched over frames: ONNX Runtime when it is installed
    (the network exported once in memory; 2–3× faster than eager torch on a CPU), else torch with
    channels-last tensors. ``__call__`` takes (B, C_in, R, R) float32 inputs and gives (B, 3, R, R)
    shift maps in metres (``AnimNet.predict``)."""

    def __init__(self, net, threads: int = 0, runtime: str = "auto"):
        import os

        torch, _ = _torch()
        self.net = net.eval()
        self.runtime = "torch"
        self.threads = int(threads) or max(1, min(torch.get_num_threads(), os.cpu_count() or 1))
        if runtime in ("auto", "onnxruntime"):
            try:
                self._session = self._export()
                self.runtime = "onnxruntime"
            except Exception as err:  # no onnxruntime / onnx, or an export torch cannot make: torch runs it
                if runtime == "onnxruntime":
                    raise ConfigError(f"AnimNet cannot run on onnxruntime here: {err}") from None
        if self.runtime == "torch":
            self.net = self.net.to(memory_format=torch.channels_last)

    def _export(self):
        import io
        import warnings

        import onnxruntime as ort

        torch, nn = _torch()

        class _Predict(nn.Module):
            def __init__(self, net):
                super().__init__()
                self.net = net

            def forward(self, x):
                return self.net.predict(x)

        r, c = self.net.cfg.resolution, self.net.cfg.in_channels
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                _Predict(self.net),
                (torch.zeros(1, c, r, r),),
                buf,
                input_names=["x"],
                output_names=["shift"],
                dynamic_axes={"x": {0: "frames"}, "shift": {0: "frames"}},
                opset_version=17,
                dynamo=False,
            )
        so = ort.SessionOptions()
        so.intra_op_num_threads = self.threads
        so.log_severity_level = 3
        return ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])

    def __call__(self, inputs: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(inputs, dtype=np.float32)
        if self.runtime == "onnxruntime":
            return self._session.run(None, {"x": x})[0]
        torch, _ = _torch()
        with torch.inference_mode():
            t = torch.from_numpy(x).contiguous(memory_format=torch.channels_last)
            return self.net.predict(t).contiguous().numpy()
