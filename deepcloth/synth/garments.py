"""Procedural garments: 3D surfaces built around the T-posed body from continuous style parameters.

A garment is the zero level set of an implicit field around the body, cut open by a *region*
function (keep where ``region > 0``), remeshed to a near-uniform triangle size:

- field: the body's signed distance, blurred (looser garments bridge the body's concavities) minus
  an offset (looseness); skirts and dresses add a cone around the legs (flare) below the waist, joined
  to the body offset by a union;
- region: neckline (a hole around the neck, deeper at the front), sleeves (cut across the arm axis at
  the sleeve length; none = an armhole), hem (a height), trouser legs (a height), waist (a height) and
  the front opening (a slit along the front midline from the neckline down a fraction of the way to
  the hem; fully open = a jacket).

Marching cubes (scikit-image) extracts the field's zero set, the region's zero set cuts it exactly
(triangles are split along the level set), pymeshlab remeshes it isotropically, vertices closer to the
body than a clearance are pushed out. Every garment stores its style parameters, normalised to [0, 1],
beside their physical values (metres).

Kinds and their style parameters (all in [0, 1]):

- upper: sleeve (none → wrist), neck_depth, neck_width, hem (cropped → hip), opening (closed → open),
  looseness
- pants: leg (shorts → ankle), waist (low → high), looseness, flare
- skirt: length (mini → ankle), flare (pencil → wide), waist
- dress: sleeve, neck_depth, neck_width, length, flare, looseness
- jumpsuit: sleeve, neck_depth, neck_width, leg, looseness, opening
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepcloth.body.base import tpose_joints
from deepcloth.errors import InputError, StageError
from deepcloth.garment.types import SYNTH_KINDS
from deepcloth.geometry import (
    MeshScene,
    boundary_loops,
    components,
    edge_lengths,
    edges,
    face_areas,
    face_normals,
    largest_component,
    remove_unused,
    scene_for,
)

STYLE_PARAMS: dict[str, tuple[str, ...]] = {
    "upper": ("sleeve", "neck_depth", "neck_width", "hem", "opening", "looseness"),
    "pants": ("leg", "waist", "looseness", "flare"),
    "skirt": ("length", "flare", "waist"),
    "dress": ("sleeve", "neck_depth", "neck_width", "length", "flare", "looseness"),
    "jumpsuit": ("sleeve", "neck_depth", "neck_width", "leg", "looseness", "opening"),
}
"""Style parameter names per kind, each a number in [0, 1]."""


@dataclass
class Landmarks:
    """T-pose body landmarks (metres) the garments are built from."""

    pelvis: np.ndarray
    neck: np.ndarray
    head: np.ndarray
    shoulder: dict
    """'l' / 'r' → (3,) upper-arm heads."""
    wrist: dict
    hip: dict
    knee: dict
    ankle: dict
    waist_z: float
    """Natural waist height (between pelvis and spine joint)."""

    @staticmethod
    def from_body(body, shape=None) -> Landmarks:
        sj = body.semantic_joints()
        tj = tpose_joints(body, shape)
        g = lambda k: np.asarray(tj[sj[k]], dtype=np.float64)  # noqa: E731
        side = lambda k: {"l": g("l_" + k), "r": g("r_" + k)}  # noqa: E731
        return Landmarks(
            pelvis=g("pelvis"),
            neck=g("neck"),
            head=g("head"),
            shoulder=side("shoulder"),
            wrist=side("wrist"),
            hip=side("hip"),
            knee=side("knee"),
            ankle=side("ankle"),
            waist_z=float(0.6 * g("spine")[2] + 0.4 * g("pelvis")[2]),
        )


@dataclass
class Garment:
    """A procedural garment on the T-posed body."""

    kind: str
    style: dict
    """Normalised style parameters (``STYLE_PARAMS[kind]``), each in [0, 1]."""
    vertices: np.ndarray
    """(N, 3) float64, T-pose, metres."""
    faces: np.ndarray
    """(F, 3) int64, outward-facing."""
    pinned: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """Waistband vertices held in the body-attached pelvis frame during simulation (pants, skirts)."""
    physical: dict = field(default_factory=dict)
    """The style in metres (cut heights, sleeve length, offsets) for reference."""
    label: str = ""
    """Common name (t-shirt, shirt, sleeveless, jacket, shorts, trousers, mini skirt, ...)."""


def sample_style(kind: str, rng: np.random.Generator) -> dict:
    """Uniformly sampled style parameters of ``kind`` (with a share of the discrete-looking
    extremes: sleeveless, closed / open fronts), rounded to 4 digits."""
    if kind not in SYNTH_KINDS:
        raise InputError(f"Unknown garment kind {kind!r}; choose one of {', '.join(SYNTH_KINDS)}.")
    s = {p: float(rng.uniform()) for p in STYLE_PARAMS[kind]}
    if "opening" in s:  # half of the tops are closed
        s["opening"] = 0.0 if rng.uniform() < 0.5 else float(rng.uniform(0.2, 1.0))
    if "sleeve" in s and rng.uniform() < 0.15:
        s["sleeve"] = 0.0
    if kind == "jumpsuit":
        s["opening"] = 0.0 if rng.uniform() < 0.7 else s["opening"]
    return {k: round(v, 4) for k, v in s.items()}


def garment_label(kind: str, style: dict) -> str:
    """A common name of the garment a style describes."""
    if kind in ("upper", "jumpsuit", "dress"):
        sl = style.get("sleeve", 0.0)
        sleeve = "sleeveless" if sl < 0.08 else "short-sleeve" if sl < 0.45 else "long-sleeve"
        if kind == "upper":
            if style.get("opening", 0) > 0.85:
                return f"{sleeve} jacket"
            if style.get("opening", 0) > 0.05:
                return f"{sleeve} shirt"
            return "tank top" if sleeve == "sleeveless" else f"{sleeve} t-shirt"
        return f"{sleeve} {kind}"
    if kind == "pants":
        return "shorts" if style["leg"] < 0.3 else "capri pants" if style["leg"] < 0.7 else "trousers"
    return "mini skirt" if style["length"] < 0.3 else "midi skirt" if style["length"] < 0.7 else "long skirt"


def _lerp(a, b, t):
    return a + (b - a) * t


# ------------------------------------------------------------------------------------------------
# Fields


def _region_upper(p, lm: Landmarks, st: dict, hem_z: float, phys: dict):
    """Region function of a top (neckline, sleeves, hem, opening); positive = keep."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    terms = []
    # neckline: remove a hole of radius r_n around the neck axis above a cut height deeper in front
    nz, ny = lm.neck[2], lm.neck[1]
    rho = np.hypot(x - lm.neck[0], y - ny)
    # the neck hole stays well inside the shoulders at any looseness (a hole reaching them lets the
    # top slide off once the arms come down from the T-pose: the ring then stretches round the chest)
    r_n = 0.068 + 0.3 * phys.get("offset", 0.01) + 0.035 * st.get("neck_width", 0.5)
    w_front = np.clip(-(y - ny) / np.maximum(rho, 1e-6), 0, 1) ** 1.5
    depth = 0.02 + (0.03 + 0.17 * st.get("neck_depth", 0.3)) * w_front
    z_cut = nz - depth
    terms.append(np.maximum(rho - r_n, z_cut - z))
    terms.append(nz + 0.02 - z)  # nothing above the neck base
    phys.update(neck_radius=r_n, neck_front_depth=0.05 + 0.17 * st.get("neck_depth", 0.3))
    # sleeves: cut the arms across their axis at the sleeve length
    sl = st.get("sleeve", 0.0)
    for s in ("l", "r"):
        a0, a1 = lm.shoulder[s], lm.wrist[s]
        arm = a1 - a0
        length = np.linalg.norm(arm)
        axis = arm / length
        u = (p - a0) @ axis
        radial = np.linalg.norm((p - a0) - u[:, None] * axis, axis=1)
        cut = -0.035 + sl * (length + 0.035 - 0.01)
        r_cut = 0.12 + 0.04 * st.get("looseness", 0.0)
        terms.append(np.maximum(cut - u, radial - r_cut))
        phys[f"sleeve_length_{s}"] = cut
    # hem
    terms.append(z - hem_z)
    phys["hem_z"] = hem_z
    # front opening: a slit from the neckline down towards the hem along the front midline
    op = st.get("opening", 0.0)
    if op > 0.02:
        top = nz - 0.02
        bottom = _lerp(top - 0.08, hem_z - 0.05, op)
        half_gap = 0.006
        terms.append(np.maximum.reduce([np.abs(x) - half_gap, y - (ny + 0.02), bottom - z]))
        phys["opening_bottom_z"] = bottom
    return np.minimum.reduce(terms)


def _hem_upper(lm: Landmarks, t: float) -> float:
    crotch = lm.hip["l"][2] - 0.05
    return float(_lerp(lm.waist_z + 0.25 * (lm.neck[2] - lm.waist_z), crotch + 0.01, t))


def _leg_hem(lm: Landmarks, t: float) -> float:
    thigh = _lerp(lm.hip["l"][2], lm.knee["l"][2], 0.45)
    return float(_lerp(thigh, lm.ankle["l"][2] + 0.04, t))


def _cone_radius(
    body_v,
    lm: Landmarks,
    z_top: float,
    z_bottom: float,
    flare: float,
    margin: float,
    n_theta: int = 72,
    dz: float = 0.01,
):
    """R(theta, z) of a skirt around the body below ``z_top``: the body's widest extent from the top
    down to each height (per angle), plus a margin, plus the flare, smoothed. Returns a lookup
    function (theta, z) → R and the axis centre."""
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d

    c = np.array([0.0, float(np.median(body_v[np.abs(body_v[:, 2] - lm.hip["l"][2]) < 0.05, 1]))])
    zs = np.arange(z_top, z_bottom - 2 * dz, -dz)
    sel = (body_v[:, 2] <= z_top + 0.02) & (body_v[:, 2] >= zs[-1] - 0.02)
    # exclude arms/hands: only points within the hips' lateral reach
    sel &= np.abs(body_v[:, 0]) < abs(lm.hip["l"][0]) + 0.25
    q = body_v[sel]
    th = np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0])
    rho = np.hypot(q[:, 0] - c[0], q[:, 1] - c[1])
    ti = ((th + np.pi) / (2 * np.pi) * n_theta).astype(int) % n_theta
    zi = np.clip(((z_top - q[:, 2]) / dz).astype(int), 0, len(zs) - 1)
    r = np.zeros((len(zs), n_theta))
    np.maximum.at(r, (zi, ti), rho)
    r = maximum_filter1d(r, 5, axis=1, mode="wrap")
    r = np.maximum.accumulate(r, axis=0)  # never narrower than the body above
    r = gaussian_filter1d(r, 2.0, axis=1, mode="wrap")
    drop = np.maximum(0.0, z_top - zs)[:, None]
    hip_drop = max(z_top - (lm.hip["l"][2] - 0.08), 0.0)
    angle = np.radians(4 + 36 * flare)
    r = r + margin + np.tan(angle) * np.maximum(drop - hip_drop, 0.0)

    def lookup(theta, z):
        t = ((theta + np.pi) / (2 * np.pi) * n_theta) % n_theta
        i0 = np.floor(t).astype(int) % n_theta
        i1 = (i0 + 1) % n_theta
        w = t - np.floor(t)
        k = np.clip((z_top - z) / dz, 0, len(zs) - 1)
        k0 = np.floor(k).astype(int)
        k1 = np.minimum(k0 + 1, len(zs) - 1)
        wk = k - k0
        a = r[k0, i0] * (1 - w) + r[k0, i1] * w
        b = r[k1, i0] * (1 - w) + r[k1, i1] * w
        return a * (1 - wk) + b * wk

    return lookup, c


# ------------------------------------------------------------------------------------------------
# Mesh operations


def clip_mesh(vertices: np.ndarray, faces: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the part of a triangle mesh where a per-vertex scalar is positive, splitting the
    triangles the zero level crosses (linear interpolation along edges)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    g = np.asarray(values, dtype=np.float64).copy()
    g[np.abs(g) < 1e-12] = 1e-12  # no vertex exactly on the level
    pos = g > 0
    npos = pos[f].sum(axis=1)
    keep = f[npos == 3]
    mixed = f[(npos == 1) | (npos == 2)]
    new_pts: list[np.ndarray] = []
    edge_id: dict[tuple[int, int], int] = {}
    base = len(v)

    def cross(a, b):
        key = (a, b) if a < b else (b, a)
        if key not in edge_id:
            t = g[a] / (g[a] - g[b])
            edge_id[key] = base + len(new_pts)
            new_pts.append(v[a] + t * (v[b] - v[a]))
        return edge_id[key]

    out = [keep]
    tris = []
    for tri in mixed:
        # rotate so that the "odd" vertex (the lone positive or lone negative one) comes first
        p = pos[tri]
        odd = int(np.flatnonzero(p != (p.sum() >= 2))[0]) if p.sum() in (1, 2) else 0
        a, b, c = tri[odd], tri[(odd + 1) % 3], tri[(odd + 2) % 3]
        ab, ac = cross(a, b), cross(a, c)
        if pos[a]:  # lone positive: one triangle
            tris.append((a, ab, ac))
        else:  # lone negative: a quad b c ac ab
            tris.append((ab, b, c))
            tris.append((ab, c, ac))
    if tris:
        out.append(np.array(tris, dtype=np.int64))
    all_v = np.concatenate([v, np.array(new_pts).reshape(-1, 3)]) if new_pts else v
    all_f = np.concatenate(out) if out else np.zeros((0, 3), np.int64)
    return remove_unused(all_v, all_f)


def collapse_short_edges(
    vertices: np.ndarray, faces: np.ndarray, min_length: float, passes: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Collapse edges shorter than ``min_length`` (the slivers the level-set cut leaves where it
    passes close to a vertex: edges of 0–1 mm on a 15 mm mesh, which the remesher keeps because it
    does not move border vertices). An edge is collapsed only when the link condition holds (its
    endpoints share exactly the neighbours of its one or two triangles, so the surface stays a
    manifold) and it does not join two border vertices across the interior; a border vertex keeps
    its place, so the garment's openings keep their shape."""
    v = np.asarray(vertices, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64).copy()
    for _ in range(passes):
        e, count = edges(f, counts=True)
        length = edge_lengths(v, e)
        short = np.flatnonzero(length < min_length)
        if not len(short):
            break
        border = np.zeros(len(v), dtype=bool)
        border[e[count == 1].ravel()] = True
        nbrs: list[set] = [set() for _ in range(len(v))]
        for a, b in e:
            nbrs[a].add(b)
            nbrs[b].add(a)
        target = np.arange(len(v))
        touched = np.zeros(len(v), dtype=bool)
        for k in short[np.argsort(length[short])]:
            a, b = e[k]
            if touched[a] or touched[b] or len(nbrs[a] & nbrs[b]) != count[k]:
                continue
            if count[k] == 2 and border[a] and border[b]:
                continue  # an interior edge between two border vertices: collapsing pinches the surface
            if border[b] and not border[a]:
                a, b = b, a
            v[a] = v[a] if border[a] and not border[b] else (v[a] + v[b]) / 2
            target[b] = a
            touched[list(nbrs[a] | nbrs[b] | {a, b})] = True  # one collapse per neighbourhood per pass
        f = target[f]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    return remove_unused(v, f)


def manifold_report(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Edge- and vertex-manifoldness of an open triangle mesh: counts of edges with more than two
    faces, vertices whose face fan is not one disc or half-disc, degenerate faces, boundary loops."""
    f = np.asarray(faces, dtype=np.int64)
    uniq, counts = edges(f, counts=True)
    bad_edges = int((counts > 2).sum())
    boundary = uniq[counts == 1]
    # vertex manifoldness: the faces around a vertex form one fan (connected via shared edges)
    import trimesh

    m = trimesh.Trimesh(vertices, f, process=False)
    bad_vertices = 0
    vf = m.vertex_faces
    for vi in range(len(vertices)):
        fs = vf[vi][vf[vi] >= 0]
        if len(fs) == 0:
            continue
        # union-find over faces sharing an edge through vi
        parent = {int(x): int(x) for x in fs}

        def find(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        other: dict[int, list[int]] = {}
        for fi in fs:
            for w in f[fi]:
                if w != vi:
                    other.setdefault(int(w), []).append(int(fi))
        for lst in other.values():
            for a in lst[1:]:
                parent[find(a)] = find(lst[0])
        if len({find(int(x)) for x in fs}) > 1:
            bad_vertices += 1
    area2 = 2.0 * face_areas(vertices, f)
    # boundary loops: components of the boundary edge graph (loops that touch at a vertex count once)
    loops = 0
    if len(boundary):
        _, lab = components(len(vertices), edge_index=boundary)
        loops = len(np.unique(lab[np.unique(boundary)]))
    return dict(
        nonmanifold_edges=bad_edges,
        nonmanifold_vertices=bad_vertices,
        degenerate_faces=int((area2 < 1e-12).sum()),
        boundary_loops=int(loops),
        manifold=bad_edges == 0 and bad_vertices == 0,
    )


def remesh(vertices: np.ndarray, faces: np.ndarray, edge: float, iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing to a target edge length (pymeshlab), then non-manifold repair."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32)))
    ms.meshing_isotropic_explicit_remeshing(
        iterations=iterations, targetlen=pymeshlab.PureValue(edge), featuredeg=180.0, checksurfdist=False
    )
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


def push_out(vertices: np.ndarray, body: MeshScene, clearance: float) -> np.ndarray:
    """Move vertices closer to the body than ``clearance`` (or inside it) out along the normal of
    the closest body triangle, to ``clearance``."""
    v = vertices.copy()
    for _ in range(3):
        sd = body.signed_distance(v)
        bad = sd < clearance
        if not bad.any():
            break
        near = body.closest(v[bad])
        v[bad] = near.point + near.normal * clearance
    return v


# ------------------------------------------------------------------------------------------------
# The builder


def build_garment(
    kind: str,
    style: dict,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    landmarks: Landmarks,
    target_vertices: int = 3000,
    voxel: float = 0.012,
    clearance: float = 0.004,
    edge_length: float = 0.0,
    max_vertices: int = 0,
) -> Garment:
    """Build one garment of ``kind`` with normalised ``style`` around the T-posed body. The remesher
    aims at ``target_vertices``; with ``edge_length`` (m) a larger garment gets more vertices, as
    many as keep its edges that long, up to ``max_vertices`` (a dress at a fixed count had 30–36 mm
    edges, and body vertices passed between them)."""
    from scipy.ndimage import gaussian_filter
    from skimage.measure import marching_cubes

    if kind not in SYNTH_KINDS:
        raise InputError(f"Unknown garment kind {kind!r}; choose one of {', '.join(SYNTH_KINDS)}.")
    missing = set(STYLE_PARAMS[kind]) - set(style)
    if missing:
        raise InputError(f"The {kind} style lacks {sorted(missing)}.")
    st = {k: float(np.clip(style[k], 0.0, 1.0)) for k in STYLE_PARAMS[kind]}
    lm = landmarks
    bv = np.asarray(body_vertices, dtype=np.float64)
    body = scene_for(bv, body_faces)
    phys: dict = {}
    loose = st.get("looseness", 0.3 if kind in ("skirt",) else 0.0)
    offset = 0.008 + 0.035 * loose
    blur = 1.0 + 2.5 * loose  # voxels
    phys.update(offset=offset)

    # vertical extent of the garment
    top = lm.neck[2] + 0.06
    if kind == "upper":
        bottom = _hem_upper(lm, st["hem"])
    elif kind == "pants":
        top = _lerp(lm.hip["l"][2] + 0.03, lm.waist_z + 0.06, st["waist"])
        bottom = _leg_hem(lm, st["leg"])
    elif kind == "skirt":
        top = _lerp(lm.hip["l"][2] + 0.03, lm.waist_z + 0.04, st["waist"])
        bottom = _lerp(lm.knee["l"][2] + 0.2, lm.ankle["l"][2] + 0.1, st["length"])
    elif kind == "dress":
        bottom = _lerp(lm.knee["l"][2] + 0.16, lm.ankle["l"][2] + 0.1, st["length"])
    else:  # jumpsuit
        bottom = _leg_hem(lm, st["leg"])
    phys.update(top_z=float(top), bottom_z=float(bottom))

    # grid over the garment's reach (arms only as far as the sleeves go)
    arm_reach = 0.0
    if kind in ("upper", "dress", "jumpsuit"):
        arm_len = np.linalg.norm(lm.wrist["l"] - lm.shoulder["l"])
        arm_reach = max(0.0, st["sleeve"] * arm_len) + 0.08
    hip_half = np.abs(bv[(bv[:, 2] < lm.waist_z) & (bv[:, 2] > bottom), 0]).max(initial=0.2) + 0.05
    x_half = max(lm.shoulder["l"][0] + arm_reach + 0.1, hip_half + 0.25)
    sel = (bv[:, 2] > bottom - 0.1) & (bv[:, 2] < top + 0.1) & (np.abs(bv[:, 0]) < x_half)
    y_lo, y_hi = bv[sel, 1].min() - 0.12, bv[sel, 1].max() + 0.12
    pad = 0.1 if kind not in ("skirt", "dress") else 0.1 + 0.7 * st.get("flare", 0)
    lo = np.array([-x_half, y_lo - (pad - 0.1), bottom - 0.06])
    hi = np.array([x_half, y_hi + (pad - 0.1), top + 0.04])
    if kind in ("skirt", "dress"):
        lo[0] = min(lo[0], -(hip_half + pad))
        hi[0] = max(hi[0], hip_half + pad)
    axes = [np.arange(lo[a], hi[a] + voxel, voxel) for a in range(3)]
    shape = tuple(len(a) for a in axes)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sd = body.signed_distance(pts).reshape(shape)
    field_ = gaussian_filter(sd, blur) - offset
    if kind == "pants" and st["flare"] > 0:
        legz = np.clip((lm.hip["l"][2] - pts[:, 2]) / (lm.hip["l"][2] - lm.ankle["l"][2]), 0, 1)
        field_ = field_ - (0.04 * st["flare"] * legz**1.5).reshape(shape)
    if kind in ("skirt", "dress"):
        z_top = lm.waist_z if kind == "dress" else top - 0.02
        lookup, c = _cone_radius(bv, lm, z_top, bottom, st["flare"], margin=offset + 0.008)
        th = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])
        rho = np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])
        cone = rho - lookup(th, pts[:, 2])
        cone = np.where(pts[:, 2] <= z_top, cone, cone + 5.0 * (pts[:, 2] - z_top))
        field_ = np.minimum(field_, cone.reshape(shape))
        field_ = gaussian_filter(field_, 1.0)
    if not (field_.min() < 0 < field_.max()):
        raise StageError(f"The {kind} garment field has no surface (offset {offset:.3f} m).")
    verts, faces, _, _ = marching_cubes(field_, 0.0, spacing=(voxel,) * 3)
    verts = verts + lo
    faces = faces.astype(np.int64)

    # region
    if kind in ("upper", "dress", "jumpsuit"):
        g = _region_upper(verts, lm, st, bottom, phys)
    else:
        g = np.minimum(verts[:, 2] - bottom, top - verts[:, 2])
    if kind in ("pants", "skirt"):
        g = np.minimum(g, top - verts[:, 2])
    verts, faces = clip_mesh(verts, faces, g)
    if len(faces) == 0:
        raise StageError(f"The {kind} garment region is empty.")
    verts, faces = largest_component(verts, faces)
    area = float(face_areas(verts, faces).sum())
    n_target = max(target_vertices, 50)
    if edge_length > 0:
        n_target = max(n_target, int(np.ceil(area / (0.866 * edge_length**2))))
        if max_vertices > 0:
            n_target = min(n_target, max(max_vertices, target_vertices))
    edge = float(np.sqrt(area / (n_target * 0.866)))
    verts, faces = remesh(verts, faces, edge)
    verts, faces = largest_component(verts, faces)
    collapsed = collapse_short_edges(verts, faces, 0.3 * edge)
    if manifold_report(*collapsed)["manifold"]:
        verts, faces = collapsed
    verts = push_out(verts, body, clearance)
    # outward orientation: normals away from the body
    cp = body.closest(verts).point
    fn = face_normals(verts, faces, unit=False)
    away = verts[faces].mean(axis=1) - cp[faces].mean(axis=1)
    if np.sum(np.einsum("ij,ij->i", fn, away)) < 0:
        faces = faces[:, ::-1].copy()
    pinned = np.zeros(0, np.int64)
    if kind in ("pants", "skirt"):
        pinned = waistband(verts, faces)
    phys["edge_length"] = edge
    phys["area_m2"] = area
    return Garment(
        kind=kind,
        style={k: float(style[k]) for k in STYLE_PARAMS[kind]},
        vertices=verts,
        faces=faces,
        pinned=pinned,
        physical={k: float(v) for k, v in phys.items()},
        label=garment_label(kind, st),
    )


def waistband(vertices: np.ndarray, faces: np.ndarray, band: float = 0.012) -> np.ndarray:
    """Vertices of the highest boundary loop and those within ``band`` below it (the waistband)."""
    loops = boundary_loops(faces)
    if not loops:
        return np.zeros(0, np.int64)
    top = max(loops, key=lambda lp: vertices[lp, 2].mean())
    z_min = vertices[top, 2].min()
    near = np.flatnonzero(vertices[:, 2] >= z_min - band)
    return np.union1d(top, near).astype(np.int64)
