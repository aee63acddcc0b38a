"""The warp kernels behind :class:`deepcloth.geometry.query.DeformingScene` (imported on first use:
warp is not needed by the rest of ``deepcloth.geometry``)."""

from __future__ import annotations

import warp as wp

from deepcloth._warp import quiet_warp

quiet_warp()


@wp.kernel
def closest(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_dist: float,
    face: wp.array(dtype=wp.int32),
    uv: wp.array(dtype=wp.vec2),
):
    """Closest triangle of every point and its (u, v): the weights of its first two corners
    (-1 where no triangle lies within ``max_dist``)."""
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[i], max_dist)
    if q.result:
        face[i] = q.face
        uv[i] = wp.vec2(q.u, q.v)
    else:
        face[i] = -1
        uv[i] = wp.vec2(0.0, 0.0)
