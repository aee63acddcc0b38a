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


# --------------------------------------------------------------------------- the garment space


def _space_for(layout: str, weights: Optional[Path]):
    from deepcloth.nets.space import GarmentSpace

    if weights is None:
        return GarmentSpace.load(layout=layout)
    p = weights / f"paramnet_{layout}.safetensors" if weights.is_dir() else weights
    if weights.is_dir() and not p.is_file():
        p = weights / layout / f"paramnet_{layout}.safetensors"
    return GarmentSpace.load(p, layout=layout)


def _read_code_or_maps(path: Path, body, garment_type: Optional[str], weights: Optional[Path]):
    """(space, z, type, body shape) of a code file (encode's <label>_code.npz), a map file (`garment
    maps`, encode's <label>_maps.npz) or a T-posed garment mesh (with --type)."""
    import numpy as np

    from deepcloth.garment import load_maps, tpose_maps
    from deepcloth.garment.types import garment_type as parse_type

    if not path.exists():
        raise MissingInputError(f"{path} does not exist.")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                keys = set(z.files)
                code = {k: z[k] for k in ("z", "layout", "type", "weights_sha256") if k in keys}
        except (OSError, ValueError) as err:
            raise InputError(f"Cannot read {path}: {err}.") from err
        if "z" in code:
            layout, kind = str(code["layout"]), str(code["type"])
            space = _space_for(layout, weights)
            if "weights_sha256" in code and space.path is not None:
                from deepcloth.pipeline import store

                if store.file_digest(space.path) != str(code["weights_sha256"]):
                    raise InputError(
                        f"{path} was coded with other ParamNet weights than {space.path}; pass those with --weights."
                    )
            maps_file = path.with_name(path.name.replace("_code.npz", "_maps.npz"))
            shape = load_maps(maps_file).shape if maps_file.is_file() else body.default_shape()
            return space, np.asarray(code["z"], dtype=np.float64), kind, shape
        maps = load_maps(path)
    else:
        from deepcloth.scan.io import read_scan

        scan = read_scan(path)
        if scan.kind != "mesh":
            raise InputError(f"{path} has no faces; a garment must be a mesh.")
        if garment_type is None:
            raise InputError(f"{path} is a mesh: say its garment type with --type.")

        class _M:
            vertices, faces = scan.vertices, scan.faces

        maps = tpose_maps(_M, body, kind=parse_type(garment_type).value)
    space = _space_for(maps.layout, weights)
    return space, space.encode([maps])[0], maps.garment_type, maps.shape


def _write_strip(meshes, body, shape, path: Path, colour=(0.85, 0.45, 0.3)) -> Path:
    import numpy as np

    from deepcloth.render.offscreen import VIEWS, MeshView, render_array
    from deepcloth.render.palette import BODY_COLOR
    from deepcloth.render.video import write_png

    bv = body.tpose_vertices(shape)
    cells = [
        render_array([(MeshView(bv, body.faces), BODY_COLOR), (MeshView(v, f), colour)], VIEWS["front"], 240)
        for v, f in meshes
    ]
    write_png(path, np.concatenate(cells, axis=1))
    return path


def _decode_meshes(space, zs, kind, shape, body):
    from deepcloth.garment.encode import decode_garment

    out = []
    for maps in space.decode(zs, kind, shape, body):
        try:
            v, f, _ = decode_garment(maps, body, shape)
        except InputError:
            import numpy as np

            v, f = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        out.append((v, f))
    return out


def _write_results(meshes, body, shape, out: Path, stem: str) -> tuple[int, Path]:
    """``out/<stem>_NN.ply`` for each mesh that decoded to triangles, and their strip image."""
    from deepcloth.scan.io import write_mesh

    out.mkdir(parents=True, exist_ok=True)
    kept = [(k, m) for k, m in enumerate(meshes) if len(m[1])]
    for k, (v, f) in kept:
        write_mesh(out / f"{stem}_{k:02d}.ply", v, f)
    return len(kept), _write_strip([m for _, m in kept], body, shape, out / "strip.png")


@app.command("interpolate")
def interpolate(
    a: Path = typer.Argument(
        ..., help="First garment: a code (encode's <label>_code.npz), a map file or a T-posed mesh."
    ),
    b: Path = typer.Argument(..., help="Second garment (same layout family as the first)."),
    steps: int = typer.Option(8, "--steps", "-n", help="Garments from a to b, both ends included."),
    garment_type: Optional[str] = typer.Option(None, "--type", "-t", help="Garment type of mesh arguments."),
    weights: Optional[Path] = typer.Option(
        None, "--weights", help="ParamNet weights file or folder (default: shipped)."
    ),
    out: Path = typer.Option(Path("interpolation"), "--out", "-o", help="Folder for the meshes and the strip image."),
) -> None:
    """Walk the garment space from a to b (paper Figs. 5, 12, 13): one T-pose mesh per step and a strip image."""
    import numpy as np

    from deepcloth.body import load_body

    if steps < 2:
        raise InputError("--steps must be at least 2 (the two ends).")
    body = load_body("anny")
    sa, za, ka, shape = _read_code_or_maps(a, body, garment_type, weights)
    sb, zb, kb, _ = _read_code_or_maps(b, body, garment_type, weights)
    if sa.layout != sb.layout:
        raise InputError(f"{a} is a {sa.layout} garment and {b} a {sb.layout} one; interpolate within one family.")
    ts = np.linspace(0.0, 1.0, steps)
    # through the PCA space (the paper's transitions), which the ends' own codes project onto
    s_a, s_b = sa.to_s(za), sa.to_s(zb)
    zs = np.stack([sa.to_z((1 - t) * s_a + t * s_b) for t in ts])
    n, strip = _write_results(_decode_meshes(sa, zs, ka, shape, body), body, shape, out, "step")
    typer.echo(f"{out}: {n} garments from {ka} to {kb}; {strip}")


@app.command("sample")
def sample(
    garment_type: str = typer.Option(
        ..., "--type", "-t", help="Garment type to sample (upper, shirt, pants, skirt, dress, jumpsuit…)."
    ),
    n: int = typer.Option(8, "-n", help="How many garments."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    spread: float = typer.Option(1.0, "--spread", help="Spread around the type's garments (standard deviations)."),
    weights: Optional[Path] = typer.Option(
        None, "--weights", help="ParamNet weights file or folder (default: shipped)."
    ),
    out: Path = typer.Option(Path("samples"), "--out", "-o", help="Folder for the meshes and the strip image."),
) -> None:
    """Sample garments of a type from the garment space: T-pose meshes on the default body and a strip image."""

    from deepcloth.body import load_body
    from deepcloth.garment.types import garment_type as parse_type

    if n < 1 or not spread > 0:
        raise InputError("-n must be ≥ 1 and --spread > 0.")
    gt = parse_type(garment_type)
    body = load_body("anny")
    space = _space_for(gt.layout, weights)
    s = space.sample(gt.value, n, seed=seed, spread=spread)
    shape = body.default_shape()
    n, strip = _write_results(_decode_meshes(space, space.to_z(s), gt.value, shape, body), body, shape, out, gt.value)
    typer.echo(f"{out}: {n} {gt.value} garments; {strip}")
