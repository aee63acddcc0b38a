"""Training AnimNet (paper section 7, Eq. 4) and its PointNet baseline on prepared sequences.

``load_sequences`` turns a prepared folder's sequences of one layout family into what both networks
read: the garment's maps decoded into their one fixed mesh and skinned over the sequence's motion
(``garment.animation.skin_maps``), the simulated shift maps, and the simulated frames decoded onto
that mesh (the ground truth every method is measured against, so all of them share one set of
vertices). The derived arrays are cached beside the prepared tensors (``animnet/<sequence>.npz``,
keyed by the prepared file's sha256).

``train(...)`` trains one network ('animnet' or 'pointnet') on the ``train`` split with the same
schedule for both (Adam, cosine learning rate, a fixed number of epochs over the training frames),
checks it on ``val`` every epoch, writes a resumable checkpoint after every epoch, the history and
loss curves, and at the end the weights with a model card. The test split is never read here.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, InputError
from deepcloth.nets import animnet as an
from deepcloth.nets.weights import write_card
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

DERIVED_VERSION = 1
"""Bumped when what ``derive_sequence`` caches changes meaning."""


@dataclass(frozen=True)
class TrainConfig(ScheduleConfig):
    """How AnimNet and PointNet are trained (stored in the checkpoint and the model card): the same
    schedule for both."""

    epochs: int = 20
    """Passes over the training frames."""
    batch: int = 8
    """Frames per optimiser step."""


@dataclass
class Sequence:
    """One prepared sequence with what the networks and the evaluation read (numpy, metres)."""

    name: str
    kind: str
    split: str
    motion: str
    fps: float
    maps: object
    """The garment's ``GarmentMaps`` (decode the predicted shift maps with them)."""
    shape: np.ndarray
    pose: np.ndarray
    translation: np.ndarray
    tpose: np.ndarray
    """(C, R, R) T-pose map."""
    field: np.ndarray
    mask: np.ndarray
    body: np.ndarray
    """(T, 6, R, R) posed body maps."""
    root: np.ndarray
    shift: np.ndarray
    """(T, 3, R, R) simulated shift maps."""
    skinned_shift: np.ndarray
    """(T, 3, R, R) the skinned garment's shift maps."""
    faces: np.ndarray
    tpose_vertices: np.ndarray
    skinned: np.ndarray
    """(T, N, 3) the decoded garment skinned (no collision resolving)."""
    truth: np.ndarray
    """(T, N, 3) the simulated frames decoded onto the same mesh (the ground truth)."""
    body_vertices: np.ndarray
    """(T, V, 3) the posed body."""
    inputs: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return int(self.shift.shape[0])

    def animnet_inputs(self, dynamics: int) -> np.ndarray:
        key = ("animnet", int(dynamics))
        if key not in self.inputs:
            self.inputs[key] = an.sequence_inputs(
                self.tpose, self.field, self.mask, self.body, self.root, self.skinned_shift, self.fps, dynamics
            )
        return self.inputs[key]

    def pointnet_inputs(self, cfg: an.PointNetConfig) -> tuple[np.ndarray, np.ndarray]:
        key = ("pointnet", int(cfg.dynamics), int(cfg.body_points))
        if key not in self.inputs:
            self.inputs[key] = an.pointnet_inputs(
                self.body_vertices, self.root, self.skinned, self.tpose_vertices, self.fps, cfg
            )
        return self.inputs[key]


def garment_maps_of(garment: dict, representation, body):
    """The ``GarmentMaps`` of a prepared garment file (its exact mask; no correspondence)."""
    from deepcloth.garment.maps import GarmentMaps
    from deepcloth.garment.tensors import tensors_to_maps

    tp = np.asarray(garment["tpose"], dtype=np.float64)
    fd = np.asarray(garment["field"], dtype=np.float64)
    m = tensors_to_maps(
        tp[None],
        fd[None],
        kind=str(garment["kind"]),
        shape=np.asarray(garment["body_shape"], dtype=np.float64),
        body=body,
        config=representation,
    )[0]
    mask = np.asarray(garment["mask"][0]) > 0.5
    return GarmentMaps(**{**m.__dict__, "mask": mask, "tpose": np.where(mask[..., None], np.moveaxis(tp, 0, -1), 0.0)})


def derive_sequence(maps, seq: dict, body) -> dict[str, np.ndarray]:
    """The skinned garment and the decoded ground truth of one prepared sequence."""
    from deepcloth.garment.animation import skin_maps
    from deepcloth.garment.mesh_from_map import maps_to_arrays
    from deepcloth.garment.tensors import shift_to_tensor, tensor_to_shift

    shape = np.asarray(maps.shape, dtype=np.float64)
    pose = np.asarray(seq["pose"], dtype=np.float64)
    trans = np.asarray(seq["translation"], dtype=np.float64)
    sk = skin_maps(maps, body, shape, pose, trans)
    faces, truth, _ = maps_to_arrays(maps, body, shape, pose, trans, shift=tensor_to_shift(seq["shift"]))
    if truth.shape[1] != len(sk.tpose_vertices):
        raise InputError("The decoded ground truth and the skinned garment have different vertex counts.")
    return dict(
        skinned_shift=shift_to_tensor(sk.skinned_shift).numpy(),
        faces=sk.faces.astype(np.int64),
        tpose_vertices=sk.tpose_vertices.astype(np.float32),
        skinned=sk.skinned.astype(np.float32),
        truth=truth.astype(np.float32),
        body_vertices=sk.body_vertices.astype(np.float32),
    )


def _same_topology(derived: dict, maps, body) -> bool:
    """The cached arrays were decoded by today's decoder: the garment's maps give the same
    triangles now (the decoder's topology changes with its code, e.g. the hem strip of 2026-12-22,
    while the shards' hashes stay the same)."""
    from deepcloth.garment.mesh_from_map import maps_to_arrays

    faces = maps_to_arrays(maps, body)[0]
    cached = np.asarray(derived.get("faces"))
    return cached.shape == faces.shape and np.array_equal(cached, faces)


def load_sequences(
    ps,
    split: str,
    layout: str,
    body=None,
    progress: Callable[[str], None] | None = None,
    limit: int | None = None,
) -> list[Sequence]:
    """The sequences of ``split`` and ``layout`` of the prepared set ``ps`` (a ``PreparedSet``)."""
    from deepcloth.synth.dataset import read_shard, write_shard

    body = body or _body()
    garments = {e["garment"]: e for e in ps.items("garments", layout=layout)}
    out: list[Sequence] = []
    entries = ps.items("sequences", split=split, layout=layout)
    for e in entries[: limit or None]:
        g = garments.get(e["garment"])
        if g is None:
            raise InputError(f"The prepared set lists the sequence {e['name']} without its garment.")
        gdata = read_shard(ps.folder / g["path"])
        sdata = read_shard(ps.folder / e["path"])
        maps = garment_maps_of(gdata, ps.config, body)
        cache = ps.folder / "animnet" / f"{e['name']}.npz"
        key = hashlib.sha256(f"{e['sha256']}:{g['sha256']}:{DERIVED_VERSION}".encode()).hexdigest()[:16]
        derived = None
        if cache.is_file():
            try:
                derived = read_shard(cache)
                if str(derived.get("key")) != key or not _same_topology(derived, maps, body):
                    derived = None
            except (InputError, OSError, ValueError):
                derived = None
        if derived is None:
            derived = derive_sequence(maps, sdata, body)
            write_shard(cache, {**derived, "key": np.array(key)})
        out.append(
            Sequence(
                name=e["name"],
                kind=str(e["kind"]),
                split=split,
                motion=str(e.get("motion")),
                fps=float(sdata["fps"]),
                maps=maps,
                shape=np.asarray(maps.shape, dtype=np.float64),
                pose=np.asarray(sdata["pose"], dtype=np.float64),
                translation=np.asarray(sdata["translation"], dtype=np.float64),
                tpose=np.asarray(gdata["tpose"], dtype=np.float32),
                field=np.asarray(gdata["field"], dtype=np.float32),
                mask=np.asarray(gdata["mask"], dtype=np.float32),
                body=np.asarray(sdata["body"], dtype=np.float32),
                root=np.asarray(sdata["root"], dtype=np.float32),
                shift=np.asarray(sdata["shift"], dtype=np.float32),
                skinned_shift=np.asarray(derived["skinned_shift"], dtype=np.float32),
                faces=np.asarray(derived["faces"], dtype=np.int64),
                tpose_vertices=np.asarray(derived["tpose_vertices"], dtype=np.float64),
                skinned=np.asarray(derived["skinned"], dtype=np.float64),
                truth=np.asarray(derived["truth"], dtype=np.float64),
                body_vertices=np.asarray(derived["body_vertices"], dtype=np.float64),
            )
        )
        if progress is not None:
            progress(e["name"])
    return out


# --------------------------------------------------------------------------- batches


def _frame_index(seqs: list[Sequence]) -> np.ndarray:
    return np.array([(i, k) for i, s in enumerate(seqs) for k in range(s.frames)], dtype=np.int64).reshape(-1, 2)


def _device(net):
    return next(net.parameters()).device


def animnet_batch(seqs: list[Sequence], picks: np.ndarray, dynamics: int, device=None):
    import torch

    x = np.stack([seqs[i].animnet_inputs(dynamics)[k] for i, k in picks])
    y = np.stack([seqs[i].shift[k] for i, k in picks])
    return torch.from_numpy(x).to(device), torch.from_numpy(y).to(device)


def pointnet_batch(seq: Sequence, frames: np.ndarray, cfg: an.PointNetConfig, device=None):
    import torch

    b, v = seq.pointnet_inputs(cfg)
    target = (seq.truth[frames] - seq.root[frames][:, None].astype(np.float64)).astype(np.float32)
    return tuple(torch.from_numpy(a).to(device) for a in (b[frames], v[frames], target))


def predict_sequence(net, seq: Sequence, batch: int = 16, predictor=None) -> np.ndarray:
    """(T, N, 3) the network's garment over the sequence (world, metres; before collision resolving);
    ``predictor`` (an ``animnet.Predictor`` of ``net``) runs AnimNet's forward pass."""
    import torch

    from deepcloth.garment.mesh_from_map import maps_to_arrays
    from deepcloth.garment.tensors import tensor_to_shift

    out = []
    with torch.inference_mode():
        if an.network_name(net) == "pointnet":
            for s in range(0, seq.frames, batch):
                fr = np.arange(s, min(s + batch, seq.frames))
                b, v, _ = pointnet_batch(seq, fr, net.cfg, _device(net))
                out.append(net.predict(b, v).double().cpu().numpy() + seq.root[fr][:, None])
            return np.concatenate(out)
        x = seq.animnet_inputs(net.cfg.dynamics)
        for s in range(0, seq.frames, batch):
            if predictor is not None:
                out.append(predictor(x[s : s + batch]))
            else:
                out.append(net.predict(torch.from_numpy(x[s : s + batch]).to(_device(net))).cpu().numpy())
    shift = tensor_to_shift(np.concatenate(out))
    _, v, _ = maps_to_arrays(
        seq.maps, _body(), seq.shape, seq.pose, seq.translation, shift=shift, body_vertices=seq.body_vertices
    )
    return v


def evaluate_loss(net, seqs: list[Sequence], batch: int = 16) -> dict[str, float]:
    """Validation figures: the loss and the mean vertex error (mm, before collision resolving)
    against the decoded simulation, and the same for plain skinning."""
    import torch

    if not seqs:
        return {}
    losses, errs, lbs = [], [], []
    with torch.inference_mode():
        for seq in seqs:
            if an.network_name(net) == "pointnet":
                for s in range(0, seq.frames, batch):
                    fr = np.arange(s, min(s + batch, seq.frames))
                    losses.append(float(net.loss(*pointnet_batch(seq, fr, net.cfg, _device(net)))))
            else:
                idx = np.array([(0, k) for k in range(seq.frames)])
                for s in range(0, len(idx), batch):
                    x, y = animnet_batch([seq], idx[s : s + batch], net.cfg.dynamics, _device(net))
                    losses.append(float(net.loss(x, y)))
            v = predict_sequence(net, seq, batch)
            errs.append(np.linalg.norm(v - seq.truth, axis=-1).mean())
            lbs.append(np.linalg.norm(seq.skinned - seq.truth, axis=-1).mean())
    return dict(loss=float(np.mean(losses)), vertex_mm=1e3 * float(np.mean(errs)), lbs_mm=1e3 * float(np.mean(lbs)))


def _body():
    from deepcloth.body import BodyConfig, load_body

    return load_body(BodyConfig())


# --------------------------------------------------------------------------- the run


def train(
    data: str | Path,
    out: str | Path,
    layout: str,
    network: str = "animnet",
    net_cfg=None,
    cfg: TrainConfig = TrainConfig(),
    restart: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
    max_epochs: int | None = None,
    threads: int = 0,
    command: str = "",
    device: str = "auto",
    sequences: tuple[list[Sequence], list[Sequence]] | None = None,
) -> dict:
    """Train (or resume) ``network`` ('animnet' or 'pointnet') for ``layout`` on the prepared folder
    ``data``; writes into ``out`` the checkpoint, history, loss curves and, once every epoch is done,
    ``<network>_<layout>.safetensors`` and its model card ``<network>_<layout>.json``. ``max_epochs``
    stops after that many epochs of this call (the checkpoint resumes). ``device`` 'auto' trains on
    CUDA when torch sees a GPU, else on the CPU. ``sequences`` passes the loaded (train, val)
    sequences in. Returns the model card (or the progress so far)."""
    import torch

    from deepcloth.synth.prepare import PreparedSet

    cfg.validate()
    if network not in an.NETWORKS:
        raise ConfigError(f"Unknown network {network!r}; choose animnet or pointnet.")
    if threads:
        torch.set_num_threads(int(threads))
    ps = PreparedSet(data)
    res = int(ps.config.resolution)
    if net_cfg is None:
        net_cfg = an.Config(layout=layout, resolution=res) if network == "animnet" else an.PointNetConfig(layout=layout)
    if net_cfg.layout != layout or getattr(net_cfg, "resolution", res) != res:
        raise ConfigError(f"The network config is for {net_cfg.layout}, the data is {layout} at R{res}.")
    tr, va = sequences or (load_sequences(ps, "train", layout), load_sequences(ps, "val", layout))
    if not tr:
        raise InputError(f"{str(data)!r} holds no training sequence of the {layout} layout.")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    net = an.create(net_cfg, seed=cfg.seed)
    frames = _frame_index(tr)
    # normalisation from (up to) 256 training frames spread over the set
    pick = frames[np.linspace(0, len(frames) - 1, min(256, len(frames))).round().astype(int)]
    if network == "animnet":
        x, y = animnet_batch(tr, pick, net_cfg.dynamics)
        net.set_normalisation(x, y, net.mask_of(x))
    else:
        bs, vs, rs = [], [], []
        for i, k in pick[:: max(1, len(pick) // 64)]:
            b, v, t = pointnet_batch(tr[i], np.array([k]), net_cfg)
            bs.append(b), vs.append(v), rs.append(t - v[..., :3])
        net.set_normalisation(torch.cat(bs), torch.cat(vs, dim=1), torch.cat(rs, dim=1))
    dev = train_device(device)
    net = net.to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    meta = dict(training=asdict(cfg), data=names_hash([s.name for s in tr]))
    start, history, stop = resume(out, net, opt, meta, network, cfg, restart, max_epochs)
    for epoch in range(start, stop):
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, epoch)
        net.train()
        order = epoch_order(cfg, epoch, len(frames)).numpy()
        losses = []
        if network == "animnet":
            for s in range(0, len(order), cfg.batch):
                x, y = animnet_batch(tr, frames[order[s : s + cfg.batch]], net_cfg.dynamics, dev)
                loss = net.loss(x, y)
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.item())
        else:  # the same frames in the same order, grouped by sequence (a batch shares one garment)
            picks = frames[order]
            for s in range(0, len(picks), cfg.batch):
                chunk = picks[s : s + cfg.batch]
                for i in np.unique(chunk[:, 0]):
                    loss = net.loss(*pointnet_batch(tr[i], chunk[chunk[:, 0] == i, 1], net_cfg, dev))
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    losses.append(loss.item())
        net.eval()
        val = evaluate_loss(net, va)
        rec = dict(
            epoch=epoch + 1,
            lr=lr_at(cfg, epoch),
            train_loss=float(np.mean(losses)),
            **{f"val_{k}": v for k, v in val.items()},
            seconds=round(time.perf_counter() - t0, 2),
        )
        end_epoch(out, rec, history, net, opt, meta, network, plot_history, f"{network} {layout}", progress, cfg.epochs)
    if len(history) < cfg.epochs:
        return dict(epochs_done=len(history), epochs=cfg.epochs, history=history[-1:] if history else [])
    net.eval()
    weights = out / f"{network}_{layout}.safetensors"
    last = history[-1]
    an.save(weights, net, {"layout": layout, "epochs": str(cfg.epochs)})
    card = dict(
        network=network,
        layout=layout,
        weights=weights.name,
        config=json.loads(net_cfg.to_json()),
        parameters=an.parameter_count(net),
        training=asdict(cfg),
        data=dict(
            prepared_key=ps.index.get("key"),
            representation=ps.index.get("representation"),
            train_sequences=len(tr),
            train_frames=int(len(frames)),
            val_sequences=len(va),
            train_kinds={k: sum(s.kind == k for s in tr) for k in sorted({s.kind for s in tr})},
            train_motions=sorted({s.motion for s in tr}),
            sequence_names_sha256=names_hash([s.name for s in tr] + ["|"] + [s.name for s in va]),
        ),
        metrics=dict(
            final_train_loss=last["train_loss"],
            val_loss=last.get("val_loss"),
            val_vertex_error_mm=last.get("val_vertex_mm"),
            val_lbs_vertex_error_mm=last.get("val_lbs_mm"),
        ),
        **card_footer(history, command),
    )
    write_card(out / f"{network}_{layout}.json", card)
    return card


def plot_history(history: list[dict], path: Path, title: str) -> None:
    """Training and validation loss and the validation vertex error (against skinning) as a PNG."""
    ep = [h["epoch"] for h in history]
    fig, (a, b) = loss_figure(2)
    a.plot(ep, [h["train_loss"] for h in history], "C0-", label="train")
    if any("val_loss" in h for h in history):
        a.plot(ep, [h.get("val_loss") for h in history], "C0--", label="val")
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_ylabel("masked L1 (normalised)")
    a.legend(fontsize=8)
    a.set_title(title)
    if any("val_vertex_mm" in h for h in history):
        b.plot(ep, [h.get("val_vertex_mm") for h in history], "C2-", label="val vertex error")
        b.plot(ep, [h.get("val_lbs_mm") for h in history], "C3:", label="skinning")
        b.set_ylabel("mm")
        b.legend(fontsize=8)
    b.set_xlabel("epoch")
    save_figure(fig, path)
