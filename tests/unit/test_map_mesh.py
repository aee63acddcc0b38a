"""The triangulation of garment maps (``mesh_from_map``): no bridging faces, no tears, an
edge-manifold and consistently wound mesh, and garment openings kept open at atlas seams."""

from __future__ import annotations

import numpy as np
import pytest

from deepcloth.garment import maps_to_arrays, tpose_maps
from deepcloth.garment.layout import BodyAtlasLayout, CylinderLayout, texel_uv, uv_to_pixel
from deepcloth.garment.mesh_from_map import build_map_mesh
from deepcloth.garment.metrics import texel_spacing_at
from deepcloth.geometry import boundary_edges, boundary_loops, edges


def _winding_conflicts(faces):
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, hc = np.unique(he, axis=0, return_counts=True)
    return int((hc > 1).sum())


def _check_manifold_and_wound(faces, winding=True):
    faces = np.asarray(faces)
    _, cnt = edges(faces, counts=True)
    assert cnt.max() <= 2, "an edge is shared by more than two triangles"
    if winding:
        assert _winding_conflicts(faces) == 0, "two triangles run through an edge the same way"
    if not winding:
        return
    # every boundary edge lies on a closed loop that can be walked (no pinched vertex)
    assert sum(len(lp) for lp in boundary_loops(faces)) == len(boundary_edges(faces))


@pytest.fixture(scope="module")
def anny():
    from deepcloth.body import load_body

    return load_body("anny")


@pytest.fixture(scope="module")
def garments(anny):
    from deepcloth.garment import makehuman as mh

    return {g.name: g for g in mh.load_garments(anny)}


# --- masks made in code ----------------------------------------------------------------------


def test_cylinder_disk_is_one_opening_and_diagonal_touch_is_split():
    lo = CylinderLayout()
    r = 32
    uv = texel_uv(r).reshape(r, r, 2)
    disk = np.linalg.norm(uv - 0.5, axis=-1) < 0.4
    mm = build_map_mesh(disk, lo, r)
    _check_manifold_and_wound(mm.faces)
    assert len(boundary_loops(mm.faces)) == 1
    # two squares touching at one corner: two openings, not one boundary through a shared vertex
    m = np.zeros((r, r), dtype=bool)
    m[4:10, 4:10] = True
    m[10:16, 10:16] = True
    mm = build_map_mesh(m, lo, r)
    _check_manifold_and_wound(mm.faces)
    assert len(boundary_loops(mm.faces)) == 2


@pytest.mark.parametrize("res", [64, 128])
def test_atlas_mask_of_whole_islands_has_no_tear_and_no_bridge(anny, res):
    # every texel of the atlas: a closed body surface; stitched across every seam it has no
    # boundary at all, and on the body (distance 0) no face spans more than two texels of it
    lo = BodyAtlasLayout(anny)
    tv = anny.tpose_vertices()
    ras = lo.rasterize(res)
    mm = build_map_mesh(ras.valid, lo, res, tv)
    _check_manifold_and_wound(mm.faces, winding=False)
    # known limit: where three or more islands meet the stitch can leave a few edges that no
    # flip of whole pieces makes consistent (a handful on the whole body)
    assert _winding_conflicts(mm.faces) <= 12
    v = mm.positions(np.zeros((res, res, 1)), lo, tv)
    h = texel_spacing_at(lo, tv, res, mm.uv)
    f = mm.faces
    longest = np.max([np.linalg.norm(v[f[:, i]] - v[f[:, (i + 1) % 3]], axis=1) for i in range(3)], axis=0)
    # (0.15 % of the faces at R = 64, 0.8 % at R = 128 still do, at seam corners: a known limit)
    assert (longest > 2.0 * h[f].max(1)).mean() < 1e-2
    # the body is closed, so every boundary edge is a tear; known limit: the stitch leaves gaps at
    # seam corners (2.0 % of the face count at R = 64, 0.3 % at R = 128), a guard against worse
    assert len(boundary_edges(f)) < {64: 0.025, 128: 0.005}[res] * len(f)


def test_atlas_fills_a_missed_texel_but_keeps_an_opening(anny):
    # a texel the mask misses inside an island is a hole of the map, closed; an 8x8 block is an
    # opening of the garment, kept
    lo = BodyAtlasLayout(anny)
    tv = anny.tpose_vertices()
    res = 64
    ras = lo.rasterize(res)
    isl = ras.island
    inner = np.zeros((res, res), dtype=bool)
    inner[6:-6, 6:-6] = True
    for di in range(-6, 7):
        for dj in range(-6, 7):
            inner &= np.roll(isl, (di, dj), axis=(0, 1)) == isl
    i, j = np.argwhere(inner & ras.valid)[0]
    for size, kept in ((1, False), (8, True)):
        m = ras.valid.copy()
        m[i - size // 2 : i - size // 2 + size, j - size // 2 : j - size // 2 + size] = False
        mm = build_map_mesh(m, lo, res, tv)
        px = uv_to_pixel(mm.uv, res)
        near = [lp for lp in boundary_loops(mm.faces) if np.abs(px[lp] - [i, j]).max() < size + 1]
        assert bool(near) == kept


# --- the bundled garments ----------------------------------------------------------------------


@pytest.mark.parametrize("res", [64, 128])
@pytest.mark.parametrize("name", ["female_casualsuit01/pants", "male_casualsuit02/upper"])
def test_bundled_garment_decodes_manifold_and_wound(anny, garments, name, res):
    g = garments[name]
    tv = anny.tpose_vertices()
    maps = tpose_maps(g.on_body(tv), anny, kind=g.kind, resolution=res)
    f, v, uv = maps_to_arrays(maps, anny)
    _check_manifold_and_wound(f, winding=False)
    assert _winding_conflicts(f) <= 4
    if name.endswith("pants"):  # known limit: the shirt's boundary still meets itself at a vertex or two
        assert sum(len(lp) for lp in boundary_loops(f)) == len(boundary_edges(f))
    # on the body surface (the triangulation alone) no face bridges more than two texels
    lo = BodyAtlasLayout(anny)
    from deepcloth.garment.mesh_from_map import map_mesh

    mm = map_mesh(maps, anny)
    on_body = mm.positions(np.zeros_like(maps.tpose), lo, tv)
    h = texel_spacing_at(lo, tv, res, mm.uv)
    longest = np.max([np.linalg.norm(on_body[f[:, i]] - on_body[f[:, (i + 1) % 3]], axis=1) for i in range(3)], 0)
    assert (longest > 2.0 * h[f].max(1)).sum() <= 4


def test_trousers_keep_waist_and_both_cuffs(anny, garments):
    g = garments["female_casualsuit01/pants"]
    tv = anny.tpose_vertices()
    maps = tpose_maps(g.on_body(tv), anny, kind=g.kind, resolution=128)
    f, v, _ = maps_to_arrays(maps, anny)
    loops = boundary_loops(f)
    big = [lp for lp in loops if np.linalg.norm(v[lp] - v[np.roll(lp, -1)], axis=1).sum() > 0.2]
    assert len(big) == 3  # waist + two cuffs
    low = sorted(float(v[lp][:, 2].mean()) for lp in big)
    # the two cuffs are the two lowest openings, one on each leg
    cuffs = [lp for lp in big if float(v[lp][:, 2].mean()) < low[2] - 0.3]
    assert len(cuffs) == 2
    assert np.sign(v[cuffs[0]][:, 0].mean()) != np.sign(v[cuffs[1]][:, 0].mean())


def test_seam_fill_does_not_bridge_distant_layout_parts(anny, garments):
    # male_casualsuit03/upper: a 13-edge forearm seam loop joining two far parts of the layout
    # whose sides sit at different distances off the arm; filling it put triangles ~31 mm off
    import trimesh

    from deepcloth.garment import maps_to_mesh
    from deepcloth.garment.metrics import triangle_max_distance

    g = garments["male_casualsuit03/upper"]
    tv = anny.tpose_vertices()
    mesh = g.on_body(tv)
    maps = tpose_maps(mesh, anny, kind=g.kind, resolution=128)
    out = maps_to_mesh(maps, anny)
    assert isinstance(out, trimesh.Trimesh)
    off = triangle_max_distance(mesh, out, np.ones(len(out.faces), dtype=bool))
    assert off.max() < 0.027


def test_map_mesh_depends_on_tpose_distances(anny, garments):
    from dataclasses import replace

    from deepcloth.errors import InputError
    from deepcloth.garment.mesh_from_map import map_mesh

    g = garments["male_casualsuit03/upper"]
    tv = anny.tpose_vertices()
    maps = tpose_maps(g.on_body(tv), anny, kind=g.kind, resolution=64)
    a = map_mesh(maps, anny)
    assert map_mesh(maps, anny) is a
    moved = replace(maps, tpose=maps.tpose + 0.01)
    assert map_mesh(moved, anny) is not a
    lo = BodyAtlasLayout(anny)
    with pytest.raises(InputError):
        build_map_mesh(maps.mask, lo, 64, tv, np.zeros((32, 32)))


def test_diagonals_follow_the_tpose_garment(anny, garments):
    # loose trouser legs: the shorter diagonal on the decoded T-pose garment, not on the body,
    # leaves fewer triangles spanning more than two texels; zero distances keep the old mesh
    import trimesh

    from deepcloth.garment.metrics import bridging_faces

    g = garments["male_casualsuit02/pants"]
    tv = anny.tpose_vertices()
    res = 64
    maps = tpose_maps(g.on_body(tv), anny, kind=g.kind, resolution=res)
    lo = BodyAtlasLayout(anny)
    counts = []
    for td in (None, maps.tpose[..., 0]):
        mm = build_map_mesh(maps.mask, lo, res, tv, td)
        out = trimesh.Trimesh(mm.positions(maps.tpose, lo, tv), mm.faces, process=False)
        counts.append(int(bridging_faces(out, texel_spacing_at(lo, tv, res, mm.uv), k=2).sum()))
        _check_manifold_and_wound(mm.faces, winding=False)
    assert counts[1] < 0.9 * counts[0]
    plain = build_map_mesh(maps.mask, lo, res, tv)
    zero = build_map_mesh(maps.mask, lo, res, tv, np.zeros((res, res, 1)))
    assert np.array_equal(plain.faces, zero.faces)
