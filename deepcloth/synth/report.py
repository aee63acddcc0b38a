"""Figures and pictures of a generated dataset: throughput, rejections, penetration / stretch of the
accepted sequences, style coverage; garment contact sheets and sequence videos."""

from __future__ import annotations

import json
import platform
from collections import Counter
from pathlib import Path

import numpy as np

from deepcloth.doctor import cpu_name
from deepcloth.errors import InputError, MissingInputError
from deepcloth.synth.dataset import current_records, load_plan, read_shard
from deepcloth.synth.garments import STYLE_PARAMS


def _pct(vals, q):
    return float(np.percentile(vals, q)) if len(vals) else float("nan")


def is_real_clip(rec: dict) -> bool:
    """A record (or bench row) of a sequence on a motion-capture clip, not a procedural one."""
    return not str(rec.get("motion", "")).startswith("procedural:")


def _by_motion(plan, seq: list[dict], key: str = "motion") -> dict:
    """Per motion (or per another record field, e.g. ``kind``): simulated, accepted, rejection
    reasons, and whether it is unseen in training."""
    out: dict[str, dict] = {}
    for r in seq:
        if r.get("reason") == "garment_rejected":
            continue
        m = out.setdefault(
            r[key],
            dict(simulated=0, accepted=0, rejected={}, accepted_splits={}, unseen=r["motion"] in plan.test_motions),
        )
        m["simulated"] += 1
        if r.get("status") == "accepted":
            m["accepted"] += 1
            m["accepted_splits"][r["split"]] = m["accepted_splits"].get(r["split"], 0) + 1
        else:
            m["rejected"][r.get("reason")] = m["rejected"].get(r.get("reason"), 0) + 1
    return dict(sorted(out.items()))


def dataset_stats(root: str | Path) -> dict:
    """Every figure docs/data.md reports, from the records of a dataset folder."""
    root = Path(root)
    plan = load_plan(root)
    current, stale = current_records(root, plan)
    gar, seq = current["garments"], current["sequences"]
    g_ok = [r for r in gar if r.get("status") == "accepted"]
    s_ok = [r for r in seq if r.get("status") == "accepted"]
    s_sim = [r for r in seq if "sim_seconds" in r]
    frames_sim = sum(r["frames"] - 1 for r in s_sim)
    sim_secs = sum(r["sim_seconds"] for r in s_sim)
    drape_frames = sum(r.get("drape_frames", 0) for r in gar)
    drape_secs = sum(r.get("drape_seconds", 0.0) for r in gar)
    coverage = {}
    for kind, names in STYLE_PARAMS.items():
        rs = [r for r in g_ok if r["kind"] == kind]
        if not rs:
            continue
        coverage[kind] = {
            n: dict(
                min=min(r["style"][n] for r in rs),
                max=max(r["style"][n] for r in rs),
                mean=float(np.mean([r["style"][n] for r in rs])),
            )
            for n in names
        }
    body = {}
    for k in gar[0]["body_shape"] if gar else {}:
        vals = [r["body_shape"][k] for r in g_ok]
        body[k] = dict(min=min(vals), max=max(vals)) if vals else {}

    def seq_metric(key):
        return [r["checks"][key] for r in s_ok if key in r.get("checks", {})]

    return dict(
        machine=dict(cpu=cpu_name(), python=platform.python_version()),
        plan=plan.to_json(),
        garments=dict(
            total=len(gar),
            accepted=len(g_ok),
            rejected=dict(Counter(r.get("reason") for r in gar if r.get("status") != "accepted")),
            kinds=dict(Counter(r["kind"] for r in g_ok)),
            labels=dict(Counter(r.get("label") for r in g_ok)),
            vertices_median=float(np.median([r["vertices"] for r in g_ok])) if g_ok else 0.0,
            build_seconds_median=float(np.median([r["build_seconds"] for r in gar])) if gar else 0.0,
            drape_seconds_per_frame=drape_secs / max(drape_frames, 1),
            drape_wall_seconds_median=float(np.median([r["drape_seconds"] for r in gar])) if gar else 0.0,
            manifold=sum(r["manifold"]["manifold"] for r in gar),
            splits=dict(Counter(r["split"] for r in g_ok)),
        ),
        sequences=dict(
            total=len(seq),
            accepted=len(s_ok),
            rejected=dict(Counter(r.get("reason") for r in seq if r.get("status") != "accepted")),
            motions=dict(Counter(r["motion"] for r in s_ok)),
            splits=dict(Counter(r["split"] for r in s_ok)),
            frames_accepted=int(sum(r.get("stored_frames", r["frames"]) for r in s_ok)),
            simulated_frames=int(frames_sim),
            simulation_seconds=float(sim_secs),
            frames_per_second=frames_sim / sim_secs if sim_secs else 0.0,
            wall_seconds_per_sequence_median=float(np.median([r["wall_seconds"] for r in s_sim])) if s_sim else 0.0,
            stretch_p99_max=dict(
                median=_pct(seq_metric("stretch_p99_max"), 50), max=_pct(seq_metric("stretch_p99_max"), 100)
            ),
            depth_max_mm=dict(
                median=1000 * _pct(seq_metric("depth_max_max"), 50), max=1000 * _pct(seq_metric("depth_max_max"), 100)
            ),
            poke_count_max=dict(
                median=_pct(seq_metric("poke_count_max"), 50), max=_pct(seq_metric("poke_count_max"), 100)
            ),
            max_speed=dict(median=_pct(seq_metric("max_speed"), 50), max=_pct(seq_metric("max_speed"), 100)),
            pinched_max=dict(median=_pct(seq_metric("pinched_max"), 50), max=_pct(seq_metric("pinched_max"), 100)),
            pinched_depth_mm=dict(
                median=1000 * _pct(seq_metric("pinched_depth_max_max"), 50),
                max=1000 * _pct(seq_metric("pinched_depth_max_max"), 100),
            ),
        ),
        stale=len(stale),
        by_motion=_by_motion(plan, seq),
        by_kind={k: {n: v for n, v in m.items() if n != "unseen"} for k, m in _by_motion(plan, seq, "kind").items()},
        real_clips=dict(
            simulated=sum(1 for r in seq if is_real_clip(r) and r.get("reason") != "garment_rejected"),
            accepted=sum(1 for r in s_ok if is_real_clip(r)),
        ),
        style_coverage=coverage,
        body_coverage=body,
        size_bytes=int(sum(p.stat().st_size for p in root.rglob("*.npz"))),
    )


def format_stats(st: dict) -> str:
    g, s = st["garments"], st["sequences"]
    lines = [
        f"machine: {st['machine']['cpu']}, Python {st['machine']['python']}",
        f"garments: {g['accepted']}/{g['total']} accepted, rejected {g['rejected'] or 'none'}; kinds {g['kinds']}",
        f"  manifold {g['manifold']}/{g['total']}, median {g['vertices_median']:.0f} vertices, build {g['build_seconds_median']:.1f} s, "
        f"drape {g['drape_seconds_per_frame']:.2f} s/frame ({g['drape_wall_seconds_median']:.0f} s per garment)",
        f"sequences: {s['accepted']}/{s['total']} accepted, rejected {s['rejected'] or 'none'}",
        f"  {s['simulated_frames']} frames simulated in {s['simulation_seconds']:.0f} s: {s['frames_per_second']:.2f} frames/s per process, "
        f"median {s['wall_seconds_per_sequence_median']:.0f} s per sequence",
        f"  accepted: stretch p99 (worst frame) median {s['stretch_p99_max']['median']:.3f} max {s['stretch_p99_max']['max']:.3f}; "
        f"depth in body median {s['depth_max_mm']['median']:.2f} mm max {s['depth_max_mm']['max']:.2f} mm; "
        f"body pokes per frame median {s['poke_count_max']['median']:.0f} max {s['poke_count_max']['max']:.0f}",
        f"  pinched in body folds (exempt): vertices per frame median {s['pinched_max']['median']:.0f} max {s['pinched_max']['max']:.0f}, "
        f"depth median {s['pinched_depth_mm']['median']:.1f} mm max {s['pinched_depth_mm']['max']:.1f} mm; "
        f"max vertex speed median {s['max_speed']['median']:.1f} m/s",
        f"  motions {s['motions']}; splits {s['splits']}; {s['frames_accepted']} posed frames",
        f"size on disk: {st['size_bytes'] / 1e6:.1f} MB"
        + (f"; {st['stale']} stale records (other settings or code) left out until redone" if st.get("stale") else ""),
    ]
    lines.append("  by motion (accepted / simulated; * = unseen, test garments only):")
    for name, m in st.get("by_motion", {}).items():
        rej = ", ".join(f"{k} {v}" for k, v in m["rejected"].items()) or "-"
        lines.append(
            f"    {name}{'*' if m['unseen'] else ''}: {m['accepted']}/{m['simulated']}, rejected: {rej}; "
            f"accepted splits {m['accepted_splits'] or '-'}"
        )
    lines.append("  by garment type (accepted / simulated):")
    for name, m in st.get("by_kind", {}).items():
        rej = ", ".join(f"{k} {v}" for k, v in m["rejected"].items()) or "-"
        lines.append(f"    {name}: {m['accepted']}/{m['simulated']}, rejected: {rej}")
    if "real_clips" in st:
        lines.append(f"  real clips: {st['real_clips']['accepted']}/{st['real_clips']['simulated']} accepted")
    for kind, cov in st["style_coverage"].items():
        lines.append(f"  {kind}: " + ", ".join(f"{n} [{c['min']:.2f}, {c['max']:.2f}]" for n, c in cov.items()))
    return "\n".join(lines)


def _body():
    from deepcloth.body import BodyConfig, load_body

    return load_body(BodyConfig())  # the one rig (deepcloth.body.RIG)


def garment_sheet(root: str | Path, picture: str | Path, which: str = "rest", cols: int = 6, limit: int = 36) -> Path:
    """Contact sheet of the accepted garments on their T-posed bodies."""
    from deepcloth.render.palette import BODY_COLOR, GARMENT_COLORS
    from deepcloth.render.sheets import contact_sheet

    root = Path(root)
    body = _body()
    items = []
    for rec in current_records(root)[0]["garments"]:
        if rec.get("status") != "accepted":
            continue
        g = read_shard(root / "garments" / f"{rec['name']}.npz")
        bv = body.tpose_vertices(g["body_shape"].astype(np.float64))
        color = GARMENT_COLORS[str(g["kind"])]
        keys = {"rest": ["rest_vertices"], "built": ["built_vertices"], "both": ["built_vertices", "rest_vertices"]}
        if which not in keys:
            raise InputError(f"Unknown sheet kind {which!r}: use rest, built or both.")
        for k in keys[which]:
            items.append(
                (
                    f"{rec['name']} {rec['label']}" + (" (built)" if k == "built_vertices" and which == "both" else ""),
                    [(bv, body.faces, BODY_COLOR), (g[k], g["faces"], color)],
                )
            )
        if len(items) >= limit:
            break
    if not items:
        raise MissingInputError(f"{str(root)!r} has no accepted garments to show.")
    return contact_sheet(items, picture, cols=cols)


def sequence_video(root: str | Path, name: str, out: str | Path, size: int = 480, view: str = "front34") -> Path:
    """MP4 (or a PNG contact sheet of 8 frames) of a simulated sequence with its body."""
    from deepcloth.render.palette import BODY_COLOR, GARMENT_COLORS
    from deepcloth.render.sheets import contact_sheet, render_frames
    from deepcloth.render.video import write_video

    root = Path(root)
    path = root / "sequences" / f"{name}.npz"
    if not path.is_file():
        raise MissingInputError(f"No accepted sequence {name!r} in {str(root)!r}.")
    s = read_shard(path)
    body = _body()
    shape = s["body_shape"].astype(np.float64)
    bo = body.forward(s["pose"].astype(np.float64), shape, s["translation"].astype(np.float64))
    color = GARMENT_COLORS[str(s["kind"])]
    frames = [
        [(bo.vertices[t], body.faces, BODY_COLOR), (s["garment_vertices"][t], s["faces"], color)]
        for t in range(len(bo.vertices))
    ]
    out = Path(out)
    if out.suffix.lower() == ".png":
        idx = np.linspace(0, len(frames) - 1, 8).astype(int)
        return contact_sheet([(f"{name} frame {i}", frames[i]) for i in idx], out, cols=4, view=view)
    titles = [f"{name} {s['motion']} {t}/{len(frames) - 1}" for t in range(len(frames))]
    return write_video(render_frames(frames, size=size, view=view, titles=titles), out, fps=float(s["fps"]))


def stats_json(root: str | Path) -> str:
    return json.dumps(dataset_stats(root), indent=1)


GALLERY: tuple[tuple[str, dict], ...] = (
    ("upper", dict(sleeve=0.0, opening=0.0, hem=0.5, looseness=0.2)),
    ("upper", dict(sleeve=0.35, opening=0.0, hem=0.6, looseness=0.4)),
    ("upper", dict(sleeve=1.0, opening=0.0, hem=0.8, looseness=0.3)),
    ("upper", dict(sleeve=1.0, opening=1.0, hem=1.0, looseness=0.9)),
    ("upper", dict(sleeve=0.5, opening=0.5, hem=0.0, looseness=0.0, neck_depth=1.0)),
    ("pants", dict(leg=0.0, waist=0.5, looseness=0.6, flare=0.0)),
    ("pants", dict(leg=1.0, waist=1.0, looseness=0.0, flare=0.0)),
    ("pants", dict(leg=1.0, waist=0.2, looseness=0.7, flare=1.0)),
    ("skirt", dict(length=0.0, flare=0.2, waist=0.8)),
    ("skirt", dict(length=1.0, flare=1.0, waist=0.5)),
    ("dress", dict(sleeve=0.0, length=0.3, flare=0.6, looseness=0.2)),
    ("dress", dict(sleeve=0.9, length=1.0, flare=0.1, looseness=0.5)),
    ("jumpsuit", dict(sleeve=0.3, leg=0.2, looseness=0.3, opening=0.0)),
    ("jumpsuit", dict(sleeve=1.0, leg=1.0, looseness=0.8, opening=0.6)),
)
"""Style extremes shown by ``style_gallery`` (unset parameters at 0.5)."""


def style_gallery(picture: str | Path, target_vertices: int = 2500, shape: dict | None = None) -> Path:
    """Contact sheet of garments as built (before the drape) at the style extremes of ``GALLERY``."""
    from deepcloth.render.palette import BODY_COLOR, GARMENT_COLORS
    from deepcloth.render.sheets import contact_sheet
    from deepcloth.synth.garments import Landmarks, build_garment

    body = _body()
    s = body.shape_from_dict(shape or {})
    bv = body.tpose_vertices(s)
    lm = Landmarks.from_body(body, s)
    items = []
    for kind, part in GALLERY:
        style = {p: 0.5 for p in STYLE_PARAMS[kind]}
        style.update(part)
        g = build_garment(kind, style, bv, body.faces, lm, target_vertices=target_vertices)
        short = ",".join(f"{k[:4]}={v:g}" for k, v in part.items())
        items.append(
            (f"{g.label}: {short}", [(bv, body.faces, BODY_COLOR), (g.vertices, g.faces, GARMENT_COLORS[kind])])
        )
    return contact_sheet(items, picture, cols=7, cell=280)
