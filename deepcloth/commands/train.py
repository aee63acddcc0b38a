"""`deepcloth train ...`: train the networks on prepared synthetic data (docs/paramnet.md)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Optional

import typer

from deepcloth.commands.synth import dataclass_fields, dataclass_option, dataclass_values, progress_bar
from deepcloth.errors import UsageError

app = typer.Typer(no_args_is_help=True, help="Train ParamNet, AnimNet (with its PointNet baseline) and 3DInferNet.")

LAYOUTS = ("body_atlas", "cylinder")

# the options every trainer takes (one definition, so their names and help never drift apart)
RESTART = typer.Option(False, "--restart", help="Ignore an existing checkpoint and start over.")
MAX_EPOCHS = typer.Option(None, "--max-epochs", help="Stop after this many epochs of this call (run again to resume).")
THREADS = typer.Option(0, "--threads", help="CPU threads for torch (0: torch's default).")
DEVICE = typer.Option("auto", "--device", help="auto (a CUDA GPU when torch sees one, else the CPU), cpu or cuda.")


def _schedule_option(module: str, name: str, *flags: str):
    """An option for a training config field: the network's own ``TrainConfig`` where it sets the
    field, else the schedule every trainer shares (``train.common.ScheduleConfig``)."""
    if name in dataclass_fields(module, "TrainConfig"):
        return dataclass_option(module, "TrainConfig", name, *flags)
    return dataclass_option("deepcloth.train.common", "ScheduleConfig", name, *flags)


def _train_option(name: str, *flags: str):
    return _schedule_option("deepcloth.train.paramnet", name, *flags)


def _net_option(name: str, *flags: str):
    return dataclass_option("deepcloth.nets.paramnet", "Config", name, *flags)


def prepared_folder(data: Path, config: Optional[Path] = None, sets: list[str] | None = None) -> Path:
    """The prepared tensors a ``--data`` argument names: a prepared folder itself (with index.json),
    or a dataset folder whose tensors for the representation config are taken."""
    from deepcloth.errors import MissingInputError

    if (data / "index.json").is_file():
        return data
    from deepcloth.pipeline.config import resolve
    from deepcloth.pipeline.registry import section_classes
    from deepcloth.synth.prepare import prepared_dir

    rep = resolve(section_classes(), config, sets or [])["representation"]
    folder = prepared_dir(data, rep)
    if not (folder / "index.json").is_file():
        raise MissingInputError(
            f"{str(data)!r} has no prepared tensors for this representation config; run "
            f"`deepcloth synth prepare {data}` first."
        )
    return folder


@app.command("paramnet")
def paramnet(
    data: Path = typer.Option(..., "--data", help="Dataset folder (its prepared tensors) or a prepared folder."),
    out: Path = typer.Option(Path("runs/train/paramnet"), "--out", help="Where the checkpoint, curves and weights go."),
    layout: str = typer.Option("all", "--layout", help="body_atlas, cylinder or all (one network per family)."),
    epochs: Optional[int] = _train_option("epochs", "--epochs"),
    batch: Optional[int] = _train_option("batch", "--batch"),
    lr: Optional[float] = _train_option("lr", "--lr"),
    seed: Optional[int] = _train_option("seed", "--seed"),
    pca_dims: Optional[int] = _train_option("pca_dims", "--pca-dims"),
    width: Optional[int] = _net_option("width", "--width"),
    latent: Optional[int] = _net_option("latent", "--latent"),
    field_target: Optional[str] = _net_option("field_target", "--field-target"),
    field_weight: Optional[float] = _net_option("field_weight", "--field-weight"),
    restart: bool = RESTART,
    max_epochs: Optional[int] = MAX_EPOCHS,
    threads: int = THREADS,
    config: Optional[Path] = typer.Option(None, "--config", help="YAML config; its representation: section applies."),
) -> None:
    """Train ParamNet: checkpoints every epoch (a killed run resumes), validation on the val split, loss
    curves as PNG, then the PCA space, the weights (safetensors) and the model card."""
    from deepcloth.nets.paramnet import Config
    from deepcloth.synth.prepare import PreparedSet
    from deepcloth.train.paramnet import TrainConfig, train

    layouts = LAYOUTS if layout == "all" else (layout,)
    if any(lay not in LAYOUTS for lay in layouts):
        raise UsageError(f"Unknown layout {layout!r}; choose body_atlas, cylinder or all.")
    folder = prepared_folder(data, config)
    res = PreparedSet(folder).config.resolution
    tcfg = TrainConfig(**dataclass_values(TrainConfig, epochs=epochs, batch=batch, lr=lr, seed=seed, pca_dims=pca_dims))
    command = "deepcloth " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    for lay in layouts:
        ncfg = Config(
            **dataclass_values(
                Config, width=width, latent=latent, field_target=field_target, field_weight=field_weight
            ),
            layout=lay,
            resolution=res,
        )
        with progress_bar() as prog:
            task = prog.add_task(f"paramnet {lay}", total=tcfg.epochs)

            def tick(epoch, total, rec, task=task, lay=lay):
                iou = rec.get("val_iou")
                tail = f" val IoU {iou:.3f}" if iou is not None else ""
                prog.update(
                    task,
                    completed=epoch,
                    description=f"paramnet {lay} (loss {rec['train_loss']:.4f}{tail})",
                )

            card = train(
                folder,
                out / lay,
                lay,
                ncfg,
                tcfg,
                restart=restart,
                progress=tick,
                max_epochs=max_epochs,
                threads=threads,
                command=command,
            )
        if "weights" in card:
            m = card["metrics"]
            typer.echo(
                f"{out / lay / card['weights']}: val IoU {m['val_iou'] or float('nan'):.4f}, "
                f"val map L1 {m['val_map_l1'] or float('nan'):.4f}, {card['wall_seconds']:.0f} s"
            )
        else:
            typer.echo(f"{lay}: {card['epochs_done']}/{card['epochs']} epochs done; run again to resume.")


def _anim_train_option(name: str, *flags: str):
    return _schedule_option("deepcloth.train.animnet", name, *flags)


def _anim_net_option(name: str, *flags: str):
    return dataclass_option("deepcloth.nets.animnet", "Config", name, *flags)


@app.command("animnet")
def animnet(
    data: Path = typer.Option(..., "--data", help="Dataset folder (its prepared tensors) or a prepared folder."),
    out: Path = typer.Option(Path("runs/train/animnet"), "--out", help="Where the checkpoint, curves and weights go."),
    layout: str = typer.Option("all", "--layout", help="body_atlas, cylinder or all (one network per family)."),
    network: str = typer.Option("animnet", "--network", help="animnet, or pointnet (the Table 1 baseline)."),
    epochs: Optional[int] = _anim_train_option("epochs", "--epochs"),
    batch: Optional[int] = _anim_train_option("batch", "--batch"),
    lr: Optional[float] = _anim_train_option("lr", "--lr"),
    seed: Optional[int] = _anim_train_option("seed", "--seed"),
    width: Optional[int] = _anim_net_option("width", "--width"),
    dynamics: Optional[int] = _anim_net_option("dynamics", "--dynamics"),
    restart: bool = RESTART,
    max_epochs: Optional[int] = MAX_EPOCHS,
    threads: int = THREADS,
    device: str = DEVICE,
    config: Optional[Path] = typer.Option(None, "--config", help="YAML config; its representation: section applies."),
) -> None:
    """Train AnimNet (or its PointNet baseline) on the prepared sequences: checkpoints every epoch (a
    killed run resumes), validation on the val split against skinning, loss curves as PNG, then the
    weights (safetensors) and the model card (docs/animnet.md)."""
    from deepcloth.nets.animnet import Config, PointNetConfig
    from deepcloth.synth.prepare import PreparedSet
    from deepcloth.train.animnet import TrainConfig, train

    layouts = LAYOUTS if layout == "all" else (layout,)
    if any(lay not in LAYOUTS for lay in layouts):
        raise UsageError(f"Unknown layout {layout!r}; choose body_atlas, cylinder or all.")
    if network not in ("animnet", "pointnet"):
        raise UsageError(f"Unknown network {network!r}; choose animnet or pointnet.")
    folder = prepared_folder(data, config)
    res = PreparedSet(folder).config.resolution
    tcfg = TrainConfig(**dataclass_values(TrainConfig, epochs=epochs, batch=batch, lr=lr, seed=seed))
    command = "deepcloth " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    for lay in layouts:
        if network == "animnet":
            ncfg = Config(**dataclass_values(Config, width=width, dynamics=dynamics), layout=lay, resolution=res)
        else:
            ncfg = PointNetConfig(**dataclass_values(PointNetConfig, dynamics=dynamics), layout=lay)
        with progress_bar() as prog:
            task = prog.add_task(f"{network} {lay}", total=tcfg.epochs)

            def tick(epoch, total, rec, task=task, lay=lay):
                err = rec.get("val_vertex_mm")
                tail = f" val {err:.1f} mm, skinning {rec.get('val_lbs_mm', float('nan')):.1f} mm" if err else ""
                prog.update(task, completed=epoch, description=f"{network} {lay} (loss {rec['train_loss']:.4f}{tail})")

            card = train(
                folder,
                out / network / lay,
                lay,
                network,
                ncfg,
                tcfg,
                restart=restart,
                progress=tick,
                max_epochs=max_epochs,
                threads=threads,
                command=command,
                device=device,
            )
        if "weights" in card:
            m = card["metrics"]
            typer.echo(
                f"{out / network / lay / card['weights']}: val vertex error {m['val_vertex_error_mm'] or float('nan'):.1f} mm "
                f"(skinning {m['val_lbs_vertex_error_mm'] or float('nan'):.1f} mm), {card['wall_seconds']:.0f} s"
            )
        else:
            typer.echo(f"{lay}: {card['epochs_done']}/{card['epochs']} epochs done; run again to resume.")


def _infer_train_option(name: str, *flags: str):
    return _schedule_option("deepcloth.train.infernet", name, *flags)


def _infer_data_option(name: str, *flags: str):
    return dataclass_option("deepcloth.train.infernet", "DataConfig", name, *flags)


@app.command("infernet")
def infernet(
    data: Path = typer.Option(Path("runs/infer"), "--data", help="Folder of InferNet examples (built with --build)."),
    out: Path = typer.Option(Path("runs/train/infernet"), "--out", help="Where the checkpoint, curves and weights go."),
    layout: str = typer.Option("all", "--layout", help="body_atlas, cylinder or all (one network per family)."),
    build: bool = typer.Option(
        False,
        "--build",
        help="First build (or complete) the examples in --data: garment-space garments, posed, scanned.",
    ),
    garments: Optional[int] = _infer_data_option("garments", "--garments"),
    poses: Optional[int] = _infer_data_option("poses", "--poses"),
    anim: Optional[Path] = typer.Option(
        None,
        "--anim",
        help="A motion dataset (with prepared tensors) whose simulated frames are added to the examples.",
    ),
    epochs: Optional[int] = _infer_train_option("epochs", "--epochs"),
    batch: Optional[int] = _infer_train_option("batch", "--batch"),
    lr: Optional[float] = _infer_train_option("lr", "--lr"),
    seed: Optional[int] = _infer_train_option("seed", "--seed"),
    restart: bool = RESTART,
    max_epochs: Optional[int] = MAX_EPOCHS,
    threads: int = THREADS,
    device: str = DEVICE,
) -> None:
    """Train 3DInferNet (scan points → ParamNet code z): optionally build the examples first (resumable
    chunk by chunk), checkpoints every epoch (a killed run resumes), validation on held-out garments,
    loss curves as PNG, then the weights (safetensors) and the model card with the test split's
    decoded surface error (docs/pipeline.md)."""
    from deepcloth.train.infernet import DataConfig, TrainConfig, build_examples, train

    layouts = LAYOUTS if layout == "all" else (layout,)
    if any(lay not in LAYOUTS for lay in layouts):
        raise UsageError(f"Unknown layout {layout!r}; choose body_atlas, cylinder or all.")
    tcfg = TrainConfig(**dataclass_values(TrainConfig, epochs=epochs, batch=batch, lr=lr, seed=seed))
    dcfg = DataConfig(**dataclass_values(DataConfig, garments=garments, poses=poses, seed=seed))
    command = "deepcloth " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    for lay in layouts:
        if build:
            with progress_bar() as prog:
                task = prog.add_task(f"examples {lay}", total=None)
                build_examples(
                    data,
                    lay,
                    dcfg,
                    anim=anim,
                    progress=lambda n, total, task=task: prog.update(task, completed=n, total=total),
                )
        with progress_bar() as prog:
            task = prog.add_task(f"infernet {lay}", total=tcfg.epochs)

            def tick(epoch, total, rec, task=task, lay=lay):
                prog.update(
                    task,
                    completed=epoch,
                    description=f"infernet {lay} (loss {rec['train_loss']:.3f}, val {rec.get('val_loss', float('nan')):.3f})",
                )

            card = train(
                data,
                out / lay,
                lay,
                cfg=tcfg,
                restart=restart,
                progress=tick,
                max_epochs=max_epochs,
                threads=threads,
                command=command,
                device=device,
            )
        if "weights" in card:
            m = card["metrics"]
            typer.echo(
                f"{out / lay / card['weights']}: test L1 {m['test_loss']:.3f}, decoded "
                f"{m.get('test_decoded_mean_mm', float('nan')):.1f} mm, {card['wall_seconds']:.0f} s"
            )
        else:
            typer.echo(f"{lay}: {card['epochs_done']}/{card['epochs']} epochs done; run again to resume.")
