"""Collision resolving (deepcloth.garment.collision) against analytic bodies: a triangulated sphere
and capsule, checked with their exact distance functions, not with the mesh query under test."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from deepcloth.errors import ConfigError, InputError
from deepcloth.garment.collision import (
    CollisionConfig,
    CollisionStats,
    garment_shell,
    intersection_volume,
    penetration,
    resolve,
    resolve_sequence,
)
from deepcloth.geometry import MeshScene, edge_lengths, edges, one_ring_average, one_ring_matrix

R = 0.1
CFG = CollisionConfig()


def sphere(radius=R, subdivisions=4, center=(0.0, 0.0, 0.0)):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces)


def plane_tolerance(v, f, center=(0.0, 0.0, 0.0), radius=R):
    """How far the triangulated sphere's faces sink below the analytic sphere (max sagitta)."""
    tri = v[f] - np.asarray(center)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return radius - np.einsum("ij,ij->i", n, tri[:, 0]).min()


def sphere_distance(p, center=(0.0, 0.0, 0.0), radius=R):
    return np.linalg.norm(p - np.asarray(center), axis=1) - radius


def capsule(half=0.1, radius=0.05):
    m = trimesh.creation.capsule(height=2 * half, radius=radius, count=[32, 32])
    return np.asarray(m.vertices), np.asarray(m.faces)


def capsule_distance(p, half=0.1, radius=0.05):
    z = np.clip(p[:, 2], -half, half)
    return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], 1), axis=1) - radius


def surface_samples(v, f, k=12):
    """Points spread over every triangle (a barycentric grid)."""
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    ok = i + j <= k
    b = np.stack([i[ok], j[ok], k - i[ok] - j[ok]], 1) / k
    return np.einsum("sb,fbc->fsc", b, v[f]).reshape(-1, 3)


def perturbed_shell(v, f, dist_fn, rng, amplitude=0.008):
    """A garment: the mesh's vertices moved along the analytic gradient by a smooth random offset
    in [-amplitude, amplitude] (so some are inside, some within the margin, some far out)."""
    smooth = one_ring_average(rng.uniform(-1, 1, len(v)), f, 2)
    rank = np.argsort(np.argsort(smooth))  # a monotone remap: still smooth, now uniform in [-1, 1]
    noise = amplitude * (2.0 * rank / (len(v) - 1) - 1.0)
    eps = 1e-6
    grad = np.stack([(dist_fn(v + eps * e) - dist_fn(v - eps * e)) / (2 * eps) for e in np.eye(3)], 1)
    return v + (noise - dist_fn(v))[:, None] * grad


def grid(n, size, z):
    t = np.linspace(-size / 2, size / 2, n)
    xx, yy = np.meshgrid(t, t, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.full(n * n, z)], 1)
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + n, a + n + 1], 1), np.stack([a, a + n + 1, a + 1], 1)])
    return v, f


# ------------------------------------------------------------------------------------ resolve


@pytest.mark.parametrize("passes", [0, 3])
def test_sphere_nothing_inside_and_outside_vertices_untouched(passes):
    bv, bf = sphere()
    tol = plane_tolerance(bv, bf)
    gv0, gf = sphere(subdivisions=3)
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(3).random(3))[:3, :3]
    gv0, gf = gv0 @ rot.T, gf
    gv = perturbed_shell(gv0, gf, sphere_distance, np.random.default_rng(0))
    d0 = sphere_distance(gv)
    assert (d0 < -0.004).sum() > 20 and (d0 > 0.006).sum() > 20
    cfg = CollisionConfig(smoothing_passes=passes)
    out, stats = resolve(gv, gf, bv, bf, cfg)
    d1 = sphere_distance(out)
    assert d1.min() > 0
    assert d1.min() >= cfg.margin - tol - 2e-5
    far = d0 > cfg.margin  # farther than the margin from the sphere, so from the inscribed mesh too
    np.testing.assert_array_equal(out[far], gv[far])
    assert stats.moved_outside_max == 0.0
    assert stats.deep_before > 0.05 and stats.deep_after == 0.0 and stats.max_depth_after == 0.0
    assert stats.moved == np.count_nonzero(np.any(out != gv, axis=1))


def test_capsule_nothing_inside_and_outside_vertices_untouched():
    bv, bf = capsule()
    tol = -capsule_distance(surface_samples(bv, bf)).min()
    m = trimesh.creation.capsule(height=0.2, radius=0.05, count=[24, 20])
    gv_src, gf = np.asarray(m.vertices), np.asarray(m.faces)
    gv = perturbed_shell(gv_src, gf, capsule_distance, np.random.default_rng(1))
    d0 = capsule_distance(gv)
    assert (d0 < -0.003).sum() > 20
    out, stats = resolve(gv, gf, bv, bf, CFG)
    d1 = capsule_distance(out)
    assert d1.min() > 0
    assert d1.min() >= CFG.margin - tol - 1e-4
    far = d0 > CFG.margin
    assert far.sum() > 20
    np.testing.assert_array_equal(out[far], gv[far])
    assert stats.deep_after == 0.0 and stats.moved_outside_max == 0.0


def test_stats_on_a_hand_counted_garment():
    bv, bf = sphere()
    tol = plane_tolerance(bv, bf)
    dirs, gf = sphere(radius=1.0, subdivisions=2)
    k = np.arange(len(dirs)) % 4
    offset = np.array([-0.005, -0.001, 0.002, 0.010])[k]  # deep, shallow inside, within margin, far
    gv = dirs * (R + offset)[:, None]
    out, s = resolve(gv, gf, bv, bf, CFG)
    n = len(gv)
    assert s.deep_before == pytest.approx(np.sum(k == 0) / n, abs=1e-12)
    assert 0.005 - tol <= s.max_depth_before <= 0.005 + 1e-6
    assert s.moved == np.sum(k < 3)
    assert s.deep_after == 0.0 and s.max_depth_after == 0.0 and s.moved_outside_max == 0.0
    np.testing.assert_array_equal(out[k == 3], gv[k == 3])
    # every moved vertex sits on the margin of the mesh (the projection converged)
    d = MeshScene(bv, bf).signed_distance(out[k < 3])
    assert d.min() >= CFG.margin - 1e-5
    assert penetration(gv, bv, bf, CFG.depth) == pytest.approx((s.deep_before, s.max_depth_before))
    assert penetration(out, bv, bf, CFG.depth) == (0.0, 0.0)
    assert set(s.to_dict()) == {
        "deep_before",
        "deep_after",
        "max_depth_before",
        "max_depth_after",
        "moved",
        "moved_outside_max",
    }
    assert isinstance(s.to_dict()["moved"], int)


def test_smoothing_makes_the_push_out_smoother_and_keeps_the_constraint():
    bv, bf = sphere()
    gv, gf = grid(41, 0.1, 0.09)  # a patch cutting 1 cm into the top of the sphere
    rough = {}
    for passes in (0, 3):
        out, s = resolve(gv, gf, bv, bf, CollisionConfig(smoothing_passes=passes))
        u = out - gv
        moved = np.any(u != 0, axis=1)
        lap = u - one_ring_matrix(gf, len(gv)) @ u
        rough[passes] = np.linalg.norm(lap[moved], axis=1).mean()
        assert s.deep_after == 0.0
        assert MeshScene(bv, bf).signed_distance(out[moved]).min() >= CFG.margin - 1e-5
    assert rough[3] < 0.8 * rough[0]


@pytest.mark.parametrize(("passes", "limit"), [(0, 1.4), (3, 1.3)])
def test_push_out_along_smooth_normals_does_not_tear_at_body_edges(passes, limit):
    # a coarse body (80 triangles, 42° between neighbouring normals) and a fine garment sunk 7 mm
    # into it: face normals would push neighbours across an edge apart (stretch ~2x); the smooth
    # normals keep the displacement field continuous
    bv, bf = sphere(subdivisions=1)
    gv, gf = sphere(radius=0.093, subdivisions=4)
    e = edges(gf)
    out, s = resolve(gv, gf, bv, bf, CollisionConfig(smoothing_passes=passes))
    assert s.deep_after == 0.0
    assert (edge_lengths(out, e) / edge_lengths(gv, e)).max() < limit


def test_a_gap_narrower_than_two_margins_leaves_no_vertex_deeper_than_it_started():
    a_v, a_f = sphere(center=(-R - 0.002, 0, 0), subdivisions=3)
    b_v, b_f = sphere(center=(R + 0.002, 0, 0), subdivisions=3)
    bv, bf = np.concatenate([a_v, b_v]), np.concatenate([a_f, b_f + len(a_v)])
    gv, gf = grid(31, 0.06, 0.0)
    gv = gv[:, [2, 0, 1]]  # a sheet in the 4 mm gap between the spheres, poking into both
    gv[:, 0] += 0.004 * np.sin(300 * gv[:, 1])
    scene = MeshScene(bv, bf)
    d0 = scene.signed_distance(gv)
    assert d0.min() < -0.001
    out, s = resolve(gv, gf, bv, bf, CFG)
    d1 = scene.signed_distance(out)
    assert np.all(d1 >= np.minimum(d0, CFG.margin - 1e-5) - 1e-6)
    assert s.max_depth_after <= s.max_depth_before


def test_outside_a_sharp_edge_counts_as_outside():
    # a 15° wedge: beyond its sharp edge the closest triangle's side says "inside" for about half
    # the points (its neighbour's normal is 165° away); the parity check must overrule it
    h = 0.1 * np.tan(np.deg2rad(7.5))
    pts = np.array([[x, y, z] for (x, y) in [(0, 0), (0.1, h), (0.1, -h)] for z in (-0.05, 0.05)])
    m = trimesh.convex.convex_hull(pts)
    bv, bf = np.asarray(m.vertices), np.asarray(m.faces)
    a, z = np.meshgrid(np.deg2rad(np.linspace(100, 260, 33)), np.linspace(-0.02, 0.02, 9), indexing="ij")
    gv = np.stack([0.01 * np.cos(a).ravel(), 0.01 * np.sin(a).ravel(), z.ravel()], 1)
    a_i, z_i = np.meshgrid(np.arange(32), np.arange(8), indexing="ij")
    q = (a_i * 9 + z_i).ravel()
    gf = np.concatenate([np.stack([q, q + 9, q + 10], 1), np.stack([q, q + 10, q + 1], 1)])
    assert (MeshScene(bv, bf).closest(gv).signed() < 0).sum() > 20  # the naive side is wrong there
    out, s = resolve(gv, gf, bv, bf, CFG)
    np.testing.assert_array_equal(out, gv)
    assert s.moved == 0 and s.deep_before == 0.0
    assert penetration(gv, bv, bf, 0.0) == (0.0, 0.0)


def test_resolve_sequence_matches_resolve_frame_by_frame():
    bv, bf = sphere(subdivisions=3)
    gv0, gf = sphere(subdivisions=3, radius=1.0)
    gv0 = gv0 * (R + 0.002)
    shift = np.array([0.0, 0.006, 0.0])
    body = np.stack([bv + t * shift for t in range(3)])
    frames = np.stack([gv0 + t * shift * 0.5 for t in range(3)])
    calls = []
    out, stats = resolve_sequence(frames, gf, body, bf, CFG, progress=calls.append)
    assert out.shape == frames.shape and len(stats) == 3 and calls == [1, 1, 1]
    assert all(isinstance(s, CollisionStats) for s in stats)
    for t in range(3):
        # the sequence refits one BVH, the frame builds its own: the float32 queries agree to ~µm
        ref, s = resolve(frames[t], gf, body[t], bf, CFG)
        np.testing.assert_allclose(out[t], ref, atol=1e-6)
        assert s.moved == stats[t].moved
        np.testing.assert_allclose(list(s.to_dict().values()), list(stats[t].to_dict().values()), atol=1e-6)
        assert sphere_distance(out[t], center=body[t].mean(0)).min() > 0
    assert stats[2].deep_before > 0


def test_resolve_outfit_shares_the_body_and_matches_one_garment_at_a_time():
    from deepcloth.garment.collision import resolve_outfit

    bv, bf = sphere(subdivisions=3)
    g1, f1 = sphere(subdivisions=3, radius=1.0)
    g2, f2 = sphere(subdivisions=2, radius=1.0)
    shift = np.array([0.0, 0.006, 0.0])
    body = np.stack([bv + t * shift for t in range(3)])
    a = np.stack([g1 * (R + 0.002) + t * shift * 0.5 for t in range(3)])
    b = np.stack([g2 * (R - 0.003) for t in range(3)])
    calls = []
    done = resolve_outfit([(a, f1), (b, f2)], body, bf, CFG, progress=calls.append)
    assert len(done) == 2 and len(calls) == 6
    for (frames, faces), (out, stats) in zip([(a, f1), (b, f2)], done):
        ref, ref_stats = resolve_sequence(frames, faces, body, bf, CFG)
        np.testing.assert_allclose(out, ref, atol=1e-12)
        assert stats == ref_stats


# ------------------------------------------------------------------------------------ volume


def test_shell_is_a_closed_solid_of_area_times_thickness():
    import manifold3d

    gv, gf = grid(11, 0.1, 0.0)
    sv, sf = garment_shell(gv, gf, 0.002)
    m = manifold3d.Manifold(manifold3d.Mesh64(vert_properties=sv, tri_verts=sf.astype(np.uint32)))
    assert m.volume() == pytest.approx(0.1 * 0.1 * 0.002, rel=1e-6)


def test_intersection_volume_of_a_patch_through_the_sphere_and_after_resolve():
    bv, bf = sphere()
    c, h = 0.05, 0.002
    gv, gf = grid(97, 0.24, c)  # covers the sphere's whole cross-section at z = c
    vol = intersection_volume(gv, gf, bv, bf, thickness=h)
    lo, hi = c - h / 2, c + h / 2
    analytic = np.pi * (R * R * (hi - lo) - (hi**3 - lo**3) / 3)
    assert vol == pytest.approx(analytic, rel=0.02)
    out, _ = resolve(gv, gf, bv, bf, CFG)
    assert intersection_volume(out, gf, bv, bf, thickness=h) < 1e-3 * vol


def test_intersection_volume_is_zero_for_a_garment_outside():
    bv, bf = sphere(subdivisions=3)
    gv, gf = grid(11, 0.1, R + 0.01)
    assert intersection_volume(gv, gf, bv, bf) == 0.0


# ------------------------------------------------------------------------------------ bad input


def test_bad_input_raises_input_error():
    bv, bf = sphere(subdivisions=2)
    gv, gf = grid(5, 0.05, 0.0)
    bad = gv.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError):
        resolve(bad, gf, bv, bf)
    with pytest.raises(InputError):
        resolve(gv[:, :2], gf, bv, bf)
    with pytest.raises(InputError):
        resolve(gv, gf + len(gv), bv, bf)
    with pytest.raises(InputError):
        resolve(gv, gf, bv, bf.astype(float))
    with pytest.raises(InputError):
        penetration(gv, np.full_like(bv, np.inf), bf, 0.002)
    with pytest.raises(InputError):
        resolve_sequence(np.stack([gv, gv]), gf, np.stack([bv]), bf)
    with pytest.raises(InputError):
        resolve_sequence(np.stack([gv, gv]), gf, np.stack([bv, bv])[:, :, :2], bf)
    with pytest.raises(InputError):
        resolve_sequence(np.stack([gv, bad]), gf, np.stack([bv, bv]), bf)
    with pytest.raises(InputError):
        intersection_volume(gv, gf, bv, bf, thickness=0.0)
    with pytest.raises(InputError, match="more than two triangles"):
        fin = np.array([[0, 1, 2], [0, 1, 3], [1, 0, 4]])
        intersection_volume(np.random.default_rng(0).random((5, 3)), fin, bv, bf)
    with pytest.raises(InputError, match="2-manifold"):
        intersection_volume(gv, gf, bv, bf[:-1])  # the body is not closed


@pytest.mark.parametrize(
    "kw",
    [{"margin": 0.0}, {"depth": -1.0}, {"smoothing_passes": -1}, {"smoothing_passes": 1.5}, {"smoothing_weight": 2.0}],
)
def test_bad_config_raises_config_error(kw):
    with pytest.raises(ConfigError):
        CollisionConfig(**kw)
