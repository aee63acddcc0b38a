"""Distance and ray queries against a triangle mesh, through open3d's ``RaycastingScene`` (embree).

:class:`MeshScene` holds one scene per mesh; :func:`scene_for` returns a cached one for the same
vertices and faces (a small LRU keyed by their content), so code that asks the same body several
questions builds its BVH once. Queries run in float32 (embree's precision, ~0.1 µm at 1 m) and
return float64 arrays."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from hashlib import blake2b

import numpy as np


@dataclass
class Closest:
    """The closest surface point of each query point."""

    point: np.ndarray
    """(N, 3) the closest point on the mesh."""
    face: np.ndarray
    """(N,) int64 its triangle."""
    bary: np.ndarray
    """(N, 3) its barycentrics in that triangle (sum 1)."""
    normal: np.ndarray
    """(N, 3) the unit normal of that triangle."""
    distance: np.ndarray
    """(N,) unsigned distance from the query point."""
    side: np.ndarray
    """(N,) (query − closest) · normal: > 0 in front of the triangle, < 0 behind it."""

    def signed(self) -> np.ndarray:
        """(N,) the distance, negative where the query lies behind the closest triangle (inside a
        closed, outward-oriented mesh)."""
        return np.where(self.side >= 0, self.distance, -self.distance)

    def nearest_vertex(self, faces: np.ndarray) -> np.ndarray:
        """(N,) the corner of the closest triangle with the largest barycentric weight."""
        return np.asarray(faces)[self.face, np.argmax(self.bary, axis=1)]


INSIDE_RAYS = 3
"""Rays per point of the inside test of ``MeshScene.signed_distance`` (odd; the majority decides)."""


class MeshScene:
    """One triangle mesh ready for closest-point, signed-distance and ray queries."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(self.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(self.faces, dtype=np.uint32)),
        )

    def _points(self, points: np.ndarray):
        return self._o3d.core.Tensor(np.ascontiguousarray(np.asarray(points).reshape(-1, 3), dtype=np.float32))

    def closest(self, points: np.ndarray) -> Closest:
        """Closest points on the mesh (with triangle, barycentrics, normal and side)."""
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ans = self._scene.compute_closest_points(self._points(q))
        p = ans["points"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy().astype(np.float64)
        bary = np.clip(np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1), 0.0, 1.0)
        bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
        d = q - p
        return Closest(
            point=p, face=tri, bary=bary, normal=n, distance=np.linalg.norm(d, axis=1), side=np.einsum("ij,ij->i", d, n)
        )

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance, negative inside: open3d's ray-parity inside test, by a majority of
        ``INSIDE_RAYS`` rays (the mesh should be closed; an open mesh's 'inside' is where rays
        cross it an odd number of times). One ray flips the sign where it hits an edge or vertex
        exactly: a cloth vertex 14.8 mm *outside* the T-posed body under the armpit (by warp's
        winding number too) read 14.8 mm inside and failed a simulation's depth check."""
        pts = self._points(points)
        return self._scene.compute_signed_distance(pts, nsamples=INSIDE_RAYS).numpy().astype(np.float64)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point lies inside the (closed) mesh."""
        return self.signed_distance(points) < 0

    def cast_first(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hit of each ray: (t (inf on a miss), triangle (-1 on a miss), barycentrics (N, 3))."""
        rays = np.concatenate([np.asarray(origins).reshape(-1, 3), np.asarray(directions).reshape(-1, 3)], axis=1)
        ans = self._scene.cast_rays(self._o3d.core.Tensor(rays.astype(np.float32)))
        t = ans["t_hit"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy().astype(np.float64)
        miss = ~np.isfinite(t)
        prim[miss] = -1
        bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        return t, prim, bary

    def cast_all(self, origins: np.ndarray, directions: np.ndarray, t_max: float = np.inf):
        """All hits with t in [0, t_max]: (ray index, t, triangle, barycentric u, v), sorted by ray
        then t (open3d ``list_intersections``; back faces count)."""
        o = np.asarray(origins).reshape(-1, 3)
        rays = np.concatenate([o, np.asarray(directions).reshape(-1, 3)], axis=1).astype(np.float32)
        if len(rays) == 0:
            z = np.zeros(0)
            return z.astype(np.int64), z, z.astype(np.int64), z, z
        res = self._scene.list_intersections(self._o3d.core.Tensor(rays))
        split = res["ray_splits"].numpy().astype(np.int64)
        t = res["t_hit"].numpy().astype(np.float64)
        prim = res["primitive_ids"].numpy().astype(np.int64)
        uv = res["primitive_uvs"].numpy().astype(np.float64)
        ray = np.repeat(np.arange(len(rays)), np.diff(split))
        keep = (t >= 0) & (t <= t_max)
        ray, t, prim, uv = ray[keep], t[keep], prim[keep], uv[keep]
        order = np.lexsort((t, ray))
        return ray[order], t[order], prim[order], uv[order, 0], uv[order, 1]


_SCENES: OrderedDict[bytes, MeshScene] = OrderedDict()
_CACHE_SIZE = 8


def scene_for(vertices: np.ndarray, faces: np.ndarray) -> MeshScene:
    """A :class:`MeshScene` of this mesh, reused while the same vertices and faces are asked for
    (content-keyed LRU of the last few meshes)."""
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    h = blake2b(digest_size=16)
    h.update(np.asarray(v.shape, np.int64).tobytes())
    h.update(v.tobytes())
    h.update(f.tobytes())
    key = h.digest()
    if key not in _SCENES:
        _SCENES[key] = MeshScene(vertices, f)
        while len(_SCENES) > _CACHE_SIZE:
            _SCENES.popitem(last=False)
    _SCENES.move_to_end(key)
    return _SCENES[key]


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> Closest:
    """Closest points of ``points`` on the mesh (``scene_for(...).closest``)."""
    return scene_for(vertices, faces).closest(points)


def signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) signed distance of ``points`` to the closed mesh, negative inside."""
    return scene_for(vertices, faces).signed_distance(points)
