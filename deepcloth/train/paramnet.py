"""Training ParamNet on a prepared dataset's T-pose garments (paper section 5, Eq. 2).

``train(data, out, layout, ...)`` trains one layout family's network on the ``train`` split, checks it
on the ``val`` split every epoch, writes a resumable checkpoint after every epoch (a killed run goes
on from the last finished epoch, with the same shuffles: each epoch's order comes from the seed and
the epoch number), saves the loss curves as PNG, and at the end fits the PCA space on the training
codes and writes the weights file plus its model card. The test split is never read here.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, InputError
from deepcloth.nets import paramnet as pn
from deepcloth.nets.weights import write_card
from deepcloth.train.common import (
    CHECKPOINT,
    ScheduleConfig,
    end_epoch,
    epoch_order,
    hardware_line,
    loss_figure,
    lr_at,
    names_hash,
    resume,
    save_figure,
    train_device,
)

MIN_DIRECTION_R2 = 0.5
"""A style direction becomes a named edit when it predicts its parameter on the validation garments
with at least this r²."""


@dataclass(frozen=True)
class TrainConfig(ScheduleConfig):
    """How ParamNet is trained (stored in the checkpoint and the model card)."""

    epochs: int = 120
    """Passes over the training garments."""
    batch: int = 16
    """Garments per optimiser step."""
    pca_dims: int = 32
    """Components n of the PCA space."""

    def validate(self) -> None:
        super().validate()
        if self.pca_dims < 1:
            raise ConfigError("Training needs ≥ 1 PCA dimension.")


@dataclass
class GarmentSet:
    """One split's garments of one layout family, in memory."""

    names: list[str]
    kinds: list[str]
    tpose: object
    """(M, C, R, R) float32 tensor (metres)."""
    field: object
    """(M, 1, R, R)."""
    mask: object
    """(M, 1, R, R) 0/1."""
    style_names: list[list[str]]
    style_values: list[np.ndarray]
    body_shape: np.ndarray
    """(M, S) body shape of each garment."""
    sources: list[str]
    """Path of each garment's source shard, relative to the dataset folder."""

    def __len__(self) -> int:
        return len(self.names)


def load_garments(folder, split: str, layout: str) -> GarmentSet:
    """The garments of ``split`` and ``layout`` of a prepared folder (``synth.prepare.PreparedSet``)."""
    import torch

    from deepcloth.synth.prepare import PreparedSet

    ps = folder if isinstance(folder, PreparedSet) else PreparedSet(folder)
    items = ps.items("garments", split=split, layout=layout)
    rows = [ps.load(e) for e in items]
    if not rows:
        return GarmentSet([], [], None, None, None, [], [], np.zeros((0, 0)), [])
    return GarmentSet(
        names=[e["name"] for e in items],
        kinds=[str(r["kind"]) for r in rows],
        tpose=torch.stack([r["tpose"].float() for r in rows]),
        field=torch.stack([r["field"].float() for r in rows]),
        mask=torch.stack([r["mask"].float() for r in rows]),
        style_names=[[str(s) for s in r["style_names"]] for r in rows],
        style_values=[np.asarray(r["style_values"], dtype=np.float64) for r in rows],
        body_shape=np.stack([np.asarray(r["body_shape"], dtype=np.float64) for r in rows]),
        sources=[e["source"] for e in items],
    )


def evaluate_loss(net, data: GarmentSet, valid=None, batch: int = 32) -> dict[str, float]:
    """Mean losses over a set and the mask IoU of ``field > 0`` (on the layout's ``valid`` texels)."""
    import torch

    if not len(data):
        return {}
    tot = dict(loss=0.0, map=0.0, field=0.0)
    inter = union = 0.0
    ious = []
    with torch.no_grad():
        for s in range(0, len(data), batch):
            dev = next(net.parameters()).device
            t, f, m = (x[s : s + batch].to(dev) for x in (data.tpose, data.field, data.mask))
            loss, lm, lf = net.loss(t, f, m)
            k = len(t)
            tot["loss"] += float(loss) * k
            tot["map"] += float(lm) * k
            tot["field"] += float(lf) * k
            _, pf = net.decode(net.encode(t, f, m))
            pred = pf > 0
            gt = m > 0.5
            if valid is not None:
                pred = pred & valid
            i = (pred & gt).flatten(1).sum(1).double()
            u = (pred | gt).flatten(1).sum(1).double().clamp_min(1)
            ious.extend((i / u).tolist())
            inter += float(i.sum())
            union += float(u.sum())
    out = {k: v / len(data) for k, v in tot.items()}
    out["iou"] = float(np.mean(ious))
    out["iou_min"] = float(np.min(ious))
    return out


def valid_texels(layout: str, resolution: int, body=None, representation=None):
    """(1, 1, R, R) bool tensor: texels a garment of ``layout`` can cover."""
    import torch

    from deepcloth.garment.config import DEFAULT_REPRESENTATION
    from deepcloth.garment.maps import make_layout
    from deepcloth.garment.types import GarmentType

    rep = representation or DEFAULT_REPRESENTATION
    gt = GarmentType.PANTS if layout == "body_atlas" else GarmentType.SKIRT
    lo = make_layout(layout, body, y0=rep.y0(gt), drop_max=rep.drop_max, normal_smoothing=rep.normal_smoothing)
    return torch.from_numpy(np.asarray(lo.rasterize(resolution).valid, dtype=bool))[None, None]


# --------------------------------------------------------------------------- checkpoints


def plot_history(history: list[dict], path: Path, title: str) -> None:
    """Loss curves (train and validation, map and field terms) and the validation IoU as a PNG."""
    ep = [h["epoch"] for h in history]
    fig, (a, b) = loss_figure(2)
    for key, style in (("train_map", "C0-"), ("train_field", "C1-"), ("val_map", "C0--"), ("val_field", "C1--")):
        ys = [h.get(key) for h in history]
        if any(y is not None for y in ys):
            a.plot(ep, ys, style, label=key.replace("_", " "))
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_ylabel("L1 (normalised)")
    a.legend(fontsize=8)
    a.set_title(title)
    ious = [h.get("val_iou") for h in history]
    if any(v is not None for v in ious):
        b.plot(ep, ious, "C2-", label="val mask IoU")
        b.plot(ep, [h.get("val_iou_min") for h in history], "C2:", label="worst val garment")
        b.set_ylim(max(0.0, min(v for v in ious if v is not None) - 0.05), 1.0)
        b.legend(fontsize=8)
    b.set_xlabel("epoch")
    save_figure(fig, path)


# --------------------------------------------------------------------------- the run


def latents(net, data: GarmentSet, batch: int = 32) -> np.ndarray:
    import torch

    out = []
    with torch.no_grad():
        for s in range(0, len(data), batch):
            out.append(net.encode(data.tpose[s : s + batch], data.field[s : s + batch], data.mask[s : s + batch]))
    return torch.cat(out).double().numpy()


def train(
    data: str | Path,
    out: str | Path,
    layout: str,
    net_cfg: pn.Config | None = None,
    cfg: TrainConfig = TrainConfig(),
    restart: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
    max_epochs: int | None = None,
    threads: int = 0,
    command: str = "",
) -> dict:
    """Train (or resume) ParamNet for ``layout`` on the prepared folder ``data``; writes into ``out``
    the checkpoint, history, loss curves and, once every epoch is done, ``paramnet_<layout>.safetensors``
    with its PCA space and the model card ``paramnet_<layout>.json``. ``max_epochs`` stops after that
    many epochs of this call (the checkpoint resumes). Returns the model card (or the progress so far)."""
    import torch

    from deepcloth.synth.prepare import PreparedSet

    cfg.validate()
    if threads:
        torch.set_num_threads(int(threads))
    ps = PreparedSet(data)
    res = int(ps.config.resolution)
    net_cfg = net_cfg or pn.Config(layout=layout, resolution=res)
    if net_cfg.layout != layout or net_cfg.resolution != res:
        raise ConfigError(
            f"The network config is for {net_cfg.layout} at R{net_cfg.resolution}, the data is {layout} at R{res}."
        )
    tr = load_garments(ps, "train", layout)
    va = load_garments(ps, "val", layout)
    if len(tr) < 2:
        raise InputError(
            f"{str(data)!r} holds {len(tr)} training garment(s) of the {layout} layout; ParamNet needs at least 2."
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ck_path = out / CHECKPOINT
    data_hash = ps.index.get("key"), sorted(tr.names), sorted(va.names)
    meta = dict(train=asdict(cfg), data=list(data_hash))

    net = pn.create(net_cfg, seed=cfg.seed)
    net.set_normalisation(tr.tpose, tr.field, tr.mask)
    dev = train_device()
    net.to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, history, stop = resume(out, net, opt, meta, "paramnet", cfg, restart, max_epochs)
    if history and progress is not None:
        progress(start, cfg.epochs, history[-1])
    valid = valid_texels(layout, res, _body(), ps.config)
    for epoch in range(start, stop):
        t0 = time.perf_counter()
        net.train()
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, epoch)
        order = epoch_order(cfg, epoch, len(tr))
        sums = np.zeros(3)
        for s in range(0, len(tr), cfg.batch):
            idx = order[s : s + cfg.batch]
            loss, lm, lf = net.loss(tr.tpose[idx].to(dev), tr.field[idx].to(dev), tr.mask[idx].to(dev))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sums += np.array([float(loss.detach()), float(lm.detach()), float(lf.detach())]) * len(idx)
        net.eval()
        v = evaluate_loss(net, va, valid.to(dev))
        rec = dict(
            epoch=epoch + 1,
            lr=lr_at(cfg, epoch),
            train_loss=sums[0] / len(tr),
            train_map=sums[1] / len(tr),
            train_field=sums[2] / len(tr),
            **{f"val_{k}": x for k, x in v.items()},
            seconds=time.perf_counter() - t0,
        )
        end_epoch(
            out, rec, history, net, opt, meta, "paramnet", plot_history, f"ParamNet {layout}", progress, cfg.epochs
        )
    done = len(history) >= cfg.epochs
    if not done:
        return dict(epochs_done=len(history), epochs=cfg.epochs, checkpoint=str(ck_path))
    net.cpu().eval()
    from deepcloth.nets.pca import PcaSpace
    from deepcloth.nets.space import direction_r2, direction_tensors, fit_directions, kind_stats

    pca = PcaSpace.fit(latents(net, tr), cfg.pca_dims)
    s_train = pca.to_s(latents(net, tr))
    styles = [dict(zip(n, v.tolist())) for n, v in zip(tr.style_names, tr.style_values)]
    directions = fit_directions(s_train, tr.kinds, styles)
    val_r2 = {}
    if len(va):
        val_styles = [dict(zip(n, v.tolist())) for n, v in zip(va.style_names, va.style_values)]
        val_r2 = direction_r2(directions, pca.to_s(latents(net, va)), va.kinds, val_styles)
    # a direction is offered as a named edit only where it predicts its parameter on garments it was
    # not fitted on: the space holds that parameter (a sleeve's length) and not only noise (a neckline
    # a few texels deep)
    offered = {
        k: {p: d for p, d in v.items() if not val_r2 or val_r2.get(k, {}).get(p, -1.0) >= MIN_DIRECTION_R2}
        for k, v in directions.items()
    }
    d_tensors, d_summary = direction_tensors({k: v for k, v in offered.items() if v})
    weights = out / f"paramnet_{layout}.safetensors"
    pn.save(
        weights,
        net,
        pca,
        metadata={"directions": d_summary, "kind_stats": kind_stats(s_train, tr.kinds)},
        extra=d_tensors,
    )
    from deepcloth.train.probe import StyleProbe, features

    # the probe reads maps as the network writes them (distance along the texel's ray); the net is on the CPU here
    with torch.no_grad():
        tr_map, va_map = (net.ray_distance(d.tpose) for d in (tr, va))
    probe = StyleProbe.fit(
        features(tr_map, tr.field, tr.mask),
        tr.kinds,
        styles,
        features(va_map, va.field, va.mask) if len(va) else np.zeros((0, 1)),
        va.kinds,
        [dict(zip(n, v.tolist())) for n, v in zip(va.style_names, va.style_values)],
    )
    probe.save(out / f"probe_{layout}.safetensors")
    last = history[-1]
    card = dict(
        network="paramnet",
        layout=layout,
        weights=weights.name,
        config=json.loads(net_cfg.to_json()),
        parameters=pn.parameter_count(net),
        training=asdict(cfg),
        data=dict(
            prepared_key=ps.index.get("key"),
            representation=ps.index.get("representation"),
            train_garments=len(tr),
            val_garments=len(va),
            train_kinds={k: tr.kinds.count(k) for k in sorted(set(tr.kinds))},
            garment_names_sha256=names_hash(tr.names + ["|"] + va.names),
        ),
        metrics=dict(
            final_train_loss=last["train_loss"],
            final_val_loss=last.get("val_loss"),
            val_map_l1=last.get("val_map"),
            val_field_l1=last.get("val_field"),
            val_iou=last.get("val_iou"),
            val_iou_min=last.get("val_iou_min"),
            pca_explained=float(np.sum(pca.explained)),
        ),
        directions={
            k: {
                p: dict(
                    train_r2=round(r2, 4),
                    val_r2=round(val_r2.get(k, {}).get(p, float("nan")), 4),
                    offered=p in offered.get(k, {}),
                )
                for p, (_, _, r2) in v.items()
            }
            for k, v in directions.items()
        },
        wall_seconds=round(sum(h["seconds"] for h in history), 1),
        style_probe=dict(
            file=f"probe_{layout}.safetensors",
            val_r2={k: {n: round(v, 4) for n, v in p["r2"].items()} for k, p in probe.kinds.items()},
        ),
        hardware=hardware_line(),
        command=command,
    )
    write_card(out / f"paramnet_{layout}.json", card)
    return card


def _body():
    from deepcloth.body import BodyConfig, load_body

    return load_body(BodyConfig())
