"""Garment types and the UV layout each one uses (paper sections 4 and 9)."""
from __future__ import annotations

from enum import Enum

from deepcloth.errors import ConfigError


NORMAL_SMOOTHING = 0
"""Default rounds of body-normal smoothing for the ray directions (see BodyAtlasLayout.normals)."""


class GarmentType(str, Enum):
    """A garment type: its maps share one layout, so that styles of a type live in one image space."""

    TSHIRT = "tshirt"
    SHIRT = "shirt"
    LONG_SLEEVE = "long_sleeve"
    FRONT_OPEN = "front_open"
    UPPER = "upper"
    """Any upper-body garment (the MakeHuman tops)."""
    PANTS = "pants"
    SHORTS = "shorts"
    JUMPSUIT = "jumpsuit"
    SKIRT = "skirt"
    DRESS = "dress"

    @property
    def layout(self) -> str:
        """'body_atlas' or 'cylinder'."""
        return "cylinder" if self in (GarmentType.SKIRT, GarmentType.DRESS) else "body_atlas"

    @property
    def max_distance(self) -> float:
        """Largest normal distance (m) a body ray looks for the garment at (body-atlas types)."""
        return {GarmentType.SKIRT: 0.35, GarmentType.DRESS: 0.35, GarmentType.JUMPSUIT: 0.12}.get(self, 0.10)

    @property
    def normal_smoothing(self) -> int:
        """Body-atlas rays: rounds of one-ring averaging of the body normals (0 for none)."""
        return NORMAL_SMOOTHING

    @property
    def y0(self) -> float:
        """Cylinder layout: height (m) above the root joint where the disk centre sits (paper: 0.2
        for skirts); dresses start above the shoulders so their bodice maps inside the disk."""
        return 0.65 if self is GarmentType.DRESS else 0.2


def garment_type(value: "GarmentType | str") -> GarmentType:
    """Parse a garment type name (raises ConfigError with the valid names)."""
    try:
        return GarmentType(value)
    except ValueError as err:
        names = ", ".join(t.value for t in GarmentType)
        raise ConfigError(f"Unknown garment type {value!r}; choose one of {names}.") from err
