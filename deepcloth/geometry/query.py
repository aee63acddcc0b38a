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

from deepcloth.errors import InputError
from deepcloth.geometry.mesh import face_normals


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


ON_FEATURE = 1e-4
"""A closest point whose barycentric is below this at one corner lies on the opposite edge, at
two corners on the remaining vertex (float32 queries put a point on an edge within ~1e-6)."""


TRUST_COS = 0.5
"""See ``DeformingScene.closest_signed``'s ``trust_above``: cos 60°."""


class DeformingScene:
    """A triangle mesh whose vertices move while its triangles stay (a posed body over a motion):
    closest points through warp's BVH, and the side of each point by the angle-weighted
    pseudonormal of its closest feature (Bærentzen and Aanæs 2005: the face's normal inside a
    triangle, the sum of the two faces' normals on an edge, the angle-weighted sum of the
    one-ring's on a vertex), which is exact for a closed, consistently oriented mesh also beyond
    a sharp edge or corner, where the closest triangle's own normal can point the wrong way.
    Where the mesh intersects itself the nearest surface decides. The feature's pseudonormal is
    taken from the closest triangle's own neighbours only (warp's signed query sums the normals
    of every feature at the same distance, so a point midway between two separate surfaces read
    as inside). The first :meth:`update` builds the BVH, later ones refit it to the new vertices
    (0.6 against 11 ms for a rebuild of the 27k-triangle Anny body), so a sequence pays one build.
    Queries run in float32 (~0.1 µm at 1 m); point, normal and distance are evaluated in float64
    on the stored vertices."""

    REBUILD_EVERY = 64
    """Updates between full rebuilds (refitting keeps the tree's topology, which loosens as the
    mesh moves far from where it was built)."""

    def __init__(self, faces: np.ndarray, vertices: np.ndarray | None = None):
        from deepcloth.geometry import kernels

        self._kernels = kernels
        self._wp = kernels.wp
        self.faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self._indices = self._wp.array(self.faces.astype(np.int32).ravel(), dtype=self._wp.int32, device="cpu")
        self._mesh = None
        self._updates = 0
        self.vertices = None
        # each vertex's triangles, padded with -1 (the pseudonormals' one-rings): vertex_faces (V, M)
        f = self.faces.ravel()
        order = np.argsort(f, kind="stable")
        n_v = int(f.max()) + 1 if len(f) else 0
        count = np.bincount(f, minlength=n_v)
        start = np.concatenate([[0], np.cumsum(count)[:-1]])
        rank = np.arange(len(f)) - np.repeat(start, count)
        self.vertex_faces = np.full((n_v, int(count.max()) if len(count) else 0), -1, dtype=np.int64)
        self.vertex_faces[f[order], rank] = order // 3
        if vertices is not None:
            self.update(vertices)

    def update(self, vertices: np.ndarray) -> DeformingScene:
        """Move the mesh to ``vertices`` (V, 3), same count and triangles."""
        wp = self._wp
        v = np.asarray(vertices, dtype=np.float64)
        if self.vertices is not None and v.shape != self.vertices.shape:
            raise InputError(f"DeformingScene.update: {v.shape} vertices where {self.vertices.shape} were built.")
        self.vertices = v
        v32 = np.ascontiguousarray(v, dtype=np.float32)
        if self._mesh is None or self._updates >= self.REBUILD_EVERY:
            self._points = wp.array(v32, dtype=wp.vec3, device="cpu")
            self._mesh = wp.Mesh(points=self._points, indices=self._indices)
            self._updates = 0
        else:
            self._points.assign(v32)
            self._mesh.refit()
            self._updates += 1
        return self

    def _unit_normals(self, faces: np.ndarray) -> np.ndarray:
        """(…, 3) unit normals of the triangles ``faces`` (any shape) at the current vertices."""
        faces = np.asarray(faces)
        return face_normals(self.vertices, self.faces[faces.reshape(-1)]).reshape(faces.shape + (3,))

    def _pseudonormals(self, face: np.ndarray, bary: np.ndarray, low: np.ndarray) -> np.ndarray:
        """(K, 3) pseudonormals of the closest features of K points on an edge or a vertex
        (``low``: which of their barycentrics vanish)."""
        corners = self.faces[face]  # (K, 3)
        out = np.zeros((len(face), 3))
        on_vertex = low.sum(1) >= 2
        if on_vertex.any():
            vi = corners[on_vertex, np.argmax(bary[on_vertex], axis=1)]
            ring = self.vertex_faces[vi]  # (k, M)
            ok = ring >= 0
            fr = np.where(ok, ring, 0)
            tri = self.vertices[self.faces[fr]]  # (k, M, 3, 3)
            at = self.faces[fr] == vi[:, None, None]  # where the vertex sits in each triangle
            me = np.einsum("kmj,kmjc->kmc", at, tri)
            nxt = np.einsum("kmj,kmjc->kmc", np.roll(at, 1, axis=-1), tri)  # the corner after it
            prv = np.einsum("kmj,kmjc->kmc", np.roll(at, -1, axis=-1), tri)  # the corner before it
            e1, e2 = nxt - me, prv - me
            cos = np.einsum("kmc,kmc->km", e1, e2) / np.maximum(
                np.linalg.norm(e1, axis=-1) * np.linalg.norm(e2, axis=-1), 1e-30
            )
            w = np.where(ok, np.arccos(np.clip(cos, -1.0, 1.0)), 0.0)
            out[on_vertex] = np.einsum("km,kmc->kc", w, self._unit_normals(fr))
        on_edge = ~on_vertex
        if on_edge.any():
            k = np.argmax(low[on_edge], axis=1)  # the corner opposite the edge
            c = corners[on_edge]
            a, b = c[np.arange(len(c)), (k + 1) % 3], c[np.arange(len(c)), (k + 2) % 3]
            ring = self.vertex_faces[a]
            fr = np.where(ring >= 0, ring, 0)
            both = (ring >= 0) & (self.faces[fr] == b[:, None, None]).any(-1)
            out[on_edge] = np.einsum("km,kmc->kc", both.astype(np.float64), self._unit_normals(fr))
        return out

    def closest_signed(self, points: np.ndarray, trust_above: float | None = None) -> tuple[Closest, np.ndarray]:
        """(closest points, (N,) signed distance: negative inside). With ``trust_above`` (m), a
        point whose closest point lies on an edge or a vertex keeps its triangle's side when that
        puts it farther out than ``trust_above`` with its offset less than 60° from the triangle's
        normal (the offset then lies in the cone of the neighbouring normals: a wrong side needs
        normals over 120° apart), which skips most of the pseudonormals; None decides every such
        point by its feature's pseudonormal."""
        wp = self._wp
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(q)
        face = wp.empty(n, dtype=wp.int32, device="cpu")
        uv = wp.empty(n, dtype=wp.vec2, device="cpu")
        if n:
            pts = wp.array(np.ascontiguousarray(q, dtype=np.float32), dtype=wp.vec3, device="cpu")
            wp.launch(self._kernels.closest, dim=n, inputs=[self._mesh.id, pts, 1.0e6, face, uv], device="cpu")
        f = face.numpy().astype(np.int64)
        uvs = uv.numpy().astype(np.float64)
        # warp's (u, v) weigh the triangle's first two corners
        bary = np.clip(np.stack([uvs[:, 0], uvs[:, 1], 1.0 - uvs[:, 0] - uvs[:, 1]], axis=1), 0.0, 1.0)
        bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
        tri = self.vertices[self.faces[f]]  # (N, 3, 3)
        p = np.einsum("nk,nkc->nc", bary, tri)
        nrm = self._unit_normals(f)
        off = q - p
        dist = np.linalg.norm(off, axis=1)
        side = np.einsum("ij,ij->i", off, nrm)
        c = Closest(point=p, face=f, bary=bary, normal=nrm, distance=dist, side=side)
        # inside a triangle its normal is the pseudonormal; on an edge or a vertex, the feature's
        low = bary < ON_FEATURE
        feat = low[:, 0] | low[:, 1] | low[:, 2]
        if trust_above is not None:
            feat &= (side < trust_above) | (np.abs(side) < TRUST_COS * dist)
        s = side.copy()
        if feat.any():
            s[feat] = np.einsum("ij,ij->i", off[feat], self._pseudonormals(f[feat], bary[feat], low[feat]))
        return c, np.where(s < 0, -dist, dist)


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
