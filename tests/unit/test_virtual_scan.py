"""Virtual scanner (deepcloth.synth.virtual_scan): dressed bodies, depth cameras with noise and holes,
Poisson reconstruction, truth labels, and the saved scan folder."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from deepcloth.body import load_body
from deepcloth.errors import InputError
from deepcloth.garment.types import SCAN_LABELS
from deepcloth.synth import virtual_scan as V

FAST = V.ScanConfig(cameras_per_ring=6, resolution=(80, 130), poisson_depth=7)


@pytest.fixture(scope="module")
def body():
    return load_body("anny")


@pytest.fixture(scope="module")
def scene(body):
    rng = np.random.default_rng(3)
    pose = V.random_pose(body, rng, arms="down")
    return V.anny_scene(body, V.random_shape(body, rng), pose, V.OUTFITS["tshirt_pants"], seed=3, yaw=1.0)


def test_dressed_parts_sit_off_the_body(body, scene):
    parts, truth = scene
    names = [p.name for p in parts]
    assert names == ["body", "tshirt", "pants", "shoes", "hair"]
    b = parts[0].vertices
    tree = cKDTree(b)
    for p in parts[1:]:
        d, _ = tree.query(p.vertices)
        assert np.median(d) > 0.005, p.name  # garments stand off the skin
        assert p.label == SCAN_LABELS.index(
            {"tshirt": "upper", "pants": "lower", "shoes": "shoes", "hair": "hair"}[p.name]
        )
    # the pipeline frame: feet on z=0, centred in XY; truth moved with the scene
    allv = np.concatenate([p.vertices for p in parts])
    assert abs(allv[:, 2].min()) < 1e-9
    assert np.allclose(truth["body_vertices"], b)


def test_skirt_bridges_the_legs(body):
    rng = np.random.default_rng(0)
    parts, _ = V.anny_scene(
        body, body.default_shape(), V.random_pose(body, rng, "down"), V.OUTFITS["tank_skirt"], seed=0
    )
    skirt = [p for p in parts if p.name == "skirt"][0]
    legs = parts[0].vertices[np.isin(body.regions, [4, 5])]
    # the skirt's hem is wider than both legs together at that height
    z = skirt.vertices[:, 2].min()
    band = legs[np.abs(legs[:, 2] - z) < 0.03]
    assert np.ptp(skirt.vertices[np.abs(skirt.vertices[:, 2] - z) < 1e-6, 0]) > np.ptp(band[:, 0])


def test_scan_is_noisy_holed_and_labelled(scene, tmp_path):
    parts, truth = scene
    rng = np.random.default_rng(0)
    points, normals, labels = V.scan_parts(parts, FAST, rng)
    allv = np.concatenate([p.vertices for p in parts])
    # every point lies on a part (within the noise), normals are unit length
    d, _ = cKDTree(allv).query(points)
    assert np.percentile(d, 50) < 0.01
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    assert set(np.unique(labels)) == {0, 1, 2, 4, 5}
    # occlusion: part of the body is never seen (armpits, crotch, under clothes)
    body_pts = points[labels == 0]
    seen, _ = cKDTree(body_pts).query(parts[0].vertices)
    assert (seen > 0.02).mean() > 0.2
    scan = V.virtual_scan(parts, FAST, seed=0, truth=truth)
    assert len(scan.faces) > 10000 and len(scan.labels) == len(scan.vertices)
    # reconstructed surface lies on the scene; truth labels agree with the nearest part
    d = _surface_distance(parts, scan.vertices)
    assert np.percentile(d, 90) < 0.006
    _, i = cKDTree(allv).query(scan.vertices)
    part_of = np.concatenate([np.full(len(p.vertices), p.label) for p in parts])
    assert (part_of[i] == scan.labels).mean() > 0.9
    files = V.write_virtual_scan(scan, tmp_path / "s")
    v, f, lab, t2 = V.read_virtual_scan(tmp_path / "s")
    assert np.allclose(v, scan.vertices) and (lab == scan.labels).all()
    assert np.allclose(t2["body_vertices"], truth["body_vertices"])
    assert t2["outfit"] == "tshirt_pants" and files["scan"].is_file()
    assert (tmp_path / "s" / "part_tshirt.ply").is_file()


def _surface_distance(parts, points):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for p in parts:
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(p.vertices.astype(np.float32))
        m.triangle.indices = o3d.core.Tensor(p.faces.astype(np.int32))
        scene.add_triangles(m)
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_composite_scene(shared_data):
    obj = shared_data / "composites" / "mh_female_sportsuit01.obj"
    parts, truth = V.composite_scene(obj, obj.with_name("mh_female_sportsuit01_labels.txt"))
    allv = np.concatenate([p.vertices for p in parts])
    assert 1.5 < np.ptp(allv[:, 2]) < 1.9  # Z up now
    assert {p.name for p in parts} == {"body", "outfit", "shoes"}


def test_make_scan_set_rejects_unknown_outfit(body, tmp_path):

    with pytest.raises(InputError, match="Unknown outfit"):
        V.make_scan_set(body, tmp_path, 1, outfits=("bikini",))


def test_makehuman_outfit_parts_are_labelled_and_off_the_body(body):
    rng = np.random.default_rng(5)
    outfit = V.outfit_named("mh_male_casualsuit01")  # the jumpsuit: split into upper and lower
    assert outfit.makehuman == "male_casualsuit01" and set(V.MAKEHUMAN_OUTFITS) >= {"mh_male_casualsuit02"}
    parts, truth = V.anny_scene(
        body, V.random_shape(body, rng), V.random_pose(body, rng, "out"), outfit, seed=5, yaw=2.0
    )
    assert truth["outfit"] == "mh_male_casualsuit01"
    names = [p.name for p in parts]
    assert names == ["body", "mh_jumpsuit_upper", "mh_jumpsuit_lower", "shoes", "hair"]
    b = parts[0].vertices
    tree = cKDTree(b)
    z_body = b[:, 2]
    for p in parts[1:3]:
        assert p.label == SCAN_LABELS.index(p.name.rsplit("_", 1)[1])
        d, near = tree.query(p.vertices)
        assert 0.004 < np.median(d) < 0.05, p.name  # artist clothes stand off the skin, but follow it
        assert len(p.faces) > 1000 and p.faces.max() < len(p.vertices)
    up, low = parts[1].vertices, parts[2].vertices
    # upper over the chest and arms, lower over the legs (pelvis ~ half the body height)
    mid = z_body.min() + 0.5 * np.ptp(z_body)
    assert np.median(up[:, 2]) > mid > np.median(low[:, 2])
    # a top and trousers: one label each; the ray caster sees both garments
    parts2, _ = V.anny_scene(
        body, body.default_shape(), V.random_pose(body, rng, "down"), V.outfit_named("mh_female_sportsuit01"), seed=1
    )
    assert [(p.name, SCAN_LABELS[p.label]) for p in parts2[1:3]] == [("mh_upper", "upper"), ("mh_pants", "lower")]
    _, _, labels = V.scan_parts(
        parts2, V.ScanConfig(cameras_per_ring=4, resolution=(60, 100)), np.random.default_rng(0)
    )
    seen = np.bincount(labels, minlength=len(SCAN_LABELS)) / len(labels)
    assert seen[SCAN_LABELS.index("upper")] > 0.1 and seen[SCAN_LABELS.index("lower")] > 0.1


def test_cli_help_names_every_outfit():
    import inspect

    from deepcloth.commands.scans import scans

    help_text = inspect.signature(scans).parameters["outfits"].default.help
    for name in [*V.OUTFITS, *V.MAKEHUMAN_OUTFITS]:
        assert name in help_text, name


def _skirt_scene(body, outfit, seed=0):
    rng = np.random.default_rng(seed)
    return V.anny_scene(body, V.random_shape(body, rng), V.random_pose(body, rng, "down"), outfit, seed=seed)[0]


def _radius(points, centre):
    return np.linalg.norm(points[:, :2] - centre, axis=1)


def test_dress_is_one_garment_without_a_hem_at_the_waist(body):
    parts = _skirt_scene(body, V.OUTFITS["dress"])
    named = {p.name: p for p in parts}
    assert {"dress_bodice", "dress_skirt"} <= set(named) and "upper" not in [SCAN_LABELS[p.label] for p in parts]
    bodice, skirt = named["dress_bodice"], named["dress_skirt"]
    assert bodice.label == skirt.label == SCAN_LABELS.index("skirt")
    top_z = skirt.vertices[:, 2].max()
    ring = skirt.vertices[np.abs(skirt.vertices[:, 2] - top_z) < 1e-9]
    centre = ring[:, :2].mean(0)
    # the bodice reaches the skirt's top ring on the same radius all round: no step, no gap
    near = np.abs(bodice.vertices[:, 2] - top_z) < 0.01
    assert near.sum() > 20
    d, _ = cKDTree(ring).query(bodice.vertices[near])
    assert np.percentile(d, 90) < 0.02
    _, i = cKDTree(ring[:, :2]).query(bodice.vertices[near, :2])
    step = _radius(bodice.vertices[near], centre) - _radius(ring[i], centre)
    assert np.abs(np.median(step)) < 0.002


def test_top_over_a_skirt_hangs_over_its_waistband(body):
    parts = _skirt_scene(body, V.OUTFITS["tank_skirt"])
    named = {p.name: p for p in parts}
    top, skirt = named["tank"], named["skirt"]
    assert top.label == SCAN_LABELS.index("upper") and skirt.label == SCAN_LABELS.index("skirt")
    top_z = skirt.vertices[:, 2].max()
    over = top.vertices[top.vertices[:, 2] < top_z - 0.005]
    assert len(over) > 30  # the top reaches below the skirt's waistband
    assert top_z - top.vertices[:, 2].min() > 0.03
    import trimesh

    m = trimesh.Trimesh(skirt.vertices, skirt.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(m, over)
    assert np.percentile(dist, 10) > 0.005  # its hem a free edge standing off the skirt
    # tucked in: below the waistband the top lies inside the skirt, which stands off it
    from dataclasses import replace

    tucked = {p.name: p for p in _skirt_scene(body, replace(V.OUTFITS["tank_skirt"], tucked=True))}
    top, skirt = tucked["tank"], tucked["skirt"]
    top_z = skirt.vertices[:, 2].max()
    under = top.vertices[top.vertices[:, 2] < top_z - 0.005]
    assert len(under) > 30
    centre = skirt.vertices[:, :2].mean(0)

    def cyl(p):  # height and direction about the skirt's axis
        a = np.arctan2(p[:, 1] - centre[1], p[:, 0] - centre[0])
        return np.stack([p[:, 2], 0.3 * np.cos(a), 0.3 * np.sin(a)], 1)

    _, i = cKDTree(cyl(skirt.vertices)).query(cyl(under))
    assert np.all(_radius(under, centre) < _radius(skirt.vertices[i], centre) + 0.002)


def test_same_seed_same_scan(scene):
    """A virtual scan is a function of its scene and seed (benchmarks regrow their scan sets)."""
    parts, truth = scene
    a = V.virtual_scan(parts, FAST, seed=5, truth=truth)
    b = V.virtual_scan(parts, FAST, seed=5, truth=truth)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.labels, b.labels)


def test_coloured_scan_has_the_same_geometry_and_each_part_its_colour(scene, tmp_path):
    parts, truth = scene
    plain = V.virtual_scan(parts, FAST, seed=2, truth=truth)
    cfg = V.ScanConfig(**{**FAST.__dict__, "colour": True})
    col = V.virtual_scan(parts, cfg, seed=2, truth=truth)
    # painting and exposure draw from a stream of their own: the surface is the same
    assert plain.colours is None and np.array_equal(plain.vertices, col.vertices)
    assert col.colours.shape == (len(col.vertices), 3) and 0 <= col.colours.min() and col.colours.max() <= 1
    # each label's vertices share a colour, far from the other labels' (the garments have their own)
    mean = {k: col.colours[col.labels == k].mean(0) for k in np.unique(col.labels)}
    spread = {k: np.linalg.norm(col.colours[col.labels == k] - mean[k], axis=1).mean() for k in mean}
    skin, upper, lower = (SCAN_LABELS.index(n) for n in ("skin", "upper", "lower"))
    assert np.linalg.norm(mean[upper] - mean[lower]) > 2 * max(spread[upper], spread[lower])
    assert np.linalg.norm(mean[upper] - mean[skin]) > spread[upper]
    # written into the PLY, read back to within 8-bit rounding
    V.write_virtual_scan(col, tmp_path / "c")
    back = V.read_scan_colours(tmp_path / "c")
    assert np.abs(back - col.colours).max() <= 0.5 / 255 + 1e-9
    V.write_virtual_scan(plain, tmp_path / "p")
    assert V.read_scan_colours(tmp_path / "p") is None


def _elbow_bends(joints, sj) -> list[float]:
    """Per arm (left, right), the sine of the elbow's bend about the axis of a forward bend of its
    upper arm (the body faces -Y): positive bends forwards, negative is hyperextended."""
    out = []
    for side in ("l", "r"):
        sh, el, wr = (joints[sj[f"{side}_{n}"]] for n in ("shoulder", "elbow", "wrist"))
        upper, fore = el - sh, wr - el
        lateral = np.cross(upper, [0.0, -1.0, 0.0])
        out.append(
            float(np.cross(upper, fore) @ lateral)
            / (np.linalg.norm(upper) * np.linalg.norm(fore) * np.linalg.norm(lateral))
        )
    return out


def test_special_poses_bend_the_way_people_do(body):
    """Folded arms put the wrists in front of the chest and nearer the middle than the elbows; a sit
    puts the knees in front of the hips at about their height; a step one foot ahead of the other;
    and in every special pose the forearm bends forwards (the body faces -Y)."""
    sj = body.semantic_joints()
    rng = np.random.default_rng(0)
    for kind in V.SPECIAL_POSES:
        j = body.forward(pose=V.special_pose(body, rng, kind), shape=body.default_shape()).joints
        # the forearm does not point behind the upper arm's line (no hyperextended elbow)
        assert min(_elbow_bends(j, sj)) >= -1e-4, kind
        if kind == "crossed":
            for side in ("l", "r"):
                el, wr = j[sj[f"{side}_elbow"]], j[sj[f"{side}_wrist"]]
                assert wr[1] < j[sj["spine"]][1] - 0.08  # in front of the chest
                assert abs(wr[0]) < abs(el[0])  # towards the middle
        if kind == "sit":
            for side in ("l", "r"):
                hip, knee = j[sj[f"{side}_hip"]], j[sj[f"{side}_knee"]]
                assert knee[1] < hip[1] - 0.25 and abs(knee[2] - hip[2]) < 0.15
        if kind == "step":
            ankles = j[sj["l_ankle"]][1], j[sj["r_ankle"]][1]
            assert abs(ankles[0] - ankles[1]) > 0.2
    with pytest.raises(InputError, match="Unknown pose"):
        V.special_pose(body, rng, "handstand")


def test_random_poses_bend_the_elbows_forwards(body):
    """The everyday poses too: over many draws of every arm pose, no forearm points behind its upper
    arm's line (it did until 2026-12-25: the turn about Z had the wrong sign and hyperextended the
    elbow by up to 46 degrees), and most draws bend it visibly."""
    sj = body.semantic_joints()
    rng = np.random.default_rng(7)
    bends = []
    for arms in ("down", "out", "up", "A") * 3:
        j = body.forward(pose=V.random_pose(body, rng, arms), shape=body.default_shape()).joints
        bends += _elbow_bends(j, sj)
    bends = np.array(bends)
    assert bends.min() >= -1e-4
    assert (bends > 0.1).mean() > 0.5
