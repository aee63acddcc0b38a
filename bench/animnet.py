"""AnimNet against its baselines — skinning + collision resolving (``lbs``) and the PointNet of the
paper's Table 1 — on held-out simulated sequences (paper Table 1 layout), with penetration after
resolving, temporal smoothness and speed per frame at R = 128.

    python bench/animnet.py [--quick] [--json FILE] [--data runs/anim] [--weights deepcloth/weights]

Data: a prepared data-factory set (``deepcloth synth prepare``), its ``test`` split only (unseen
garments on unseen bodies; the test garments alone see CMU 131_03, the DeepMimic dance and the
procedural torso twist). ``--quick`` prepares the committed test split (``data/synth_test``, 4
sequences × 10 frames) into a temporary folder and runs on it. Nothing here is tuned on these
sequences.

Every method is measured on the same vertices: the garment's maps decoded into their one fixed
mesh (what the animate stage animates), against the simulated frames decoded onto that mesh
(``train.animnet.load_sequences``); every method's frames are collision-resolved with the default
``CollisionConfig`` before they are measured.

Cases ``<type>/<method>`` (type: upper, pants, skirt, dress, jumpsuit; method: animnet, lbs,
pointnet, and ``animnet_static`` where a network without dynamics was given):
``vertex_error_mean`` / ``vertex_error_p99`` (mm, per-vertex distance to the decoded simulation,
every vertex of every frame), ``surface_mean`` / ``surface_p99`` (mm, 2,000 area-uniform samples of
the method's mesh and of the *simulated* mesh to each other, both directions pooled, every
``SURFACE_STRIDE``-th frame: includes the representation's own error), ``penetrating_frames``
(frames with more than 0.5 % of the vertices deeper than 2 mm inside the body, after resolving),
``acceleration_mean`` (mm/frame², the mean second difference of the vertices: jitter) beside the
simulation's (``<type>/sim``), ``sequences``, ``frames``. Case ``all/<method>``: the same pooled over
the types every method covers. Case ``animnet/R128``: ``ms_per_frame`` (network + decoding + collision resolving per
frame of one garment, batched over the frames of its sequence, median of repeats after a warm-up)
and its parts ``network_ms``, ``decoding_ms``, ``collision_ms``; ``sim_ms_per_frame`` (the newton
simulation of the same garment and motion, from its record) and ``sim_over_animnet``.
Case ``machine``: ``loadavg_before`` / ``loadavg_after``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BENCH = "animnet"
KINDS = ("upper", "pants", "skirt", "dress", "jumpsuit")
PENETRATING_SHARE = 0.005
SURFACE_STRIDE = 5
MS_GOAL = 30.0


def _prepared(data: Path, quick: bool) -> tuple[Path, object]:
    """The prepared folder of ``data`` at R = 128 (preparing it first when needed: always for --quick)."""
    from deepcloth.garment.config import DEFAULT_REPRESENTATION
    from deepcloth.synth.prepare import prepared_dir

    if (data / "index.json").is_file():
        return data, None
    folder = prepared_dir(data, DEFAULT_REPRESENTATION)
    tmp = None
    if quick or not (folder / "index.json").is_file():
        tmp = tempfile.TemporaryDirectory(prefix="animnet_bench_")
        copy = Path(tmp.name) / data.name
        shutil.copytree(data, copy, ignore=shutil.ignore_patterns("prepared"))
        subprocess.run(
            [sys.executable, "-m", "deepcloth.cli", "synth", "prepare", str(copy)],
            check=True,
            stdout=subprocess.DEVNULL,
            env={**os.environ, "WARP_QUIET": "1"},
        )
        folder = prepared_dir(copy, DEFAULT_REPRESENTATION)
    return folder, tmp


def _resolve(frames, seq, body_faces):
    from deepcloth.garment.collision import DEFAULT_COLLISION, resolve_sequence

    out, stats = resolve_sequence(frames, seq.faces, seq.body_vertices, body_faces, DEFAULT_COLLISION)
    return out, stats


def _sim_frames(folder: Path, seq) -> tuple[np.ndarray, np.ndarray]:
    """The simulated garment of a prepared sequence (its shard, in the dataset folder)."""
    from deepcloth.synth.dataset import read_record, read_shard

    rec = read_record(folder / "sequences" / f"{seq.name}.json") or {}
    shard = read_shard(folder.parents[1] / rec["source"])
    return shard["garment_vertices"].astype(np.float64), shard["faces"].astype(np.int64)


def evaluate(seq, frames: np.ndarray, body_faces, sim: tuple[np.ndarray, np.ndarray] | None) -> dict:
    """Errors, penetration and smoothness of one method's resolved frames (T, N, 3) on ``seq``."""
    from deepcloth.garment.collision import DEFAULT_COLLISION, penetration
    from deepcloth.garment.metrics import surface_error

    err = np.linalg.norm(frames - seq.truth, axis=-1)
    pen = 0
    for k in range(len(frames)):
        share, _ = penetration(frames[k], seq.body_vertices[k], body_faces, DEFAULT_COLLISION.depth)
        pen += int(share > PENETRATING_SHARE)
    acc = np.linalg.norm(frames[2:] - 2 * frames[1:-1] + frames[:-2], axis=-1) if len(frames) > 2 else np.zeros(1)
    surf = []
    if sim is not None:
        sv, sf = sim
        for k in range(0, len(frames), SURFACE_STRIDE):
            e = surface_error(sv[k], sf, frames[k], seq.faces, 2000, seed=k)
            surf.append(e)
    return dict(err=err.reshape(-1), pen=pen, acc=acc.reshape(-1), surf=surf, frames=len(frames))


def speed(net, predictor, seq, body, repeats: int) -> dict:
    """ms per frame of network + decoding + collision for one garment over its sequence."""
    from deepcloth.garment.mesh_from_map import maps_to_arrays
    from deepcloth.garment.tensors import tensor_to_shift

    x = seq.animnet_inputs(net.cfg.dynamics)
    out = {"network": [], "decoding": [], "collision": []}
    for rep in range(repeats + 1):
        t = time.perf_counter()
        shift = np.concatenate([predictor(x[k : k + 16]) for k in range(0, len(x), 16)])
        t1 = time.perf_counter()
        _, v, _ = maps_to_arrays(
            seq.maps,
            body,
            seq.shape,
            seq.pose,
            seq.translation,
            shift=tensor_to_shift(shift),
            body_vertices=seq.body_vertices,
        )
        t2 = time.perf_counter()
        _resolve(v, seq, body.faces)
        t3 = time.perf_counter()
        if rep:  # the first pass warms up (mesh cache, BVH code, torch kernels)
            out["network"].append(t1 - t)
            out["decoding"].append(t2 - t1)
            out["collision"].append(t3 - t2)
    n = seq.frames
    ms = {k: 1e3 * float(np.median(v)) / n for k, v in out.items()}
    return dict(
        network_ms=ms["network"],
        decoding_ms=ms["decoding"],
        collision_ms=ms["collision"],
        ms_per_frame=sum(ms.values()),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the committed test split (prepared on the fly)")
    ap.add_argument("--json", default="", help="write the records to this file")
    ap.add_argument("--data", type=Path, default=None, help="dataset or prepared folder (default runs/anim)")
    ap.add_argument("--weights", type=Path, default=REPO / "deepcloth" / "weights", help="folder of the weights")
    ap.add_argument("--static", type=Path, default=None, help="folder with AnimNet weights trained without dynamics")
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats (median; 1 with --quick)")
    args = ap.parse_args()
    os.environ.setdefault("WARP_QUIET", "1")
    load_before = os.getloadavg()
    t_start = time.perf_counter()
    import torch

    from deepcloth.body import BodyConfig, load_body
    from deepcloth.doctor import cpu_name
    from deepcloth.nets import animnet as an
    from deepcloth.synth.dataset import read_record
    from deepcloth.synth.prepare import PreparedSet
    from deepcloth.train.animnet import load_sequences, predict_sequence

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    data = args.data or (REPO / "data" / "synth_test" if args.quick else REPO / "runs" / "anim")
    folder, tmp = _prepared(data, args.quick)
    ps = PreparedSet(folder)
    body = load_body(BodyConfig())
    records: list[dict] = []

    def rec(case, metric, value, unit):
        records.append({"bench": BENCH, "case": case, "metric": metric, "value": round(float(value), 4), "unit": unit})

    def nets_for(layout):
        out = {}
        for name, sub in (("animnet", args.weights), ("pointnet", args.weights), ("animnet_static", args.static)):
            if sub is None:
                continue
            net_name = "pointnet" if name == "pointnet" else "animnet"
            p = Path(sub) / f"{net_name}_{layout}.safetensors"
            if p.is_file():
                out[name] = an.load(p, net_name)
        return out

    pooled: dict[tuple[str, str], list[dict]] = {}
    predictors: dict = {}
    sp = None
    for layout in ("body_atlas", "cylinder"):
        seqs = load_sequences(ps, "test", layout, body)
        nets = nets_for(layout)
        for seq in seqs:
            sim = _sim_frames(folder, seq)
            methods = {"lbs": seq.skinned}
            for name, net in nets.items():
                run = predictors.setdefault((layout, name), an.Predictor(net) if name != "pointnet" else None)
                methods[name] = predict_sequence(net, seq, predictor=run)
            # the simulation itself on the decoded mesh (same vertices as the methods): its smoothness
            pooled.setdefault((seq.kind, "sim"), []).append(evaluate(seq, seq.truth, body.faces, None))
            for name, frames in methods.items():
                resolved, _ = _resolve(frames, seq, body.faces)
                r = evaluate(seq, resolved, body.faces, sim)
                pooled.setdefault((seq.kind, name), []).append(r)
                rec(f"{seq.kind}/{name}/{seq.name}", "vertex_error_mean", 1e3 * r["err"].mean(), "mm")
            if sp is None and "animnet" in nets and layout == "body_atlas":
                sp = speed(
                    nets["animnet"], predictors[(layout, "animnet")], seq, body, 1 if args.quick else args.repeats
                )
                sp["runtime_onnx"] = float(predictors[(layout, "animnet")].runtime == "onnxruntime")
                srec = read_record(folder.parents[1] / "sequences" / f"{seq.name}.json") or {}
                sim_ms = 1e3 * float(srec.get("sim_seconds") or np.nan) / max(int(srec.get("frames") or 1), 1)
                sp.update(
                    sim_ms_per_frame=sim_ms,
                    sim_over_animnet=sim_ms / sp["ms_per_frame"],
                    vertices=len(seq.tpose_vertices),
                )
    methods = sorted({m for _, m in pooled})
    for (kind, name), rs in sorted(pooled.items()):
        _records(rec, f"{kind}/{name}", rs)
    # 'all' pools the types every method covers (a layout without AnimNet weights is left out)
    common = {k for k, _ in pooled if all((k, m) in pooled for m in methods)}
    for name in methods:
        rs = [r for (k, m), v in pooled.items() if m == name and k in common for r in v]
        if rs:
            _records(rec, f"all/{name}", rs)
    if sp is not None:
        for k, v in sp.items():
            rec("animnet/R128", k, v, "count" if k == "vertices" else "ratio" if k.startswith("sim_over") else "ms")
    load_after = os.getloadavg()
    rec("machine", "loadavg_before", load_before[0], "load")
    rec("machine", "loadavg_after", load_after[0], "load")
    machine = f"{cpu_name()} ({platform.machine()}, {os.cpu_count()} cores)"
    _print(records, machine, load_before, load_after, time.perf_counter() - t_start)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)
    if tmp is not None:
        tmp.cleanup()


def _records(rec, case, rs):
    err = 1e3 * np.concatenate([r["err"] for r in rs])
    rec(case, "sequences", len(rs), "count")
    rec(case, "frames", sum(r["frames"] for r in rs), "frames")
    rec(case, "vertex_error_mean", err.mean(), "mm")
    rec(case, "vertex_error_p99", np.percentile(err, 99), "mm")
    rec(case, "penetrating_frames", sum(r["pen"] for r in rs), "frames")
    rec(case, "acceleration_mean", 1e3 * np.concatenate([r["acc"] for r in rs]).mean(), "mm")
    surf = [s for r in rs for s in r["surf"]]
    if surf:
        rec(case, "surface_mean", np.mean([s["surface_mean"] for s in surf]), "mm")
        rec(case, "surface_p99", np.max([s["surface_p99"] for s in surf]), "mm")


def _print(records, machine, load_before, load_after, wall):
    by: dict[str, dict] = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r["value"]
    print(f"# animnet bench ({machine}); {wall:.0f} s")
    busy = load_before[0] > 0.5
    print(
        f"load average before: {load_before[0]:.2f}, after: {load_after[0]:.2f}"
        + (" -> another process competed for the CPU: timings are not final" if busy else "")
    )
    print(
        "\nheld-out test sequences, every method collision-resolved; mm; pen = frames with > 0.5 % of vertices > 2 mm deep"
    )
    print(
        "| type | method | sequences | frames | vertex mean | vertex p99 | surface mean (vs sim) | pen | accel (sim) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    kinds = [k for k in (*KINDS, "all") if any(c.startswith(f"{k}/") for c in by)]
    for kind in kinds:
        sim = by.get(f"{kind}/sim", {})
        for m in ("lbs", "pointnet", "animnet_static", "animnet"):
            d = by.get(f"{kind}/{m}")
            if not d:
                continue
            print(
                f"| {kind} | {m} | {d['sequences']:.0f} | {d['frames']:.0f} | {d['vertex_error_mean']:.1f} | "
                f"{d['vertex_error_p99']:.1f} | {d.get('surface_mean', float('nan')):.1f} | {d['penetrating_frames']:.0f} | "
                f"{d['acceleration_mean']:.2f} ({sim.get('acceleration_mean', float('nan')):.2f}) |"
            )
        a, lb = by.get(f"{kind}/animnet"), by.get(f"{kind}/lbs")
        if a and lb:
            print(
                f"|  | animnet / lbs | | | **{a['vertex_error_mean'] / lb['vertex_error_mean']:.2f}** (goal ≤ 0.6) | | | | |"
            )
    sp = by.get("animnet/R128")
    if sp:
        print(
            f"\nspeed at R128 ({sp['vertices']:.0f} vertices): {sp['ms_per_frame']:.1f} ms per frame (goal ≤ {MS_GOAL:.0f}): "
            f"network {sp['network_ms']:.1f}, decoding {sp['decoding_ms']:.1f}, collision {sp['collision_ms']:.1f}; "
            f"newton simulation {sp['sim_ms_per_frame']:.0f} ms per frame ({sp['sim_over_animnet']:.0f}× slower)"
        )


if __name__ == "__main__":
    main()
