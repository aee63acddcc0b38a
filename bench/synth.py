"""The data factory's speed and yield: make a small dataset with the current defaults and print, per
simulated case, the seconds per simulated frame and whether it was accepted (and why not), then
the acceptance per motion and per garment type.

    python bench/synth.py --quick                 # one short sequence (~1 min): the smoke run
    python bench/synth.py --out runs/bench_synth --garments 20 --sequences-per-garment 2 --json FILE

The dataset is an ordinary one (``deepcloth synth stats DIR`` reads it; a rerun skips what is
done), made by one process on one core. Timings are this machine's, so say what else ran beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("WARP_QUIET", "1")


def cases(out: Path, plan, only: list[int]) -> list[dict]:
    """Make every garment in ``only`` and its sequences; one row per sequence."""
    from deepcloth.synth.dataset import make_garment, make_sequence

    rows = []
    for i in only:
        g = make_garment(out, plan, i)
        for j in range(plan.sequences_per_garment):
            rec = make_sequence(out, plan, i, j)
            ch = rec.get("checks", {})
            sim_frames = max(int(rec.get("frames", 1)) - 1, 1)
            row = dict(
                case=rec["name"],
                kind=rec["kind"],
                motion=rec["motion"],
                split=rec["split"],
                vertices=int(g.get("vertices", 0)),
                accepted=rec["status"] == "accepted",
                reason=rec.get("reason", ""),
                simulated_frames=sim_frames,
                stored_frames=int(rec.get("stored_frames", 0)) if rec["status"] == "accepted" else 0,
                blend_seconds=rec.get("blend_seconds"),
                sim_seconds_per_frame=float(rec.get("sim_seconds", 0.0)) / sim_frames,
                stretch_p99=ch.get("stretch_p99_max", 0.0),
                depth_mm=1000 * ch.get("depth_max_max", 0.0),
                pokes=int(ch.get("poke_count_max", 0)),
            )
            rows.append(row)
            print(
                f"  {row['case']} {row['kind']:8s} {row['motion']:24s} {row['split']:5s} {row['vertices']:5d} v  "
                f"{'accepted' if row['accepted'] else 'rejected':8s} {row['reason']:18s} "
                f"{row['sim_seconds_per_frame']:.3f} s/frame  stretch {row['stretch_p99']:.3f}  "
                f"depth {row['depth_mm']:.1f} mm  pokes {row['pokes']}",
                flush=True,
            )
    return rows


def main() -> None:
    from deepcloth.errors import ConfigError
    from deepcloth.synth.dataset import Plan, init_dataset
    from deepcloth.synth.report import dataset_stats, is_real_clip

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_synth")
    ap.add_argument("--quick", action="store_true", help="one garment, one 0.3 s sequence")
    ap.add_argument("--garments", type=int, default=10)
    ap.add_argument("--sequences-per-garment", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    if a.quick:
        out = a.out.with_name(a.out.name + "_quick")
        plan = Plan(
            seed=a.seed,
            garments=1,
            kinds=("upper",),
            sequences_per_garment=1,
            seconds=0.3,
            drape_seconds=0.3,
            train_motions=("deepmimic_walk",),
        )
    else:
        out = a.out
        plan = Plan(seed=a.seed, garments=a.garments, sequences_per_garment=a.sequences_per_garment, seconds=a.seconds)
    try:
        init_dataset(out, plan)
    except ConfigError as e:
        sys.exit(str(e))
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    )
    print(f"dataset: {out} ({plan.garments} garments × {plan.sequences_per_garment} sequences, {plan.seconds} s clips)")
    t0 = time.perf_counter()
    rows = cases(out, plan, list(range(plan.garments)))
    wall = time.perf_counter() - t0
    frames = sum(r["simulated_frames"] for r in rows)
    secs = sum(r["sim_seconds_per_frame"] * r["simulated_frames"] for r in rows)
    real = [r for r in rows if is_real_clip(r)]
    summary = dict(
        accepted=sum(r["accepted"] for r in rows),
        cases=len(rows),
        real_clips_accepted=sum(r["accepted"] for r in real),
        real_clips=len(real),
        sim_seconds_per_frame=secs / max(frames, 1),
        stored_frames=sum(r["stored_frames"] for r in rows),
        wall_seconds=wall,
    )
    print(
        f"accepted {summary['accepted']}/{summary['cases']} (real clips {summary['real_clips_accepted']}/"
        f"{summary['real_clips']}), {summary['sim_seconds_per_frame']:.3f} s per simulated frame, "
        f"{summary['stored_frames']} stored frames, {wall:.0f} s"
    )
    st = dataset_stats(out)  # the per-motion and per-type tables of `deepcloth synth stats`
    by = {"motion": st["by_motion"], "kind": st["by_kind"]}
    for k, t in by.items():
        print(f"by {k}:")
        for name, v in t.items():
            why = ", ".join(f"{r} {n}" for r, n in sorted(v["rejected"].items(), key=lambda x: -x[1]))
            print(f"  {name:26s} {v['accepted']:3d} / {v['simulated']:3d}  {why}")
    if a.json:
        units = dict(
            sim_seconds_per_frame="s",
            accepted="bool",
            stored_frames="frames",
            simulated_frames="frames",
            vertices="vertices",
            stretch_p99="ratio",
            depth_mm="mm",
            pokes="vertices",
        )
        recs = [
            dict(bench="synth", case=f"{r['case']}/{r['kind']}/{r['motion']}", metric=k, value=float(r[k]), unit=u)
            for r in rows
            for k, u in units.items()
        ]
        recs += [dict(bench="synth", case="all", metric=k, value=float(v), unit="") for k, v in summary.items()]
        for key, t in by.items():
            for name, v in t.items():
                recs.append(
                    dict(bench="synth", case=f"{key}/{name}", metric="accepted", value=v["accepted"], unit="sequences")
                )
                recs.append(
                    dict(
                        bench="synth", case=f"{key}/{name}", metric="simulated", value=v["simulated"], unit="sequences"
                    )
                )
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(recs, indent=1))


if __name__ == "__main__":
    main()
