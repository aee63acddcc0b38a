"""Cloth simulation with newton (VBD) against the skinned body, and the quality checks.

The body is one ``newton.Mesh`` collision shape (``has_particle_collision``) whose points and
velocities are rewritten and refitted every substep (linear interpolation between the skinned body
of consecutive frames); its collision bounding box is widened to the whole motion, because newton
freezes it at ``finalize``. The garment is one cloth mesh (StVK triangles + dihedral bending) with
soft per-vertex contacts. Pinned vertices (waistbands) are kinematic and follow a body-attached frame:
the pelvis bone's rigid transform (nearest-vertex skinning stretches waistbands under hip flexion).

Warp runs CPU kernels on one thread; run one simulation process per core (the Snakemake workflow
does). A CUDA device, where one exists, is used by passing ``device="cuda"``.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from deepcloth.geometry import boundary_vertices, edge_lengths, edges, scene_for

os.environ.setdefault("WARP_QUIET", "1")


@dataclass(frozen=True)
class SimConfig:
    """Physical and numerical settings of one cloth simulation."""

    fps: float = 30.0
    """Output frames per second (the motion is resampled to it)."""
    substeps: int = 20
    """Solver substeps per output frame (stretch is set by substeps × iterations, not stiffness)."""
    iterations: int = 3
    """VBD iterations per substep (with ``strain_iterations`` 30: docs/data.md, 2026-12-16)."""
    density: float = 0.15
    """Cloth mass per area, kg/m² (cotton jersey ≈ 0.15)."""
    tri_ke: float = 1.0e4
    """Membrane (StVK) stretch stiffness."""
    tri_ka: float = 1.0e4
    """Membrane area stiffness."""
    tri_kd: float = 1.0e-5
    """Membrane damping."""
    edge_ke: float = 2.0e-3
    """Bending stiffness (dihedral angle); larger gives bigger, rounder folds."""
    edge_kd: float = 1.0e-6
    """Bending damping."""
    particle_radius: float = 0.004
    """Contact thickness of the cloth particles, m."""
    contact_ke: float = 2.0e4
    """Soft contact stiffness against the body."""
    contact_kd: float = 1.0e-3
    """Soft contact damping."""
    contact_mu: float = 0.1
    """Friction between cloth and body. Low on purpose: linear-blend skin stretches (shoulders when
    the arms come down), and cloth held by friction stretches with it (μ 0.4: stretch p99 1.12 on a
    tight dress over a walk, μ 0.1: 1.10)."""
    contact_gap: float = 0.008
    """Detection distance added to the contact radius, m."""
    gravity: float = 9.81
    """m/s², along -Z."""
    drape_seconds: float = 1.5
    """Settling time of the T-posed drape under gravity."""
    strain_limit: float = 1.05
    """Strain limiting (Provot 1995; Bridson et al. 2002): after every substep, edges longer than
    this × their rest length are shortened by Gauss–Seidel projection over an edge colouring
    (``StrainLimit``) and the velocities follow the correction. Woven and knitted fabric barely
    stretches, while VBD with a few passes per substep lets fast motion stretch the cloth
    elastically. 0 turns it off."""
    strain_iterations: int = 30
    """Passes of the strain limit per substep (each pass visits every edge colour once; the CPU
    kernel stops at the first pass with nothing over the limit)."""
    push_out: float = 0.002
    """Collision projection after every substep (Bridson et al. 2002): garment vertices closer to
    the body than this (m; inside it counts negative) are moved out along its normal to this
    distance, and their velocity into the body (relative to the skin) is removed. The soft contacts
    stay; this catches what they let through — above all what the strain limit pulls in. 0: off."""
    push_out_max_depth: float = 0.01
    """Free vertices deeper in the body than this (m) are not thrown out in one go but moved out by
    at most ``push_out_deep_step`` per substep, the rest left to the solver's contacts: they sit in
    the skinned body's own folds (a squat's knee, an armpit), where the nearest surface can be the
    far side of the fold, and throwing them there (the strain limit dragging their neighbours after
    them) made explosive-speed rejections. Skipping them altogether left a vertex that one substep
    had put 15 mm inside a static body there for good. Pinned vertices are projected at any depth
    (the solver cannot move a pin; in a squat the belly overtakes a waistband held in the pelvis
    frame by more than 1 cm). 0: no limit."""
    push_out_deep_step: float = 0.001
    """How far (m) a vertex deeper than ``push_out_max_depth`` is moved out per substep (1 mm:
    2 cm per 30 fps frame at 20 substeps)."""
    device: str = "auto"
    """Warp device: "cpu", "cuda" (or "cuda:N"), or "auto" — a CUDA GPU when warp sees one, else the
    CPU (``DEEPCLOTH_SIM_DEVICE`` overrides "auto"). Not part of a dataset item's key: both run
    the same simulation (to floating-point rounding)."""


@dataclass
class SimResult:
    """Output of a simulation: garment vertices per frame plus timings and the checks."""

    vertices: np.ndarray
    """(T, N, 3) float32 garment vertices per output frame."""
    seconds: float
    """Wall time of the stepping (excluding model building)."""
    build_seconds: float
    stable: bool = True
    reason: str = ""
    """Why the run is unstable ('' when it is stable)."""
    stats: dict = field(default_factory=dict)


def resolve_device(name: str = "auto") -> str:
    """The warp device a simulation runs on: ``name``, with "auto" = ``DEEPCLOTH_SIM_DEVICE`` if set,
    else "cuda" when warp sees a CUDA device, else "cpu"."""
    if name != "auto":
        return name
    env = os.environ.get("DEEPCLOTH_SIM_DEVICE")
    if env:
        return env
    return "cuda" if _wp().is_cuda_available() else "cpu"


def _wp():
    import warp as wp

    from deepcloth._warp import quiet_warp

    quiet_warp()
    return wp


class ClothSim:
    """One garment against one moving body. Call ``step(body_vertices_next, pin_next)`` per output
    frame; positions come back with ``positions()``."""

    def __init__(
        self,
        garment_vertices: np.ndarray,
        garment_faces: np.ndarray,
        body_vertices: np.ndarray,
        body_faces: np.ndarray,
        cfg: SimConfig,
        pinned: np.ndarray | None = None,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        t0 = time.perf_counter()
        wp = _wp()
        import newton

        self.wp, self.newton, self.cfg = wp, newton, cfg
        self.device = wp.get_device(resolve_device(cfg.device))
        gv = np.asarray(garment_vertices, dtype=np.float64)
        bv = np.asarray(body_vertices, dtype=np.float64)
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, -cfg.gravity), up_axis=newton.Axis.Z)
        shape_cfg = newton.ModelBuilder.ShapeConfig()
        shape_cfg.has_particle_collision = True
        shape_cfg.has_shape_collision = False
        shape_cfg.mu = cfg.contact_mu
        shape_cfg.ke = cfg.contact_ke
        shape_cfg.kd = cfg.contact_kd
        shape_cfg.density = 0.0
        self.body_mesh = newton.Mesh(
            bv.astype(np.float32), np.asarray(body_faces, np.int32).ravel(), compute_inertia=False, is_solid=True
        )
        self.shape = builder.add_shape_mesh(-1, mesh=self.body_mesh, cfg=shape_cfg)
        builder.add_cloth_mesh(
            pos=wp.vec3(0.0, 0.0, 0.0),
            rot=wp.quat_identity(),
            scale=1.0,
            vel=wp.vec3(0.0, 0.0, 0.0),
            vertices=[wp.vec3(*p) for p in gv],
            indices=np.asarray(garment_faces, np.int64).ravel().tolist(),
            density=cfg.density,
            tri_ke=cfg.tri_ke,
            tri_ka=cfg.tri_ka,
            tri_kd=cfg.tri_kd,
            edge_ke=cfg.edge_ke,
            edge_kd=cfg.edge_kd,
            particle_radius=cfg.particle_radius,
        )
        builder.color(include_bending=True)
        self.model = builder.finalize(device=self.device)
        m = self.model
        m.soft_contact_ke = cfg.contact_ke
        m.soft_contact_kd = cfg.contact_kd
        m.soft_contact_mu = cfg.contact_mu
        # widen the body's (frozen) collision box to everything the motion reaches
        if bounds is None:
            lo, hi = bv.min(0) - 1.0, bv.max(0) + 1.0
        else:
            lo, hi = np.asarray(bounds[0]) - 0.2, np.asarray(bounds[1]) + 0.2
        lower = m.shape_collision_aabb_lower.numpy()
        upper = m.shape_collision_aabb_upper.numpy()
        lower[self.shape] = lo
        upper[self.shape] = hi
        m.shape_collision_aabb_lower.assign(lower)
        m.shape_collision_aabb_upper.assign(upper)
        self.pinned = np.zeros(0, np.int64) if pinned is None else np.asarray(pinned, np.int64)
        if len(self.pinned):
            flags = m.particle_flags.numpy()
            flags[self.pinned] &= ~int(newton.ParticleFlags.ACTIVE)
            m.particle_flags.assign(flags)
        self.solver = newton.solvers.SolverVBD(model=m, iterations=cfg.iterations, particle_enable_self_contact=False)
        self.pipeline = newton.CollisionPipeline(m, soft_contact_gap=cfg.contact_gap)
        self.contacts = self.pipeline.contacts()
        self.state0, self.state1 = m.state(), m.state()
        self.control = m.control()
        self.wmesh = self.body_mesh.mesh  # the finalized wp.Mesh
        self.body_now = bv.astype(np.float32)
        self.pin_now = gv[self.pinned].astype(np.float32) if len(self.pinned) else None
        self.rest_edges = edges(garment_faces)
        self.rest_lengths = edge_lengths(gv, self.rest_edges)
        w = np.ones(len(gv), dtype=np.float32)  # inverse masses of the strain limit (pins do not move)
        w[self.pinned] = 0.0
        self.strain = (
            WarpStrainLimit(StrainLimit(self.rest_edges, self.rest_lengths, w, cfg.strain_limit), self.device)
            if cfg.strain_limit > 0
            else None
        )
        self.wpinned = wp.array(self.pinned.astype(np.int32), dtype=wp.int32, device=self.device)
        mask = np.zeros(len(gv), np.int32)
        mask[self.pinned] = 1
        self.wpinned_mask = wp.array(mask, dtype=wp.int32, device=self.device)
        self.build_seconds = time.perf_counter() - t0

    def positions(self) -> np.ndarray:
        return self.state0.particle_q.numpy().astype(np.float64)

    def velocities(self) -> np.ndarray:
        return self.state0.particle_qd.numpy().astype(np.float64)

    def step(self, body_next: np.ndarray, pin_next: np.ndarray | None = None) -> None:
        """Advance one output frame, moving the body from its current to ``body_next`` (V, 3) and
        the pinned vertices to ``pin_next`` (P, 3). Everything inside the substep loop runs in warp
        kernels (nothing goes through numpy there), so the same code runs on a GPU."""
        wp, cfg, dev = self.wp, self.cfg, self.device
        n = cfg.substeps
        dt = 1.0 / cfg.fps / n
        b0, b1 = self.body_now, np.asarray(body_next, dtype=np.float32)
        self.wmesh.velocities.assign(((b1 - b0) * cfg.fps).astype(np.float32))
        wb0 = wp.array(b0, dtype=wp.vec3, device=dev)
        wb1 = wp.array(b1, dtype=wp.vec3, device=dev)
        p0 = self.pin_now
        p1 = None if pin_next is None else np.asarray(pin_next, dtype=np.float32)
        pins = p0 is not None and p1 is not None and len(self.pinned)
        if pins:
            wp0 = wp.array(p0, dtype=wp.vec3, device=dev)
            wp1 = wp.array(p1, dtype=wp.vec3, device=dev)
        from deepcloth.synth import kernels as K

        for k in range(1, n + 1):
            a = k / n
            wp.launch(K.lerp, dim=len(b0), device=dev, inputs=[self.wmesh.points, wb0, wb1, a])
            self.wmesh.refit()
            if pins:
                pin_args = [self.state0.particle_q, self.state0.particle_qd, self.wpinned, wp0, wp1, a, cfg.fps, 1]
                wp.launch(K.set_pins, dim=len(self.pinned), device=dev, inputs=pin_args)
            self.state0.clear_forces()
            self.pipeline.collide(self.state0, self.contacts)
            self.solver.step(self.state0, self.state1, self.control, self.contacts, dt)
            self.state0, self.state1 = self.state1, self.state0
            if pins:
                pin_args = [self.state0.particle_q, self.state0.particle_qd, self.wpinned, wp0, wp1, a, cfg.fps, 0]
                wp.launch(K.set_pins, dim=len(self.pinned), device=dev, inputs=pin_args)
            if self.strain is not None:
                self.strain.project(self.state0.particle_q, self.state0.particle_qd, cfg.strain_iterations, dt)
            if cfg.push_out > 0:  # every vertex, pins too: a waistband held in the pelvis frame rides on the belly
                wp.launch(
                    K.push_out,
                    dim=self.model.particle_count,
                    device=dev,
                    inputs=[
                        self.wmesh.id,
                        self.state0.particle_q,
                        self.state0.particle_qd,
                        float(cfg.push_out),
                        float(cfg.push_out_max_depth),
                        float(cfg.push_out_deep_step),
                        0.05,
                        self.wpinned_mask,
                    ],
                )
        self.body_now = b1
        if p1 is not None:
            self.pin_now = p1


class StrainLimit:
    """Projection of over-stretched edges back to ``limit`` × their rest length (stretch only;
    compression is left to the membrane and bending), Gauss–Seidel over an edge colouring: the edges
    of one colour share no vertex, so each colour is projected exactly and at once, and a colour
    sees the corrections of the ones before it (averaged Jacobi needed ~1,000 passes to pull a
    10-edge strip back from 30 % stretch). ``inv_mass`` 0 keeps a vertex (pins) fixed.

    ``project`` is the numpy reference; ``WarpStrainLimit`` runs the same passes in warp kernels
    inside the simulation (what ``ClothSim`` uses)."""

    def __init__(self, edges: np.ndarray, rest_lengths: np.ndarray, inv_mass: np.ndarray, limit: float):
        e = np.asarray(edges, dtype=np.int64)
        w = np.asarray(inv_mass, np.float64)
        keep = (w[e[:, 0]] + w[e[:, 1]]) > 0  # an edge between two pins cannot move
        e, rl = e[keep], np.asarray(rest_lengths, np.float64)[keep]
        color = np.full(len(e), -1, np.int64)
        used: list[set] = [set() for _ in range(len(w))]  # colours at each vertex (greedy edge colouring)
        for k, (a, b) in enumerate(e):
            c = 0
            while c in used[a] or c in used[b]:
                c += 1
            color[k] = c
            used[a].add(c)
            used[b].add(c)
        self.groups = []
        for c in range(int(color.max()) + 1 if len(e) else 0):
            sel = np.flatnonzero(color == c)
            i, j = e[sel, 0], e[sel, 1]
            ws = w[i] + w[j]
            self.groups.append((i, j, (rl[sel] * limit), (w[i] / ws)[:, None], (w[j] / ws)[:, None]))

    def project(self, q: np.ndarray, iterations: int) -> np.ndarray | None:
        """The displacement (N, 3) that limits the stretch of positions ``q``; None when no edge is
        over the limit."""
        x = np.asarray(q, dtype=np.float64).copy()
        x0 = x.copy()
        moved = False
        for _ in range(iterations):
            any_over = False
            for i, j, max_len, fi, fj in self.groups:
                d = x[j] - x[i]
                ln = np.sqrt(np.einsum("ij,ij->i", d, d))
                over = ln > max_len
                if not over.any():
                    continue
                any_over = True
                o = np.flatnonzero(over)
                c = ((ln[o] - max_len[o]) / ln[o])[:, None] * d[o]
                x[i[o]] += fi[o] * c
                x[j[o]] -= fj[o] * c
            if not any_over:
                break
            moved = True
        return (x - x0).astype(np.float32) if moved else None


class WarpStrainLimit:
    """``StrainLimit``'s passes on warp arrays, in place: the positions are projected and the
    velocities follow the correction (``qd += Δq / dt``). On the CPU one kernel runs every pass over
    the edges in colour order on one thread and stops at the first pass with no edge over the limit
    (a launch per colour would cost more than the work); on a GPU each colour is one parallel launch
    and every pass runs (a pass with nothing over the limit changes nothing, so the result is the
    same). Edges of one colour share no vertex, so the order inside a colour does not matter."""

    def __init__(self, limit: StrainLimit, device):
        wp = _wp()
        self.wp, self.device = wp, device
        g = limit.groups
        cat = (lambda k: np.concatenate([x[k] for x in g])) if g else (lambda k: np.zeros(0))
        self.sizes = [len(x[0]) for x in g]
        self.starts = np.concatenate([[0], np.cumsum(self.sizes)]).astype(np.int32)
        self.count = int(self.starts[-1])
        self.ei = wp.array(cat(0).astype(np.int32), dtype=wp.int32, device=device)
        self.ej = wp.array(cat(1).astype(np.int32), dtype=wp.int32, device=device)
        self.max_len = wp.array(cat(2).astype(np.float32), dtype=wp.float32, device=device)
        self.fi = wp.array(cat(3).ravel().astype(np.float32), dtype=wp.float32, device=device)
        self.fj = wp.array(cat(4).ravel().astype(np.float32), dtype=wp.float32, device=device)

    def project(self, q, qd, iterations: int, dt: float, per_colour: bool | None = None) -> None:
        """Limit the stretch of ``q`` (warp vec3 array) in place and add the correction / ``dt`` to
        ``qd``. ``per_colour`` picks the GPU way (a launch per colour) or the CPU one (one thread);
        None: by the device."""
        if not self.count:
            return
        from deepcloth.synth import kernels as K

        wp = self.wp
        args = [q, qd, self.ei, self.ej, self.max_len, self.fi, self.fj]
        if not (self.device.is_cuda if per_colour is None else per_colour):
            wp.launch(K.strain_serial, dim=1, device=self.device, inputs=[*args, self.count, iterations, 1.0 / dt])
            return
        for _ in range(iterations):
            for start, size in zip(self.starts[:-1], self.sizes):
                wp.launch(K.strain_colour, dim=size, device=self.device, inputs=[*args, int(start), 1.0 / dt])


# ------------------------------------------------------------------------------------------------
# Quality checks


@dataclass(frozen=True)
class CheckConfig:
    """Rejection thresholds of a simulated sequence."""

    max_speed: float = 15.0
    """m/s: any garment vertex faster than this is an explosion."""
    max_stretch_p99: float = 1.1
    """99th percentile of edge length / rest length, per frame."""
    max_depth: float = 0.002
    """m: deepest garment vertex inside the body."""
    max_poke: float = 0.002
    """m: body vertices more than this outside a garment triangle that covers them."""
    max_poke_count: int = 20
    """How many poking body vertices a frame may have (hands, face or feet at openings can graze a
    hem, so a handful is tolerated)."""
    pinch_exempt: bool = True
    """Leave garment vertices caught in the body's own self-contact folds (armpit, crotch, bent knee)
    out of the depth and poke tests (they are counted as ``pinched``)."""
    exempt_regions: tuple[str, ...] = ("hand",)
    """Body regions (``REGIONS``) treated like folds: fingers are thinner than the cloth's edges."""
    fold_radius: float = 0.025
    """m: body vertices closer than this to a body vertex that was more than 6 cm away in the rest
    pose are in a self-contact fold (``pinch_zones``)."""
    stop_early: bool = True
    """Stop simulating a sequence at the first frame that fails a check (it is rejected anyway;
    the record keeps the checks up to there and the frame it stopped at)."""


def pinch_zones(
    body_v: np.ndarray,
    body_rest: np.ndarray,
    radius: float = 0.025,
    apart: float = 0.06,
    which: np.ndarray | None = None,
    tree=None,
) -> np.ndarray:
    """(V,) bool: body vertices in self-contact — within ``radius`` of a body vertex that was more
    than ``apart`` away in the rest pose (armpits with the arms down, the crotch, the back of a bent
    knee). Linear-blend skinning interpenetrates there, so "inside the body" is ill-defined and cloth
    caught in such a fold is pinched, not a simulation failure. With ``which`` (indices) only those
    vertices are tested (the rest are False): the checks ask only about the few candidates of a
    frame, which is exact and several times cheaper than all pairs of a 14k-vertex body."""
    from scipy.spatial import cKDTree

    bv = np.asarray(body_v, dtype=np.float64)
    rest = np.asarray(body_rest, dtype=np.float64)
    out = np.zeros(len(bv), dtype=bool)
    if which is None:
        pairs = cKDTree(bv).query_pairs(radius, output_type="ndarray")
        if len(pairs):
            far = np.linalg.norm(rest[pairs[:, 0]] - rest[pairs[:, 1]], axis=1) > apart
            out[pairs[far].ravel()] = True
        return out
    which = np.unique(np.asarray(which, dtype=np.int64))
    if not len(which):
        return out
    tree = tree if tree is not None else cKDTree(bv)
    for i, nb in zip(which, tree.query_ball_point(bv[which], radius)):
        nb = np.asarray(nb, dtype=np.int64)
        out[i] = bool(np.any(np.linalg.norm(rest[nb] - rest[i], axis=1) > apart))
    return out


def covered_vertices(
    garment_v: np.ndarray,
    garment_f: np.ndarray,
    body_v: np.ndarray,
    reach: float = 0.06,
    boundary: np.ndarray | None = None,
) -> np.ndarray:
    """(V,) bool: body vertices the garment covers in its rest pose — on the inner side of a garment
    triangle within ``reach`` that is not on the garment's border. Only these can poke through."""
    near = scene_for(garment_v, garment_f).closest(np.asarray(body_v, np.float32))
    out = (near.distance < reach) & (near.side < 0)
    if boundary is not None and len(boundary):
        out &= ~np.isin(np.asarray(garment_f)[near.face], boundary).any(axis=1)
    return out


def frame_checks(
    garment_v: np.ndarray,
    garment_f: np.ndarray,
    body_v: np.ndarray,
    body_f: np.ndarray,
    rest_edges: np.ndarray,
    rest_lengths: np.ndarray,
    boundary: np.ndarray | None = None,
    body_rest: np.ndarray | None = None,
    covered: np.ndarray | None = None,
    exempt: np.ndarray | None = None,
    fold_radius: float = 0.025,
    max_poke: float = CheckConfig.max_poke,
) -> dict:
    """Stretch, garment-in-body depth and body-through-garment counts of one frame (a body vertex
    pokes through when it is more than ``max_poke`` outside a garment triangle). With
    ``body_rest`` (the T-posed body), garment vertices within 2 cm of a body self-contact zone
    (``pinch_zones``) and body vertices in such a zone are left out of the depth and poke tests and
    counted as ``pinched``. With ``covered`` (``covered_vertices`` of the rest pose), only body
    vertices the garment covers at rest are tested for poking through (a hand beside a skirt is not).
    ``exempt`` (V,) bool marks further body vertices treated like folds (the hands: fingers are
    thinner than the cloth's edges and slip between its vertices)."""
    from scipy.spatial import cKDTree

    g = np.asarray(garment_v, dtype=np.float64)
    stretch = edge_lengths(g, rest_edges) / np.maximum(rest_lengths, 1e-9)
    inside = -scene_for(body_v, body_f).signed_distance(g)
    bv = np.asarray(body_v, np.float64)
    pinched_g = np.zeros(len(g), dtype=bool)
    exempt_b = np.zeros(len(bv), dtype=bool) if exempt is None else np.asarray(exempt, dtype=bool)
    trees: list = []  # the body's k-d tree, built the first time a frame has a candidate

    def body_tree():
        if not trees:
            trees.append(cKDTree(bv))
        return trees[0]

    def in_fold(idx: np.ndarray) -> np.ndarray:  # body vertices idx: in a self-contact fold or exempt
        return pinch_zones(bv, body_rest, radius=fold_radius, which=idx, tree=body_tree())[idx] | exempt_b[idx]

    if body_rest is not None:
        cand = np.flatnonzero(inside > 0.0)  # only garment vertices inside the body can be pinched
        if len(cand):
            near_b = body_tree().query_ball_point(g[cand], 0.02)
            flat = np.unique(np.concatenate([np.asarray(n, np.int64) for n in near_b] + [np.zeros(0, np.int64)]))
            fold = np.zeros(len(bv), dtype=bool)
            fold[flat] = in_fold(flat)
            pinched_g[cand] = [bool(fold[np.asarray(n, np.int64)].any()) for n in near_b]
    depth = np.where(pinched_g, 0.0, inside)
    # body points poking through the garment: body vertices near the garment but on its outer side
    bv = bv.astype(np.float32)  # (the fold tests below see the body in float32, as they always did)
    hit = scene_for(g, garment_f).closest(bv)
    dist, side, tri = hit.distance, hit.side, hit.face
    near = dist < 0.03
    if boundary is not None and len(boundary):
        on_edge = np.isin(np.asarray(garment_f)[tri], boundary).any(axis=1)
        near &= ~on_edge
    poke = near & (side > max_poke) & (side > 0.7 * dist)
    if covered is not None:
        poke &= covered
    if body_rest is not None and poke.any():
        idx = np.flatnonzero(poke)
        poke[idx[in_fold(idx)]] = False
    return dict(
        stretch_p99=float(np.percentile(stretch, 99)),
        stretch_max=float(stretch.max()),
        depth_max=float(max(depth.max(), 0.0)),
        inside_count=int((depth > 0.002).sum()),
        poke_count=int(poke.sum()),
        poke_max=float(side[poke].max()) if poke.any() else 0.0,
        pinched=int((pinched_g & (inside > 0.002)).sum()),
        pinched_depth_max=float(max(np.where(pinched_g, inside, 0.0).max(), 0.0)),
    )


def judge(
    stats_per_frame: list[dict], speeds: np.ndarray, positions_finite: bool, chk: CheckConfig
) -> tuple[bool, str]:
    """Accept or reject a run from its per-frame checks; the reason names the first failed test."""
    if not positions_finite:
        return False, "nan"
    if len(speeds) and float(np.max(speeds)) > chk.max_speed:
        return False, "explosive_speed"
    if any(s["stretch_p99"] > chk.max_stretch_p99 for s in stats_per_frame):
        return False, "stretch"
    if any(s["depth_max"] > chk.max_depth for s in stats_per_frame):
        return False, "penetration"
    if any(s["poke_count"] > chk.max_poke_count for s in stats_per_frame):
        return False, "body_poke_through"
    return True, ""


def summarize(stats_per_frame: list[dict]) -> dict:
    if not stats_per_frame:
        return {}
    keys = stats_per_frame[0].keys()
    out = {}
    for k in keys:
        vals = np.array([s[k] for s in stats_per_frame], dtype=np.float64)
        out[f"{k}_max"] = float(vals.max())
        out[f"{k}_mean"] = float(vals.mean())
    return out


# ------------------------------------------------------------------------------------------------
# Drape and sequence


def pelvis_frames(skinning: np.ndarray, bone: int = 0) -> np.ndarray:
    """(T, 4, 4) rigid body-attached frames for pinned vertices: one bone's skinning transform."""
    return np.asarray(skinning)[:, bone]


def drape(
    garment_v: np.ndarray,
    garment_f: np.ndarray,
    body_v: np.ndarray,
    body_f: np.ndarray,
    cfg: SimConfig,
    pinned: np.ndarray | None = None,
    frames: int | None = None,
) -> SimResult:
    """Settle a garment under gravity on the static T-posed body (real folds); returns the
    trajectory (the last frame is the draped rest shape)."""
    n = frames if frames is not None else max(1, int(round(cfg.drape_seconds * cfg.fps)))
    sim = ClothSim(garment_v, garment_f, body_v, body_f, cfg, pinned=pinned)
    out = []
    t0 = time.perf_counter()
    pin = None if pinned is None or not len(pinned) else np.asarray(garment_v)[pinned]
    for _ in range(n):
        sim.step(body_v, pin)
        out.append(sim.positions().astype(np.float32))
    secs = time.perf_counter() - t0
    traj = np.stack(out)
    finite = bool(np.all(np.isfinite(traj)))
    res = SimResult(vertices=traj, seconds=secs, build_seconds=sim.build_seconds)
    if not finite:
        res.stable, res.reason = False, "nan"
    return res


def simulate_sequence(
    garment_v: np.ndarray,
    garment_f: np.ndarray,
    pinned: np.ndarray,
    body_frames: np.ndarray,
    body_f: np.ndarray,
    pin_frames: np.ndarray | None,
    cfg: SimConfig,
    chk: CheckConfig | None = None,
    check_every: int = 1,
    progress=None,
    body_regions: np.ndarray | None = None,
) -> SimResult:
    """Simulate a draped garment (T-pose rest) on the body moving through ``body_frames`` (T, V, 3)
    (frame 0 = the drape pose). ``pin_frames`` (T, 4, 4): body-attached frames of the pinned
    vertices. Checks every ``check_every``-th frame; stops early at NaN or explosion.
    ``body_regions`` (V,) region index per body vertex, for ``CheckConfig.exempt_regions``."""
    chk = chk or CheckConfig()
    body_frames = np.asarray(body_frames, dtype=np.float64)
    lo = body_frames.reshape(-1, 3).min(0)
    hi = body_frames.reshape(-1, 3).max(0)
    sim = ClothSim(garment_v, garment_f, body_frames[0], body_f, cfg, pinned=pinned, bounds=(lo, hi))
    boundary = np.flatnonzero(boundary_vertices(garment_f, len(garment_v)))  # every vertex of an opening
    pin_rest = np.asarray(garment_v, dtype=np.float64)[pinned] if len(pinned) else None
    inv0 = np.linalg.inv(pin_frames[0]) if pin_frames is not None else None
    covered = covered_vertices(garment_v, garment_f, body_frames[0], boundary=boundary)
    exempt = None
    if body_regions is not None and chk.exempt_regions:
        from deepcloth.body import REGIONS

        exempt = np.isin(np.asarray(body_regions), [REGIONS.index(r) for r in chk.exempt_regions])
    out = [np.asarray(garment_v, dtype=np.float32)]
    stats, speeds = [], []
    t0 = time.perf_counter()
    reason = ""
    for f in range(1, len(body_frames)):
        pin = None
        if pin_rest is not None and pin_frames is not None:
            m = pin_frames[f] @ inv0
            pin = pin_rest @ m[:3, :3].T + m[:3, 3]
        sim.step(body_frames[f], pin)
        q = sim.positions()
        if not np.all(np.isfinite(q)):
            reason = "nan"
            out.append(q.astype(np.float32))
            break
        v = sim.velocities()
        speeds.append(float(np.linalg.norm(v, axis=1).max()))
        out.append(q.astype(np.float32))
        if speeds[-1] > chk.max_speed:
            reason = "explosive_speed"
            break
        if f % check_every == 0 or f == len(body_frames) - 1:
            stats.append(
                frame_checks(
                    q,
                    garment_f,
                    body_frames[f],
                    body_f,
                    sim.rest_edges,
                    sim.rest_lengths,
                    boundary,
                    body_rest=body_frames[0] if chk.pinch_exempt else None,
                    covered=covered,
                    exempt=exempt,
                    fold_radius=chk.fold_radius,
                    max_poke=chk.max_poke,
                )
            )
            if chk.stop_early:
                ok, why = judge(stats[-1:], np.array(speeds[-1:]), True, chk)
                if not ok:
                    reason = why
                    break
        if progress is not None:
            progress(f)
    secs = time.perf_counter() - t0
    traj = np.stack(out)
    if reason:
        ok = False
    else:
        ok, reason = judge(stats, np.array(speeds), bool(np.all(np.isfinite(traj))), chk)
    st = summarize(stats)
    st.update(
        frames=len(traj) - 1,
        stopped_at=len(traj) - 1 if reason else None,
        seconds_per_frame=secs / max(1, len(traj) - 1),
        max_speed=float(max(speeds)) if speeds else 0.0,
        vertices=int(len(garment_v)),
    )
    return SimResult(vertices=traj, seconds=secs, build_seconds=sim.build_seconds, stable=ok, reason=reason, stats=st)


def config_dict(cfg) -> dict:
    """The settings of a simulation that decide its result (the device does not)."""
    d = asdict(cfg)
    d.pop("device", None)
    return d
