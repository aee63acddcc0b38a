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


def test_trouser_hems_across_the_ankle_seam_are_not_bridged(body, garments):
    """Where a trouser hem crosses the ankle seam, the seam entries of one island corner are
    close on the body but span the hem opening on the cloth, 40 mm off the ankle: the decode drops
    such blocks. The male trousers then have no triangle joining samples that are not neighbours
    (two bridged the ankles before), no tear, and hem vertices along their own edge."""
    from deepcloth.garment.maps import maps_layout
    from deepcloth.garment.mesh_from_map import map_mesh
    from deepcloth.garment.metrics import (
        boundary_distance,
        bridging_faces,
        sample_spacing_at,
        spurious_edges,
        texel_spacing_at,
    )

    g = garments["male_casualsuit02/pants"]
    tv = body.tpose_vertices()
    mesh = g.on_body(tv)
    maps = tpose_maps(mesh, body, kind="pants", resolution=128)
    rec = maps_to_mesh(maps, body)
    lo = maps_layout(maps, body)
    h = texel_spacing(lo, tv, 128)
    v = np.asarray(rec.vertices)
    tvx = map_mesh(maps, body).texel_vertices().reshape(128, 128)
    pts = np.full((128, 128, 3), np.nan)
    pts[tvx >= 0] = v[tvx[tvx >= 0]]
    body_texel = texel_spacing_at(lo, tv, 128, rec.visual.uv)
    samples = sample_spacing_at(pts, lo.rasterize(128).island, rec.visual.uv)
    assert bridging_faces(rec, np.maximum(body_texel, samples)).sum() == 0
    assert len(spurious_edges(mesh, rec, 2 * np.maximum(body_texel, h))) == 0
    hem = rec.vertex_attributes["hem"] > 0
    assert hem.sum() > 50 and np.percentile(boundary_distance(mesh, v[hem]), 90) < h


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


# --------------------------------------------------------------------------------------------
# Any outfit from a folder: files, parsing, the full hm08 table
# --------------------------------------------------------------------------------------------


def _hm08(points):
    """Anny's frame -> hm08 coordinates (the inverse of ``hm08_to_anny``)."""
    p = np.asarray(points, dtype=np.float64)
    return 10.0 * np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)


def _write_outfit(folder: Path, name: str, vertices, faces, body, *, header_after_verts=True) -> Path:
    """Write a MakeHuman outfit (``name.obj`` + ``name.mhclo``, + ``name.mhmat``) whose binding puts
    ``vertices`` (Anny's frame) back exactly: each vertex on its nearest hm08 body vertex, weights
    (1, 0, 0), the rest as offset; scale lines whose reference distances make the factors 1. With
    ``header_after_verts`` the ``material`` and ``z_scale`` lines come after ``verts 0``, as in
    MakeHuman's shoes02."""
    from scipy.spatial import cKDTree

    folder.mkdir(parents=True, exist_ok=True)
    h = mh.load_hm08_vertices()
    idx = np.asarray(body.base_mesh_vertex_indices, dtype=np.int64)
    _, nn = cKDTree(mh.hm08_to_anny(h[idx])).query(vertices)
    ref = idx[nn]
    target = _hm08(vertices)
    off = target - h[ref]
    a, b = int(idx[0]), int(idx[5000])
    scale = {k: f"{k}_scale {a} {b} {abs(h[a, i] - h[b, i]):.6f}" for i, k in enumerate("xyz")}
    with open(folder / f"{name}.obj", "w") as fh:
        fh.write("# written by a test\n")
        fh.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in target)
        fh.writelines(f"f {i + 1} {j + 1} {k + 1}\n" for i, j, k in np.asarray(faces))
    late = [f"material {name}.mhmat", scale["z"], "z_depth 50"]
    lines = ["# written by a test", f"name {name}", f"obj_file {name}.obj", scale["x"], scale["y"]]
    lines += ([] if header_after_verts else late) + ["verts 0"] + (late if header_after_verts else [])
    lines += [f"{r} {r} {r} 1.0 0.0 0.0 {o[0]:.7f} {o[1]:.7f} {o[2]:.7f}" for r, o in zip(ref, off)]
    lines += ["delete_verts", "1 - 3 7"]
    (folder / f"{name}.mhclo").write_text("\n".join(lines) + "\n")
    (folder / f"{name}.mhmat").write_text(f"name {name}\ndiffuseColor 0.5 0.5 0.5\n")
    return folder / f"{name}.mhclo"


def _tube(cx, cy, r_top, r_bottom, z_top, z_bottom, n_theta=36, n_z=14, start=0):
    """An open tube (rings from z_top down to z_bottom, radius linear between r_top and r_bottom)."""
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    z = np.linspace(z_top, z_bottom, n_z)
    r = np.linspace(r_top, r_bottom, n_z)
    v = np.stack(
        [cx + r[:, None] * np.cos(th), cy + r[:, None] * np.sin(th), np.broadcast_to(z[:, None], (n_z, n_theta))], -1
    ).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_z - 1), np.arange(n_theta), indexing="ij")
    a, b = i * n_theta + j, i * n_theta + (j + 1) % n_theta
    c, d = a + n_theta, b + n_theta
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]) + start
    return v, f


def _shapes(levels):
    """Code-made lower garments around Anny's default body (centre y −3 cm): a knee-length skirt
    (one tube around both legs), shorts (a waist tube and one tube per leg, joined into one mesh
    by a triangle per leg), a dress (one tube from the chest to the knees) and a pair of shoes."""
    cy, knee = -0.03, levels.knee
    skirt = _tube(0.0, cy, 0.21, 0.27, levels.root + 0.03, knee - 0.02)
    wv, wf = _tube(0.0, cy, 0.2, 0.2, levels.root + 0.03, levels.crotch + 0.01, n_z=5)
    lv, lf = _tube(0.105, cy, 0.09, 0.085, levels.crotch - 0.01, levels.crotch - 0.25, start=len(wv))
    rv, rf = _tube(-0.105, cy, 0.09, 0.085, levels.crotch - 0.01, levels.crotch - 0.25, start=len(wv) + len(lv))
    last = len(wv) - 36  # the waist tube's bottom ring
    bridge = np.array([[last, last + 1, len(wv)], [last + 18, last + 19, len(wv) + len(lv) + 18]])
    shorts = (np.concatenate([wv, lv, rv]), np.concatenate([wf, lf, rf, bridge]))
    dress = _tube(0.0, cy, 0.17, 0.27, levels.root + 0.4, knee - 0.02, n_z=30)
    sv, sf = _tube(0.1, -0.05, 0.06, 0.06, knee - 0.25, knee - 0.42, n_z=6)
    s2v, s2f = _tube(-0.1, -0.05, 0.06, 0.06, knee - 0.25, knee - 0.42, n_z=6, start=len(sv))
    shoes = (np.concatenate([sv, s2v]), np.concatenate([sf, s2f]))
    return {"skirt": skirt, "shorts": shorts, "dress": dress, "shoes": shoes}


def test_shipped_hm08_table_holds_every_base_mesh_vertex():
    h = mh.load_hm08_vertices()
    assert h.shape == (mh.HM08_VERTEX_COUNT, 3) and np.isfinite(h).all()
    assert mh.HM08_FILE.stat().st_size < 20e6
    base = SHARED / "makehuman" / "base_hm08.obj"
    if not base.is_file():
        pytest.skip(f"shared base mesh not found at {base}")
    assert np.array_equal(h, mh.load_hm08_vertices(base))


def test_mhclo_header_lines_after_verts_are_read_as_makehuman_does(tmp_path):
    text = """# a clothes file
name two words
obj_file thing
x_scale 5399 11998 1.4340
verts 0
material thing.mhmat
z_scale 962 5320 2.0001
vertexboneweights_file thing.mhw
10 11 12 0.2 0.3 0.5 0.01 0.02 0.03
20
y_scale 791 881 2.4098
30 31 32 0.5 0.5 0.0
weights pelvis
1 0.5
delete_verts
4 - 6 9
"""
    (tmp_path / "thing.mhclo").write_text(text)
    clo = mh.parse_mhclo(tmp_path / "thing.mhclo")
    assert clo.name == "two words" and clo.obj_file == "thing.obj" and clo.material == "thing.mhmat"
    assert set(clo.scales) == {"x", "y", "z"} and clo.scales["z"] == (962, 5320, 2.0001)
    assert clo.ref.tolist() == [[10, 11, 12], [20, 20, 20], [30, 31, 32]]
    assert np.allclose(clo.offsets, [[0.01, 0.02, 0.03], [0, 0, 0], [0, 0, 0]])
    assert np.allclose(clo.weights[1], [1, 0, 0]) and clo.delete_verts.tolist() == [4, 5, 6, 9]
    # the older shear lines set the offset scale when there is no x/y/z_scale
    h = mh.load_hm08_vertices()
    (tmp_path / "s.mhclo").write_text("verts 0\n10\nshear_x 1 2 0.0 2.0\n")
    s = mh.offset_scale(mh.parse_mhclo(tmp_path / "s.mhclo"), h)
    assert np.isclose(s[0], (h[2, 0] - h[1, 0]) / 2.0) and np.allclose(s[1:], 1.0)


@pytest.mark.parametrize(
    "body_text",
    [
        "verts 0\n1 2 3 0.5 0.5\n",  # five values
        "verts 0\n",  # binds nothing
        "name x\nmaterial x.mhmat\n",  # no verts at all
        "version 120\nverts 0\n1 2 3 4 0.1 0.2 0.3\n",  # MakeHuman's new fitting
        "verts 0\n-1\n",
        "verts 0\n19158\n",
        "verts 0\n1\nx_scale 1 two 3\n",
        "verts 0\n1\ndelete_verts\n4 - x\n",
    ],
)
def test_bad_mhclo_files_give_one_input_error(tmp_path, body_text):
    (tmp_path / "bad.mhclo").write_text(body_text)
    with pytest.raises(InputError):
        mh.parse_mhclo(tmp_path / "bad.mhclo")


def test_folder_import_of_the_bundled_outfits_copied_elsewhere(tmp_path, body):
    import shutil

    lib = tmp_path / "clothes"
    for o in ("male_casualsuit03", "female_sportsuit01"):
        shutil.copytree(mh.outfit_dir(o), lib / o)
    flat = tmp_path / "flat"  # a folder that directly holds one outfit's files
    flat.mkdir()
    for p in mh.outfit_dir("male_casualsuit02").iterdir():
        shutil.copy(p, flat / p.name)
    assert mh.list_outfits(lib) == ["female_sportsuit01", "male_casualsuit03"]
    assert mh.find_outfit(None, flat) == flat / "male_casualsuit02.mhclo"
    ref = {
        g.name: g
        for g in mh.load_garments(body, outfits=("male_casualsuit02", "male_casualsuit03", "female_sportsuit01"))
    }
    got = mh.load_garments(body, root=lib) + mh.load_garments(body, outfits=[mh.find_outfit(None, flat)])
    assert sorted(g.name for g in got) == sorted(ref)
    for g in got:
        assert np.array_equal(g.faces, ref[g.name].faces)
        assert np.abs(g.rest_vertices - ref[g.name].rest_vertices).max() < 1e-12
    with pytest.raises(MissingInputError, match="female_sportsuit01"):
        mh.load_garments(body, outfits=["nosuch"], root=lib)
    with pytest.raises(InputError, match="name one of"):
        mh.find_outfit(None, lib)
    with pytest.raises(InputError):
        mh.find_outfit("../flat", lib)


def test_a_code_written_outfit_with_material_after_verts_loads_and_encodes(tmp_path, body):
    from typer.testing import CliRunner

    from deepcloth.commands.garment import app
    from deepcloth.geometry import vertex_normals

    base = mh.anny_default_vertices(body)
    f = np.asarray(body.faces)
    c = base[f].mean(1)
    chest = f[(np.abs(c[:, 0]) < 0.08) & (c[:, 2] > 0.3) & (c[:, 2] < 0.42) & (c[:, 1] < -0.08)]
    used = np.unique(chest)
    remap = np.full(len(base), -1)
    remap[used] = np.arange(len(used))
    patch_v = base[used] + 0.01 * vertex_normals(base, f)[used]
    patch_f = remap[chest]
    _write_outfit(tmp_path / "tiny", "tiny", patch_v, patch_f, body)
    clo = mh.parse_mhclo(tmp_path / "tiny" / "tiny.mhclo")
    assert clo.material == "tiny.mhmat" and "z" in clo.scales and len(clo.ref) == len(patch_v)
    obj, rest = mh.load_outfit_rest("tiny", root=tmp_path)
    assert np.abs(rest - patch_v).max() < 1e-6 and np.array_equal(obj.faces, patch_f)
    (g,) = mh.load_garments(body, outfits=["tiny"], root=tmp_path)
    assert g.name == "tiny/upper" and g.kind == "upper" and len(g.faces) == len(patch_f)
    # the command: a folder that directly holds one outfit, no name needed
    out = tmp_path / "maps"
    r = CliRunner().invoke(
        app, ["maps", "--makehuman-dir", str(tmp_path / "tiny"), "-r", "32", "-o", str(out), "--no-pictures"]
    )
    assert r.exit_code == 0, r.output
    with np.load(out / "tiny_upper.npz", allow_pickle=False) as z:
        assert z["mask"].sum() > 5
    r = CliRunner().invoke(app, ["maps", "--makehuman-dir", str(tmp_path), "nosuch", "-o", str(out)])
    assert isinstance(r.exception, MissingInputError)


def test_splitter_tells_skirts_and_dresses_from_shorts(body):
    base = mh.anny_default_vertices(body)
    levels = mh.body_levels(body, base)
    assert levels.knee < levels.crotch < levels.root
    shapes = _shapes(levels)
    kinds = {k: [p for p, _ in mh.split_pieces(v, f, levels=levels)] for k, (v, f) in shapes.items()}
    assert kinds == {"skirt": ["skirt"], "shorts": ["shorts"], "dress": ["dress"], "shoes": ["shoes"]}
    assert mh.skirt_like(*shapes["skirt"], levels) and not mh.skirt_like(*shapes["shorts"], levels)
    # a top and a skirt as two pieces of one outfit; the levels from the pelvis height alone agree
    tv, tf = _tube(0.0, -0.03, 0.17, 0.18, levels.root + 0.4, levels.root + 0.02)
    sv, sf = shapes["skirt"]
    v, f = np.concatenate([tv, sv]), np.concatenate([tf, sf + len(tv)])
    assert [p for p, _ in mh.split_pieces(v, f, levels.root)] == ["upper", "skirt"]


def test_code_written_skirt_and_shorts_load_as_their_types(tmp_path, body):
    from deepcloth.garment.types import GarmentType

    levels = mh.body_levels(body, mh.anny_default_vertices(body))
    shapes = _shapes(levels)
    for name in ("skirt", "shorts", "shoes"):
        _write_outfit(tmp_path / name, name, *shapes[name], body)
    got = {g.name: g for g in mh.load_garments(body, root=tmp_path)}  # every outfit; footwear skipped
    assert set(got) == {"skirt/skirt", "shorts/shorts"}
    assert GarmentType(got["skirt/skirt"].kind).layout == "cylinder"
    assert GarmentType(got["shorts/shorts"].kind).layout == "body_atlas"
    with pytest.raises(InputError, match="footwear"):
        mh.load_garments(body, outfits=["shoes"], root=tmp_path)


# --------------------------------------------------------------------------------------------
# Layers
# --------------------------------------------------------------------------------------------


def _off_share(mesh, rec, tol=0.01, n=40000):
    """Share of ``mesh``'s area (area-uniform samples) farther than ``tol`` from ``rec``."""
    from deepcloth.geometry import closest_points, surface_samples

    s = surface_samples(np.asarray(mesh.vertices), np.asarray(mesh.faces), n, seed=0)
    return float((closest_points(np.asarray(rec.vertices), np.asarray(rec.faces), s).distance > tol).mean())


def test_open_jacket_over_a_shirt_keeps_the_jacket(body):
    from deepcloth.body.base import REGIONS
    from deepcloth.geometry import face_normals, remove_unused, vertex_normals

    tv = body.tpose_vertices()
    f = np.asarray(body.faces)
    reg = np.asarray(body.regions)
    vn = vertex_normals(tv, f)
    torso = f[(reg[f] == REGIONS.index("torso")).all(1)]
    c, fn = tv[torso].mean(1), face_normals(tv, torso)
    front = (fn[:, 1] < -0.5) & (np.abs(c[:, 0]) > 0.05) & (c[:, 2] > tv[:, 2].min() + 0.9)  # two front panels
    sv, sf = remove_unused(tv + 0.008 * vn, torso)
    jv, jf = remove_unused(tv + 0.025 * vn, torso[front])
    v, faces = np.concatenate([sv, jv]), np.concatenate([sf, jf + len(sv)])
    shirt = np.arange(len(faces)) < len(sf)
    hidden = mh.inner_layer_faces(v, faces, tv, f)
    under = np.zeros(len(faces), bool)
    under[: len(sf)] = front  # the shirt faces under the jacket (same body faces)
    assert not hidden[~shirt].any()  # the jacket is never hidden
    assert hidden[under].mean() > 0.8 and hidden[shirt & ~under].mean() < 0.02
    full = trimesh.Trimesh(v, faces, process=False)
    outer = trimesh.Trimesh(v, faces[~hidden], process=False)
    before = maps_to_mesh(tpose_maps(full, body, kind="upper", resolution=128), body)
    after = maps_to_mesh(tpose_maps(outer, body, kind="upper", resolution=128), body)
    # the surface a scan sees: more than 1 cm from the encoded garment
    b, a = _off_share(outer, before), _off_share(outer, after)
    assert b > 0.2 and a < min(0.05, b / 5), (b, a)


def test_makehuman_collar_and_placket_keep_their_outer_layer(body):
    tv = body.tpose_vertices()
    name = "male_casualsuit03/upper"
    every = {g.name: g for g in mh.load_garments(body, outfits=["male_casualsuit03"], layers="all")}
    outer = {g.name: g for g in mh.load_garments(body, outfits=["male_casualsuit03"])}
    split = {g.name: g for g in mh.load_garments(body, outfits=["male_casualsuit03"], layers="split")}
    assert set(split) == {name, name + "_inner", "male_casualsuit03/pants"}
    n_all, n_out, n_in = len(every[name].faces), len(outer[name].faces), len(split[name + "_inner"].faces)
    assert n_out + n_in == n_all and 0.05 * n_all < n_in < 0.25 * n_all
    assert len(outer["male_casualsuit03/pants"].faces) == len(every["male_casualsuit03/pants"].faces)
    visible = outer[name].on_body(tv)
    enc = {
        k: maps_to_mesh(tpose_maps(g[name].on_body(tv), body, kind="upper", resolution=128), body)
        for k, g in (("all", every), ("outer", outer))
    }
    before, after = _off_share(visible, enc["all"]), _off_share(visible, enc["outer"])
    assert before > 0.02 and after < 0.005, (before, after)


# --------------------------------------------------------------------------------------------
# Outside test: published MakeHuman clothes beyond the bundled five (nothing was tuned on them)
# --------------------------------------------------------------------------------------------


def test_outside_published_makehuman_clothes(body):
    clothes = SHARED / "makehuman" / "clothes"
    if not clothes.is_dir():
        pytest.skip(f"shared MakeHuman clothes not found at {clothes}")
    others = [o for o in mh.list_outfits(clothes) if o not in mh.OUTFITS]
    if not others:
        pytest.skip(f"no MakeHuman clothes beyond the bundled ones in {clothes}")
    base = mh.anny_default_vertices(body)
    levels = mh.body_levels(body, base)
    composites = {"shoes01": "mh_male_casualsuit01", "shoes02": "mh_female_sportsuit01"}
    for o in others:
        obj, rest = mh.load_outfit_rest(o, root=clothes)
        assert np.isfinite(rest).all() and len(rest) == len(obj.vertices)
        pieces = [p for p, _ in mh.split_pieces(rest, obj.faces, levels=levels)]
        if o.startswith("shoes"):
            assert pieces == ["shoes"], (o, pieces)
        comp = SHARED / "composites" / f"{composites.get(o, '')}.obj"
        if o in composites and comp.is_file():
            from scipy.spatial import cKDTree

            m = trimesh.load(comp, process=False)
            lab = np.loadtxt(comp.with_name(comp.stem + "_labels.txt"))
            ref = np.asarray(m.vertices)[lab == 2]
            ref = np.stack([ref[:, 0], -ref[:, 2], ref[:, 1]], 1)  # composite: metres, Y up
            d, _ = cKDTree(ref).query(rest)
            assert d.max() < 1e-5, (o, d.max())
    got = {g.name.split("/")[0] for g in mh.load_garments(body, root=clothes)}
    assert got == set(mh.OUTFITS) | {o for o in others if not o.startswith("shoes")}
