"""encode: each segmented garment in the garment space — its type, T-pose maps and T-pose mesh.

Method ``direct`` (paper Fig. 6 without a network; library: ``deepcloth.garment.encode``): un-pose
the scan piece by inverse skinning with the fitted body, decide its type, map it into its layout,
fill the holes the garment encloses, decode the filled maps into the T-pose garment mesh (one fixed
topology for every later frame). ``garments.json`` lists, per garment, its label, type, layout,
files and metrics; ``<label>.ply`` is the T-pose mesh (UVs in ``<label>_maps.npz``'s decode),
``<label>_maps.npz`` the maps (``deepcloth.garment.maps.load_maps``).

Method ``infernet`` (paper section 6, ``deepcloth.nets.infernet``): 3DInferNet reads points of
the scan piece and of the fitted posed body and predicts the garment's ParamNet code z; its decode
is the garment (complete where the scanner saw nothing; the type is the direct path's). Method
``auto`` runs both; where the direct map covers less than ``auto_coverage`` of the garment InferNet
expects (``garment.encode.scan_coverage``), the direct map is completed with InferNet's decode
where the scanner saw nothing (never over scan surface segment called skin, shoes or hair), else
the direct garment is kept. ``garments.json`` says per garment which method was used ('direct',
'infernet' or 'completed') and that coverage.

Then the garment space (``deepcloth.nets.space``, paper section 5): ParamNet's encoder gives the
maps' latent code z and the PCA coordinates s (``<label>_code.npz``), and the code's decode is
written beside the direct garment (``<label>_decoded.ply``) with how far the two are apart. The
direct garment stays the one later stages use unless ``edit`` changes it."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from deepcloth.body.fit import FitResult
from deepcloth.errors import InputError, StorageError
from deepcloth.garment.encode import EncodeConfig, encode_direct, fitted_skinning
from deepcloth.garment.maps import save_maps
from deepcloth.garment.skinning import garment_weights, skin
from deepcloth.garment.types import GARMENT_LABELS, garment_type
from deepcloth.pipeline.stage import Context
from deepcloth.render.offscreen import MeshView, render_rows
from deepcloth.render.palette import BODY_COLOR, LABEL_COLOURS
from deepcloth.render.video import write_png
from deepcloth.scan import io

NAME = "encode"
VERSION = 6
SECTIONS: tuple[str, ...] = ("body", "representation")
INPUTS = {
    "garments": "segment.garments",
    "meshes": "segment.meshes",
    "labels": "segment.labels",
    "fit": "align.fit",
    "scan": "cleanup.mesh",
}
OUTPUTS = {"garments": "garments.json", "preview": "preview.png"}
FORMAT = 1


@dataclass(frozen=True)
class Config(EncodeConfig):
    """The direct encode's settings plus the method."""

    method: Literal["direct", "infernet", "auto"] = "auto"
    """How a scan garment reaches the garment space: 'direct' (inverse skinning and UV mapping of
    what the scanner saw), 'infernet' (3DInferNet predicts the ParamNet code from the scan's points
    and the fitted body; the garment is that code's decode, complete where the scan is not) or
    'auto' (per garment: where the scan covers less than ``auto_coverage`` of the garment InferNet
    expects, the direct map completed with InferNet's decode where the scanner saw nothing; else
    direct; measured better than direct on full and partial held-out scans). docs/pipeline.md."""
    auto_coverage: float = 0.85
    """'auto' completes a garment with InferNet when the direct map covers less than this share of
    InferNet's decoded mask (``garment.encode.scan_coverage``)."""
    weights_infernet_body_atlas: str = ""
    """3DInferNet weights (.safetensors) for upper garments, pants and jumpsuits ('' = the shipped ones)."""
    weights_infernet_cylinder: str = ""
    """3DInferNet weights for skirts and dresses ('' = the shipped ones)."""
    code: bool = True
    """Give each garment its ParamNet code z and PCA coordinates s (what ``edit`` moves). Needs
    weights of the garment's layout trained at the representation's resolution; where there are
    none the code is left out and garments.json says why."""
    weights_body_atlas: str = ""
    """ParamNet weights (.safetensors) for upper garments, pants and jumpsuits ('' = the shipped ones)."""
    weights_cylinder: str = ""
    """ParamNet weights for skirts and dresses ('' = the shipped ones)."""


def weights_path(cfg: Config, layout: str) -> Path:
    """The ParamNet weights a layout's garments are coded with."""
    from deepcloth.nets.space import default_weights

    given = cfg.weights_body_atlas if layout == "body_atlas" else cfg.weights_cylinder
    return Path(given).expanduser() if given else default_weights(layout)


def infernet_path(cfg: Config, layout: str) -> Path:
    """The 3DInferNet weights a layout's garments are inferred with."""
    from deepcloth.nets.infernet import default_weights

    given = cfg.weights_infernet_body_atlas if layout == "body_atlas" else cfg.weights_infernet_cylinder
    return Path(given).expanduser() if given else default_weights(layout)


def weights(cfg: Config) -> list[Path]:
    """The weights files this config loads (their hashes are part of the cache key)."""
    layouts = ("body_atlas", "cylinder")
    paths = [weights_path(cfg, lay) for lay in layouts] if cfg.code or cfg.method != "direct" else []
    if cfg.method != "direct":
        paths += [infernet_path(cfg, lay) for lay in layouts]
    return [p for p in paths if p.is_file()]


def infer_models(cfg: Config, layout: str, resolution: int, cache: dict):
    """(InferNet, GarmentSpace) of a layout, or the reason there are none (a string). A weights
    file the config names that does not exist is a MissingInputError; so are missing shipped
    weights when ``method`` is 'infernet' (with 'auto' the garment stays direct)."""
    from deepcloth.errors import MissingInputError
    from deepcloth.nets import infernet
    from deepcloth.nets.space import GarmentSpace

    if layout in cache:
        return cache[layout]
    named = cfg.weights_infernet_body_atlas if layout == "body_atlas" else cfg.weights_infernet_cylinder
    paths = (infernet_path(cfg, layout), weights_path(cfg, layout))
    for p in paths:
        if not p.is_file():
            why = f"no 3DInferNet and ParamNet weights for the {layout} layout ({p} is missing)"
            if named or cfg.method == "infernet":
                raise MissingInputError(f"encode.method {cfg.method} needs {why}.")
            cache[layout] = why
            return why
    space = GarmentSpace.load(paths[1], layout=layout)
    if space.net.cfg.resolution != resolution:
        why = f"ParamNet is trained at R{space.net.cfg.resolution}, the representation is R{resolution}"
        if cfg.method == "infernet":
            from deepcloth.errors import ConfigError

            raise ConfigError(f"encode.method infernet: {why}; set representation.resolution to match.")
        cache[layout] = why
        return why
    cache[layout] = (infernet.load(paths[0]), space)
    return cache[layout]


def encode_config(cfg: Config) -> EncodeConfig:
    return EncodeConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(EncodeConfig)})


def read_segment(garments_json: Path, meshes_npz: Path) -> tuple[dict, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """segment's listing and its garment meshes by label (InputError on a broken pair)."""
    try:
        doc = json.loads(Path(garments_json).read_text())
        listing = [g["label"] for g in doc["garments"]]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"Cannot read segment's garment list {garments_json}: {err}.") from err
    try:
        with np.load(meshes_npz, allow_pickle=False) as z:
            meshes = {name: (z[f"{name}_vertices"], z[f"{name}_faces"]) for name in listing}
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"segment's garment meshes {meshes_npz} do not match its list: {err}.") from err
    return doc, meshes


def read_encoded(stage_dir: Path) -> list[dict]:
    """The garments encode wrote (its ``garments.json`` entries, file names resolved to paths)."""
    path = Path(stage_dir) / OUTPUTS["garments"]
    try:
        doc = json.loads(path.read_text())
        entries = list(doc["garments"])
        for g in entries:
            garment_type(g["type"])
            g["mesh_path"] = Path(stage_dir) / g["mesh"]
            g["maps_path"] = Path(stage_dir) / g["maps"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"Cannot read encode's garment list {path}: {err}.") from err
    return entries


def code_garment(e, body, shape: np.ndarray, cfg: Config, rep, spaces: dict, out: Path) -> dict:
    """ParamNet's code of an encoded garment ``e``: writes ``<label>_code.npz`` and
    ``<label>_decoded.ply``; returns the garments.json entry part (or why there is no code)."""
    from deepcloth.garment.encode import decode_garment
    from deepcloth.garment.metrics import surface_error
    from deepcloth.nets.space import GarmentSpace
    from deepcloth.pipeline import store

    layout = e.maps.layout
    path = weights_path(cfg, layout)
    if not path.is_file():
        if layout == "body_atlas" and cfg.weights_body_atlas or layout == "cylinder" and cfg.weights_cylinder:
            from deepcloth.errors import MissingInputError

            raise MissingInputError(f"The ParamNet weights {path} given for the {layout} layout do not exist.")
        return {"code": None, "code_skipped": f"no ParamNet weights for the {layout} layout are installed"}
    if layout not in spaces:
        spaces[layout] = GarmentSpace.load(path, layout=layout)
    space = spaces[layout]
    if space.net.cfg.resolution != e.maps.resolution:
        return {
            "code": None,
            "code_skipped": f"ParamNet is trained at R{space.net.cfg.resolution}, the maps are R{e.maps.resolution}",
        }
    z = space.encode([e.maps])[0]
    s = space.to_s(z)
    dec = space.decode(z[None], e.garment_type, shape, body, rep)[0]
    dv, df, _ = decode_garment(dec, body, shape, e.label)
    io.write_mesh(out / f"{e.label}_decoded.ply", dv, df)
    np.savez(
        out / f"{e.label}_code.npz",
        z=z.astype(np.float32),
        s=s.astype(np.float32),
        layout=np.array(layout),
        type=np.array(e.garment_type),
        weights_sha256=np.array(store.file_digest(path)),
    )
    err = surface_error(e.vertices, e.faces, dv, df, n=20_000)
    inter = float((dec.mask & e.maps.mask).sum())
    union = float((dec.mask | e.maps.mask).sum())
    return {
        "code": f"{e.label}_code.npz",
        "decoded": f"{e.label}_decoded.ply",
        "weights": path.name,
        "weights_file": str(path.resolve()),
        "code_metrics": {
            "decoded_to_direct_mean_mm": round(err["surface_mean"], 2),
            "decoded_to_direct_p99_mm": round(err["surface_p99"], 2),
            "mask_iou": round(inter / max(union, 1.0), 4),
            "style": {k: round(v, 3) for k, v in space.predict_style(s, e.garment_type).items()},
        },
    }


def choose_method(e, piece_vertices, piece_faces, body, fit, cfg: Config, rep, models: dict, not_cloth):
    """The garment of ``method`` 'infernet' or 'auto' for a direct encode ``e`` (its type is kept)
    and what garments.json says about the choice: the method used ('direct', 'infernet', or
    'completed': direct where the scan saw the garment, InferNet's decode where it saw nothing), the
    scan's coverage of the garment InferNet expects and, where InferNet could not be used, why.
    ``not_cloth`` are the scan's points segment called skin, shoes or hair."""
    from deepcloth.garment.encode import complete_maps, garment_from_maps, infer_maps, scan_coverage, seen_not_cloth

    got = infer_models(cfg, e.maps.layout, e.maps.resolution, models)
    if isinstance(got, str):
        return e, {"method": "direct", "infernet_skipped": got}
    net, space = got
    inferred, _ = infer_maps(piece_vertices, piece_faces, e.garment_type, body, fit, net, space, rep)
    if not inferred.mask.any():
        if cfg.method == "infernet":
            raise InputError(f"InferNet's code of the {e.label} garment decodes to an empty map.")
        return e, {"method": "direct", "infernet_skipped": "InferNet's code decodes to an empty map"}
    cover = round(scan_coverage(e.maps.mask, inferred.mask), 4)
    ecfg = encode_config(cfg)
    if cfg.method == "infernet":
        done = garment_from_maps(inferred, e.label, body, fit, piece_vertices, piece_faces, ecfg, unposed=e.unposed)
        return done, {"method": "infernet", "scan_coverage": cover}
    if cover >= cfg.auto_coverage:
        return e, {"method": "direct", "scan_coverage": cover}
    maps, added = complete_maps(e.maps, inferred, seen_not_cloth(inferred, body, fit, not_cloth))
    done = garment_from_maps(
        maps, e.label, body, fit, piece_vertices, piece_faces, ecfg,
        filled_texels=e.metrics["filled_texels"] + added, unposed=e.unposed,
    )  # fmt: skip
    return done, {"method": "completed", "scan_coverage": cover, "inferred_texels": added}


def preview(pieces, encoded, body, fit) -> np.ndarray:
    """Row 1: the scan's garment pieces as segment cut them; row 2: each decoded garment skinned
    back into the scan's pose (what the garment space holds of them); row 3: the T-pose garments
    on the T-posed body."""
    from deepcloth.garment.types import label_index

    skinning, _ = fitted_skinning(body, fit.pose, fit.shape, fit.translation, fit.scale)
    tbv = body.tpose_vertices(fit.shape)
    scan_row, posed_row, tpose_row = [], [], [(MeshView(tbv, body.faces), BODY_COLOR)]
    for e in encoded:
        pv, pf = pieces[e.label]
        w = garment_weights(e.vertices, e.faces, tbv, body.faces, body.skin_weights, 0.02)
        colour = tuple(LABEL_COLOURS[label_index(e.label)])
        scan_row.append((MeshView(pv, pf), colour))
        posed_row.append((MeshView(skin(e.vertices, w, skinning), e.faces), colour))
        tpose_row.append((MeshView(e.vertices, e.faces), colour))
    return render_rows([scan_row, posed_row, tpose_row], size=300)


def run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float | str]:
    seg, pieces = read_segment(inputs["garments"], inputs["meshes"])
    body = ctx.body()
    fit = FitResult.from_json(Path(inputs["fit"]), body)
    rep = ctx.section("representation")
    labels = [lb for lb in pieces if lb in GARMENT_LABELS]
    if not labels:
        raise InputError("segment found no garment (upper, lower or skirt) on this scan; there is nothing to encode.")
    encoded, listing, spaces, models = [], [], {}, {}

    read: dict[str, np.ndarray] = {}

    def not_cloth() -> np.ndarray:
        """The cleaned scan's vertices segment called skin, shoes or hair (read once)."""
        from deepcloth.garment.types import HAIR, SHOES, SKIN

        if "points" in read:
            return read["points"]
        mesh = io.read_scan(inputs["scan"])
        try:
            scan_labels = np.load(inputs["labels"], allow_pickle=False)
        except (OSError, ValueError) as err:
            raise InputError(f"Cannot read segment's labels {inputs['labels']}: {err}.") from err
        if scan_labels.shape != (mesh.n_vertices,):
            raise InputError(
                f"segment's labels ({scan_labels.shape}) do not match the cleaned scan ({mesh.n_vertices} vertices)."
            )
        read["points"] = mesh.vertices[np.isin(scan_labels, (SKIN, SHOES, HAIR))]
        return read["points"]

    with ctx.progress("encoding garments", len(labels)) as advance:
        for label in labels:
            v, f = pieces[label]
            e = encode_direct(
                v, f, label, body, fit, dress=bool(seg.get("dress")), representation=rep, cfg=encode_config(cfg)
            )
            chosen = {"method": "direct"}
            if cfg.method != "direct":
                e, chosen = choose_method(e, v, f, body, fit, cfg, rep, models, not_cloth())
            io.write_mesh(out / f"{label}.ply", e.vertices, e.faces)
            save_maps(e.maps, out / f"{label}_maps.npz")
            encoded.append(e)
            listing.append(
                {
                    "label": label,
                    "type": e.garment_type,
                    "layout": e.maps.layout,
                    "mesh": f"{label}.ply",
                    "maps": f"{label}_maps.npz",
                    "metrics": e.metrics,
                    **chosen,
                }
            )
            if cfg.code:
                listing[-1].update(
                    code_garment(e, body, np.asarray(fit.shape, dtype=np.float64), cfg, rep, spaces, out)
                )
            advance(1)
    doc = {"format": FORMAT, "method": cfg.method, "shape": np.asarray(fit.shape).tolist(), "garments": listing}
    try:
        (out / OUTPUTS["garments"]).write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as err:
        raise StorageError(f"Cannot write {out / OUTPUTS['garments']}: {err.strerror or err}.") from err
    write_png(out / OUTPUTS["preview"], preview(pieces, encoded, body, fit))
    metrics: dict[str, float | str] = {"garments": len(encoded)}
    metrics["types"] = ",".join(f"{e.label}:{e.garment_type}" for e in encoded)
    metrics["methods"] = ",".join(f"{g['label']}:{g['method']}" for g in listing)
    for e in encoded:
        metrics[f"{e.label}_coverage"] = e.metrics["coverage"]
        metrics[f"{e.label}_mean_mm"] = e.metrics["piece_to_decoded_mean_mm"]
        metrics[f"{e.label}_filled_share"] = e.metrics["filled_share"]
    for g in listing:
        if g.get("code"):
            metrics[f"{g['label']}_code_mean_mm"] = g["code_metrics"]["decoded_to_direct_mean_mm"]
            metrics[f"{g['label']}_code_iou"] = g["code_metrics"]["mask_iou"]
    return metrics
