"""Re-simulate chosen sequences of a synthetic dataset under other simulator settings and print
their checks: how the docs/data.md tables of settings were measured.

Each named sequence (``gNNNNN_sJJ``) is rebuilt from the dataset's garment shard (its draped rest
shape), its plan's motion excerpt and body, and simulated with ``SimConfig`` overrides; the dataset
itself is not touched. One simulation per cell (the simulator is deterministic on the CPU).

    python bench/synth_settings.py --data runs/synth --sequences g00002_s01,g00003_s01 \\
        --settings defaults,no_strain_limit,no_push_out [--json FILE] [--no-stop]

``--settings`` takes names from SETTINGS or JSON objects of SimConfig fields, e.g.
'{"strain_limit": 1.07}'.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SETTINGS = {
    "defaults": {},
    "no_strain_limit": {"strain_limit": 0.0},
    "no_push_out": {"push_out": 0.0},
    "plain_vbd": {"strain_limit": 0.0, "push_out": 0.0},
    "push_out_3mm": {"push_out": 0.003},
    "iterations_10": {"iterations": 10},
    "iterations_3": {"iterations": 3},
    "iterations_2": {"iterations": 2},
    "substeps_10": {"substeps": 10},
    "substeps_10_iterations_3": {"substeps": 10, "iterations": 3},
}


def run(data: Path, names: list[str], overrides: dict, stop_early: bool = True) -> list[dict]:
    from deepcloth.synth import dataset as D
    from deepcloth.synth.simulate import CheckConfig

    plan = D.load_plan(data)
    body = D._body()
    out = []
    for name in names:
        i, j = int(name[1:6]), int(name[8:10])
        spec = D.sequence_specs(plan, i)[j]
        g = D.read_shard(data / "garments" / f"g{i:05d}.npz")
        cfg = dataclasses.replace(D._sim_config(plan), **overrides)
        t0 = time.perf_counter()
        _, res = D.simulate_spec(plan, spec, g, body, sim=cfg, checks=CheckConfig(stop_early=stop_early))
        st = res.stats
        row = dict(
            sequence=name,
            motion=spec.motion,
            kind=str(g["kind"]),
            accepted=bool(res.stable),
            reason=res.reason,
            frames=int(st["frames"]),
            stretch_p99=st.get("stretch_p99_max", 0.0),
            depth_mm=1000 * st.get("depth_max_max", 0.0),
            pokes=int(st.get("poke_count_max", 0)),
            seconds_per_frame=st["seconds_per_frame"],
            wall_seconds=time.perf_counter() - t0,
        )
        print(
            f"  {name} {spec.motion:24s} {row['kind']:8s} {'accepted' if row['accepted'] else 'rejected':8s} "
            f"{row['reason']:18s} frames {row['frames']:3d}  stretch {row['stretch_p99']:.3f}  "
            f"depth {row['depth_mm']:.1f} mm  pokes {row['pokes']:3d}  {row['seconds_per_frame']:.2f} s/frame",
            flush=True,
        )
        out.append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="runs/synth", type=Path)
    ap.add_argument("--sequences", required=True, help="comma-separated gNNNNN_sJJ names")
    ap.add_argument("--settings", default="defaults", help="comma-separated names or JSON objects")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-stop", action="store_true", help="simulate every frame even after a failed check")
    a = ap.parse_args()
    names = [s for s in a.sequences.split(",") if s]
    settings = []
    for item in a.settings.split(",") if not a.settings.strip().startswith("{") else [a.settings]:
        settings.append((item, SETTINGS[item]) if item in SETTINGS else (item, json.loads(item)))
    print(f"machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}")
    report = {}
    for label, kw in settings:
        print(f"{label}: {kw}")
        rows = run(a.data, names, kw, stop_early=not a.no_stop)
        acc = sum(r["accepted"] for r in rows)
        print(f"  accepted {acc}/{len(rows)}")
        report[label] = dict(overrides=kw, rows=rows, accepted=acc)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
