"""cleanup: the user's scan -> one clean triangle mesh in the pipeline frame (meters, Z up), the
frame that maps the user's coordinates to it and back, and a report of every repair step.

Library code: ``deepcloth.scan.io`` (read and validate), ``deepcloth.scan.frame`` (units, up axis),
``deepcloth.scan.repair`` (mesh repair, point-cloud reconstruction)."""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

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


@dataclass(frozen=True)
class Config:
    units: Literal["auto", "m", "dm", "cm", "mm"] = "auto"
    """Units of the scan file; auto picks the unit that makes the person 0.5-2.5 m tall."""
    up: Literal["auto", "+x", "-x", "+y", "-y", "+z", "-z"] = "auto"
    """Up axis of the scan file; auto detects it from the body's shape (feet wider than the head)."""
    target_faces: int = 200_000
    """Decimate meshes with more faces than this (quadric edge collapse); 0 keeps every face."""
    merge_distance_mm: float = 0.1
    """Vertices closer than this (millimetres) are merged into one."""
    min_component_fraction: float = 0.01
    """Floating pieces whose surface area is below this fraction of the largest piece are removed."""
    outlier_nb_neighbors: int = 20
    """Point clouds: neighbours used by statistical outlier removal (0 disables it)."""
    outlier_std_ratio: float = 2.0
    """Point clouds: points farther than this many standard deviations of the mean neighbour
    distance are outliers."""
    normal_neighbors: int = 30
    """Point clouds without normals: neighbours used to estimate and orient normals."""
    poisson_depth: int = 9
    """Point clouds: octree depth of the Poisson reconstruction (9 resolves about 4 mm on a person)."""
    poisson_density_quantile: float = 0.02
    """Point clouds: Poisson vertices below this quantile of the sample density are trimmed away."""
    max_points: int = 300_000
    """Point clouds with more points are evenly thinned to about this many before reconstruction."""

    def validate(self) -> None:
        repair.check_options(self.target_faces, self.merge_distance_mm, self.min_component_fraction,
                             self.outlier_nb_neighbors, self.outlier_std_ratio, self.normal_neighbors,
                             self.poisson_depth, self.poisson_density_quantile, self.max_points)


def run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float | str]:
    t = time.perf_counter()
    with ctx.progress("reading the scan", None):
        scan = io.read_scan(inputs["scan"])
    t_read = time.perf_counter() - t
    cleaned = repair.clean(scan, **dataclasses.asdict(cfg), progress=ctx.progress)
    fr = cleaned.frame
    if fr.units_source == "auto" and fr.units_confidence < LOW_CONFIDENCE:
        ctx.log.warning("cleanup: the scan's units are uncertain (read as %s, confidence %.2f); "
                        "set cleanup.units if the person is not %.2f m tall.", fr.units, fr.units_confidence, fr.height_m)
    if fr.up_source == "auto" and fr.up_confidence < LOW_CONFIDENCE:
        ctx.log.warning("cleanup: the scan's up axis is uncertain (read as %s, confidence %.2f); "
                        "set cleanup.up if that is wrong.", fr.up, fr.up_confidence)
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
