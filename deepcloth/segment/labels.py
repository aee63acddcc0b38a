"""Garment segmentation of a clothed scan given a fitted body.

Per scan vertex: skin, upper garment, lower garment (pants, shorts), skirt or dress, shoes, hair
(``SCAN_LABELS``). The evidence, all measured against the fitted body:

- the signed distance to the body (clothes stand off the skin, skin does not), and the median
  distance of the vertex's *ring* (the scan points whose nearest body points lie in the same 2.5 cm
  slice of the same limb: a garment goes all the way round, the fit's local errors do not);
- the roughness of the surface against the body: the spread of the body distance over a
  vertex's two-ring (median over its ring), which is larger on folded cloth than on skin, also
  where the fit sits a few millimetres inside or outside the skin;
- the body region of the nearest body point (``REGIONS``) and where on the body it is (its T-pose
  height between the pelvis and the spine joint places a waist band);
- a hem prior along each limb: a garment runs from the trunk to one hem, found as the change point
  of the ring evidence from the hips down and from the shoulders out, refined by the band where
  the surface's normal faces out along the limb (a sleeve's or a trouser leg's free edge);
  covered thighs imply covered hips;
- a skirt test over the whole scan: a skirt bridges the legs, so many thigh points are far from
  any leg (under a skirt, a leg's ring and hem count only the points on the leg); hair needs more
  distance than cloth (measured after the fitted head is re-centred on the bare face, which the
  hair pulls it away from), and the face is never hair;
- a hem test round the trunk: the free edge of a top that hangs over trousers or a skirt has an
  underside whose normal points down along the body (the body's own normal there does not); a
  narrow band of heights with many such points is a hem and becomes the top / legwear border.
  With a skirt, the top edge of a waistband over a tucked-in top (facing up) counts too; a top and
  a skirt with neither between them are one garment, a dress (labelled ``skirt``, with any skin
  the first labelling left enclosed in it on the trunk);
- a shoe covers the whole foot: a foot mostly labelled shoes is labelled shoes throughout;
- vertex colours when the scan has them (edge weights, and one Gaussian per class re-estimated
  from the first labelling: the top's from its sleeves and the legwear's from its legs where those
  differ in colour from the class's part on the trunk — a bib in the trousers' colour is legwear; a
  top and a skirt of two colours are never one dress; footwear is offered on the calves below
  shorts, where cloth unlike the skin and the legwear lies close to the leg — knee socks).

The unary costs of every class are smoothed over the mesh graph by a Potts Markov random field,
solved with alpha-expansion moves (each one a minimum s-t cut with scipy's maximum flow); the
Potts weight of an edge falls where the distance to the body steps (a hem) or the surface creases,
so borders follow hems. Components of a label smaller than ``min_component`` vertices are merged
into the label around them, so regions come out clean.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import maximum_flow

from deepcloth import geometry
from deepcloth.body.base import REGIONS, tpose_joints
from deepcloth.errors import ConfigError, InputError
from deepcloth.garment.types import HAIR, LOWER, SCAN_LABELS, SHOES, SKIN, SKIRT, UPPER
from deepcloth.geometry import closest_points, components, vertex_normals

_R = {name: i for i, name in enumerate(REGIONS)}


@dataclass(frozen=True)
class SegmentConfig:
    """Knobs of :func:`segment_scan` (the ``segment`` stage's config mirrors them)."""

    cloth_threshold_mm: float = 2.5
    """Distance off the fitted body at which a point is as likely cloth as skin."""
    roughness_weight: float = 2.0
    """Weight (m of evidence per m) of the local spread of the body distance, less ``roughness_mm``
    (cloth wrinkles, skin follows the body): it separates tight cloth from skin the fit misses."""
    roughness_mm: float = 0.9
    """Spread of the body distance over a two-ring at which the roughness cue is neutral."""
    cloth_ramp_mm: float = 1.0
    """Width of the logistic ramp from skin to cloth around that threshold."""
    smoothness: float = 1.5
    """Potts weight of the MRF (per edge, before the hem/crease attenuation)."""
    hem_step_mm: float = 4.0
    """A change of body distance of this size across an edge halves its smoothness weight."""
    hair_extra_mm: float = 4.0
    """Extra distance off the body that hair needs beyond the cloth threshold."""
    head_shift: bool = True
    """Re-centre the fitted head on the bare face (a least-squares translation) before hair is told
    from skin: hair pulls the fitted head into itself."""
    skirt_fraction: float = 0.12
    """Fraction of thigh-region points farther than ``skirt_gap_mm`` from the body that marks a skirt."""
    skirt_gap_mm: float = 40.0
    """Distance from the legs beyond which a point over the thighs bridges them (a skirt)."""
    chain_weight: float = 1.0
    """Weight of the limb hem prior (garments run from the trunk to one hem along a limb)."""
    chain_step: float = 0.02
    """Bin size (m) of the hem search along a limb."""
    hem_lip_tilt: float = 0.35
    """A scan point is on the underside of a hem where its normal points down along the trunk (out
    along a limb) by this much more (cosine) than the body's normal under it."""
    hem_min_fraction: float = 0.10
    """Fraction of the cloth points in a 2 cm band of the trunk that must be hem undersides for a
    hem running round the trunk (the top / legwear border; a top and a skirt without one are a
    dress)."""
    min_component: int = 150
    """Smaller connected pieces of a label are merged into their surroundings."""
    use_colour: bool = True
    """Use vertex colours when the scan has them."""
    colour_weight: float = 1.0
    """Weight of each class's colour model in the second labelling (scans with colour; 0.3 until
    2026-12-22, before the models came from the bare face and the cloth standing off the body)."""
    skin_colour_weight: float = 4.0
    """Cost added to skin where a point's colour is unlike the bare face's (scans with colour)."""
    skin_colour_sigmas: float = 5.0
    """Distance from the face's colour (robust standard deviations, :func:`skin_colour_distance`)
    at which a point is half-way to 'not skin' by colour."""
    sock_max_mm: float = 8.0
    """With colour, footwear is offered on the calves below the legwear's hem (knee socks under
    shorts) where the colour is unlike the skin's and the cloth lies closer to the body than this."""
    garment_colour_separation: float = 1.0
    """With colour, two sets of cloth points whose mean colours lie this many pooled standard
    deviations apart (:func:`colour_separation`) are two garments: a top and a skirt are never one
    dress, also where no hem was found between them (seen: 0.07-0.14 for dresses, 2.5-10.8 for tops
    and jackets over skirts); and where a top's sleeves differ so from its part on the trunk (a bib
    over a shirt) the top's colour is the sleeves' (the legwear's, the legs')."""
    max_body_distance_mm: float = 150.0
    """Refuse a scan whose median distance to the fitted body exceeds this (not a fitted person)."""

    def validate(self) -> None:
        """Raise ConfigError naming the ``segment`` key of the first value outside its range (run
        when the config is read, before any stage). Every number (here and in a subclass, such as
        the stage's ``min_garment_faces``) is a distance, weight, fraction or count: >= 0."""
        for key in ("cloth_ramp_mm", "hem_step_mm", "chain_step", "max_body_distance_mm"):
            if not getattr(self, key) > 0:
                raise ConfigError(f"segment.{key} must be > 0; got {getattr(self, key)}.")
        for key, hi in (("skirt_fraction", 1.0), ("hem_min_fraction", 1.0), ("hem_lip_tilt", 2.0)):
            if not 0 <= getattr(self, key) <= hi:
                raise ConfigError(f"segment.{key} must be in [0, {hi:g}]; got {getattr(self, key)}.")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if not value >= 0:
                raise ConfigError(f"segment.{f.name} must be >= 0; got {value}.")


@dataclass
class Segmentation:
    labels: np.ndarray
    """(V,) index into ``SCAN_LABELS``."""
    distance: np.ndarray
    """(V,) signed distance to the body (m, + outside)."""
    region: np.ndarray
    """(V,) body region of the nearest body point."""
    skirt: bool
    metrics: dict
    dress: bool = False
    """The top and the skirt were found to be one garment (labelled ``skirt``)."""


def nearest_body(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray, barycentric: bool = False):
    """For each point: signed distance to the body surface (+ outside), the nearest body vertex
    (largest barycentric weight of the closest triangle), and the body normal there; with
    ``barycentric`` also the closest triangle and the point's barycentric weights in it."""
    cl = closest_points(body_vertices, body_faces, points)
    vid = cl.nearest_vertex(body_faces)
    if barycentric:
        return cl.signed(), vid, cl.normal, cl.face, cl.bary
    return cl.signed(), vid, cl.normal


def _expansion(
    unary: np.ndarray, edges: np.ndarray, w: np.ndarray, labels: np.ndarray, alpha: int, scale: float = 1000.0
) -> np.ndarray:
    """One alpha-expansion move of a Potts MRF (Boykov, Veksler, Zabih 2001) by a minimum s-t cut.

    Binary variable x_v: 0 keeps the label (source side), 1 takes ``alpha`` (sink side). The Potts
    pair energy E(x_i, x_j) is written A + (C-A) x_i + (D-C) x_j + (B+C-A-D)(1-x_i) x_j
    (Kolmogorov-Zabih), whose last factor is a single i->j edge (B+C-A-D >= 0 for a metric)."""
    from scipy.sparse.csgraph import breadth_first_order

    n = len(labels)
    src, snk = n, n + 1
    cost0 = unary[np.arange(n), labels].astype(np.float64)
    cost1 = unary[:, alpha].astype(np.float64).copy()
    i, j = edges[:, 0], edges[:, 1]
    li, lj = labels[i], labels[j]
    A = w * (li != lj)
    B = w * (li != alpha)
    C = w * (lj != alpha)
    np.add.at(cost1, i, C - A)
    np.add.at(cost1, j, -C)
    pair = B + C - A
    m = np.minimum(cost0, cost1)
    cost0, cost1 = cost0 - m, cost1 - m

    def cap(x):
        return np.round(np.clip(x, 0, 1e5) * scale).astype(np.int32)

    rows = np.concatenate([np.full(n, src), np.arange(n), i])
    cols = np.concatenate([np.arange(n), np.full(n, snk), j])
    caps = np.concatenate([cap(cost1), cap(cost0), cap(pair)])
    keep = caps > 0
    g = sparse.csr_matrix((caps[keep], (rows[keep], cols[keep])), shape=(n + 2, n + 2))
    flow = maximum_flow(g, src, snk).flow
    resid = (g.astype(np.int64) - flow.astype(np.int64)).tocsr()
    resid.data = (resid.data > 0).astype(np.int8)
    resid.eliminate_zeros()
    reach = breadth_first_order(resid, src, directed=True, return_predecessors=False)
    on_source = np.zeros(n + 2, bool)
    on_source[reach] = True
    out = labels.copy()
    out[~on_source[:n]] = alpha
    return out


def mrf_labels(unary: np.ndarray, edges: np.ndarray, w: np.ndarray, sweeps: int = 1) -> np.ndarray:
    """Approximate minimiser of sum_i U_i(l_i) + sum_ij w_ij [l_i != l_j] by alpha-expansion."""
    labels = np.argmin(unary, 1)
    present = [a for a in range(unary.shape[1]) if np.isfinite(unary[:, a]).any()]

    def energy(lab):
        return unary[np.arange(len(lab)), lab].sum() + (w * (lab[edges[:, 0]] != lab[edges[:, 1]])).sum()

    best = energy(labels)
    for _ in range(sweeps):
        changed = False
        for a in present:
            cand = _expansion(unary, edges, w, labels, a)
            e = energy(cand)
            if e < best - 1e-9:
                labels, best, changed = cand, e, True
        if not changed:
            break
    return labels


def clean_components(labels: np.ndarray, edges: np.ndarray, min_size: int) -> np.ndarray:
    """Merge connected pieces of a label smaller than ``min_size`` vertices into the most common
    label on their border (repeated until stable)."""
    n = len(labels)
    out = labels.copy()
    for _ in range(4):
        same = out[edges[:, 0]] == out[edges[:, 1]]
        ncomp, comp = components(n, edge_index=edges[same])
        sizes = np.bincount(comp, minlength=ncomp)
        small = sizes[comp] < min_size
        if not small.any():
            break
        changed = False
        cross = ~same
        ei, ej = edges[cross, 0], edges[cross, 1]
        # vote of each small component for the labels across its border
        votes: dict[int, np.ndarray] = {}
        for a, b in ((ei, ej), (ej, ei)):
            sel = small[a]
            for c, lab in zip(comp[a[sel]], out[b[sel]]):
                votes.setdefault(int(c), np.zeros(len(SCAN_LABELS)))[lab] += 1
        for c, v in votes.items():
            if sizes[c] < min_size and v.sum() > 0:
                out[comp == c] = int(np.argmax(v))
                changed = True
        if not changed:
            break
    return out


def _ring_ids(rest_points: np.ndarray, region: np.ndarray, step: float = 0.025) -> np.ndarray:
    """Group id per point: body region, side (limbs) and a 2.5 cm slice along the limb (T-pose |x|
    for arms and hands, height otherwise)."""
    arm = np.isin(region, [_R["upper_arm"], _R["forearm"], _R["hand"]])
    along = np.where(arm, np.abs(rest_points[:, 0]), rest_points[:, 2])
    side = np.where(np.isin(region, [_R["torso"], _R["head_neck"]]), 0, np.sign(rest_points[:, 0]) + 2)
    key = (region * 4 + side) * 10000 + np.floor(along / step).astype(np.int64) + 5000
    return np.unique(key, return_inverse=True)[1]


def _hem_prior(
    key: np.ndarray,
    evidence: np.ndarray,
    step: float,
    lip: np.ndarray | None = None,
    min_fraction: float = 0.10,
    beyond: np.ndarray | None = None,
    near: float = 0.05,
) -> np.ndarray:
    """Signed prior (m of body distance) per point of a limb chain: + before the hem, - after it.

    ``key`` orders the points from the trunk outwards; ``evidence`` > 0 means cloth-like. The hem
    is the cut that maximises the evidence for cloth before it and for skin after it (a limb may
    also be fully bare or fully covered). Where ``lip`` marks the undersides of a free edge facing
    out along the limb and they form a hem band (:func:`find_hem`) short of the limb's end, with
    cloth-like evidence before it and skin-like evidence after it (not counting the points
    ``beyond`` the limb's garment, where shoes go), the outer end of that band replaces the cut
    when it lies within ``near`` of it or when the evidence ran to the limb's end."""
    bins = np.floor((key - key.min()) / step).astype(np.int64)
    nb = bins.max() + 1
    e = np.bincount(bins, weights=np.clip(evidence, -0.01, 0.01), minlength=nb)
    # score(k) = sum_{b<k} e_b - sum_{b>=k} e_b
    before = np.r_[0.0, np.cumsum(e)]
    score = before - (e.sum() - before)
    cut = key.min() + int(np.argmax(score)) * step
    if lip is not None:
        band = find_hem(key, lip, key.min(), key.max(), min_fraction=min_fraction)
        # (not at the limb's end: the wrist and the ankle step where the fit misses hand or foot)
        if band is not None and band + 0.02 < key.max() - 0.03:
            # a hem of this limb's garment only if cloth-like before it and skin-like after it
            # (the hem of a long top over trousers lies over the thighs too)
            inner = key < band + 0.02
            after = ~inner if beyond is None else ~inner & ~beyond
            ok = (after.sum() < 20 or np.median(evidence[after]) < 0) and (
                inner.sum() < 20 or np.median(evidence[inner]) > 0
            )
            # it refines the evidence's cut nearby, or ends a garment the evidence ran to the
            # limb's end (trousers over shoes)
            if ok and (abs(band + 0.02 - cut) <= near or cut >= key.max()):
                cut = band + 0.02
    return np.where(key < cut, 1.0, -1.0) * 0.006


def _group_median(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Median of ``values`` within each group, broadcast back to the members."""
    order = np.lexsort((values, groups))
    g = groups[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    ends = np.r_[starts[1:], len(g)]
    med = values[order][(starts + ends - 1) // 2]
    out = np.empty_like(values)
    out[order] = np.repeat(med, ends - starts)
    return out


def _ring_spread(d: np.ndarray, edges: np.ndarray, n: int) -> np.ndarray:
    """Standard deviation of ``d`` over each vertex's two-ring on the mesh graph."""
    a = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    a = (a + a.T + sparse.identity(n)).tocsr()
    a2 = a @ a
    a2.data[:] = 1.0
    deg = np.asarray(a2.sum(1)).ravel()
    m1 = a2 @ d / deg
    m2 = a2 @ (d * d) / deg
    return np.sqrt(np.maximum(m2 - m1 * m1, 0.0))


def _rotation(rest: np.ndarray, posed: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """The rotation that best maps the rest-pose vertices ``sel`` onto the posed ones (Kabsch)."""
    p = posed[sel] - posed[sel].mean(0)
    q = rest[sel] - rest[sel].mean(0)
    u, _, vt = np.linalg.svd(q.T @ p)
    d = np.sign(np.linalg.det(u @ vt))
    return (u @ np.diag([1.0, 1.0, d]) @ vt).T


def body_axis(rest: np.ndarray, posed: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """The rest pose's up axis (+Z) as the posed body carries it: the rotation that best maps the
    rest-pose vertices ``sel`` onto the posed ones (Kabsch), applied to +Z."""
    return _rotation(rest, posed, sel) @ np.array([0.0, 0.0, 1.0])


def limb_axes(rest: np.ndarray, posed: np.ndarray, regions: np.ndarray) -> np.ndarray:
    """(V, 3) per body vertex: the direction out along its limb in the posed body (arms: away from
    the trunk along the T-pose's X; legs: down), from one rotation per limb segment and side;
    zero off the limbs."""
    out = np.zeros((len(rest), 3))
    side = np.sign(rest[:, 0])
    for name in ("upper_arm", "forearm", "thigh", "shin"):
        for s in (-1.0, 1.0):
            sel = (regions == _R[name]) & (side == s)
            if sel.sum() < 10:
                continue
            out_rest = np.array([s, 0.0, 0.0]) if "arm" in name else np.array([0.0, 0.0, -1.0])
            out[sel] = _rotation(rest, posed, sel) @ out_rest
    return out


def find_hem(
    height: np.ndarray,
    lip: np.ndarray,
    lo: float,
    hi: float,
    step: float = 0.01,
    min_fraction: float = 0.10,
    contrast: float = 0.5,
) -> float | None:
    """Height of a hem that runs round the trunk, or None.

    ``height``: rest-pose height of the body point under each candidate scan point (cloth over
    the trunk and thighs); ``lip``: whether the scan surface there faces down along the body while
    the body does not (the underside of a free edge that stands off what is under it: a top's hem
    over trousers or a skirt). A hem is a narrow band of heights (two bins) where at least
    ``min_fraction`` of the points are lips, more than ``1/contrast`` times the lip fraction 3-6 cm
    above and below it (long folds of blousing cloth are broad, not a hem). Returns the lower edge
    of that band, the border between the garment above and the one under it."""
    nb = int(np.ceil((hi - lo) / step))
    if nb < 12:
        return None
    b = np.floor((height - lo) / step).astype(np.int64)
    ok = (b >= 0) & (b < nb)
    tot = np.bincount(b[ok], minlength=nb).astype(float)
    hit = np.bincount(b[ok], weights=lip[ok].astype(float), minlength=nb)
    frac = np.where(tot >= 5, hit / np.maximum(tot, 1), 0.0)
    pair = 0.5 * (frac[:-1] + frac[1:])
    best, where = 0.0, None
    for i in np.argsort(-pair):
        if pair[i] < min_fraction:
            break
        around = np.r_[frac[max(i - 5, 0) : max(i - 2, 0)], frac[i + 4 : i + 7]]
        if len(around) and around.max() < contrast * pair[i]:
            best, where = pair[i], i
            break
    if where is None or best < min_fraction:
        return None
    return lo + where * step


def _fill_enclosed(
    labels: np.ndarray, edges: np.ndarray, inside: np.ndarray, hole: int, fill: int, share: float = 0.8
) -> np.ndarray:
    """Pieces of label ``hole`` within ``inside`` (connected over edges inside it) whose border is
    mostly (``share``) label ``fill`` take label ``fill``: a garment has no hole in its middle."""
    h = (labels == hole) & inside
    comp, border = _piece_borders(labels, edges, h)
    tot = border.sum(1)
    good = (tot > 0) & (border[:, fill] >= share * np.maximum(tot, 1))
    out = labels.copy()
    out[h & good[comp]] = fill
    return out


def _piece_borders(labels: np.ndarray, edges: np.ndarray, piece: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected pieces of the vertices ``piece`` (over edges inside it): (n,) piece id of every
    vertex and, per piece, how many of its border edges lead to each label (pieces × labels)."""
    nc, comp = components(len(labels), edge_index=edges, mask=piece)
    cross = piece[edges[:, 0]] != piece[edges[:, 1]]
    ea, eb = edges[cross, 0], edges[cross, 1]
    own, other = np.where(piece[ea], ea, eb), np.where(piece[ea], eb, ea)
    border = np.zeros((nc, len(SCAN_LABELS)))
    np.add.at(border, (comp[own], labels[other]), 1.0)
    return comp, border


def head_shift(d: np.ndarray, normals: np.ndarray, damping: float = 0.05) -> np.ndarray:
    """Translation of the fitted head that best explains the signed distances ``d`` of bare-face
    scan points along the body normals there (least squares, damped towards no motion in the
    directions the face does not pin down)."""
    n = np.asarray(normals, np.float64)
    a = n.T @ n + damping * len(n) * np.eye(3)
    return np.linalg.solve(a, n.T @ np.asarray(d, np.float64))


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -40, 40)))


def segment_scan(
    vertices: np.ndarray,
    faces: np.ndarray,
    body_vertices: np.ndarray,
    body,
    shape: np.ndarray | None = None,
    colours: np.ndarray | None = None,
    cfg: SegmentConfig = SegmentConfig(),
) -> Segmentation:
    """Label every scan vertex with one of ``SCAN_LABELS``, given the fitted, posed body
    (``body_vertices`` in the scan's frame, the topology of ``body``) and its ``shape``."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(v) < 100 or len(f) < 100:
        raise InputError("The scan has too few vertices or faces to segment.")
    from deepcloth.body.fit import check_person

    check_person(v)
    d, vid, body_n, tri, bary = nearest_body(v, body_vertices, body.faces, barycentric=True)
    if np.median(np.abs(d)) * 1000 > cfg.max_body_distance_mm:
        raise InputError(
            f"The scan lies {np.median(np.abs(d)) * 1000:.0f} mm from the fitted body on median: "
            "it is not the person the body was fitted to."
        )
    region = np.asarray(body.regions)[vid]
    rest = body.tpose_vertices(shape)
    sj = body.semantic_joints()
    joints = tpose_joints(body, shape)
    z_pelvis = joints[sj["pelvis"]][2]
    z_spine = joints[sj["spine"]][2]
    u = (rest[vid, 2] - z_pelvis) / max(z_spine - z_pelvis, 1e-3)  # 0 pelvis, 1 spine joint
    # skirt test: points over the thighs that are far from the legs
    thighs = region == _R["thigh"]
    skirt = bool(thighs.sum() > 50 and (d[thighs] > cfg.skirt_gap_mm / 1000).mean() > cfg.skirt_fraction)
    sn = vertex_normals(v, f)
    # hems round the trunk: where the scan surface faces down along the body (against the body's
    # own normal there), over cloth on the trunk and thighs, in a band of rest heights
    rest_closest = np.einsum("ij,ijk->ik", bary, rest[np.asarray(body.faces)[tri]])
    trunk_legs = np.isin(region, [_R["torso"], _R["thigh"]])
    axis = body_axis(rest, np.asarray(body_vertices, np.float64), np.asarray(body.regions) == _R["torso"])
    bn = vertex_normals(np.asarray(body_vertices, np.float64), body.faces)[vid]
    lip = (sn @ axis - bn @ axis) < -cfg.hem_lip_tilt
    cand = trunk_legs & (d > 0.0)
    hem_z = (
        find_hem(rest_closest[cand, 2], lip[cand], z_pelvis - 0.10, z_spine + 0.05, min_fraction=cfg.hem_min_fraction)
        if cand.sum() > 200
        else None
    )
    # the top edge of a skirt's waistband that stands over a top tucked into it faces up along
    # the body; on the trunk above the hip joints (looked for with skirts only: the blousing of a
    # shirt sewn to trousers, or bunched at a belt, looks the same)
    band_up = None
    up = cand & (region == _R["torso"]) & (rest_closest[:, 2] > z_pelvis)
    if skirt and hem_z is None and up.sum() > 200:
        lip_up = (sn @ axis - bn @ axis) > cfg.hem_lip_tilt
        band_up = find_hem(rest_closest[up, 2], lip_up[up], z_pelvis, z_spine + 0.05, min_fraction=cfg.hem_min_fraction)
        if band_up is not None:
            hem_z = band_up + 0.02  # the waistband's edge belongs to the garment below
    # the face (front of the head below the crown): skin, not hair
    rest_n = vertex_normals(rest, body.faces)[vid]
    head_top = rest[np.asarray(body.regions) == _R["head_neck"], 2].max()
    face = (region == _R["head_neck"]) & (rest_n[:, 1] < -0.3) & (rest[vid, 2] < head_top - 0.08)
    if cfg.head_shift:
        # the fitted head slides into the hair (hair pulls it): re-centre it on the bare face, the
        # one part of the head that is never covered, before hair is told from skin (the neck,
        # where collars are told from skin, keeps the fit)
        bare = face & (np.abs(d) < 0.02)
        skull = (region == _R["head_neck"]) & (rest[vid, 2] > joints[sj["neck"]][2] + 0.03)
        if bare.sum() > 50:
            shift = head_shift(d[bare], body_n[bare])
            d = d.copy()
            d[skull] -= body_n[skull] @ shift
    floor = 0.0  # the fit passes through bare skin on average (its two-way energy)

    K = len(SCAN_LABELS)
    big = 8.0
    U = np.full((len(v), K), big)
    # cloth-vs-skin evidence: the point's own distance and the median distance of its "ring" (the
    # scan points whose nearest body points lie at the same place along the same limb; a garment
    # covers a limb all the way round, the fit's local errors do not)
    ring = _ring_ids(rest[vid], region)
    ring_med = _group_median(np.clip(d, -0.02, 0.08), ring)
    if skirt:
        # a skirt bridges the legs rather than wrapping one: on the legs, the ring of a point that
        # lies on the leg counts only the points on the leg (not the skirt that hangs round it)
        on_leg = np.isin(region, [_R["thigh"], _R["shin"]]) & (d < cfg.skirt_gap_mm / 1000)
        ring_med[on_leg] = _group_median(np.clip(d[on_leg], -0.02, 0.08), ring[on_leg])
    evidence = 0.5 * np.clip(d, -0.02, 0.08) + 0.5 * ring_med
    edges = geometry.edges(f)
    if cfg.roughness_weight > 0:
        # skin runs parallel to the fitted body even where the fit is off it; cloth folds and
        # wrinkles: the spread of the body distance over a vertex's two-ring
        rough = _ring_spread(d, edges, len(v))
        rough = _group_median(rough, ring)
        evidence = evidence + cfg.roughness_weight * np.clip(rough - cfg.roughness_mm / 1000, -0.002, 0.002)
    mid = floor + cfg.cloth_threshold_mm / 1000
    width = cfg.cloth_ramp_mm / 1000
    # garments run continuously along a limb from the trunk to a hem: find the hem of the legs
    # (from the hips down) and of the arms (from the shoulders out) as the change point of the ring
    # evidence, and favour cloth above it, skin below it
    torso_r = region == _R["torso"]
    leg_chain = np.isin(region, [_R["thigh"], _R["shin"]])
    arm_chain = np.isin(region, [_R["upper_arm"], _R["forearm"]])
    chain_prior = np.zeros(len(v))
    # (under a skirt, only the points on the legs: the skirt hanging round them is no legwear)
    leg_hem = leg_chain & (d < cfg.skirt_gap_mm / 1000) if skirt else leg_chain
    shoe_zone = (region == _R["shin"]) & (rest[vid, 2] < joints[sj["l_ankle"]][2] + 0.06)
    # a sleeve's or a trouser leg's hem: a free edge whose underside faces out along the limb
    out_axis = limb_axes(rest, np.asarray(body_vertices, np.float64), np.asarray(body.regions))[vid]
    lip_out = (np.einsum("ij,ij->i", sn - bn, out_axis) > cfg.hem_lip_tilt) & (d > 0.0)
    for sel, key in ((leg_hem, -rest[vid, 2]), (arm_chain, np.abs(rest[vid, 0]))):
        if sel.sum() > 50:
            chain_prior[sel] = _hem_prior(
                key[sel], ring_med[sel] - mid, cfg.chain_step, lip_out[sel], cfg.hem_min_fraction, shoe_zone[sel]
            )
    # legwear reaches the hips: covered thigh tops mean covered hips and buttocks (a strong prior)
    if leg_chain.sum() > 50:
        top = leg_chain & (rest[vid, 2] > np.percentile(rest[vid[leg_chain], 2], 85))
        low_torso = torso_r & (u < 0.7)
        chain_prior[low_torso] = 0.012 if np.mean(chain_prior[top] > 0) > 0.5 else 0.0
    # cloth on the lower leg without the legwear's hem prior: footwear may reach up the shin
    c_sock = -np.log(np.clip(_sigmoid((evidence - mid) / width), 0.02, 1))
    evidence = evidence + cfg.chain_weight * chain_prior
    p_cloth = _sigmoid((evidence - mid) / width)
    c_skin = -np.log(np.clip(1 - p_cloth, 0.02, 1))
    c_cloth = -np.log(np.clip(p_cloth, 0.02, 1))
    U[:, SKIN] = c_skin
    torso = region == _R["torso"]
    arm = np.isin(region, [_R["upper_arm"], _R["forearm"]])
    leg = np.isin(region, [_R["thigh"], _R["shin"]])
    foot = region == _R["foot"]
    head = region == _R["head_neck"]
    hand = region == _R["hand"]
    # where on the torso: a soft waist band between the pelvis and the spine joint
    band = 0.35
    above = _sigmoid((u - 0.7) / band)  # towards the chest
    legwear = SKIRT if skirt else LOWER
    trunk = torso
    if hem_z is not None:
        # a hem round the trunk is the border between the top and what it hangs over
        above = _sigmoid((rest_closest[:, 2] - hem_z) / 0.015)
        trunk = torso | (leg & (rest_closest[:, 2] > hem_z - 0.03))
    U[trunk, UPPER] = c_cloth[trunk] - np.log(np.clip(above[trunk], 1e-3, 1)) * 0.8
    U[trunk, legwear] = c_cloth[trunk] - np.log(np.clip(1 - above[trunk], 1e-3, 1)) * 0.8
    U[arm, UPPER] = c_cloth[arm]
    U[leg & ~trunk, legwear] = c_cloth[leg & ~trunk]
    if skirt:  # a skirt's lower points are far from everything; a dress is not told apart here
        U[leg, SKIRT] = np.minimum(U[leg, SKIRT], c_cloth[leg])
    U[hand, UPPER] = c_cloth[hand] + 4.0  # a long sleeve may reach the hand, rarely
    U[foot, SHOES] = c_cloth[foot]
    shin_low = shoe_zone
    U[shin_low, SHOES] = c_cloth[shin_low] + 0.5
    # knee socks and boot shafts: footwear up to the knee below the legwear's hem (shorts), where
    # the colour is not the skin's (below; 2-3 mm off the shin, socks are skin by geometry)
    knee_z = max(joints[sj["l_knee"]][2], joints[sj["r_knee"]][2]) + 0.02
    calf = (region == _R["shin"]) & (rest_closest[:, 2] < knee_z) & ~shin_low & (chain_prior < 0)
    legwear_on = leg_chain & (chain_prior > 0)
    if not legwear_on.any() or np.percentile(rest_closest[legwear_on, 2], 2) < knee_z + 0.03:
        calf[:] = False  # only under legwear whose hem lies 5 cm or more above the knees (shorts)
    # hair is thick (a centimetre or more) and the head's fit error is larger than the limbs':
    # hair needs more distance than cloth
    p_hair = _sigmoid((evidence - mid - cfg.hair_extra_mm / 1000) / width)
    U[head, HAIR] = -np.log(np.clip(p_hair[head], 0.02, 1))
    U[head, SKIN] = np.minimum(U[head, SKIN], -np.log(np.clip(1 - p_hair[head], 0.02, 1)))
    U[face, HAIR] += 6.0
    neck_low = head & (rest[vid, 2] < joints[sj["neck"]][2] + 0.03)
    U[neck_low, UPPER] = c_cloth[neck_low] + 0.5  # collars
    U[neck_low, HAIR] += 1.0

    dd = np.abs(d[edges[:, 0]] - d[edges[:, 1]])
    crease = 1.0 - np.einsum("ij,ij->i", sn[edges[:, 0]], sn[edges[:, 1]])
    w = cfg.smoothness / (1.0 + (dd / (cfg.hem_step_mm / 1000)) ** 2) * np.exp(-crease / 0.3)
    has_colour = colours is not None and cfg.use_colour and len(colours) == len(v)
    sock = np.zeros(len(v), dtype=bool)  # calf points where footwear is offered (with colour)
    bare_face = face & (np.abs(d) < 0.015)  # where the skin's colour is read
    if has_colour:
        c = np.asarray(colours, np.float64)
        c = c / 255.0 if c.max() > 1.5 else c
        dc = np.linalg.norm(c[edges[:, 0]] - c[edges[:, 1]], axis=1)
        w = w * np.exp(-((dc / 0.1) ** 2))
        unlike = None
        if cfg.skin_colour_weight > 0:
            # the person's skin colour, from the bare face (never covered): a point whose colour is
            # far from it is not skin, however close to the body it lies (a top that fits like a
            # second skin); a garment in a skin-like colour gets no help from colour
            unlike = skin_colour_distance(c, bare_face)
            if unlike is not None:
                U[:, SKIN] += cfg.skin_colour_weight * _sigmoid(unlike - cfg.skin_colour_sigmas)
                # footwear on the calf where it lies on the leg as a sock does, judged without the
                # legwear's hem prior and dearer than in the shoe zone
                sock = calf & (unlike > cfg.skin_colour_sigmas) & (ring_med < cfg.sock_max_mm / 1000)
                # and not in the colour of the legwear above (tight trousers whose knees read as skin)
                above = legwear_on & (d > 0.005)
                if above.sum() > 100:
                    sock &= _colour_cost(c, above) > _IN_COLOUR
                U[sock, SHOES] = c_sock[sock] + 1.5
    labels = mrf_labels(U, edges, w)
    if has_colour:
        # one Gaussian colour model per class, from the first labelling, then re-solve: skin's from
        # the bare face where there is one, a garment's from its points that stand off the body (a
        # garment's label spilt onto bare skin near its border does not take the skin's colour in)
        #
        # The top's model comes from its sleeves and the legwear's from its legs where the first
        # labelling's class differs in colour there from its part on the trunk: what covers the
        # arms is the top and what covers the legs is the legwear, whatever covers the trunk. So a
        # bib in the trousers' colour over a shirt in another one is legwear (one-piece bib
        # overalls), a jacket's panels over a shirt are the top; a garment in one colour from the sleeves to the legs (a jumpsuit) leaves
        # the trunk to the position prior. A class the first labelling did not find gets no model
        # and stays out (it was a cheap escape from the others' colour costs: knee socks in the
        # shoes' zone came out as "skirt" with no skirt on the scan).
        anchor = {UPPER: arm, LOWER: leg}
        Uc = U.copy()
        for k in range(K):
            sel = labels == k
            if k == SKIN and bare_face.sum() > 50:
                sel = bare_face
            elif k != SKIN and (sel & (d > 0.005)).sum() > 100:
                sel = sel & (d > 0.005)
            if k in anchor and unlike is not None:
                limb, rest_of = sel & anchor[k], sel & ~anchor[k]
                if (
                    min(limb.sum(), rest_of.sum()) > 100
                    # cloth, not skin read as cloth (a tight tank top's first labelling spills onto
                    # the shoulders: 1.2-2.1 there, sleeves 3.3 and more)
                    and np.median(unlike[limb]) > 0.5 * cfg.skin_colour_sigmas
                    and colour_separation(c, limb, rest_of) > cfg.garment_colour_separation
                ):
                    sel = limb
            # footwear: the shoes and the socks above them are two colours (the cheaper counts)
            parts = [sel & ~calf, (labels == k) & sock] if k == SHOES else [sel]
            cost = [_colour_cost(c, s) for s in parts if s.sum() > 30]
            Uc[:, k] += cfg.colour_weight * np.min(cost, axis=0) if cost else big
        labels = mrf_labels(Uc, edges, w)
    labels = clean_components(labels, edges, cfg.min_component)
    # a shoe covers the whole foot: a foot mostly labelled shoes is a shoe
    side = np.sign(rest[vid, 0])
    for sd in (-1.0, 1.0):
        ft = foot & (side == sd)
        if ft.sum() > 50 and np.mean(labels[ft] == SHOES) > 0.5:
            labels[ft & (labels == SKIN)] = SHOES
    # footwear above the shoe zone that meets the legwear with no bare skin between is the
    # legwear's lower leg (the legs' hem prior had put the trousers' hem at the knee)
    up = (labels == SHOES) & calf
    if up.any():
        comp, border = _piece_borders(labels, edges, up)
        for k in (LOWER, SKIRT):
            labels[up & (border[:, k] > border[:, SKIN])[comp]] = k
    # with colour, a top and a skirt of clearly different colours are two garments whether or not
    # a hem was found between them (a jacket's hem hanging low over the skirt, a coarse scan); a
    # dress is one fabric
    two_colours = False
    if has_colour and skirt:
        top, low = (labels == UPPER) & (d > 0.005), (labels == SKIRT) & (d > 0.005)
        if top.sum() > 100 and low.sum() > 100:
            two_colours = colour_separation(c, top, low) > cfg.garment_colour_separation
            if two_colours:
                # and the border between them on the trunk follows the colour: the skirt's label
                # on the trunk where the colour is the top's (from its sleeves) and clearly not the
                # skirt's (from its part round the legs) is the top's — a jacket's hem hanging over
                # the skirt that the position prior gave the skirt (one way only: the top may hold
                # a second colour, a shirt under an open jacket)
                sleeves, legs = top & arm, low & leg
                top_cost = _colour_cost(c, sleeves if sleeves.sum() > 100 else top)
                skirt_cost = _colour_cost(c, legs if legs.sum() > 100 else low)
                flip = (
                    (labels == SKIRT)
                    & (region == _R["torso"])
                    & (top_cost < _IN_COLOUR)
                    & (skirt_cost - top_cost > 4.0)
                )
                if flip.any():
                    labels[flip] = UPPER
                    labels = clean_components(labels, edges, cfg.min_component)
    dress = False
    if skirt and hem_z is None and not two_colours and (labels == UPPER).any():
        # a top and a skirt without a hem round the trunk between them are one garment, a dress;
        # skin that the first labelling left between them on the trunk (where the dress is
        # fitted the body fit swells into it) is enclosed by the dress
        labels[labels == UPPER] = SKIRT
        dress = True
        labels = _fill_enclosed(labels, edges, region == _R["torso"], SKIN, SKIRT)
    frac = np.bincount(labels, minlength=K) / len(labels)
    metrics = {f"fraction_{SCAN_LABELS[k]}": float(frac[k]) for k in range(K)}
    metrics.update({"skirt": int(skirt), "dress": int(dress), "colour": int(has_colour), "hem": int(hem_z is not None)})
    if hem_z is not None:  # rest-pose height of the top / legwear border above the pelvis joint
        metrics["hem_height"] = float(hem_z - z_pelvis)
    return Segmentation(labels, d, region, skirt, metrics, dress)


_IN_COLOUR = 9.0
"""A colour whose :func:`_colour_cost` under a class's model is below this is that class's colour
(three standard deviations, squared)."""


def _colour_cost(colours: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(N,) squared distance of every colour from the Gaussian of the ``sel`` points' colours
    (per channel, in variances, mean over the channels)."""
    mu, var = colours[sel].mean(0), colours[sel].var(0) + 1e-3
    return (((colours - mu) ** 2) / var).sum(1) / 3


def colour_separation(colours: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """How far apart the mean colours of the points ``a`` and ``b`` (masks) lie, in pooled standard
    deviations (the norm over the channels): near 0 for one fabric, several for two."""
    ca, cb = colours[a], colours[b]
    return float(np.linalg.norm(np.abs(ca.mean(0) - cb.mean(0)) / np.sqrt(ca.var(0) + cb.var(0) + 1e-4)))


def skin_colour_distance(colours: np.ndarray, skin: np.ndarray, min_points: int = 50) -> np.ndarray | None:
    """(N,) how unlike the ``skin`` points' colour each point's colour is, in robust standard
    deviations (median and MAD of the skin points): chromaticity ``r/s``, ``g/s`` (``s = r + g + b``)
    count fully, log-brightness at half (exposure and shading change it more than the hue). None
    when fewer than ``min_points`` skin points are given."""
    c = np.asarray(colours, np.float64)
    sel = np.asarray(skin, bool)
    if sel.sum() < min_points:
        return None
    tot = c.sum(1) + 1e-3
    x = np.stack([c[:, 0] / tot, c[:, 1] / tot, np.log(tot)], 1)
    med = np.median(x[sel], axis=0)
    mad = 1.4826 * np.median(np.abs(x[sel] - med), axis=0)
    scale = np.maximum(mad, [0.008, 0.008, 0.1])
    z = (x - med) / scale
    z[:, 2] *= 0.5
    return np.linalg.norm(z, axis=1)


def garment_meshes(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, min_faces: int = 50
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """One (vertices, faces) mesh per label present, skin excepted: the faces whose three vertices
    carry the label."""
    out = {}
    for k, name in enumerate(SCAN_LABELS):
        if k == SKIN:
            continue
        fm = (labels[faces] == k).all(1)
        if fm.sum() < min_faces:
            continue
        sub = faces[fm]
        used = np.unique(sub)
        remap = -np.ones(len(vertices), np.int64)
        remap[used] = np.arange(len(used))
        out[name] = (vertices[used], remap[sub])
    return out


def accuracy(pred: np.ndarray, truth: np.ndarray) -> float:
    return float((np.asarray(pred) == np.asarray(truth)).mean())


def iou(pred: np.ndarray, truth: np.ndarray, k: int) -> float | None:
    """Intersection over union of class ``k``; None where the class is in neither."""
    p, t = np.asarray(pred) == k, np.asarray(truth) == k
    union = (p | t).sum()
    return None if union == 0 else float((p & t).sum() / union)
