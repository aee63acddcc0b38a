"""One implementation of each mesh helper the library needs (see docs/architecture.md).

``mesh``: topology and per-vertex quantities of a triangle mesh, pure numpy/scipy — edges and
their lengths, boundary edges and loops, connected components, one-ring averaging and Taubin
smoothing, vertex normals and areas, area-weighted sampling.

``query``: distances and rays against a triangle mesh through open3d's ``RaycastingScene``
(embree) — closest points with triangle and barycentrics, signed distance and inside tests, first
and all ray hits — behind :class:`MeshScene`, which is cached by mesh content (``scene_for``); and
:class:`DeformingScene` for a mesh whose vertices move over a sequence (warp's BVH, refitted per
frame; closest points with pseudonormal signs).
"""

from __future__ import annotations

from deepcloth.geometry.mesh import (
    area_sample,
    boundary_edges,
    boundary_loops,
    boundary_vertices,
    components,
    edge_lengths,
    edge_manifold_faces,
    edges,
    face_areas,
    face_normals,
    largest_component,
    one_ring_average,
    one_ring_matrix,
    remove_unused,
    surface_samples,
    taubin_smooth,
    vertex_adjacency,
    vertex_areas,
    vertex_normals,
)
from deepcloth.geometry.query import Closest, DeformingScene, MeshScene, closest_points, scene_for, signed_distance

__all__ = [
    "area_sample",
    "boundary_edges",
    "boundary_loops",
    "boundary_vertices",
    "components",
    "edge_lengths",
    "edge_manifold_faces",
    "edges",
    "face_areas",
    "face_normals",
    "largest_component",
    "one_ring_average",
    "one_ring_matrix",
    "remove_unused",
    "surface_samples",
    "taubin_smooth",
    "vertex_adjacency",
    "vertex_areas",
    "vertex_normals",
    "Closest",
    "DeformingScene",
    "MeshScene",
    "closest_points",
    "scene_for",
    "signed_distance",
]
