"""The representation's settings: one dataclass, the ``representation:`` section of the pipeline
config, shared by every stage and every training script that encodes or decodes garment maps
(changing it re-keys exactly those stages)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from deepcloth.errors import ConfigError
from deepcloth.garment.masks import DEFAULT_TAU
from deepcloth.garment.types import GarmentType, garment_type


@dataclass(frozen=True)
class RepresentationConfig:
    """How garments become UV maps and back (paper sections 4, 5 and 9; docs/representation.md)."""

    resolution: int = 128
    """Map size R in texels per side (64, 128 and 256 are tested; any R >= 16 works)."""
    field_variant: Literal["plain", "truncated", "cosine"] = "plain"
    """Continuous mask encoding: 'plain' bi-distance transform (Eq. 1), or its 'truncated' and
    'cosine' variants (Fig. 16)."""
    field_tau: float = DEFAULT_TAU
    """Truncation width (UV units) of the truncated and cosine field variants."""
    normal_smoothing: int = 0
    """Body atlas: rounds of one-ring averaging of the body normals that give the ray (and
    decoding) directions; 0 uses the plain area-weighted normals."""
    max_distance: float = 0.10
    """Body atlas: farthest normal distance (m) a body ray looks for the garment at."""
    max_distance_jumpsuit: float = 0.12
    """Body atlas: the same for jumpsuits (looser over the seat)."""
    max_distance_skirt: float = 0.35
    """Skirts and dresses encoded on the body atlas (the paper's SMPL-UV ablation): the same."""
    back_offset: float = 0.01
    """Body atlas: rays start this far (m) behind the body surface, so garments that sink slightly
    into the body are still found."""
    fill_missed: int = 8
    """Body atlas: passes of the texel-side nearest-point fallback that closes gaps where rays miss
    a garment that is there (0 turns it off)."""
    cylinder_y0: float = 0.2
    """Cylinder layout: height (m) above the root joint of the disk centre for skirts (paper: 0.2)."""
    dress_y0: float = 0.65
    """Cylinder layout: the same for dresses (above the shoulders, so the bodice maps inside the disk)."""
    drop_max: float = 1.3
    """Cylinder layout: height range (m) below the disk centre mapped to the disk radius."""

    def __post_init__(self):
        if self.resolution < 16:
            raise ConfigError(f"representation.resolution must be at least 16, got {self.resolution}.")
        for name in ("max_distance", "max_distance_jumpsuit", "max_distance_skirt", "drop_max", "field_tau"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"representation.{name} must be > 0, got {getattr(self, name)}.")
        if self.normal_smoothing < 0 or self.fill_missed < 0 or self.back_offset < 0:
            raise ConfigError("representation.normal_smoothing, fill_missed and back_offset must be >= 0.")

    def y0(self, kind: GarmentType | str) -> float:
        """Cylinder disk-centre height above the root joint for this garment type."""
        return self.dress_y0 if garment_type(kind) is GarmentType.DRESS else self.cylinder_y0

    def max_distance_for(self, kind: GarmentType | str) -> float:
        """Body-atlas ray length for this garment type."""
        gt = garment_type(kind)
        if gt in (GarmentType.SKIRT, GarmentType.DRESS):
            return self.max_distance_skirt
        return self.max_distance_jumpsuit if gt is GarmentType.JUMPSUIT else self.max_distance


DEFAULT_REPRESENTATION = RepresentationConfig()
"""The defaults, written once."""
