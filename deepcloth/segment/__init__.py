"""Scan labelling (the front end's third step, after cleanup and align): a label per scan vertex
from evidence of the fitted body (distance, normals, roughness, hems), a Potts MRF solved by
alpha-expansion, and a mesh per garment. The label names are the garment vocabulary's
(``deepcloth.garment.types.SCAN_LABELS``). See docs/frontend.md."""

from __future__ import annotations

from deepcloth.segment.labels import SegmentConfig, accuracy, garment_meshes, iou, nearest_body, segment_scan

__all__ = ["SegmentConfig", "accuracy", "garment_meshes", "iou", "nearest_body", "segment_scan"]
