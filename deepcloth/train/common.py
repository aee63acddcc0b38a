"""What the training loops share: the schedule (epochs, batch, Adam with a cosine learning rate),
each epoch's seeded shuffle, resumable checkpoints (network + Adam state + history in one
safetensors file), and the model card's data hash and hardware line."""

from __future__ import annotations

import json
import math
import platform
from dataclasses import dataclass
from pathlib import Path

from deepcloth.errors import ConfigError
from deepcloth.nets.weights import load_tensors, read_metadata, save_tensors

CHECKPOINT = "checkpoint.safetensors"
HISTORY = "history.json"
CURVES = "loss.png"
"""What every training folder holds while it trains (the weights and card come at the end)."""


@dataclass(frozen=True)
class ScheduleConfig:
    """The optimiser schedule every network trains with (stored in its checkpoint and model card)."""

    epochs: int = 20
    """Passes over the training set."""
    batch: int = 8
    """Items per optimiser step."""
    lr: float = 1e-3
    """Adam's learning rate at the start; it follows a cosine down to ``lr_final``."""
    lr_final: float = 2e-5
    """Learning rate of the last epoch."""
    weight_decay: float = 0.0
    """Adam's (decoupled) weight decay."""
    seed: int = 0
    """Initial weights and every epoch's shuffle."""

    def validate(self) -> None:
        if self.epochs < 1 or self.batch < 1 or not self.lr > 0 or self.lr_final < 0:
            raise ConfigError("Training needs ≥ 1 epoch, a batch ≥ 1, lr > 0 and lr_final ≥ 0.")


def lr_at(cfg: ScheduleConfig, epoch: int) -> float:
    """Cosine schedule from ``lr`` (epoch 0) to ``lr_final`` (the last epoch)."""
    t = epoch / max(cfg.epochs - 1, 1)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1.0 + math.cos(math.pi * t))


def epoch_order(cfg, epoch: int, n: int):
    """The shuffle of epoch ``epoch`` (from the seed and the epoch number: a resumed run repeats it)."""
    import torch

    g = torch.Generator().manual_seed(int(cfg.seed) * 100_003 + int(epoch))
    return torch.randperm(n, generator=g)


def _optimizer_tensors(opt) -> tuple[dict, str]:
    sd = opt.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"opt.{idx}.{k}"] = v if hasattr(v, "shape") else __import__("torch").tensor(v)
    return tensors, json.dumps(sd["param_groups"])


def _restore_optimizer(opt, tensors: dict, groups: str) -> None:
    state: dict[int, dict] = {}
    for name, v in tensors.items():
        _, idx, k = name.split(".", 2)
        state.setdefault(int(idx), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": json.loads(groups)})


def save_checkpoint(path: Path, net, opt, epoch: int, history: list, meta: dict, network: str = "paramnet") -> None:
    """Network, Adam state, epochs done and history as one safetensors file."""
    t_opt, groups = _optimizer_tensors(opt)
    tensors = {f"net.{k}": v for k, v in net.state_dict().items()}
    tensors.update(t_opt)
    save_tensors(
        path,
        tensors,
        {
            "network": f"{network}-checkpoint",
            "config": net.cfg.to_json(),
            "epoch": str(epoch),
            "param_groups": groups,
            "history": json.dumps(history),
            **{k: json.dumps(v) for k, v in meta.items()},
        },
    )


def load_checkpoint(path: Path, net, opt, meta: dict, network: str = "paramnet") -> tuple[int, list]:
    """Restore a checkpoint into ``net`` and ``opt``; returns (epochs done, history). A checkpoint of
    another config or dataset is a ConfigError (train into a new folder or pass --restart)."""
    stored = read_metadata(path)
    if stored.get("network") != f"{network}-checkpoint":
        raise ConfigError(f"{str(path)!r} is not a {network} checkpoint.")
    if stored.get("config") != net.cfg.to_json():
        raise ConfigError(f"The checkpoint {str(path)!r} is of another network config; pass --restart to start over.")
    for k, v in meta.items():
        if stored.get(k) != json.dumps(v):
            raise ConfigError(f"The checkpoint {str(path)!r} has another {k}; pass --restart to start over.")
    tensors, _ = load_tensors(path)
    net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
    _restore_optimizer(opt, {k: v for k, v in tensors.items() if k.startswith("opt.")}, stored["param_groups"])
    return int(stored["epoch"]), json.loads(stored["history"])


def names_hash(names: list[str]) -> str:
    import hashlib

    return hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]


def hardware_line() -> str:
    import os

    import torch

    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU only"
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} on {torch.get_num_threads()} threads, {dev}"


def loss_figure(columns: int = 1):
    """(figure, axes) for loss curves: ``columns`` panels side by side (matplotlib, headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, columns, figsize=(5.0 * columns if columns > 1 else 5.5, 3.6))


def save_figure(fig, path: Path) -> None:
    """Write a figure as PNG atomically (a reader never sees half a file) and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def card_footer(history: list[dict], command: str) -> dict:
    """The model card's last fields: training wall time, hardware and the command."""
    return dict(wall_seconds=round(sum(h["seconds"] for h in history), 1), hardware=hardware_line(), command=command)


def end_epoch(
    out: Path, rec: dict, history: list, net, opt, meta: dict, network: str, plot, title: str, progress, total: int
):
    """After an epoch: its record into the history, the resumable checkpoint, the history as JSON,
    the loss curves (``plot(history, path, title)``) and the caller's progress callback."""
    history.append(rec)
    save_checkpoint(out / CHECKPOINT, net, opt, len(history), history, meta, network=network)
    (out / HISTORY).write_text(json.dumps(history, indent=1) + "\n")
    plot(history, out / CURVES, title)
    if progress is not None:
        progress(len(history), total, rec)


def train_device(device: str = "auto"):
    """The torch device to train on: 'auto' is CUDA when torch sees a GPU, else the CPU."""
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def resume(out: Path, net, opt, meta: dict, network: str, cfg: ScheduleConfig, restart: bool, max_epochs):
    """(first epoch, history, epoch to stop before) of a run in ``out``: its checkpoint restored unless
    ``restart``; ``max_epochs`` caps how many epochs this call trains."""
    start, history = 0, []
    ck = out / CHECKPOINT
    if ck.is_file() and not restart:
        start, history = load_checkpoint(ck, net, opt, meta, network=network)
    stop = cfg.epochs if max_epochs is None else min(cfg.epochs, start + int(max_epochs))
    return start, history, stop
