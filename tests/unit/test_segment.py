"""Garment segmentation (deepcloth.segment.labels): an analytic shell over the torso is separated
exactly, the MRF solver lowers the energy and removes speckle, non-persons are refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deepcloth.body import load_body
from deepcloth.body.base import REGIONS
from deepcloth.errors import InputError
from deepcloth.garment.types import SKIN, UPPER
from deepcloth.geometry import edges as mesh_edges
from deepcloth.geometry import vertex_normals
from deepcloth.segment.labels import (
    SegmentConfig,
    accuracy,
    clean_components,
    garment_meshes,
    iou,
    mrf_labels,
    segment_scan,
)


@pytest.fixture(scope="module")
def body():
    return load_body("anny")


def shell_scene(body, offset=0.02):
    """A posed Anny body whose chest (torso above the spine joint) is covered by a shell 2 cm off
    the skin: the scan is the shell plus the uncovered body; truth labels skin / upper."""
    sj = body.semantic_joints()
    pose = np.zeros((len(body.bone_names), 3))
    pose[sj["l_shoulder"], 1], pose[sj["r_shoulder"], 1] = 1.0, -1.0
    shape = body.default_shape()
    out = body.forward(pose=pose, shape=shape)
    v, f = out.vertices, body.faces
    rest = body.tpose_vertices(shape)
    covered = (body.regions == REGIONS.index("torso")) & (rest[:, 2] > body.tpose_joints(shape)[sj["spine"], 2])
    fcov = covered[f].all(1)
    n = vertex_normals(v, f)
    shell_v = v + offset * n
    # scan = uncovered body faces + shell faces, one vertex array
    verts = np.concatenate([v, shell_v])
    faces = np.concatenate([f[~fcov], f[fcov] + len(v)])
    used = np.unique(faces)
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(len(used))
    labels = np.where(used >= len(v), UPPER, SKIN)
    return verts[used], remap[faces], labels, out.vertices, shape


def test_shell_over_torso_is_separated_exactly(body):
    v, f, truth, body_v, shape = shell_scene(body)
    seg = segment_scan(v, f, body_v, body, shape)
    assert accuracy(seg.labels, truth) > 0.995
    assert iou(seg.labels, truth, UPPER) > 0.99
    assert set(np.unique(seg.labels)) == {SKIN, UPPER}
    meshes = garment_meshes(v, f, seg.labels)
    assert list(meshes) == ["upper"]
    assert len(meshes["upper"][1]) > 0.99 * (truth[f].min(1) == UPPER).sum()


def test_segment_labels_through_the_mrf(body, monkeypatch):
    """segment's labels are the Potts MRF's solution of its evidence (not the per-vertex argmin): the
    solver is called on the scan's edges with positive weights, and its labelling is what segment
    returns, up to the component clean-up and the shoe rule that follow it."""
    import deepcloth.segment.labels as L

    v, f, truth, body_v, shape = shell_scene(body)
    calls = []
    real = L.mrf_labels

    def spy(unary, edges, w, sweeps=1):
        out = real(unary, edges, w, sweeps)
        calls.append((unary.argmin(1), out, edges, w))
        return out

    monkeypatch.setattr(L, "mrf_labels", spy)
    seg = L.segment_scan(v, f, body_v, body, shape)
    assert calls, "segment did not run the MRF"
    greedy, solved, edges, w = calls[-1]
    assert len(edges) == len(L.geometry.edges(f)) and (w > 0).all()
    assert (seg.labels == solved).mean() > 0.98
    # and the MRF matters: the smoothness term decides some vertices against their own evidence
    assert (solved != greedy).any()


def test_mrf_removes_speckle_and_lowers_energy():
    # a strip mesh of 2 x 200 vertices, left half label 0, right half 1, with flipped noisy votes
    n = 200
    xs = np.arange(n, dtype=float)
    v = np.concatenate([np.stack([xs, np.zeros(n), np.zeros(n)], 1), np.stack([xs, np.ones(n), np.zeros(n)], 1)])
    f = np.array([(i, i + 1, n + i) for i in range(n - 1)] + [(i + 1, n + i + 1, n + i) for i in range(n - 1)])
    truth = (v[:, 0] >= n / 2).astype(int)
    rng = np.random.default_rng(0)
    noisy = truth.copy()
    flip = rng.random(len(v)) < 0.15
    noisy[flip] = 1 - noisy[flip]
    U = np.full((len(v), 6), 5.0)
    U[np.arange(len(v)), noisy] = 0.0
    U[np.arange(len(v)), 1 - noisy] = 1.0
    edges = mesh_edges(f)
    w = np.full(len(edges), 1.0)
    lab = mrf_labels(U, edges, w)

    def energy(x):
        return U[np.arange(len(x)), x].sum() + (w * (x[edges[:, 0]] != x[edges[:, 1]])).sum()

    assert energy(lab) < energy(noisy)
    assert (lab == truth).mean() > 0.98
    # clean_components merges a small island into its surroundings
    island = truth.copy()
    island[10:13] = 1
    assert (clean_components(island, edges, 10) == truth).all()


def test_refuses_a_cube(body):
    import trimesh

    m = trimesh.creation.box(extents=(1.7, 1.7, 1.7))
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 0.2)
    v[:, 2] -= v[:, 2].min()
    with pytest.raises(InputError):
        segment_scan(v, f, body.forward().vertices, body)


def test_refuses_a_scan_far_from_the_body(body):
    v, f, _, body_v, shape = shell_scene(body)
    with pytest.raises(InputError, match="not the person"):
        segment_scan(v, f, body_v + np.array([0.5, 0.0, 0.0]), body, shape)


def test_ring_spread_is_zero_on_a_smooth_offset_and_grows_with_wrinkles():
    from deepcloth.segment.labels import _ring_spread

    # a 20 x 20 grid of vertices, two triangles per cell
    n = 20
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d4 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d4, c], 1)])
    edges = mesh_edges(faces)
    offset = np.full(n * n, 0.004)  # skin 4 mm off a badly fitted body: smooth
    assert np.allclose(_ring_spread(offset, edges, n * n), 0.0, atol=1e-9)
    xs = np.tile(np.arange(n), n)
    wrinkled = 0.004 + 0.002 * np.sin(xs * 1.5)  # cloth folds of 2 mm amplitude
    spread = _ring_spread(wrinkled, edges, n * n)
    inner = (xs > 2) & (xs < n - 3)
    assert np.all(spread[inner] > 0.0008)


def test_find_hem_takes_a_narrow_band_and_refuses_broad_folds():
    from deepcloth.segment.labels import find_hem

    rng = np.random.default_rng(0)
    h = rng.uniform(0.0, 0.4, 20000)
    lip = rng.random(len(h)) < 0.02  # scattered noise
    assert find_hem(h, lip, 0.0, 0.4) is None
    hem = lip | ((h > 0.150) & (h < 0.170) & (rng.random(len(h)) < 0.5))
    z = find_hem(h, hem, 0.0, 0.4)
    assert z is not None and abs(z - 0.15) < 0.011
    folds = lip | ((h > 0.10) & (h < 0.22) & (rng.random(len(h)) < 0.4))  # blousing: broad
    assert find_hem(h, folds, 0.0, 0.4) is None


def test_body_axis_follows_the_trunk(body):
    from deepcloth.segment.labels import body_axis

    rest = body.tpose_vertices(body.default_shape())
    a = 0.4
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    torso = body.regions == REGIONS.index("torso")
    ax = body_axis(rest, rest @ rot.T + 0.3, torso)
    assert np.allclose(ax, rot @ [0, 0, 1.0], atol=1e-6)
    flip = rest * np.array([1.0, -1.0, -1.0])  # upside down (half a turn about X)
    assert np.allclose(body_axis(rest, flip, torso), [0, 0, -1.0], atol=1e-6)


def test_limb_axes_point_out_along_the_posed_limbs(body):
    from deepcloth.segment.labels import limb_axes

    sj = body.semantic_joints()
    pose = np.zeros((len(body.bone_names), 3))
    pose[sj["l_shoulder"], 1], pose[sj["r_shoulder"], 1] = 1.2, -1.2  # arms down
    shape = body.default_shape()
    rest = body.tpose_vertices(shape)
    ax = limb_axes(rest, body.forward(pose=pose, shape=shape).vertices, body.regions)
    for name in ("upper_arm", "forearm", "thigh", "shin"):
        sel = body.regions == REGIONS.index(name)
        assert np.allclose(np.linalg.norm(ax[sel], axis=1), 1.0)
        assert np.median(ax[sel, 2]) < -0.8, name  # arms hang down, legs stand
    assert not ax[body.regions == REGIONS.index("torso")].any()


def test_hem_prior_takes_a_sleeve_hem_from_its_edge():
    from deepcloth.segment.labels import _hem_prior

    rng = np.random.default_rng(1)
    key = rng.uniform(0.0, 0.5, 5000)  # from the shoulder out
    evidence = np.where(key < 0.20, 0.004, -0.004) + rng.normal(0, 0.003, len(key))
    lip = (key > 0.17) & (key < 0.19) & (rng.random(len(key)) < 0.6)
    plain = _hem_prior(key, evidence, 0.02)
    edged = _hem_prior(key, evidence, 0.02, lip)
    assert np.mean((plain > 0) == (key < 0.20)) > 0.95
    assert np.all((edged > 0) == (key < 0.19 + 1e-9)) or np.all((edged > 0) == (key < 0.19))
    # the evidence says "covered to the end" (trousers over shoes): the hem band ends them
    shoes = key > 0.45
    evidence2 = np.where(key < 0.40, 0.004, -0.004)
    evidence2[shoes] = 0.006
    lip2 = (key > 0.37) & (key < 0.39)
    assert np.all(_hem_prior(key, evidence2, 0.02) > 0)
    cut = _hem_prior(key, evidence2, 0.02, lip2, beyond=shoes)
    assert np.all((cut > 0) == (key < 0.39)) or np.all((cut > 0) == (key < 0.39 + 1e-9))


def _skirt_scan(body, outfit, seed):
    from deepcloth.synth import virtual_scan as V

    rng = np.random.default_rng(seed)
    parts, truth = V.anny_scene(
        body, V.random_shape(body, rng), V.random_pose(body, rng, "down"), outfit, seed=seed, yaw=0.5
    )
    cfg = V.ScanConfig(cameras_per_ring=6, resolution=(80, 130), poisson_depth=7)
    scan = V.virtual_scan(parts, cfg, seed=seed, truth=truth)
    seg = segment_scan(scan.vertices, scan.faces, truth["body_vertices"], body, np.asarray(truth["shape"]))
    return seg, scan.labels


@pytest.mark.parametrize("seed", [1, 2])
def test_a_dress_is_one_garment_and_a_top_over_a_skirt_is_not(body, seed):
    from dataclasses import replace

    from deepcloth.garment.types import SHOES, SKIRT
    from deepcloth.synth import virtual_scan as V

    seg, truth = _skirt_scan(body, V.OUTFITS["dress"], seed)
    assert seg.skirt and seg.dress and seg.metrics["hem"] == 0
    assert not (seg.labels == UPPER).any()  # bodice and skirt: one garment, labelled skirt
    assert iou(seg.labels, truth, SKIRT) > 0.88 and accuracy(seg.labels, truth) > 0.93
    assert iou(seg.labels, truth, SHOES) > 0.85  # a shoe covers the whole foot
    for outfit in (V.OUTFITS["tank_skirt"], replace(V.OUTFITS["tank_skirt"], tucked=True)):
        seg, truth = _skirt_scan(body, outfit, seed)
        assert seg.skirt and not seg.dress, outfit
        assert seg.metrics["hem"] == 1  # the hem (or the waistband's edge) was found
        assert iou(seg.labels, truth, UPPER) > 0.7 and iou(seg.labels, truth, SKIRT) > 0.8


def test_head_shift_recovers_the_fitted_heads_slide_from_the_face():
    from deepcloth.segment.labels import head_shift

    rng = np.random.default_rng(2)
    # face normals: a forward-facing (-Y) cap, spread to the sides and down
    n = np.stack([rng.uniform(-0.7, 0.7, 800), -np.ones(800), rng.uniform(-0.6, 0.4, 800)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    slide = np.array([0.002, 0.008, -0.004])  # the fit sits 8 mm behind the face, 4 mm too high
    d = n @ -slide + rng.normal(0, 0.001, len(n))  # bare face points: their distance to the fit
    est = head_shift(d, n)
    assert np.linalg.norm(est + slide) < 0.003
    assert np.allclose(head_shift(np.zeros(50), n[:50]), 0.0)


def test_a_coloured_scan_uses_colour_to_tell_a_tight_top_from_skin(body):
    """A long-sleeve top that fits like a second skin (2-4 mm off the body) reads as skin from its
    distance alone; the colour of the bare face says what skin looks like, and the top is not it."""
    from deepcloth.synth import virtual_scan as V

    rng = np.random.default_rng(1)
    outfit = V.HARD_OUTFITS["tight_longsleeve_pants"]
    parts, truth = V.anny_scene(
        body, V.random_shape(body, rng), V.random_pose(body, rng, "down"), outfit, seed=1, yaw=0.5
    )
    cfg = V.ScanConfig(cameras_per_ring=6, resolution=(80, 130), poisson_depth=7, colour=True)
    scan = V.virtual_scan(parts, cfg, seed=1, truth=truth)
    args = (scan.vertices, scan.faces, truth["body_vertices"], body, np.asarray(truth["shape"]))
    plain = segment_scan(*args)
    coloured = segment_scan(*args, scan.colours)
    assert coloured.metrics["colour"] == 1 and plain.metrics["colour"] == 0
    assert iou(plain.labels, scan.labels, UPPER) < 0.6  # mostly skin by geometry
    assert iou(coloured.labels, scan.labels, UPPER) > 0.9
    assert accuracy(coloured.labels, scan.labels) > accuracy(plain.labels, scan.labels) + 0.1
    off = segment_scan(*args, scan.colours, SegmentConfig(use_colour=False))
    assert np.array_equal(off.labels, plain.labels)


def test_skin_colour_distance_weighs_hue_above_brightness():
    from deepcloth.segment.labels import skin_colour_distance

    rng = np.random.default_rng(0)
    skin = np.array([0.85, 0.68, 0.56]) * rng.uniform(0.8, 1.1, (400, 1)) + rng.normal(0, 0.01, (400, 3))
    darker = skin[:50] * 0.6  # the same skin in shadow
    green = np.tile([0.2, 0.6, 0.25], (50, 1))  # a garment
    c = np.clip(np.concatenate([skin, darker, green]), 0, 1)
    sel = np.zeros(len(c), bool)
    sel[:400] = True
    dist = skin_colour_distance(c, sel)
    assert np.median(dist[:400]) < 1.5
    assert np.median(dist[400:450]) < np.median(dist[450:]) / 3
    assert dist[450:].min() > 10
    assert skin_colour_distance(c, np.zeros(len(c), bool)) is None


def _coloured_scan(body, outfit, seed):
    from deepcloth.synth import virtual_scan as V

    rng = np.random.default_rng(seed)
    parts, truth = V.anny_scene(
        body, V.random_shape(body, rng), V.random_pose(body, rng, "down"), outfit, seed=seed, yaw=0.5
    )
    cfg = V.ScanConfig(cameras_per_ring=6, resolution=(80, 130), poisson_depth=7, colour=True)
    scan = V.virtual_scan(parts, cfg, seed=seed, truth=truth)
    args = (scan.vertices, scan.faces, truth["body_vertices"], body, np.asarray(truth["shape"]))
    return segment_scan(*args, scan.colours), scan


def test_bib_overalls_are_one_lower_garment(body):
    """Bib overalls over a T-shirt: the bib and the straps, in the trousers' colour over a shirt in
    another one, are legwear — one lower garment from the chest to the ankles."""
    from deepcloth.garment.types import LOWER
    from deepcloth.geometry import components
    from deepcloth.synth import virtual_scan as V

    seg, scan = _coloured_scan(body, V.LAYERED_OUTFITS["overalls_tshirt"], 1)
    truth = scan.labels
    # the bib: truth legwear on the trunk at the height of the shirt's lower part (the straps over
    # the shoulders, 3-4 cm wide, mostly go to the shirt at this scan's resolution)
    z = scan.vertices[:, 2]
    torso = seg.region == REGIONS.index("torso")
    lo, hi = np.percentile(z[(truth == UPPER) & torso], [10, 40])
    bib = (truth == LOWER) & torso & (z > lo) & (z < hi)
    assert bib.sum() > 100
    assert np.mean(seg.labels[bib] == LOWER) > 0.75
    assert iou(seg.labels, truth, LOWER) > 0.85 and iou(seg.labels, truth, UPPER) > 0.8
    lower = seg.labels == LOWER
    _, comp = components(len(lower), edge_index=mesh_edges(scan.faces), mask=lower)
    assert np.bincount(comp[lower]).max() > 0.95 * lower.sum()  # one piece


def test_open_jacket_over_a_skirt_keeps_two_labels(body):
    from deepcloth.garment.types import SKIRT
    from deepcloth.synth import virtual_scan as V

    seg, scan = _coloured_scan(body, V.LAYERED_OUTFITS["jacket_tank_skirt"], 1)
    assert seg.skirt and not seg.dress
    assert iou(seg.labels, scan.labels, UPPER) > 0.85 and iou(seg.labels, scan.labels, SKIRT) > 0.85


def test_knee_socks_are_footwear_not_skin_or_legwear(body):
    """Knee socks under shorts, 2-3 mm off the shins, on a coloured scan through cleanup and the body
    fit as in the pipeline (the bench's ``layered`` scan 3): not skin (their colour is not the
    face's; the fitted body swells into them, so by geometry they are), not legwear (bare knees lie
    between them and the shorts): footwear, with the shoes."""
    from deepcloth.body.fit import fit_body
    from deepcloth.garment.types import LOWER, SHOES, SKIRT
    from deepcloth.scan import io, repair
    from deepcloth.synth import virtual_scan as V

    seed, i = 10, 3
    rng = np.random.default_rng([seed, i])
    shape, pose = V.random_shape(body, rng), V.random_pose(body, rng)
    outfit = V.LAYERED_OUTFITS["tshirt_shorts_kneesocks"]
    parts, truth = V.anny_scene(body, shape, pose, outfit, seed=seed * 1000 + i, yaw=float(rng.uniform(0, 2 * np.pi)))
    scan = V.virtual_scan(parts, V.ScanConfig(colour=True), seed=seed * 1000 + i, truth=truth)
    raw = io.Scan(
        vertices=scan.vertices,
        faces=scan.faces,
        kind="mesh",
        source=Path("virtual.ply"),
        format="ply",
        colors=scan.colours,
    )
    c = repair.clean(raw)
    from scipy.spatial import cKDTree

    labels = scan.labels[cKDTree(c.frame.apply(scan.vertices)).query(c.vertices)[1]]
    fit = fit_body(body, c.vertices, c.faces)
    seg = segment_scan(c.vertices, c.faces, fit.vertices, body, fit.shape, c.colors)
    socks = (labels == SHOES) & (seg.region == REGIONS.index("shin"))
    assert socks.sum() > 500
    assert np.mean(seg.labels[socks] == SHOES) > 0.9
    assert not seg.skirt and not (seg.labels == SKIRT).any()
    assert iou(seg.labels, labels, LOWER) > 0.9
    plain = segment_scan(c.vertices, c.faces, fit.vertices, body, fit.shape)
    assert np.mean(plain.labels[socks] == SHOES) < 0.5  # without colour they read as skin
