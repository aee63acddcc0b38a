"""Benchmark of the encode stage (method ``direct``) against scans with known garments.

Every scan runs through the pipeline itself (cleanup → align → segment → encode, the runner behind
``deepcloth run --until encode``, default config) in ``runs/bench_encode/runs`` (stages are cached
there; ``--fresh`` recomputes them). Each recovered garment is compared with the truth garment of
the same label:

- posed: the decoded T-pose garment skinned back into the fitted pose (as ``encode_direct`` does
  for its own metrics) against the truth part in the scan's frame. Distances from area-uniform
  samples of one surface to the other surface, both ways (``*_truth_to_rec`` what was lost,
  ``*_rec_to_truth`` what was made up), ``chamfer_*_mean`` the mean of the two directional means,
  ``chamfer_*_p99`` the 99th percentile of both directions pooled (mm);
- T-pose: the truth part un-posed by inverse skinning with the TRUE pose and shape against the
  recovered T-pose garment, which lies on the FITTED shape: the shape error of align is part of
  this figure;
- T-pose exact (virtual scans, tops and legwear): the scene's garments dressed directly on the
  T-posed body with the same random draws (``exact_tpose_parts``): ``chamfer_tpose_exact_*``
  compares the recovered garment with it, ``truth_unpose_mean`` / ``_p99`` (mm, per vertex) is
  how far inverse skinning moves the truth part itself from it (the un-pose's own error, where
  limbs touch the torso);
- ``coverage``: share of the truth garment's area within 1 cm of the recovered one (posed);
  ``invented``: share of the recovered garment's area farther than 1 cm from the truth;
- ``type_correct`` (decided vs true type; ``true_type`` / ``decided_type`` records carry the names
  as their unit), ``filled_share`` (encode's own: filled texels over all garment texels);
- ``holes`` / ``holes_area`` (cm²): regions of ≥ 10 cm² of the truth garment farther than 1 cm from
  every recovered garment and enclosed by covered cloth (touching no truth boundary): left
  unfilled, or torn by the decode; ``closed`` / ``closed_area``: regions of the recovered garment
  farther than 1 cm from every truth garment that touch none of its boundaries (an opening filled
  or capped over, a fusion web, skin taken for cloth all round); both in the scan's pose;
- ``tpose_inside``: share of the recovered T-pose garment's area more than 3 mm inside the fitted
  T-pose body (``truth_tpose_inside``: the un-posed truth in the true T-pose body);
- ``<prefix>all``: every recovered garment together against every truth garment together (what is
  left when the line between two labels differs, e.g. a jumpsuit's waist);
- per scan: ``missing`` / ``spurious`` garments (a truth label with no recovered garment, or the
  reverse), ``failed`` (a stage refused the scan), stage times (s, from the run's manifests; CPU
  contended), ``truth_skinning_check`` (mm: the truth transforms reproduce the truth body; for
  composites the vertex error of the truth fit).

Cases: ``<outfit>/<label>`` are the tuning set (split seed 0: a random Anny shape, pose and facing
per outfit), ``heldout/<outfit>/<label>`` the held-out set (split seed 1: other shapes, poses and
facings of the same outfits; not used to choose any setting),
``composite/<name>/<label>`` the shared MakeHuman composites (A-pose, layered, no scanner holes;
truth pose and shape from a least-squares fit of the body to the hm08 base mesh under the clothes;
the outfit mesh split into pieces as ``deepcloth.garment.makehuman.split_pieces`` does, a jumpsuit
into ``lower`` over the legs and ``upper`` elsewhere), skipped with a printed reason when
``../shared/data`` lacks them. Outfits: the procedural ones and the bundled MakeHuman ones
(``mh_*``) of the virtual scanner.

    python bench/encode.py [--quick] [--json FILE] [--splits tune,heldout,composite] [--outfits A,B]
                           [--fresh] [--sheet PNG]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
WORK = ROOT / "runs" / "bench_encode"
BENCH = "encode"
PROCEDURAL = ("tshirt_pants", "longsleeve_shorts", "tank_skirt", "dress", "loose_tshirt_shorts")
MAKEHUMAN = (
    "mh_male_casualsuit01",
    "mh_male_casualsuit02",
    "mh_male_casualsuit03",
    "mh_female_casualsuit01",
    "mh_female_sportsuit01",
)
SPLIT_SEEDS = {"tune": 0, "heldout": 1}
"""Seed of each virtual split (per outfit: make_scan_set(seed=1000 * split seed + outfit index))."""
COMPOSITES = ("mh_male_casualsuit01", "mh_female_sportsuit01")
QUICK = ("tshirt_pants", "dress")
NEAR = 0.01
"""Coverage / invention distance (m)."""
GAP_MIN_AREA = 0.001
"""Smallest enclosed gap (m²: 10 cm²) counted as a hole or a closed-over region."""
FINE = 0.015
"""Edge length (m) the meshes are subdivided to before gaps are looked for."""
INSIDE = 0.003
"""Depth (m) inside the T-pose body that counts as inside."""


# ------------------------------------------------------------------------------------------------
# Scans and the pipeline


def virtual_scan_folder(body, split: str, outfit: str) -> tuple[Path, int]:
    """The virtual scan of ``outfit`` in ``split`` (made on first use under runs/bench_encode/scans)
    and the seed its scene was dressed with."""
    from deepcloth.synth.virtual_scan import make_scan_set

    k = (PROCEDURAL + MAKEHUMAN).index(outfit)
    seed = 1000 * SPLIT_SEEDS[split] + k
    folder = make_scan_set(body, WORK / "scans" / split / outfit, 1, seed=seed, outfits=(outfit,))[0]
    return folder, 1000 * seed  # make_scan_set dresses scan i with seed * 1000 + i


def run_pipeline(scan: Path, run_dir: Path, fresh: bool) -> dict:
    """cleanup → align → segment → encode on ``scan`` in ``run_dir`` (the CLI's runner, default
    config); returns the stage wall times (s) from the manifests."""
    from deepcloth.pipeline import runner

    resolved = runner.resolve_config(None, None, [], reuse_saved=False)
    names = runner.select(None, "encode")
    with runner.open_run(run_dir, scan):
        runner.run_stages(run_dir, names, resolved, force=fresh)
    times = {}
    for name in names:
        doc = json.loads((run_dir / name / "manifest.json").read_text())
        times[name] = float(doc.get("timings", {}).get("wall_s", float("nan")))
    return times


def _affine(rotation, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, np.float64)
    m[:3, 3] = np.asarray(translation, np.float64)
    return m


def _read_mesh(path: Path):
    import trimesh

    m = trimesh.load(path, process=False, force="mesh")
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _join(meshes):
    """One mesh (vertices, faces) of several."""
    vs, fs, n = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def _garment(vertices, faces, kind: str) -> dict:
    """A truth garment: its mesh and its type."""
    return {"vertices": vertices, "faces": faces, "type": kind}


def _knee_z(body, shape) -> float:
    from deepcloth.body.base import tpose_joints

    sj = body.semantic_joints()
    j = tpose_joints(body, shape)
    return float(0.5 * (j[sj["l_knee"], 2] + j[sj["r_knee"], 2]))


def exact_tpose_parts(body, outfit, shape, scene_seed: int) -> dict[str, np.ndarray]:
    """The scene's garment parts dressed on the T-posed body instead of the posed one (same
    random draws, same vertex order): the T-pose truth the un-pose should reach, by part name.
    Skirts and dresses are left out (their hull is rebuilt around the T-posed legs)."""
    from deepcloth.synth.virtual_scan import dress_body, makehuman_parts

    rest = body.tpose_vertices(shape)
    parts = dress_body(rest, body.faces, body.regions, rest, outfit, np.random.default_rng(scene_seed))
    if outfit.makehuman:
        parts[1:1] = makehuman_parts(body, outfit.makehuman, rest)
    return {p.name: p.vertices for p in parts if p.name not in ("skirt", "dress_skirt", "dress_bodice")}


def virtual_truth(body, folder: Path, frame, scene_seed: int) -> dict:
    """Truth of a virtual scan in the run's pipeline frame: garments by label with their true type
    (and, where it exists, the exact T-pose garment, :func:`exact_tpose_parts`), the true skinning
    transforms (J, 4, 4), posed body vertices and shape."""
    from deepcloth.garment.skinning import skin
    from deepcloth.garment.types import GARMENT_LABELS, SCAN_LABELS
    from deepcloth.synth.virtual_scan import makehuman_pieces, outfit_named

    truth = json.loads((folder / "truth.json").read_text())
    with np.load(folder / "truth.npz", allow_pickle=False) as z:
        body_vertices = z["body_vertices"]
    outfit = outfit_named(truth["outfit"])
    shape = np.asarray(truth["shape"], np.float64)
    pose = np.asarray(truth["pose"], np.float64)
    to_pipe = frame.to_pipeline @ _affine(truth["frame_rotation"], truth["frame_shift"])
    skinning = np.einsum("ab,jbc->jac", to_pipe, np.asarray(body.forward(pose, shape).skinning, np.float64))
    posed_body = frame.apply(body_vertices)
    check = skin(body.tpose_vertices(shape), np.asarray(body.skin_weights), skinning)
    exact = exact_tpose_parts(body, outfit, shape, scene_seed)
    by_label: dict[str, list] = {}
    exact_by_label: dict[str, list] = {}
    for p in truth["parts"]:
        if p["label"] in GARMENT_LABELS:
            v, f = _read_mesh(folder / p["file"])
            by_label.setdefault(p["label"], []).append((frame.apply(v), f))
            e = exact.get(p["name"])
            exact_by_label.setdefault(p["label"], []).append(e if e is not None and len(e) == len(v) else None)
    types = {}
    if outfit.makehuman:
        knee = _knee_z(body, body.default_shape())
        for g, lab in makehuman_pieces(body, outfit.makehuman):
            for k in np.unique(lab):
                name = SCAN_LABELS[k]
                if name == "upper":
                    types[name] = "upper"
                elif g.kind in ("pants", "shorts"):
                    types[name] = g.kind
                else:  # the trousers of a jumpsuit
                    types[name] = "pants" if g.rest_vertices[lab == k, 2].min() < knee else "shorts"
    else:
        if outfit.upper:
            types["upper"] = "upper"
        if outfit.lower:
            types["lower"] = outfit.lower
        if outfit.skirt:
            types["skirt"] = "dress" if outfit.skirt == "dress" else "skirt"
    garments = {lb: _garment(*_join(ms), types[lb]) for lb, ms in by_label.items()}
    for lb, ex in exact_by_label.items():
        if all(e is not None for e in ex):
            garments[lb]["tpose_exact"] = np.concatenate(ex)
    return {
        "garments": garments,
        "skinning": skinning,
        "posed_body": posed_body,
        "shape": shape,
        "skinning_check_mm": 1e3 * float(np.linalg.norm(check - posed_body, axis=1).max()),
    }


def composite_truth(body, name: str, frame) -> dict:
    """Truth of a shared composite in the run's pipeline frame: the outfit split into pieces
    (``makehuman.split_pieces``; a jumpsuit into ``lower`` where the fitted body under a vertex is
    a leg and ``upper`` elsewhere), truth pose and shape from a vertex fit of the body to the hm08
    base mesh under the clothes."""
    from deepcloth.body.base import REGIONS
    from deepcloth.body.fit import fit_to_vertices
    from deepcloth.garment.encode import fitted_skinning
    from deepcloth.garment.makehuman import split_pieces
    from deepcloth.geometry import closest_points, remove_unused
    from deepcloth.synth.virtual_scan import load_obj_labelled

    bv, _, _ = load_obj_labelled(SHARED / "makehuman" / "base_hm08.obj")
    truth_body = frame.apply(0.1 * bv[np.asarray(body.base_mesh_vertex_indices)])  # dm, Y up
    ref = fit_to_vertices(body, truth_body)
    skinning, fitted = fitted_skinning(body, ref.pose, ref.shape, ref.translation, ref.scale)
    obj = SHARED / "composites" / f"{name}.obj"
    v, f, lab = load_obj_labelled(obj, obj.with_name(f"{name}_labels.txt"))
    v = frame.apply(v)
    ov, of = remove_unused(v, f[(lab[f] == 1).all(axis=1)])
    root_z = float(ref.joints[0, 2])
    garments = {}
    legs = [REGIONS.index(r) for r in ("thigh", "shin", "foot")]
    knee = _knee_z(body, ref.shape) * ref.scale + float(ref.translation[2])
    for piece, fidx in split_pieces(ov, of, root_z):
        pv, pf = remove_unused(ov, of[fidx])
        if piece == "upper":
            garments["upper"] = _garment(pv, pf, "upper")
        elif piece in ("pants", "shorts"):
            garments["lower"] = _garment(pv, pf, piece)
        else:  # a jumpsuit: lower where the body under it is a leg, upper elsewhere (collar, cuffs)
            cl = closest_points(fitted, body.faces, pv)
            reg = np.asarray(body.regions)[np.asarray(body.faces)[cl.face, 0]]
            up = ~np.isin(reg, legs)
            fu = up[pf].sum(axis=1) >= 2
            garments["upper"] = _garment(*remove_unused(pv, pf[fu]), "upper")
            lv, lf = remove_unused(pv, pf[~fu])
            garments["lower"] = _garment(lv, lf, "pants" if lv[:, 2].min() < knee else "shorts")
    return {
        "garments": garments,
        "skinning": skinning,
        "posed_body": fitted,
        "shape": np.asarray(ref.shape, np.float64),
        "skinning_check_mm": float(ref.metrics.get("vertex_error_mm", float("nan"))),
    }


# ------------------------------------------------------------------------------------------------
# Comparison


def _distances(a_v, a_f, b_v, b_f, n: int, seed: int = 0):
    """Distances from area-uniform samples of a to surface b, and of b to a (and the samples)."""
    from deepcloth.geometry import closest_points, surface_samples

    pa = surface_samples(a_v, a_f, n, seed)
    pb = surface_samples(b_v, b_f, n, seed + 1)
    return closest_points(b_v, b_f, pa).distance, closest_points(a_v, a_f, pb).distance, pa, pb


def _regions_near(body, tbv, points) -> str:
    from deepcloth.body.base import REGIONS
    from deepcloth.geometry import closest_points

    cl = closest_points(tbv, body.faces, points)
    reg = np.asarray(body.regions)[np.asarray(body.faces)[cl.face, 0]]
    counts = np.bincount(reg, minlength=len(REGIONS))
    top = [REGIONS[i] for i in np.argsort(-counts)[:2] if counts[i] > 0.2 * len(points)]
    return "+".join(top)


def _fine(v, f):
    """The mesh subdivided until no edge is longer than FINE (so that vertex sets resolve regions
    of a few cm² on coarse artist meshes too)."""
    import trimesh

    v2, f2 = trimesh.remesh.subdivide_to_size(np.asarray(v, np.float64), np.asarray(f, np.int64), FINE, max_iter=20)
    return np.asarray(v2, np.float64), np.asarray(f2, np.int64)


def enclosed_gaps(v, f, away: np.ndarray, min_area: float):
    """Connected regions of the mesh's vertices flagged ``away`` that touch no boundary vertex
    and cover at least ``min_area`` m²: [(area, vertex indices)], largest first."""
    from deepcloth.geometry import boundary_vertices, components, vertex_areas

    if not away.any():
        return []
    _, lab = components(len(v), f, mask=away)
    area = vertex_areas(v, f)
    edge = np.zeros(len(v), bool)
    edge[boundary_vertices(f, len(v))] = True
    out = []
    for k in np.unique(lab[away]):
        idx = np.flatnonzero((lab == k) & away)
        a = float(area[idx].sum())
        if a >= min_area and not edge[idx].any():
            out.append((a, idx))
    return sorted(out, key=lambda x: -x[0])


def gap_check(label, recovered, truths, body, body_vertices):
    """Enclosed gaps of garment ``label`` in the scan's pose: (counts and areas, descriptions).

    ``recovered`` / ``truths``: {label: (vertices, faces)} of every garment of the scan (posed).
    A ``hole`` is a region of the truth garment farther than NEAR from every recovered garment
    and enclosed by covered cloth (touching none of the truth's boundaries): cloth the scanner,
    segment or the fill missed, or a tear of the decode — not a hem put elsewhere or a waist hidden
    under a top, which reach a boundary. A ``closed`` region is the reverse, recovered cloth
    farther than NEAR from every truth garment that touches none of the recovered garment's
    boundaries: an opening filled or capped over, skin taken for cloth all round."""
    from deepcloth.geometry import closest_points

    def nearest(points, items):
        return np.min([closest_points(v, f, points).distance for v, f in items.values()], axis=0)

    found, lines = {}, []
    for kind, (v, f), others in (
        ("holes", truths[label], recovered),
        ("closed", recovered[label], truths),
    ):
        fv, ff = _fine(v, f)
        gaps = enclosed_gaps(fv, ff, nearest(fv, others) > NEAR, GAP_MIN_AREA)
        found[kind] = len(gaps)
        found[f"{kind}_area"] = 1e4 * sum(a for a, _ in gaps)
        what = "hole" if kind == "holes" else "closed over"
        lines += [f"{what} {1e4 * a:.0f} cm² at {_regions_near(body, body_vertices, fv[idx])}" for a, idx in gaps]
    return found, lines


def _inside_share(v, f, body_v, body_f, n: int) -> float:
    from deepcloth.geometry import signed_distance, surface_samples

    p = surface_samples(v, f, n, 7)
    return float((signed_distance(body_v, body_f, p) < -INSIDE).mean())


def evaluate_run(body, run_dir: Path, truth: dict, samples: int, sheet=None, case_prefix: str = ""):
    """Records of one scan's encode against its truth (and diagnostic lines): per label, and
    ``<prefix>all`` for every recovered garment together against every truth garment together
    (what is left when the split between labels differs, e.g. a jumpsuit's waist)."""
    from deepcloth.body.fit import FitResult
    from deepcloth.garment.encode import EncodeConfig, fitted_skinning
    from deepcloth.garment.skinning import garment_weights, skin, unpose
    from deepcloth.geometry import face_areas
    from deepcloth.stages.encode import read_encoded

    smoothing = EncodeConfig().unpose_smoothing
    fit = FitResult.from_json(run_dir / "align" / "fit.json", body)
    fit_skinning, fitted_body = fitted_skinning(body, fit.pose, fit.shape, fit.translation, fit.scale)
    tbv_fit = body.tpose_vertices(fit.shape)
    tbv_true = body.tpose_vertices(truth["shape"])
    records, notes = [], []

    def rec(case, metric, value, unit):
        records.append({"bench": BENCH, "case": case, "metric": metric, "value": round(float(value), 4), "unit": unit})

    def compare(case, truth_posed, truth_t, rec_posed, rec_t):
        """Posed and T-pose distances, coverage and invention; returns the T-pose distances of the
        recovered samples and the samples."""
        d_t, d_r, _, _ = _distances(*truth_posed, *rec_posed, samples)
        dt_t, dt_r, _, pr = _distances(*truth_t, *rec_t, samples)
        for tag, a, b in (("posed", d_t, d_r), ("tpose", dt_t, dt_r)):
            rec(case, f"chamfer_{tag}_mean", 500 * (a.mean() + b.mean()), "mm")
            rec(case, f"chamfer_{tag}_p99", 1e3 * np.percentile(np.concatenate([a, b]), 99), "mm")
            rec(case, f"{tag}_truth_to_rec_mean", 1e3 * a.mean(), "mm")
            rec(case, f"{tag}_truth_to_rec_p99", 1e3 * np.percentile(a, 99), "mm")
            rec(case, f"{tag}_rec_to_truth_mean", 1e3 * b.mean(), "mm")
            rec(case, f"{tag}_rec_to_truth_p99", 1e3 * np.percentile(b, 99), "mm")
        rec(case, "coverage", (d_t < NEAR).mean(), "fraction")
        rec(case, "invented", (d_r >= NEAR).mean(), "fraction")
        return dt_r, pr

    rec(case_prefix.rstrip("/"), "truth_skinning_check", truth["skinning_check_mm"], "mm")
    # the recovered garments in the T-pose and skinned back into the fitted pose (as encode_direct)
    recovered = {}
    for e in read_encoded(run_dir / "encode"):
        v, f = _read_mesh(e["mesh_path"])
        wd = garment_weights(v, f, tbv_fit, body.faces, body.skin_weights, smoothing)
        recovered[e["label"]] = {"t": (v, f), "posed": (skin(v, wd, fit_skinning), f), "entry": e}
    # the truth garments posed (scan frame) and un-posed with the true pose and shape
    truths = {}
    for label, g in truth["garments"].items():
        wt = garment_weights(g["vertices"], g["faces"], truth["posed_body"], body.faces, body.skin_weights, smoothing)
        tt = unpose(g["vertices"], wt, truth["skinning"])
        truths[label] = {"posed": (g["vertices"], g["faces"]), "t": (tt, g["faces"]), "g": g}
    rec_parts = {lb: r["posed"] for lb, r in recovered.items()}
    truth_parts = {lb: t["posed"] for lb, t in truths.items()}
    for label in sorted(set(truths) | set(recovered)):
        case = f"{case_prefix}{label}"
        if label not in recovered:
            kind = truths[label]["g"]["type"]
            rec(case, "missing", 1, "count")
            rec(case, "coverage", 0.0, "fraction")
            rec(case, "type_correct", 0, "bool")
            rec(case, "true_type", 1, kind)
            notes.append(f"{case}: the truth {kind} was not recovered")
            continue
        r = recovered[label]
        e = r["entry"]
        v, f = r["t"]
        if label not in truths:
            rec(case, "spurious", 1, "count")
            rec(case, "spurious_area", face_areas(v, f).sum(), "m2")
            notes.append(f"{case}: a {e['type']} was recovered where the truth has no {label} garment")
            continue
        t = truths[label]
        g = t["g"]
        dt_r, pr = compare(case, t["posed"], t["t"], r["posed"], r["t"])
        if "tpose_exact" in g:  # what inverse skinning does to the truth itself, per vertex
            d = 1e3 * np.linalg.norm(t["t"][0] - g["tpose_exact"], axis=1)
            rec(case, "truth_unpose_mean", d.mean(), "mm")
            rec(case, "truth_unpose_p99", np.percentile(d, 99), "mm")
            de_t, de_r, _, _ = _distances(g["tpose_exact"], g["faces"], v, f, samples)
            rec(case, "chamfer_tpose_exact_mean", 500 * (de_t.mean() + de_r.mean()), "mm")
            rec(case, "chamfer_tpose_exact_p99", 1e3 * np.percentile(np.concatenate([de_t, de_r]), 99), "mm")
            if np.percentile(d, 99) > 20:
                worst = t["t"][0][d >= np.percentile(d, 99)]
                notes.append(
                    f"{case}: inverse skinning moves the truth itself up to {np.percentile(d, 99):.0f} mm "
                    f"(p99) from its T-pose, at {_regions_near(body, tbv_true, worst)}"
                )
        rec(case, "type_correct", e["type"] == g["type"], "bool")
        rec(case, "true_type", 1, g["type"])
        rec(case, "decided_type", 1, e["type"])
        rec(case, "filled_share", e["metrics"]["filled_share"], "fraction")
        counts, where = gap_check(label, rec_parts, truth_parts, body, fitted_body)
        for k, n in counts.items():
            rec(case, k, n, "cm2" if k.endswith("_area") else "count")
        rec(case, "tpose_inside", _inside_share(v, f, tbv_fit, body.faces, samples // 4), "fraction")
        rec(case, "truth_tpose_inside", _inside_share(*t["t"], tbv_true, body.faces, samples // 4), "fraction")
        if e["type"] != g["type"]:
            notes.append(f"{case}: decided {e['type']}, truth {g['type']}")
        notes += [f"{case}: {w}" for w in where]
        # where the T-pose error is: the body region under the worst 1 % of recovered samples
        if np.percentile(dt_r, 99) > 0.03:
            worst = pr[dt_r >= np.percentile(dt_r, 99)]
            notes.append(
                f"{case}: T-pose p99 {1e3 * np.percentile(dt_r, 99):.0f} mm recovered→truth, worst at "
                f"{_regions_near(body, tbv_fit, worst)}"
            )
        if sheet is not None:
            err = np.clip(closest_points_distance(*t["t"], v) / 0.03, 0, 1)
            colour = np.stack([err, 0.3 * (1 - err), 1 - err], axis=1)
            sheet.append((f"{case} truth T", [(*t["t"], (0.55, 0.55, 0.55))]))
            sheet.append((f"{case} rec T", [(v, f, colour)]))
    if truths and recovered:

        def union(items, key):
            return _join([it[key] for it in items.values()])

        compare(
            f"{case_prefix}all",
            union(truths, "posed"),
            union(truths, "t"),
            union(recovered, "posed"),
            union(recovered, "t"),
        )
    return records, notes


def closest_points_distance(v, f, points) -> np.ndarray:
    from deepcloth.geometry import closest_points

    return closest_points(v, f, points).distance


# ------------------------------------------------------------------------------------------------
# Table


def _fmt(x, digits=1):
    return "" if x is None else f"{x:.{digits}f}"


def summary_records(records):
    """Per-type and per-split means (``type/<type>``, ``split/<split>``) over the compared garments."""
    by: dict[str, dict] = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r
    out = []
    groups: dict[str, list[str]] = {}
    for case, m in by.items():
        split = case.split("/")[0] if case.split("/")[0] in ("heldout", "composite") else "tune"
        if case.endswith("/all") and "coverage" in m:
            groups.setdefault(f"all/{split}", []).append(case)
        if "true_type" not in m:
            continue
        groups.setdefault(f"type/{m['true_type']['unit']}", []).append(case)
        groups.setdefault(f"split/{split}", []).append(case)
    keys = (
        "chamfer_posed_mean",
        "chamfer_posed_p99",
        "chamfer_tpose_mean",
        "chamfer_tpose_p99",
        "chamfer_tpose_exact_mean",
        "truth_unpose_p99",
        "coverage",
        "invented",
        "type_correct",
        "filled_share",
        "holes",
        "holes_area",
        "closed",
        "closed_area",
        "tpose_inside",
    )
    for g in sorted(groups):
        cases = groups[g]
        out.append({"bench": BENCH, "case": g, "metric": "garments", "value": len(cases), "unit": "count"})
        for k in keys:
            vals = [by[c][k]["value"] for c in cases if k in by[c]]
            if vals:
                unit = by[cases[0]].get(k, {}).get("unit", "")
                out.append(
                    {"bench": BENCH, "case": g, "metric": k, "value": round(float(np.mean(vals)), 4), "unit": unit}
                )
    return out


def table(records) -> str:
    by: dict[str, dict] = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r
    head = [
        "case",
        "type (true→decided)",
        "posed mean",
        "posed p99",
        "lost/made p99",
        "T mean",
        "T p99",
        "T exact",
        "un-pose p99",
        "cover",
        "invent",
        "filled",
        "holes (cm²)",
        "closed (cm²)",
        "T inside",
    ]
    rows = []

    def v(m, k, d=1):
        return _fmt(m[k]["value"], d) if k in m else ""

    def gaps(m, k, d=0):
        return f"{v(m, k, d)} ({v(m, f'{k}_area', 0)})" if k in m else ""

    def errors(m, split_p99=True):
        """The columns from posed mean to invented, shared by garment, /all and mean rows."""
        lost_made = f"{v(m, 'posed_truth_to_rec_p99', 0)}/{v(m, 'posed_rec_to_truth_p99', 0)}" if split_p99 else ""
        return [
            v(m, "chamfer_posed_mean"),
            v(m, "chamfer_posed_p99"),
            lost_made,
            v(m, "chamfer_tpose_mean"),
            v(m, "chamfer_tpose_p99"),
            v(m, "chamfer_tpose_exact_mean"),
            v(m, "truth_unpose_p99"),
            v(m, "coverage", 3),
            v(m, "invented", 3),
        ]

    for case, m in by.items():
        if "failed" in m:
            rows.append([case, "failed (see diagnostics)", *[""] * 13])
        elif "missing" in m:
            rows.append([case, f"{m['true_type']['unit']}→(none)", *[""] * 13])
        elif "spurious" in m:
            rows.append([case, f"(none)→? {m['spurious_area']['value']:.3f} m²", *[""] * 13])
        elif "true_type" in m:
            t = m["true_type"]["unit"]
            d = m["decided_type"]["unit"]
            rows.append(
                [
                    case,
                    f"{t}→{d}" + ("" if t == d else " ✗"),
                    *errors(m),
                    v(m, "filled_share", 3),
                    gaps(m, "holes"),
                    gaps(m, "closed"),
                    v(m, "tpose_inside", 3),
                ]
            )
        elif case.endswith("/all") and "coverage" in m:
            rows.append(
                [
                    case,
                    "(every garment)",
                    *errors(m),
                    *[""] * 4,
                ]
            )
        elif case.startswith(("type/", "split/", "all/")):
            rows.append(
                [
                    f"mean {case} ({int(m['garments']['value'])})",
                    f"accuracy {m['type_correct']['value']:.2f}" if "type_correct" in m else "",
                    *errors(m, split_p99=False),
                    v(m, "filled_share", 3),
                    gaps(m, "holes", 2),
                    gaps(m, "closed", 2),
                    v(m, "tpose_inside", 3),
                ]
            )
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    lines = ["| " + " | ".join(str(x).ljust(w) for x, w in zip(head, widths)) + " |"]
    lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    lines += ["| " + " | ".join(str(x).ljust(w) for x, w in zip(r, widths)) + " |" for r in rows]
    return "\n".join(lines)


def timing_table(records) -> str:
    by: dict[str, dict] = {}
    for r in records:
        if r["metric"].endswith("_time") or r["metric"] == "truth_skinning_check":
            by.setdefault(r["case"], {})[r["metric"]] = r["value"]
    lines = ["| scan | cleanup s | align s | segment s | encode s | truth check mm |", "|---|---|---|---|---|---|"]
    for case, m in by.items():
        lines.append(
            f"| {case} | {_fmt(m.get('cleanup_time'))} | {_fmt(m.get('align_time'))} | "
            f"{_fmt(m.get('segment_time'))} | {_fmt(m.get('encode_time'))} | {_fmt(m.get('truth_skinning_check'), 2)} |"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help=f"tuning scans of {', '.join(QUICK)} only (about a minute)")
    ap.add_argument("--splits", default="tune,heldout,composite", help="comma-separated: tune, heldout, composite")
    ap.add_argument("--outfits", default="", help="comma-separated outfits (default: all ten)")
    ap.add_argument("--samples", type=int, default=20_000, help="surface samples per mesh and direction")
    ap.add_argument("--fresh", action="store_true", help="recompute every stage instead of reusing the cached runs")
    ap.add_argument("--json", type=Path, help="write the records here")
    ap.add_argument("--sheet", type=Path, help="write a contact sheet of truth / recovered T-pose garments here (PNG)")
    args = ap.parse_args(argv)
    from deepcloth.body import BodyConfig, load_body
    from deepcloth.errors import DeepclothError
    from deepcloth.scan.frame import Frame

    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    unknown = set(splits) - {*SPLIT_SEEDS, "composite"}
    if unknown:
        ap.error(f"unknown split(s) {sorted(unknown)}")
    outfits = [o.strip() for o in args.outfits.split(",") if o.strip()] or list(PROCEDURAL + MAKEHUMAN)
    if set(outfits) - set(PROCEDURAL + MAKEHUMAN):
        ap.error(f"unknown outfit(s) {sorted(set(outfits) - set(PROCEDURAL + MAKEHUMAN))}")
    if args.quick:
        splits, outfits = ["tune"], list(QUICK)
    body = load_body(BodyConfig())
    jobs = []  # (case prefix, scan path, run dir, truth maker)
    for split in splits:
        if split == "composite":
            for name in COMPOSITES:
                obj = SHARED / "composites" / f"{name}.obj"
                if not obj.is_file() or not (SHARED / "makehuman" / "base_hm08.obj").is_file():
                    print(f"skipping composite/{name}: {obj} or the hm08 base mesh is absent", file=sys.stderr)
                    continue
                jobs.append((f"composite/{name}/", obj, WORK / "runs" / "composite" / name, ("composite", name)))
            continue
        for outfit in outfits:
            prefix = f"{outfit}/" if split == "tune" else f"{split}/{outfit}/"
            jobs.append((prefix, (split, outfit), WORK / "runs" / split / outfit, ("virtual", None)))
    records: list[dict] = []
    notes: list[str] = []
    sheet: list | None = [] if args.sheet else None
    t0 = time.perf_counter()
    for prefix, scan, run_dir, (kind, name) in jobs:
        scan_case = prefix.rstrip("/")
        try:
            if kind == "virtual":
                folder, scene_seed = virtual_scan_folder(body, *scan)
                scan = folder / "scan.ply"
            times = run_pipeline(scan, run_dir, args.fresh)
            for stage, wall in times.items():
                records.append(
                    {"bench": BENCH, "case": scan_case, "metric": f"{stage}_time", "value": round(wall, 2), "unit": "s"}
                )
            frame = Frame.load(run_dir / "cleanup" / "frame.json")
            truth = (
                virtual_truth(body, folder, frame, scene_seed)
                if kind == "virtual"
                else composite_truth(body, name, frame)
            )
            recs, lines = evaluate_run(body, run_dir, truth, args.samples, sheet, prefix)
            records += recs
            notes += lines
        except DeepclothError as err:  # a refused scan is a result too
            records.append({"bench": BENCH, "case": scan_case, "metric": "failed", "value": 1.0, "unit": str(err)})
            notes.append(f"{scan_case}: failed: {err}")
        print(f"done {scan_case} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    records += summary_records(records)
    print(
        f"deepcloth bench {BENCH} on {platform.node()} ({platform.machine()}, {os.cpu_count()} cores), "
        f"{len(jobs)} scans, {time.perf_counter() - t0:.0f} s; mm unless noted"
    )
    print(table(records))
    print()
    print(timing_table(records))
    if notes:
        print()
        print("diagnostics:")
        for line in notes:
            print(f"  {line}")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    if sheet:
        from deepcloth.render.sheets import contact_sheet

        contact_sheet(sheet, args.sheet, cols=6)
    return 0


if __name__ == "__main__":
    sys.exit(main())
