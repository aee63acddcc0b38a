"""`deepcloth motion ...`: list, inspect, retarget and preview body motions."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from deepcloth.errors import UsageError

app = typer.Typer(no_args_is_help=True, help="Import (BVH, DeepMimic), retarget and preview body motions.")


def _body():
    from deepcloth.body import BodyConfig, load_body

    return load_body(BodyConfig())  # the one rig (deepcloth.body.RIG)


def _shape(body, spec: Optional[str]):
    """'gender=1,weight=0.7' → shape vector (missing values at 0.5)."""
    if not spec:
        return None
    vals = {}
    try:
        for part in spec.split(","):
            k, v = part.split("=", 1)
            vals[k.strip()] = float(v)
    except ValueError:
        raise UsageError(f"Cannot read the body shape {spec!r}: use e.g. gender=1,weight=0.7.") from None
    return body.shape_from_dict(vals)


@app.command("list")
def list_() -> None:
    """Built-in clips and procedural motions."""
    from deepcloth.body.motion import builtin_clips, motion_names

    clips = builtin_clips()
    for n in motion_names():
        typer.echo(f"{n:28s} {clips[n].name if n in clips else '(procedural)'}")


@app.command("info")
def info(clip: str = typer.Argument(..., help="A .bvh / DeepMimic file or a built-in name.")) -> None:
    """Skeleton and timing of a motion file as read (before retargeting)."""
    from deepcloth.body.motion import builtin_clips, read_clip

    path = builtin_clips().get(clip, Path(clip))
    c = read_clip(path)
    typer.echo(
        f"{c.name}: {len(c.joint_names)} joints ({c.scheme} names), {c.num_frames} frames at {c.fps:.2f} fps "
        f"({(c.num_frames - 1) / c.fps:.2f} s), ~{c.unit_m:.4f} m per unit, loop={c.loop}"
    )


@app.command("show")
def show(
    clip: str = typer.Argument(..., help="A .bvh / DeepMimic file, a built-in name or procedural:NAME."),
    out: Path = typer.Option(..., "--out", help="preview.png (contact sheet of frames) or preview.mp4 (video)."),
    fps: float = typer.Option(30.0, help="Resample to this frame rate."),
    seconds: Optional[float] = typer.Option(None, help="Only this many seconds of the clip."),
    start: float = typer.Option(0.0, help="Start time in the clip, seconds."),
    frames: int = typer.Option(12, help="Contact sheet: number of frames shown."),
    shape: Optional[str] = typer.Option(None, help="Body phenotype, e.g. gender=1,weight=0.7,height=0.3."),
    blend: float = typer.Option(0.0, help="Blend from the T-pose over this many seconds first."),
    size: int = typer.Option(360, help="Picture size per frame, pixels."),
) -> None:
    """Render the retargeted body: a contact sheet of frames (.png) or a video (.mp4)."""
    import numpy as np

    from deepcloth.body.motion import load_motion
    from deepcloth.render.palette import BODY_COLOR
    from deepcloth.render.sheets import contact_sheet, render_frames
    from deepcloth.render.video import write_video

    body = _body()
    s = _shape(body, shape)
    m = load_motion(clip, body, s, fps=fps, seconds=seconds, start_seconds=start, blend_seconds=blend)
    verts = body.forward(m.pose, s, m.translation).vertices
    suffix = out.suffix.lower()
    if suffix == ".mp4":
        imgs = render_frames(
            [[(v, body.faces, BODY_COLOR)] for v in verts],
            size=size,
            view="front34",
            titles=[f"{m.name} {i}/{len(verts) - 1}" for i in range(len(verts))],
        )
        write_video(imgs, out, fps=m.fps)
    elif suffix == ".png":
        idx = np.linspace(0, len(verts) - 1, min(frames, len(verts))).astype(int)
        contact_sheet(
            [(f"{m.name} t={i / m.fps:.2f}s", [(verts[i], body.faces, BODY_COLOR)]) for i in idx],
            out,
            cols=min(6, len(idx)),
            view="front34",
            cell=size,
        )
    else:
        raise UsageError(f"Unknown preview format {out.suffix!r}: use .png or .mp4.")
    typer.echo(f"{out} ({m.num_frames} frames, {m.duration:.2f} s at {m.fps:g} fps)")


@app.command("export")
def export(
    clip: str = typer.Argument(..., help="A .bvh / DeepMimic file, a built-in name or procedural:NAME."),
    out: Path = typer.Option(..., "--out", help="The retargeted motion as .npz (pose, translation, fps, bones)."),
    fps: float = typer.Option(30.0, help="Resample to this frame rate."),
    seconds: Optional[float] = typer.Option(None, help="Only this many seconds of the clip."),
    shape: Optional[str] = typer.Option(None, help="Body phenotype, e.g. gender=1,weight=0.7."),
    blend: float = typer.Option(0.5, help="Blend from the T-pose over this many seconds first (0: none)."),
) -> None:
    """Retarget onto the one rig (Anny's own) and save pose / translation per frame."""
    import numpy as np

    from deepcloth.body.motion import load_motion
    from deepcloth.synth.dataset import write_shard

    body = _body()
    m = load_motion(clip, body, _shape(body, shape), fps=fps, seconds=seconds, blend_seconds=blend)
    write_shard(
        out,
        dict(
            pose=m.pose,
            translation=m.translation,
            fps=np.array(m.fps),
            bone_names=np.array(m.bone_names),
            rest_frames=np.array(m.rest_frames),
            floor_z=np.array(m.floor_z),
            name=np.array(m.name),
        ),
    )
    typer.echo(f"{out} ({m.num_frames} frames)")


if __name__ == "__main__":
    app()
