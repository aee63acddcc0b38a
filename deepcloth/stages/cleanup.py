"""cleanup: the user's scan -> one clean triangle mesh in the pipeline frame (meters, Z up), the
frame that maps the user's coordinates to it and back, and a report of every repair step.

Library code: ``deepcloth.scan.io`` (read and validate), ``deepcloth.scan.frame`` (units, up axis),
``deepcloth.scan.repair`` (mesh repair, point-cloud reconstruction; its ``CleanConfig`` is this
stage's config)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from deepcloth.errors import StorageError
from deepcloth.pipeline.stage import Context
from deepcloth.scan import io, repair

NAME = "cleanup"
VERSION = 1
SECTIONS: tuple[str, ...] = ()
INPUTS = {"scan": "user"}
OUTPUTS = {"mesh": "mesh.ply", "frame": "frame.json", "report": "report.json"}
LOW_CONFIDENCE = 0.5
"""Detected units or up axis below this confidence are logged as a warning."""

Config = repair.CleanConfig
"""The library's :class:`~deepcloth.scan.repair.CleanConfig` (every cleanup knob is one of its fields)."""


def run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float | str]:
    t = time.perf_counter()
    with ctx.progress("reading the scan", None):
        scan = io.read_scan(inputs["scan"])
    t_read = time.perf_counter() - t
    cleaned = repair.clean(scan, cfg, progress=ctx.progress)
    fr = cleaned.frame
    if fr.units_source == "auto" and fr.units_confidence < LOW_CONFIDENCE:
        ctx.log.warning(
            "cleanup: the scan's units are uncertain (read as %s, confidence %.2f); "
            "set cleanup.units if the person is not %.2f m tall.",
            fr.units,
            fr.units_confidence,
            fr.height_m,
        )
    if fr.up_source == "auto" and fr.up_confidence < LOW_CONFIDENCE:
        ctx.log.warning(
            "cleanup: the scan's up axis is uncertain (read as %s, confidence %.2f); set cleanup.up if that is wrong.",
            fr.up,
            fr.up_confidence,
        )
    t = time.perf_counter()
    io.write_mesh(out / OUTPUTS["mesh"], cleaned.vertices, cleaned.faces, cleaned.normals, cleaned.colors)
    cleaned.frame.save(out / OUTPUTS["frame"])
    report = dict(cleaned.report)
    report["frame"] = cleaned.frame.to_dict()
    report["config"] = dataclasses.asdict(cfg)
    try:
        (out / OUTPUTS["report"]).write_text(json.dumps(report, indent=2) + "\n")
    except OSError as err:
        raise StorageError(f"Cannot write {out / OUTPUTS['report']}: {err.strerror or err}.") from err
    t_write = time.perf_counter() - t
    metrics: dict[str, float | str] = {
        "kind": scan.kind,
        "format": scan.format,
        "input_vertices": scan.n_vertices,
        "input_faces": scan.n_faces,
        "vertices": report["output_vertices"],
        "faces": report["output_faces"],
        "units": cleaned.frame.units,
        "up": cleaned.frame.up,
        "units_confidence": report["units_confidence"],
        "up_confidence": report["up_confidence"],
        "height_m": report["height_m"],
        "seconds_read": round(t_read, 4),
        "seconds_write": round(t_write, 4),
    }
    for name, rec in report["steps"].items():
        metrics[f"seconds_{name}"] = rec.get("seconds", 0.0)
        for key in ("faces_removed", "vertices_removed", "points_removed", "components_removed"):
            if rec.get(key):
                metrics[f"{name}_{key}"] = int(rec[key])
    return metrics
