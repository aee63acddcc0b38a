"""Real MakeHuman garments: import, binding to Anny, and the representation's round trip on them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from deepcloth.errors import InputError, MissingInputError
from deepcloth.garment import makehuman as mh
from deepcloth.garment import maps_to_arrays, maps_to_mesh, shift_maps, tpose_maps
from deepcloth.garment.layout import BodyAtlasLayout, texel_spacing
from deepcloth.garment.metrics import roundtrip_error, seam_tears

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.fixture(scope="module")
def body():
    from deepcloth.body import load_body

    return load_body("anny")


@pytest.fixture(scope="module")
def garments(body):
    return {g.name: g for g in mh.load_garments(body, outfits=("male_casualsuit02", "female_sportsuit01"))}


def test_parse_mhclo_and_obj_keep_vertex_order():
    d = mh.outfit_dir("male_casualsuit02")
    clo = mh.parse_mhclo(d / "male_casualsuit02.mhclo")
    obj = mh.read_obj(d / clo.obj_file)
    assert len(clo.ref) == len(obj.vertices) == 2136
    assert np.allclose(clo.weights.sum(1), 1.0, atol=0.2)
    assert set(clo.scales) == {"x", "y", "z"} and len(clo.delete_verts) > 1000
    assert obj.face_uvs is not None and obj.face_uvs.shape == (len(obj.faces), 3, 2)


def test_bad_files_raise(tmp_path):
    (tmp_path / "x.mhclo").write_text("name x\nverts 0\n1 2 three 0.5 0.5 0 0 0 0\n")
    with pytest.raises(InputError):
        mh.parse_mhclo(tmp_path / "x.mhclo")
    (tmp_path / "y.mhclo").write_text("name y\nobj_file ../../etc/passwd\nverts 0\n1\n")
    with pytest.raises(InputError):
        mh.parse_mhclo(tmp_path / "y.mhclo")
    (tmp_path / "z.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    with pytest.raises(InputError):
        mh.read_obj(tmp_path / "z.obj")
    with pytest.raises(MissingInputError):
        mh.read_obj(tmp_path / "missing.obj")


def test_binding_reproduces_the_makehuman_composite(body):
    comp = SHARED / "composites" / "mh_male_casualsuit01.obj"
    if not comp.is_file():
        pytest.skip(f"shared MakeHuman composites not found at {comp.parent}")
    obj, rest = mh.load_outfit_rest("male_casualsuit01", body)
    m = trimesh.load(comp, process=False)
    lab = np.loadtxt(SHARED / "composites" / "mh_male_casualsuit01_labels.txt")
    ref = np.asarray(m.vertices)[lab == 1]
    ref = np.stack([ref[:, 0], -ref[:, 2], ref[:, 1]], 1)  # composite: metres, Y up
    from scipy.spatial import cKDTree

    d, _ = cKDTree(ref).query(rest)
    assert d.max() < 1e-5


def test_anny_template_is_hm08(body):
    base = mh.anny_default_vertices(body)
    import anny

    tv = anny.Anny().template_vertices.detach().cpu().numpy()
    assert np.abs(base - tv).max() < 1e-9


def test_surface_binding_is_exact_on_the_default_body_and_follows_the_tpose(body, garments):
    base = mh.anny_default_vertices(body)
    rv, tv = body.rest_vertices(), body.tpose_vertices()
    for g in garments.values():
        assert np.abs(g.binding.apply(base) - g.rest_vertices).max() < 1e-9
        q = mh.follow_quality(g, tv, body.faces, rv)
        q0 = mh.follow_quality(g, rv, body.faces, rv)
        # the binding keeps the garment on its side of the body: penetration barely changes
        assert q["penetrating_fraction"] <= q0["penetrating_fraction"] + 0.02
        assert q0["stretch_max"] < 1e-9
    pants = mh.follow_quality(garments["male_casualsuit02/pants"], tv, body.faces, rv)
    assert pants["stretch_p99"] < 0.25


@pytest.mark.parametrize("name", ["male_casualsuit02/upper", "female_sportsuit01/pants"])
def test_roundtrip_on_makehuman_garment(body, garments, name):
    g = garments[name]
    tv = body.tpose_vertices()
    mesh = g.on_body(tv)
    maps = tpose_maps(mesh, body, kind="pants" if name.endswith("pants") else "upper", resolution=128)
    rec = maps_to_mesh(maps, body)
    err = roundtrip_error(mesh, rec)
    assert err["mean"] < 2.0, err
    h = texel_spacing(BodyAtlasLayout(body), tv, 128)
    assert seam_tears(mesh, rec, 2 * h, rec.vertex_attributes["seam"] > 0) == 0
    assert maps.correspondence.vertex_reached.mean() > 0.95


def test_posed_makehuman_garment_shift_map_roundtrip(body, garments):
    g = garments["male_casualsuit02/upper"]
    tv = body.tpose_vertices()
    maps = tpose_maps(g.on_body(tv), body, kind="upper", resolution=64)
    rng = np.random.default_rng(3)
    pose = rng.normal(0.0, 0.15, (2, len(body.bone_names), 3))
    out = body.forward(pose)
    posed = g.binding.apply(out.vertices)  # (2, N, 3)
    shift = shift_maps(maps, posed, body, pose, garment_faces=g.faces, body_output=out)
    f0, v0, uv0 = maps_to_arrays(maps, body)
    f1, v1, uv1 = maps_to_arrays(maps, body, pose=pose, shift=shift)
    assert np.array_equal(f0, f1) and v1.shape == (2,) + v0.shape
    for k in range(2):
        err = roundtrip_error(
            trimesh.Trimesh(posed[k], g.faces, process=False), trimesh.Trimesh(v1[k], f1, process=False)
        )
        assert err["to_orig_mean"] < 1.0 and err["mean"] < 5.0, err


def test_texel_fallback_closes_the_trouser_crotch(body, garments):
    g = garments["male_casualsuit02/pants"]  # its crotch has a hole of a few cm without the fallback
    tv = body.tpose_vertices()
    mesh = g.on_body(tv)
    h = texel_spacing(BodyAtlasLayout(body), tv, 128)
    raw = tpose_maps(mesh, body, kind="pants", resolution=128, fill_missed=0)
    filled = tpose_maps(mesh, body, kind="pants", resolution=128)
    assert filled.mask.sum() > raw.mask.sum() and (filled.mask | raw.mask).sum() == filled.mask.sum()
    r0, r1 = maps_to_mesh(raw, body), maps_to_mesh(filled, body)
    assert seam_tears(mesh, r1, 2 * h) < seam_tears(mesh, r0, 2 * h) / 2
    # the filled texels stay on the garment: what they invent is a few millimetres at most
    assert roundtrip_error(mesh, r1)["to_orig_p99"] < roundtrip_error(mesh, r0)["to_orig_p99"] + 3.0
