"""deepcloth.geometry: the deforming scene's closest points and pseudonormal signs against open3d's
scene, and vertex normals computed at a few vertices against the whole mesh's."""

import numpy as np
import trimesh

from deepcloth.geometry import DeformingScene, MeshScene, vertex_normals


def _box_with_sphere():
    """A closed, non-convex mesh with sharp edges and corners: a box with a sphere sticking out."""
    box = trimesh.creation.box(extents=(0.3, 0.2, 0.1))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    ball.apply_translation((0.15, 0.0, 0.05))
    m = box.union(ball, engine="manifold")
    assert m.is_watertight
    return np.asarray(m.vertices), np.asarray(m.faces)


def _points(rng, n=4000):
    return rng.uniform((-0.3, -0.25, -0.2), (0.35, 0.25, 0.25), size=(n, 3))


def test_closest_and_side_match_open3d_on_a_closed_mesh():
    v, f = _box_with_sphere()
    q = _points(np.random.default_rng(0))
    c, d = DeformingScene(f, v).closest_signed(q)
    ref = MeshScene(v, f)
    rc = ref.closest(q)
    np.testing.assert_allclose(c.distance, rc.distance, atol=1e-6)
    inside = ref.inside(q)
    clear = rc.distance > 1e-4  # parity is unreliable on the surface itself
    assert clear.sum() > 3500
    np.testing.assert_array_equal(d[clear] < 0, inside[clear])
    np.testing.assert_allclose(np.abs(d), c.distance)


def test_trusted_sides_agree_with_the_pseudonormals():
    v, f = _box_with_sphere()
    q = _points(np.random.default_rng(1))
    s = DeformingScene(f, v)
    _, exact = s.closest_signed(q)
    _, fast = s.closest_signed(q, trust_above=0.004)
    np.testing.assert_array_equal(exact, fast)


def test_refit_after_update_matches_a_fresh_build():
    v, f = _box_with_sphere()
    rng = np.random.default_rng(2)
    q = _points(rng, 1000)
    s = DeformingScene(f, v)
    for k in range(3):
        moved = v * (1.0 + 0.1 * k) + np.array([0.02 * k, -0.01 * k, 0.0])
        c, d = s.update(moved).closest_signed(q)
        c2, d2 = DeformingScene(f, moved).closest_signed(q)
        np.testing.assert_allclose(d, d2, atol=1e-6)
        np.testing.assert_allclose(c.point, c2.point, atol=1e-6)


def test_beyond_a_sharp_edge_and_midway_between_two_surfaces_is_outside():
    # a 15° wedge: beyond its sharp edge the closest triangle's own side says "inside"
    h = 0.1 * np.tan(np.deg2rad(7.5))
    pts = np.array([[x, y, z] for (x, y) in [(0, 0), (0.1, h), (0.1, -h)] for z in (-0.05, 0.05)])
    w = trimesh.convex.convex_hull(pts)
    a = np.deg2rad(np.linspace(100, 260, 33))
    q = np.stack([0.01 * np.cos(a), 0.01 * np.sin(a), np.zeros_like(a)], 1)
    c, d = DeformingScene(np.asarray(w.faces), np.asarray(w.vertices)).closest_signed(q)
    assert (c.side < 0).sum() > 5 and (d > 0).all()
    # two spheres 4 mm apart: the point midway is equally close to both (warp's own signed query
    # sums both surfaces' normals there and reads it as inside)
    s1 = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    v = np.concatenate([np.asarray(s1.vertices) - (0.102, 0, 0), np.asarray(s1.vertices) + (0.102, 0, 0)])
    f = np.concatenate([np.asarray(s1.faces), np.asarray(s1.faces) + len(s1.vertices)])
    _, d = DeformingScene(f, v).closest_signed(np.zeros((1, 3)))
    assert d[0] > 0.0019


def test_vertex_normals_at_some_vertices_equal_the_whole_meshs():
    v, f = _box_with_sphere()
    batch = np.stack([v, v * 1.1, v[:, [1, 0, 2]]])
    full = vertex_normals(batch, f)
    at = np.array([[0, 5], [len(v) - 1, 5], [17, 3]])
    part = vertex_normals(batch, f, at=at)
    assert part.shape == (3, 3, 2, 3)
    np.testing.assert_array_equal(part, full[:, at])
    np.testing.assert_array_equal(vertex_normals(v, f, at=at[0]), vertex_normals(v, f)[at[0]])
