"""Garments moved onto another body (paper Fig. 15b): the maps decoded on the new shape.

A garment's T-pose maps are relative to the body they were made on (body atlas: the distance along
the body's normals; cylinder: a position around the body's vertical axis, ``garment.layout``), so
decoding the same maps on another shape puts the same garment — same cut, same ease — on that body.
Where the new body is larger than a skirt's cylinder positions allow, or a distance map falls inside
a fuller body, the T-pose garment is pushed out of the T-posed new body by the same collision
resolving the animation uses. :func:`retarget` returns the garments on the new body and
:func:`retarget_stats` how much they had to stretch (edge lengths against the garment on the source
body, whose mesh the same maps decode to) and how much of them lay inside the new body before and
after the push.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepcloth.errors import InputError
from deepcloth.garment.animation import TposeGarment
from deepcloth.garment.collision import CollisionConfig, penetration, resolve_outfit
from deepcloth.garment.encode import decode_garment
from deepcloth.geometry import edge_lengths, edges


@dataclass
class Retargeted:
    """One garment decoded on the source and on the target shape."""

    garment: TposeGarment
    """On the target body (T-pose of the target shape), pushed out of it."""
    source_vertices: np.ndarray
    """The same maps decoded on the source shape (the reference for stretch)."""
    source_faces: np.ndarray
    pairs: np.ndarray
    """(K, 2) target vertex → source vertex of the same map point (equal UV): where both decodes
    made a vertex, stretch is measured edge by edge."""
    inside_before: float = 0.0
    """Share of the garment's vertices deeper than the collision depth inside the new body, before the push."""
    inside_after: float = 0.0
    stats: dict = field(default_factory=dict)


def target_fit(body, source_fit, shape: np.ndarray):
    """A fit of the target shape in the source's pose and scale, standing on the same floor (its
    lowest vertex at the source fit's lowest height, centred where the source's feet were)."""
    from deepcloth.body.fit import FitResult

    shape = np.asarray(shape, dtype=np.float64)
    s = float(source_fit.scale)
    out = body.forward(np.asarray(source_fit.pose), shape)
    v = s * np.asarray(out.vertices, dtype=np.float64)
    src = np.asarray(source_fit.vertices, dtype=np.float64)
    t = np.asarray(source_fit.translation, dtype=np.float64).copy()
    t[2] = float(src[:, 2].min()) - float(v[:, 2].min())
    return FitResult(
        pose=np.asarray(source_fit.pose, dtype=np.float64),
        shape=shape,
        translation=t,
        scale=s,
        vertices=v + t,
        joints=s * np.asarray(out.joints, dtype=np.float64) + t,
        metrics={"retargeted_from_shape": np.asarray(source_fit.shape).tolist()},
    )


def retarget(
    maps_list: list,
    names: list[str],
    body,
    source_shape: np.ndarray,
    target_shape: np.ndarray,
    collision: CollisionConfig = CollisionConfig(),
) -> list[Retargeted]:
    """Each garment's maps decoded on ``target_shape`` and pushed out of that T-posed body (one
    collision pass with every garment at once, so layered garments stay layered)."""
    if len(maps_list) != len(names):
        raise InputError("retarget needs one name per garment map.")
    tbv = body.tpose_vertices(np.asarray(target_shape, dtype=np.float64))
    out, items = [], []
    for maps, name in zip(maps_list, names):
        sv, sf, suv = decode_garment(maps, body, np.asarray(source_shape, dtype=np.float64), name)
        tv, tf, tuv = decode_garment(maps, body, np.asarray(target_shape, dtype=np.float64), name)
        g = TposeGarment(name, maps.garment_type, tv, tf)
        r = Retargeted(g, sv, sf, same_points(tuv, suv))
        r.inside_before = penetration(tv, tbv, body.faces, collision.depth)[0]
        out.append(r)
        items.append((tv[None], tf))
    for r, (resolved, _) in zip(out, resolve_outfit(items, tbv[None], body.faces, collision)):
        r.garment.vertices = resolved[0]
        r.inside_after = penetration(resolved[0], tbv, body.faces, collision.depth)[0]
        r.stats = retarget_stats(r)
    return out


def same_points(uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """(K, 2) index pairs of the vertices of two decodes of one map that stand for the same map
    point (their UVs agree to 1e-6)."""
    key_b = {tuple(k): i for i, k in enumerate(np.round(np.asarray(uv_b, dtype=np.float64) * 1e6).astype(np.int64))}
    rows = [
        (i, key_b[tuple(k)])
        for i, k in enumerate(np.round(np.asarray(uv_a, dtype=np.float64) * 1e6).astype(np.int64))
        if tuple(k) in key_b
    ]
    return np.asarray(rows, dtype=np.int64).reshape(-1, 2)


def retarget_stats(r: Retargeted) -> dict[str, float]:
    """Stretch of the retargeted garment (edge length on the new body over the same edge on the
    source body: median, p99, max, and the total area ratio) and its share inside the new body."""
    from deepcloth.geometry import face_areas

    g = r.garment
    doc = {
        "inside_before": round(float(r.inside_before), 5),
        "inside_after": round(float(r.inside_after), 5),
        "vertices": int(len(g.vertices)),
    }
    to_source = np.full(len(g.vertices), -1, dtype=np.int64)
    to_source[r.pairs[:, 0]] = r.pairs[:, 1]
    e = edges(g.faces)
    src = to_source[e]
    ok = (src >= 0).all(axis=1)
    doc["matched_edges"] = round(float(ok.mean()), 4) if len(e) else 0.0
    if ok.any():
        ratio = edge_lengths(g.vertices, e[ok]) / np.maximum(edge_lengths(r.source_vertices, src[ok]), 1e-9)
        doc.update(
            stretch_median=round(float(np.median(ratio)), 4),
            stretch_p99=round(float(np.percentile(ratio, 99)), 4),
            stretch_max=round(float(ratio.max()), 4),
            compression_p1=round(float(np.percentile(ratio, 1)), 4),
        )
    doc["area_ratio"] = round(
        float(face_areas(g.vertices, g.faces).sum() / max(face_areas(r.source_vertices, r.source_faces).sum(), 1e-12)),
        4,
    )
    return doc
