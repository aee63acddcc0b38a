"""ParamNet (paper section 5): a garment's masked T-pose UV map ↔ a latent code z.

One network per layout family. The map it reads and writes is the distance along each texel's
ray: the normal distance on the body atlas, and on the cylinder the horizontal distance of the
stored position from the axis (a T-pose cylinder texel stores where its horizontal ray from the axis
meets the garment, so that one number is the whole position: ``tensors_to_maps`` puts it back on the
ray of the garment type's layout). The 3-channel positions asked the network to draw x = r cos θ and
y = r sin θ over the disk and a height it could only get wrong, each normalised by its spread
(0.10–0.28 m against 0.056 m for the distance): on the committed test skirt its map missed by 83 mm
mean where both masks have the texel (docs/paramnet.md). The encoder reads that map, zeroed
outside the mask, and the mask's bi-distance field; it is
ResNet-18 shaped (a stride-2 stem and a stride-2 pool, then four stages of two basic residual blocks
at widths w, 2w, 4w, 8w), and a linear layer turns the last 4×4 feature map into z. The decoder is
a linear layer back to 8w×4×4 and stacked ×2 up-sampling + convolution blocks to the resolution,
with two heads: the map and the bi-distance field (decoding takes ``field > 0`` as the mask). The
losses are the masked L1 terms of Eq. 2.

Maps are normalised inside the network (per-channel offset and scale measured on the training
set, kept as buffers so they travel with the weights): callers give and get maps in metres and the
field in the representation's units.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, ModelError
from deepcloth.garment.types import Layout


@dataclass(frozen=True)
class Config:
    """ParamNet's shape. Everything here is stored in the weights file's metadata."""

    layout: str = Layout.BODY_ATLAS.value
    """Layout family: 'body_atlas' (upper garments, pants, jumpsuits) or 'cylinder' (skirts, dresses)."""
    resolution: int = 128
    """Map size R (a power of two ≥ 16); the representation's resolution."""
    latent: int = 256
    """Size N of the latent code z."""
    width: int = 16
    """Channels of the first encoder stage (ResNet-18 has 64; 16 trains on a 2-core CPU)."""
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    """Residual blocks per encoder stage (ResNet-18: 2, 2, 2, 2)."""
    field_weight: float = 1.0
    """Weight of the field term against the map term (Eq. 2 adds them)."""
    boundary_weight: float = 4.0
    """Extra weight of the field's L1 at the mask's border: each texel's term is multiplied by
    1 + boundary_weight · exp(−d / 1.5) with d its distance to the border in texels (0: Eq. 2 as
    written). A one-texel shift of the border costs a garment ~10 % of its mask IoU at R = 128, and
    the plain L1 over the whole field spends most of its weight far from the border."""
    field_target: str = "bidistance"
    """What the mask head reads and learns: 'bidistance' (the field of Eq. 1) or 'binary' (the
    mask as ±1: the ablation of paper Fig. 5)."""

    def validate(self) -> None:
        if self.layout not in (Layout.BODY_ATLAS.value, Layout.CYLINDER.value):
            raise ConfigError(f"Unknown layout {self.layout!r}; choose body_atlas or cylinder.")
        r = int(self.resolution)
        if r < 16 or r & (r - 1):
            raise ConfigError(f"ParamNet's resolution must be a power of two ≥ 16, got {r}.")
        if self.field_target not in ("bidistance", "binary"):
            raise ConfigError(f"Unknown field target {self.field_target!r}; choose bidistance or binary.")
        if self.latent < 1 or self.width < 1 or not self.blocks or min(self.blocks) < 1:
            raise ConfigError("ParamNet needs a positive latent size, width and block counts.")

    @property
    def map_channels(self) -> int:
        """Channels of the map the network reads and writes: one distance along the texel's ray in
        both families (the cylinder's 3-channel positions are turned into it by ``ray_distance``)."""
        return 1

    def to_json(self) -> str:
        d = asdict(self)
        d["blocks"] = list(self.blocks)
        return json.dumps(d, sort_keys=True)

    @staticmethod
    def from_json(text: str) -> Config:
        from deepcloth.nets.weights import config_from_json

        return config_from_json(Config, text, "ParamNet")


def _torch():
    import torch
    from torch import nn

    return torch, nn


def group_norm(nn, c: int):
    return nn.GroupNorm(min(8, c), c)


def basic_block(nn, cin: int, cout: int, stride: int):
    """ResNet's basic block (two 3×3 convolutions and a shortcut), GroupNorm in place of BatchNorm so
    that training on small batches and evaluating one garment behave alike."""

    class BasicBlock(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.norm1 = group_norm(nn, cout)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.norm2 = group_norm(nn, cout)
            self.act = nn.ReLU(inplace=True)
            self.short = (
                nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), group_norm(nn, cout))
                if stride != 1 or cin != cout
                else nn.Identity()
            )

        def forward(self, x):
            y = self.act(self.norm1(self.conv1(x)))
            y = self.norm2(self.conv2(y))
            return self.act(y + self.short(x))

    return BasicBlock()


def _up_block(nn, cin: int, cout: int):
    return nn.Sequential(
        nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
        nn.Conv2d(cin, cout, 3, 1, 1, bias=False),
        group_norm(nn, cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
        group_norm(nn, cout),
        nn.ReLU(inplace=True),
    )


def _module_class():
    torch, nn = _torch()

    class ParamNet(nn.Module):
        """The network; :func:`create` and :func:`load` make one."""

        def __init__(self, cfg: Config):
            super().__init__()
            cfg.validate()
            self.cfg = cfg
            w, c = cfg.width, cfg.map_channels
            # the cylinder texels' horizontal ray directions (cos θ, sin θ), fixed by the resolution
            # (not stored: the layout gives them back)
            if cfg.layout == Layout.CYLINDER.value:
                from deepcloth.garment.layout import CylinderLayout

                _, d = CylinderLayout().texel_rays(cfg.resolution, np.zeros(3))
                rays = torch.from_numpy(np.moveaxis(d[..., :2], -1, 0).astype(np.float32))[None]
            else:
                rays = torch.zeros(1, 0, cfg.resolution, cfg.resolution)
            self.register_buffer("rays", rays, persistent=False)
            widths = [w * 2**i for i in range(len(cfg.blocks))]
            stem = [nn.Conv2d(c + 1, w, 3, 2, 1, bias=False), group_norm(nn, w), nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            stages, cin = [], w
            for i, (cout, n) in enumerate(zip(widths, cfg.blocks)):
                for j in range(n):
                    stages.append(basic_block(nn, cin, cout, 2 if (j == 0 and i > 0) else 1))
                    cin = cout
            self.encoder = nn.Sequential(*stem, *stages)
            self.bottom = cfg.resolution // 2 ** (1 + len(cfg.blocks))
            if self.bottom < 1:
                raise ConfigError(
                    f"ParamNet with {len(cfg.blocks)} stages needs a resolution ≥ {2 ** (1 + len(cfg.blocks))}."
                )
            self.top = widths[-1]
            self.to_latent = nn.Linear(self.top * self.bottom**2, cfg.latent)
            self.from_latent = nn.Linear(cfg.latent, self.top * self.bottom**2)
            ups, cin, size = [], self.top, self.bottom
            while size < cfg.resolution:
                cout = max(cin // 2, max(w // 2, 4))
                ups.append(_up_block(nn, cin, cout))
                cin, size = cout, size * 2
            self.decoder = nn.Sequential(nn.ReLU(inplace=True), *ups)
            self.map_head = nn.Conv2d(cin, c, 3, 1, 1)
            self.field_head = nn.Conv2d(cin, 1, 3, 1, 1)
            # normalisation (measured on the training set by set_normalisation; identity until then)
            self.register_buffer("map_offset", torch.zeros(c))
            self.register_buffer("map_scale", torch.ones(c))
            self.register_buffer("field_scale", torch.ones(1))

        def ray_distance(self, tpose):
            """(B, C, R, R) T-pose maps as the garment representation holds them → (B, 1, R, R) the
            distance along each texel's ray the network works in (the body atlas's map as it is;
            on the cylinder the position's horizontal component along the texel's direction)."""
            if self.cfg.layout != Layout.CYLINDER.value:
                return tpose
            return (tpose[:, :2] * self.rays).sum(1, keepdim=True)

        # -- normalisation ---------------------------------------------------------------------
        def set_normalisation(self, tpose, field, mask) -> None:
            """Offset and scale of the map over the masked texels, and the field's scale, from
            training batches (B, C, R, R), (B, 1, R, R), (B, 1, R, R)."""
            tpose = self.ray_distance(tpose)
            m = mask.bool().expand_as(tpose)
            vals = [tpose[:, k][m[:, k]] for k in range(tpose.shape[1])]
            off = torch.stack([v.mean() if v.numel() else torch.zeros(()) for v in vals])
            sc = torch.stack([v.std() if v.numel() > 1 else torch.ones(()) for v in vals])
            self.map_offset.copy_(off)
            self.map_scale.copy_(sc.clamp_min(1e-4))
            if self.cfg.field_target == "binary":
                self.field_scale.fill_(1.0)
            else:
                self.field_scale.copy_(field.abs().mean().clamp_min(1e-4).reshape(1))

        def field_repr(self, field, mask):
            """The normalised field the network reads and the loss compares: the bi-distance field
            over its scale, or the mask as ±1."""
            if self.cfg.field_target == "binary":
                return 2.0 * mask - 1.0
            return field / self.field_scale

        def _in(self, tpose, field, mask):
            off = self.map_offset.view(1, -1, 1, 1)
            sc = self.map_scale.view(1, -1, 1, 1)
            return torch.cat([(self.ray_distance(tpose) - off) / sc * mask, self.field_repr(field, mask)], dim=1)

        # -- the two halves ----------------------------------------------------------------------
        def encode(self, tpose, field, mask):
            """(B, C, R, R) map in metres (as the representation holds it), (B, 1, R, R) field,
            (B, 1, R, R) mask → (B, N) z."""
            h = self.encoder(self._in(tpose, field, mask))
            return self.to_latent(h.flatten(1))

        def decode_normalised(self, z):
            """z → (normalised map, normalised field), what the losses compare."""
            h = self.from_latent(z).view(-1, self.top, self.bottom, self.bottom)
            h = self.decoder(h)
            return self.map_head(h), self.field_head(h)

        def decode(self, z):
            """(B, N) z → (B, 1, R, R) distance map in metres (``tensors_to_maps`` makes it the
            garment's maps) and (B, 1, R, R) field."""
            m, f = self.decode_normalised(z)
            off = self.map_offset.view(1, -1, 1, 1)
            sc = self.map_scale.view(1, -1, 1, 1)
            return m * sc + off, f * self.field_scale

        def forward(self, tpose, field, mask):
            return self.decode_normalised(self.encode(tpose, field, mask))

        def loss(self, tpose, field, mask):
            """Eq. 2: masked L1 of the map (mean over the masked texels) + the field's
            L1 (mean over every texel), both normalised; returns (total, map term, field term)."""
            pm, pf = self(tpose, field, mask)
            off = self.map_offset.view(1, -1, 1, 1)
            sc = self.map_scale.view(1, -1, 1, 1)
            gt = (self.ray_distance(tpose) - off) / sc
            n = mask.sum().clamp_min(1.0)
            l_map = ((pm - gt).abs() * mask).sum() / n
            err = (pf - self.field_repr(field, mask)).abs()
            if self.cfg.boundary_weight > 0:
                texels = field.abs() * field.shape[-1]  # the field is in UV units (plain, truncated)
                err = err * (1.0 + self.cfg.boundary_weight * torch.exp(-texels / 1.5))
            l_field = err.mean()
            return l_map + self.cfg.field_weight * l_field, l_map, l_field

    return ParamNet


_CLASS = None


def network_class():
    """The torch module class (built on first use so that importing this file needs no torch)."""
    global _CLASS
    if _CLASS is None:
        _CLASS = _module_class()
    return _CLASS


def create(cfg: Config = Config(), seed: int = 0):
    """A fresh ParamNet of ``cfg`` with seeded initial weights."""
    torch, _ = _torch()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        return network_class()(cfg)


def expected_shapes(net) -> dict[str, tuple[int, ...]]:
    """Every tensor name the network's weights file holds, with its shape."""
    return {k: tuple(v.shape) for k, v in net.state_dict().items()}


def stored_config(path: str | Path) -> Config:
    """The config a ParamNet weights file was written with."""
    from deepcloth.nets.weights import read_metadata

    meta = read_metadata(path)
    if meta.get("network") != "paramnet" or "config" not in meta:
        raise ModelError(f"{str(path)!r} does not hold ParamNet weights (its metadata names no ParamNet config).")
    return Config.from_json(meta["config"])


DIRECTION_PREFIX = "dir."
"""Name prefix of the style directions a weights file may hold beside the network (``nets.space``)."""


def load(path: str | Path):
    """(network in eval mode, PCA space or None) from a weights file written by :func:`save` (the
    style directions it may hold are read by ``nets.space.GarmentSpace.load``)."""
    from deepcloth.nets.pca import PCA_PREFIX, PcaSpace
    from deepcloth.nets.weights import load_tensors

    cfg = stored_config(path)
    net = create(cfg)
    expected = expected_shapes(net)
    tensors, meta = load_tensors(path)
    tensors = {k: v for k, v in tensors.items() if not k.startswith(DIRECTION_PREFIX)}
    pca_t = {k: v for k, v in tensors.items() if k.startswith(PCA_PREFIX)}
    net_t = {k: v for k, v in tensors.items() if not k.startswith(PCA_PREFIX)}
    for name, shape in expected.items():
        if name not in net_t:
            raise ModelError(f"The weights file {str(path)!r} lacks the tensor {name!r}.")
        if tuple(net_t[name].shape) != shape:
            raise ModelError(
                f"The tensor {name!r} of {str(path)!r} has shape {tuple(net_t[name].shape)}, the network expects {shape}."
            )
    extra = sorted(set(net_t) - set(expected))
    if extra:
        raise ModelError(f"The weights file {str(path)!r} holds a tensor ParamNet lacks: {extra[0]!r}.")
    net.load_state_dict(net_t)
    net.eval()
    pca = PcaSpace.from_tensors(pca_t, cfg.latent, source=str(path)) if pca_t else None
    return net, pca


def save(path: str | Path, net, pca=None, metadata: dict[str, str] | None = None, extra: dict | None = None) -> None:
    """Write the network (and its PCA space, and ``extra`` tensors) as one safetensors file."""
    from deepcloth.nets.weights import save_tensors

    tensors = dict(net.state_dict())
    if pca is not None:
        tensors.update(pca.to_tensors())
    tensors.update(extra or {})
    meta = {"network": "paramnet", "config": net.cfg.to_json(), **(metadata or {})}
    save_tensors(path, tensors, meta)


def parameter_count(net) -> int:
    return int(sum(p.numel() for p in net.parameters()))
