"""Body-model timings: load, T-pose build, forward for 1 and N frames, forward+backward (torch).

python bench/body.py [--quick] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np


def _median(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repeats (about half a minute)")
    ap.add_argument("--json", default="", help="write the records to this file")
    args = ap.parse_args()
    import torch

    from deepcloth.body import BodyConfig, load_body

    repeats = 3 if args.quick else 7
    records = []

    def rec(case, metric, value, unit):
        records.append({"bench": "body", "case": case, "metric": metric, "value": round(value, 4), "unit": unit})

    for rig in ("default",) if args.quick else ("default", "cmu_mb"):
        t0 = time.perf_counter()
        body = load_body(BodyConfig(rig=rig))
        rec(f"anny/{rig}", "load", time.perf_counter() - t0, "s")
        j = len(body.bone_names)
        rng = np.random.default_rng(0)
        pose = rng.normal(scale=0.2, size=(100, j, 3))
        shapes = iter(rng.uniform(0.1, 0.9, size=(100, body.shape_size)))
        rec(f"anny/{rig}", "tpose_build", _median(lambda: body.tpose_vertices(next(shapes)), repeats), "s")
        body.forward(pose[0])
        rec(f"anny/{rig}", "forward_1_frame", _median(lambda: body.forward(pose[0]), repeats), "s")
        rec(f"anny/{rig}", "forward_100_frames", _median(lambda: body.forward(pose), repeats), "s")

        def fit_step():
            p = torch.zeros(1, j, 3, dtype=torch.float64, requires_grad=True)
            s = torch.full((body.shape_size,), 0.4, dtype=torch.float64, requires_grad=True)
            out = body.forward_torch(p, s)
            out["vertices"].square().sum().backward()

        rec(f"anny/{rig}", "forward_backward_pose_shape_1_frame", _median(fit_step, repeats), "s")

    machine = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads"
    print(f"body bench ({machine}; medians of {repeats})")
    print(f"{'case':16s} {'metric':38s} {'value':>9s} unit")
    for r in records:
        print(f"{r['case']:16s} {r['metric']:38s} {r['value']:9.4f} {r['unit']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)


if __name__ == "__main__":
    main()
