"""The garment representation on analytic cases with known answers (a cylinder 'body')."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from deepcloth.errors import ConfigError, InputError, ModelError
from deepcloth.garment import (
    DEFAULT_REPRESENTATION,
    GarmentType,
    bidistance,
    load_maps,
    maps_to_arrays,
    maps_to_mesh,
    mask_from_field,
    save_maps,
    shift_maps,
    tpose_maps,
)
from deepcloth.garment.layout import BodyAtlasLayout, CylinderLayout, rasterize_atlas, texel_uv
from deepcloth.garment.metrics import roundtrip_error, seam_tears
from deepcloth.garment.procedural_simple import CylinderBody, _rodrigues, cylinder_shell, tube_faces
from deepcloth.geometry import boundary_edges, closest_points


@pytest.fixture(scope="module")
def body():
    return CylinderBody(radius=0.15, height=1.0, segments=96, rings=48)


@pytest.fixture(scope="module")
def shell():
    return cylinder_shell(0.17, -0.2, 0.3)


# --- layout ------------------------------------------------------------------------------------


def test_raster_covers_triangles_and_barycentrics_reproduce_uv(body):
    ras = BodyAtlasLayout(body).rasterize(128)
    sel = ras.valid
    uv = texel_uv(128)[sel]
    rec = np.einsum("nkc,nk->nc", body.face_uvs[ras.face[sel]], ras.bary[sel])
    assert np.abs(rec - uv).max() < 1e-9
    # side island: u in [0.05, 0.95], v in [0.3, 0.95] -> about 0.585 of the image
    assert abs(sel.mean() - (0.9 * 0.65 + 2 * np.pi * 0.01)) < 0.02
    assert len(np.unique(ras.island[sel])) == 3


def test_gutter_points_lie_on_island_borders(body):
    ras = BodyAtlasLayout(body).rasterize(64)
    assert len(ras.gutter_texel) > 0
    assert (np.isclose(ras.gutter_bary, 0.0).sum(1) >= 1).all()
    uv = np.einsum("nkc,nk->nc", body.face_uvs[ras.gutter_face], ras.gutter_bary)
    px = texel_uv(64).reshape(-1, 2)[ras.gutter_texel]
    assert np.linalg.norm(uv - px, axis=1).max() < 1.5 / 64


def test_body_surface_maps_are_the_cylinder(body):
    from deepcloth.garment import body_surface_maps

    pos, nrm, valid = body_surface_maps(BodyAtlasLayout(body), body.tpose_vertices(), 64)
    side = valid & (BodyAtlasLayout(body).rasterize(64).island == BodyAtlasLayout(body).rasterize(64).island[32, 32])
    assert np.allclose(np.hypot(pos[side][:, 0], pos[side][:, 1]), 0.15, atol=2e-3)
    mid = side & (np.abs(pos[..., 2]) < 0.45)  # away from the rims, whose normals lean to the caps
    assert np.allclose(nrm[mid][:, 2], 0.0, atol=1e-6) and np.allclose(np.linalg.norm(nrm[valid], axis=1), 1.0)
    assert (pos[~valid] == 0).all()


def test_bad_resolution_and_uvs_raise(body):
    with pytest.raises(ConfigError):
        BodyAtlasLayout(body).rasterize(8)
    with pytest.raises(ModelError):
        rasterize_atlas(body.faces, body.face_uvs[:-1], 64)


# --- encoding ----------------------------------------------------------------------------------


def test_cylindrical_shell_has_known_distance_and_mask(body, shell):
    maps = tpose_maps(shell, body, kind=GarmentType.UPPER, resolution=128)
    d = maps.distance[maps.mask]
    assert np.abs(d - 0.02).max() < 5e-4  # shell 2 cm outside the 0.15 m cylinder (polygon sag)
    # known mask: the side-island texels whose body point lies between the shell's heights
    lay = BodyAtlasLayout(body)
    ras = lay.rasterize(128)
    pts, _ = lay.surface(body.tpose_vertices(), ras.face[ras.valid], ras.bary[ras.valid])
    expect = np.zeros((128, 128), dtype=bool)
    z = pts[:, 2]
    expect[ras.valid] = (z > -0.2) & (z < 0.3) & (ras.island[ras.valid] == ras.island[64, 64])
    assert (maps.mask & ~expect).sum() == 0
    # only the texel rows at the two hems may differ (a texel is 1/(0.65*128) m high)
    assert (expect & ~maps.mask).sum() <= 2 * 0.9 * 128 + 4
    assert maps.correspondence.vertex_reached.all()


def test_cylinder_band_roundtrip_is_stitched_and_accurate(body, shell):
    maps = tpose_maps(shell, body, resolution=128)
    rec = maps_to_mesh(maps, body)
    # a tube: one component, Euler characteristic 0, boundary only at the two hems
    assert rec.euler_number == 0
    assert seam_tears(shell, rec, 0.02, rec.vertex_attributes["seam"] > 0) == 0
    assert seam_tears(shell, rec, 0.02) == 0
    # every texel vertex lies on the shell; the hem vertices lie past the last texel row, within
    # the half texel the strip adds (a texel is 1/(0.65*128) m = 12 mm high)
    hem = rec.vertex_attributes["hem"] > 0
    assert hem.any() and not hem[rec.vertex_attributes["seam"] > 0].any()
    d = closest_points(shell.vertices, shell.faces, rec.vertices).distance
    assert np.percentile(d[~hem], 99) < 1e-4
    assert d[hem].max() < 0.5 * 0.012 + 1e-3
    err = roundtrip_error(shell, rec)
    assert err["mean"] < 0.5


def test_hem_strip_brings_the_edge_to_the_true_hem(body):
    """The mask ends at the last texel whose ray meets the garment; the true hem lies on average
    half a texel beyond it. The strip carries the edge there: over hems at four phases of the texel
    grid (quarter texels apart), the rim of the reconstruction lies about half as far from the true
    hems as the grid's last texels, and never much more than half a texel past them."""
    from deepcloth.garment.mesh_from_map import build_map_mesh

    lay = BodyAtlasLayout(body)
    tv = body.tpose_vertices()
    texel = 1.0 / (0.65 * 128)
    gaps = {0.0: [], 0.5: []}
    for k in range(4):
        lo_z, hi_z = -0.2 + k * texel / 4, 0.3 + k * texel / 4
        maps = tpose_maps(cylinder_shell(0.17, lo_z, hi_z), body, resolution=128)
        for step in gaps:
            mm = build_map_mesh(maps.mask, lay, 128, tv, maps.tpose[..., 0], hem_step=step)
            v = mm.positions(maps.tpose, lay, tv)
            rim = np.unique(boundary_edges(mm.faces))
            rim = rim[~mm.seam_vertex[rim]]  # the seam's own end points stay where they are
            if step > 0:
                rim = rim[mm.hem_vertex[rim]]
            gaps[step].append(np.minimum(np.abs(v[rim, 2] - lo_z), np.abs(v[rim, 2] - hi_z)))
            if step == 0.0:
                assert not mm.hem_vertex.any()
                grid_faces, grid_rim = len(mm.faces), len(rim)
            else:
                # every rim vertex of the grid off the seam got its hem vertex, two triangles per hem edge
                assert mm.hem_vertex.sum() == grid_rim == len(rim)
                assert len(mm.faces) > grid_faces
    without, with_strip = np.concatenate(gaps[0.0]), np.concatenate(gaps[0.5])
    assert with_strip.mean() < 0.6 * without.mean()
    assert with_strip.max() <= 0.65 * texel


def test_seam_stitching_adds_no_boundary_edges(body):
    # a closed band all around: without stitching the seam column would add two boundary rows
    full = cylinder_shell(0.17, -0.45, 0.45)
    maps = tpose_maps(full, body, resolution=64)
    rec = maps_to_mesh(maps, body)
    assert seam_tears(full, rec, 0.03, rec.vertex_attributes["seam"] > 0) == 0
    # the boundary is two rings of about one edge per texel column of the seamed island
    assert len(boundary_edges(rec.faces)) <= 2 * (0.9 * 64 + 4)


def test_correspondence_is_fixed_across_poses(body, shell):
    maps = tpose_maps(shell, body, resolution=64)
    faces0, v0, uv0 = maps_to_arrays(maps, body)
    poses = np.array([[[0.3, -0.5, 0.8]], [[1.2, 0.1, 0.0]]])
    trans = np.array([[0.1, 0.2, -0.3], [0.0, -0.5, 1.0]])
    posed = np.stack([np.asarray(shell.vertices) @ _rodrigues(p[0]).T + t for p, t in zip(poses, trans)])
    shifts = np.stack(
        [shift_maps(maps, g, body, p, None, t, garment_faces=shell.faces) for g, p, t in zip(posed, poses, trans)]
    )
    # in the body's local frame a rigidly moved shell has the same shift everywhere: (0, 0, 2 cm)
    s = shifts[:, maps.mask]
    assert np.abs(s - np.array([0, 0, 0.02])).max() < 5e-4
    # one triangulation for all frames; vertex i follows the rigid motion
    f1, v1, uv1 = maps_to_arrays(maps, body, pose=poses, translation=trans, shift=shifts)
    assert np.array_equal(f1, faces0) and np.array_equal(uv1, uv0)
    for k in range(2):
        expect = v0 @ _rodrigues(poses[k, 0]).T + trans[k]
        assert np.abs(v1[k] - expect).max() < 1e-3


def test_vertex_uv_is_the_sub_vertex(body, shell):
    maps = tpose_maps(shell, body, resolution=64)
    lay = BodyAtlasLayout(body)
    uv = lay.point_uv(maps.correspondence.vertex_body_face, maps.correspondence.vertex_body_bary)
    assert np.allclose(uv, maps.correspondence.vertex_uv)
    p, fr = lay.surface(
        body.tpose_vertices(), maps.correspondence.vertex_body_face, maps.correspondence.vertex_body_bary
    )
    off = np.asarray(shell.vertices) - p
    assert np.abs(np.linalg.norm(off, axis=1) - 0.02).max() < 5e-4


def test_unreached_vertices_fall_back_to_nearest_point(body):
    # a wide cuff that runs past the cylinder's top: no body normal ray reaches its upper part
    cuff = cylinder_shell(0.3, 0.2, 0.65, segments=96, rings=18)
    maps = tpose_maps(cuff, body, resolution=64, max_distance=0.2)
    z = np.asarray(cuff.vertices)[:, 2]
    assert not maps.correspondence.vertex_reached[z > 0.51].any()
    assert maps.correspondence.vertex_reached[z < 0.45].all()
    # the fallback: the nearest body point (the rim of the top) for the unreached ones
    lay = BodyAtlasLayout(body)
    p, _ = lay.surface(
        body.tpose_vertices(), maps.correspondence.vertex_body_face, maps.correspondence.vertex_body_bary
    )
    top = z > 0.51
    assert np.allclose(p[top, 2], 0.5, atol=1e-6) and np.allclose(np.hypot(p[top, 0], p[top, 1]), 0.15, atol=1e-3)
    # what it costs: the map holds only what the rays reach (here up to the rim's tilted rays)
    rec = maps_to_mesh(maps, body)
    d = np.abs(trimesh.proximity.closest_point(rec, np.asarray(cuff.vertices))[1])
    assert d[z > 0.64].min() > 0.02 and d[(z > 0.25) & (z < 0.45)].max() < 2e-3


def test_save_load_roundtrip(tmp_path, body, shell):
    maps = tpose_maps(shell, body, resolution=64)
    p = tmp_path / "m.npz"
    save_maps(maps, p)
    with np.load(p, allow_pickle=False) as z:
        assert "mask" in z.files
    back = load_maps(p)
    assert np.array_equal(back.mask, maps.mask) and np.allclose(back.tpose, maps.tpose)
    assert back.garment_type == maps.garment_type and back.resolution == 64
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError):
        load_maps(tmp_path / "bad.npz")


def test_empty_garment_and_bad_inputs_raise(body, shell):
    far = cylinder_shell(0.6, -0.2, 0.3, segments=24, rings=2)
    maps = tpose_maps(far, body, resolution=64, max_distance=0.1)
    assert not maps.mask.any()
    with pytest.raises(InputError):
        maps_to_mesh(maps, body)
    bad = trimesh.Trimesh(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), process=False)
    with pytest.raises(InputError):
        tpose_maps(bad, body, resolution=64)
    with pytest.raises(ConfigError):
        tpose_maps(shell, body, kind="poncho")


# --- bi-distance -------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["plain", "truncated", "cosine"])
def test_bidistance_changes_sign_exactly_at_the_mask_border(variant):
    rng = np.random.default_rng(0)
    m = np.zeros((64, 64), dtype=bool)
    m[10:40, 5:50] = True
    m[rng.integers(0, 64, 30), rng.integers(0, 64, 30)] ^= True
    f = bidistance(m, variant)
    assert np.array_equal(mask_from_field(f), m)
    if variant != "plain":
        assert np.abs(f).max() <= max(1.0, 8 / 128) + 1e-12


def test_bidistance_values_on_a_rectangle():
    m = np.zeros((64, 64), dtype=bool)
    m[10:40, 5:50] = True
    f = bidistance(m)
    # inside: distance to the nearest outside texel; the texels on either side of the border: +-1
    assert np.isclose(f[25, 20], 15 / 64) and np.isclose(f[10, 20], 1 / 64) and np.isclose(f[9, 20], -1 / 64)
    assert np.isclose(f[0, 20], -10 / 64)
    assert np.isclose(bidistance(m, "truncated", tau=4 / 64)[25, 20], 4 / 64)


def test_bidistance_is_the_euclidean_signed_distance_to_a_circle_everywhere():
    # a disc of radius 50 texels: the field (x R, in texels) is the analytic signed distance to the
    # circle, R - |p - c|, at every texel to within the texel grid (the nearest texel across the
    # border lies 0 to 1 texel beyond it) — in every direction, not only along the axes
    res, radius = 128, 50.0
    yy, xx = np.mgrid[0:res, 0:res]
    rho = np.hypot(yy - 64.0, xx - 64.0)
    m = rho <= radius
    f = bidistance(m) * res
    err = np.abs(f) - np.abs(radius - rho)
    assert np.array_equal(f > 0, m)
    assert err.min() > -0.01 and err.max() < 1.5, (err.min(), err.max())
    assert np.abs(err).mean() < 0.75
    diag = (np.abs(yy - 64) == np.abs(xx - 64)) & (rho > 5)  # the diagonals, where L1 is off most
    assert np.abs(err[diag]).max() < 1.5


def test_bidistance_empty_and_full_masks():
    assert (bidistance(np.zeros((32, 32), bool)) < 0).all()
    assert (bidistance(np.ones((32, 32), bool)) > 0).all()
    with pytest.raises(ConfigError):
        bidistance(np.zeros((4, 4)), "gaussian")


# --- cylinder layout ---------------------------------------------------------------------------


def test_cylinder_layout_skirt_position_roundtrip(body):
    # a cone 'skirt' hanging from 0.05 m to 0.5 m below the root of a body whose root is the origin
    th = np.linspace(0, 2 * np.pi, 128, endpoint=False)
    z = np.linspace(0.05, -0.5, 30)
    zz, tt = np.meshgrid(z, th, indexing="ij")
    r = 0.2 + 0.2 * (0.05 - zz)
    v = np.stack([r * np.cos(tt), r * np.sin(tt), zz], -1).reshape(-1, 3)
    f = tube_faces(29, 128)
    skirt = trimesh.Trimesh(v, f, process=False)
    maps = tpose_maps(skirt, body, kind=GarmentType.SKIRT, resolution=128)
    assert maps.layout == "cylinder" and maps.tpose.shape == (128, 128, 3)
    lay = CylinderLayout(y0=maps.y0, drop_max=maps.drop_max)
    uv, ok = lay.to_uv(v, np.zeros(3))
    assert ok.all() and np.allclose(uv, maps.correspondence.vertex_uv)
    # the mask is the annulus between the drops 0.15 and 0.7 m
    rad = np.linalg.norm(texel_uv(128) - 0.5, axis=-1) / lay.scale
    inner = (rad > 0.15 + 0.02) & (rad < 0.7 - 0.02)
    assert maps.mask[inner].all() and not maps.mask[(rad < 0.13) | (rad > 0.72)].any()
    rec = maps_to_mesh(maps, body)
    err = roundtrip_error(skirt, rec)
    assert err["mean"] < 3.0
    # the texels' vertices lie on the skirt; the hem strip's carry the waist and hem on along the
    # grid, at most about half a texel (2 drop_max / R) past them
    hem = rec.vertex_attributes["hem"] > 0
    d = closest_points(skirt.vertices, skirt.faces, rec.vertices).distance
    assert hem.sum() > 200 and np.percentile(d[~hem], 99) < 1e-3
    assert d[hem].max() < 0.65 * 2 * maps.drop_max / 128
    assert rec.vertices[hem][:, 2].min() < -0.5 and rec.vertices[~hem][:, 2].min() > -0.5
    assert rec.euler_number == 0  # an annulus: no seam, no hole
    # posed: the position map relative to the posed root, back to the same skirt moved along
    t = np.array([0.3, -0.1, 0.2])
    pose = np.zeros((1, 3))
    shift = shift_maps(maps, v + t, body, pose, None, t, garment_faces=skirt.faces)
    recp = maps_to_mesh(maps, body, pose=pose, translation=t, shift=shift)
    assert np.allclose(recp.vertices, rec.vertices + t, atol=1e-5)


def test_decode_with_a_predicted_field_uses_field_above_zero(body, shell):
    maps = tpose_maps(shell, body, resolution=64)
    lay = BodyAtlasLayout(body)
    ras = lay.rasterize(64)
    pts, _ = lay.surface(body.tpose_vertices(), ras.face[ras.valid], ras.bary[ras.valid])
    z = np.full((64, 64), np.nan)
    z[ras.valid] = pts[:, 2]
    shorter = maps.mask & (np.nan_to_num(z, nan=-9) > 0.0)  # cut the band at z = 0 (a shorter hem)
    for variant in ("plain", "truncated", "cosine"):
        rec = maps_to_mesh(maps, body, field=bidistance(shorter, variant))
        zr = np.asarray(rec.vertices)[:, 2]
        assert zr.min() > -0.03 and zr.max() > 0.28
        assert rec.euler_number == 0


def test_open_seam_metric_sees_an_unstitched_seam(body, shell, monkeypatch):
    import deepcloth.garment.mesh_from_map as mfm
    from deepcloth.garment.layout import texel_spacing
    from deepcloth.garment.metrics import open_seam_edges

    maps = tpose_maps(shell, body, resolution=64)
    h = texel_spacing(BodyAtlasLayout(body), body.tpose_vertices(), 64)
    rec = maps_to_mesh(maps, body)
    assert open_seam_edges(rec, rec.vertex_attributes["seam"] > 0, h) == 0
    monkeypatch.setattr(mfm, "_stitch", lambda faces, ref, seam, h: (faces, np.arange(len(ref))))
    monkeypatch.setattr(mfm, "_MESH_CACHE", type(mfm._MESH_CACHE)())
    torn = maps_to_mesh(maps, body)
    assert torn.euler_number == 1  # the tube is cut open along the seam
    assert open_seam_edges(torn, torn.vertex_attributes["seam"] > 0, h) > 20
    assert seam_tears(shell, torn, 0.03, torn.vertex_attributes["seam"] > 0) > 20


def test_dress_on_the_cylinder_reaches_above_the_waist(body):
    # a dress from 0.45 m above the root (bodice) to 0.5 m below: inside the dress disk (y0 = 0.65)
    th = np.linspace(0, 2 * np.pi, 96, endpoint=False)
    z = np.linspace(0.45, -0.5, 40)
    zz, tt = np.meshgrid(z, th, indexing="ij")
    r = 0.18 + 0.15 * np.clip(-zz, 0, None)
    v = np.stack([r * np.cos(tt), r * np.sin(tt), zz], -1).reshape(-1, 3)
    f = tube_faces(39, 96)
    dress = trimesh.Trimesh(v, f, process=False)
    maps = tpose_maps(dress, body, kind=GarmentType.DRESS, resolution=128)
    assert (
        maps.layout == "cylinder"
        and maps.y0 == DEFAULT_REPRESENTATION.y0(GarmentType.DRESS) == DEFAULT_REPRESENTATION.dress_y0
    )
    rec = maps_to_mesh(maps, body)
    zr = np.asarray(rec.vertices)[:, 2]
    assert zr.max() > 0.42 and zr.min() < -0.47 and rec.euler_number == 0
    assert roundtrip_error(dress, rec)["mean"] < 3.0
