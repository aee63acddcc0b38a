"""Virtual scanner: dress a body, look at it with depth cameras, fuse, reconstruct — with the truth.

Everything the scan front end (``align``, ``segment``) is measured against comes from here. A scene
is a list of labelled :class:`Part` meshes (the body, each garment, shoes, hair) in the pipeline
frame (metres, Z up). :func:`scan_parts` casts rays from a ring of virtual depth cameras
(open3d ``RaycastingScene``: a perfect pinhole depth camera), keeps the first hit per pixel, drops
grazing hits as a real sensor does, adds depth noise along the ray and so leaves the holes a real
scanner leaves (armpits, crotch, under the chin, soles). :func:`reconstruct` turns the fused,
oriented point cloud into one watertight surface by screened Poisson reconstruction and trims the
low-density hallucinated parts; :func:`virtual_scan` transfers the per-point part labels onto the
reconstructed vertices, which is the ground-truth segmentation.

Garments (:func:`dress_body`) are built on the body itself: an offset shell over a selection of
body vertices (T-shirt, long sleeves, tank top, pants, shorts, shoes, hair cap) or a swept hull
around hips and legs (skirt, the lower half of a dress). They follow any shape and pose because
they are made after posing.

Artist garments: the five bundled CC0 MakeHuman outfits (``deepcloth/data/makehuman``, through
:func:`deepcloth.garment.makehuman.load_garments`) are outfits too, named ``mh_<outfit>``
(:data:`MAKEHUMAN_OUTFITS`). Each piece is bound once to Anny's default body and dressed on the
posed body of the scene (``MakeHumanGarment.on_body``); procedural shoes and hair are added as for
the other outfits. Truth labels: an ``upper`` piece is ``upper``, ``pants``/``shorts`` are
``lower``; a ``jumpsuit`` (shirt sewn to trousers) is split per vertex: ``upper`` where the nearest
vertex of the default body (where the piece was bound) lies in the torso, upper-arm or forearm
region, else ``lower`` (so the trouser top over the hips, nearest the torso, counts as ``upper``);
each face takes the label most of its corners have.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from deepcloth.body.base import REGIONS
from deepcloth.errors import InputError, StorageError
from deepcloth.garment import makehuman as _mh
from deepcloth.garment.types import SCAN_LABELS
from deepcloth.geometry import face_normals, remove_unused, scene_for, vertex_normals

_R = {name: i for i, name in enumerate(REGIONS)}


@dataclass
class Part:
    """One labelled surface of a scene."""

    name: str
    label: int
    """Index into ``SCAN_LABELS``."""
    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None = None
    """(V, 3) albedo in [0, 1] (:func:`paint_parts`), or None for an uncoloured scene."""


@dataclass(frozen=True)
class Outfit:
    """A procedural outfit: which pieces, how loose."""

    name: str
    upper: str | None = "tshirt"
    """'tshirt', 'longsleeve', 'tank' or None."""
    lower: str | None = "pants"
    """'pants', 'shorts', 'overalls' (bib overalls: trousers with a bib over the chest and two straps
    over the shoulders, one garment labelled ``lower``, worn over ``upper``) or None."""
    skirt: str | None = None
    """'skirt' (worn with ``upper``), 'dress' (one garment, a sleeveless bodice flowing into a
    skirt, labelled skirt) or None."""
    tucked: bool = False
    """A top worn with a skirt is tucked in under the skirt's waistband (else it hangs over it)."""
    shoes: bool = True
    hair: bool = True
    looseness: float = 0.015
    """Extra offset (m) that garments gain away from the body, on top of a 6 mm base."""
    makehuman: str | None = None
    """A bundled MakeHuman outfit (``deepcloth.garment.makehuman.OUTFITS``) worn instead of the
    procedural upper/lower/skirt pieces, or None."""
    tight: bool = False
    """The top fits like a second skin (a compression or sports top): 2-4 mm off the body, no
    looseness, instead of the usual 10 mm and more."""
    jacket: bool = False
    """An open jacket over ``upper``: long sleeves, hip length, open down the front so the top shows
    between its two panels, standing 8-14 mm off the top; labelled ``upper`` like the top under it.
    Worn with a skirt it hangs over the skirt's waistband (the top under it is then ``tucked``)."""
    socks: bool = False
    """Knee socks: tubes 2-3 mm off the shins from below the knee into the shoes, labelled ``shoes``
    (footwear is not a garment the representation encodes)."""


OUTFITS: dict[str, Outfit] = {
    o.name: o
    for o in (
        Outfit("tshirt_pants", "tshirt", "pants"),
        Outfit("longsleeve_shorts", "longsleeve", "shorts", looseness=0.01),
        Outfit("tank_skirt", "tank", None, "skirt", hair=True, looseness=0.012),
        Outfit("dress", None, None, "dress", shoes=True, hair=True),
        Outfit("loose_tshirt_shorts", "tshirt", "shorts", looseness=0.03, hair=False),
    )
}
"""The procedural outfits (the default set of :func:`make_scan_set`)."""

HARD_OUTFITS: dict[str, Outfit] = {
    o.name: o
    for o in (
        Outfit("tight_longsleeve_pants", "longsleeve", "pants", tight=True, looseness=0.01),
        Outfit("tight_tank_shorts", "tank", "shorts", tight=True, looseness=0.012),
    )
}
"""Outfits the front end finds hard (issue 16's harder set; not in the default set of
:func:`make_scan_set`): tops that fit like a second skin."""

LAYERED_OUTFITS: dict[str, Outfit] = {
    o.name: o
    for o in (
        Outfit("overalls_tshirt", "tshirt", "overalls", looseness=0.012),
        Outfit("jacket_tshirt_pants", "tshirt", "pants", jacket=True, looseness=0.01),
        Outfit("jacket_tank_skirt", "tank", None, "skirt", tucked=True, jacket=True, looseness=0.01),
        Outfit("tshirt_shorts_kneesocks", "tshirt", "shorts", socks=True, looseness=0.012),
    )
}
"""Layered and one-piece outfits (issue 16's harder set, with :data:`HARD_OUTFITS`): bib overalls
over a T-shirt, an open jacket over a shirt and over a tucked-in top with a skirt, knee socks."""

MAKEHUMAN_OUTFITS: dict[str, Outfit] = {
    f"mh_{o}": Outfit(f"mh_{o}", upper=None, lower=None, makehuman=o) for o in _mh.OUTFITS
}
"""The bundled MakeHuman outfits as outfits of the virtual scanner (``mh_<outfit>``), with
procedural shoes and hair."""


def outfit_named(name: str) -> Outfit:
    """The procedural or MakeHuman outfit called ``name``."""
    found = OUTFITS.get(name) or HARD_OUTFITS.get(name) or LAYERED_OUTFITS.get(name) or MAKEHUMAN_OUTFITS.get(name)
    if found is None:
        raise InputError(f"Unknown outfit {name!r}; known: {', '.join(_known())}.")
    return found


def _known() -> list[str]:
    return [*OUTFITS, *HARD_OUTFITS, *LAYERED_OUTFITS, *MAKEHUMAN_OUTFITS]


@dataclass(frozen=True)
class ScanConfig:
    """How the virtual scanner looks at a scene."""

    cameras_per_ring: int = 8
    """Cameras on each horizontal ring around the person."""
    ring_heights: tuple[float, ...] = (0.25, 0.6, 1.0)
    """Camera heights as fractions of the scene height."""
    distance: float = 2.2
    """Camera distance from the vertical axis of the scene (m)."""
    resolution: tuple[int, int] = (120, 200)
    """Depth image width, height (pixels)."""
    fov_deg: float = 60.0
    """Vertical field of view."""
    noise_mm: float = 1.5
    """Standard deviation of the depth noise along each ray."""
    grazing_cos: float = 0.2
    """Hits whose surface normal is closer than this cosine to perpendicular to the ray are lost."""
    dropout: float = 0.01
    """Fraction of valid pixels dropped at random."""
    poisson_depth: int = 8
    """Octree depth of the screened Poisson reconstruction."""
    trim_quantile: float = 0.03
    """Poisson vertices of the lowest-density quantile are removed (hallucinated surface)."""
    colour: bool = False
    """Record colour, as a real (textured) scan does: the parts are painted (:func:`paint_parts`,
    from a random stream of its own, so the geometry is the same as without colour), each camera
    sees them with its own exposure and the surface's shading, plus sensor noise; the
    reconstruction carries the colours (``VirtualScan.colours``)."""
    exposure: float = 0.15
    """Per-camera brightness gain drawn from 1 +- this (colour scans)."""
    colour_noise: float = 0.02
    """Standard deviation of the per-point colour noise (colour scans, RGB in [0, 1])."""


# ------------------------------------------------------------------------------------------------
# Colour

SKIN_TONES = np.array(
    [
        [0.96, 0.80, 0.69],
        [0.90, 0.70, 0.56],
        [0.80, 0.58, 0.44],
        [0.63, 0.43, 0.30],
        [0.45, 0.30, 0.21],
        [0.30, 0.20, 0.14],
    ]
)
"""Albedos of skin from light to dark (sRGB in [0, 1])."""
HAIR_COLOURS = np.array(
    [[0.08, 0.06, 0.05], [0.25, 0.16, 0.09], [0.45, 0.30, 0.16], [0.80, 0.66, 0.42], [0.55, 0.22, 0.10]]
)
"""Black, dark brown, brown, blond and red hair."""


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    import colorsys

    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


def paint_parts(parts: list[Part], rng: np.random.Generator) -> list[Part]:
    """The parts with an albedo each: the body one of :data:`SKIN_TONES` (a little uneven), hair one
    of :data:`HAIR_COLOURS`, shoes dark or white, and every garment its own colour (any hue, 15 % of
    them close to the skin's tone, a light pattern of smooth blotches or stripes). Garments of one
    outfit differ in hue, brightness or both, as most outfits do; a dress's parts share one colour."""
    skin = SKIN_TONES[rng.integers(len(SKIN_TONES))] * rng.uniform(0.92, 1.08)
    hair = HAIR_COLOURS[rng.integers(len(HAIR_COLOURS))]
    shoes = np.full(3, 0.08) if rng.random() < 0.6 else np.full(3, 0.85)
    used: list[np.ndarray] = []
    by_name: dict[str, np.ndarray] = {}
    out = []
    for p in parts:
        label = SCAN_LABELS[p.label]
        if label == "skin":
            base, pattern = skin, 0.03
        elif label == "hair":
            base, pattern = hair, 0.03
        elif label == "shoes" and p.name != "socks":
            base, pattern = shoes, 0.02
        else:
            key = "dress" if p.name.startswith("dress") else p.name
            if key not in by_name:
                for _ in range(20):  # a colour apart from the outfit's others
                    if rng.random() < 0.15:
                        c = np.clip(skin * rng.uniform(0.85, 1.15, 3), 0, 1)
                    else:
                        c = _hsv(rng.random(), rng.uniform(0.15, 0.9), rng.uniform(0.15, 0.95))
                    if all(np.linalg.norm(c - u) > 0.25 for u in used):
                        break
                used.append(c)
                by_name[key] = c
            base, pattern = by_name[key], rng.uniform(0.03, 0.12)
        v = np.asarray(p.vertices, np.float64)
        if label not in ("skin", "hair", "shoes") and rng.random() < 0.3:  # stripes
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            tex = np.sin(2 * np.pi * (v @ axis) / rng.uniform(0.02, 0.08))[:, None]
        else:
            tex = 2.0 * _smooth_field(v, rng)[:, None] - 1.0
        col = np.clip(base[None] * (1.0 + pattern * tex), 0.0, 1.0)
        out.append(Part(p.name, p.label, p.vertices, p.faces, col))
    return out


# ------------------------------------------------------------------------------------------------
# Dressing


def _smooth_field(points: np.ndarray, rng: np.random.Generator, scale: float = 0.15) -> np.ndarray:
    """A smooth random field in [0, 1] over 3-D points (sum of a few random plane waves)."""
    f = np.zeros(len(points))
    for _ in range(4):
        k = rng.normal(size=3)
        k *= (2 * np.pi / scale) / np.linalg.norm(k) * rng.uniform(0.5, 1.0)
        f += np.sin(points @ k + rng.uniform(0, 2 * np.pi))
    return 0.5 + f / 8.0


def _along(rest: np.ndarray, sel: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Normalised coordinate in [0, 1] of ``rest[sel]`` along ``axis``: 0 nearest the body centre."""
    t = rest[sel] @ axis
    return (t - t.min()) / max(t.max() - t.min(), 1e-9)


def _selections(rest: np.ndarray, regions: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean vertex masks of the garment pieces, from the rest pose and the body regions."""
    reg = regions
    z = rest[:, 2]
    torso = reg == _R["torso"]
    tz = z[torso]
    waist = tz.min() + 0.36 * (tz.max() - tz.min())
    hip = tz.min() + 0.12 * (tz.max() - tz.min())
    masks: dict[str, np.ndarray] = {}
    lat = np.abs(rest[:, 0])

    def frac(region: str, key: np.ndarray) -> np.ndarray:
        out = np.full(len(rest), np.nan)
        m = reg == _R[region]
        k = key[m]
        out[m] = (k - k.min()) / max(k.max() - k.min(), 1e-9)
        return out

    up_arm = frac("upper_arm", lat)
    fore = frac("forearm", lat)
    thigh_down = frac("thigh", -z)
    shin_down = frac("shin", -z)
    upper_torso = torso & (z >= waist)
    masks["tshirt"] = upper_torso | (up_arm < 0.65)
    masks["longsleeve"] = upper_torso | (up_arm <= 1.0) | (fore < 0.85)
    masks["tank"] = upper_torso & ~(frac("torso", z) > 0.93)
    lower_torso = torso & (z < waist)
    masks["pants"] = lower_torso | (thigh_down <= 1.0) | (shin_down < 0.88)
    masks["shorts"] = lower_torso | (thigh_down < 0.55)
    masks["shoes"] = (reg == _R["foot"]) | (shin_down > 0.93)
    masks["socks"] = (shin_down > 0.12) & (shin_down <= 1.0)
    # bib overalls: the trousers, a bib over the front of the chest and two straps over the
    # shoulders (the body faces -Y); widths follow the torso's
    half = 0.5 * np.ptp(rest[torso, 0])
    front = rest[:, 1] < np.median(rest[torso, 1])
    top = tz.max()
    bib = upper_torso & front & (z <= waist + 0.6 * (top - waist)) & (lat < 0.55 * half)
    straps = upper_torso & (np.abs(lat - 0.45 * half) < 0.1 * half)
    masks["overalls"] = masks["pants"] | bib | straps
    masks["_bib_or_straps"] = bib | straps
    masks["_front"] = front
    masks["_half_width"] = np.array([half])
    head = reg == _R["head_neck"]
    hz = z[head]
    head_top = hz.max()
    head_h = head_top - hz.min()
    # hair: the upper back of the head and the crown, not the face (the body faces -Y)
    crown = head & (z > head_top - 0.28 * head_h)
    back = head & (z > head_top - 0.55 * head_h) & (rest[:, 1] > np.median(rest[head, 1]) + 0.01)
    masks["hair"] = crown | back
    masks["_waist"] = np.array([waist])
    masks["_hip"] = np.array([hip])
    return masks


def _offset_part(name, label, mask, posed, normals, faces, offset) -> Part:
    sub = faces[mask[faces].all(axis=1)]
    verts, sub = remove_unused(posed + normals * offset[:, None], sub)
    return Part(name, label, verts, sub)


def _hull_grid(
    posed: np.ndarray,
    regions: np.ndarray,
    top_z: float,
    bottom_z: float,
    margin: float,
    flare: float,
    n_theta: int = 48,
    n_z: int = 24,
):
    """Radii of a closed-around, open-ended A-line tube enclosing hips and legs between two
    heights (a skirt): (centre (2,), heights (n_z,), radii (n_z, n_theta))."""
    legs = np.isin(regions, [_R["torso"], _R["thigh"], _R["shin"]])
    pts = posed[legs]
    band = (pts[:, 2] < top_z + 0.03) & (pts[:, 2] > bottom_z - 0.05)
    pts = pts[band]
    centre = np.median(pts[:, :2], axis=0)
    zs = np.linspace(top_z, bottom_z, n_z)
    ang = np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0]) % (2 * np.pi)
    rad = np.linalg.norm(pts[:, :2] - centre, axis=1)
    r = np.zeros((n_z, n_theta))
    sector = np.floor(ang / (2 * np.pi) * n_theta).astype(int) % n_theta
    for i, zc in enumerate(zs):
        near = np.abs(pts[:, 2] - zc) < 0.04
        for s in range(n_theta):
            sel = near & (np.abs((sector - s + n_theta // 2) % n_theta - n_theta // 2) <= 1)
            r[i, s] = rad[sel].max() if sel.any() else 0.0
    r = np.maximum.accumulate(r, axis=0)  # A-line: never narrower lower down
    r = (r + np.roll(r, 1, 1) + np.roll(r, -1, 1)) / 3.0
    r += margin + flare * np.linspace(0, 1, n_z)[:, None] ** 1.5
    return centre, zs, r


def _hull_radius(centre: np.ndarray, zs: np.ndarray, r: np.ndarray, points: np.ndarray):
    """The tube's radius at each point's height (clamped to the tube's span) and angle about its
    axis, and the point's own distance from the axis."""
    n_z, n_theta = r.shape
    rel = points[:, :2] - centre
    ang = np.arctan2(rel[:, 1], rel[:, 0]) % (2 * np.pi) / (2 * np.pi) * n_theta
    zi = np.clip((zs[0] - points[:, 2]) / max(zs[0] - zs[-1], 1e-9) * (n_z - 1), 0, n_z - 1)
    i0 = np.minimum(np.floor(zi).astype(int), n_z - 2)
    s0 = np.floor(ang).astype(int) % n_theta
    s1 = (s0 + 1) % n_theta
    ti, ts = zi - i0, ang - np.floor(ang)
    rr = (1 - ti) * ((1 - ts) * r[i0, s0] + ts * r[i0, s1]) + ti * ((1 - ts) * r[i0 + 1, s0] + ts * r[i0 + 1, s1])
    return rr, np.linalg.norm(rel, axis=1)


def _set_radius(points: np.ndarray, centre: np.ndarray, rad: np.ndarray, new_rad: np.ndarray):
    """Move points horizontally from the tube's axis to the distances ``new_rad``."""
    rel = points[:, :2] - centre
    out = points.copy()
    out[:, :2] = centre + rel * (new_rad / np.maximum(rad, 1e-9))[:, None]
    return out


def _over_waistband(points: np.ndarray, hull, gap: float) -> np.ndarray:
    """Points of a garment worn over a skirt (``hull``: :func:`_hull_grid`) moved out to ``gap``
    outside the skirt where they lie inside it, blending in over the 5 cm above its waistband."""
    centre, zs, r = hull
    rr, rad = _hull_radius(centre, zs, r, points)
    w = np.clip(1 - (points[:, 2] - zs[0]) / 0.05, 0, 1)
    return _set_radius(points, centre, rad, rad + w * np.maximum(rr + gap - rad, 0))


def _hull_part(name: str, centre: np.ndarray, zs: np.ndarray, r: np.ndarray) -> Part:
    n_z, n_theta = r.shape
    theta = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    x = centre[0] + r * np.cos(theta)[None]
    y = centre[1] + r * np.sin(theta)[None]
    verts = np.stack([x, y, np.repeat(zs[:, None], n_theta, 1)], -1).reshape(-1, 3)
    faces = []
    for i in range(n_z - 1):
        for s in range(n_theta):
            a, b = i * n_theta + s, i * n_theta + (s + 1) % n_theta
            c, d = a + n_theta, b + n_theta
            faces += [(a, c, b), (b, c, d)]
    return Part(name, SCAN_LABELS.index("skirt"), verts, np.asarray(faces, dtype=np.int64))


def _skirt_hull(
    posed: np.ndarray,
    regions: np.ndarray,
    top_z: float,
    bottom_z: float,
    margin: float,
    flare: float,
    n_theta: int = 48,
    n_z: int = 24,
) -> Part:
    """A closed-around, open-ended tube enclosing hips and legs between two heights (a skirt)."""
    return _hull_part("skirt", *_hull_grid(posed, regions, top_z, bottom_z, margin, flare, n_theta, n_z))


def dress_body(
    posed: np.ndarray,
    faces: np.ndarray,
    regions: np.ndarray,
    rest: np.ndarray,
    outfit: Outfit,
    rng: np.random.Generator,
) -> list[Part]:
    """The body and its garments as labelled parts. ``posed``/``rest``: (V, 3) posed and rest-pose
    vertices of the same body; ``regions``: (V,) index into ``REGIONS``.

    Skirts and dresses: a dress is one garment, its fitted bodice flowing into the A-line skirt at
    the waist without a hem there (the bodice's lowest 8 cm are drawn onto the skirt's top ring); a
    top worn with a skirt is a separate garment that hangs over the skirt's waistband, its hem a
    free edge 4-10 cm below the waist standing 8-14 mm off the skirt, or (``Outfit.tucked``) is
    tucked in under the waistband, which then stands 5 mm off the top."""
    posed = np.asarray(posed, np.float64)
    normals = vertex_normals(posed, faces)
    masks = _selections(rest, regions)
    field_ = _smooth_field(rest, rng)
    base = 0.006
    parts = [Part("body", SCAN_LABELS.index("skin"), posed, np.asarray(faces, np.int64))]
    waist_rest = masks["_waist"][0]
    hem = np.clip((waist_rest + 0.25 - rest[:, 2]) / 0.25, 0, 1)  # looser towards a top's hem
    torso = regions == _R["torso"]
    hull = None
    if outfit.skirt:
        waist_idx = np.flatnonzero(torso & (np.abs(rest[:, 2] - waist_rest) < 0.015))
        top_z = float(posed[waist_idx, 2].mean()) if len(waist_idx) else float(posed[:, 2].mean())
        knee = np.flatnonzero(regions == _R["shin"])
        knee_z = float(posed[knee, 2].max()) if len(knee) else top_z - 0.5
        length = rng.uniform(0.75, 1.05) * (top_z - knee_z)
        hull = _hull_grid(posed, regions, top_z, top_z - length, margin=base + 0.004, flare=rng.uniform(0.02, 0.08))

    # the top's offset over the whole body (also where it does not reach: what lies over it needs it);
    # a top tucked into bib overalls is not looser towards its hem
    top_off = base + outfit.looseness * (0.6 * field_ + (0.0 if outfit.lower == "overalls" else 0.8) * hem) + 0.004
    if outfit.tight:
        top_off = 0.002 + 0.002 * field_
    top_mask = np.zeros(len(posed), dtype=bool)
    if outfit.upper:
        off = top_off
        mask = masks[outfit.upper]
        if hull is not None:
            # worn with a skirt: the top reaches 4-10 cm below the waist
            drop = rng.uniform(0.04, 0.10)
            mask = mask | (torso & (rest[:, 2] >= waist_rest - drop) & (rest[:, 2] < waist_rest))
        top = _offset_part(outfit.upper, SCAN_LABELS.index("upper"), mask, posed, normals, faces, off)
        if hull is not None:
            centre, zs, r = hull
            rr, rad = _hull_radius(centre, zs, r, top.vertices)
            if outfit.tucked:  # inside the skirt below its waistband, which stands 5 mm off it
                inside = top.vertices[:, 2] < zs[0]
                top.vertices = _set_radius(
                    top.vertices, centre, rad, np.where(inside, np.minimum(rad, rr - 0.004), rad)
                )
                rt, radt = _hull_radius(centre, zs, r, top.vertices[inside])
                n_z, n_theta = r.shape
                s = (
                    np.floor(
                        np.arctan2(*(top.vertices[inside, :2] - centre).T[::-1]) % (2 * np.pi) / (2 * np.pi) * n_theta
                    ).astype(int)
                    % n_theta
                )
                need = np.zeros(n_theta)
                np.maximum.at(need, s, radt + 0.005)
                need = np.maximum(need, np.roll(need, 1))
                need = np.maximum(need, np.roll(need, -1))
                band = (zs[0] - zs) < 0.06
                r = r.copy()
                r[band] = np.maximum(r[band], need[None])
                hull = (centre, zs, np.maximum.accumulate(r, axis=0))
            else:  # over the waistband: 8-14 mm outside the skirt, blending in 5 cm above it
                top.vertices = _over_waistband(top.vertices, hull, rng.uniform(0.008, 0.014))
        parts.append(top)
        top_mask = mask
    if outfit.jacket:
        # long sleeves, hip length, open down the front; 8-14 mm outside whatever it covers
        drop = rng.uniform(0.08, 0.15)
        opening = rng.uniform(0.12, 0.30) * masks["_half_width"][0]
        jmask = masks["longsleeve"] | (torso & (rest[:, 2] >= waist_rest - drop))
        jmask &= ~(torso & masks["_front"] & (np.abs(rest[:, 0]) < opening))
        under = np.maximum(np.where(top_mask, top_off, base), base + outfit.looseness * 0.6 * field_)
        joff = under + rng.uniform(0.008, 0.014) + 0.004 * field_
        jacket = _offset_part("jacket", SCAN_LABELS.index("upper"), jmask, posed, normals, faces, joff)
        if hull is not None:  # over the skirt's waistband, like a top that is not tucked in
            jacket.vertices = _over_waistband(jacket.vertices, hull, rng.uniform(0.008, 0.014))
        parts.append(jacket)
    if outfit.lower:
        off = base + outfit.looseness * 0.6 * field_
        if outfit.lower == "overalls":
            # the bib, the straps and the waistband stand 5 mm outside the top tucked in under them
            over = masks["_bib_or_straps"] | (torso & (rest[:, 2] >= waist_rest - 0.08))
            off = np.where(over, np.maximum(off, top_off + 0.005), off)
        parts.append(
            _offset_part(outfit.lower, SCAN_LABELS.index("lower"), masks[outfit.lower], posed, normals, faces, off)
        )
    if outfit.socks:
        sock = _offset_part(
            "socks", SCAN_LABELS.index("shoes"), masks["socks"], posed, normals, faces, 0.0025 + 0.001 * field_
        )
        parts.append(sock)
    if hull is not None:
        centre, zs, r = hull
        if outfit.skirt == "dress":
            # one garment: a bodice fitted at the waist (10 mm off the body there, looser above)
            # whose lowest 8 cm are drawn onto the skirt's top ring, so it flows into the skirt
            off = base + 0.004 + outfit.looseness * 0.6 * field_ * (1 - hem)
            mask = masks["tank"] | (torso & (rest[:, 2] >= waist_rest - 0.03))
            mask &= ~(torso & (rest[:, 2] > rest[torso, 2].max() - 0.07 * np.ptp(rest[torso, 2])))
            bodice = _offset_part("dress_bodice", SCAN_LABELS.index("skirt"), mask, posed, normals, faces, off)
            rr, rad = _hull_radius(centre, zs, r, bodice.vertices)
            w = np.clip(1 - (bodice.vertices[:, 2] - zs[0]) / 0.08, 0, 1) ** 2
            bodice.vertices = _set_radius(bodice.vertices, centre, rad, rad + w * (rr - rad))
            parts.append(bodice)
            parts.append(_hull_part("dress_skirt", centre, zs, r))
        else:
            parts.append(_hull_part("skirt", centre, zs, r))
    if outfit.shoes:
        off = np.full(len(posed), 0.008)
        sole = masks["shoes"] & (normals[:, 2] < -0.5)
        off[sole] = 0.018
        parts.append(_offset_part("shoes", SCAN_LABELS.index("shoes"), masks["shoes"], posed, normals, faces, off))
    if outfit.hair:
        off = 0.012 + 0.01 * field_
        parts.append(_offset_part("hair", SCAN_LABELS.index("hair"), masks["hair"], posed, normals, faces, off))
    return parts


_UPPER_REGIONS = (_R["torso"], _R["upper_arm"], _R["forearm"])
_MH_CACHE: dict[tuple[int, str], tuple[object, list]] = {}


def makehuman_pieces(body, outfit: str) -> list[tuple[object, np.ndarray]]:
    """The pieces of a bundled MakeHuman outfit bound to ``body`` (Anny) and the truth label
    (index into ``SCAN_LABELS``) of each piece vertex; bound once per body and outfit, then cached."""
    key = (id(body), outfit)
    hit = _MH_CACHE.get(key)
    if hit is not None and hit[0] is body:
        return hit[1]
    default = _mh.anny_default_vertices(body)
    regions = np.asarray(body.regions)
    tree = cKDTree(default)
    pieces = []
    for g in _mh.load_garments(body, (outfit,)):
        if g.kind == "upper":
            lab = np.full(len(g.rest_vertices), SCAN_LABELS.index("upper"))
        elif g.kind in ("pants", "shorts"):
            lab = np.full(len(g.rest_vertices), SCAN_LABELS.index("lower"))
        else:  # a jumpsuit: by the body region under each vertex on the default body
            _, near = tree.query(g.rest_vertices)
            lab = np.where(
                np.isin(regions[near], _UPPER_REGIONS), SCAN_LABELS.index("upper"), SCAN_LABELS.index("lower")
            )
        pieces.append((g, lab.astype(np.int64)))
    _MH_CACHE[key] = (body, pieces)
    return pieces


def makehuman_parts(body, outfit: str, posed: np.ndarray) -> list[Part]:
    """The pieces of a bundled MakeHuman outfit dressed on ``posed`` vertices of ``body`` as
    labelled parts (a piece with two labels, a jumpsuit, becomes two parts)."""
    parts = []
    for g, lab in makehuman_pieces(body, outfit):
        verts = g.binding.apply(np.asarray(posed, np.float64))
        piece = g.name.split("/")[-1]
        face_lab = np.where(
            (lab[g.faces] == SCAN_LABELS.index("upper")).sum(1) >= 2,
            SCAN_LABELS.index("upper"),
            SCAN_LABELS.index("lower"),
        )
        present = np.unique(face_lab)
        for k in present:
            pv, pf = remove_unused(verts, g.faces[face_lab == k])
            name = f"mh_{piece}" if len(present) == 1 else f"mh_{piece}_{SCAN_LABELS[k]}"
            parts.append(Part(name, int(k), pv, pf))
    return parts


# ------------------------------------------------------------------------------------------------
# Scanning


def _cameras(center: np.ndarray, height: float, cfg: ScanConfig, rng: np.random.Generator):
    """(eye, target) pairs on rings around the vertical axis through ``center``."""
    cams = []
    for _k, h in enumerate(cfg.ring_heights):
        phase = rng.uniform(0, 2 * np.pi)
        for i in range(cfg.cameras_per_ring):
            a = phase + 2 * np.pi * i / cfg.cameras_per_ring
            eye = np.array([center[0] + cfg.distance * np.cos(a), center[1] + cfg.distance * np.sin(a), h * height])
            target = np.array([center[0], center[1], np.clip(h * height, 0.3 * height, 0.7 * height)])
            cams.append((eye, target))
    return cams


def _rays(eye: np.ndarray, target: np.ndarray, cfg: ScanConfig) -> np.ndarray:
    w, h = cfg.resolution
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    f = 0.5 * h / np.tan(np.radians(cfg.fov_deg) / 2)
    u, v = np.meshgrid(np.arange(w) - (w - 1) / 2, np.arange(h) - (h - 1) / 2)
    d = fwd[None, None] * f + right[None, None] * u[..., None] - up[None, None] * v[..., None]
    d = d.reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([np.broadcast_to(eye, d.shape), d], axis=1)


def scan_parts(parts: list[Part], cfg: ScanConfig, rng: np.random.Generator):
    """Depth images of the scene from every camera, back-projected and fused.

    Returns ``points`` (N, 3), ``normals`` (N, 3) facing the camera that saw each point (estimated
    from the points themselves, as a real pipeline must), and ``labels`` (N,) of the part hit."""
    points, normals, labels, _ = _scan(parts, cfg, rng, None)
    return points, normals, labels


def _scan(parts: list[Part], cfg: ScanConfig, rng: np.random.Generator, colour_rng: np.random.Generator | None):
    """:func:`scan_parts`, and the colour each point was seen in when ``colour_rng`` is given and every
    part has colours (else None): the albedo at the hit times the camera's exposure and the shading
    (0.6 + 0.4 cos of the angle between ray and surface), plus noise."""
    import open3d as o3d

    # the whole scene as one mesh, each triangle knowing its part's label
    allv = np.concatenate([p.vertices for p in parts])
    start = np.cumsum([0] + [len(p.vertices) for p in parts])
    allf = np.concatenate([np.asarray(p.faces, np.int64) + s for p, s in zip(parts, start)])
    face_label = np.concatenate([np.full(len(p.faces), p.label, np.int64) for p in parts])
    scene = scene_for(allv, allf)
    # triangle normals as embree sees them (float32 vertices)
    normal = face_normals(allv.astype(np.float32), allf)
    center = 0.5 * (allv.min(0) + allv.max(0))
    height = float(allv[:, 2].max() - allv[:, 2].min())
    coloured = colour_rng is not None and all(p.colours is not None for p in parts)
    allc = np.concatenate([p.colours for p in parts]) if coloured else None
    pts, lab, eyes, cols = [], [], [], []
    for eye, target in _cameras(center, height, cfg, rng):
        rays = _rays(eye, target, cfg)
        t, tri, bary = scene.cast_first(rays[:, :3], rays[:, 3:])
        ok = np.isfinite(t)
        cosang = np.abs(np.einsum("ij,ij->i", normal[np.maximum(tri, 0)], rays[:, 3:]))
        ok &= cosang > cfg.grazing_cos
        ok &= rng.random(len(t)) > cfg.dropout
        tt = t[ok] + rng.normal(0, cfg.noise_mm / 1000.0, ok.sum())
        pts.append(rays[ok, :3] + rays[ok, 3:] * tt[:, None])
        lab.append(face_label[tri[ok]])
        eyes.append(np.broadcast_to(eye, (ok.sum(), 3)))
        if coloured:
            albedo = np.einsum("nk,nkc->nc", bary[ok], allc[allf[tri[ok]]])
            gain = 1.0 + colour_rng.uniform(-cfg.exposure, cfg.exposure)
            shade = 0.6 + 0.4 * cosang[ok, None]
            noise = colour_rng.normal(0, cfg.colour_noise, (ok.sum(), 3))
            cols.append(np.clip(albedo * gain * shade + noise, 0.0, 1.0))
    points = np.concatenate(pts)
    labels = np.concatenate(lab)
    eye = np.concatenate(eyes)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02, max_nn=20))
    normals = np.asarray(pcd.normals)
    flip = np.einsum("ij,ij->i", normals, eye - points) < 0
    normals[flip] *= -1
    return points, normals, labels, (np.concatenate(cols) if coloured else None)


def reconstruct(
    points: np.ndarray,
    normals: np.ndarray,
    depth: int = 8,
    trim_quantile: float = 0.03,
    colours: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Screened Poisson surface of an oriented point cloud; low-density vertices trimmed and pieces
    under 2 % of the largest one dropped. Returns (vertices, faces, the vertex colours Poisson
    interpolates from the points' ``colours``, or None without them)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    if colours is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colours, np.float64))
    # one thread: open3d's threaded Poisson does not give the same surface twice for the same points
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth, n_threads=1)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, trim_quantile))
    tri, counts, _ = mesh.cluster_connected_triangles()
    tri, counts = np.asarray(tri), np.asarray(counts)
    if len(counts):  # drop floating specks, keep every sizeable piece (legs below a skirt)
        mesh.remove_triangles_by_mask(counts[tri] < 0.02 * counts.max())
        mesh.remove_unreferenced_vertices()
    v = np.asarray(mesh.vertices).astype(np.float64)
    f = np.asarray(mesh.triangles).astype(np.int64)
    if len(f) == 0:
        raise InputError("Poisson reconstruction of the virtual scan produced no surface.")
    c = np.clip(np.asarray(mesh.vertex_colors, np.float64), 0.0, 1.0) if colours is not None else None
    return v, f, c


@dataclass
class VirtualScan:
    """A reconstructed scan and its truth."""

    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    """(V,) index into ``SCAN_LABELS`` of the part each scan vertex came from."""
    parts: list[Part]
    truth: dict = field(default_factory=dict)
    """Body parameters and truth arrays (``body_vertices``, ``joints``), JSON-able except arrays."""
    colours: np.ndarray | None = None
    """(V, 3) vertex colours in [0, 1] (``ScanConfig.colour``), or None."""


def virtual_scan(
    parts: list[Part], cfg: ScanConfig = ScanConfig(), seed: int = 0, truth: dict | None = None
) -> VirtualScan:
    """Scan a scene of labelled parts into a fused, noisy, holed, reconstructed mesh with labels
    (and colours, with ``cfg.colour``: unpainted parts are painted first)."""
    rng = np.random.default_rng(seed)
    colour_rng = None
    if cfg.colour:
        colour_rng = np.random.default_rng([seed, 7])
        if any(p.colours is None for p in parts):
            parts = paint_parts(parts, colour_rng)
    points, normals, labels, colours = _scan(parts, cfg, rng, colour_rng)
    if len(points) < 1000:
        raise InputError("the virtual cameras saw almost nothing of the scene.")
    v, f, c = reconstruct(points, normals, cfg.poisson_depth, cfg.trim_quantile, colours)
    _, idx = cKDTree(points).query(v, k=5)
    votes = labels[idx]
    lab = np.array([np.bincount(r, minlength=len(SCAN_LABELS)).argmax() for r in votes], dtype=np.int64)
    return VirtualScan(v, f, lab, parts, dict(truth or {}), c)


# ------------------------------------------------------------------------------------------------
# Scenes


def to_pipeline_frame(parts: list[Part], truth_points: dict[str, np.ndarray] | None = None, yaw: float = 0.0):
    """Rotate a Z-up scene by ``yaw`` about Z, then put its lowest point at z=0 and centre it in XY
    (the frame ``cleanup`` hands on). Applies the same motion to the arrays in ``truth_points``."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    allv = np.concatenate([p.vertices for p in parts]) @ R.T
    shift = np.array(
        [-0.5 * (allv[:, 0].min() + allv[:, 0].max()), -0.5 * (allv[:, 1].min() + allv[:, 1].max()), -allv[:, 2].min()]
    )
    out = [Part(p.name, p.label, p.vertices @ R.T + shift, p.faces, p.colours) for p in parts]
    moved = {k: np.asarray(v) @ R.T + shift for k, v in (truth_points or {}).items()}
    return out, moved, R, shift


def anny_scene(body, shape: np.ndarray, pose: np.ndarray, outfit: Outfit, seed: int = 0, yaw: float = 0.0):
    """Pose ``body`` (a BodyModel), dress it in ``outfit`` (procedural, or MakeHuman garments when
    ``outfit.makehuman`` is set; those need Anny) and move it into the pipeline frame.

    Returns (parts, truth) where truth holds the parameters and the truth body vertices and joints
    in the scene frame."""
    rng = np.random.default_rng(seed)
    out = body.forward(pose=pose, shape=shape)
    rest = body.tpose_vertices(shape)
    parts = dress_body(out.vertices, body.faces, body.regions, rest, outfit, rng)
    if outfit.makehuman:  # artist garments between the body and the procedural shoes and hair
        parts[1:1] = makehuman_parts(body, outfit.makehuman, out.vertices)
    parts, moved, R, shift = to_pipeline_frame(parts, {"body_vertices": out.vertices, "joints": out.joints}, yaw)
    truth = {
        "source": "anny",
        "body": getattr(body, "name", "body"),
        "outfit": outfit.name,
        "shape": np.asarray(shape, float).tolist(),
        "pose": np.asarray(pose, float).tolist(),
        "yaw": float(yaw),
        "frame_rotation": R.tolist(),
        "frame_shift": shift.tolist(),
        "body_vertices": moved["body_vertices"],
        "joints": moved["joints"],
    }
    return parts, truth


def load_obj_labelled(path: Path, labels_path: Path | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a plain OBJ (v/f lines only, polygons fanned into triangles) and optional per-vertex
    labels, one integer a line ('#' lines ignored)."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise StorageError(f"cannot read {path}: {e.strerror}.") from e
    verts, faces = [], []
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
            faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    if len(v) == 0 or len(f) == 0 or not np.isfinite(v).all():
        raise InputError(f"{path} holds no usable triangle mesh.")
    lab = None
    if labels_path is not None:
        rows = [ln.strip() for ln in Path(labels_path).read_text().splitlines()]
        lab = np.asarray([int(r) for r in rows if r and not r.startswith("#")], np.int64)
        if len(lab) != len(v):
            raise InputError(f"{labels_path} has {len(lab)} labels for {len(v)} vertices.")
    return v, f, lab


COMPOSITE_LABELS = {0: SCAN_LABELS.index("skin"), 1: SCAN_LABELS.index("upper"), 2: SCAN_LABELS.index("shoes")}
"""Composite labels (0 body, 1 outfit, 2 shoes) as ``SCAN_LABELS``; the outfit is one mesh (top and
bottom together), so evaluation on composites merges upper, lower and skirt into one class."""


def composite_scene(obj_path: Path, labels_path: Path, yaw: float = 0.0):
    """A shared composite (metres, Y up) as parts in the pipeline frame (Z up)."""
    v, f, lab = load_obj_labelled(obj_path, labels_path)
    v = v @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]).T  # Y up -> Z up
    parts = []
    for raw, target in COMPOSITE_LABELS.items():
        fm = (lab[f] == raw).all(axis=1)
        if fm.any():
            pv, pf = remove_unused(v, f[fm])
            name = {0: "body", 1: "outfit", 2: "shoes"}[raw]
            parts.append(Part(name, target, pv, pf))
    parts, _, R, shift = to_pipeline_frame(parts, None, yaw)
    return parts, {
        "source": "composite",
        "file": Path(obj_path).name,
        "yaw": float(yaw),
        "frame_rotation": R.tolist(),
        "frame_shift": shift.tolist(),
    }


def write_virtual_scan(scan: VirtualScan, folder: Path) -> dict[str, Path]:
    """Write ``scan.ply``, ``labels.npy``, ``truth.json`` (+ ``truth.npz`` with the truth arrays)
    and one ``part_<name>.ply`` per scene part into ``folder``."""
    import trimesh

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "scan": folder / "scan.ply",
        "labels": folder / "labels.npy",
        "truth": folder / "truth.json",
        "arrays": folder / "truth.npz",
    }
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    if scan.colours is not None:
        mesh.visual.vertex_colors = np.concatenate(
            [np.round(255 * scan.colours), np.full((len(scan.colours), 1), 255)], axis=1
        ).astype(np.uint8)
    mesh.export(files["scan"])
    np.save(files["labels"], scan.labels)
    arrays = {k: np.asarray(v) for k, v in scan.truth.items() if isinstance(v, np.ndarray)}
    meta = {k: v for k, v in scan.truth.items() if not isinstance(v, np.ndarray)}
    meta["labels"] = list(SCAN_LABELS)
    meta["parts"] = []
    for p in scan.parts:
        pf = folder / f"part_{p.name}.ply"
        trimesh.Trimesh(p.vertices, p.faces, process=False).export(pf)
        meta["parts"].append({"name": p.name, "label": SCAN_LABELS[p.label], "file": pf.name})
    np.savez_compressed(files["arrays"], **arrays)
    files["truth"].write_text(json.dumps(meta, indent=1))
    return files


def read_scan_colours(folder: Path) -> np.ndarray | None:
    """(V, 3) vertex colours in [0, 1] of a folder's ``scan.ply``, or None if it has none."""
    import trimesh

    m = trimesh.load(Path(folder) / "scan.ply", process=False, force="mesh")
    if getattr(m.visual, "kind", None) != "vertex":
        return None
    return np.asarray(m.visual.vertex_colors, np.float64)[:, :3] / 255.0


def read_virtual_scan(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(vertices, faces, labels, truth) of a folder written by :func:`write_virtual_scan`; the truth
    dict carries the arrays of ``truth.npz`` too."""
    import trimesh

    folder = Path(folder)
    m = trimesh.load(folder / "scan.ply", process=False, force="mesh")
    truth = json.loads((folder / "truth.json").read_text())
    with np.load(folder / "truth.npz", allow_pickle=False) as z:
        truth.update({k: z[k] for k in z.files})
    return (
        np.asarray(m.vertices, np.float64),
        np.asarray(m.faces, np.int64),
        np.load(folder / "labels.npy", allow_pickle=False),
        truth,
    )


def random_pose(body, rng: np.random.Generator, arms: str | None = None) -> np.ndarray:
    """A plausible standing pose: arms down, out or up (or ``arms="A"``: an A-pose, the arms 29-46
    degrees below horizontal, the usual scanning pose), elbows bent forwards by up to 46 degrees, legs
    a little apart, a turn of the trunk and head; axis-angles in the protocol's T-pose world axes.
    (Before 2026-12-25 the elbows bent backwards, hyperextended: the sign of the turn about Z.)"""
    sj = body.semantic_joints()
    pose = np.zeros((len(body.bone_names), 3))
    arms = arms or rng.choice(["down", "down", "out", "up"])
    lifts = {"down": rng.uniform(0.9, 1.25), "out": rng.uniform(0.2, 0.6), "up": rng.uniform(-0.9, -0.5)}
    lift = rng.uniform(0.5, 0.8) if arms == "A" else lifts[arms]  # the draws of the other poses as before
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        pose[sj[f"{side}_shoulder"]] = [
            rng.uniform(-0.25, 0.25),
            sgn * (lift + rng.normal(0, 0.08)),
            rng.uniform(-0.2, 0.2),
        ]
        pose[sj[f"{side}_elbow"]] = [0.0, 0.0, -sgn * rng.uniform(0.0, 0.8)]  # forwards (see special_pose)
        pose[sj[f"{side}_hip"]] = [rng.uniform(-0.25, 0.15), sgn * rng.uniform(0.0, 0.12), 0.0]
        pose[sj[f"{side}_knee"]] = [rng.uniform(0.0, 0.3), 0.0, 0.0]
    pose[sj["spine"]] = rng.normal(0, [0.06, 0.06, 0.15])
    pose[sj["head"]] = rng.normal(0, [0.1, 0.05, 0.25])
    return pose


SPECIAL_POSES = ("close", "crossed", "step", "sit")
"""Poses beyond :func:`random_pose`'s (issue 16's harder set): arms hanging close to the body, arms
folded in front of the chest, a step, sitting on nothing."""


def special_pose(body, rng: np.random.Generator, kind: str) -> np.ndarray:
    """A pose of :data:`SPECIAL_POSES` with a little random variation (axis-angles in the T-pose world
    axes, as :func:`random_pose`): ``close`` — arms down against the sides; ``crossed`` — forearms
    folded across the front of the chest (upper arms down, turned in, elbows bent 90-105°);
    ``step`` — one thigh forward, the other back; ``sit`` — hips and knees bent about 80-90°. The
    elbows bend forwards (in these axes a positive turn about Z carries the left forearm backwards)."""
    from scipy.spatial.transform import Rotation

    if kind not in SPECIAL_POSES:
        raise InputError(f"Unknown pose {kind!r}; known: {', '.join(SPECIAL_POSES)}.")
    sj = body.semantic_joints()
    pose = np.zeros((len(body.bone_names), 3))
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        if kind == "close":
            pose[sj[f"{side}_shoulder"]] = [rng.uniform(-0.1, 0.1), sgn * rng.uniform(1.35, 1.5), 0.0]
            pose[sj[f"{side}_elbow"]] = [0.0, 0.0, -sgn * rng.uniform(0.05, 0.3)]
        elif kind == "crossed":
            turn = (
                Rotation.from_rotvec([0.0, sgn * rng.uniform(1.15, 1.35), 0.0])
                * Rotation.from_rotvec([rng.uniform(0.9, 1.1), 0.0, 0.0])
                * Rotation.from_rotvec([0.0, 0.0, -sgn * rng.uniform(0.25, 0.45)])
            )
            pose[sj[f"{side}_shoulder"]] = turn.as_rotvec()
            pose[sj[f"{side}_elbow"]] = [0.0, 0.0, -sgn * rng.uniform(1.6, 1.85)]
        else:
            pose[sj[f"{side}_shoulder"]] = [rng.uniform(-0.2, 0.2), sgn * rng.uniform(0.9, 1.2), 0.0]
            pose[sj[f"{side}_elbow"]] = [0.0, 0.0, -sgn * rng.uniform(0.1, 0.5)]
    if kind == "step":
        front, back = ("l", "r") if rng.random() < 0.5 else ("r", "l")
        pose[sj[f"{front}_hip"]] = [-rng.uniform(0.35, 0.55), 0.0, 0.0]
        pose[sj[f"{back}_hip"]] = [rng.uniform(0.15, 0.3), 0.0, 0.0]
        pose[sj[f"{front}_knee"]] = [rng.uniform(0.1, 0.35), 0.0, 0.0]
        pose[sj[f"{back}_knee"]] = [rng.uniform(0.0, 0.15), 0.0, 0.0]
    elif kind == "sit":
        for side, sgn in (("l", 1.0), ("r", -1.0)):
            pose[sj[f"{side}_hip"]] = [-rng.uniform(1.3, 1.5), sgn * rng.uniform(0.0, 0.15), 0.0]
            pose[sj[f"{side}_knee"]] = [rng.uniform(1.35, 1.6), 0.0, 0.0]
    pose[sj["spine"]] = rng.normal(0, [0.04, 0.04, 0.1])
    pose[sj["head"]] = rng.normal(0, [0.08, 0.04, 0.2])
    return pose


def apose_scan(body, outfit: str, seed: int = 3) -> VirtualScan:
    """A virtual scan of Anny in an A-pose: shape, pose and facing drawn from ``[77, seed]`` (the arms
    :func:`random_pose`'s "down" draws, then lifted 29-46 degrees below horizontal), in ``outfit``
    (a name of ``OUTFITS`` or ``MAKEHUMAN_OUTFITS``). Seed 3 is the pose on which align used to leave
    an arm inside the trunk (``bench/frontend.py`` group ``lostarm``, ``tests/unit/test_fit.py``)."""
    rng = np.random.default_rng([77, seed])
    shape = random_shape(body, rng)
    pose = random_pose(body, rng, arms="down")
    sj = body.semantic_joints()
    lift = rng.uniform(0.5, 0.8)
    pose[sj["l_shoulder"], 1], pose[sj["r_shoulder"], 1] = lift, -lift
    parts, truth = anny_scene(body, shape, pose, outfit_named(outfit), seed=seed, yaw=float(rng.uniform(0, 6.28)))
    return virtual_scan(parts, ScanConfig(), seed=seed, truth=truth)


def random_shape(body, rng: np.random.Generator) -> np.ndarray:
    """A shape vector within the body model's usual range (Anny: phenotypes in [0.15, 0.85])."""
    s = np.asarray(body.default_shape(), np.float64).copy()
    if getattr(body, "name", "") == "anny":
        return rng.uniform(0.15, 0.85, size=len(s))
    return s + rng.normal(0, 0.8, size=len(s))


SCANNER_VERSION = 2
"""Version of the scenes :func:`make_scan_set` draws, written to each folder's ``truth.json``
(``scanner``): a folder of another version is made again. 2: the elbows of :func:`random_pose` bend
forwards (2026-12-25; 1, unversioned, bent them backwards)."""


def make_scan_set(
    body,
    out: Path,
    count: int,
    seed: int = 0,
    outfits: tuple[str, ...] | None = None,
    cfg: ScanConfig = ScanConfig(),
    progress=None,
    arms: str | None = None,
    poses: tuple[str, ...] | None = None,
) -> list[Path]:
    """Write ``count`` virtual scans of random Anny shapes and poses (``arms``: every scan's arm pose,
    see :func:`random_pose`; default drawn per scan; ``poses``: :data:`SPECIAL_POSES` cycled instead), cycling through ``outfits`` (names of
    ``OUTFITS`` or ``MAKEHUMAN_OUTFITS``; default: all of ``OUTFITS``), into ``out/scan_XXX/``.
    Existing complete folders made by this :data:`SCANNER_VERSION` with the same colour setting are
    kept; others are made again."""
    out = Path(out)
    names = list(outfits or OUTFITS)
    unknown = [n for n in names if n not in _known()]
    if unknown:
        raise InputError(f"Unknown outfit(s) {unknown}; known: {', '.join(_known())}.")
    folders = []
    for i in range(count):
        folder = out / f"scan_{i:03d}"
        folders.append(folder)
        if (folder / "truth.json").is_file() and (folder / "scan.ply").is_file():
            meta = json.loads((folder / "truth.json").read_text())
            if bool(meta.get("colour", False)) == cfg.colour and meta.get("scanner") == SCANNER_VERSION:
                if progress is not None:
                    progress(1)
                continue
        rng = np.random.default_rng([seed, i])
        outfit = outfit_named(names[i % len(names)])
        shape = random_shape(body, rng)
        pose = special_pose(body, rng, poses[i % len(poses)]) if poses else random_pose(body, rng, arms)
        parts, truth = anny_scene(body, shape, pose, outfit, seed=seed * 1000 + i, yaw=float(rng.uniform(0, 2 * np.pi)))
        scan = virtual_scan(
            parts, cfg, seed=seed * 1000 + i, truth={**truth, "colour": cfg.colour, "scanner": SCANNER_VERSION}
        )
        write_virtual_scan(scan, folder)
        if progress is not None:
            progress(1)
    return folders
