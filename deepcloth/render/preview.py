"""``deepcloth show``: a PNG of a stage's artefacts."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import ModuleType

from deepcloth.errors import InputError
from deepcloth.render.offscreen import render_views
from deepcloth.render.palette import PALETTE

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".off", ".stl")


def preview_stage(mod: ModuleType, stage_dir: Path, out: Path) -> Path:
    """The stage's own ``show(stage_dir, out) -> Path`` if it has one; else its PNG output; else a
    render of every mesh it wrote (front, side and back views)."""
    out = Path(out)
    own = getattr(mod, "show", None)
    if callable(own):
        return Path(own(stage_dir, out))
    pngs = [f for f in mod.OUTPUTS.values() if f.endswith(".png")]
    if pngs:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(stage_dir / pngs[0], out)
        return out
    return render_files([stage_dir / f for f in mod.OUTPUTS.values() if f.endswith(MESH_SUFFIXES)], out)


def render_files(paths: list[Path], out: Path) -> Path:
    import trimesh

    meshes = []
    for i, p in enumerate(paths):
        m = trimesh.load(p, process=False, force="mesh")
        if len(m.faces) == 0:
            continue
        meshes.append((m, PALETTE[i % len(PALETTE)]))
    if not meshes:
        raise InputError("this stage wrote no mesh to picture.")
    return render_views(meshes, out, views=("front", "side", "back"))
