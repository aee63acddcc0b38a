"""Offscreen pictures of meshes, made by ray casting with open3d's RaycastingScene (embree).

Why not Filament (open3d's OffscreenRenderer)? On a machine without a GPU it runs on Mesa's
llvmpipe and took 10 s per 320×240 frame on the 2-core build machine under load; a ray-cast
picture of a 30k-triangle body at 480×480 takes tens of milliseconds, needs no display, EGL or
Vulkan, and gives the same image everywhere. Shading: Lambert with a key light and ambient term,
per-face normals, one colour per mesh (or per vertex), points drawn as small discs.

This is deepcloth's one renderer: stage pictures (``deepcloth show``), map pictures
(``deepcloth.render.maps``) and the pictures and videos of the training data
(``deepcloth.render.sheets``) all draw through :func:`render_array`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from deepcloth.errors import StageError
from deepcloth.render.palette import PALETTE

VIEWS = {
    "front": np.array([0.0, -1.0, 0.0]),
    "side": np.array([1.0, 0.0, 0.0]),
    "back": np.array([0.0, 1.0, 0.0]),
    "left": np.array([-1.0, 0.0, 0.0]),
    "three_quarter": np.array([0.7, -0.7, 0.0]),
    "top": np.array([0.0, -0.01, 1.0]),
    "front34": np.array([-np.sin(np.pi / 5), -np.cos(np.pi / 5), 0.0]),
}
"""View directions (from the scene to the eye) by name; Z is up and a body faces -Y."""


def _face_colors(mesh, color) -> np.ndarray:
    faces = np.asarray(mesh.faces)
    visual = getattr(mesh, "visual", None)
    vc = getattr(visual, "vertex_colors", None) if getattr(visual, "kind", None) == "vertex" else None
    if color is None and vc is not None and len(vc) == len(mesh.vertices):
        return np.asarray(vc, dtype=np.float64)[:, :3][faces].mean(1) / 255.0
    c = np.asarray(color if color is not None else PALETTE[0], dtype=np.float64)
    if c.ndim == 2 and len(c) == len(mesh.vertices):  # per-vertex RGB in [0, 1]
        return c[faces].mean(1)
    return np.broadcast_to(c[:3], (len(faces), 3))


def render_views(
    meshes: Sequence[tuple[object, object]],
    path: Path,
    views: Sequence[str] = ("front", "side"),
    size: int = 480,
    points: Sequence[tuple[np.ndarray, Sequence[float]]] = (),
    background: float = 1.0,
) -> Path:
    """Render meshes (anything with ``.vertices``/``.faces``), each with a colour (RGB, per-vertex
    RGB array, or None for its own vertex colours), from the named views side by side into one
    PNG. Z is up; 'front' looks along +Y at a body that faces -Y."""
    from PIL import Image

    images = [render_array(meshes, VIEWS[v], size, points, background) for v in views]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(images, axis=1)).save(path)
    return path


def view_basis(direction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, right, up) unit vectors of an orthographic view: ``d`` from the scene to the eye, image
    x along ``right``, image y (upwards) along ``up`` (Z, or Y when looking along Z)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    right = np.cross(up, d)
    right /= np.linalg.norm(right)
    up = np.cross(d, right)
    return d, right, up


def view_frame(vertices, direction, margin: float = 1.06) -> tuple[np.ndarray, float]:
    """The tightest square window (centre (3,), half width) around ``vertices`` (a (N, 3) array or a
    list of them, e.g. every frame of a sequence) seen from ``direction``, widened by ``margin``:
    pass it as ``render_array(frame=...)`` to frame several pictures alike (a video)."""
    v = np.concatenate(
        [
            np.asarray(x, dtype=np.float64).reshape(-1, 3)
            for x in (vertices if isinstance(vertices, (list, tuple)) else [vertices])
        ]
    )
    d, right, up = view_basis(direction)
    u, w, z = v @ right, v @ up, v @ d
    cu, cw, cz = (u.min() + u.max()) / 2, (w.min() + w.max()) / 2, (z.min() + z.max()) / 2
    half = max(np.ptp(u), np.ptp(w)) / 2 * margin + 1e-6
    return right * cu + up * cw + d * cz, float(half)


def render_array(
    meshes, direction, size=480, points=(), background=1.0, frame: tuple[np.ndarray, float] | None = None
) -> np.ndarray:
    """One view as an (size, size, 3) uint8 image; ``direction`` points from the scene to the eye.
    ``frame`` (centre, half width) fixes the window (``view_frame``); by default it is the sphere
    around the scene's bounding box."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    face_rgb, face_n = [], []
    allv = []
    for mesh, color in meshes:
        v = np.asarray(mesh.vertices, dtype=np.float32)
        f = np.asarray(mesh.faces, dtype=np.uint32)
        if len(v) == 0 or len(f) == 0:
            continue
        scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        tri = v[f].astype(np.float64)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        face_n.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12))
        face_rgb.append(_face_colors(mesh, color))
        allv.append(v)
    for pts, _ in points:
        allv.append(np.asarray(pts, dtype=np.float32))
    if not allv:
        raise StageError("nothing to render.")
    allv = np.concatenate(allv)
    lo, hi = allv.min(0), allv.max(0)
    d, right, up = view_basis(direction)
    if frame is None:
        centre = (lo + hi) / 2
        radius = float(np.linalg.norm(hi - lo)) / 2 * 1.05 + 1e-6
        eye = radius * 4
    else:
        centre, radius = np.asarray(frame[0], dtype=np.float64), float(frame[1])
        eye = radius * 4 + float(np.abs((np.array([lo, hi]) - centre) @ d).max())  # in front of everything
    # orthographic camera: parallel rays along -d
    s = (np.arange(size) + 0.5) / size * 2 - 1
    gx, gy = np.meshgrid(s * radius, -s * radius)
    origins = centre + d * eye + gx[..., None] * right + gy[..., None] * up
    rays = np.concatenate([origins, np.broadcast_to(-d, origins.shape)], axis=-1).astype(np.float32)
    img = np.full((size, size, 3), background, dtype=np.float64)
    depth = np.full((size, size), np.inf)
    if face_n:
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        pid = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        light = right * -0.35 + up * 0.55 + d * 0.75
        light /= np.linalg.norm(light)
        for g in range(len(face_n)):
            sel = hit & (gid == g)
            n = face_n[g][pid[sel]]
            n = np.where((n @ d)[:, None] < 0, -n, n)  # two-sided
            lam = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
            img[sel] = face_rgb[g][pid[sel]] * lam[:, None]
        depth[hit] = t[hit]
    for pts, color in points:
        p = np.asarray(pts, dtype=np.float64) - centre
        u = ((p @ right) / radius + 1) / 2 * size
        w = ((-(p @ up)) / radius + 1) / 2 * size
        z = eye - p @ d
        iu, iw = u.astype(int), w.astype(int)
        ok = (iu >= 0) & (iu < size) & (iw >= 0) & (iw < size)
        iu, iw, z = iu[ok], iw[ok], z[ok]
        front = z <= depth[iw, iu] + radius * 0.01
        img[iw[front], iu[front]] = np.asarray(color, dtype=np.float64)[:3]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


class MeshView:
    """A bare vertices/faces pair for ``render_array`` (no trimesh processing, no copies)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = vertices
        self.faces = faces


def render_rows(
    rows: Sequence[Sequence[tuple[object, object]]], views: Sequence[str] = ("front", "side", "back"), size: int = 360
) -> np.ndarray:
    """One (rows × views) picture: each row a list of (mesh, colour) rendered together from every
    view (colours as in ``render_views``); returns an RGB uint8 array."""
    return np.concatenate(
        [np.concatenate([render_array(row, VIEWS[v], size) for v in views], axis=1) for row in rows], axis=0
    )
