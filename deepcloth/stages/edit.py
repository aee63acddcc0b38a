"""edit: move garments in the garment space (paper section 8) and decode the edited T-pose garments.

Each edit is ``NAME=VALUE``: ``pcK=+1.5`` moves PCA coordinate K by 1.5 standard deviations; a named
edit (``sleeve_length``, ``hem_length``, ``leg_length``, ``skirt_length``, ``opening``, ``looseness``,
``flare``, ``waist``, ``neck_depth``, ``neck_width``) changes that style parameter (normalised to
[0, 1]) along its learned direction (``deepcloth.nets.space``). ``upper.sleeve_length=-0.5`` targets
one garment by its label; a bare edit applies to every garment whose kind has it (a bare ``pcK``
to every garment), and an edit no garment has is an error listing what exists.

With ``keep_detail`` (default) the edit is carried onto the directly mapped garment
(``nets.space.transfer_edit``): where the unedited and edited decodes' masks differ the mask follows
the edited one, elsewhere the direct one, and the map moves by the decodes' difference (near the
change only, for edits that move a border), so what ParamNet does not reproduce of the scanned
garment stays and only what the edit changes changes; without, the garment is the plain decode of
the edited code. With no edits the garments pass through unchanged. Outputs have encode's
format (``garments.json`` + ``<label>.ply`` + ``<label>_maps.npz``), so animate reads either.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, InputError, StorageError
from deepcloth.pipeline.stage import Context
from deepcloth.render.offscreen import MeshView, render_rows
from deepcloth.render.palette import BODY_COLOR, LABEL_COLOURS
from deepcloth.render.video import write_png
from deepcloth.scan import io
from deepcloth.stages.encode import read_encoded

NAME = "edit"
VERSION = 1
SECTIONS: tuple[str, ...] = ("body", "representation")
INPUTS = {"garments": "encode.garments", "fit": "align.fit"}
OUTPUTS = {"garments": "garments.json", "preview": "preview.png"}
FORMAT = 1


@dataclass(frozen=True)
class Config:
    """The edits and how they reach the garment."""

    edits: tuple[str, ...] = ()
    """Edits NAME=VALUE, e.g. sleeve_length=-0.5, looseness=+0.3, pc0=+1.5 or upper.hem_length=+0.2
    (`deepcloth run --edit ...`); none: the garments pass through."""
    keep_detail: bool = True
    """Carry the edit onto the directly mapped garment (its detail kept); False: the plain decode
    of the edited code."""


def split_target(name: str, labels: list[str]) -> tuple[str | None, str]:
    """'upper.sleeve_length' → ('upper', 'sleeve_length'); a bare name → (None, name)."""
    head, dot, tail = name.partition(".")
    if dot and head in labels:
        return head, tail
    if dot:
        raise ConfigError(f"Edit {name!r}: there is no garment {head!r}; the garments are {', '.join(labels)}.")
    return None, name


def plan_edits(edits: list[tuple[str, float]], entries: list[dict], spaces: dict) -> dict[str, list[tuple[str, float]]]:
    """Which garment gets which edit (see the module docstring); ConfigError for an edit that reaches
    no garment, naming the edits each garment has."""
    labels = [g["label"] for g in entries]
    per: dict[str, list[tuple[str, float]]] = {lb: [] for lb in labels}
    for name, value in edits:
        target, bare = split_target(name, labels)
        reached = False
        for g in entries:
            if target is not None and g["label"] != target:
                continue
            space = spaces.get(g["label"])
            if space is None:
                if target is not None:
                    raise ConfigError(f"Edit {name!r}: the {g['label']} garment has no code ({g.get('code_skipped')}).")
                continue
            is_pc = bare.startswith("pc") and bare[2:].isdigit()
            from deepcloth.nets.space import EDIT_NAMES

            if is_pc or EDIT_NAMES.get(bare, bare) in space.directions.get(_kind(g["type"]), {}) or target is not None:
                per[g["label"]].append((bare, value))
                reached = True
        if not reached:
            have = "; ".join(
                f"{g['label']} ({g['type']}): {', '.join(spaces[g['label']].edit_names(g['type'])) or 'pcK only'}"
                for g in entries
                if g["label"] in spaces
            )
            raise ConfigError(
                f"No garment has the edit {bare!r}. The garments' named edits: {have or 'none (no codes)'}."
            )
    return per


def _kind(t: str) -> str:
    from deepcloth.nets.space import data_kind

    return data_kind(t)


UNCHANGED_MM = 1.0
"""An edited garment none of whose surface moved farther than this (mm) is reported unchanged (a
warning naming why, and ``unchanged`` in garments.json)."""


def run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float | str]:
    from deepcloth.body.fit import FitResult
    from deepcloth.garment.encode import decode_garment
    from deepcloth.garment.maps import load_maps, save_maps
    from deepcloth.garment.metrics import surface_error
    from deepcloth.nets.space import BORDER_EDITS, EDIT_NAMES, GarmentSpace, parse_edits, transfer_edit

    src = Path(inputs["garments"]).parent
    entries = read_encoded(src)
    edits = parse_edits(cfg.edits)
    listing: list[dict] = []
    metrics: dict[str, float | str] = {"garments": len(entries), "edits": len(edits)}
    body = ctx.body()
    fit = FitResult.from_json(Path(inputs["fit"]), body)
    shape = np.asarray(fit.shape, dtype=np.float64)
    rep = ctx.section("representation")
    spaces: dict[str, GarmentSpace] = {}
    cache: dict[Path, GarmentSpace] = {}
    for g in entries:
        if not edits or not g.get("code"):
            continue
        code = _read_code(src / g["code"])
        wpath = _weights_of(g, src)
        if wpath not in cache:
            cache[wpath] = GarmentSpace.load(wpath, layout=g["layout"])
        spaces[g["label"]] = cache[wpath]
        g["_code"] = code
    per = plan_edits(edits, entries, spaces)
    rows = []
    with ctx.progress("editing garments", len(entries)) as advance:
        for g in entries:
            mine = per.get(g["label"], [])
            entry = {k: v for k, v in g.items() if not k.endswith("_path") and not k.startswith("_")}
            if not mine:
                for key in ("mesh", "maps"):
                    shutil.copyfile(src / g[key], out / g[key])
                listing.append(entry | {"edited": False})
                if not edits:
                    v, f = _mesh(g["mesh_path"])
                    rows.append((g["label"], v, f, v, f))
                advance(1)
                continue
            space = spaces[g["label"]]
            s0 = g["_code"]["s"]
            s1 = space.edit(s0, g["type"], mine)
            z0, z1 = space.to_z(s0), space.to_z(s1)
            before, after = space.decode(np.stack([z0, z1]), g["type"], shape, body, rep)
            direct = load_maps(g["maps_path"])
            local = all(EDIT_NAMES.get(n, n) in BORDER_EDITS for n, _ in mine)
            maps = transfer_edit(direct, before, after, body, local=local) if cfg.keep_detail else after
            if not maps.mask.any():
                raise InputError(f"The edits {mine} leave nothing of the {g['label']} garment.")
            v, f, _ = decode_garment(maps, body, shape, g["label"])
            io.write_mesh(out / g["mesh"], v, f)
            save_maps(maps, out / g["maps"])
            ov, of = _mesh(g["mesh_path"])
            change = surface_error(ov, of, v, f, n=20_000)
            style0 = space.predict_style(s0, g["type"])
            style1 = space.predict_style(s1, g["type"])
            unchanged = change["surface_max"] < UNCHANGED_MM
            if unchanged:
                outside = [f"{k} {style1[k]:+.2f}" for k in style1 if not -0.05 <= style1[k] <= 1.05]
                ctx.log.warning(
                    "edit: %s left the %s garment unchanged (no point moved by %g mm)%s.",
                    ", ".join(f"{n}={x:+g}" for n, x in mine),
                    g["label"],
                    UNCHANGED_MM,
                    (
                        f": the edit asks for {', '.join(outside)}, outside the 0-1 range of the garments the space "
                        "was trained on, and the space holds nothing beyond it"
                    )
                    if outside
                    else ": the decoded edit moves no border by a texel; ask for more",
                )
            entry.update(
                unchanged=bool(unchanged),
                edited=True,
                edits=[f"{n}={x:+g}" for n, x in mine],
                s_before=np.round(s0, 4).tolist(),
                s_after=np.round(s1, 4).tolist(),
                style_before={k: round(x, 3) for k, x in style0.items()},
                style_after={k: round(x, 3) for k, x in style1.items()},
                change_mm={
                    k: round(change[k], 2) for k in ("to_rec_mean", "to_orig_mean", "surface_p99", "surface_max")
                },
                texels_before=int(direct.mask.sum()),
                texels_after=int(maps.mask.sum()),
            )
            listing.append(entry)
            metrics[f"{g['label']}_texels_change"] = int(maps.mask.sum()) - int(direct.mask.sum())
            metrics[f"{g['label']}_change_p99_mm"] = round(change["surface_p99"], 2)
            rows.append((g["label"], ov, of, v, f))
            advance(1)
    _write_listing(out, listing, [f"{n}={x:+g}" for n, x in edits])
    write_png(out / OUTPUTS["preview"], _preview(rows, body, shape))
    metrics["edited"] = sum(1 for e in listing if e.get("edited"))
    metrics["unchanged"] = sum(1 for e in listing if e.get("unchanged"))
    return metrics


def _mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    m = io.read_scan(path)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _read_code(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in ("z", "s")}
            out["weights_sha256"] = str(z["weights_sha256"])
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"Cannot read the garment code {path}: {err}.") from err
    if not all(np.isfinite(v).all() for v in (out["z"], out["s"])):
        raise InputError(f"The garment code {path} holds NaN or Inf.")
    out["s"] = out["s"].astype(np.float64)
    return out


def _weights_of(g: dict, src: Path) -> Path:
    """The weights file encode coded a garment with (where encode found it, else the shipped file of
    that name), checked against the sha256 the code file records."""
    from deepcloth.nets.space import WEIGHTS_DIR
    from deepcloth.pipeline import store

    code = _read_code(src / g["code"])
    for c in (Path(g.get("weights_file", "")), WEIGHTS_DIR / g["weights"]):
        if c.is_file() and store.file_digest(c) == code["weights_sha256"]:
            return c
    raise InputError(
        f"The weights the {g['label']} garment was coded with ({g['weights']}) are not there any more; run encode again."
    )


def _write_listing(out: Path, listing: list[dict], edits: list[str]) -> None:
    doc = {"format": FORMAT, "edits": edits, "garments": listing}
    try:
        (out / OUTPUTS["garments"]).write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as err:
        raise StorageError(f"Cannot write {out / OUTPUTS['garments']}: {err.strerror or err}.") from err


def _preview(rows, body, shape) -> np.ndarray:
    """Row 1: each garment before the edits, row 2: after, on the T-posed body."""
    from deepcloth.garment.types import label_index

    tbv = body.tpose_vertices(shape)
    top, bottom = [(MeshView(tbv, body.faces), BODY_COLOR)], [(MeshView(tbv, body.faces), BODY_COLOR)]
    for label, ov, of, v, f in rows:
        c = tuple(LABEL_COLOURS[label_index(label)])
        top.append((MeshView(ov, of), c))
        bottom.append((MeshView(v, f), c))
    return render_rows([top, bottom], size=300)
