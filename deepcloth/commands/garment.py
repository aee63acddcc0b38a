"""``deepcloth garment …``: a garment's UV maps, and pictures of maps.

deepcloth garment maps --makehuman male_casualsuit02 --out maps/      # bundled CC0 outfits
deepcloth garment maps --makehuman-dir ~/mh/clothes jeans01 --out maps/  # any MakeHuman outfit
deepcloth garment maps shirt.ply --type tshirt --out maps/            # your T-posed garment
deepcloth garment show maps/male_casualsuit02_upper.npz                 # PNGs of a map file
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from deepcloth.errors import InputError, MissingInputError
from deepcloth.garment.types import GarmentType

app = typer.Typer(
    help="Garment UV maps (paper sections 4, 5, 9): make them from garment meshes and picture them.",
    no_args_is_help=True,
)


def _pictures(maps, body, stem: Path) -> list[Path]:
    import trimesh

    from deepcloth.garment import maps_to_mesh
    from deepcloth.render.maps import save_garment_over_body_png, save_map_png

    body_mesh = trimesh.Trimesh(body.tpose_vertices(maps.shape), body.faces, process=False)
    rec = maps_to_mesh(maps, body, maps.shape)
    return [
        save_map_png(maps, stem.with_name(stem.name + "_maps.png")),
        save_garment_over_body_png(rec, body_mesh, stem.with_name(stem.name + "_garment.png")),
    ]


@app.command("maps")
def maps_command(
    mesh: Optional[Path] = typer.Argument(
        None, help="A garment mesh in the T-pose of the default Anny body (metres, Z up)."
    ),
    garment_type: str = typer.Option(
        "upper",
        "--type",
        "-t",
        help=", ".join(t.value for t in GarmentType) + ".",
    ),
    makehuman: list[str] = typer.Option(
        [], "--makehuman", "-m", help="Use the bundled CC0 MakeHuman outfit(s) instead (e.g. male_casualsuit02)."
    ),
    makehuman_dir: Optional[Path] = typer.Option(
        None,
        "--makehuman-dir",
        help="Read MakeHuman outfits from this folder: the argument (or --makehuman) names one "
        "(DIR/NAME/NAME.mhclo + .obj, or DIR/NAME.mhclo); without a name, DIR's one outfit or all of them.",
    ),
    layers: str = typer.Option(
        "outer",
        "--layers",
        help="MakeHuman pieces with a hidden layer (collar, jacket over shirt): outer (keep the outer "
        "surface), split (the hidden layer as its own garment) or all (keep both in one map).",
    ),
    resolution: Optional[int] = typer.Option(
        None, "--resolution", "-r", help="Map size R (default: the representation config's resolution)."
    ),
    out: Path = typer.Option(Path("maps"), "--out", "-o", help="Folder for the .npz maps and their pictures."),
    pictures: bool = typer.Option(True, "--pictures/--no-pictures", help="Also write the map and garment PNGs."),
) -> None:
    """Make the T-pose UV maps of garments (mask, distance/position map, bi-distance field)."""
    import trimesh

    from deepcloth.body import load_body
    from deepcloth.garment import save_maps, tpose_maps

    body = load_body("anny")
    items: list[tuple[str, object, str]] = []
    if makehuman_dir is not None or makehuman:
        from deepcloth.garment.makehuman import OUTFITS, list_outfits, load_garments

        tpose = body.tpose_vertices()
        if makehuman_dir is not None:
            names = [*makehuman, *([str(mesh)] if mesh is not None else [])]
            if names:
                garments = load_garments(body, outfits=names, root=makehuman_dir, layers=layers)
            elif len(direct := sorted(p for p in makehuman_dir.glob("*.mhclo") if p.is_file())) == 1:
                garments = load_garments(body, outfits=direct, layers=layers)  # DIR holds one outfit
            else:
                garments = []
                for name in list_outfits(makehuman_dir):  # every outfit in DIR
                    try:
                        garments += load_garments(body, outfits=[name], root=makehuman_dir, layers=layers)
                    except InputError as err:  # one unusable outfit does not stop the others
                        typer.echo(f"skipped {name}: {err}")
                if not garments:
                    raise InputError(f"no usable MakeHuman outfit in {makehuman_dir}.")
        else:
            unknown = [o for o in makehuman if o not in OUTFITS]
            if unknown:
                raise InputError(
                    f"unknown MakeHuman outfit {unknown[0]!r}; the bundled ones are: {', '.join(OUTFITS)} "
                    "(--makehuman-dir DIR reads others)."
                )
            garments = load_garments(body, outfits=tuple(makehuman), layers=layers)
        for g in garments:
            items.append((g.name.replace("/", "_"), g.on_body(tpose), g.kind))
    elif mesh is not None:
        if not mesh.exists():
            raise MissingInputError(f"garment mesh {mesh} does not exist.")
        from deepcloth.scan.io import read_scan

        scan = read_scan(mesh)
        if scan.kind != "mesh":
            raise InputError(f"{mesh} has no faces; a garment must be a mesh.")
        items.append((mesh.stem, trimesh.Trimesh(scan.vertices, scan.faces, process=False), garment_type))
    else:
        raise InputError("give a garment mesh, --makehuman OUTFIT or --makehuman-dir DIR [NAME].")
    out.mkdir(parents=True, exist_ok=True)
    for name, garment, kind in items:
        maps = tpose_maps(garment, body, kind=kind, resolution=resolution)
        path = out / f"{name}.npz"
        save_maps(maps, path)
        typer.echo(f"{path}  ({kind}, {maps.layout}, R={maps.resolution}, {int(maps.mask.sum())} texels)")
        if pictures:
            for p in _pictures(maps, body, out / name):
                typer.echo(f"  {p}")


@app.command("show")
def show(
    maps_file: Path = typer.Argument(..., help="A map file written by `deepcloth garment maps` (.npz)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Stem of the PNGs (default: next to the map file)."),
) -> None:
    """Picture a map file: mask, bi-distance field, distance map, and the garment over the body."""
    from deepcloth.body import load_body
    from deepcloth.garment import load_maps

    if not maps_file.exists():
        raise MissingInputError(f"map file {maps_file} does not exist.")
    maps = load_maps(maps_file)
    stem = out if out is not None else maps_file.with_suffix("")
    for p in _pictures(maps, load_body("anny"), Path(stem)):
        typer.echo(str(p))
