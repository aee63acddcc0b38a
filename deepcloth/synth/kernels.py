"""The warp kernels of the cloth simulation's own passes (``deepcloth.synth.simulate``): the body
between frames, the pinned waistbands, the strain limit and the collision projection. Imported on
first use (importing it imports and initialises warp, quietly)."""

from __future__ import annotations

from deepcloth._warp import quiet_warp

quiet_warp()

import warp as wp  # noqa: E402


@wp.kernel
def lerp(out: wp.array(dtype=wp.vec3), a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), t: float):
    """out = a + (b - a) · t: the body's points between two frames, at a substep."""
    i = wp.tid()
    out[i] = a[i] + (b[i] - a[i]) * t


@wp.kernel
def set_pins(
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    idx: wp.array(dtype=wp.int32),
    p0: wp.array(dtype=wp.vec3),
    p1: wp.array(dtype=wp.vec3),
    t: float,
    fps: float,
    set_velocity: int,
):
    """Pinned vertices to their body-attached path at substep fraction t (with ``set_velocity``,
    their velocity to the path's too)."""
    k = wp.tid()
    i = idx[k]
    q[i] = p0[k] + (p1[k] - p0[k]) * t
    if set_velocity != 0:
        qd[i] = (p1[k] - p0[k]) * fps


@wp.kernel
def push_out(
    mesh: wp.uint64,
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    margin: float,
    max_depth: float,
    deep_step: float,
    max_dist: float,
    any_depth: wp.array(dtype=wp.int32),
):
    """``SimConfig.push_out``: a vertex closer than ``margin`` to the body (inside counts negative)
    goes out along the body's normal to ``margin`` and loses its velocity into the body (relative to
    the skin) — unless it is deeper than ``max_depth`` (0: no limit): then it moves out by at most
    ``deep_step`` (and is left to the solver's contacts for the rest). ``any_depth[i]`` 1: any
    depth in one go, for pinned vertices, which the solver cannot move."""
    i = wp.tid()
    p = q[i]
    hit = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if hit.result:
        cp = wp.mesh_eval_position(mesh, hit.face, hit.u, hit.v)
        d = p - cp
        dist = wp.length(d) * hit.sign
        if dist < margin:
            n = wp.mesh_eval_face_normal(mesh, hit.face)
            if wp.length(d) > 1.0e-6:
                n = wp.normalize(d) * hit.sign
            if max_depth > 0.0 and dist < -max_depth and any_depth[i] == 0:
                q[i] = p + n * deep_step
            else:
                q[i] = cp + n * margin
            vb = wp.mesh_eval_velocity(mesh, hit.face, hit.u, hit.v)
            v = qd[i]
            vn = wp.dot(v - vb, n)
            if vn < 0.0:
                qd[i] = v - vn * n


@wp.func
def limit_edge(
    k: int,
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    ei: wp.array(dtype=wp.int32),
    ej: wp.array(dtype=wp.int32),
    max_len: wp.array(dtype=wp.float32),
    fi: wp.array(dtype=wp.float32),
    fj: wp.array(dtype=wp.float32),
    inv_dt: float,
):
    """Project edge k back to its maximum length; the velocities follow. Returns 1 if it was over."""
    a = ei[k]
    b = ej[k]
    d = q[b] - q[a]
    ln = wp.length(d)
    over = int(0)  # noqa: UP018 (warp: a dynamic variable, not a constant)
    if ln > max_len[k]:
        c = d * ((ln - max_len[k]) / ln)
        q[a] = q[a] + c * fi[k]
        q[b] = q[b] - c * fj[k]
        qd[a] = qd[a] + c * (fi[k] * inv_dt)
        qd[b] = qd[b] - c * (fj[k] * inv_dt)
        over = 1
    return over


@wp.kernel
def strain_serial(
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    ei: wp.array(dtype=wp.int32),
    ej: wp.array(dtype=wp.int32),
    max_len: wp.array(dtype=wp.float32),
    fi: wp.array(dtype=wp.float32),
    fj: wp.array(dtype=wp.float32),
    count: int,
    iterations: int,
    inv_dt: float,
):
    """Every pass of the strain limit on one thread (dim 1), edges in colour order; stops after the
    first pass with no edge over the limit."""
    for _it in range(iterations):
        over = int(0)  # noqa: UP018 (warp: a dynamic variable, not a constant)
        for k in range(count):
            over = over + limit_edge(k, q, qd, ei, ej, max_len, fi, fj, inv_dt)
        if over == 0:
            break


@wp.kernel
def strain_colour(
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    ei: wp.array(dtype=wp.int32),
    ej: wp.array(dtype=wp.int32),
    max_len: wp.array(dtype=wp.float32),
    fi: wp.array(dtype=wp.float32),
    fj: wp.array(dtype=wp.float32),
    start: int,
    inv_dt: float,
):
    """One colour of the strain limit in parallel (its edges share no vertex): edge start + tid."""
    limit_edge(start + wp.tid(), q, qd, ei, ej, max_len, fi, fj, inv_dt)
