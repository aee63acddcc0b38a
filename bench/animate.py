"""The ``lbs`` animate baseline (the figure AnimNet must beat): against held-out cloth simulation,
penetration before and after collision resolving, speed per frame at R = 128 against the newton
simulation of the same garment and motion, and the whole pipeline end to end.

    python bench/animate.py [--quick] [--json FILE] [--data runs/animeval] [--scan examples/scan_casualsuit.obj]

Data: the data-factory sets ``<data>/<kind>/`` (``deepcloth synth init ... --kinds <kind>``), test
split only (garment indices ≡ 9 mod 10, test-only motions), sequences whose record says
``"status": "accepted"``. Nothing here is tuned on them: the animate defaults are used as they are.
Per sequence the garment's draped T-pose rest (``garment_rest``) is skinned with weights from the
T-posed body of the sequence's shape (``animate_lbs``: ``garment_weights_for``, 3 cm diffusion,
15 cm for skirts, a dress blending the two by height) over the sequence's pose and root translation (the body is
posed exactly as the simulation posed it: ``body.forward(pose, shape) + translation``, scale 1),
then pushed out of the body with the default ``CollisionConfig``.

Cases ``<type>/lbs`` and ``<type>/lbs_noresolve`` (the same without resolving):
``vertex_error_mean`` / ``vertex_error_p99`` (mm, per-vertex distance to the simulated frame,
pooled over every vertex of every frame from ``rest_frames`` on, i.e. after the blend from the
T-pose), ``vertex_error_mean_all`` / ``vertex_error_p99_all`` (the same over all frames),
``surface_mean`` / ``surface_p99`` (mm, area-uniform surface samples of each mesh to the other
surface, both directions pooled, after the blend: blind to how vertices slide along the cloth),
``penetrating_frames_before`` / ``penetrating_frames_after`` (frames, summed over the sequences,
where more than 0.5 % of the garment's vertices lie deeper than 2 mm inside the body; before = as
skinned), ``frames`` (their total), ``moved_outside_max`` (mm, the largest move of a vertex that
started farther out than the margin; the goal is 0), ``max_depth_after`` (mm, the deepest vertex
left inside), ``intersection_before_cm3`` / ``intersection_after_cm3`` (cm³ of body ∩ garment
thickened to 2 mm, ``intersection_volume``, at each sequence's most penetrating frame; the largest
over the sequences), ``sequences`` (n). Case ``<type>/sim``:
``penetrating_frames`` and ``intersection_cm3`` (at the same frames) of the simulated reference
itself, ``frame0_deep_share`` (a check that
body and simulation line up) and ``still_drift_max`` (mm, the largest mean move of the simulated
garment away from its rest shape in the frames before the body starts to move: the drape was not
fully settled, and lbs, which holds the rest shape there, cannot follow it).

Case ``lbs/R128``: one simulated garment's rest shape encoded at R = 128 (``tpose_maps``, decoded
by ``maps_to_arrays``) animated over its sequence: ``ms_per_frame`` (skinning + collision +
writing, per frame and garment, median over repeats after an untimed warm-up) and its parts
``skinning_ms``, ``collision_ms``, ``writing_ms`` (GLB + PC2 + MDD + one PLY per frame, as the
stage writes them), ``glb_ms``, ``pc2_ms``, ``mdd_ms``, ``ply_ms``; ``body_ms`` (posing the body,
shared by all garments); ``scene_update_ms`` and ``closest_query_ms`` (inside collision resolving:
the posed body's BVH refitted to the frame — ``DeformingScene`` builds it once per sequence — and
one signed closest-point query of every garment vertex; resolving makes that query, then smaller
ones per pass on the vertices it moves); ``weights_s`` (once per garment), ``vertices``, ``frames``; ``sim_ms_per_frame`` (the
newton simulation's ``sim_seconds / frames`` from the sequence record, measured when the data set
was made, on the simulated mesh) and ``sim_over_lbs`` (their ratio).

Cases ``<type>/lbs/<sequence>``: ``vertex_error_mean``, ``surface_mean``,
``penetrating_frames_before`` and ``frames`` of each sequence alone.

Case ``machine``: ``loadavg_before`` / ``loadavg_after`` (1-minute load average; above about 0.5
before the start another process competed for the CPU and the timings are not final).

Case ``end_to_end`` (not in --quick): ``<stage>_s`` (wall time of each stage from ``deepcloth
status --json``), ``run_s`` (the whole ``deepcloth run`` process) and ``cached_rerun_s`` (a second
``deepcloth run`` of the same scan into the same folder, everything cached; the goal is ≤ 2 s).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BENCH = "animate"
KINDS = ("upper", "pants", "skirt", "dress", "jumpsuit")
PENETRATING_SHARE = 0.005
"""A frame penetrates when more than this share of the garment's vertices is deeper than 2 mm."""
MS_GOAL = 30.0
CACHED_GOAL = 2.0


def test_sequences(data: Path, kind: str) -> list[tuple[Path, dict]]:
    """Accepted test-split sequences of one garment type: (npz path, record), sorted by name. ``data``
    holds one dataset per type (``data/<kind>/``, like runs/animeval) or is one dataset of every type
    (like the committed split, data/synth_test)."""
    from deepcloth.synth.dataset import read_record

    out = []
    folder = data / kind / "sequences" if (data / kind).is_dir() else data / "sequences"
    for rec_path in sorted(folder.glob("*.json")):
        rec = read_record(rec_path)
        if not rec or rec.get("status") != "accepted" or rec.get("split") != "test" or rec.get("kind") != kind:
            continue
        npz = rec_path.with_suffix(".npz")
        if npz.is_file():
            out.append((npz, rec))
    return out


def sequence_motion(seq: dict, frames: int | None = None):
    """The sequence's motion (pose, root translation, blend length) as a ``Motion``."""
    from deepcloth.body.motion import Motion

    t = len(seq["garment_vertices"]) if frames is None else min(frames, len(seq["garment_vertices"]))
    return Motion(
        name=str(seq["motion"]),
        fps=float(seq["fps"]),
        pose=np.asarray(seq["pose"][:t], dtype=np.float64),
        translation=np.asarray(seq["translation"][:t], dtype=np.float64),
        bone_names=[str(b) for b in seq["bone_names"]],
        rest_frames=int(seq["rest_frames"]),
    )


def sequence_fit(body, seq: dict):
    """The sequence's body as ``animate_lbs`` reads a fit: its shape, scale 1 (the simulation's)."""
    names = [str(n) for n in seq["body_shape_names"]]
    return SimpleNamespace(shape=body.shape_from_dict(dict(zip(names, seq["body_shape"].tolist()))), scale=1.0)


def surface_errors(a_v, a_f, b_v, b_f, n: int, seed: int) -> np.ndarray:
    """(2n,) distances of area-uniform samples of mesh a to surface b and of b to a (m)."""
    from deepcloth.geometry import closest_points, surface_samples

    sa = surface_samples(a_v, a_f, n, seed)
    sb = surface_samples(b_v, b_f, n, seed + 1)
    return np.concatenate([closest_points(b_v, b_f, sa).distance, closest_points(a_v, a_f, sb).distance])


def evaluate_sequence(body, seq: dict, frames: int | None, samples: int) -> dict:
    """Errors, penetration and collision stats of lbs (with and without resolving) on one sequence."""
    from deepcloth.garment.animation import TposeGarment, animate_lbs
    from deepcloth.garment.collision import CollisionConfig, intersection_volume, penetration
    from deepcloth.geometry import edge_manifold_faces

    motion = sequence_motion(seq, frames)
    t = motion.num_frames
    kind = str(seq["kind"])
    faces = np.asarray(seq["faces"], dtype=np.int64)
    g = TposeGarment(kind, kind, np.asarray(seq["garment_rest"], dtype=np.float64), faces)
    cfg = CollisionConfig()
    anim = animate_lbs([g], body, sequence_fit(body, seq), motion, collision=cfg)
    sim = np.asarray(seq["garment_vertices"][:t], dtype=np.float64)
    r0 = min(motion.rest_frames, t - 1)
    out = {"frames": t, "after_frames": t - r0}
    for case, pred in (("lbs", anim.garments[kind]), ("lbs_noresolve", anim.skinned[kind])):
        err = np.linalg.norm(pred - sim, axis=-1)  # (T, N)
        surf = np.concatenate([surface_errors(pred[k], faces, sim[k], faces, samples, 1000 * k) for k in range(r0, t)])
        out[case] = {"err_all": err.ravel(), "err_after": err[r0:].ravel(), "surface": surf}
    st = anim.stats[kind]
    out["lbs"]["pen_before"] = sum(s.deep_before > PENETRATING_SHARE for s in st)
    out["lbs"]["pen_after"] = sum(s.deep_after > PENETRATING_SHARE for s in st)
    out["lbs"]["moved_outside_max"] = max(s.moved_outside_max for s in st)
    out["lbs"]["max_depth_after"] = max(s.max_depth_after for s in st)
    out["lbs_noresolve"]["pen_before"] = out["lbs_noresolve"]["pen_after"] = out["lbs"]["pen_before"]
    # volume shared by the body and the 2 mm thickened garment, at the frame that penetrated most
    w = int(np.argmax([s.deep_before for s in st]))
    f = faces[edge_manifold_faces(faces)]
    vol = {
        name: intersection_volume(v[w], f, anim.body[w], body.faces)
        for name, v in (("before", anim.skinned[kind]), ("after", anim.garments[kind]), ("sim", sim))
    }
    out["lbs"]["volume"] = vol
    sim_deep = [penetration(sim[k], anim.body[k], body.faces, cfg.depth)[0] for k in range(t)]
    # frames where the body has not moved yet (the hold before the blend): lbs keeps the rest shape
    # there, so what the simulation moves in them is a floor under lbs's error
    still = [k for k in range(1, t) if np.abs(anim.body[k] - anim.body[0]).max() < 1e-6]
    drift = [float(np.linalg.norm(sim[k] - sim[0], axis=1).mean()) for k in still]
    out["sim"] = {"pen": sum(d > PENETRATING_SHARE for d in sim_deep), "frame0": sim_deep[0], "drift": drift}
    return out


def _median_time(fn, repeats: int) -> tuple[object, float]:
    res, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fn()
        times.append(time.perf_counter() - t0)
    return res, float(np.median(times))


def speed(body, npz: Path, rec: dict, repeats: int, frames: int | None) -> dict:
    """Per-frame cost of lbs on one simulated garment's rest shape encoded at R = 128."""
    from deepcloth.export.gltf import AnimatedMesh, write_animated_glb
    from deepcloth.export.pointcache import write_mdd, write_pc2
    from deepcloth.garment.animation import TposeGarment, animate_lbs
    from deepcloth.garment.maps import tpose_maps
    from deepcloth.garment.mesh_from_map import maps_to_arrays
    from deepcloth.geometry import DeformingScene
    from deepcloth.scan import io
    from deepcloth.synth.dataset import read_shard

    seq = read_shard(npz)
    kind = str(seq["kind"])
    fit = sequence_fit(body, seq)
    mesh = SimpleNamespace(vertices=np.asarray(seq["garment_rest"], np.float64), faces=np.asarray(seq["faces"]))
    maps = tpose_maps(mesh, body, fit.shape, kind=kind, resolution=128)
    faces, verts, _ = maps_to_arrays(maps, body, fit.shape)
    g = TposeGarment(kind, kind, np.asarray(verts, np.float64), np.asarray(faces, np.int64))
    motion = sequence_motion(seq, frames)
    t = motion.num_frames
    parts: dict[str, list[float]] = {}

    def once(mo, record: bool):
        anim = animate_lbs([g], body, fit, mo)
        frames_f32 = anim.garments[kind].astype(np.float32)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            m = AnimatedMesh(kind, g.faces, frames_f32, (0.8, 0.3, 0.2))
            writes = {}
            for name, fn in (
                ("glb", lambda: write_animated_glb(out / "a.glb", [m], anim.fps, normals=False, y_up=True)),
                ("pc2", lambda: write_pc2(out / "a.pc2", frames_f32)),
                ("mdd", lambda: write_mdd(out / "a.mdd", frames_f32, anim.fps)),
                ("ply", lambda: [io.write_mesh(out / f"f_{k:04d}.ply", f, g.faces) for k, f in enumerate(frames_f32)]),
            ):
                t0 = time.perf_counter()
                fn()
                writes[name] = time.perf_counter() - t0
        if record:
            for k, v in {
                **{k: anim.timings[k] for k in ("body", "weights", "skinning", "collision")},
                **writes,
            }.items():
                parts.setdefault(k, []).append(v)
        return anim

    once(motion.slice(0, 3), record=False)  # warm-up: imports, the garment's one-ring matrix, exporters
    for _ in range(repeats):
        anim = once(motion, record=True)
    # inside collision resolving: the posed body's BVH refitted to each frame (built once per
    # sequence), and one signed closest-point query of every garment vertex (resolving makes that
    # one, then smaller ones per pass on the vertices it moves)
    skinned = anim.skinned[kind]
    for _ in range(repeats):
        first = second = 0.0
        sc = DeformingScene(anim.body_faces, anim.body[0])
        for k in range(t):
            t0 = time.perf_counter()
            sc.update(anim.body[k])
            t1 = time.perf_counter()
            sc.closest_signed(skinned[k], trust_above=0.004)
            first, second = first + (t1 - t0), second + (time.perf_counter() - t1)
        parts.setdefault("scene", []).append(first)
        parts.setdefault("query", []).append(second)
    med = {k: float(np.median(v)) for k, v in parts.items()}
    ms = {k: 1e3 * v / t for k, v in med.items()}
    writing = ms["glb"] + ms["pc2"] + ms["mdd"] + ms["ply"]
    total = ms["skinning"] + ms["collision"] + writing
    sim_ms = 1e3 * float(rec["sim_seconds"]) / max(int(rec["frames"]), 1)
    return {
        "sequence": f"{kind}/{npz.stem}",
        "frames": t,
        "vertices": len(verts),
        "sim_vertices": len(seq["garment_rest"]),
        "ms_per_frame": total,
        "skinning_ms": ms["skinning"],
        "collision_ms": ms["collision"],
        "writing_ms": writing,
        "glb_ms": ms["glb"],
        "pc2_ms": ms["pc2"],
        "mdd_ms": ms["mdd"],
        "ply_ms": ms["ply"],
        "body_ms": ms["body"],
        "scene_update_ms": ms["scene"],
        "closest_query_ms": ms["query"],
        "weights_s": med["weights"],
        "sim_ms_per_frame": sim_ms,
        "sim_over_lbs": sim_ms / total,
    }


def _child(args: list[str]) -> tuple[float, str]:
    env = {**os.environ, "WARP_QUIET": "1"}
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "deepcloth.cli", "-q", *args], env=env, capture_output=True, text=True, check=False
    )
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"deepcloth {' '.join(args)} failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    return wall, p.stdout


def end_to_end(scan: Path) -> dict:
    """Wall time of each stage of ``deepcloth run`` on ``scan``, of the process, and of a cached rerun."""
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        run_s, _ = _child(["run", str(scan), "--out", str(run_dir)])
        _, js = _child(["status", str(run_dir), "--json"])
        stages = {r["stage"]: r["wall_s"] for r in json.loads(js)}
        metrics = json.loads((run_dir / "animate" / "metrics.json").read_text())
        cached_s, _ = _child(["run", str(scan), "--out", str(run_dir)])
    return {
        "stages": stages,
        "run_s": run_s,
        "cached_rerun_s": cached_s,
        "animate_parts": metrics["timings_s"],
        "animate_frames": metrics["frames"],
        "animate_garments": len(metrics["garments"]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one sequence per type, fewer frames, no end to end")
    ap.add_argument("--json", default="", help="write the records to this file")
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "animeval", help="the data-factory sets")
    ap.add_argument("--scan", type=Path, default=REPO / "examples" / "scan_casualsuit.obj")
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats (median; 1 with --quick)")
    args = ap.parse_args()
    os.environ.setdefault("WARP_QUIET", "1")
    load_before = os.getloadavg()
    t_start = time.perf_counter()

    from deepcloth.body import BodyConfig, load_body
    from deepcloth.doctor import cpu_name
    from deepcloth.synth.dataset import read_shard

    records: list[dict] = []

    def rec(case, metric, value, unit):
        records.append({"bench": BENCH, "case": case, "metric": metric, "value": round(float(value), 4), "unit": unit})

    body = load_body(BodyConfig())  # the one rig, as the data factory uses
    frames = 24 if args.quick else None  # quick: the blend (17 frames) and 7 more
    samples = 2000 if args.quick else 5000
    repeats = 1 if args.quick else max(1, args.repeats)
    found = {k: test_sequences(args.data, k) for k in KINDS}
    per_type: dict[str, dict] = {}
    names: dict[str, list[str]] = {}
    motions: dict[str, str] = {}
    for kind in KINDS:
        seqs = found[kind][:1] if args.quick else found[kind]
        names[kind] = [p.stem for p, _ in seqs]
        results = [evaluate_sequence(body, read_shard(p), frames, samples) for p, _ in seqs]
        if not results:
            continue
        for (p, r_), r in zip(seqs, results):
            c = f"{kind}/lbs/{p.stem}"
            rec(c, "vertex_error_mean", 1e3 * r["lbs"]["err_after"].mean(), "mm")
            rec(c, "surface_mean", 1e3 * r["lbs"]["surface"].mean(), "mm")
            rec(c, "penetrating_frames_before", r["lbs"]["pen_before"], "frames")
            rec(c, "frames", r["frames"], "frames")
            motions[c] = r_["motion"]
        per_type[kind] = results
        n = len(results)
        total = sum(r["frames"] for r in results)
        for case in ("lbs", "lbs_noresolve"):
            c = f"{kind}/{case}"
            pool = lambda key, case=case: 1e3 * np.concatenate([r[case][key] for r in results])
            ea, eall, su = pool("err_after"), pool("err_all"), pool("surface")
            rec(c, "sequences", n, "count")
            rec(c, "frames", total, "frames")
            rec(c, "vertex_error_mean", ea.mean(), "mm")
            rec(c, "vertex_error_p99", np.percentile(ea, 99), "mm")
            rec(c, "vertex_error_mean_all", eall.mean(), "mm")
            rec(c, "vertex_error_p99_all", np.percentile(eall, 99), "mm")
            rec(c, "surface_mean", su.mean(), "mm")
            rec(c, "surface_p99", np.percentile(su, 99), "mm")
            rec(c, "penetrating_frames_before", sum(r[case]["pen_before"] for r in results), "frames")
            rec(c, "penetrating_frames_after", sum(r[case]["pen_after"] for r in results), "frames")
        rec(f"{kind}/lbs", "moved_outside_max", 1e3 * max(r["lbs"]["moved_outside_max"] for r in results), "mm")
        rec(f"{kind}/lbs", "max_depth_after", 1e3 * max(r["lbs"]["max_depth_after"] for r in results), "mm")
        for which in ("before", "after"):
            v = max(r["lbs"]["volume"][which] for r in results)
            rec(f"{kind}/lbs", f"intersection_{which}_cm3", 1e6 * v, "cm3")
        rec(f"{kind}/sim", "intersection_cm3", 1e6 * max(r["lbs"]["volume"]["sim"] for r in results), "cm3")
        rec(f"{kind}/sim", "penetrating_frames", sum(r["sim"]["pen"] for r in results), "frames")
        rec(f"{kind}/sim", "frame0_deep_share", max(r["sim"]["frame0"] for r in results), "ratio")
        drift = [d for r in results for d in r["sim"]["drift"]]
        if drift:
            rec(f"{kind}/sim", "still_drift_max", 1e3 * max(drift), "mm")

    # speed: the first accepted test sequence, upper garments first (the commonest type)
    sp = None
    for kind in KINDS:
        if found[kind]:
            sp = speed(body, *found[kind][0], repeats, frames)
            break
    if sp is not None:
        for k, unit in (
            ("ms_per_frame", "ms"),
            ("skinning_ms", "ms"),
            ("collision_ms", "ms"),
            ("writing_ms", "ms"),
            ("glb_ms", "ms"),
            ("pc2_ms", "ms"),
            ("mdd_ms", "ms"),
            ("ply_ms", "ms"),
            ("body_ms", "ms"),
            ("scene_update_ms", "ms"),
            ("closest_query_ms", "ms"),
            ("weights_s", "s"),
            ("vertices", "count"),
            ("frames", "frames"),
            ("sim_ms_per_frame", "ms"),
            ("sim_over_lbs", "ratio"),
        ):
            rec("lbs/R128", k, sp[k], unit)

    e2e = None
    if not args.quick:
        e2e = end_to_end(args.scan)
        for st, wall in e2e["stages"].items():
            if wall is not None:
                rec("end_to_end", f"{st}_s", wall, "s")
        for part, sec in e2e["animate_parts"].items():
            rec("end_to_end", f"animate_{part}_s", sec, "s")
        rec("end_to_end", "animate_frames", e2e["animate_frames"], "frames")
        rec("end_to_end", "run_s", e2e["run_s"], "s")
        rec("end_to_end", "cached_rerun_s", e2e["cached_rerun_s"], "s")

    load_after = os.getloadavg()
    rec("machine", "loadavg_before", load_before[0], "load")
    rec("machine", "loadavg_after", load_after[0], "load")
    machine = f"{cpu_name()} ({platform.machine()}, {os.cpu_count()} cores)"
    _print(records, motions, sp, e2e, machine, load_before, load_after, time.perf_counter() - t_start, args.quick)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)


def _print(records, motions, sp, e2e, machine, load_before, load_after, wall, quick):
    by: dict[str, dict] = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r["value"]
    print(f"# animate bench ({machine}){' --quick' if quick else ''}; {wall:.0f} s")
    busy = load_before[0] > 0.5
    print(
        f"load average (1, 5, 15 min) before: {', '.join(f'{x:.2f}' for x in load_before)}; "
        f"after: {', '.join(f'{x:.2f}' for x in load_after)} (this bench adds about 1) -> "
        + ("another process competed for the CPU: timings are not final" if busy else "the machine was idle")
    )
    print()
    print("lbs against cloth simulation, test split (held-out garments and motions); mm; 'after blend' = frames")
    print("from rest_frames on; surface = area-uniform samples both ways; pen = frames with > 0.5 % of vertices")
    print("> 2 mm inside the body (summed over the sequences) / all frames")
    print()
    print(
        "| type | n | case | vertex mean | vertex p99 | all frames mean | all frames p99 | surface mean | surface p99 | pen before | pen after | sim pen |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in KINDS:
        if f"{kind}/lbs" not in by:
            print(f"| {kind} | 0 | (no accepted test sequence) | | | | | | | | | |")
            continue
        for case in ("lbs", "lbs_noresolve"):
            m = by[f"{kind}/{case}"]
            s = by[f"{kind}/sim"]
            print(
                f"| {kind} | {int(m['sequences'])} | {case} | {m['vertex_error_mean']:.1f} | {m['vertex_error_p99']:.1f} | "
                f"{m['vertex_error_mean_all']:.1f} | {m['vertex_error_p99_all']:.1f} | {m['surface_mean']:.1f} | "
                f"{m['surface_p99']:.1f} | {int(m['penetrating_frames_before'])}/{int(m['frames'])} | "
                f"{int(m['penetrating_frames_after'])}/{int(m['frames'])} | {int(s['penetrating_frames'])} |"
            )
    print()
    print("| sequence | motion | frames | vertex mean | surface mean | pen before |")
    print("|---|---|---|---|---|---|")
    for c, motion in motions.items():
        m = by[c]
        print(
            f"| {c.replace('/lbs/', '/')} | {motion} | {int(m['frames'])} | {m['vertex_error_mean']:.1f} | "
            f"{m['surface_mean']:.1f} | {int(m['penetrating_frames_before'])} |"
        )
    print()
    moved = {k: by[f"{k}/lbs"]["moved_outside_max"] for k in KINDS if f"{k}/lbs" in by}
    if moved:
        print(
            "moved_outside_max (mm, goal 0): "
            + ", ".join(f"{k} {v:.3f}" for k, v in moved.items())
            + "; deepest vertex after resolving (mm): "
            + ", ".join(f"{k} {by[f'{k}/lbs']['max_depth_after']:.1f}" for k in moved)
        )
        print(
            "body ∩ garment thickened to 2 mm at the most penetrating frame (cm³; before -> after resolving, simulation): "
            + ", ".join(
                f"{k} {by[f'{k}/lbs']['intersection_before_cm3']:.1f} -> {by[f'{k}/lbs']['intersection_after_cm3']:.1f}"
                f" (sim {by[f'{k}/sim']['intersection_cm3']:.1f})"
                for k in moved
            )
        )
    drift = {k: by[f"{k}/sim"]["still_drift_max"] for k in KINDS if "still_drift_max" in by.get(f"{k}/sim", {})}
    if drift:
        print(
            "simulated garment moving while the body stands still (first frames; mean mm, max over sequences): "
            + ", ".join(f"{k} {v:.1f}" for k, v in drift.items())
        )
    bad = [k for k in KINDS if f"{k}/sim" in by and by[f"{k}/sim"]["frame0_deep_share"] > PENETRATING_SHARE]
    if bad:
        print(f"WARNING: the posed body and the simulated garment intersect in frame 0 for {', '.join(bad)}")
    if sp is not None:
        m = by["lbs/R128"]
        print()
        print(
            f"speed, lbs/R128 ({sp['sequence']}: {int(m['vertices'])} vertices decoded at R = 128, the simulated mesh "
            f"has {sp['sim_vertices']}; {int(m['frames'])} frames; per frame and garment, median of repeats)"
        )
        print()
        print("| part | ms/frame |")
        print("|---|---|")
        for k, label in (
            ("skinning_ms", "skinning"),
            ("collision_ms", "collision resolving"),
            ("scene_update_ms", "  of which: the body's BVH refitted to the frame"),
            ("closest_query_ms", "  of which: one closest-point query of all garment vertices"),
            ("glb_ms", "write GLB"),
            ("pc2_ms", "write PC2"),
            ("mdd_ms", "write MDD"),
            ("ply_ms", "write per-frame PLY"),
        ):
            print(f"| {label} | {m[k]:.2f} |")
        print(f"| **total** | **{m['ms_per_frame']:.2f}** (goal ≤ {MS_GOAL:.0f}) |")
        print(f"| posing the body (shared by all garments) | {m['body_ms']:.2f} |")
        print()
        parts = {k: m[k] for k in ("skinning_ms", "collision_ms", "writing_ms")}
        top = max(parts, key=parts.get)
        print(
            f"weights once per garment: {m['weights_s']:.2f} s; most time goes to {top.removesuffix('_ms')} "
            f"({100 * parts[top] / max(m['ms_per_frame'], 1e-9):.0f} %); in resolving, the body's BVH refit takes "
            f"{100 * m['scene_update_ms'] / max(m['collision_ms'], 1e-9):.0f} % and one full closest-point query "
            f"{100 * m['closest_query_ms'] / max(m['collision_ms'], 1e-9):.0f} %. newton simulation of the same garment "
            f"and motion: {m['sim_ms_per_frame']:.0f} ms/frame (from its record, {sp['sim_vertices']} vertices) = "
            f"{m['sim_over_lbs']:.0f}x lbs"
        )
    if e2e is not None:
        print()
        print("end to end, `deepcloth run` on the example scan (s)")
        print()
        print("| stage | wall s |")
        print("|---|---|")
        for st, w in e2e["stages"].items():
            print(f"| {st} | {'-' if w is None else f'{w:.2f}'} |")
        print(f"| whole process | {e2e['run_s']:.1f} |")
        print(f"| cached rerun (process) | {e2e['cached_rerun_s']:.2f} (goal ≤ {CACHED_GOAL:.0f}) |")
        print()
        print(
            f"inside animate ({e2e['animate_frames']} frames, {e2e['animate_garments']} garments; s): "
            + ", ".join(f"{k} {v:.2f}" for k, v in e2e["animate_parts"].items())
        )


if __name__ == "__main__":
    main()
