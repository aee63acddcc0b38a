"""The scan's coordinate frame: units and up axis, and the similarity that takes the user's frame
into the pipeline frame (meters, Z up) and back.

Pipeline frame (documented in docs/formats.md): meters, +Z up, translated so that the centre of the
bounding box in X and Y is at 0 and the lowest point is at z = 0. The facing direction is *not*
decided here (the align stage does it); the rotation is the smallest axis swap that turns the
detected up axis into +Z (Y-up files facing +Z, as MakeHuman/glTF write them, end up facing -Y).

Detection, both overridable from the config:

- units: a standing person is 0.5-2.5 m tall; of m/dm/cm/mm the unit that puts the largest robust
  extent of the scan inside that range is chosen (the ranges do not overlap), with a confidence
  that falls off away from a typical 1.0-2.2 m height.
- up axis: the vertical axis is the one along which the surface is spread the most (largest
  area-weighted standard deviation; in a T-pose the arm span is as long as the body but holds
  little area). The sign comes from two cues that are summed: feet are wider than the head (convex
  hull area of the lowest vs the highest 8 % slab), and the shoulders are wider than the head
  while the shins are not wider than the feet (the same comparison one band inward at both ends).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, InputError, StorageError
from deepcloth.geometry.mesh import surface_samples

UNITS: dict[str, float] = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}
"""Meters per unit."""
UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
HEIGHT_RANGE_M = (0.5, 2.5)
"""A person's plausible height in meters (the unit detection range)."""
TYPICAL_HEIGHT_M = (1.0, 2.2)
"""Heights that give full confidence in the detected unit."""

_ROTATIONS = {
    "+z": np.eye(3),
    "-z": np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]),
    "+y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # (x, y, z) -> (x, -z, y)
    "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),  # (x, y, z) -> (x, z, -y)
    "+x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),  # (x, y, z) -> (-z, y, x)
    "-x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),  # (x, y, z) -> (z, y, -x)
}


@dataclass(frozen=True)
class Frame:
    """User frame -> pipeline frame (meters, Z up, bbox centre x/y = 0, lowest point z = 0)."""

    units: str
    """Unit of the user's file: m, dm, cm or mm."""
    up: str
    """Up axis of the user's file: +x, -x, +y, -y, +z or -z."""
    translation: tuple[float, float, float]
    """Applied after scaling and rotating (meters, pipeline axes)."""
    units_confidence: float = 1.0
    """In [0, 1]; 1 for a config override."""
    up_confidence: float = 1.0
    """In [0, 1]; 1 for a config override."""
    units_source: str = "auto"
    """``auto`` (detected) or ``config`` (override)."""
    up_source: str = "auto"
    """``auto`` (detected) or ``config`` (override)."""
    height_m: float = 0.0
    """Extent along the up axis in meters (of the points the frame was anchored on)."""

    @property
    def scale(self) -> float:
        """Meters per user unit."""
        return UNITS[self.units]

    @property
    def rotation(self) -> np.ndarray:
        return _ROTATIONS[self.up].copy()

    @property
    def to_pipeline(self) -> np.ndarray:
        """4x4 similarity: homogeneous user coordinates -> pipeline coordinates."""
        m = np.eye(4)
        m[:3, :3] = self.scale * _ROTATIONS[self.up]
        m[:3, 3] = self.translation
        return m

    @property
    def to_user(self) -> np.ndarray:
        """4x4 inverse of :attr:`to_pipeline` (computed in closed form)."""
        m = np.eye(4)
        rt = _ROTATIONS[self.up].T
        m[:3, :3] = rt / self.scale
        m[:3, 3] = -(rt @ np.asarray(self.translation)) / self.scale
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """User-frame points (N, 3) -> pipeline frame."""
        p = np.asarray(points, dtype=np.float64)
        return (p @ _ROTATIONS[self.up].T) * self.scale + np.asarray(self.translation)

    def invert(self, points: np.ndarray) -> np.ndarray:
        """Pipeline-frame points (N, 3) -> user frame."""
        p = np.asarray(points, dtype=np.float64) - np.asarray(self.translation)
        return (p / self.scale) @ _ROTATIONS[self.up]

    def rotate_normals(self, normals: np.ndarray) -> np.ndarray:
        """Directions (N, 3) user -> pipeline (rotation only)."""
        return np.asarray(normals, dtype=np.float64) @ _ROTATIONS[self.up].T

    def anchored(self, pipeline_points: np.ndarray) -> Frame:
        """The same frame with its translation moved so that ``pipeline_points`` (already in this
        frame) get bbox centre x/y = 0 and lowest z = 0."""
        p = np.asarray(pipeline_points, dtype=np.float64)
        lo, hi = p.min(axis=0), p.max(axis=0)
        shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
        t = np.asarray(self.translation) + shift
        return Frame(
            self.units,
            self.up,
            tuple(float(x) for x in t),
            self.units_confidence,
            self.up_confidence,
            self.units_source,
            self.up_source,
            float(hi[2] - lo[2]),
        )

    def to_dict(self) -> dict:
        """The JSON form written to cleanup's ``frame.json`` (both 4x4 matrices included)."""
        return {
            "units": self.units,
            "up": self.up,
            "scale_to_meters": self.scale,
            "translation": list(self.translation),
            "to_pipeline": self.to_pipeline.tolist(),
            "to_user": self.to_user.tolist(),
            "units_confidence": round(float(self.units_confidence), 4),
            "up_confidence": round(float(self.up_confidence), 4),
            "units_source": self.units_source,
            "up_source": self.up_source,
            "height_m": round(float(self.height_m), 6),
            "pipeline_frame": "meters, +Z up, bounding-box centre at x = y = 0, lowest point at z = 0",
        }

    @classmethod
    def from_dict(cls, d: dict) -> Frame:
        """Inverse of :meth:`to_dict` (the matrices are recomputed, not read); InputError if malformed."""
        try:
            units, up = d["units"], d["up"]
            if units not in UNITS or up not in UP_AXES:
                raise ValueError
            t = tuple(float(x) for x in d["translation"])
            if len(t) != 3 or not np.isfinite(t).all():
                raise ValueError
            return cls(
                units,
                up,
                t,
                float(d.get("units_confidence", 1.0)),
                float(d.get("up_confidence", 1.0)),
                str(d.get("units_source", "auto")),
                str(d.get("up_source", "auto")),
                float(d.get("height_m", 0.0)),
            )
        except (KeyError, TypeError, ValueError):
            raise InputError("The frame description is malformed (needs units, up and a finite translation).") from None

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON (cleanup's ``frame.json``); StorageError on failure."""
        path = Path(path)
        try:
            path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        except OSError as err:
            raise StorageError(f"Cannot write frame {path}: {err.strerror or err}.") from err
        return path

    @classmethod
    def load(cls, path: str | Path) -> Frame:
        """The typed reader of a ``frame.json`` (cleanup's ``frame`` output): stages read it with this,
        not by parsing the JSON. InputError if it is missing, not JSON or malformed."""
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError):
            raise InputError(f"Frame file {path} cannot be read as JSON.") from None


# ----------------------------------------------------------------------------------------------


def detect_units(points: np.ndarray) -> tuple[str, float]:
    """(unit, confidence) from the largest robust extent of ``points`` (user units)."""
    ext = float(_robust_extent(points).max())
    if ext <= 0:
        raise InputError("The scan has zero extent, so its units cannot be detected.")
    lo, hi = HEIGHT_RANGE_M
    inside = [u for u, s in UNITS.items() if lo <= ext * s <= hi]
    if inside:
        unit = inside[0]
        h = ext * UNITS[unit]
        tlo, thi = TYPICAL_HEIGHT_M
        if tlo <= h <= thi:
            conf = 1.0
        else:
            edge = tlo if h < tlo else thi
            bound = lo if h < tlo else hi
            conf = 1.0 - 0.5 * abs(np.log(h / edge)) / abs(np.log(bound / edge))
        return unit, float(conf)
    # no unit puts it in range: take the one closest to a typical height, with low confidence
    target = np.sqrt(TYPICAL_HEIGHT_M[0] * TYPICAL_HEIGHT_M[1])
    unit = min(UNITS, key=lambda u: abs(np.log(ext * UNITS[u] / target)))
    return unit, 0.2


def detect_up(points: np.ndarray) -> tuple[str, float]:
    """(up axis, confidence) of a standing person given as surface samples ``points`` (N, 3)."""
    p = _crop_robust(np.asarray(points, dtype=np.float64))
    if len(p) < 20:
        raise InputError("The scan has too few points to detect its up axis.")
    std = p.std(axis=0)
    order = np.argsort(std)[::-1]
    axis = int(order[0])
    axis_conf = float(np.clip((std[order[0]] / max(std[order[1]], 1e-12) - 1.0) / 0.3, 0.0, 1.0))
    score = _sign_score(p, axis)
    sign = "+" if score >= 0 else "-"
    sign_conf = float(np.tanh(abs(score)))
    return sign + "xyz"[axis], float(np.sqrt(axis_conf * sign_conf))


def detect_frame(
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    units: str = "auto",
    up: str = "auto",
    samples: int = 50_000,
    seed: int = 0,
) -> Frame:
    """Detect (or take from the overrides) units and up axis; anchor the pipeline origin.

    ``vertices`` are in the user's frame; ``faces`` (optional) make the up-axis cues area-weighted
    (the surface is sampled uniformly) instead of vertex-weighted.
    """
    if units != "auto" and units not in UNITS:
        raise ConfigError(f"cleanup.units must be one of auto, {', '.join(UNITS)}; got '{units}'.")
    if up != "auto" and up not in UP_AXES:
        raise ConfigError(f"cleanup.up must be one of auto, {', '.join(UP_AXES)}; got '{up}'.")
    v = np.asarray(vertices, dtype=np.float64)
    pts = surface_samples(v, faces, samples, seed)
    if units == "auto":
        unit, uconf, usrc = *detect_units(pts), "auto"
    else:
        unit, uconf, usrc = units, 1.0, "config"
    if up == "auto":
        axis, aconf, asrc = *detect_up(pts), "auto"
    else:
        axis, aconf, asrc = up, 1.0, "config"
    frame = Frame(unit, axis, (0.0, 0.0, 0.0), uconf, aconf, usrc, asrc)
    return frame.anchored(frame.apply(_crop_robust(pts) if len(pts) >= 20 else pts))


def _robust_extent(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 200:
        return p.max(axis=0) - p.min(axis=0)
    lo, hi = np.percentile(p, [0.2, 99.8], axis=0)
    return hi - lo


def _crop_robust(points: np.ndarray) -> np.ndarray:
    """Drop stray points far outside the bulk (scanner outliers) before measuring shapes."""
    if len(points) < 200:
        return points
    lo, hi = np.percentile(points, [0.2, 99.8], axis=0)
    pad = 0.02 * (hi - lo)
    keep = ((points >= lo - pad) & (points <= hi + pad)).all(axis=1)
    return points[keep]


def _hull_area(points2d: np.ndarray) -> float:
    if len(points2d) < 3:
        return 0.0
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points2d).volume)
    except (QhullError, ValueError):
        ext = points2d.max(axis=0) - points2d.min(axis=0)
        return float(ext[0] * ext[1])


def _occupied_area(points2d: np.ndarray, cell: float) -> float:
    """Area of the grid cells (side ``cell``) that a slab's projected points fall in: the slab's
    real cross-section, unlike its convex hull, which two raised hands far apart inflate."""
    if len(points2d) == 0:
        return 0.0
    ij = np.floor((points2d - points2d.min(axis=0)) / cell).astype(np.int64)
    return float(len(np.unique(ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1])) * cell * cell)


def _sign_score(p: np.ndarray, axis: int) -> float:
    """Positive when +axis points from the feet to the head."""
    h = p[:, axis]
    lo, hi = h.min(), h.max()
    t = (h - lo) / max(hi - lo, 1e-12)
    others = [i for i in range(3) if i != axis]
    q = p[:, others]
    cell = 0.015 * (hi - lo)  # ~2.5 cm on a person

    def band(a: float, b: float) -> float:
        sel = (t >= a) & (t <= b)
        return _occupied_area(q[sel], cell)

    eps = 1e-12
    # cue 1: lowest slab (feet) vs highest slab (head)
    bottom, top = band(0.0, 0.08), band(0.92, 1.0)
    s1 = np.log((bottom + eps) / (top + eps))
    # cue 2: shoulders wider than the head; shins not wider than the feet (one band inward)
    s2 = np.log((band(0.78, 0.86) + eps) / (band(0.90, 0.98) + eps)) - np.log(
        (band(0.14, 0.22) + eps) / (band(0.02, 0.10) + eps)
    )
    return float(np.clip(s1, -5, 5) + np.clip(s2, -5, 5))
