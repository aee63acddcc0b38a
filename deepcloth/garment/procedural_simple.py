"""Simple analytic garments and an analytic body, for tests and the representation bench.

These are not the training-data generator (that is ``deepcloth.synth``): offset shells of body
regions (a T-shirt-like shell over the torso and upper arms, pants over the legs), a skirt cone
around the hips, and :class:`CylinderBody`, a capped cylinder with a seamed UV atlas that follows
the ``BodyModel`` protocol, so that distances and masks have known answers.
"""

from __future__ import annotations

import numpy as np

from deepcloth.body.base import REGIONS, BodyOutput
from deepcloth.errors import ConfigError
from deepcloth.geometry import largest_component, vertex_normals


def tube_faces(rings: int, segments: int, flip: bool = False) -> np.ndarray:
    """Triangles of a (rings + 1) × segments grid of vertices closed around its second axis
    (ring-major order); ``flip`` reverses the winding."""
    i, j = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = i * segments + j
    b = i * segments + (j + 1) % segments
    c = (i + 1) * segments + (j + 1) % segments
    d = (i + 1) * segments + j
    tri = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=2).reshape(-1, 3)
    return tri[:, ::-1].copy() if flip else tri


def _rodrigues(aa: np.ndarray) -> np.ndarray:
    aa = np.asarray(aa, dtype=np.float64)
    th = np.linalg.norm(aa)
    if th < 1e-12:
        return np.eye(3)
    k = aa / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


class CylinderBody:
    """A capped cylinder 'body' (one bone) with a UV atlas: the side is one island cut by a
    vertical seam at angle 0 (u = 0.05 and u = 0.95 are the same 3D points), each cap is an island
    of its own. ``shape`` = (radius scale,). Pose = rotation of the single bone about the origin."""

    name = "cylinder"

    def __init__(self, radius: float = 0.15, height: float = 1.0, segments: int = 96, rings: int = 48):
        if radius <= 0 or height <= 0 or segments < 8 or rings < 2:
            raise ConfigError("A cylinder body needs radius, height > 0, >= 8 segments and >= 2 rings.")
        self.radius, self.height, self.segments, self.rings = float(radius), float(height), int(segments), int(rings)
        s, r = self.segments, self.rings
        self._theta = 2 * np.pi * np.arange(s) / s
        self._z = np.linspace(-height / 2, height / 2, r + 1)
        faces, uvs = [], []
        vid = lambda ring, seg: ring * s + (seg % s)  # noqa: E731
        u_of = lambda seg: 0.05 + 0.9 * seg / s  # noqa: E731
        v_of = lambda ring: 0.3 + 0.65 * ring / r  # noqa: E731
        for i in range(r):
            for j in range(s):
                a, b, c, d = vid(i, j), vid(i, j + 1), vid(i + 1, j + 1), vid(i + 1, j)
                ua, ub = u_of(j), u_of(j + 1)
                va, vb = v_of(i), v_of(i + 1)
                faces += [(a, b, c), (a, c, d)]
                uvs += [((ua, va), (ub, va), (ub, vb)), ((ua, va), (ub, vb), (ua, vb))]
        nside = (r + 1) * s
        bottom, top = nside, nside + 1
        for j in range(s):
            t0, t1 = self._theta[j], self._theta[(j + 1) % s] if j + 1 < s else 2 * np.pi
            cb = lambda t: (0.25 + 0.1 * np.cos(t), 0.14 + 0.1 * np.sin(t))  # noqa: E731
            ct = lambda t: (0.75 + 0.1 * np.cos(t), 0.14 + 0.1 * np.sin(t))  # noqa: E731
            faces.append((bottom, vid(0, j + 1), vid(0, j)))
            uvs.append(((0.25, 0.14), cb(t1), cb(t0)))
            faces.append((top, vid(r, j), vid(r, j + 1)))
            uvs.append(((0.75, 0.14), ct(t0), ct(t1)))
        self.faces = np.asarray(faces, dtype=np.int64)
        self.face_uvs = np.asarray(uvs, dtype=np.float64)
        self.bone_names = ["root"]
        self.bone_parents = np.array([-1], dtype=np.int64)
        nv = nside + 2
        self.skin_weights = np.ones((nv, 1))
        self.regions = np.full(nv, REGIONS.index("torso"), dtype=np.int64)
        self.shape_size = 1

    def default_shape(self) -> np.ndarray:
        return np.ones(1)

    def tpose_vertices(self, shape: np.ndarray | None = None) -> np.ndarray:
        sc = 1.0 if shape is None else float(np.asarray(shape).reshape(-1)[0])
        rad = self.radius * sc
        zz, tt = np.meshgrid(self._z, self._theta, indexing="ij")
        side = np.stack([rad * np.cos(tt), rad * np.sin(tt), zz], -1).reshape(-1, 3)
        caps = np.array([[0, 0, -self.height / 2], [0, 0, self.height / 2]])
        return np.concatenate([side, caps])

    def forward(self, pose=None, shape=None, translation=None) -> BodyOutput:
        """``pose`` (1, 3) or (T, 1, 3) axis-angle of the bone, ``translation`` (3,) or (T, 3)."""
        single = pose is None or np.ndim(pose) <= 2
        p = np.zeros((1, 1, 3)) if pose is None else np.asarray(pose, dtype=np.float64).reshape(-1, 1, 3)
        t = np.zeros((1, 3)) if translation is None else np.asarray(translation, dtype=np.float64).reshape(-1, 3)
        n = max(len(p), len(t))
        p, t = np.broadcast_to(p, (n, 1, 3)), np.broadcast_to(t, (n, 3))
        v0 = self.tpose_vertices(shape)
        ms = np.tile(np.eye(4), (n, 1, 1))
        for k in range(n):
            ms[k, :3, :3], ms[k, :3, 3] = _rodrigues(p[k, 0]), t[k]
        v = np.einsum("tab,vb->tva", ms[:, :3, :3], v0) + t[:, None]
        out = BodyOutput(vertices=v, bone_transforms=ms[:, None], joints=t[:, None].copy(), skinning=ms[:, None].copy())
        if single and n == 1:
            out = BodyOutput(
                vertices=v[0], bone_transforms=ms[0][None], joints=t[0][None].copy(), skinning=ms[0][None].copy()
            )
        return out

    def vertex_normals(self, vertices: np.ndarray) -> np.ndarray:
        return vertex_normals(vertices, self.faces)


def cylinder_shell(radius: float, z0: float, z1: float, segments: int = 192, rings: int = 64):
    """An open cylindrical tube (trimesh) of ``radius`` between heights ``z0`` and ``z1``."""
    import trimesh

    th = 2 * np.pi * np.arange(segments) / segments
    z = np.linspace(z0, z1, rings + 1)
    zz, tt = np.meshgrid(z, th, indexing="ij")
    v = np.stack([radius * np.cos(tt), radius * np.sin(tt), zz], -1).reshape(-1, 3)
    return trimesh.Trimesh(v, tube_faces(rings, segments), process=False)


def offset_shell(
    body_vertices: np.ndarray, faces: np.ndarray, face_keep: np.ndarray, offset: float, subdivide: int = 1
):
    """The body faces ``face_keep`` (bool (F,)) pushed ``offset`` (m) along the vertex normals,
    largest connected piece, optionally subdivided (midpoint) to garment-like density."""
    import trimesh

    n = vertex_normals(body_vertices, faces)
    m = trimesh.Trimesh(np.asarray(body_vertices) + offset * n, np.asarray(faces)[face_keep], process=False)
    m.remove_unreferenced_vertices()
    for _ in range(int(subdivide)):
        m = m.subdivide()
    v, f = largest_component(m.vertices, m.faces)
    return trimesh.Trimesh(v, f, process=False)


def _face_region(body, faces):
    return np.asarray(body.regions)[faces]


def tshirt_shell(body, shape=None, offset: float = 0.015, waist: float = -0.02):
    """Shell over the torso and upper arms, above ``waist`` (m, relative to the root joint)."""
    v = body.tpose_vertices(shape)
    f = np.asarray(body.faces)
    reg = _face_region(body, f)
    ok = np.isin(reg, [REGIONS.index("torso"), REGIONS.index("upper_arm")]).all(1)
    ok &= v[f][:, :, 2].min(1) > waist
    return offset_shell(v, f, ok, offset)


def pants_shell(body, shape=None, offset: float = 0.012, waist: float = 0.02, hem: float | None = None):
    """Shell over the legs and the pelvis below ``waist`` (m above the root); ``hem`` (m, relative
    to the root) cuts it above the ankles (default: 8 cm above the soles) — shorts with a higher hem."""
    v = body.tpose_vertices(shape)
    f = np.asarray(body.faces)
    reg = _face_region(body, f)
    legs = [REGIONS.index(r) for r in ("torso", "thigh", "shin")]
    ok = np.isin(reg, legs).all(1)
    zf = v[f][:, :, 2]
    ok &= zf.max(1) < waist
    lo = v[:, 2].min() + 0.08 if hem is None else hem
    ok &= zf.min(1) > lo
    return offset_shell(v, f, ok, offset)


def skirt_cone(
    body,
    shape=None,
    top: float = 0.05,
    length: float = 0.55,
    flare: float = 0.12,
    margin: float = 0.02,
    segments: int = 128,
    rings: int = 40,
):
    """A flared skirt: at each angle the top ring hugs the body at the waist (``top`` m above the
    root) + ``margin``; the radius grows linearly by ``flare`` m down to ``length`` below the top,
    never closer than ``margin`` to the body at any height."""
    import trimesh

    v = body.tpose_vertices(shape)
    th = 2 * np.pi * np.arange(segments) / segments
    z = np.linspace(top, top - length, rings + 1)
    ang = np.arctan2(v[:, 1], v[:, 0])
    rad = np.hypot(v[:, 0], v[:, 1])
    # body radius per angle bin and height band (legs and pelvis; arms excluded by radius < 0.3)
    near = rad < 0.3
    out = np.zeros((rings + 1, segments, 3))
    base = None
    for i, zi in enumerate(z):
        band = near & (np.abs(v[:, 2] - zi) < 0.03) & (v[:, 2] < top + 0.03)
        r_body = np.zeros(segments)
        for j, t in enumerate(th):
            d = np.abs(np.angle(np.exp(1j * (ang[band] - t))))
            sel = d < np.radians(8)
            r_body[j] = rad[band][sel].max() if sel.any() else 0.0
        if base is None:
            base = r_body + margin
        r = np.maximum(base + flare * (top - zi) / length, r_body + margin)
        base = np.maximum(base, r - flare * (top - zi) / length)
        out[i] = np.stack([r * np.cos(th), r * np.sin(th), np.full(segments, zi)], -1)
    vv = out.reshape(-1, 3)
    return trimesh.Trimesh(vv, tube_faces(rings, segments, flip=True), process=False)
