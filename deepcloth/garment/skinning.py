"""Garments moved by the body's skeleton: skinning weights from the body under each garment point,
inverse skinning (posed → T-pose, the ``direct`` encode of paper Fig. 6) and linear blend skinning
of a T-pose garment over a whole motion (the ``lbs`` animate baseline).

Weights are the body's own, read at the closest body point (barycentric blend of its triangle's
three vertices), then diffused over the garment surface so a loose part (a skirt between the legs)
follows a blend of the bones around it instead of tearing where the closest body part changes.
"""

from __future__ import annotations

import numpy as np

from deepcloth.errors import InputError
from deepcloth.geometry import closest_points, edge_lengths, edges, one_ring_average, vertex_normals


def _points(v: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(v, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise InputError(f"{what} must be a non-empty (N, 3) array, got shape {p.shape}.")
    if not np.isfinite(p).all():
        raise InputError(f"{what} has non-finite coordinates.")
    return p


def body_weights_at(
    points: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    body_weights,
    normals: np.ndarray | None = None,
    candidates: int = 32,
) -> np.ndarray:
    """(N, J) skinning weights of the body at its closest surface point to each of ``points``
    (body and points in the same pose): the barycentric blend of that triangle's vertex weights.

    With the points' outward ``normals`` (N, 3), a closest point whose body normal faces away from
    the point's (a torso garment point whose closest body point is the inside of an arm hanging
    next to it) is replaced by the nearest of the ``candidates`` nearest body vertices whose normal
    faces the same way (weights of that vertex), so an arm does not carry the side of a shirt."""
    p = _points(points, "The garment")
    bv = np.asarray(body_vertices, dtype=np.float64)
    bf = np.asarray(body_faces)
    cl = closest_points(bv, bf, p)
    w = np.asarray(body_weights, dtype=np.float64)
    out = np.einsum("nk,nkj->nj", cl.bary, w[bf[cl.face]])
    if normals is not None:
        from scipy.spatial import cKDTree

        n = np.asarray(normals, dtype=np.float64)
        bn = vertex_normals(bv, bf)
        smooth = np.einsum("nk,nkc->nc", cl.bary, bn[bf[cl.face]])
        wrong = np.einsum("nc,nc->n", smooth, n) < 0.0
        if wrong.any():
            _, idx = cKDTree(bv).query(p[wrong], k=min(candidates, len(bv)))
            agree = np.einsum("nkc,nc->nk", bn[idx], n[wrong]) > 0.0
            first = np.argmax(agree, axis=1)
            found = agree[np.arange(len(idx)), first]
            rows = np.nonzero(wrong)[0][found]
            out[rows] = w[idx[found, first[found]]]
    return out / np.maximum(out.sum(axis=1, keepdims=True), 1e-12)


def smoothing_iterations(vertices: np.ndarray, faces: np.ndarray, radius: float) -> int:
    """Rounds of one-ring averaging that diffuse a value over about ``radius`` metres of the mesh
    (a random walk of k steps of the mean edge length e spreads over e·√k)."""
    if radius <= 0 or len(faces) == 0:
        return 0
    e = float(np.mean(edge_lengths(vertices, edges(faces))))
    return int(min(2000, np.ceil((radius / max(e, 1e-6)) ** 2)))


def smooth_weights(weights: np.ndarray, vertices: np.ndarray, faces: np.ndarray, radius: float) -> np.ndarray:
    """Diffuse per-vertex skinning weights over ``radius`` metres of the garment surface (rows stay
    normalised; only bones that carry weight somewhere are touched)."""
    w = np.asarray(weights, dtype=np.float64)
    k = smoothing_iterations(vertices, faces, radius)
    if k == 0:
        return w
    cols = np.nonzero(w.max(axis=0) > 1e-6)[0]
    x = one_ring_average(w[:, cols], faces, k, include_self=True)
    out = np.zeros_like(w)
    out[:, cols] = x
    return out / np.maximum(out.sum(axis=1, keepdims=True), 1e-12)


def garment_weights(
    vertices: np.ndarray,
    faces: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    body_weights,
    radius: float = 0.03,
    match_normals: bool = False,
) -> np.ndarray:
    """(N, J) skinning weights of a garment mesh from the body under it (both in the same pose),
    diffused over ``radius`` metres of the garment (:func:`smooth_weights`). ``match_normals``:
    only body points that face the way the garment does count (:func:`body_weights_at`; for
    garments in a pose where limbs touch the torso)."""
    v = np.asarray(vertices, dtype=np.float64)
    normals = vertex_normals(v, np.asarray(faces)) if match_normals else None
    w = body_weights_at(vertices, body_vertices, body_faces, body_weights, normals)
    return smooth_weights(w, np.asarray(vertices, dtype=np.float64), np.asarray(faces), radius)


def _blend(weights: np.ndarray, skinning: np.ndarray) -> np.ndarray:
    """(..., N, 3, 4) per-vertex blended affine transforms: Σ_j w_nj · M_j (J, 4, 4) or (T, J, 4, 4)."""
    s = np.asarray(skinning, dtype=np.float64)[..., :3, :4]
    j = s.shape[-3]
    flat = s.reshape(*s.shape[:-3], j, 12)
    return np.einsum("nj,...jk->...nk", weights, flat).reshape(*s.shape[:-3], len(weights), 3, 4)


def skin(tpose: np.ndarray, weights: np.ndarray, skinning: np.ndarray) -> np.ndarray:
    """Linear blend skinning of T-pose points (N, 3) by the bone ``skinning`` transforms of one pose
    (J, 4, 4) → (N, 3), or of a motion (T, J, 4, 4) → (T, N, 3), as one matrix product."""
    p = _points(tpose, "The T-pose garment")
    w = np.asarray(weights, dtype=np.float64)
    s = np.asarray(skinning, dtype=np.float64)
    if w.shape != (len(p), s.shape[-3]):
        raise InputError(f"Skinning weights must be ({len(p)}, {s.shape[-3]}), got {w.shape}.")
    single = s.ndim == 3
    s = s[None] if single else s
    t, j = s.shape[:2]
    # [w_nj p_nk] (N, 4J) @ [M_jak] (4J, 3T): no per-vertex matrices are formed
    ph = np.concatenate([p, np.ones((len(p), 1))], axis=1)
    lhs = (w[:, :, None] * ph[:, None, :]).reshape(len(p), 4 * j)
    rhs = s[:, :, :3, :4].transpose(1, 3, 0, 2).reshape(4 * j, 3 * t)
    out = (lhs @ rhs).reshape(len(p), t, 3).transpose(1, 0, 2)
    return out[0] if single else out


def unpose(posed: np.ndarray, weights: np.ndarray, skinning: np.ndarray) -> np.ndarray:
    """Inverse linear blend skinning: the T-pose points whose :func:`skin` by ``skinning`` (J, 4, 4)
    with ``weights`` gives ``posed`` (N, 3) — each point through the inverse of its blended
    transform (exact for LBS; blends of near-opposite rotations are ill-conditioned and raise)."""
    p = _points(posed, "The posed garment")
    w = np.asarray(weights, dtype=np.float64)
    s = np.asarray(skinning, dtype=np.float64)
    if s.ndim != 3 or w.shape != (len(p), s.shape[0]):
        raise InputError(f"Unposing needs weights ({len(p)}, J) and one pose's (J, 4, 4) transforms.")
    a = _blend(w, s)
    det = np.linalg.det(a[:, :, :3])
    if not (np.abs(det) > 1e-6).all():
        raise InputError("The garment's skinning weights blend opposing bone rotations; it cannot be un-posed.")
    return np.linalg.solve(a[:, :, :3], (p - a[:, :, 3])[..., None])[..., 0]
