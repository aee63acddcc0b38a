"""align: fit the body model (pose, shape, translation) to the cleaned scan.

Library code: ``deepcloth.body.fit`` (robust multi-start, coarse-to-fine fit with torch on the CPU).
The body model is the ``body:`` config section (Anny by default, SMPL / SMPL-X from user files)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from deepcloth.body.fit import FitConfig, fit_body, residuals
from deepcloth.errors import StorageError
from deepcloth.pipeline.stage import Context
from deepcloth.render.offscreen import MeshView, render_rows
from deepcloth.render.video import write_png
from deepcloth.scan import io

NAME = "align"
VERSION = 1
SECTIONS: tuple[str, ...] = ("body",)
INPUTS = {"mesh": "cleanup.mesh", "frame": "cleanup.frame"}
OUTPUTS = {"fit": "fit.json", "body": "body.ply", "residuals": "residuals.npy", "preview": "preview.png"}


Config = FitConfig
"""The library's :class:`~deepcloth.body.fit.FitConfig`: every knob of the fit, documented there."""


def preview(scan_v, scan_f, body_v, body_f, res) -> np.ndarray:
    """Top row: the scan coloured by its distance to the fitted body (white on the body, red 3 cm
    or more outside, blue where the body pokes out); bottom row: the scan in grey with the body in
    skin colour wherever it reaches the surface."""
    t = np.clip(res / 0.03, -1, 1)[:, None]
    colour = np.where(
        t >= 0,
        (1 - t) * np.ones(3) + t * np.array([0.85, 0.1, 0.1]),
        (1 + t) * np.ones(3) - t * np.array([0.1, 0.2, 0.9]),
    )
    scan = MeshView(scan_v, scan_f)
    return render_rows([[(scan, colour)], [(scan, (0.6, 0.65, 0.75)), (MeshView(body_v, body_f), (0.93, 0.62, 0.5))]])


def run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float | str]:
    scan = io.read_scan(inputs["mesh"])
    body = ctx.body()
    with ctx.progress("fitting the body", sum(cfg.steps)) as advance:
        res = fit_body(body, scan.vertices, scan.faces if scan.n_faces else None, cfg, progress=advance)
    r = residuals(scan.vertices, res.vertices, body.faces)
    io.write_mesh(out / OUTPUTS["body"], res.vertices, body.faces)
    np.save(out / OUTPUTS["residuals"], r.astype(np.float32))
    doc = res.to_json(body)
    doc["frame"] = Path(inputs["frame"]).name
    doc["convention"] = "vertices = scale * body.forward(pose, shape).vertices + translation"
    try:
        (out / OUTPUTS["fit"]).write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as err:
        raise StorageError(f"Cannot write {out / OUTPUTS['fit']}: {err.strerror or err}.") from err
    write_png(out / OUTPUTS["preview"], preview(scan.vertices, scan.faces, res.vertices, body.faces, r))
    m = res.metrics
    return {
        "residual_mean_mm": round(m["residual_mean_mm"], 2),
        "residual_p90_mm": round(m["residual_p90_mm"], 2),
        "outside_mm": round(m["outside_mm"], 2),
        "iterations": m["iterations"],
        "seconds_fit": round(m["time_s"], 2),
        "arms": m["arms"],
        "facing_deg": round(m["facing_deg"], 1),
        "scale_check": round(m["scale"], 4),
        "height_m": round(m["height_m"], 3),
    }
