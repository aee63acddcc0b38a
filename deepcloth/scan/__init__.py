"""Scans: reading and validating user files (io), their coordinate frame (frame) and repair."""

from __future__ import annotations

from deepcloth.scan.frame import Frame, detect_frame
from deepcloth.scan.io import Scan, read_scan, write_mesh
from deepcloth.scan.repair import CleanConfig, Cleaned, clean, filter_points, reconstruct_points, repair_mesh

__all__ = [
    "CleanConfig",
    "Cleaned",
    "Frame",
    "Scan",
    "clean",
    "detect_frame",
    "filter_points",
    "read_scan",
    "reconstruct_points",
    "repair_mesh",
    "write_mesh",
]
