"""The deepcloth command line.

Every command raises deepcloth's typed errors; ``main`` turns them into one sentence on stderr and
the documented exit code (see ``deepcloth.errors.EXIT_CODES``). ``--debug`` shows tracebacks.
Heavy libraries (torch, open3d, warp) are imported only by the commands that need them.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from deepcloth import __version__
from deepcloth.errors import EXIT_CODES, DeepclothError, StorageError

console = Console(stderr=True)
out_console = Console()


def reset_consoles() -> None:
    """Re-read the terminal and the environment (width, colour, ``NO_COLOR``) into the two consoles,
    in place: what a process forked by the stage worker does once it has its job's descriptors."""
    console.__init__(stderr=True)
    out_console.__init__()


log = logging.getLogger("deepcloth")

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
    help="deepcloth: a 3D scan of a clothed person → editable, animated garments.\n\n"
    "Exit codes: " + "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items()) + ".",
)


class _State:
    debug = False
    quiet = False


STATE = _State()


@app.callback()
def _global(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
    quiet: bool = typer.Option(False, "-q", "--quiet", help="No progress bars or info messages."),
    version: bool = typer.Option(False, "--version", help="Print the version and exit."),
) -> None:
    STATE.debug = debug or bool(os.environ.get("DEEPCLOTH_DEBUG"))
    STATE.quiet = quiet
    if version:
        out_console.print(f"deepcloth {__version__}")
        raise typer.Exit(0)


# --------------------------------------------------------------------------- logging, progress
def setup_logging(run_dir: Path | None) -> Path | None:
    from rich.logging import RichHandler

    log.handlers.clear()
    log.setLevel(logging.DEBUG)
    log.propagate = False
    h = RichHandler(console=console, show_path=False, show_time=False, markup=False)
    h.setLevel(logging.WARNING if STATE.quiet else logging.INFO)
    log.addHandler(h)
    logfile = None
    if run_dir is not None:
        logfile = run_dir / "logs" / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        try:
            logfile.parent.mkdir(parents=True, exist_ok=True)
            fh = logging.FileHandler(logfile)
        except OSError as e:
            raise StorageError(f"cannot write the log file in {logfile.parent} ({e.strerror or e}).") from None
        fh.setLevel(logging.DEBUG)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(fh)
    return logfile


def progress_factory():
    if STATE.quiet:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    @contextlib.contextmanager
    def factory(description: str, total: int | None):
        with Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        ) as progress:
            task = progress.add_task(description, total=total)
            yield lambda n=1: progress.advance(task, n)

    return factory


def _body_sets(body: str | None, body_model: Path | None, body_uv: Path | None = None) -> list[str]:
    sets = []
    if body:
        sets.append(f"body.model={body}")
    if body_model:
        sets.append(f"body.model_path={json.dumps(str(body_model.resolve()))}")
    if body_uv:
        sets.append(f"body.uv_path={json.dumps(str(body_uv.resolve()))}")
    return sets


def _print_results(results) -> None:
    from rich.table import Table

    if STATE.quiet:
        return
    t = Table(title="stages", show_lines=False)
    for col in ("stage", "result", "wall s", "metrics"):
        t.add_column(col)
    for r in results:
        metrics = ", ".join(f"{k}={_fmt(v)}" for k, v in list(r.metrics.items())[:6])
        t.add_row(r.stage, r.outcome, f"{r.wall_s:.2f}", metrics)
    console.print(t)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


# --------------------------------------------------------------------------- commands
@app.command()
def run(
    scan: Path = typer.Argument(
        ...,
        help="The scan: a mesh (.ply .obj .stl .off .glb), a point cloud (.ply .pcd .xyz) or a COLMAP workspace folder.",
    ),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run folder (default results/<scan name>)."),
    from_stage: Optional[str] = typer.Option(None, "--from", help="First stage to run (earlier ones must be done)."),
    until: Optional[str] = typer.Option(None, "--until", help="Last stage to run."),
    force: bool = typer.Option(False, "--force", help="Recompute the selected stages even if cached."),
    config: Optional[Path] = typer.Option(
        None, "--config", "-c", help="YAML config file (any subset of the default config)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override one key: section.key=value (repeatable)."),
    body: Optional[str] = typer.Option(None, "--body", help="Body model: anny (default), smpl or smplx."),
    body_model: Optional[Path] = typer.Option(None, "--body-model", help="Model file for --body smpl/smplx (.npz)."),
    body_uv: Optional[Path] = typer.Option(
        None, "--body-uv", help="UV atlas for --body smpl/smplx (.npz with vt/ft, or .obj)."
    ),
    lock_timeout: float = typer.Option(
        0.0, "--lock-timeout", help="Seconds to wait for a run folder another process is writing."
    ),
    motion: Optional[str] = typer.Option(
        None,
        "--motion",
        "-m",
        help="Motion to animate: a clip name (`deepcloth motion list`; 'walk' picks deepmimic_walk) or a .bvh / DeepMimic .txt / pose .npz file.",
    ),
    fps: Optional[float] = typer.Option(None, "--fps", help="Frames per second of the animation."),
    frames: Optional[int] = typer.Option(None, "--frames", help="Cut the animation to this many frames."),
    start: Optional[float] = typer.Option(None, "--start", help="Where the clip excerpt starts (s)."),
    edit: list[str] = typer.Option(
        [],
        "--edit",
        "-e",
        help="Edit the garments: NAME=VALUE, e.g. sleeve_length=-0.5, looseness=+0.3, pc0=+1.5 (repeatable; docs/paramnet.md).",
    ),
) -> None:
    """Run the pipeline on a scan (every stage is cached in the run folder)."""
    from deepcloth.pipeline import runner

    run_dir = (out or Path("results") / _scan_name(scan)).resolve()
    if not scan.exists():
        from deepcloth.errors import MissingInputError

        raise MissingInputError(f"scan {scan} does not exist.")
    sets = [*set_, *_body_sets(body, body_model, body_uv), *_animate_sets(motion, fps, frames, start)]
    if edit:
        sets.append("edit.edits=" + json.dumps(list(edit)))
    resolved = runner.resolve_config(None, config, sets, reuse_saved=False)
    names = runner.select(from_stage, until)
    # the lock is held before anything is written (run.json, config.yaml, the log file)
    with runner.open_run(run_dir, scan, lock_timeout=lock_timeout) as info:
        logfile = setup_logging(run_dir)
        log.info("run folder %s (scan %s)", run_dir, info.scan)
        results = runner.run_stages(run_dir, names, resolved, force=force, progress_factory=progress_factory())
    _print_results(results)
    if not STATE.quiet:
        _print_summary(run_dir, results)
        console.print(f"results in {run_dir}  (log {logfile})")


def _animate_sets(motion: str | None, fps: float | None, frames: int | None, start: float | None) -> list[str]:
    sets = []
    if motion:
        value = str(Path(motion).resolve()) if Path(motion).is_file() else motion
        sets.append(f"animate.motion={json.dumps(value)}")
    for key, value in (("fps", fps), ("frames", frames), ("start", start)):
        if value is not None:
            sets.append(f"animate.{key}={value}")
    return sets


def _print_summary(run_dir: Path, results) -> None:
    """What a user looks at first: the garments and their types, the fit error, the penetration
    left after resolving, the time per stage and where the animation is."""
    by_stage = {r.stage: r for r in results}
    lines = []
    enc = by_stage.get("encode")
    if enc and enc.metrics.get("types"):
        lines.append(f"garments: {str(enc.metrics['types']).replace(',', ', ')}")
    ed = by_stage.get("edit")
    if ed and ed.metrics.get("edited"):
        lines.append(
            f"edited: {ed.metrics['edited']} garment(s); before and after in {run_dir / 'edit' / 'preview.png'}"
        )
    al = by_stage.get("align")
    if al and "residual_mean_mm" in al.metrics:
        lines.append(f"body fit: {_fmt(al.metrics['residual_mean_mm'])} mm mean scan-to-body distance")
    an = by_stage.get("animate")
    if an and "frames" in an.metrics:
        m = an.metrics
        lines.append(
            f"animation: {m['frames']} frames of {m.get('motion', '?')}; frames with garment inside the body: "
            f"{m.get('penetrating_frames_before', '?')} before resolving, {m.get('penetrating_frames_after', '?')} after"
        )
        for key in ("glb", "video"):
            lines.append(f"  {run_dir / 'animate' / _stage_output('animate', key)}")
    lines.append("time per stage: " + ", ".join(f"{r.stage} {r.wall_s:.1f} s" for r in results))
    for line in lines:
        console.print(line, highlight=False, markup=False)


def _stage_output(stage_name: str, key: str) -> str:
    from deepcloth.pipeline import registry

    return registry.get(stage_name).OUTPUTS[key]


def _scan_name(scan: Path) -> str:
    name = scan.name if scan.is_dir() else scan.stem
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "scan"


@app.command()
def stage(
    name: str = typer.Argument(..., help="Stage to run (cleanup, align, segment, ...)."),
    run_dir: Path = typer.Option(..., "--run", help="Run folder."),
    scan: Optional[Path] = typer.Option(
        None, "--scan", help="The scan (needed the first time, when the run folder is new)."
    ),
    config: Optional[Path] = typer.Option(
        None, "--config", "-c", help="YAML config file; default: the run folder's saved config."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override one key: section.key=value (repeatable)."),
    force: bool = typer.Option(False, "--force", help="Recompute even if cached."),
    saved_config: bool = typer.Option(
        True,
        "--saved-config/--no-saved-config",
        help="Start from the run folder's saved config (default) or from the defaults.",
    ),
    lock_timeout: float = typer.Option(
        600.0, "--lock-timeout", help="Seconds to wait for a run folder another process is writing."
    ),
) -> None:
    """Run one stage in a run folder (for debugging, and what the Snakefile calls)."""
    from deepcloth.pipeline import registry, runner

    registry.get(name)
    run_dir = run_dir.resolve()
    resolved = runner.resolve_config(run_dir, config, set_, reuse_saved=saved_config)
    with runner.open_run(run_dir, scan, lock_timeout=lock_timeout):  # before anything is written
        setup_logging(run_dir)
        results = runner.run_stages(run_dir, [name], resolved, force=force, progress_factory=progress_factory())
    _print_results(results)


@app.command()
def retarget(
    run_dir: Path = typer.Argument(..., help="Run folder whose garments (edit's, else encode's) to move."),
    shape: list[str] = typer.Option(
        ...,
        "--shape",
        help="Target body: Anny phenotypes NAME=VALUE in [0, 1] (repeatable or comma-separated; the others keep the "
        "fitted values), or another run folder (its fitted body).",
    ),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output folder (default <run>-retarget-<shape>)."),
    motion: Optional[str] = typer.Option(None, "--motion", "-m", help="Motion to animate (default: the run's)."),
    frames: Optional[int] = typer.Option(None, "--frames", help="Cut the animation to this many frames."),
    set_: list[str] = typer.Option([], "--set", help="Override one key of the run's config: section.key=value."),
) -> None:
    """Put a run's recovered (and edited) garments on another body and animate them (paper Fig. 15b)."""
    from deepcloth.commands.retarget import retarget_run

    sets = [*set_, *_animate_sets(motion, None, frames, None)]
    doc = retarget_run(run_dir, shape, out, sets, progress_factory=progress_factory())
    if not STATE.quiet:
        for name, st in doc["garments"].items():
            stretch = (
                f", stretch median {st['stretch_median']:.3f} p99 {st['stretch_p99']:.3f}"
                if "stretch_median" in st
                else ""
            )
            console.print(
                f"{name}: inside the new body {100 * st['inside_before']:.2f} % of vertices before the push, "
                f"{100 * st['inside_after']:.2f} % after{stretch}",
                highlight=False,
                markup=False,
            )
        console.print(f"results in {doc['out']}", highlight=False, markup=False)


@app.command()
def status(
    run_dir: Path = typer.Argument(..., help="Run folder."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    config: Optional[Path] = typer.Option(
        None, "--config", "-c", help="Compare against this config instead of the saved one."
    ),
    set_: list[str] = typer.Option([], "--set", help="Compare against the saved config with this override."),
) -> None:
    """Per stage: done / stale / missing, cache key, wall time, metrics."""
    from deepcloth.pipeline import runner

    run_dir = run_dir.resolve()
    resolved = runner.resolve_config(run_dir, config, set_, reuse_saved=True)
    rows = runner.status(run_dir, resolved)
    if as_json:
        out_console.print_json(json.dumps([r.__dict__ for r in rows]))
        return
    from rich.table import Table

    t = Table(title=f"status of {run_dir}")
    for col in ("stage", "state", "key", "wall s", "metrics"):
        t.add_column(col)
    colour = {"done": "green", "stale": "yellow", "missing": "red"}
    for r in rows:
        metrics = ", ".join(f"{k}={_fmt(v)}" for k, v in list(r.metrics.items())[:6])
        t.add_row(
            r.stage,
            f"[{colour[r.state]}]{r.state}[/]",
            r.key[:12],
            "" if r.wall_s is None else f"{r.wall_s:.2f}",
            metrics,
        )
    out_console.print(t)


@app.command()
def show(
    run_dir: Path = typer.Argument(..., help="Run folder."),
    stage_name: str = typer.Option(..., "--stage", "-s", help="Stage whose artefacts to picture."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="PNG to write (default <run>/show-<stage>.png)."),
) -> None:
    """Write a PNG preview of a stage's artefacts."""
    from deepcloth.pipeline import registry, store
    from deepcloth.render.preview import preview_stage

    mod = registry.get(stage_name)
    run_dir = run_dir.resolve()
    stage_dir = run_dir / stage_name
    if store.read_entry(stage_dir, stage_name, mod.OUTPUTS) is None:
        from deepcloth.errors import MissingInputError

        raise MissingInputError(f"stage {stage_name} has no valid results in {run_dir}; run it first.")
    target = out or (run_dir / f"show-{stage_name}.png")
    try:
        path = preview_stage(mod, stage_dir, target)
    except OSError as e:
        raise StorageError(f"cannot write the preview {e.filename or target} ({e.strerror or e}).") from None
    out_console.print(str(path))


@app.command()
def config(
    defaults: bool = typer.Option(
        True, "--defaults/--resolved", help="Print the documented defaults, or the resolved config."
    ),
    config_file: Optional[Path] = typer.Option(None, "--config", "-c", help="Config file to resolve."),
    set_: list[str] = typer.Option([], "--set", help="Override one key: section.key=value."),
) -> None:
    """Print the configuration: every key with its meaning, or the resolved values."""
    from deepcloth.pipeline import config as cfgmod
    from deepcloth.pipeline import registry

    if defaults and config_file is None and not set_:
        typer.echo(cfgmod.render_default_yaml(registry.section_classes()), nl=False)
        return
    import yaml

    resolved = cfgmod.resolve(registry.section_classes(), config_file, set_)
    typer.echo(yaml.safe_dump(cfgmod.to_plain(resolved), sort_keys=False), nl=False)


@app.command()
def doctor() -> None:
    """Check dependencies, the renderer and the body model."""
    from deepcloth.doctor import run_checks

    ok = run_checks(out_console)
    if not ok:
        raise typer.Exit(70)


body_app = typer.Typer(help="Body-model utilities.", no_args_is_help=True)
app.add_typer(body_app, name="body")


@body_app.command("convert")
def body_convert(
    src: Path = typer.Argument(
        ..., help="Your SMPL/SMPL-X .pkl model file (it is unpickled: use only a file you trust)."
    ),
    dst: Path = typer.Argument(..., help="The .npz to write (loadable without pickle)."),
) -> None:
    """Convert a licensed SMPL/SMPL-X .pkl into a pickle-free .npz."""
    from deepcloth.body.smpl import convert_pkl_to_npz

    convert_pkl_to_npz(src, dst)
    out_console.print(str(dst))


def _register_optional() -> None:
    """Sub-apps that live in deepcloth/commands/ (motion, synth)."""
    import importlib

    for mod_name, name, help_text in (
        ("deepcloth.commands.synth", "synth", "Make training data and virtual scans."),
        ("deepcloth.commands.motion", "motion", "Import, retarget and preview motions."),
        ("deepcloth.commands.garment", "garment", "Garment UV maps: make them from meshes and picture them."),
        ("deepcloth.commands.train", "train", "Train the networks on prepared synthetic data."),
    ):
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as e:
            if e.name != mod_name:
                raise
            continue
        sub = mod.app
        if name == "synth":
            try:
                scans_mod = importlib.import_module("deepcloth.commands.scans")
                sub.command("scans")(scans_mod.scans)
            except ModuleNotFoundError as e:
                if e.name != "deepcloth.commands.scans":
                    raise
        app.add_typer(sub, name=name, help=help_text)


_register_optional()


# --------------------------------------------------------------------------- entry point
GLOBAL_FLAGS = ("-q", "--quiet", "--debug")
"""Flags accepted before or after the subcommand (as pip and git do)."""


def hoist_global_flags(argv: list[str]) -> list[str]:
    """``argv`` with the global flags moved in front of the subcommand, wherever they were given
    (up to a ``--``, after which everything is an argument)."""
    stop = argv.index("--") if "--" in argv else len(argv)
    flags = [a for a in argv[:stop] if a in GLOBAL_FLAGS]
    rest = [a for a in argv[:stop] if a not in GLOBAL_FLAGS]
    return flags + rest + argv[stop:]


def main(argv: list[str] | None = None) -> int:
    try:  # typer >= 0.20 vendors click as typer._click
        from typer._click.exceptions import ClickException  # type: ignore[import-not-found]
    except ImportError:  # pragma: no cover - older typer
        from click import ClickException

    try:
        rc = app(
            args=hoist_global_flags(sys.argv[1:] if argv is None else list(argv)),
            prog_name="deepcloth",
            standalone_mode=False,
        )
        return int(rc or 0)
    except DeepclothError as e:
        if STATE.debug:
            traceback.print_exc()
        console.print(f"[bold red]error:[/] {e}", markup=True, highlight=False)
        return e.exit_code
    except typer.Exit as e:
        return int(getattr(e, "exit_code", 0) or 0)
    except typer.Abort:
        console.print("aborted.")
        return 130
    except ClickException as e:
        console.print(f"[bold red]error:[/] {e.format_message()}", highlight=False)
        return 64
    except KeyboardInterrupt:
        console.print("interrupted.")
        return 130
    except OSError as e:
        if e.errno not in _STORAGE_ERRNOS:
            return _internal_error(e)
        if STATE.debug:
            traceback.print_exc()
        where = f" {e.filename}" if e.filename else ""
        console.print(f"[bold red]error:[/] cannot read or write{where} ({e.strerror}).", highlight=False)
        return StorageError.exit_code
    except Exception as e:  # noqa: BLE001 - the last line of defence: one sentence, code 70
        return _internal_error(e)


_STORAGE_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT}
"""OSErrors that are the disk's or the permissions' fault, not a bug: exit 74 (StorageError)."""


def _internal_error(e: BaseException) -> int:
    """The last line of defence: one sentence, code 70."""
    if STATE.debug:
        traceback.print_exc()
    console.print(
        f"[bold red]internal error:[/] {type(e).__name__}: {e} (rerun with --debug for the traceback)",
        highlight=False,
    )
    return 70


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry()
