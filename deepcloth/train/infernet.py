"""3DInferNet's training data and training (paper section 6, Eq. 3).

Data (:func:`build_examples`, a build artefact under ``runs/``, resumable chunk by chunk):

- **garment-space garments**: per layout family, garments drawn from the shipped ParamNet space
  around each kind's training codes (``GarmentSpace.sample``, a spread of 0.6–1.2 standard
  deviations), decoded on a random Anny shape; the code z they were drawn with is the target, their
  decode the truth. Each is posed (``synth.virtual_scan.random_pose``) and skinned a few times and
  every pose is scanned with the scanner effects of ``synth.scanned`` (partial coverage, noise,
  segmentation errors at the borders). Garment ``i`` is in ``test`` when ``i % 10 == 9``, ``val``
  when ``i % 10 == 8``: whole garments are held out, never single poses of a training garment.
- **simulated garments** (``--anim``, a motion dataset with prepared tensors, ``docs/data.md``): the
  posed frames of real cloth simulation, scanned the same way; the target is ParamNet's code of the
  garment's T-pose maps, the split the dataset's own.

Each example stores ``SAMPLES`` thinned garment points with their features (``nets.infernet``), the
body points, the target z, the kind, the body shape and the missing share; training draws
``cfg.points`` of the samples anew each epoch.

Training (:func:`train`): Adam with the shared cosine schedule, validation L1 every epoch, resumable
checkpoints, loss curves, then the weights and a model card whose metrics include the test split's
decoded surface error (both ways, area-uniform samples) against the truth garment.
"""

from __future__ import annotations

import json
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, InputError, ModelError
from deepcloth.nets import infernet as inf
from deepcloth.nets.weights import write_card
from deepcloth.synth.scanned import ScanEffects, scanned_garment
from deepcloth.train.common import (
    ScheduleConfig,
    card_footer,
    end_epoch,
    epoch_order,
    loss_figure,
    lr_at,
    names_hash,
    resume,
    save_figure,
    train_device,
)

SAMPLES = 2048
"""Garment points stored per example (training draws ``Config.points`` of them)."""
CHUNK = 20
"""Garments per stored chunk (the unit a killed build resumes from)."""
KINDS = {"body_atlas": ("upper", "pants", "jumpsuit"), "cylinder": ("skirt", "dress")}


@dataclass(frozen=True)
class DataConfig:
    """How many examples :func:`build_examples` makes."""

    garments: int = 400
    """Garment-space garments per layout family."""
    poses: int = 4
    """Poses (each scanned once) per garment."""
    anim_frames: int = 4
    """Frames taken from each simulated sequence (``--anim``)."""
    seed: int = 0


@dataclass(frozen=True)
class TrainConfig(ScheduleConfig):
    """How InferNet is trained (stored in the checkpoint and the model card)."""

    epochs: int = 25
    """Passes over the training examples (validation stops improving after ~15 on this data)."""
    batch: int = 32


def split_of(i: int) -> str:
    return "test" if i % 10 == 9 else "val" if i % 10 == 8 else "train"


def _body():
    from deepcloth.body import BodyConfig, load_body

    return load_body(BodyConfig())


def _example(body, shape, pose, translation, tpose_v, faces, posed_v, rng, cfg: inf.Config, fx: ScanEffects):
    """Scan one posed garment → (garment features (SAMPLES, 6), body points, missing share)."""
    from deepcloth.garment.encode import fitted_skinning

    skinning, bv = fitted_skinning(body, pose, shape, translation, 1.0)
    pts, missing = scanned_garment(bv, body.faces, posed_v, faces, rng, fx)
    big = inf.Config(**{**asdict(cfg), "points": SAMPLES})
    g, b = inf.make_inputs(pts, bv, skinning[0], big, rng)
    return g, b, missing


def _save_chunk(path: Path, rows: list[dict]) -> None:
    arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def build_examples(
    out: str | Path,
    layout: str,
    cfg: DataConfig = DataConfig(),
    anim: str | Path | None = None,
    effects: ScanEffects = ScanEffects(),
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Write the examples of one layout family into ``out/<layout>/`` (chunks already there are
    kept: a killed build resumes). Returns the chunk files."""
    from deepcloth.garment.encode import decode_garment, fitted_skinning
    from deepcloth.garment.skinning import garment_weights, skin
    from deepcloth.nets.space import GarmentSpace
    from deepcloth.synth.virtual_scan import random_pose, random_shape

    if layout not in KINDS:
        raise ConfigError(f"Unknown layout {layout!r}; choose body_atlas or cylinder.")
    folder = Path(out) / layout
    folder.mkdir(parents=True, exist_ok=True)
    body = _body()
    space = GarmentSpace.load(layout=layout)
    ncfg = inf.Config(layout=layout, latent=space.net.cfg.latent)
    kinds = [k for k in KINDS[layout] if k in space.kind_stats]
    n_chunks = -(-cfg.garments // CHUNK)
    anim_seqs = _anim_sequences(anim, layout) if anim else []
    total = n_chunks + (1 if anim_seqs else 0)
    files = []
    for c in range(n_chunks):
        path = folder / f"space_{c:03d}.npz"
        files.append(path)
        if path.is_file():
            if progress:
                progress(c + 1, total)
            continue
        rows = []
        for i in range(c * CHUNK, min((c + 1) * CHUNK, cfg.garments)):
            rng = np.random.default_rng([cfg.seed, i])
            kind = kinds[i % len(kinds)]
            s = space.sample(kind, 1, seed=int(rng.integers(1 << 31)), spread=float(rng.uniform(0.6, 1.2)))[0]
            z = space.to_z(s)
            shape = random_shape(body, rng)
            try:
                maps = space.decode(z[None], kind, shape, body)[0]
                tv, tf, _ = decode_garment(maps, body, shape)
            except InputError:
                continue
            tbv = body.tpose_vertices(shape)
            w = garment_weights(tv, tf, tbv, body.faces, body.skin_weights, 0.02)
            for _ in range(cfg.poses):
                pose = random_pose(body, rng)
                skinning, _ = fitted_skinning(body, pose, shape, np.zeros(3), 1.0)
                try:
                    g, b, missing = _example(
                        body, shape, pose, np.zeros(3), tv, tf, skin(tv, w, skinning), rng, ncfg, effects
                    )
                except ModelError:  # the scanner saw almost nothing of this draw
                    continue
                rows.append(
                    dict(
                        garment=g,
                        body=b,
                        z=z.astype(np.float32),
                        kind=np.array(kind),
                        shape=np.asarray(shape, np.float64),
                        missing=np.float32(missing),
                        split=np.array(split_of(i)),
                        source=np.array(f"space:{cfg.seed}:{i}"),
                    )
                )
        if rows:
            _save_chunk(path, rows)
        if progress:
            progress(c + 1, total)
    if anim_seqs:
        path = folder / "anim.npz"
        files.append(path)
        if not path.is_file():
            rows = []
            for item in anim_seqs:
                rows.extend(_anim_rows(item, body, space, ncfg, cfg, effects))
            if rows:
                _save_chunk(path, rows)
        if progress:
            progress(total, total)
    return [p for p in files if p.is_file()]


def _anim_sequences(root: str | Path, layout: str) -> list[dict]:
    """(garment tensors path, sequence path, split) of a motion dataset's prepared sequences."""
    from deepcloth.synth.prepare import PreparedSet

    root = Path(root)
    ps = PreparedSet(root) if (root / "index.json").is_file() else PreparedSet.of(root)
    garments = {e["name"]: e for e in ps.items("garments", layout=layout)}
    out = []
    for e in ps.items("sequences", layout=layout):
        g = garments.get(e["name"].rsplit("_s", 1)[0])
        if g is None:
            continue
        out.append(
            dict(
                name=e["name"],
                split=e["split"],
                kind=e["kind"],
                prepared=ps.folder / g["path"],
                sequence=ps.folder.parent.parent / e["source"],
                garment=ps.folder.parent.parent / g["source"],
            )
        )
    return out


def _anim_rows(item: dict, body, space, ncfg, cfg: DataConfig, effects: ScanEffects) -> list[dict]:
    import torch

    from deepcloth.synth.dataset import read_shard

    prep = read_shard(item["prepared"])
    seq = read_shard(item["sequence"])
    with torch.no_grad():
        t = {k: torch.from_numpy(np.asarray(prep[k], np.float32))[None] for k in ("tpose", "field", "mask")}
        z = space.net.encode(t["tpose"], t["field"], t["mask"]).double().numpy()[0]
    shape = np.asarray(seq["body_shape"], np.float64)
    faces = np.asarray(seq["faces"], np.int64)
    n = len(seq["pose"])
    first = int(seq["rest_frames"]) if "rest_frames" in seq else 0
    frames = np.linspace(min(first, n - 1), n - 1, cfg.anim_frames).round().astype(int)
    rng = np.random.default_rng([cfg.seed, 7, zlib.crc32(item["name"].encode())])
    rows = []
    for k in np.unique(frames):
        pv = np.asarray(seq["garment_vertices"][k], np.float64)
        g, b, missing = _example(
            body, shape, seq["pose"][k], seq["translation"][k], None, faces, pv, rng, ncfg, effects
        )
        rows.append(
            dict(
                garment=g,
                body=b,
                z=z.astype(np.float32),
                kind=np.array(item["kind"]),
                shape=shape,
                missing=np.float32(missing),
                split=np.array(item["split"]),
                source=np.array(f"anim:{item['name']}:{k}"),
            )
        )
    return rows


def load_examples(folder: str | Path) -> dict[str, np.ndarray]:
    """Every chunk of a layout's example folder, concatenated."""
    files = sorted(Path(folder).glob("*.npz"))
    if not files:
        raise InputError(
            f"{str(folder)!r} holds no InferNet examples; build them with `deepcloth train infernet --build`."
        )
    parts = []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            parts.append({k: z[k] for k in z.files})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _select(data: dict, split: str) -> dict:
    m = data["split"] == split
    return {k: v[m] for k, v in data.items()}


def _batch(data: dict, idx: np.ndarray, points: int, rng: np.random.Generator, device=None):
    import torch

    sub = rng.integers(0, data["garment"].shape[1], size=(len(idx), points))
    g = np.take_along_axis(data["garment"][idx], sub[..., None], axis=1)
    return (
        torch.from_numpy(g).to(device),
        torch.from_numpy(data["body"][idx]).to(device),
        torch.from_numpy(data["z"][idx]).to(device),
    )


def evaluate(net, data: dict, batch: int = 64) -> dict[str, float]:
    """Mean L1 (standardised units, Eq. 3) and mean absolute error in z of a split, with a fixed
    draw of the points."""
    import torch

    if len(data["z"]) == 0:
        return {}
    rng = np.random.default_rng(0)
    dev = next(net.parameters()).device
    losses, err = [], []
    with torch.no_grad():
        for s in range(0, len(data["z"]), batch):
            g, b, z = _batch(data, np.arange(s, min(s + batch, len(data["z"]))), net.cfg.points, rng, dev)
            losses.append(float(net.loss(g, b, z)) * len(z))
            err.append(float((net.predict(g, b) - z).abs().mean()) * len(z))
    n = len(data["z"])
    return {"loss": sum(losses) / n, "z_l1": sum(err) / n}


def decoded_errors(net, data: dict, count: int = 40) -> dict[str, float]:
    """Surface error (mm, area-uniform samples both ways) between the decode of the predicted code
    and of the true code, on the same body shape, over up to ``count`` examples of a split; and the
    same for the examples with 20–40 % of the garment missing."""
    import torch

    from deepcloth.garment.encode import decode_garment
    from deepcloth.garment.metrics import surface_error
    from deepcloth.nets.space import GarmentSpace

    space = GarmentSpace.load(layout=net.cfg.layout)
    body = _body()
    n = len(data["z"])
    idx = np.linspace(0, n - 1, min(count, n)).round().astype(int) if n else []
    rng = np.random.default_rng(0)
    rows = []
    for i in idx:
        g, b, z = _batch(data, np.array([i]), net.cfg.points, rng)
        with torch.no_grad():
            zp = net.predict(g, b).double().numpy()
        kind, shape = str(data["kind"][i]), data["shape"][i]
        try:
            mt = space.decode(z.double().numpy(), kind, shape, body)[0]
            mp = space.decode(zp, kind, shape, body)[0]
            tv, tf, _ = decode_garment(mt, body, shape)
            pv, pf, _ = decode_garment(mp, body, shape)
        except InputError:
            rows.append((float(data["missing"][i]), float("nan")))
            continue
        e = surface_error(tv, tf, pv, pf, n=8000)
        rows.append((float(data["missing"][i]), e["surface_mean"]))
    if not rows:
        return {}
    m = np.array(rows)
    ok = np.isfinite(m[:, 1])
    part = ok & (m[:, 0] >= 0.2) & (m[:, 0] <= 0.4)
    return {
        "decoded_mean_mm": float(m[ok, 1].mean()) if ok.any() else float("nan"),
        "decoded_p90_mm": float(np.percentile(m[ok, 1], 90)) if ok.any() else float("nan"),
        "decoded_partial_mean_mm": float(m[part, 1].mean()) if part.any() else float("nan"),
        "examples": int(len(rows)),
        "failed_decodes": int((~ok).sum()),
    }


def train(
    data: str | Path,
    out: str | Path,
    layout: str,
    net_cfg: inf.Config | None = None,
    cfg: TrainConfig = TrainConfig(),
    restart: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
    max_epochs: int | None = None,
    threads: int = 0,
    command: str = "",
    device: str = "auto",
    test_decodes: int = 40,
) -> dict:
    """Train (or resume) InferNet for ``layout`` on the examples in ``data/<layout>``; writes into
    ``out`` the checkpoint, history, curves and at the end ``infernet_<layout>.safetensors`` with
    its model card. Returns the card (or the progress so far)."""
    import torch

    cfg.validate()
    if threads:
        torch.set_num_threads(int(threads))
    all_data = load_examples(Path(data) / layout)
    tr, va, te = (_select(all_data, s) for s in ("train", "val", "test"))
    if len(tr["z"]) == 0:
        raise InputError(f"{str(data)!r} holds no training example of the {layout} layout.")
    net_cfg = net_cfg or inf.Config(layout=layout, latent=int(tr["z"].shape[1]))
    if net_cfg.layout != layout or net_cfg.latent != tr["z"].shape[1]:
        raise ConfigError(f"The network config is for {net_cfg.layout} (z of {net_cfg.latent}); the data is {layout}.")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    net = inf.create(net_cfg, seed=cfg.seed)
    net.set_normalisation(
        torch.from_numpy(tr["garment"][:, :256]), torch.from_numpy(tr["body"]), torch.from_numpy(tr["z"])
    )
    dev = train_device(device)
    net = net.to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sources = sorted(set(tr["source"].tolist()))
    meta = dict(training=asdict(cfg), data=names_hash(sources))
    start, history, stop = resume(out, net, opt, meta, "infernet", cfg, restart, max_epochs)
    n = len(tr["z"])
    for epoch in range(start, stop):
        t0 = time.perf_counter()
        for gr in opt.param_groups:
            gr["lr"] = lr_at(cfg, epoch)
        net.train()
        order = epoch_order(cfg, epoch, n).numpy()
        rng = np.random.default_rng([cfg.seed, epoch])
        losses = []
        for s in range(0, n, cfg.batch):
            g, b, z = _batch(tr, order[s : s + cfg.batch], net_cfg.points, rng, dev)
            loss = net.loss(g, b, z)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        net.eval()
        val = evaluate(net, va)
        rec = dict(
            epoch=epoch + 1,
            lr=lr_at(cfg, epoch),
            train_loss=float(np.mean(losses)),
            **{f"val_{k}": v for k, v in val.items()},
            seconds=round(time.perf_counter() - t0, 2),
        )
        end_epoch(
            out, rec, history, net, opt, meta, "infernet", plot_history, f"infernet {layout}", progress, cfg.epochs
        )
    if len(history) < cfg.epochs:
        return dict(epochs_done=len(history), epochs=cfg.epochs, history=history[-1:] if history else [])
    net = net.cpu().eval()
    weights = out / f"infernet_{layout}.safetensors"
    inf.save(weights, net, {"layout": layout, "epochs": str(cfg.epochs)})
    test = evaluate(net, te)
    test_dec = decoded_errors(net, te, test_decodes) if test_decodes else {}
    last = history[-1]

    def kinds(d):
        return {k: int((d["kind"] == k).sum()) for k in sorted(set(d["kind"].tolist()))}

    card = dict(
        network="infernet",
        layout=layout,
        weights=weights.name,
        config=json.loads(net_cfg.to_json()),
        parameters=int(sum(p.numel() for p in net.parameters())),
        training=asdict(cfg),
        data=dict(
            train_examples=int(n),
            val_examples=int(len(va["z"])),
            test_examples=int(len(te["z"])),
            train_kinds=kinds(tr),
            train_sources=dict(
                space=int(sum(s.startswith("space:") for s in tr["source"].tolist())),
                simulated=int(sum(s.startswith("anim:") for s in tr["source"].tolist())),
            ),
            missing_share_mean=round(float(tr["missing"].mean()), 3),
            partial_share=round(float((tr["missing"] >= 0.2).mean()), 3),
            source_names_sha256=names_hash(sources),
            paramnet=f"paramnet_{layout}.safetensors",
        ),
        metrics=dict(
            final_train_loss=last["train_loss"],
            val_loss=last.get("val_loss"),
            val_z_l1=last.get("val_z_l1"),
            test_loss=test.get("loss"),
            test_z_l1=test.get("z_l1"),
            **{f"test_{k}": v for k, v in test_dec.items()},
        ),
        **card_footer(history, command),
    )
    write_card(out / f"infernet_{layout}.json", card)
    return card


def plot_history(history: list[dict], path: Path, title: str) -> None:
    """Training and validation loss (Eq. 3, standardised units) as a PNG."""
    ep = [h["epoch"] for h in history]
    fig, a = loss_figure(1)
    a.plot(ep, [h["train_loss"] for h in history], "C0-", label="train")
    a.plot(ep, [h.get("val_loss") for h in history], "C0--", label="val")
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_ylabel("L1 of z (standardised)")
    a.legend(fontsize=8)
    a.set_title(title)
    save_figure(fig, path)
