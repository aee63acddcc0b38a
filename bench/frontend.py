"""Benchmark of the scan front end: body alignment (align) and garment segmentation (segment).

Cases: virtual scans with ground truth (random Anny shapes and poses, the procedural outfits; made by
``deepcloth.synth.virtual_scan`` into runs/frontend/virtual), virtual scans of Anny bodies in the bundled
MakeHuman outfits (``mh_*``, artist garments segment was never tuned on; runs/frontend/virtual_mh),
the two shared MakeHuman composites (outfits this code was never tuned on), the unclothed
GarmentCode bodies (another body model and topology) and A-pose virtual scans (``apose``: arms 29-46
degrees below horizontal, every procedural and MakeHuman outfit; runs/frontend/virtual_apose),
one A-pose on which align used to lose an arm inside the trunk, in five outfits (``lostarm``), and
coloured virtual scans (``colour``: seed 5, one per procedural and MakeHuman outfit, painted by
``virtual_scan.paint_parts``; runs/frontend/virtual_colour), segmented with and without the colour
cue on the same fit (``segment_accuracy`` / ``segment_accuracy_without_colour``), and coloured scans in
tops that fit like a second skin (``tight``: ``virtual_scan.HARD_OUTFITS``, seed 6;
runs/frontend/virtual_tight), the same; the colour cue was tuned on those two, so ``heldout_colour``
holds both again on new seeds (8 and 9; runs/frontend/heldout_colour, heldout_tight), never tuned on.
Layered and one-piece outfits (``layered``: ``virtual_scan.LAYERED_OUTFITS`` — bib overalls over a
T-shirt, an open jacket over a shirt and over a tucked-in top with a skirt, knee socks — coloured,
seed 10; runs/frontend/virtual_layered), and the same on seed 11 (``heldout_layered``;
runs/frontend/heldout_layered), never tuned on; ``heldout2`` holds one coloured scan per outfit and the
tight tops again on new seeds (12 and 13), because ``heldout_colour`` was looked at while the layered work
was tuned (2026-12-25); ``heldout3`` the layered outfits and every outfit again on seeds 15 and 16, made
after the scanner's elbows were fixed (they had bent backwards), whose first run was looked at (a head
fitted backwards); ``heldout4`` the same on seeds 17 and 18, made after that and run once; ``poses``: arms hanging close or folded across the chest, a step, sitting on
nothing (``virtual_scan.SPECIAL_POSES``, seed 14; runs/frontend/virtual_poses), never tuned on.
Refused scans are listed with align's sentence. Every scan goes through cleanup's library
(``deepcloth.scan.repair.clean``) first, as in the pipeline.

    python bench/frontend.py [--quick] [--json FILE] [--count N] [--mh-count N] [--apose-count N]
                             [--colour-count N] [--tight-count N] [--layered-count N] [--groups G,...]
                             [--max-unexplained X]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
BENCH = "frontend"


def _clean(v, f, name, colours=None):
    from deepcloth.scan import io, repair

    scan = io.Scan(
        vertices=np.asarray(v, np.float64),
        faces=np.asarray(f, np.int64),
        kind="mesh",
        source=Path(name),
        format="obj",
        colors=None if colours is None else np.asarray(colours, np.float64),
    )
    c = repair.clean(scan)
    return c


def _transfer(src_points, src_labels, dst_points):
    _, i = cKDTree(src_points).query(dst_points)
    return src_labels[i]


def virtual_cases(
    body,
    count: int,
    out: Path,
    outfits=None,
    group: str = "virtual",
    seed=0,
    arms=None,
    colour: bool = False,
    poses=None,
):
    from deepcloth.synth.virtual_scan import ScanConfig, make_scan_set, read_scan_colours, read_virtual_scan

    cases = []
    cfg = ScanConfig(colour=colour)
    for folder in make_scan_set(body, out, count, seed=seed, outfits=outfits, arms=arms, cfg=cfg, poses=poses):
        v, f, lab, truth = read_virtual_scan(folder)
        c = _clean(v, f, folder.name, read_scan_colours(folder) if colour else None)
        # the virtual scans are already in the pipeline frame; cleanup re-anchors them
        moved = c.frame.apply(v)
        shift = c.frame.apply(np.zeros((1, 3)))[0] - np.zeros(3)
        cases.append(
            dict(
                case=f"{group}/{folder.name}/{truth['outfit']}",
                kind=group,
                v=c.vertices,
                f=c.faces,
                colours=c.colors,
                labels=_transfer(moved, lab, c.vertices),
                body_vertices=c.frame.apply(truth["body_vertices"]),
                joints=c.frame.apply(truth["joints"]),
                merge=None,
                shift=shift,
            )
        )
    return cases


LOST_ARM = ("mh_male_casualsuit02", "mh_male_casualsuit03", "mh_female_casualsuit01", "dress", "tank_skirt")
"""Outfits of the ``lostarm`` group: one A-pose (38 degrees) on which align used to leave an arm inside the
trunk, in five outfits."""


def lost_arm_cases(body, outfits=LOST_ARM):
    """``virtual_scan.apose_scan(seed=3)`` in each outfit (not cached: a few seconds each)."""
    from deepcloth.synth import virtual_scan as vs

    cases = []
    for name in outfits:
        scan = vs.apose_scan(body, name, seed=3)
        truth = scan.truth
        c = _clean(scan.vertices, scan.faces, name)
        cases.append(
            dict(
                case=f"lostarm/{name}",
                kind="lostarm",
                v=c.vertices,
                f=c.faces,
                colours=c.colors,
                labels=_transfer(c.frame.apply(scan.vertices), scan.labels, c.vertices),
                body_vertices=c.frame.apply(truth["body_vertices"]),
                joints=c.frame.apply(truth["joints"]),
                merge=None,
            )
        )
    return cases


def composite_cases(body):
    from deepcloth.body.fit import fit_to_vertices
    from deepcloth.synth.virtual_scan import load_obj_labelled

    base = SHARED / "makehuman" / "base_hm08.obj"
    cases = []
    if not base.is_file():
        return cases
    bv, _, _ = load_obj_labelled(base)
    truth_body = 0.1 * bv[np.asarray(body.base_mesh_vertex_indices)]  # decimetres -> metres, Y up
    for name in ("mh_male_casualsuit01", "mh_female_sportsuit01"):
        obj = SHARED / "composites" / f"{name}.obj"
        if not obj.is_file():
            continue
        v, f, lab = load_obj_labelled(obj, obj.with_name(f"{name}_labels.txt"))
        c = _clean(v, f, obj.name)
        tb = c.frame.apply(truth_body)
        ref = fit_to_vertices(body, tb)
        cases.append(
            dict(
                case=f"composite/{name}",
                kind="composite",
                v=c.vertices,
                f=c.faces,
                colours=c.colors,
                labels=_transfer(c.frame.apply(v), lab, c.vertices),
                body_vertices=tb,
                joints=ref.joints,
                merge="composite",
                joint_truth_fit_mm=ref.metrics["vertex_error_mm"],
            )
        )
    return cases


def body_cases():
    from deepcloth.synth.virtual_scan import load_obj_labelled

    cases = []
    for name in ("mean_all", "mean_all_tpose", "mean_female"):
        obj = SHARED / "bodies" / "garmentcode" / f"{name}.obj"
        if obj.is_file():
            v, f, _ = load_obj_labelled(obj)
            c = _clean(v, f, obj.name)
            cases.append(
                dict(
                    case=f"garmentcode/{name}",
                    kind="unclothed",
                    v=c.vertices,
                    f=c.faces,
                    colours=c.colors,
                    labels=np.zeros(len(c.vertices), np.int64),
                    body_vertices=None,
                    joints=None,
                    merge=None,
                )
            )
    return cases


def _merge_composite(labels):
    """Our classes -> the composites' (0 body, 1 outfit, 2 shoes)."""
    from deepcloth.garment.types import SCAN_LABELS

    m = np.zeros(len(SCAN_LABELS), np.int64)
    for k, name in enumerate(SCAN_LABELS):
        m[k] = {"skin": 0, "hair": 0, "upper": 1, "lower": 1, "skirt": 1, "shoes": 2}[name]
    return m[labels]


def run_case(body, case, records, fit_overrides=None):
    from deepcloth.body.fit import FitConfig, chamfer_mm, fit_body, vertex_error_mm
    from deepcloth.garment.types import SCAN_LABELS
    from deepcloth.segment.labels import SegmentConfig, accuracy, iou, segment_scan

    name = case["case"]
    fit_overrides = fit_overrides or {}

    def rec(metric, value, unit):
        if value is not None:
            records.append({"bench": BENCH, "case": name, "metric": metric, "value": float(value), "unit": unit})

    t = time.perf_counter()
    fit = fit_body(body, case["v"], case["f"], FitConfig(**fit_overrides))
    rec("align_time", time.perf_counter() - t, "s")
    rec("align_residual", fit.metrics["residual_mean_mm"], "mm")
    rec("align_unexplained", 100 * fit.metrics["unexplained_share"], "%")
    rec("align_restarted", fit.metrics["restarted"], "count")
    if case["body_vertices"] is not None:
        rec("align_vertex_error", vertex_error_mm(fit.vertices, case["body_vertices"]), "mm")
        sj = body.semantic_joints()
        idx = np.array(list(sj.values()))
        rec("align_joint_error", np.linalg.norm(fit.joints[idx] - case["joints"][idx], axis=1).mean() * 1000, "mm")
    else:
        rec("align_chamfer", chamfer_mm(fit.vertices, case["v"]), "mm")
    t = time.perf_counter()
    seg = segment_scan(case["v"], case["f"], fit.vertices, body, fit.shape, case["colours"], SegmentConfig())
    rec("segment_time", time.perf_counter() - t, "s")
    pred, truth = seg.labels, case["labels"]
    if case["merge"] == "composite":
        pred = _merge_composite(pred)
        classes = {"skin": 0, "outfit": 1, "shoes": 2}
    else:
        classes = {n: k for k, n in enumerate(SCAN_LABELS)}
    rec("segment_accuracy", accuracy(pred, truth), "fraction")
    for cname, k in classes.items():
        rec(f"segment_iou_{cname}", iou(pred, truth, k), "fraction")
    if case["colours"] is not None:  # the same fit, segmented without the colour cue
        cfg = SegmentConfig(use_colour=False)
        plain = segment_scan(case["v"], case["f"], fit.vertices, body, fit.shape, case["colours"], cfg).labels
        if case["merge"] == "composite":
            plain = _merge_composite(plain)
        rec("segment_accuracy_without_colour", accuracy(plain, truth), "fraction")
        for cname, k in classes.items():
            rec(f"segment_iou_without_colour_{cname}", iou(plain, truth, k), "fraction")


GROUPS = (
    "virtual",
    "makehuman",
    "composite",
    "garmentcode",
    "apose",
    "lostarm",
    "colour",
    "tight",
    "heldout_colour",
    "layered",
    "heldout_layered",
    "heldout2",
    "heldout3",
    "heldout4",
    "poses",
)
"""The case groups (``--groups``), in the order of the table's means."""


def table(records):
    metrics = [
        "align_vertex_error",
        "align_joint_error",
        "align_chamfer",
        "align_residual",
        "align_unexplained",
        "align_time",
        "segment_accuracy",
        "segment_accuracy_without_colour",
        "segment_time",
    ]
    cases = list(dict.fromkeys(r["case"] for r in records))
    by = {(r["case"], r["metric"]): r["value"] for r in records}
    head = ["case"] + [m.replace("align_", "a_").replace("segment_", "s_") for m in metrics] + ["IoU per class"]
    rows = []
    for c in cases:
        row = [c]
        for m in metrics:
            v = by.get((c, m))
            row.append("" if v is None else (f"{v:.3f}" if m.startswith("segment_accuracy") else f"{v:.1f}"))
        ious = [
            (r["metric"][12:], r["value"])
            for r in records
            if r["case"] == c and r["metric"].startswith("segment_iou_") and "without" not in r["metric"]
        ]
        row.append(" ".join(f"{k}={v:.2f}" for k, v in ious))
        rows.append(row)
    # means per kind
    for kind in GROUPS:
        sel = [c for c in cases if c.startswith(kind + "/")]
        if len(sel) > 1:
            row = [f"mean {kind} ({len(sel)})"]
            for m in metrics:
                vals = [by[(c, m)] for c in sel if (c, m) in by]
                row.append(
                    ""
                    if not vals
                    else (f"{np.mean(vals):.3f}" if m.startswith("segment_accuracy") else f"{np.mean(vals):.1f}")
                )
            row.append("")
            rows.append(row)
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    lines = [" | ".join(str(x).ljust(w) for x, w in zip(head, widths))]
    lines.append("-|-".join("-" * w for w in widths))
    lines += [" | ".join(str(x).ljust(w) for x, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="2 virtual scans, 1 in a MakeHuman outfit and one composite (about a minute)",
    )
    ap.add_argument("--count", type=int, default=8, help="virtual scans in the full run")
    ap.add_argument(
        "--mh-count",
        type=int,
        default=10,
        help="virtual scans in MakeHuman outfits in the full run (cycling the 5 outfits)",
    )
    ap.add_argument(
        "--groups",
        default="virtual,makehuman,composite,garmentcode,apose,lostarm",
        help="comma-separated case groups to run (apose: A-pose virtual scans, procedural and MakeHuman outfits; "
        "lostarm: the A-pose align used to lose an arm on, in five outfits; colour: the virtual and makehuman "
        "scans again, coloured, segmented with and without the colour cue; tight: coloured scans in tops that fit "
        "like a second skin, the same; heldout_colour: both again on new seeds, never tuned on; layered: coloured "
        "scans in layered and one-piece outfits (overalls, open jackets, knee socks); heldout_layered: the same on "
        "a new seed, never tuned on; heldout2: heldout_colour's outfits on new seeds; heldout3: the layered and every "
        "outfit on new seeds, made after the elbows' fix; heldout4: the same again, run once; poses: arms close or folded, "
        "a step, sitting on nothing)",
    )
    ap.add_argument("--colour-count", type=int, default=10, help="coloured virtual scans in the full run")
    ap.add_argument("--tight-count", type=int, default=6, help="coloured virtual scans in tight tops in the full run")
    ap.add_argument("--apose-count", type=int, default=10, help="A-pose virtual scans in the full run")
    ap.add_argument("--poses-count", type=int, default=8, help="virtual scans in the special poses in the full run")
    ap.add_argument(
        "--layered-count",
        type=int,
        default=8,
        help="coloured virtual scans in layered outfits per group in the full run",
    )
    ap.add_argument(
        "--max-unexplained",
        type=float,
        default=None,
        help="align.max_unexplained for the fits (1 switches the lost-limb restarts and refusal off)",
    )
    ap.add_argument("--json", type=Path, help="write the records here")
    ap.add_argument("--rig", default=None, help="Anny rig to fit (default: the one rig, deepcloth.body.RIG)")
    ap.add_argument(
        "--out",
        type=Path,
        default=ROOT / "runs" / "frontend" / "virtual",
        help="folder of the virtual scan set (made on first use)",
    )
    ap.add_argument(
        "--mh-out",
        type=Path,
        default=ROOT / "runs" / "frontend" / "virtual_mh",
        help="folder of the MakeHuman-outfit virtual scan set (made on first use)",
    )
    args = ap.parse_args(argv)
    groups = {g.strip() for g in args.groups.split(",") if g.strip()}
    known = set(GROUPS)
    if not groups <= known:
        ap.error(f"unknown group(s) {sorted(groups - known)}; known: {', '.join(sorted(known))}")
    from deepcloth.body import BodyConfig, load_body
    from deepcloth.synth.virtual_scan import MAKEHUMAN_OUTFITS

    body = load_body(BodyConfig(rig=args.rig) if args.rig else BodyConfig())
    cases = []
    if "virtual" in groups:
        cases += virtual_cases(body, 2 if args.quick else args.count, args.out)
    if "makehuman" in groups:
        cases += virtual_cases(
            body, 1 if args.quick else args.mh_count, args.mh_out, outfits=tuple(MAKEHUMAN_OUTFITS), group="makehuman"
        )
    if "composite" in groups:
        comp = composite_cases(body)
        cases += comp[:1] if args.quick else comp
    if "garmentcode" in groups and not args.quick:
        cases += body_cases()
    from deepcloth.synth.virtual_scan import HARD_OUTFITS, LAYERED_OUTFITS, OUTFITS

    every = (*OUTFITS, *MAKEHUMAN_OUTFITS)
    # group, folder under runs/frontend, outfits, seed, quick count, full count, arms, colour
    scan_groups = [
        ("apose", "virtual_apose", every, 3, 1, args.apose_count, "A", False),
        ("colour", "virtual_colour", every, 5, 2, args.colour_count, None, True),
        # never tuned on: one coloured scan per outfit and tight tops, on new seeds
        ("heldout_colour", "heldout_colour", every, 8, 2, args.colour_count, None, True),
        ("heldout_colour", "heldout_tight", tuple(HARD_OUTFITS), 9, 1, args.tight_count, None, True),
        ("tight", "virtual_tight", tuple(HARD_OUTFITS), 6, 2, args.tight_count, None, True),
        ("layered", "virtual_layered", tuple(LAYERED_OUTFITS), 10, 2, args.layered_count, None, True),
        # never tuned on: the same outfits on a new seed
        ("heldout_layered", "heldout_layered", tuple(LAYERED_OUTFITS), 11, 2, args.layered_count, None, True),
        # heldout_colour was looked at while the layered work of 2026-12-25 was tuned: these are new
        ("heldout2", "heldout2_colour", every, 12, 2, args.colour_count, None, True),
        ("heldout2", "heldout2_tight", tuple(HARD_OUTFITS), 13, 1, args.tight_count, None, True),
        # made with the elbows' fix (2026-12-25, second session): the layered outfits and every outfit
        # on new seeds; first run after that session's segment and restart changes, then looked at
        ("heldout3", "heldout3_layered", tuple(LAYERED_OUTFITS), 15, 2, args.layered_count, None, True),
        ("heldout3", "heldout3_colour", every, 16, 2, args.colour_count, None, True),
        # heldout3's first run showed a head fitted backwards (the head-turn limits came from it):
        # these were made after that, for one run of the final code
        ("heldout4", "heldout4_layered", tuple(LAYERED_OUTFITS), 17, 2, args.layered_count, None, True),
        ("heldout4", "heldout4_colour", every, 18, 2, args.colour_count, None, True),
    ]
    for group, folder, outfits, seed, quick, full, arms, colour in scan_groups:
        if group in groups:
            cases += virtual_cases(
                body,
                quick if args.quick else full,
                ROOT / "runs" / "frontend" / folder,
                outfits=outfits,
                group=group,
                seed=seed,
                arms=arms,
                colour=colour,
            )
    if "poses" in groups:  # arms close or folded, a step, sitting on nothing (never tuned on)
        from deepcloth.synth.virtual_scan import SPECIAL_POSES

        cases += virtual_cases(
            body,
            2 if args.quick else args.poses_count,
            ROOT / "runs" / "frontend" / "virtual_poses",
            outfits=("tshirt_pants", "tank_skirt", "mh_male_casualsuit02"),
            group="poses",
            seed=14,
            poses=SPECIAL_POSES,
        )
    if "lostarm" in groups:
        cases += lost_arm_cases(body, LOST_ARM[:1] if args.quick else LOST_ARM)
    overrides = {} if args.max_unexplained is None else {"max_unexplained": args.max_unexplained}
    records: list[dict] = []
    from deepcloth.errors import DeepclothError

    for case in cases:
        try:
            run_case(body, case, records, overrides)
        except DeepclothError as err:  # a refused scan is a result too
            records.append({"bench": BENCH, "case": case["case"], "metric": "failed", "value": 1.0, "unit": str(err)})
        print(f"done {case['case']}", file=sys.stderr, flush=True)
    print(
        f"deepcloth bench {BENCH} on {platform.node()} ({platform.processor() or platform.machine()}), "
        f"{len(cases)} scans"
    )
    print(table(records))
    refused = [r for r in records if r["metric"] == "failed"]
    print(f"refused: {len(refused)} of {len(cases)}")
    for r in refused:
        print(f"  {r['case']}: {r['unit']}")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
