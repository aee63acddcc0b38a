"""The one garment vocabulary of deepcloth (paper sections 4 and 9).

- :class:`GarmentType`: what a garment is (tshirt … dress); each type has one UV layout family, so
  the styles of a type live in one image space.
- :class:`Layout`: the two layout families, the body model's UV atlas and the cylinder of
  section 9.
- ``SCAN_LABELS``: the classes ``segment`` gives each scan vertex (skin, upper, lower, skirt, shoes,
  hair) and ``LABEL_TYPES``: which garment types a segmented piece of each label can be
  (``encode`` decides among them); skin, shoes and hair are not garments.
- ``SYNTH_KINDS``: the garment types the data factory makes procedurally.

Every module (segment, the virtual scanner, synth, the representation, the CLI) takes its names
from here.
"""

from __future__ import annotations

from enum import Enum

from deepcloth.errors import ConfigError


class Layout(str, Enum):
    """A UV layout family."""

    BODY_ATLAS = "body_atlas"
    """The body model's own UV atlas; the map is the normal distance from the T-posed body."""
    CYLINDER = "cylinder"
    """Polar coordinates around the body's vertical axis (paper section 9); the map is a position."""


class GarmentType(str, Enum):
    """A garment type."""

    TSHIRT = "tshirt"
    SHIRT = "shirt"
    LONG_SLEEVE = "long_sleeve"
    FRONT_OPEN = "front_open"
    UPPER = "upper"
    """Any upper-body garment (the MakeHuman tops, the procedural tops of every sleeve length)."""
    PANTS = "pants"
    SHORTS = "shorts"
    JUMPSUIT = "jumpsuit"
    SKIRT = "skirt"
    DRESS = "dress"

    @property
    def layout(self) -> str:
        """Its layout family's name: 'body_atlas' or 'cylinder'."""
        return (Layout.CYLINDER if self in (GarmentType.SKIRT, GarmentType.DRESS) else Layout.BODY_ATLAS).value


def garment_type(value: GarmentType | str) -> GarmentType:
    """Parse a garment type name (raises ConfigError with the valid names)."""
    try:
        return GarmentType(value)
    except ValueError as err:
        names = ", ".join(t.value for t in GarmentType)
        raise ConfigError(f"Unknown garment type {value!r}; choose one of {names}.") from err


SCAN_LABELS: tuple[str, ...] = ("skin", "upper", "lower", "skirt", "shoes", "hair")
"""The segmentation classes, in label-index order: skin (and the bare head), upper garment, lower
garment (pants, shorts), skirt or dress, shoes, hair."""

SKIN, UPPER, LOWER, SKIRT, SHOES, HAIR = range(len(SCAN_LABELS))
"""Label indices into ``SCAN_LABELS``."""

LABEL_TYPES: dict[str, tuple[GarmentType, ...]] = {
    "upper": (
        GarmentType.UPPER,
        GarmentType.TSHIRT,
        GarmentType.SHIRT,
        GarmentType.LONG_SLEEVE,
        GarmentType.FRONT_OPEN,
        GarmentType.JUMPSUIT,
    ),
    "lower": (GarmentType.PANTS, GarmentType.SHORTS),
    "skirt": (GarmentType.SKIRT, GarmentType.DRESS),
}
"""Scan label → the garment types a segmented piece with that label can be (skin, shoes and hair
are not garments). A dress is labelled ``skirt`` (segment finds the top and skirt to be one)."""

GARMENT_LABELS: tuple[str, ...] = tuple(LABEL_TYPES)
"""The scan labels that are garments."""

SYNTH_KINDS: tuple[str, ...] = tuple(
    t.value for t in (GarmentType.UPPER, GarmentType.PANTS, GarmentType.SKIRT, GarmentType.DRESS, GarmentType.JUMPSUIT)
)
"""The garment types the data factory makes (``deepcloth.synth.garments``); sleeve length, front
opening and leg length are style parameters of these, so a short-sleeved top is an ``upper``."""


def label_index(name: str) -> int:
    """Index of a scan label (ConfigError naming the labels otherwise)."""
    try:
        return SCAN_LABELS.index(name)
    except ValueError:
        raise ConfigError(f"Unknown scan label {name!r}; the labels are {', '.join(SCAN_LABELS)}.") from None


def label_layout(name: str) -> str:
    """Layout family of a garment label ('body_atlas' for upper and lower, 'cylinder' for skirt)."""
    if name not in LABEL_TYPES:
        raise ConfigError(f"Scan label {name!r} is not a garment; the garment labels are {', '.join(GARMENT_LABELS)}.")
    return LABEL_TYPES[name][0].layout
