"""`deepcloth synth scans`: a set of virtual scans with their ground truth (body, labels, garments)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from deepcloth.commands.synth import dataclass_option, dataclass_values
from deepcloth.errors import UsageError

_SCAN = ("deepcloth.synth.virtual_scan", "ScanConfig")


def scans(
    out: Path = typer.Argument(..., help="Folder to write scan_000/, scan_001/, ... into."),
    count: int = typer.Option(8, "--count", "-n", help="How many scans."),
    seed: int = typer.Option(0, help="Seed of shapes, poses, yaw and sensor noise."),
    outfits: Optional[str] = typer.Option(
        None,
        help="Comma-separated outfits to cycle through (default: the procedural ones): "
        "tshirt_pants, longsleeve_shorts, tank_skirt, dress, loose_tshirt_shorts; or the "
        "bundled MakeHuman outfits: mh_male_casualsuit01, mh_male_casualsuit02, "
        "mh_male_casualsuit03, mh_female_casualsuit01, mh_female_sportsuit01; or tops that fit "
        "like a second skin: tight_longsleeve_pants, tight_tank_shorts.",
    ),
    colour: bool = typer.Option(
        False, "--colour/--no-colour", help="Record colour (each part painted; scan.ply gets vertex colours)."
    ),
    cameras: Optional[int] = dataclass_option(*_SCAN, "cameras_per_ring", "--cameras", suffix="(3 rings)"),
    noise_mm: Optional[float] = dataclass_option(*_SCAN, "noise_mm", suffix="(mm)"),
    poisson_depth: Optional[int] = dataclass_option(*_SCAN, "poisson_depth"),
) -> None:
    """Dress random Anny bodies, scan them with virtual depth cameras (noise, occlusion holes),
    Poisson-reconstruct, and save scan.ply with its truth (truth.json, truth.npz, labels.npy,
    part_*.ply). Complete scans already in OUT are kept."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from deepcloth.body import load_body
    from deepcloth.synth.virtual_scan import ScanConfig, make_scan_set

    given = dataclass_values(ScanConfig, cameras_per_ring=cameras, noise_mm=noise_mm, poisson_depth=poisson_depth)
    cameras, noise_mm, poisson_depth = given["cameras_per_ring"], given["noise_mm"], given["poisson_depth"]
    if count < 1:
        raise UsageError("--count must be at least 1.")
    if cameras < 1 or poisson_depth < 5 or noise_mm < 0:
        raise UsageError("Use at least 1 camera, a Poisson depth of at least 5 and a noise >= 0.")
    names = tuple(s.strip() for s in outfits.split(",")) if outfits else None
    cfg = ScanConfig(**given, colour=colour)
    body = load_body("anny")
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()) as bar:
        task = bar.add_task("virtual scans", total=count)
        folders = make_scan_set(body, out, count, seed, names, cfg, progress=lambda n=1: bar.advance(task, n))
    typer.echo(f"{len(folders)} virtual scans in {out}")
