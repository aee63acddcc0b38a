"""Every colour deepcloth draws with (RGB in [0, 1]): meshes of ``deepcloth show``, the body and
the synthetic garment kinds of the data pictures, and the scan labels of the front end."""

from __future__ import annotations

import numpy as np

PALETTE = np.array(
    [
        [0.80, 0.68, 0.58],  # skin / body
        [0.20, 0.45, 0.80],  # garment 1
        [0.85, 0.35, 0.25],  # garment 2
        [0.30, 0.65, 0.35],  # garment 3
        [0.55, 0.40, 0.70],
        [0.90, 0.70, 0.20],
        [0.40, 0.40, 0.40],
        [0.15, 0.70, 0.75],
    ]
)
"""Colours of the meshes of a stage picture, in order (the first is skin)."""

BODY_COLOR = (0.80, 0.72, 0.65)
"""The body in pictures of the training data (contact sheets, sequence videos, motions)."""

GARMENT_COLORS = {
    "upper": (0.25, 0.45, 0.80),
    "pants": (0.30, 0.55, 0.35),
    "skirt": (0.75, 0.30, 0.45),
    "dress": (0.60, 0.35, 0.70),
    "jumpsuit": (0.85, 0.55, 0.20),
}
"""One colour per synthetic garment kind (``deepcloth.garment.types.SYNTH_KINDS``)."""

LABEL_COLOURS = np.array(
    [
        [0.93, 0.75, 0.62],
        [0.20, 0.40, 0.90],
        [0.20, 0.65, 0.30],
        [0.85, 0.25, 0.60],
        [0.25, 0.25, 0.25],
        [0.55, 0.35, 0.10],
    ]
)
"""One colour per scan label (``deepcloth.garment.types.SCAN_LABELS``), in previews."""
