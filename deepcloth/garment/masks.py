"""Mask <-> continuous field: the bi-distance transform of paper Eq. 1 and the variants of Fig. 16.

``bidistance(mask) = DT(mask) - DT(1 - mask)`` with ``DT`` the Euclidean distance (in texels) of a
texel to the nearest texel of value 0 (``cv2.distanceTransform``, exact L2). Inside the mask the
field is >= 1, outside <= -1: it changes sign exactly at the mask border, and decoding takes
``field > 0`` as the mask. Fields are returned in texel units divided by ``R`` (UV units), so that
the same garment gives the same field at every resolution.
"""

from __future__ import annotations

from enum import Enum

import cv2
import numpy as np

from deepcloth.errors import ConfigError


class FieldVariant(str, Enum):
    """The continuous mask encodings of paper Fig. 16."""

    PLAIN = "plain"
    """DT(mask) - DT(1 - mask), Eq. 1."""
    TRUNCATED = "truncated"
    """Eq. 1 clipped to [-tau, tau]."""
    COSINE = "cosine"
    """-cos(pi/2 * (clip(T / tau, -1, 1) + 1)): a smooth step in [-1, 1] across the border."""


DEFAULT_TAU = 8.0 / 128.0
"""Truncation width of the truncated and cosine variants, in UV units (8 texels at R = 128)."""


def _dt(binary: np.ndarray) -> np.ndarray:
    """Distance (texels) of each texel to the nearest 0 texel; +inf-free (capped at 2R)."""
    b = np.ascontiguousarray(binary.astype(np.uint8))
    r = max(b.shape)
    if b.all():
        return np.full(b.shape, 2.0 * r)
    return cv2.distanceTransform(b, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)


def bidistance(
    mask: np.ndarray, variant: FieldVariant | str = FieldVariant.PLAIN, tau: float = DEFAULT_TAU
) -> np.ndarray:
    """(R, R) continuous field of a binary ``mask``: > 0 inside, < 0 outside (UV units for the plain
    and truncated variants, [-1, 1] for the cosine one)."""
    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise ConfigError(f"A mask is a 2D image, got shape {m.shape}.")
    try:
        var = FieldVariant(variant)
    except ValueError as err:
        raise ConfigError(f"Unknown mask field variant {variant!r}; choose plain, truncated or cosine.") from err
    if not tau > 0:
        raise ConfigError(f"The field truncation tau must be > 0, got {tau}.")
    r = float(m.shape[0])
    t = (_dt(m) - _dt(~m)) / r
    if var is FieldVariant.PLAIN:
        return t
    if var is FieldVariant.TRUNCATED:
        return np.clip(t, -tau, tau)
    return -np.cos(0.5 * np.pi * (np.clip(t / tau, -1.0, 1.0) + 1.0))


def mask_from_field(field: np.ndarray) -> np.ndarray:
    """Decode any of the fields: the mask is ``field > 0``."""
    return np.asarray(field) > 0
