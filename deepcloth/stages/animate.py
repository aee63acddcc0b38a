"""animate: the encoded garments on the fitted body, played by a motion, collisions resolved.

Method ``lbs`` (library: ``deepcloth.garment.animation``): the clip starts from the scan's fitted
pose, each garment is skinned with weights from the body under it, then pushed out of the body
frame by frame (``deepcloth.garment.collision``). Method ``animnet`` (``animate_animnet``, paper
section 7): AnimNet corrects each frame's skinned shift map, the maps decode onto the garment's own
mesh, then the same collision resolving. Everything is written in the user's frame (the
scan's own units and axes; cleanup's transform undone), so frame 0 overlays the input scan:

- ``animation.glb``: the body and every garment, one morph target per frame (a point cache glTF
  allows), named nodes and one material per garment;
- ``<name>.ply`` (frame 0) with ``<name>.pc2`` and ``<name>.mdd`` point caches for Blender's Mesh
  Cache modifier, for ``body`` and every garment; ``frames/<garment>_<k>.ply`` one PLY per frame;
- ``preview.mp4`` (front and side), ``frames.png`` (a contact sheet) and ``metrics.json``."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np

from deepcloth.body.fit import FitResult
from deepcloth.errors import InputError, StorageError
from deepcloth.export.gltf import AnimatedMesh, write_animated_glb
from deepcloth.export.pointcache import write_mdd, write_pc2
from deepcloth.garment.animation import TposeGarment, animate_animnet, animate_lbs, scan_motion
from deepcloth.garment.collision import CollisionConfig, intersection_volume
from deepcloth.garment.types import label_index
from deepcloth.geometry import edge_manifold_faces
from deepcloth.pipeline.stage import Context
from deepcloth.render.offscreen import VIEWS, view_frame
from deepcloth.render.palette import BODY_COLOR, LABEL_COLOURS
from deepcloth.render.sheets import contact_sheet, render
from deepcloth.render.video import write_video
from deepcloth.scan import io
from deepcloth.scan.frame import Frame
from deepcloth.stages.encode import read_encoded

NAME = "animate"
VERSION = 3
SECTIONS: tuple[str, ...] = ("body",)
INPUTS = {"garments": "edit.garments", "fit": "align.fit", "frame": "cleanup.frame"}
OUTPUTS = {"glb": "animation.glb", "video": "preview.mp4", "sheet": "frames.png", "metrics": "metrics.json"}
FILE_FIELDS = ("motion",)
"""Config fields that may name a file: its content is part of the cache key."""
PENETRATING_SHARE = 0.005
"""A frame penetrates when more than this share of a garment's vertices is deeper than ``depth``."""


@dataclass(frozen=True)
class Config(CollisionConfig):
    """The motion, the skinning and the collision resolving (``CollisionConfig``'s fields)."""

    method: Literal["lbs", "animnet"] = "lbs"
    """How garments move: 'lbs' (skinning with the body's weights + collision resolving) or
    'animnet' (AnimNet corrects the skinned garment frame by frame, then the same collision
    resolving; docs/animnet.md)."""
    weights_body_atlas: str = ""
    """AnimNet weights (.safetensors) for upper garments, pants and jumpsuits ('' = the shipped ones)."""
    weights_cylinder: str = ""
    """AnimNet weights for skirts and dresses ('' = the shipped ones)."""
    motion: str = "walk"
    """A built-in clip (``deepcloth motion list``; a short name such as 'walk' picks the one clip
    it ends), or a .bvh, DeepMimic .txt or pose .npz file."""
    fps: float = 30.0
    """Frames per second of the animation."""
    seconds: float = 3.0
    """Length of the clip excerpt after the blend from the scan's pose."""
    start: float = 0.0
    """Where the excerpt starts in the clip (s)."""
    frames: int = 0
    """Cut the animation to this many frames (0: all of blend + excerpt)."""
    blend_seconds: float = 0.5
    """Blend from the scan's fitted pose into the clip's first frame."""
    weight_smoothing: float = 0.03
    """Metres over which the body's skinning weights are diffused across a garment."""
    loose_weight_smoothing: float = 0.15
    """The same for skirts and dresses (they follow both legs instead of tearing between them)."""
    resolve: bool = True
    """Resolve garment-body collisions (False: plain skinning, for comparison)."""
    frame_plys: bool = True
    """Write one PLY per frame per garment in ``frames/``."""
    glb_normals: bool = False
    """Write per-frame normals into the GLB (smooth shading that follows the motion, twice the
    file size); without, viewers shade flat."""
    video_size: int = 320
    """Height in pixels of each view of the preview video (0: no rendering; the files are still
    written, as a still of frame 0)."""


def weights_path(cfg: Config, layout: str) -> Path:
    """The AnimNet weights a layout's garments are animated with."""
    given = cfg.weights_body_atlas if layout == "body_atlas" else cfg.weights_cylinder
    return (
        Path(given).expanduser()
        if given
        else Path(__file__).resolve().parents[1] / "weights" / f"animnet_{layout}.safetensors"
    )


def weights(cfg: Config) -> list[Path]:
    """The weights files this config loads (their hashes are part of the cache key)."""
    if cfg.method != "animnet":
        return []
    return [p for p in (weights_path(cfg, lay) for lay in ("body_atlas", "cylinder")) if p.is_file()]


def load_networks(cfg: Config, layouts: set[str]) -> dict:
    """AnimNet per layout family the garments need (MissingInputError when weights are missing)."""
    from deepcloth.errors import MissingInputError
    from deepcloth.nets.animnet import load

    nets = {}
    for lay in sorted(layouts):
        path = weights_path(cfg, lay)
        if not path.is_file():
            raise MissingInputError(
                f"animate.method animnet needs AnimNet weights for the {lay} layout and {path} does not exist; "
                "train them (`deepcloth train animnet`) or use animate.method lbs."
            )
        nets[lay] = load(path)
    return nets


def collision_config(cfg: Config) -> CollisionConfig:
    return CollisionConfig(**{f.name: getattr(cfg, f.name) for f in fields(CollisionConfig)})


def _user(frame: Frame, frames: np.ndarray) -> np.ndarray:
    t, n = frames.shape[:2]
    return frame.invert(frames.reshape(-1, 3)).reshape(t, n, 3)


def _turned_up(frame: Frame, user_frames: np.ndarray) -> np.ndarray:
    """User-frame points with the user's up axis turned to +Z (units kept): what the GLB writer
    turns into glTF's +Y up."""
    t, n = user_frames.shape[:2]
    return frame.rotate_normals(user_frames.reshape(-1, 3)).reshape(t, n, 3).astype(np.float32)


def _colour(name: str) -> tuple[float, float, float]:
    return tuple(float(c) for c in LABEL_COLOURS[label_index(name)])


def _pictures(anim, garments, cfg: Config, out: Path, advance) -> None:
    """preview.mp4 (front and side, one window for the whole clip) and the frames.png sheet."""
    t = anim.body.shape[0]
    meshes_at = lambda k: (
        [(anim.body[k], anim.body_faces, BODY_COLOR)]
        + [(anim.garments[g.name][k], g.faces, _colour(g.name)) for g in garments]
    )
    size = max(int(cfg.video_size), 64)
    stride = 1 if cfg.video_size > 0 else max(t, 1)
    allv = [anim.body[k] for k in range(0, t, max(1, t // 12))]
    windows = {v: view_frame(allv, VIEWS[v]) for v in ("front", "side")}
    images = []
    for k in range(0, t, stride):
        m = meshes_at(k)
        row = [render(m, size, v, frame=windows[v], title=f"{k:04d}" if v == "front" else "") for v in windows]
        images.append(np.concatenate(row, axis=1))
        advance(1)
    write_video(images, out / OUTPUTS["video"], fps=anim.fps / stride)
    picks = np.unique(np.linspace(0, t - 1, min(t, 10)).round().astype(int))
    contact_sheet(
        [(f"frame {k}", meshes_at(k)) for k in picks], out / OUTPUTS["sheet"], cols=5, view="front34", cell=260
    )


def intersection_at_worst(anim, g) -> dict:
    """Volume of body ∩ thickened garment (cm³) before and after resolving, at the frame that
    penetrated most before (the edge-manifold subset of the garment's faces; a garment that still
    cannot be thickened into a closed shell gets the reason instead of numbers)."""
    st = anim.stats.get(g.name) or []
    k = int(np.argmax([s.deep_before for s in st])) if st else 0
    keep = edge_manifold_faces(g.faces)  # a stitched seam can leave an edge of three triangles
    f = g.faces[keep]
    try:
        before = intersection_volume(anim.skinned[g.name][k], f, anim.body[k], anim.body_faces)
        after = intersection_volume(anim.garments[g.name][k], f, anim.body[k], anim.body_faces)
    except InputError as err:
        return {"frame": k, "error": str(err)}
    return {
        "frame": k,
        "before_cm3": round(1e6 * before, 3),
        "after_cm3": round(1e6 * after, 3),
        "faces_left_out": int((~keep).sum()),
    }


def run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float | str]:
    body = ctx.body()
    fit = FitResult.from_json(Path(inputs["fit"]), body)
    frame = Frame.load(inputs["frame"])
    entries = read_encoded(Path(inputs["garments"]).parent)
    garments = []
    for e in entries:
        mesh = io.read_scan(e["mesh_path"])
        garments.append(TposeGarment(e["label"], e["type"], mesh.vertices, mesh.faces))
    maps = None
    if cfg.method == "animnet":
        from deepcloth.garment.maps import load_maps

        maps = [load_maps(e["maps_path"]) for e in entries]
    return animate_garments(garments, maps, body, fit, frame, cfg, out, ctx)


def animate_garments(garments, maps, body, fit, frame: Frame, cfg: Config, out: Path, ctx: Context) -> dict:
    """Animate T-pose ``garments`` (with their ``maps`` for the animnet method) on the fitted body and
    write every output of the stage into ``out``; returns the stage's metrics (``deepcloth retarget``
    calls this with another body's fit)."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    motion = scan_motion(
        cfg.motion,
        body,
        fit,
        fps=cfg.fps,
        seconds=cfg.seconds,
        start_seconds=cfg.start,
        blend_seconds=cfg.blend_seconds,
        frames=cfg.frames,
    )
    timings["motion"] = time.perf_counter() - t0
    n_frames = motion.num_frames
    common = dict(
        weight_smoothing=cfg.weight_smoothing,
        loose_weight_smoothing=cfg.loose_weight_smoothing,
        collision=collision_config(cfg),
        resolve=cfg.resolve,
    )
    with ctx.progress(f"animating {len(garments)} garments over {n_frames} frames", n_frames * len(garments)) as adv:
        if cfg.method == "animnet":
            nets = load_networks(cfg, {m.layout for m in maps})
            anim = animate_animnet(garments, maps, body, fit, motion, nets, progress=adv, **common)
        else:
            anim = animate_lbs(garments, body, fit, motion, progress=adv, **common)
    timings.update(anim.timings)
    # outputs in the user's frame
    t = time.perf_counter()
    body_user = _user(frame, anim.body).astype(np.float32)
    user = {g.name: _user(frame, anim.garments[g.name]).astype(np.float32) for g in garments}
    meshes = [AnimatedMesh("body", anim.body_faces, body_user, tuple(BODY_COLOR))]
    meshes += [AnimatedMesh(g.name, g.faces, user[g.name], _colour(g.name)) for g in garments]
    # the GLB in the scan's units and horizontal layout with its up axis turned to glTF's +Y: a Y-up
    # scan's coordinates go in unchanged (it overlays exactly), a Z-up scan stands upright too
    upright = [AnimatedMesh(m.name, m.faces, _turned_up(frame, m.frames), m.color) for m in meshes]
    write_animated_glb(out / OUTPUTS["glb"], upright, anim.fps, normals=cfg.glb_normals)
    for m in meshes:
        io.write_mesh(out / f"{m.name}.ply", m.frames[0], m.faces)
        write_pc2(out / f"{m.name}.pc2", m.frames)
        write_mdd(out / f"{m.name}.mdd", m.frames, anim.fps)
    if cfg.frame_plys:
        (out / "frames").mkdir(exist_ok=True)
        for g in garments:
            for k in range(n_frames):
                io.write_mesh(out / "frames" / f"{g.name}_{k:04d}.ply", user[g.name][k], g.faces)
    timings["writing"] = time.perf_counter() - t
    t = time.perf_counter()
    with ctx.progress("rendering the preview", n_frames if cfg.video_size > 0 else 1) as adv:
        _pictures(anim, garments, cfg, out, adv)
    timings["rendering"] = time.perf_counter() - t
    # penetration, per frame and garment
    per_frame = []
    before_frames, after_frames = set(), set()
    for g in garments:
        for k, st in enumerate(anim.stats.get(g.name, [])):
            per_frame.append({"garment": g.name, "frame": k, **st.to_dict()})
            if st.deep_before > PENETRATING_SHARE:
                before_frames.add(k)
            if st.deep_after > PENETRATING_SHARE:
                after_frames.add(k)
    volume = {g.name: intersection_at_worst(anim, g) for g in garments}
    per_garment_frame_s = sum(
        timings.get(k, 0.0) for k in ("skinning", "network", "decoding", "collision", "writing")
    ) / max(n_frames, 1)
    doc = {
        "frames": n_frames,
        "method": cfg.method,
        "fps": anim.fps,
        "motion": motion.name,
        "blend_frames": int(motion.rest_frames),
        "garments": [{"name": g.name, "type": g.garment_type, "vertices": int(len(g.vertices))} for g in garments],
        "penetrating_frames_before": len(before_frames),
        "penetrating_frames_after": len(after_frames),
        "penetrating_share": PENETRATING_SHARE,
        "depth_mm": 1e3 * cfg.depth,
        "ms_per_frame": round(1e3 * per_garment_frame_s, 2),
        "ms_per_frame_per_garment": round(1e3 * per_garment_frame_s / max(len(garments), 1), 2),
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "intersection_volume": volume,
        "per_frame": per_frame,
    }
    try:
        (out / OUTPUTS["metrics"]).write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as err:
        raise StorageError(f"Cannot write {out / OUTPUTS['metrics']}: {err.strerror or err}.") from err
    worst_after = max([s["deep_after"] for s in per_frame], default=0.0)
    return {
        "frames": n_frames,
        "motion": motion.name,
        "penetrating_frames_before": len(before_frames),
        "penetrating_frames_after": len(after_frames),
        "worst_deep_share_after": round(float(worst_after), 5),
        "ms_per_frame": doc["ms_per_frame"],
    }
