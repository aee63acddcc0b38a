"""Benchmark of the whole chain: encode's methods on full and partial scans, the end-to-end time of a
100k-vertex scan with a 120-frame motion, a Snakemake batch against the same scans one after
another, and retargeting onto other bodies.

Parts (``--parts``, all by default):

- ``accuracy``: the virtual scans of ``bench/encode.py`` (held-out split: shapes, poses and facings
  never tuned on; procedural and bundled MakeHuman outfits) and, when ``../shared/data`` has them, the
  shared MakeHuman composites, through the pipeline until ``segment`` (cached in
  ``runs/bench_pipeline``). Each segmented garment is encoded with ``direct``, ``infernet`` and
  ``auto`` (``deepcloth.garment.encode``; the same fitted body), once from the whole piece
  (``full``) and once with a sector of it cut away (``partial``: the faces nearest one horizontal
  direction around the body's axis, until 30 % of the piece's area is gone — a back against a wall;
  the direction is drawn per garment from a fixed seed). The error is the both-way surface distance
  (area-uniform samples, ``garment.metrics.surface_error``) between the recovered T-pose garment and
  the truth's T-pose garment (the exact T-pose garment where the scene has one, else the truth
  un-posed with the true pose and shape, as ``bench/encode.py``). Records per garment
  ``<scan>/<label>/<full|partial>/<method>`` and pooled ``<full|partial>/<method>``:
  ``surface_error_mean``, ``surface_error_p99`` (mm), and for ``auto`` the share of garments
  completed by InferNet (``infernet_share``).
- ``scans``: only make the scans of ``accuracy`` and run them until ``segment`` (no weights needed).
- ``speed``: the bundled example subdivided and decimated to 100k vertices (open3d), ``deepcloth run``
  with ``animate.frames=120`` in a fresh process: stage by stage (s), ``end_to_end_s`` (the process),
  ``peak_memory_mb`` (its max RSS), then the same command again: ``cached_rerun_s``.
- ``batch``: four of the virtual scans through the whole chain (``animate.frames=60``), one
  ``deepcloth run`` after another, then ``snakemake -j 2`` over the same scans in new folders, with
  the stage worker (default) and without (``--config worker=0``): ``sequential_s``,
  ``snakemake_j2_s`` and ``ratio``, ``snakemake_j2_no_worker_s`` and ``ratio_no_worker``.
- ``retarget``: the example's garments on three other Anny bodies (``deepcloth retarget``, 30 frames):
  stretch (edge length over the same edge on the source body: median, p99), the share of garment
  vertices inside the new body before and after the push, and frames still penetrating after resolving.

    python bench/pipeline.py [--quick] [--parts accuracy,speed,batch,retarget] [--json FILE] [--fresh]

``--quick``: accuracy on two held-out scans only, no speed/batch parts (a few minutes). Timings are
only honest when nothing else runs on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import encode as bench_encode  # noqa: E402  (bench/encode.py: the virtual scans and their truth)

WORK = ROOT / "runs" / "bench_pipeline"
BENCH = "pipeline"
METHODS = ("direct", "infernet", "auto")
CUT = 0.30
"""Share of a garment's area cut away for the partial case."""
QUICK = ("tshirt_pants", "dress")
BATCH = ("tshirt_pants", "dress", "mh_male_casualsuit01", "longsleeve_shorts")
SHAPES = {
    "large": "weight=1,muscle=1,height=0.9",
    "slim": "weight=0,muscle=0.2,height=0.3",
    "tall": "height=1,proportions=0.8",
}


def rec(records, case, metric, value, unit):
    records.append({"bench": BENCH, "case": case, "metric": metric, "value": round(float(value), 4), "unit": unit})


def cut_sector(vertices: np.ndarray, faces: np.ndarray, axis_xy: np.ndarray, share: float, seed: int):
    """The piece without the faces nearest one horizontal direction around ``axis_xy`` (by the
    azimuth of their centroids), removed until ``share`` of the area is gone."""
    from deepcloth.geometry import face_areas, remove_unused

    c = vertices[faces].mean(axis=1)
    az = np.arctan2(c[:, 1] - axis_xy[1], c[:, 0] - axis_xy[0])
    mid = np.random.default_rng(seed).uniform(-np.pi, np.pi)
    order = np.argsort(np.abs(np.angle(np.exp(1j * (az - mid)))))
    area = face_areas(vertices, faces)
    gone = order[: int(np.searchsorted(np.cumsum(area[order]), share * area.sum()))]
    keep = np.ones(len(faces), dtype=bool)
    keep[gone] = False
    return remove_unused(vertices, faces[keep])


# ------------------------------------------------------------------------------------------------
# accuracy


def run_until_segment(scan: Path, run_dir: Path, fresh: bool) -> None:
    from deepcloth.pipeline import runner

    resolved = runner.resolve_config(None, None, [], reuse_saved=False)
    with runner.open_run(run_dir, scan):
        runner.run_stages(run_dir, runner.select(None, "segment"), resolved, force=fresh)


def truth_tpose(body, truth: dict, label: str):
    """The truth garment of ``label`` in the T-pose: exact where the scene has it, else un-posed
    with the true pose and shape (bench/encode.py's reference)."""
    from deepcloth.garment.encode import EncodeConfig
    from deepcloth.garment.skinning import garment_weights, unpose

    g = truth["garments"][label]
    if "tpose_exact" in g:
        return g["tpose_exact"], g["faces"], "exact"
    w = garment_weights(
        g["vertices"], g["faces"], truth["posed_body"], body.faces, body.skin_weights, EncodeConfig().unpose_smoothing
    )
    return unpose(g["vertices"], w, truth["skinning"]), g["faces"], "unposed"


def encode_all(piece, label, dress, body, fit, models, rep, cover: float, not_cloth):
    """{method: (T-pose vertices, faces, extra)} of one piece by direct, infernet and auto (the
    encode stage's rule: below ``cover`` the direct map completed by InferNet where the scan saw
    no cloth, else direct)."""
    from deepcloth.garment.encode import (
        complete_maps,
        encode_direct,
        encode_infernet,
        garment_from_maps,
        scan_coverage,
        seen_not_cloth,
    )

    v, f = piece
    d = encode_direct(v, f, label, body, fit, dress=dress, representation=rep)
    net, space = models[d.maps.layout]
    i, _ = encode_infernet(v, f, label, d.garment_type, body, fit, net, space, representation=rep)
    c = scan_coverage(d.maps.mask, i.maps.mask)
    a = d
    if c < cover:
        maps, _ = complete_maps(d.maps, i.maps, seen_not_cloth(i.maps, body, fit, not_cloth))
        a = garment_from_maps(maps, label, body, fit, v, f)
    return {
        "direct": (d.vertices, d.faces, {}),
        "infernet": (i.vertices, i.faces, {}),
        "auto": (a.vertices, a.faces, {"coverage": c, "infernet": float(a is not d)}),
    }


def accuracy(
    body, splits, outfits, fresh: bool, samples: int, scans_only: bool = False, sheet: list | None = None
) -> tuple[list, list]:
    from deepcloth.body.fit import FitResult
    from deepcloth.errors import DeepclothError
    from deepcloth.garment.config import DEFAULT_REPRESENTATION
    from deepcloth.garment.metrics import surface_error
    from deepcloth.garment.types import HAIR, SHOES, SKIN
    from deepcloth.nets import infernet
    from deepcloth.nets.space import GarmentSpace
    from deepcloth.scan import io
    from deepcloth.scan.frame import Frame
    from deepcloth.stages.encode import Config as EncodeStage
    from deepcloth.stages.encode import read_segment

    models = (
        {}
        if scans_only
        else {
            lay: (infernet.load(infernet.default_weights(lay)), GarmentSpace.load(layout=lay))
            for lay in ("body_atlas", "cylinder")
        }
    )
    cover = EncodeStage().auto_coverage
    jobs = []
    for split in splits:
        if split == "composite":
            for name in bench_encode.COMPOSITES:
                obj = bench_encode.SHARED / "composites" / f"{name}.obj"
                if obj.is_file() and (bench_encode.SHARED / "makehuman" / "base_hm08.obj").is_file():
                    jobs.append((f"composite/{name}", obj, WORK / "runs" / "composite" / name, ("composite", name)))
                else:
                    print(f"skipping composite/{name}: {obj} or the hm08 base mesh is absent", file=sys.stderr)
            continue
        for outfit in outfits:
            jobs.append((f"{split}/{outfit}", (split, outfit), WORK / "runs" / split / outfit, ("virtual", None)))
    records, per = [], []
    t0 = time.perf_counter()
    for case, scan, run_dir, (kind, name) in jobs:
        try:
            if kind == "virtual":
                folder, scene_seed = bench_encode.virtual_scan_folder(body, *scan)
                scan = folder / "scan.ply"
            run_until_segment(scan, run_dir, fresh)
            if scans_only:
                print(f"scanned and segmented {case}", file=sys.stderr, flush=True)
                continue
            frame = Frame.load(run_dir / "cleanup" / "frame.json")
            truth = (
                bench_encode.virtual_truth(body, folder, frame, scene_seed)
                if kind == "virtual"
                else bench_encode.composite_truth(body, name, frame)
            )
            seg, pieces = read_segment(run_dir / "segment" / "garments.json", run_dir / "segment" / "garments.npz")
            fit = FitResult.from_json(run_dir / "align" / "fit.json", body)
            scan_mesh = io.read_scan(run_dir / "cleanup" / "mesh.ply")
            labels = np.load(run_dir / "segment" / "labels.npy")
            not_cloth = scan_mesh.vertices[np.isin(labels, (SKIN, SHOES, HAIR))]
        except DeepclothError as err:
            rec(records, case, "failed", 1, str(err))
            continue
        axis = np.asarray(fit.vertices)[:, :2].mean(0)
        for k, label in enumerate(sorted(set(pieces) & set(truth["garments"]))):
            tv, tf, ref = truth_tpose(body, truth, label)
            v, f = pieces[label]
            cut = cut_sector(np.asarray(v), np.asarray(f), axis, CUT, seed=1000 + k + 17 * len(per))
            for tag, piece in (("full", (v, f)), ("partial", cut)):
                try:
                    got = encode_all(
                        piece,
                        label,
                        bool(seg.get("dress")),
                        body,
                        fit,
                        models,
                        DEFAULT_REPRESENTATION,
                        cover,
                        not_cloth,
                    )
                except DeepclothError as err:
                    rec(records, f"{case}/{label}/{tag}", "failed", 1, str(err))
                    continue
                if sheet is not None and tag == "partial":
                    grey = (0.6, 0.6, 0.6)
                    sheet.append((f"{case.split('/')[-1]} {label} truth", [(tv, tf, grey)]))
                    sheet.append((f"scan piece, {int(100 * CUT)} % cut", [(cut[0], cut[1], (0.35, 0.55, 0.8))]))
                    for method, (rv, rf, _) in got.items():
                        sheet.append((method, [(rv, rf, (0.8, 0.5, 0.3))]))
                for method, (rv, rf, extra) in got.items():
                    e = surface_error(tv, tf, rv, rf, n=samples)
                    c = f"{case}/{label}/{tag}/{method}"
                    rec(records, c, "surface_error_mean", e["surface_mean"], "mm")
                    rec(records, c, "surface_error_p99", e["surface_p99"], "mm")
                    rec(records, c, "lost_mean", e["to_rec_mean"], "mm")
                    rec(records, c, "invented_mean", e["to_orig_mean"], "mm")
                    for k2, val in extra.items():
                        rec(records, c, k2, val, "fraction" if k2 == "coverage" else "bool")
                    per.append((tag, method, e["surface_mean"], e["surface_p99"], extra.get("infernet")))
            print(f"  {case}/{label} ({ref} truth) done", file=sys.stderr, flush=True)
        print(f"done {case} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    for tag in ("full", "partial"):
        for method in METHODS:
            rows = [(m, p) for t, me, m, p, _ in per if t == tag and me == method]
            if rows:
                rec(records, f"{tag}/{method}", "surface_error_mean", np.mean([m for m, _ in rows]), "mm")
                rec(records, f"{tag}/{method}", "surface_error_p99", np.mean([p for _, p in rows]), "mm")
                rec(records, f"{tag}/{method}", "garments", len(rows), "count")
        shares = [x for t, me, _, _, x in per if t == tag and me == "auto" and x is not None]
        if shares:
            rec(records, f"{tag}/auto", "infernet_share", np.mean(shares), "fraction")
    return records, per


# ------------------------------------------------------------------------------------------------
# speed, batch, retarget


def dc(*args, timeout=1800) -> tuple[float, int, subprocess.CompletedProcess]:
    """``deepcloth ARGS`` in a fresh process: (wall s, its peak RSS in MB, the process)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "deepcloth.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "WARP_QUIET": "1"},
        timeout=timeout,
    )
    wall = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if r.returncode != 0:
        raise RuntimeError(f"deepcloth {' '.join(map(str, args))} failed ({r.returncode}): {r.stderr.strip()[-400:]}")
    return wall, max(peak, before) / 1024.0, r


def scan_100k(path: Path) -> int:
    """The bundled example (read as deepcloth reads it), subdivided twice and decimated back to
    100k vertices (open3d), written as PLY."""
    import open3d as o3d

    from deepcloth.scan import io

    if not path.is_file():
        src = io.read_scan(ROOT / "examples" / "scan_casualsuit.obj")
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(src.vertices), o3d.utility.Vector3iVector(np.asarray(src.faces, np.int32))
        )
        m = m.subdivide_midpoint(2).simplify_quadric_decimation(200_000)
        m.remove_unreferenced_vertices()
        path.parent.mkdir(parents=True, exist_ok=True)
        io.write_mesh(path, np.asarray(m.vertices), np.asarray(m.triangles))
    return io.read_scan(path).n_vertices


def stage_times(run_dir: Path) -> dict[str, float]:
    from deepcloth.pipeline import registry

    out = {}
    for name in registry.stages():
        m = run_dir / name / "manifest.json"
        if m.is_file():
            out[name] = float(json.loads(m.read_text()).get("timings", {}).get("wall_s", float("nan")))
    return out


def speed(records: list) -> None:
    scan = WORK / "scan_100k.ply"
    n = scan_100k(scan)
    rec(records, "speed", "scan_vertices", n, "count")
    run_dir = WORK / "speed_run"
    shutil.rmtree(run_dir, ignore_errors=True)
    wall, peak, _ = dc("-q", "run", scan, "--out", run_dir, "--frames", "120", "--set", "animate.seconds=4")
    rec(records, "speed", "end_to_end_s", wall, "s")
    rec(records, "speed", "peak_memory_mb", peak, "MB")
    for stage, s in stage_times(run_dir).items():
        rec(records, "speed", f"{stage}_s", s, "s")
    frames = json.loads((run_dir / "animate" / "metrics.json").read_text())["frames"]
    rec(records, "speed", "frames", frames, "count")
    wall, _, _ = dc("-q", "run", scan, "--out", run_dir, "--frames", "120", "--set", "animate.seconds=4")
    rec(records, "speed", "cached_rerun_s", wall, "s")


def batch(body, records: list) -> None:
    folder = WORK / "batch" / "scans"
    shutil.rmtree(WORK / "batch", ignore_errors=True)
    folder.mkdir(parents=True)
    for outfit in BATCH:
        src, _ = bench_encode.virtual_scan_folder(body, "heldout", outfit)
        shutil.copy(src / "scan.ply", folder / f"{outfit}.ply")
    cfg = WORK / "batch" / "config.yaml"
    cfg.write_text("animate:\n  frames: 60\n")
    t = time.perf_counter()
    for outfit in BATCH:
        dc("-q", "run", folder / f"{outfit}.ply", "--out", WORK / "batch" / "seq" / outfit, "--config", cfg)
    seq = time.perf_counter() - t
    rec(records, "batch", "scans", len(BATCH), "count")
    rec(records, "batch", "sequential_s", seq, "s")
    for worker, name in ((1, "snakemake_j2_s"), (0, "snakemake_j2_no_worker_s")):
        t = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile"), "-d", str(WORK / "batch"), "-j", "2",
             "--config", f"scans={folder}", f"results={WORK / 'batch' / f'snake{worker}'}", f"deepcloth_config={cfg}",
             f"worker={worker}"],
            capture_output=True, text=True, cwd=ROOT, env={**os.environ, "WARP_QUIET": "1"}, timeout=3600,
        )  # fmt: skip
        par = time.perf_counter() - t
        if r.returncode != 0:
            raise RuntimeError(f"snakemake failed: {(r.stdout + r.stderr)[-600:]}")
        rec(records, "batch", name, par, "s")
        rec(records, "batch", "ratio" if worker else "ratio_no_worker", par / seq, "x")


def retarget(records: list) -> None:
    run_dir = WORK / "example_run"
    dc("-q", "run", ROOT / "examples" / "scan_casualsuit.obj", "--out", run_dir, "--until", "encode")
    for name, spec in SHAPES.items():
        out = WORK / "retarget" / name
        wall, _, _ = dc("-q", "retarget", run_dir, "--shape", spec, "--out", out, "--frames", "30",
                        "--set", "animate.video_size=0")  # fmt: skip
        doc = json.loads((out / "retarget.json").read_text())
        rec(records, f"retarget/{name}", "seconds", wall, "s")
        for g, st in doc["garments"].items():
            for k in ("stretch_median", "stretch_p99", "area_ratio"):
                if k in st:
                    rec(records, f"retarget/{name}/{g}", k, st[k], "x")
            rec(records, f"retarget/{name}/{g}", "inside_before", st["inside_before"], "fraction")
            rec(records, f"retarget/{name}/{g}", "inside_after", st["inside_after"], "fraction")
        a = doc["animation"]
        rec(records, f"retarget/{name}", "penetrating_frames_after", a["penetrating_frames_after"], "count")
        rec(records, f"retarget/{name}", "frames", a["frames"], "count")


# ------------------------------------------------------------------------------------------------


def table(records: list) -> str:
    by = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r["value"]
    lines = ["encode on full and partial scans (T-pose surface error to the truth, both ways, mm):"]
    lines.append(f"{'case':<12}" + "".join(f"{m:>22}" for m in METHODS))
    for tag in ("full", "partial"):
        cells = []
        for m in METHODS:
            d = by.get(f"{tag}/{m}", {})
            cells.append(
                f"{d.get('surface_error_mean', float('nan')):>8.1f} (p99 {d.get('surface_error_p99', float('nan')):>5.1f})"
            )
        n = by.get(f"{tag}/direct", {}).get("garments", 0)
        lines.append(f"{tag:<12}" + "".join(f"{c:>22}" for c in cells) + f"   {int(n)} garments")
        if "infernet_share" in by.get(f"{tag}/auto", {}):
            lines.append(
                f"{'':<12}auto completed {100 * by[f'{tag}/auto']['infernet_share']:.0f} % of them with InferNet"
            )
    for case in sorted(c for c in by if c in ("speed", "batch") or c.startswith("retarget/")):
        lines.append(f"{case}: " + ", ".join(f"{k} {v:g}" for k, v in by[case].items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help=f"accuracy on {', '.join(QUICK)} (held out) only")
    ap.add_argument("--parts", default="accuracy,speed,batch,retarget")
    ap.add_argument("--splits", default="heldout,composite")
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--fresh", action="store_true", help="recompute the scans' stages")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--sheet", type=Path, help="PNG: per partial garment the truth, the cut piece and each method")
    args = ap.parse_args(argv)
    from deepcloth.body import BodyConfig, load_body

    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    outfits = list(bench_encode.PROCEDURAL + bench_encode.MAKEHUMAN)
    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    if args.quick:
        parts, outfits, splits = ["accuracy"], list(QUICK), ["heldout"]
    body = load_body(BodyConfig())
    records: list = []
    t0 = time.perf_counter()
    if "scans" in parts:  # only the scans and their pipeline runs (no weights needed)
        accuracy(body, splits, outfits, args.fresh, args.samples, scans_only=True)
    if "accuracy" in parts:
        sheet: list | None = [] if args.sheet else None
        records += accuracy(body, splits, outfits, args.fresh, args.samples, sheet=sheet)[0]
        if sheet:
            from deepcloth.render.sheets import contact_sheet

            contact_sheet(sheet, args.sheet, cols=5, cell=220)
    if "speed" in parts:
        speed(records)
    if "batch" in parts:
        batch(body, records)
    if "retarget" in parts:
        retarget(records)
    print(
        f"deepcloth bench {BENCH} on {platform.node()} ({platform.machine()}, {os.cpu_count()} cores), "
        f"{time.perf_counter() - t0:.0f} s"
    )
    print(table(records))
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
