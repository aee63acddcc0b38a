"""The synthetic training set: a deterministic plan from a seed, garment shards (built and draped),
sequence shards (simulated over a motion), a manifest with content hashes, and the splits.

Layout of a dataset folder::

    plan.json                       the plan (seed, counts, motions, settings) — fixes everything
    garments/g00012.npz             one garment: T-pose mesh as built, draped rest mesh, style, body
    garments/g00012.json            its record (status, stats, timings, sha256 of the npz)
    sequences/g00012_s01.npz        one sequence: pose per frame, garment vertices per frame, ...
    sequences/g00012_s01.json       its record (accepted / rejected and why, checks, timings)
    manifest.json                   every accepted shard with sha256, split, kind, motion, frames
    rejected.jsonl                  one line per rejected garment or sequence

Every item is computed from its own seed (``[plan.seed, item index]``), written atomically (temporary
file, then ``os.replace``) and skipped when its record exists with the same spec hash, so a killed run
continues where it stopped and gives the same shards as an uninterrupted one.

Splits (by garment, body and motion): every garment has its own body; garment ``i`` is in ``test`` when
``i % 10 == 9``, ``val`` when ``i % 10 == 8``, else ``train``; the plan's ``test_motions`` are used by
test garments only (unseen motions), test garments also get the training motions (the k-th test garment starts with the k-th unseen motion).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
import uuid
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from deepcloth.body import RIG
from deepcloth.errors import ConfigError, InputError, MissingInputError, StorageError
from deepcloth.garment.types import SYNTH_KINDS
from deepcloth.synth.garments import STYLE_PARAMS
from deepcloth.synth.simulate import config_dict

FORMAT_VERSION = 1
CHECKS_VERSION = 5
"""Bumped when the acceptance tests of sequences change (2: body self-contact folds exempt; 3: only
body vertices covered at rest can poke through, 25 mm fold radius; 4: hands exempt like folds; 5: the
inside test by three rays, ``geometry.INSIDE_RAYS``)."""

GARMENT_VERSION = 3
"""Bumped when garment building changes (2: short border edges collapsed after the remesh; 3: the
body's signed distance by three rays)."""

MOTION_VERSION = 2
"""Bumped when the motions fed to the simulator change (2: the blend from rest eases into a
playing clip instead of holding its first frame, so a run no longer starts at full speed)."""

ARM_CLEARANCE = 0.02
"""m of room the sequences keep between arm and torso (``deepcloth.body.motion.arm_clearance``):
retargeted clips press a heavier body's hanging arms into its sides, and the two layers of cloth
between them then have nowhere to go (a shirt over the CMU walk: rejected → stretch p99 1.055)."""

PHENOTYPE_RANGES: dict[str, tuple[float, float]] = {
    "gender": (0.0, 1.0),
    "age": (0.45, 0.95),
    "muscle": (0.1, 0.9),
    "weight": (0.1, 0.9),
    "height": (0.1, 0.9),
    "proportions": (0.2, 0.8),
}
"""Sampled range of each Anny phenotype value (adults: Anny's age 0.5 ≈ 25 years, 1.0 ≈ 90)."""


@dataclass(frozen=True)
class Plan:
    """What to generate; the whole dataset is a function of it."""

    seed: int = 0
    """Master seed; item i uses the seed sequence [seed, i]."""
    garments: int = 20
    """Number of garments (each on its own sampled body)."""
    kinds: tuple[str, ...] = SYNTH_KINDS
    """Garment kinds, assigned round-robin."""
    sequences_per_garment: int = 1
    """Simulated sequences per garment."""
    seconds: float = 2.0
    """Length of each sequence's clip excerpt (before the blend from rest)."""
    blend_seconds: float = 0.5
    """Blend from the T-pose into the clip."""
    fps: float = 30.0
    """Frames per second of the sequences."""
    train_motions: tuple[str, ...] = (
        "cmu_131_01",
        "cmu_01_01",
        "deepmimic_walk",
        "deepmimic_run",
        "deepmimic_jog",
        "procedural:arm_raise",
        "procedural:arms_forward",
        "procedural:squat",
        "procedural:leg_raise",
    )
    """Motions of the training and validation garments."""
    test_motions: tuple[str, ...] = ("cmu_131_03", "deepmimic_dance_a", "procedural:torso_twist")
    """Motions only the test garments see."""
    garment_vertices: int = 2500
    """Vertex count of a garment mesh (the least, with ``garment_edge``)."""
    garment_edge: float = 0.018
    """Longest target edge length of a garment mesh (m): larger garments get more vertices, up to
    ``garment_max_vertices`` (0: every garment at ``garment_vertices``)."""
    garment_max_vertices: int = 5000
    """Most vertices a garment gets from ``garment_edge``."""
    max_blend_accel: float = 10.0
    """The blend into a fast clip is lengthened until the root accelerates by at most this (m/s²,
    ~1 g) on the way (``blend_seconds_for``; 0: always ``blend_seconds``)."""
    store_blend: bool = False
    """Store the rest and blend frames too (False: the stored sequence starts where the clip plays
    at its own speed; the blend is simulated either way)."""
    drape_seconds: float = 1.0
    """Settling time of the T-pose drape."""
    substeps: int = 20
    """Solver substeps per frame."""
    iterations: int = 3
    """VBD iterations per substep (5 until 2026-12-16: 3 with 30 strain passes costs a third less
    per frame and accepted as many sequences, docs/data.md)."""
    strain_iterations: int = 30
    """Passes of the strain limit per substep (``SimConfig.strain_iterations``; 10 before)."""

    def to_json(self) -> dict:
        d = asdict(self)
        d["format_version"] = FORMAT_VERSION
        return d

    @staticmethod
    def from_json(d: dict) -> Plan:
        names = {f.name for f in fields(Plan)}
        unknown = set(d) - names - {"format_version"}
        if unknown:
            raise ConfigError(f"Unknown plan keys {sorted(unknown)}.")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}
        kw = {**LEGACY_PLAN, **kw}  # a plan written before a field existed means what it meant then
        plan = Plan(**kw)
        plan.validate()
        return plan

    def validate(self) -> None:
        bad = [k for k in self.kinds if k not in SYNTH_KINDS]
        if bad:
            raise ConfigError(f"Unknown garment kinds {bad}; choose from {', '.join(SYNTH_KINDS)}.")
        if self.garments < 1 or self.sequences_per_garment < 0:
            raise ConfigError("A plan needs at least one garment and a non-negative sequence count.")
        if not self.fps > 0 or not self.seconds > 0:
            raise ConfigError("fps and seconds must be positive.")


LEGACY_PLAN = dict(
    garment_edge=0.0, garment_max_vertices=0, max_blend_accel=0.0, store_blend=True, strain_iterations=10
)
"""Values of the plan fields added on 2026-12-16 for a plan.json that lacks them (what it meant)."""


KEY_NEUTRAL = dict(strain_iterations=10)
"""Plan fields added after datasets were made, with the value they had implicitly before: at that
value they are left out of the item keys, so those datasets keep their finished items."""


def split_of(index: int, n_kinds: int = 1) -> str:
    """The split of garment ``index`` in a plan of ``n_kinds`` kinds assigned round-robin: one test
    and one val garment in every block of ten consecutive indices, their place in the block turning
    by one each block (test at 9, 18, 27, ... for five kinds), so the test and val garments go
    through every kind; with one kind: test at 9 mod 10, val at 8 mod 10. (A fixed place, 9 mod 10,
    made every test garment of the five default kinds a jumpsuit.)"""
    block, place = divmod(int(index), 10)
    test = 9 - block % min(max(int(n_kinds), 1), 10)
    return "test" if place == test else "val" if place == (test - 1) % 10 else "train"


@dataclass
class GarmentSpec:
    index: int
    kind: str
    style: dict
    body_shape: dict
    split: str

    @property
    def name(self) -> str:
        return f"g{self.index:05d}"


@dataclass
class SequenceSpec:
    garment: int
    index: int
    motion: str
    start_seconds: float
    split: str

    @property
    def name(self) -> str:
        return f"g{self.garment:05d}_s{self.index:02d}"


def garment_spec(plan: Plan, i: int) -> GarmentSpec:
    """The i-th garment of a plan (kind, style, body phenotype), from its own seed."""
    from deepcloth.synth.garments import sample_style

    rng = np.random.default_rng([plan.seed, i, 0])
    kind = plan.kinds[i % len(plan.kinds)]
    style = sample_style(kind, rng)
    shape = {k: round(float(rng.uniform(lo, hi)), 4) for k, (lo, hi) in PHENOTYPE_RANGES.items()}
    return GarmentSpec(index=i, kind=kind, style=style, body_shape=shape, split=split_of(i, len(plan.kinds)))


def sequence_specs(plan: Plan, i: int) -> list[SequenceSpec]:
    """The sequences of garment i: motion (unseen ones for test garments first) and start time."""
    rng = np.random.default_rng([plan.seed, i, 1])
    split = split_of(i, len(plan.kinds))
    pool = list(plan.train_motions)
    first = []
    if split == "test" and plan.test_motions:  # the k-th test garment starts at the k-th unseen motion
        k = i // 10
        first = [plan.test_motions[(k + n) % len(plan.test_motions)] for n in range(len(plan.test_motions))]
    out = []
    for j in range(plan.sequences_per_garment):
        motion = first[j] if j < len(first) else pool[int(rng.integers(len(pool)))]
        out.append(SequenceSpec(garment=i, index=j, motion=motion, start_seconds=float(rng.uniform(0, 1)), split=split))
    return out


def spec_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=float).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------
# Shard I/O


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise StorageError(f"Cannot write {str(path)!r}: {err}.") from err


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write arrays as an uncompressed-deterministic npz (zip with fixed timestamps) atomically;
    returns its sha256."""
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k in sorted(arrays):
            a = np.asarray(arrays[k])
            if a.dtype == object:
                raise StorageError(f"Shard array {k!r} has dtype object; shards never hold pickles.")
            b = io.BytesIO()
            np.lib.format.write_array(b, a, allow_pickle=False)
            info = zipfile.ZipInfo(k + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, b.getvalue())
    data = buf.getvalue()
    _atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def read_shard(path: str | Path) -> dict[str, np.ndarray]:
    """Read a shard (never unpickles)."""
    path = Path(path)
    if not path.is_file():
        raise StorageError(f"The shard {str(path)!r} does not exist.")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise InputError(f"The shard {str(path)!r} is unreadable: {err}.") from err


def write_record(path: Path, record: dict) -> None:
    _atomic_write_bytes(path, (json.dumps(record, indent=1, sort_keys=True, default=float) + "\n").encode())


def read_record(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


GARMENT_CHECKS_VERSION = 2
"""Bumped when the acceptance of a draped garment changes; older records are judged again from
their stored shapes (``garment_record``), without draping again. 2: ``top_drop``."""

MAX_TOP_DROP = 0.10
"""Most a draped garment's top may sink under its built position (m): the mean drop of its highest
tenth of vertices (by built height). More means it slid off the shoulders or hips: a loose
sleeveless playsuit fell 2.04 m through the legs in its drape and was accepted, while the other
29 garments of two 2026-12-16 runs settled by 0–6 cm (a loose top by about its ease, a pinned
skirt by under 1 cm)."""


def top_drop(built: np.ndarray, rest: np.ndarray) -> float:
    """Mean sinking (m, + down) of the highest tenth (by built height) of a garment's vertices."""
    b = np.asarray(built, np.float64)
    top = b[:, 2] >= np.percentile(b[:, 2], 90)
    return float(np.mean(b[top, 2] - np.asarray(rest, np.float64)[top, 2]))


def garment_verdict(stable: bool, why: str, manifold: bool, checks: dict) -> tuple[bool, str]:
    """Whether a draped garment is accepted, and else why (``GARMENT_CHECKS_VERSION``)."""
    if not stable:
        return False, why or "nan"
    if not manifold:
        return False, "not_manifold"
    if checks["depth_max"] > 0.002:
        return False, "penetration"
    if checks["stretch_p99"] > 1.1:
        return False, "stretch"
    if checks.get("top_drop", 0.0) > MAX_TOP_DROP:
        return False, "slid_off"
    return True, ""


def garment_record(root: str | Path, rec: dict) -> dict:
    """A garment record judged by the current ``GARMENT_CHECKS_VERSION``: an accepted record of an
    older version is judged again from its shard (the drape is not redone) and rewritten."""
    if rec.get("status") != "accepted" or rec.get("garment_checks") == GARMENT_CHECKS_VERSION:
        return rec
    path = Path(root) / "garments" / f"{rec['name']}.npz"
    if not path.is_file():
        return rec
    g = read_shard(path)
    checks = dict(rec.get("drape_checks", {}), top_drop=top_drop(g["built_vertices"], g["rest_vertices"]))
    ok, why = garment_verdict(True, "", bool(rec.get("manifold", {}).get("manifold", True)), checks)
    rec = dict(rec, drape_checks=checks, garment_checks=GARMENT_CHECKS_VERSION)
    if not ok:
        rec.update(status="rejected", reason=why)
        _log_rejected(Path(root), rec)
    write_record(Path(root) / "garments" / f"{rec['name']}.json", rec)
    return rec


def _done(record_path: Path, key: str) -> dict | None:
    rec = read_record(record_path)
    if rec is None or rec.get("spec_hash") != key:
        return None
    npz = record_path.with_suffix(".npz")
    if rec.get("status") == "accepted" and (not npz.is_file() or sha256_file(npz) != rec.get("sha256")):
        return None
    return rec


def _log_rejected(root: Path, rec: dict) -> None:
    line = json.dumps({k: rec[k] for k in ("name", "reason", "kind", "motion") if k in rec}, sort_keys=True)
    with open(root / "rejected.jsonl", "a") as fh:
        fh.write(line + "\n")


# ------------------------------------------------------------------------------------------------
# Plan file


def item_plan(plan: Plan) -> dict:
    """The plan without its garment count: what one garment or sequence depends on, so a plan that
    only grows keeps every finished item."""
    d = plan.to_json()
    d.pop("garments")
    for k, v in KEY_NEUTRAL.items():  # a field added later, at the value it had before: keys stay
        if d.get(k) == v:
            d.pop(k)
    return d


def init_dataset(root: str | Path, plan: Plan) -> Path:
    """Create (or reopen) a dataset folder with its plan. The same plan with more garments grows the
    dataset (finished items are kept); any other difference is an error."""
    root = Path(root)
    plan.validate()
    root.mkdir(parents=True, exist_ok=True)
    p = root / "plan.json"
    if p.is_file():
        rec = read_record(p)
        old = Plan.from_json(rec) if rec is not None else None
        if old is not None and old != plan:
            if item_plan(old) != item_plan(plan) or plan.garments < old.garments:
                raise ConfigError(
                    f"{str(root)!r} holds a different plan; use another folder or the same settings "
                    f"(only the garment count may grow, from {old.garments})."
                )
            write_record(p, plan.to_json())
    else:
        write_record(p, plan.to_json())
    return root


def load_plan(root: str | Path) -> Plan:
    p = Path(root) / "plan.json"
    if not p.is_file():
        raise MissingInputError(
            f"{str(root)!r} has no plan.json; run `deepcloth synth init` or `deepcloth synth garments` first."
        )
    rec = read_record(p)
    if rec is None:
        raise InputError(f"{str(root)!r} has no readable plan.json; run `deepcloth synth garments` first.")
    return Plan.from_json(rec)


# ------------------------------------------------------------------------------------------------
# The work items


def _body():
    from deepcloth.body import BodyConfig, load_body

    return load_body(BodyConfig())  # the one rig (deepcloth.body.RIG)


def _sim_config(plan: Plan, **kw):
    from deepcloth.synth.simulate import SimConfig

    return SimConfig(
        fps=plan.fps,
        substeps=plan.substeps,
        iterations=plan.iterations,
        strain_iterations=plan.strain_iterations,
        drape_seconds=plan.drape_seconds,
        **kw,
    )


def garment_key(plan: Plan, i: int, drape_frames: int | None = None) -> str:
    """The cache key of garment i: its spec, the plan without the garment count, the sim settings."""
    return spec_hash(
        dict(
            spec=asdict(garment_spec(plan, i)),
            plan=item_plan(plan),
            drape_frames=drape_frames,
            v=FORMAT_VERSION,
            build=GARMENT_VERSION,
            sim=config_dict(_sim_config(plan)),
            rig=RIG,
        )
    )


def sequence_key(plan: Plan, i: int, j: int, garment_record: dict, frames: int | None = None) -> str:
    """The cache key of sequence j of garment i: its spec, the garment's content, the settings and
    checks (a record under another key is stale: made by other settings or code)."""
    from deepcloth.synth.simulate import CheckConfig

    g = garment_record
    return spec_hash(
        dict(
            spec=asdict(sequence_specs(plan, i)[j]),
            garment=g.get("sha256", g.get("spec_hash")),
            plan=item_plan(plan),
            frames=frames,
            v=FORMAT_VERSION,
            checks=CHECKS_VERSION,
            sim=config_dict(_sim_config(plan)),
            check_config=asdict(CheckConfig()),
            motion=dict(arm_clearance=ARM_CLEARANCE, version=MOTION_VERSION),
            rig=RIG,
        )
    )


def make_garment(root: str | Path, plan: Plan, i: int, drape_frames: int | None = None) -> dict:
    """Build and drape garment i; writes garments/gNNNNN.npz (+ .json); skips it when done."""
    from deepcloth.geometry import edge_lengths, edges
    from deepcloth.synth.garments import Landmarks, build_garment, manifold_report
    from deepcloth.synth.simulate import drape, frame_checks

    root = Path(root)
    spec = garment_spec(plan, i)
    key = garment_key(plan, i, drape_frames)
    rec_path = root / "garments" / f"{spec.name}.json"
    done = _done(rec_path, key)
    if done is not None:
        return garment_record(root, done)
    t0 = time.perf_counter()
    body = _body()
    shape = body.shape_from_dict(spec.body_shape)
    bv = body.tpose_vertices(shape)
    lm = Landmarks.from_body(body, shape)
    g = build_garment(
        spec.kind,
        spec.style,
        bv,
        body.faces,
        lm,
        target_vertices=plan.garment_vertices,
        edge_length=plan.garment_edge,
        max_vertices=plan.garment_max_vertices,
    )
    t_build = time.perf_counter() - t0
    rep = manifold_report(g.vertices, g.faces)
    cfg = _sim_config(plan)
    res = drape(g.vertices, g.faces, bv, body.faces, cfg, pinned=g.pinned, frames=drape_frames)
    rest = res.vertices[-1].astype(np.float64)
    e = edges(g.faces)
    rl = edge_lengths(g.vertices, e)
    chk = frame_checks(rest, g.faces, bv, body.faces, e, rl)
    record = dict(
        name=spec.name,
        index=i,
        kind=spec.kind,
        label=g.label,
        split=spec.split,
        style=spec.style,
        body_shape=spec.body_shape,
        spec_hash=key,
        vertices=int(len(g.vertices)),
        faces=int(len(g.faces)),
        manifold=rep,
        physical=g.physical,
        drape_checks=chk,
        build_seconds=t_build,
        drape_seconds=res.seconds,
        drape_frames=int(len(res.vertices)),
    )
    chk["top_drop"] = top_drop(g.vertices, rest)
    record["garment_checks"] = GARMENT_CHECKS_VERSION
    ok, why = garment_verdict(res.stable, res.reason, rep["manifold"], chk)
    if not ok:
        record.update(status="rejected", reason=why)
        write_record(rec_path, record)
        _log_rejected(root, record)
        return record
    names = list(STYLE_PARAMS[spec.kind])
    arrays = dict(
        kind=np.array(spec.kind),
        label=np.array(g.label),
        split=np.array(spec.split),
        style_names=np.array(names),
        style_values=np.array([spec.style[k] for k in names], dtype=np.float64),
        body_shape=np.asarray(shape, dtype=np.float64),
        body_shape_names=np.array(body.shape_labels),
        built_vertices=g.vertices.astype(np.float32),
        rest_vertices=rest.astype(np.float32),
        faces=g.faces.astype(np.int32),
        pinned=g.pinned.astype(np.int32),
        seed=np.array([plan.seed, i], np.int64),
    )
    record.update(status="accepted", sha256=write_shard(rec_path.with_suffix(".npz"), arrays))
    write_record(rec_path, record)
    return record


def simulate_spec(
    plan: Plan, spec: SequenceSpec, garment: dict, body, sim=None, checks=None, frames: int | None = None, progress=None
):
    """Simulate one sequence spec on a garment shard (``read_shard`` of garments/gNNNNN.npz): the
    plan's motion excerpt on the garment's body, retargeted, arm-cleared and blended from rest, then
    the garment over it. ``sim`` / ``checks`` default to the plan's settings; ``frames`` cuts the
    clip. Returns (motion, ``SimResult``)."""
    from deepcloth.body.motion import load_motion
    from deepcloth.synth.simulate import CheckConfig, simulate_sequence

    shape = garment["body_shape"].astype(np.float64)
    m = load_motion(
        spec.motion,
        body,
        shape,
        fps=plan.fps,
        seconds=plan.seconds,
        start_seconds=spec.start_seconds,
        blend_seconds=plan.blend_seconds,
        hold_seconds=2.0 / plan.fps,
        clearance=ARM_CLEARANCE,
        max_blend_accel=plan.max_blend_accel,
    )
    if frames is not None:
        m = m.slice(0, min(frames + 1, m.num_frames))
    out = body.forward(m.pose, shape, m.translation)
    res = simulate_sequence(
        garment["rest_vertices"].astype(np.float64),
        garment["faces"].astype(np.int64),
        garment["pinned"].astype(np.int64),
        out.vertices,
        body.faces,
        out.skinning[:, 0],
        sim or _sim_config(plan),
        checks or CheckConfig(),
        progress=progress,
        body_regions=body.regions,
    )
    return m, res


def stored_from(plan: Plan, rest_frames: int, frames: int) -> int:
    """The first simulated frame a sequence shard stores: 0 with ``plan.store_blend``, else the first
    frame where the clip plays at its own speed (the end of the rest and blend frames; the last
    frame at the latest)."""
    return 0 if plan.store_blend else int(max(0, min(int(rest_frames), frames - 1)))


def make_sequence(root: str | Path, plan: Plan, i: int, j: int, frames: int | None = None, progress=None) -> dict:
    """Simulate sequence j of garment i (which must be done); writes sequences/gNNNNN_sJJ.npz."""
    root = Path(root)
    spec = sequence_specs(plan, i)[j]
    g_rec = read_record(root / "garments" / f"g{i:05d}.json")
    if g_rec is None:
        raise InputError(f"Garment g{i:05d} has not been made yet; run `deepcloth synth garments` first.")
    g_rec = garment_record(root, g_rec)
    key = sequence_key(plan, i, j, g_rec, frames)
    rec_path = root / "sequences" / f"{spec.name}.json"
    done = _done(rec_path, key)
    if done is not None:
        return done
    record = dict(
        name=spec.name,
        garment=i,
        index=j,
        kind=g_rec["kind"],
        motion=spec.motion,
        split=spec.split,
        spec_hash=key,
        start_seconds=spec.start_seconds,
    )
    if g_rec.get("status") != "accepted":
        record.update(status="rejected", reason="garment_rejected")
        write_record(rec_path, record)
        return record
    g = read_shard(root / "garments" / f"g{i:05d}.npz")
    body = _body()
    t0 = time.perf_counter()
    m, res = simulate_spec(plan, spec, g, body, frames=frames, progress=progress)
    first = stored_from(plan, m.rest_frames, len(res.vertices))
    record.update(arm_clearance=m.meta.get("arm_clearance"))
    record.update(
        frames=int(len(res.vertices)),
        sim_seconds=res.seconds,
        build_seconds=res.build_seconds,
        wall_seconds=time.perf_counter() - t0,
        checks=res.stats,
        rest_frames=int(m.rest_frames),
        blend_seconds=float(m.meta.get("blend_seconds", plan.blend_seconds)),
        stored_frames=int(len(res.vertices)) - first,
    )
    if not res.stable:
        record.update(status="rejected", reason=res.reason)
        write_record(rec_path, record)
        _log_rejected(root, record)
        return record
    arrays = dict(
        kind=g["kind"],
        label=g["label"],
        split=np.array(spec.split),
        motion=np.array(spec.motion),
        style_names=g["style_names"],
        style_values=g["style_values"],
        body_shape=g["body_shape"],
        body_shape_names=g["body_shape_names"],
        pose=m.pose[first:].astype(np.float32),
        translation=m.translation[first:].astype(np.float32),
        fps=np.array(float(plan.fps)),
        rest_frames=np.array(int(m.rest_frames) - first),
        first_frame=np.array(first),
        garment_rest=g["rest_vertices"],
        faces=g["faces"],
        pinned=g["pinned"],
        garment_vertices=res.vertices[first:].astype(np.float32),
        seed=np.array([plan.seed, i, j], np.int64),
        bone_names=np.array(body.bone_names),
    )
    record.update(status="accepted", sha256=write_shard(rec_path.with_suffix(".npz"), arrays))
    write_record(rec_path, record)
    return record


# ------------------------------------------------------------------------------------------------
# Manifest


def current_records(root: str | Path, plan: Plan | None = None) -> tuple[dict[str, list[dict]], list[str]]:
    """The garment and sequence records of a dataset folder made under the current plan, settings and
    code (``{"garments": [...], "sequences": [...]}``), and the names of the stale ones (another key:
    made by other settings or code; they are redone by the next run and left out until then)."""
    root = Path(root)
    plan = plan or load_plan(root)
    out: dict[str, list[dict]] = {"garments": [], "sequences": []}
    stale: list[str] = []
    garments: dict[int, dict | None] = {}
    for sub in ("garments", "sequences"):
        for rp in sorted((root / sub).glob("*.json")):
            rec = read_record(rp)
            if rec is None:
                continue
            try:
                if sub == "garments":
                    current = rec.get("spec_hash") == garment_key(plan, int(rec["index"]))
                    if current:
                        rec = garment_record(root, rec)
                    garments[int(rec["index"])] = rec if current else None
                else:
                    g = garments.get(int(rec["garment"]))
                    current = g is not None and rec.get("spec_hash") == sequence_key(
                        plan, int(rec["garment"]), int(rec["index"]), g
                    )
            except (KeyError, ValueError, IndexError, TypeError):
                current = False
            if current:
                if sub == "sequences" and g.get("status") != "accepted" and rec.get("status") == "accepted":
                    rec = dict(rec, status="rejected", reason="garment_rejected")  # its garment failed a newer check
                out[sub].append(rec)
            else:
                stale.append(str(rec.get("name", rp.stem)))
    return out, stale


def build_manifest(root: str | Path) -> dict:
    """Scan the current records, write manifest.json (accepted shards with sha256) and return it."""
    root = Path(root)
    plan = load_plan(root)
    records, stale = current_records(root, plan)
    shards, rejected = [], []
    for sub, recs in records.items():
        for rec in recs:
            if rec.get("status") == "accepted":
                shards.append(shard_entry(sub, rec))
            else:
                rejected.append(dict(name=rec.get("name"), reason=rec.get("reason")))
    man = manifest_of(plan, shards, rejected, stale)
    write_record(root / "manifest.json", man)
    return man


def shard_entry(sub: str, rec: dict, **override) -> dict:
    """The manifest's entry of an accepted record of ``sub`` ("garments" or "sequences"): path,
    sha256, type, kind, split, motion, frames (stored, for a sequence; drape frames for a garment),
    garment index; ``override`` replaces fields (a cut copy's sha256 and frames)."""
    entry = dict(
        path=f"{sub}/{rec['name']}.npz",
        sha256=rec["sha256"],
        type=sub[:-1],
        kind=rec.get("kind"),
        split=rec.get("split"),
        motion=rec.get("motion"),
        frames=rec.get("stored_frames", rec.get("frames", rec.get("drape_frames"))),
        garment=rec.get("garment", rec.get("index")),
    )
    return dict(entry, **override)


def manifest_of(plan: Plan, shards: list[dict], rejected: list[dict], stale: list[str], **extra) -> dict:
    """The manifest.json of a dataset: its plan, accepted shards (path, sha256, type, kind, split,
    motion, frames, garment), the rejected and stale items and the totals."""
    return dict(
        format_version=FORMAT_VERSION,
        plan=plan.to_json(),
        **extra,
        shards=shards,
        rejected=rejected,
        stale=stale,
        totals=dict(
            garments=sum(s["type"] == "garment" for s in shards),
            sequences=sum(s["type"] == "sequence" for s in shards),
            frames=int(sum((s["frames"] or 0) for s in shards if s["type"] == "sequence")),
        ),
    )


def verify_manifest(root: str | Path) -> list[str]:
    """Paths of the shards whose content hash no longer matches the manifest."""
    root = Path(root)
    man = read_record(root / "manifest.json")
    if man is None:
        raise InputError(f"{str(root)!r} has no manifest.json.")
    return [
        s["path"]
        for s in man["shards"]
        if not (root / s["path"]).is_file() or sha256_file(root / s["path"]) != s["sha256"]
    ]


def subset_dataset(
    src: str | Path, dst: str | Path, split: str = "test", per_kind: int = 1, max_frames: int | None = None
) -> dict:
    """Copy a small fixed part of a dataset into ``dst``: the first ``per_kind`` accepted garments of
    each kind in ``split`` with their accepted sequences (each cut to its first ``max_frames``
    stored frames when given), the plan, and a manifest of what was copied with every sha256 — what
    the repository commits as its test split (``data/synth_test``). Returns the manifest."""
    import shutil

    src, dst = Path(src), Path(dst)
    plan = load_plan(src)
    records, _ = current_records(src, plan)
    chosen: dict[str, list[int]] = {}
    for rec in sorted(records["garments"], key=lambda r: int(r["index"])):
        if rec.get("status") == "accepted" and rec.get("split") == split:
            ids = chosen.setdefault(rec["kind"], [])
            if len(ids) < per_kind:
                ids.append(int(rec["index"]))
    keep = {i for ids in chosen.values() for i in ids}
    if not keep:
        raise InputError(f"{str(src)!r} has no accepted {split} garment.")
    for sub in ("garments", "sequences"):
        (dst / sub).mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "plan.json", dst / "plan.json")
    shards = []
    for rec in records["garments"] + records["sequences"]:
        gi = int(rec.get("garment", rec.get("index")))
        if gi not in keep or rec.get("status") != "accepted":
            continue
        sub = "sequences" if "garment" in rec else "garments"
        path = f"{sub}/{rec['name']}.npz"
        arrays = read_shard(src / path)
        copy = dict(rec, subset_of=rec["sha256"])
        if sub == "sequences" and max_frames is not None and len(arrays["garment_vertices"]) > max_frames:
            for k in ("garment_vertices", "pose", "translation"):
                arrays[k] = arrays[k][:max_frames]
            copy["stored_frames"] = max_frames
        copy["sha256"] = write_shard(dst / path, arrays)
        write_record(dst / sub / f"{rec['name']}.json", copy)
        shards.append(shard_entry(sub, copy, source_sha256=rec["sha256"]))
    shards.sort(key=lambda s: s["path"])
    subset = dict(source=str(src), split=split, per_kind=per_kind, max_frames=max_frames)
    man = manifest_of(plan, shards, [], [], subset=subset)
    write_record(dst / "manifest.json", man)
    return man
