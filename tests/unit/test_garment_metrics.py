"""The representation's measures on shapes whose answers are known by hand: flat grids, a fold
bridged by one flat sheet, a cut, a long triangle, and the cylinder round trip."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from deepcloth.errors import InputError
from deepcloth.garment import maps_to_mesh, tpose_maps
from deepcloth.garment.layout import BodyAtlasLayout, texel_spacing
from deepcloth.garment.metrics import (
    bridging_faces,
    bridging_triangles,
    longest_edge_mm,
    roundtrip_error,
    sample_spacing_at,
    seam_tears,
    spurious_boundary_edges,
    spurious_edges,
    surface_error,
    texel_spacing_at,
    triangle_max_distance,
)
from deepcloth.garment.procedural_simple import CylinderBody, cylinder_shell

H = 0.01  # grid spacing (m)


def grid(nx: int = 20, ny: int = 20, h: float = H, z: float = 0.0, x0: float = 0.0, skip=()):
    """A flat (nx x ny)-quad grid at height ``z``; quads (i, j) in ``skip`` left out."""
    xs, ys = x0 + h * np.arange(nx + 1), h * np.arange(ny + 1)
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([xx, yy, np.full_like(xx, z)], -1).reshape(-1, 3)
    f = []
    for i in range(nx):
        for j in range(ny):
            if (i, j) in skip:
                continue
            a, b, c, d = i * (ny + 1) + j, (i + 1) * (ny + 1) + j, (i + 1) * (ny + 1) + j + 1, i * (ny + 1) + j + 1
            f += [[a, b, c], [a, c, d]]
    return trimesh.Trimesh(v, np.asarray(f, dtype=np.int64), process=False)


def err(a, b, **kw):
    return surface_error(a.vertices, a.faces, b.vertices, b.faces, **kw)


def test_a_surface_against_itself_is_zero():
    g = grid()
    e = err(g, g)
    assert e["surface_max"] < 1e-3  # mm (embree's float32)
    assert e["area_off_5mm"] == 0.0


def test_a_shifted_sheet_is_three_mm_off_both_ways():
    a, b = grid(), grid(z=0.003)
    e = err(a, b)
    for d in ("to_rec", "to_orig", "surface"):
        assert e[f"{d}_mean"] == pytest.approx(3.0, abs=1e-3)
        assert e[f"{d}_p99"] == pytest.approx(3.0, abs=1e-3)
        assert e[f"{d}_max"] == pytest.approx(3.0, abs=1e-3)
    assert e["area_off_5mm"] == 0.0
    assert err(a, grid(z=0.006))["area_off_5mm"] == 1.0


def test_area_off_counts_the_displaced_half_by_area():
    # original: the square [0, 0.2]^2; reconstruction: its left half in place, its right half 1 cm up.
    # reconstruction -> original: the right half (50 % of the area) is 10 mm off.
    # original -> reconstruction: a point at x > 0.1 is min(x - 0.1, 10 mm) from it: > 5 mm for
    # x > 0.105, i.e. 47.5 % of the area.
    a = grid()
    left, right = grid(nx=10), grid(nx=10, x0=0.1, z=0.01)
    rec = trimesh.util.concatenate([left, right])
    e = err(a, rec)
    assert e["to_orig_area_off_5mm"] == pytest.approx(0.5, abs=0.01)
    assert e["to_rec_area_off_5mm"] == pytest.approx(0.475, abs=0.01)
    assert e["area_off_5mm"] == pytest.approx(0.4875, abs=0.01)
    assert e["to_orig_max"] == pytest.approx(10.0, abs=1e-3)
    assert err(a, rec, off_mm=12.0)["area_off_12mm"] == 0.0


def test_a_sheet_bridging_a_fold_is_seen_by_samples_not_by_vertices():
    # original: a V-shaped valley z = |x|, x in [-w, w]; reconstruction: the flat sheet z = w joining
    # its two rims. Every reconstruction vertex lies on the original, yet the sheet's point at x
    # lies (w - |x|) / sqrt(2) from the valley: mean w / (2 sqrt(2)), max w / sqrt(2).
    w, n = 0.05, 50
    x = np.linspace(-w, w, 2 * n + 1)
    y = np.linspace(0.0, 0.1, 11)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    v = np.stack([xx, yy, np.abs(xx)], -1).reshape(-1, 3)
    ny = len(y)
    f = []
    for i in range(len(x) - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            f += [[a, b, c], [a, c, d]]
    valley = trimesh.Trimesh(v, np.asarray(f), process=False)
    sheet = trimesh.Trimesh(
        np.array([[-w, 0, w], [w, 0, w], [w, 0.1, w], [-w, 0.1, w]]), np.array([[0, 1, 2], [0, 2, 3]]), process=False
    )
    assert roundtrip_error(valley, sheet)["to_orig_mean"] < 1e-3  # the vertex-based measure is blind
    e = err(valley, sheet)
    assert e["to_orig_mean"] == pytest.approx(1000 * w / (2 * np.sqrt(2)), rel=0.02)
    assert e["to_orig_max"] == pytest.approx(1000 * w / np.sqrt(2), rel=0.01)
    assert longest_edge_mm(sheet) == pytest.approx(1000 * np.hypot(2 * w, 0.1))
    # each sheet triangle reaches the valley's deepest line (x = 0) along its diagonal
    assert triangle_max_distance(valley, sheet) == pytest.approx(2 * [w / np.sqrt(2)], rel=0.01)
    assert triangle_max_distance(valley, valley, np.arange(5)).max() < 1e-6


def test_a_cut_gives_spurious_boundary_edges_the_own_boundary_none():
    g = grid()
    assert spurious_boundary_edges(g, g, 2 * H) == 0
    # a slit of 10 quads (row 10, columns 5..14) far from the border: a hole of 2 * 10 + 2 edges
    slit = grid(skip={(i, 10) for i in range(5, 15)})
    assert spurious_boundary_edges(g, slit, 2 * H) == 22
    assert seam_tears(g, slit, 2 * H) == 22
    # a cut from the left border (columns 0..9): 10 + 10 + 1 new boundary edges, of which the two
    # touching the border (all of them within 1.5 spacings of it) lie along the garment's edge
    cut = grid(skip={(i, 10) for i in range(10)})
    assert spurious_boundary_edges(g, cut, 1.5 * H) == 19
    seg = spurious_edges(g, cut, 1.5 * H)
    assert seg.shape == (19, 2, 3) and seg[..., 0].max() == pytest.approx(10 * H)


def test_spurious_tolerance_per_vertex_takes_the_larger_end():
    # the slit lies 5 to 9 spacings inside the grid; a tolerance of 20 spacings at the vertices
    # with x < 0.1 spares every slit edge touching one of them, the right half stays spurious
    g = grid()
    slit = grid(skip={(i, 10) for i in range(5, 15)})
    tol = np.where(slit.vertices[:, 0] < 0.1, 0.2, 2 * H)
    assert spurious_boundary_edges(slit, slit, tol) == 0
    left = spurious_edges(g, slit, tol)
    assert 0 < len(left) < 22 and (left[..., 0].min(1) >= 0.1 - 1e-9).all()
    with pytest.raises(InputError):
        spurious_edges(g, slit, np.ones(3))


def test_sample_spacing_is_the_distance_between_neighbouring_samples():
    # samples 1 cm apart across, 3 cm apart down, on one island; a second island beside them
    r = 16
    ii, jj = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
    pts = np.stack([0.03 * ii, 0.01 * jj, np.zeros_like(ii, dtype=float)], -1).astype(float)
    island = np.where(jj < 8, 0, 1)
    pts[:, 8:] += [0.0, 1.0, 0.0]  # far away in 3D: not a neighbour
    pts[0, 0] = np.nan  # an unmasked texel
    uv = np.array([[(4 + 0.5) / r, 1 - (5 + 0.5) / r]])  # texel (row 5, column 4)
    assert sample_spacing_at(pts, island, uv)[0] == pytest.approx(0.03)
    with pytest.raises(InputError):
        sample_spacing_at(np.full((r, r, 3), np.nan), island, uv)


def test_a_closed_original_makes_every_boundary_edge_spurious():
    closed = trimesh.creation.icosphere(2)
    open_ = trimesh.Trimesh(closed.vertices, closed.faces[1:], process=False)
    assert spurious_boundary_edges(closed, open_, 0.01) == 3


def test_a_long_triangle_is_counted_as_bridging():
    g = grid()
    assert bridging_triangles(g, H) == 0  # the grid's diagonal is 1.41 spacings
    v = np.vstack([g.vertices, [[0.1, 0.25, 0.0]]])  # 5 spacings above the top edge
    top = 20  # vertex (0, 20): x = 0, y = 0.2
    f = np.vstack([g.faces, [[top, top + 21 * 10, len(v) - 1]]])
    bridged = trimesh.Trimesh(v, f, process=False)
    mask = bridging_faces(bridged, H)
    assert mask.sum() == 1 and mask[-1]
    assert bridging_triangles(bridged, H, k=12) == 0
    assert longest_edge_mm(bridged) == pytest.approx(1000 * np.hypot(0.1, 0.05))
    with pytest.raises(InputError):
        bridging_triangles(bridged, 0.0)


def test_local_texel_size_follows_the_atlas_scale():
    # the cylinder body's side island spans 0.9 x 0.65 of the image for 2 pi r x 1 m: a texel is
    # 2 pi 0.15 / (0.9 R) around and 1 / (0.65 R) high; the cap islands are smaller in UV
    body = CylinderBody(radius=0.15, height=1.0, segments=96, rings=48)
    lay = BodyAtlasLayout(body)
    s = texel_spacing_at(lay, body.tpose_vertices(), 64, np.array([[0.5, 0.6]]))
    assert s[0] == pytest.approx(max(2 * np.pi * 0.15 / (0.9 * 64), 1 / (0.65 * 64)), rel=0.05)


def test_an_empty_surface_is_refused():
    g = grid()
    with pytest.raises(InputError):
        surface_error(g.vertices, g.faces, g.vertices, np.zeros((0, 3), dtype=np.int64))


def test_the_cylinder_round_trip_is_whole_and_close():
    body = CylinderBody(radius=0.15, height=1.0, segments=96, rings=48)
    shell = cylinder_shell(0.17, -0.2, 0.3)
    rec = maps_to_mesh(tpose_maps(shell, body, resolution=64), body)
    h = texel_spacing(BodyAtlasLayout(body), body.tpose_vertices(), 64)
    assert spurious_boundary_edges(shell, rec, 2 * h) == 0
    assert bridging_triangles(rec, h) == 0
    e = err(shell, rec, n=20_000)
    assert e["to_orig_p99"] < 1.0 and e["surface_mean"] < 0.5 * 1000 * h
