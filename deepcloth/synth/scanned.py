"""What a scanner and a segmenter make of a posed garment: the training input of 3DInferNet.

:func:`scanned_garment` looks at a posed body wearing one garment with the virtual scanner's depth
cameras (``virtual_scan.scan_parts``: first hits only, grazing hits lost, depth noise, dropout, so
armpits, the crotch and the inside of a skirt are missing as in a real scan), then applies what a
booth and a segmenter do on top (:class:`ScanEffects`), each drawn at random per example:

- a wall or a missing camera column: the points in one sector of directions around the body are gone;
- occluded or unscannable patches: balls of the garment are gone (dark cloth, a hand in front);
- border errors of the segmentation: garment points near the skin dropped, or skin points near the
  garment's border taken for cloth (fused neighbours);
- extra depth noise.

The share of the garment's surface farther than 1.5 cm from every kept point is the example's
``missing`` share (what the bench calls partial: 0.2 – 0.4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from deepcloth.geometry import surface_samples
from deepcloth.synth.virtual_scan import Part, ScanConfig, scan_parts

COVERED = 0.015
"""A garment surface point within this distance (m) of a kept scan point counts as seen."""


@dataclass(frozen=True)
class ScanEffects:
    """How partial and noisy the scanned garments are (drawn per example)."""

    resolution: tuple[int, int] = (80, 130)
    """Depth image size of each of the scanner's cameras (width, height)."""
    full_share: float = 0.35
    """Share of examples without a wall or patches (scanner holes and border errors only)."""
    wall: float = 0.5
    """Probability of a missing sector of directions (a wall, a missing camera column)."""
    wall_degrees: tuple[float, float] = (60.0, 150.0)
    """Width of that sector."""
    patches: float = 0.6
    """Probability of missing balls of cloth."""
    patch_radius: tuple[float, float] = (0.05, 0.14)
    """Their radius (m); one to three of them."""
    border: float = 0.03
    """Largest band (m) along the skin in which the segmentation errs."""
    extra_noise_mm: float = 3.0
    """Largest extra depth noise (standard deviation, mm)."""
    max_missing: float = 0.6
    """A draw that would leave more than this share unseen is redrawn without the wall."""


def missing_share(garment_vertices: np.ndarray, garment_faces: np.ndarray, points: np.ndarray, n: int = 2000) -> float:
    """Share of the garment's surface (area-uniform samples) farther than ``COVERED`` from ``points``."""
    s = surface_samples(garment_vertices, garment_faces, n, 7)
    if len(points) == 0:
        return 1.0
    d, _ = cKDTree(points).query(s)
    return float((d > COVERED).mean())


def _remove_partial(g: np.ndarray, centre: np.ndarray, rng: np.random.Generator, fx: ScanEffects) -> np.ndarray:
    keep = np.ones(len(g), dtype=bool)
    if rng.random() < fx.wall:
        az = np.arctan2(g[:, 1] - centre[1], g[:, 0] - centre[0])
        mid = rng.uniform(-np.pi, np.pi)
        half = np.radians(rng.uniform(*fx.wall_degrees)) / 2
        keep &= np.abs(np.angle(np.exp(1j * (az - mid)))) > half
    if rng.random() < fx.patches:
        for _ in range(int(rng.integers(1, 4))):
            c = g[rng.integers(len(g))]
            keep &= np.linalg.norm(g - c, axis=1) > rng.uniform(*fx.patch_radius)
    return keep


def scanned_garment(
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    garment_vertices: np.ndarray,
    garment_faces: np.ndarray,
    rng: np.random.Generator,
    effects: ScanEffects = ScanEffects(),
) -> tuple[np.ndarray, float]:
    """(points (N, 3) the segmenter would call this garment, missing share) of a posed garment on a
    posed body, both in the scene's frame (Z up)."""
    cfg = ScanConfig(resolution=effects.resolution, noise_mm=1.5 + rng.uniform(0, effects.extra_noise_mm))
    parts = [Part("body", 0, body_vertices, body_faces), Part("garment", 1, garment_vertices, garment_faces)]
    points, _, labels = scan_parts(parts, cfg, rng)
    g, skin = points[labels == 1], points[labels == 0]
    if rng.random() >= effects.full_share and len(g):
        centre = np.asarray(body_vertices).mean(0)
        keep = _remove_partial(g, centre, rng, effects)
        if keep.mean() < 1.0 - effects.max_missing:
            keep = _remove_partial(g, centre, rng, ScanEffects(wall=0.0, patches=effects.patches))
        g = g[keep]
    band = rng.uniform(0, effects.border)
    if len(g) and len(skin) and band > 0:
        if rng.random() < 0.5:  # the garment's border eaten by skin
            d, _ = cKDTree(skin).query(g)
            g = g[d > band]
        else:  # skin along the border fused into the garment
            d, _ = cKDTree(g).query(skin)
            g = np.concatenate([g, skin[d < band]])
    return g, missing_share(garment_vertices, garment_faces, g)
