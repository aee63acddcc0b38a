"""segment: per-vertex garment labels of the cleaned scan, and one mesh per garment.

Library code: ``deepcloth.segment.labels`` (evidence from the fitted body, Potts MRF solved by
alpha-expansion). Labels: ``deepcloth.garment.types.SCAN_LABELS`` (skin, upper, lower, skirt, shoes, hair).
``garments.json`` lists the garment meshes; each is also written as ``<label>.ply`` in this folder
and all of them together in ``garments.npz`` (``<label>_vertices``, ``<label>_faces``)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcloth.body.fit import FitResult
from deepcloth.errors import InputError, StorageError
from deepcloth.garment.types import SCAN_LABELS
from deepcloth.pipeline.stage import Context
from deepcloth.render.offscreen import MeshView, render_rows
from deepcloth.render.palette import LABEL_COLOURS
from deepcloth.render.video import write_png
from deepcloth.scan import io
from deepcloth.segment.labels import SegmentConfig, garment_meshes, segment_scan

NAME = "segment"
VERSION = 1
SECTIONS: tuple[str, ...] = ("body",)
INPUTS = {"mesh": "cleanup.mesh", "fit": "align.fit", "body": "align.body"}
OUTPUTS = {"labels": "labels.npy", "garments": "garments.json", "meshes": "garments.npz", "preview": "preview.png"}


@dataclass(frozen=True)
class Config(SegmentConfig):
    """The library's SegmentConfig (every segmentation knob) plus what only the stage uses."""

    min_garment_faces: int = 50
    """Garments with fewer faces are not written as meshes."""


def segment_config(cfg: Config) -> SegmentConfig:
    return SegmentConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(SegmentConfig)})


def preview(v: np.ndarray, f: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The scan, each vertex in the colour of its label, from the front, side and back."""
    return render_rows([[(MeshView(v, f), LABEL_COLOURS[labels])]])


def run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float | str]:
    scan = io.read_scan(inputs["mesh"])
    if scan.n_faces == 0:
        raise InputError("segment needs a triangle mesh; cleanup produced a point cloud.")
    body = ctx.body()
    fit = FitResult.from_json(Path(inputs["fit"]), body)
    fitted = io.read_scan(inputs["body"])
    if fitted.n_vertices != len(body.skin_weights):
        raise InputError(
            f"The fitted body has {fitted.n_vertices} vertices but the {body.name} model has "
            f"{len(body.skin_weights)}: align ran with another body model."
        )
    shape = fit.shape
    with ctx.progress("segmenting garments", None):
        seg = segment_scan(scan.vertices, scan.faces, fitted.vertices, body, shape, scan.colors, segment_config(cfg))
    np.save(out / OUTPUTS["labels"], seg.labels.astype(np.int64))
    meshes = garment_meshes(scan.vertices, scan.faces, seg.labels, cfg.min_garment_faces)
    listing = []
    arrays = {}
    for name, (gv, gf) in meshes.items():
        io.write_mesh(out / f"{name}.ply", gv, gf)
        arrays[f"{name}_vertices"] = gv
        arrays[f"{name}_faces"] = gf
        listing.append({"label": name, "file": f"{name}.ply", "vertices": int(len(gv)), "faces": int(len(gf))})
    np.savez_compressed(out / OUTPUTS["meshes"], **arrays)
    doc = {"labels": list(SCAN_LABELS), "garments": listing, "skirt": bool(seg.skirt), "dress": bool(seg.dress)}
    try:
        (out / OUTPUTS["garments"]).write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as err:
        raise StorageError(f"Cannot write {out / OUTPUTS['garments']}: {err.strerror or err}.") from err
    write_png(out / OUTPUTS["preview"], preview(scan.vertices, scan.faces, seg.labels))
    metrics = {k: round(v, 4) for k, v in seg.metrics.items()}
    metrics["garments"] = len(listing)
    return metrics
