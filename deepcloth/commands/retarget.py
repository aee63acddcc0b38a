"""`deepcloth retarget RUN --shape …`: a run's recovered (and edited) garments on another body, animated.

The target body is the run's fitted body with some Anny phenotypes changed (``--shape weight=0.9
--shape height=0.3``; the others keep the fitted values), or another run's fitted body (``--shape
OTHER_RUN`` or its ``align/fit.json``). The garments are the run's ``edit`` output when that stage
is done, else ``encode``'s; each one's maps are decoded on the target shape and pushed out of the
T-posed target body (``garment.retarget``), then animated exactly as the ``animate`` stage does
(the run's saved ``animate`` config, ``--set animate.…`` to change it) on the target body, standing
in the scan's pose on the scan's floor. The output folder holds what ``animate`` writes
(``animation.glb``, PLY + PC2/MDD point caches, ``preview.mp4``, ``frames.png``, ``metrics.json``),
the T-pose garments and body on the new shape (``tpose/``), and ``retarget.json`` with the target
shape and, per garment, the stretch and the share inside the new body before and after the push.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, MissingInputError, StorageError

MARKER = "retarget.json"


def _stage_dir(run_dir: Path, name: str) -> Path | None:
    """The stage's folder when it holds a complete, unaltered result."""
    from deepcloth.pipeline import registry, store

    d = run_dir / name
    return d if store.read_entry(d, name, registry.get(name).OUTPUTS) is not None else None


def target_shape(spec: list[str], body, source_shape: np.ndarray) -> tuple[np.ndarray, str]:
    """(shape vector, a short tag for folder names) from ``--shape`` values: NAME=VALUE phenotypes
    (unnamed ones keep ``source_shape``'s values) or one run folder / fit.json of the same body model."""
    from deepcloth.body.fit import FitResult

    if len(spec) == 1 and "=" not in spec[0]:
        p = Path(spec[0])
        fit_json = p / "align" / "fit.json" if p.is_dir() else p
        if not fit_json.is_file():
            raise MissingInputError(f"--shape {spec[0]}: no fitted body there (expected a run folder or a fit.json).")
        fit = FitResult.from_json(fit_json, body)
        return np.asarray(fit.shape, dtype=np.float64), (p.name if p.is_dir() else p.stem)
    if not hasattr(body, "shape_from_dict"):
        raise ConfigError("--shape NAME=VALUE needs a body model with named shape values (Anny); give a run folder.")
    values = dict(body.shape_to_dict(source_shape))
    changed = {}
    for item in spec:
        for part in item.split(","):
            name, sep, value = part.partition("=")
            name = name.strip()
            try:
                v = float(value)
            except ValueError:
                v = float("nan")
            if not sep or not np.isfinite(v) or not 0.0 <= v <= 1.0:
                raise ConfigError(f"--shape {part!r}: give NAME=VALUE with a value in [0, 1] (e.g. weight=0.9).")
            changed[name] = v
    values.update(changed)
    shape = body.shape_from_dict(values)  # ConfigError on an unknown name, listing the known ones
    tag = "-".join(f"{k}{v:g}" for k, v in sorted(changed.items()))
    return shape, tag


def _out_folder(out: Path) -> None:
    """Refuse an output folder that holds anything not written by an earlier retarget."""
    if out.exists() and not out.is_dir():
        raise StorageError(f"--out {out} is not a folder.")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise StorageError(
            f"{out} is not empty and was not written by `deepcloth retarget`; give a new or empty folder."
        )


def retarget_run(
    run_dir: Path, shape_spec: list[str], out: Path | None, sets: list[str], progress_factory=None
) -> dict:
    """Retarget the garments of ``run_dir`` onto the body ``shape_spec`` names and animate them into
    ``out`` (default ``<run>-retarget-<tag>`` beside the run). Returns the retarget.json document."""
    from deepcloth.body import load_body
    from deepcloth.body.fit import FitResult
    from deepcloth.garment.maps import load_maps
    from deepcloth.garment.retarget import retarget, target_fit
    from deepcloth.pipeline import runner
    from deepcloth.pipeline.stage import Context
    from deepcloth.scan import io
    from deepcloth.scan.frame import Frame
    from deepcloth.stages import animate
    from deepcloth.stages.encode import read_encoded

    run_dir = Path(run_dir).resolve()
    if runner.RunInfo.read(run_dir) is None:
        raise MissingInputError(
            f"{run_dir} is not a deepcloth run folder (run `deepcloth run SCAN --out {run_dir}` first)."
        )
    resolved = runner.resolve_config(run_dir, None, sets, reuse_saved=True)
    align_dir, cleanup_dir = _stage_dir(run_dir, "align"), _stage_dir(run_dir, "cleanup")
    garments_dir = _stage_dir(run_dir, "edit") or _stage_dir(run_dir, "encode")
    if align_dir is None or cleanup_dir is None or garments_dir is None:
        raise MissingInputError(
            f"{run_dir} has no complete encode result to retarget; run `deepcloth run SCAN --out {run_dir} --until encode`."
        )
    body = load_body(resolved["body"])
    fit = FitResult.from_json(align_dir / "fit.json", body)
    frame = Frame.load(cleanup_dir / "frame.json")
    shape, tag = target_shape(shape_spec, body, np.asarray(fit.shape, dtype=np.float64))
    out = Path(out) if out is not None else run_dir.parent / f"{run_dir.name}-retarget-{tag or 'shape'}"
    out = out.resolve()
    _out_folder(out)
    entries = read_encoded(garments_dir)
    maps = [load_maps(e["maps_path"]) for e in entries]
    cfg = resolved["animate"]
    moved = retarget(
        maps, [e["label"] for e in entries], body, fit.shape, shape, collision=animate.collision_config(cfg)
    )
    tfit = target_fit(body, fit, shape)
    tmp = out.parent / f".{out.name}.part"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        ctx = Context(sections={"body": resolved["body"]}, progress_factory=progress_factory)
        ctx._body = body
        metrics = animate.animate_garments([r.garment for r in moved], maps, body, tfit, frame, cfg, tmp, ctx)
        (tmp / "tpose").mkdir()
        io.write_mesh(tmp / "tpose" / "body.ply", body.tpose_vertices(shape), body.faces)
        for r in moved:
            io.write_mesh(tmp / "tpose" / f"{r.garment.name}.ply", r.garment.vertices, r.garment.faces)
        doc = {
            "source_run": str(run_dir),
            "garments_from": garments_dir.name,
            "source_shape": body.shape_to_dict(fit.shape) if hasattr(body, "shape_to_dict") else fit.shape.tolist(),
            "target_shape": body.shape_to_dict(shape) if hasattr(body, "shape_to_dict") else shape.tolist(),
            "garments": {r.garment.name: r.stats for r in moved},
            "animation": metrics,
        }
        (tmp / MARKER).write_text(json.dumps(doc, indent=1) + "\n")
        if out.exists():
            shutil.rmtree(out)
        tmp.replace(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    doc["out"] = str(out)
    return doc
