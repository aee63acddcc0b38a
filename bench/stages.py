"""Time every stage on the bundled example: wall time of the stage itself (from its manifest),
of the whole `deepcloth stage` process, and the process's peak RSS.

    python bench/stages.py [--scan examples/scan_casualsuit.obj] [--repeats 3] [--quick] [--json out.json]

Each stage is run with --force in its own process (after its upstream is cached), so a number is
the cost of that stage alone. Figures are medians over the repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def run_child(args: list[str]) -> tuple[float, float, int]:
    env = {**os.environ, "WARP_QUIET": "1"}
    t = time.perf_counter()
    p = subprocess.Popen(
        [sys.executable, "-m", "deepcloth.cli", "-q", *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t
    rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        err = p.stderr.read().decode(errors="replace") if p.stderr else ""
        raise SystemExit(f"deepcloth {' '.join(args)} failed ({rc}): {err.strip()}")
    return wall, usage.ru_maxrss / 1024.0, rc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", type=Path, default=REPO / "examples" / "scan_casualsuit.obj")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="one repeat")
    ap.add_argument("--json", type=Path, help="write the records here")
    args = ap.parse_args()
    repeats = 1 if args.quick else max(1, args.repeats)

    from deepcloth.doctor import cpu_name
    from deepcloth.pipeline import registry

    stages = list(registry.stages())
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        run_child(["run", str(args.scan), "--out", str(run_dir)])  # warm: everything cached
        rows = []
        for stage in stages:
            walls, procs, rss = [], [], []
            for _ in range(repeats):
                wall, peak, _ = run_child(["stage", stage, "--run", str(run_dir), "--force"])
                manifest = json.loads((run_dir / stage / "manifest.json").read_text())
                walls.append(manifest["timings"]["wall_s"])
                procs.append(wall)
                rss.append(peak)
            row = (stage, statistics.median(walls), statistics.median(procs), max(rss))
            rows.append(row)
            case = f"{args.scan.stem}/{stage}"
            records += [
                {"bench": "stages", "case": case, "metric": "wall", "value": round(row[1], 4), "unit": "s"},
                {"bench": "stages", "case": case, "metric": "process_wall", "value": round(row[2], 4), "unit": "s"},
                {"bench": "stages", "case": case, "metric": "peak_rss", "value": round(row[3], 1), "unit": "MB"},
            ]
        t = time.perf_counter()
        run_child(["run", str(args.scan), "--out", str(run_dir)])
        cached = time.perf_counter() - t
        records.append(
            {
                "bench": "stages",
                "case": f"{args.scan.stem}/all",
                "metric": "cached_rerun",
                "value": round(cached, 3),
                "unit": "s",
            }
        )

    print(f"deepcloth stages on {args.scan.name} — {cpu_name()}, {os.cpu_count()} cores, median of {repeats}")
    print(f"{'stage':<10} {'wall s':>8} {'process s':>10} {'peak RSS MB':>12}")
    for stage, wall, proc, peak in rows:
        print(f"{stage:<10} {wall:>8.2f} {proc:>10.2f} {peak:>12.0f}")
    print(f"{'(cached rerun of all stages)':<30} {cached:>6.2f} s")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1))


if __name__ == "__main__":
    main()
