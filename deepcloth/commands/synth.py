"""`deepcloth synth ...`: make the synthetic training data (garments, simulated sequences, manifest,
pictures). Every command is resumable: finished items are skipped, a killed run continues."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import typer

from deepcloth.errors import ConfigError, InputError, MissingInputError, UsageError

app = typer.Typer(no_args_is_help=True, help="Make training data: procedural garments simulated with newton.")


def _default_text(value) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


@functools.cache
def dataclass_fields(module: str, cls: str) -> dict[str, tuple[object, str]]:
    """{field: (default, docstring)} of the dataclass ``cls`` in the deepcloth module ``module``,
    read from its source without importing it, so that the CLI starts without loading numpy, scipy
    or torch. A default that is not a literal comes back as its source text (e.g. a constant's name);
    docstrings are read as ``deepcloth.pipeline.config.field_docs`` reads them."""
    import ast

    import deepcloth

    path = Path(deepcloth.__file__).parent.joinpath(*module.split(".")[1:]).with_suffix(".py")
    tree = ast.parse(path.read_text(encoding="utf-8"))
    node = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls)
    out: dict[str, tuple[object, str]] = {}
    for a, b in zip(node.body, node.body[1:] + [None]):
        if not (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)):
            continue
        try:
            default = ast.literal_eval(a.value) if a.value is not None else None
        except ValueError:
            default = ast.unparse(a.value)
        doc = (
            " ".join(b.value.value.split())
            if isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)
            else ""
        )
        out[a.target.id] = (default, doc)
    return out


def dataclass_option(
    module: str, cls: str, name: str, *flags: str, prefix: str = "", suffix: str = "", shown: str | None = None
):
    """A typer option for field ``name`` of dataclass ``cls`` (in ``module``) whose value is None
    unless given (the command then takes the dataclass's default), its help the field's docstring
    and the default as the dataclass writes it (``shown`` instead, for a default that is not a
    literal): every default is written once, in the dataclass."""
    default, doc = dataclass_fields(module, cls)[name]
    text = " ".join(t for t in (prefix, doc.rstrip("."), suffix) if t)
    try:  # typer renders help as rich markup: '[seed, i]' must not read as a tag
        from rich.markup import escape

        text = escape(text)
    except ImportError:
        pass
    return typer.Option(None, *flags, help=f"{text} (default {shown or _default_text(default)}).")


def dataclass_values(cls: type, **given) -> dict:
    """The options given on the command line for fields of ``cls``, None replaced by the
    dataclass's default."""
    defaults = cls()
    return {k: getattr(defaults, k) if v is None else v for k, v in given.items()}


def _plan_option(name: str, *flags: str, prefix: str = "", suffix: str = "", shown: str | None = None):
    return dataclass_option("deepcloth.synth.dataset", "Plan", name, *flags, prefix=prefix, suffix=suffix, shown=shown)


def progress_bar():
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        transient=False,
    )


def _indices(spec: Optional[str], n: int) -> list[int]:
    """'3', '0-9', '1,4,7' or None (all) → indices below n."""
    if not spec:
        return list(range(n))
    out: list[int] = []
    try:
        for part in spec.split(","):
            if "-" in part:
                a, b = part.split("-", 1)
                out += list(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise UsageError(f"Cannot read the index list {spec!r}: use e.g. 3, 0-9 or 1,4,7.") from None
    bad = [i for i in out if not 0 <= i < n]
    if bad:
        raise UsageError(f"Indices {bad} are outside the plan's 0-{n - 1}.")
    return out


def _plan(out: Path, **overrides):
    from deepcloth.synth.dataset import Plan, init_dataset, load_plan

    given = {k: v for k, v in overrides.items() if v is not None}
    if "kinds" in given:
        given["kinds"] = tuple(k.strip() for k in given["kinds"].split(","))
    if (out / "plan.json").is_file():
        plan = load_plan(out)
        if given:
            import dataclasses

            new = dataclasses.replace(plan, **given)
            if new != plan:
                try:
                    init_dataset(out, new)  # the same plan with more garments grows the dataset
                except ConfigError:
                    raise UsageError(
                        f"{out} already holds a plan with other settings; drop the plan options or use "
                        f"a new folder (only --garments may grow, from {plan.garments})."
                    ) from None
                return new
        return plan
    plan = Plan(**given)
    init_dataset(out, plan)
    return plan


@app.command("init")
def init(
    out: Path = typer.Argument(..., help="Dataset folder."),
    garments: Optional[int] = _plan_option("garments"),
    seed: Optional[int] = _plan_option("seed"),
    kinds: Optional[str] = _plan_option("kinds", suffix="(comma-separated)", shown="all"),
    sequences_per_garment: Optional[int] = _plan_option("sequences_per_garment"),
    seconds: Optional[float] = _plan_option("seconds"),
    fps: Optional[float] = _plan_option("fps"),
    vertices: Optional[int] = _plan_option("garment_vertices", "--vertices"),
    drape_seconds: Optional[float] = _plan_option("drape_seconds", suffix="(s)"),
    substeps: Optional[int] = _plan_option("substeps"),
    iterations: Optional[int] = _plan_option("iterations"),
    edge: Optional[float] = _plan_option("garment_edge", "--edge"),
    max_vertices: Optional[int] = _plan_option("garment_max_vertices", "--max-vertices"),
    max_blend_accel: Optional[float] = _plan_option("max_blend_accel"),
) -> None:
    """Write the dataset plan (plan.json); everything after is a function of it."""
    plan = _plan(
        out,
        garments=garments,
        seed=seed,
        kinds=kinds,
        sequences_per_garment=sequences_per_garment,
        seconds=seconds,
        fps=fps,
        garment_vertices=vertices,
        drape_seconds=drape_seconds,
        substeps=substeps,
        iterations=iterations,
        garment_edge=edge,
        garment_max_vertices=max_vertices,
        max_blend_accel=max_blend_accel,
    )
    typer.echo(f"{out / 'plan.json'}: {plan.garments} garments × {plan.sequences_per_garment} sequences")


@app.command("garments")
def garments(
    out: Path = typer.Argument(..., help="Dataset folder (created with its plan if new)."),
    only: Optional[str] = typer.Option(None, "--only", help="Garment indices to make: 3, 0-9 or 1,4,7 (default all)."),
    garments: Optional[int] = _plan_option("garments", prefix="Plan:", suffix="(new folders only)"),
    seed: Optional[int] = _plan_option("seed", prefix="Plan:", suffix="(new folders only)"),
    kinds: Optional[str] = _plan_option(
        "kinds", prefix="Plan:", suffix="(comma-separated; new folders only)", shown="all"
    ),
    vertices: Optional[int] = _plan_option("garment_vertices", "--vertices", prefix="Plan:"),
    drape_seconds: Optional[float] = _plan_option("drape_seconds", prefix="Plan:", suffix="(s)"),
) -> None:
    """Build and drape the plan's garments (skips finished ones)."""
    from deepcloth.synth.dataset import build_manifest, make_garment

    plan = _plan(out, garments=garments, seed=seed, kinds=kinds, garment_vertices=vertices, drape_seconds=drape_seconds)
    idx = _indices(only, plan.garments)
    counts = {"accepted": 0, "rejected": 0}
    with progress_bar() as prog:
        task = prog.add_task("garments", total=len(idx))
        for i in idx:
            rec = make_garment(out, plan, i)
            counts[rec["status"]] += 1
            prog.update(task, advance=1, description=f"garments ({rec['name']} {rec.get('label', '')} {rec['status']})")
    if only is None:
        build_manifest(out)
    typer.echo(f"garments: {counts['accepted']} accepted, {counts['rejected']} rejected")


@app.command("sequences")
def sequences(
    out: Path = typer.Argument(..., help="Dataset folder with its garments made."),
    only: Optional[str] = typer.Option(None, "--only", help="Garment indices whose sequences to make (default all)."),
) -> None:
    """Simulate the plan's sequences (skips finished ones); writes the manifest at the end."""
    from deepcloth.synth.dataset import build_manifest, load_plan, make_sequence

    plan = load_plan(out)
    idx = _indices(only, plan.garments)
    counts = {"accepted": 0, "rejected": 0}
    with progress_bar() as prog:
        task = prog.add_task("sequences", total=len(idx) * plan.sequences_per_garment)
        for i in idx:
            if not (out / "garments" / f"g{i:05d}.json").is_file():
                raise InputError(f"Garment g{i:05d} is not made yet: run `deepcloth synth garments {out}` first.")
            for j in range(plan.sequences_per_garment):
                rec = make_sequence(out, plan, i, j)
                counts[rec["status"]] += 1
                prog.update(task, advance=1, description=f"sequences ({rec['name']} {rec['motion']} {rec['status']})")
    if only is None:
        build_manifest(out)
    typer.echo(f"sequences: {counts['accepted']} accepted, {counts['rejected']} rejected")


@app.command("manifest")
def manifest(
    out: Path = typer.Argument(..., help="Dataset folder."),
    verify: bool = typer.Option(False, help="Also check every shard's sha256."),
    rebuild: bool = typer.Option(True, help="Rebuild it from the records (--no-rebuild: check the one there)."),
) -> None:
    """Write manifest.json (accepted shards with sha256, splits, totals)."""
    from deepcloth.synth.dataset import build_manifest, read_record, verify_manifest

    man = build_manifest(out) if rebuild else read_record(out / "manifest.json")
    if man is None:
        raise MissingInputError(f"{out} has no manifest.json.")
    t = man["totals"]
    typer.echo(
        f"{out / 'manifest.json'}: {t['garments']} garments, {t['sequences']} sequences, {t['frames']} frames, "
        f"{len(man['rejected'])} rejected"
    )
    if verify:
        bad = verify_manifest(out)
        if bad:
            raise InputError(f"{len(bad)} shards do not match their hashes, first {bad[0]}.")
        typer.echo("all shard hashes match")


@app.command("subset")
def subset(
    src: Path = typer.Argument(..., help="Dataset folder."),
    dst: Path = typer.Argument(..., help="Folder for the copy (e.g. data/synth_test)."),
    split: str = typer.Option("test", help="Which split to take garments from."),
    per_kind: int = typer.Option(1, help="Garments per kind."),
    max_frames: Optional[int] = typer.Option(None, help="Cut every sequence to its first N stored frames."),
) -> None:
    """Copy a small fixed split (garments, their sequences, plan, manifest with hashes) out of a dataset."""
    from deepcloth.synth.dataset import subset_dataset

    man = subset_dataset(src, dst, split=split, per_kind=per_kind, max_frames=max_frames)
    t = man["totals"]
    typer.echo(f"{dst / 'manifest.json'}: {t['garments']} garments, {t['sequences']} sequences, {t['frames']} frames")


@app.command("prepare")
def prepare(
    out: Path = typer.Argument(..., help="Dataset folder (with manifest.json)."),
    config: Optional[Path] = typer.Option(
        None, "--config", help="YAML config file; its representation: section applies."
    ),
    sets: list[str] = typer.Option([], "--set", help="representation.KEY=VALUE (e.g. representation.resolution=64)."),
) -> None:
    """Turn the accepted shards into training-ready map tensors (prepared/r<R>-<config hash>/)."""
    from deepcloth.pipeline.config import resolve
    from deepcloth.pipeline.registry import section_classes
    from deepcloth.synth.prepare import count_items, describe, prepare_dataset, prepared_dir

    cfg = resolve(section_classes(), config, sets)["representation"]
    n = count_items(out)
    with progress_bar() as prog:
        task = prog.add_task("prepare", total=n)
        index = prepare_dataset(
            out, cfg, progress=lambda name: prog.update(task, advance=1, description=f"prepare ({name})")
        )
    typer.echo(f"{prepared_dir(out, cfg)}: {describe(index)}")


@app.command("stats")
def stats(
    out: Path = typer.Argument(..., help="Dataset folder."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the figures as JSON."),
) -> None:
    """Throughput, rejections, penetration/stretch and style coverage of a dataset."""
    import json

    from deepcloth.synth.report import dataset_stats, format_stats

    st = dataset_stats(out)
    typer.echo(format_stats(st))
    if json_out:
        json_out.write_text(json.dumps(st, indent=1))


@app.command("preview")
def preview(
    out: Path = typer.Argument(..., help="Dataset folder."),
    picture: Path = typer.Option(..., "--out", help="Contact sheet to write (.png)."),
    which: str = typer.Option("rest", help="'rest' (draped), 'built' (before the drape) or 'both'."),
    cols: int = typer.Option(6, help="Pictures per row."),
    limit: int = typer.Option(36, help="At most this many garments."),
) -> None:
    """Contact sheet of the dataset's garments on their bodies."""
    from deepcloth.synth.report import garment_sheet

    garment_sheet(out, picture, which=which, cols=cols, limit=limit)
    typer.echo(str(picture))


@app.command("gallery")
def gallery(
    picture: Path = typer.Option(..., "--out", help="Contact sheet to write (.png)."),
    vertices: int = typer.Option(2500, help="Target garment vertex count."),
) -> None:
    """Garments at the extremes of their style parameters (as built, before the drape)."""
    from deepcloth.synth.report import style_gallery

    style_gallery(picture, target_vertices=vertices)
    typer.echo(str(picture))


@app.command("video")
def video(
    out: Path = typer.Argument(..., help="Dataset folder."),
    sequence: str = typer.Argument(..., help="Sequence name, e.g. g00003_s00."),
    movie: Path = typer.Option(..., "--out", help="Video (.mp4) or contact sheet (.png) to write."),
    size: int = typer.Option(480, help="Frame size in pixels."),
) -> None:
    """Render a simulated sequence (body + garment) as an MP4 or a contact sheet of frames."""
    from deepcloth.synth.report import sequence_video

    sequence_video(out, sequence, movie, size=size)
    typer.echo(str(movie))


if __name__ == "__main__":
    app()
