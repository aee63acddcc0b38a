"""Procedural garments: every kind is a manifold surface outside the body; style parameters change
the topology (sleeves, front opening); mesh clipping; plan determinism and splits; shard round trip."""

from __future__ import annotations

import numpy as np
import pytest

from deepcloth.errors import InputError, StorageError
from deepcloth.garment.types import SYNTH_KINDS
from deepcloth.geometry import MeshScene, edges
from deepcloth.synth import dataset as D
from deepcloth.synth import garments as G


@pytest.fixture(scope="module")
def body():
    from deepcloth.body import BodyConfig, load_body

    b = load_body(BodyConfig())  # the one rig
    return b, b.tpose_vertices(), G.Landmarks.from_body(b)


def _build(body, kind, style, n=500):
    b, v, lm = body
    return G.build_garment(kind, style, v, b.faces, lm, target_vertices=n, voxel=0.016)


MID = {k: {p: 0.5 for p in names} for k, names in G.STYLE_PARAMS.items()}


@pytest.mark.parametrize("kind", SYNTH_KINDS)
def test_each_kind_is_manifold_and_outside_the_body(body, kind):
    b, v, _ = body
    g = _build(body, kind, MID[kind])
    rep = G.manifold_report(g.vertices, g.faces)
    assert rep["manifold"] and rep["degenerate_faces"] <= 2, rep
    expected_loops = {"upper": 4, "pants": 3, "skirt": 2, "dress": 4, "jumpsuit": 5}[kind]
    assert rep["boundary_loops"] == expected_loops
    assert 300 < len(g.vertices) < 900
    sd = MeshScene(v, b.faces).signed_distance(g.vertices)
    assert sd.min() > 0.002  # starts outside the body, with clearance
    assert g.style == MID[kind] and g.label
    if kind in ("pants", "skirt"):
        assert len(g.pinned) > 10
        assert g.vertices[g.pinned, 2].min() > g.vertices[:, 2].max() - 0.05  # pins at the waistband
    # outward orientation: face normals point away from the body
    c = g.vertices[g.faces].mean(axis=1)
    fn = np.cross(
        g.vertices[g.faces[:, 1]] - g.vertices[g.faces[:, 0]], g.vertices[g.faces[:, 2]] - g.vertices[g.faces[:, 0]]
    )
    cp = MeshScene(v, b.faces).closest(c).point
    assert np.mean(np.einsum("ij,ij->i", fn, c - cp) > 0) > 0.9


def test_style_changes_topology_and_extent(body):
    base = dict(MID["upper"], opening=0.0, sleeve=0.5)
    closed = _build(body, "upper", base)
    opened = _build(body, "upper", dict(base, opening=1.0))
    sleeveless = _build(body, "upper", dict(base, sleeve=0.0))
    longer = _build(body, "upper", dict(base, sleeve=1.0))
    assert G.manifold_report(closed.vertices, closed.faces)["boundary_loops"] == 4
    assert G.manifold_report(opened.vertices, opened.faces)["boundary_loops"] == 3  # neck and hem joined
    assert np.abs(sleeveless.vertices[:, 0]).max() < 0.25  # armholes, no sleeves
    assert np.abs(longer.vertices[:, 0]).max() > np.abs(closed.vertices[:, 0]).max() + 0.15
    short_pants = _build(body, "pants", dict(MID["pants"], leg=0.0))
    long_pants = _build(body, "pants", dict(MID["pants"], leg=1.0))
    assert long_pants.vertices[:, 2].min() < short_pants.vertices[:, 2].min() - 0.3


def test_clip_mesh_cuts_along_the_level_set():
    xs, ys = np.meshgrid(np.linspace(0, 1, 11), np.linspace(0, 1, 11))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(121)], 1)
    f = []
    for i in range(10):
        for j in range(10):
            a = i * 11 + j
            f += [[a, a + 1, a + 12], [a, a + 12, a + 11]]
    f = np.array(f)
    cv, cf = G.clip_mesh(v, f, 0.43 - v[:, 0])
    assert cv[:, 0].max() == pytest.approx(0.43)
    area = np.linalg.norm(np.cross(cv[cf[:, 1]] - cv[cf[:, 0]], cv[cf[:, 2]] - cv[cf[:, 0]]), axis=1).sum() / 2
    assert area == pytest.approx(0.43, rel=1e-9)
    assert G.manifold_report(cv, cf)["manifold"]


def test_every_kind_has_its_share_of_each_split():
    plan = D.Plan(garments=50)
    specs = [D.garment_spec(plan, i) for i in range(50)]
    for split in ("test", "val"):
        kinds = [x.kind for x in specs if x.split == split]
        assert sorted(kinds) == sorted(plan.kinds), (split, kinds)  # one of each kind per 50 garments
    assert [x.split for x in specs].count("test") == 5  # one in ten, as before
    # a one-kind plan: test at 9 mod 10, val at 8 mod 10, as before
    one = D.Plan(garments=20, kinds=("pants",))
    assert [D.garment_spec(one, i).split for i in (8, 9, 18, 19)] == ["val", "test", "val", "test"]


def test_plan_is_deterministic_and_split_by_garment_body_motion():
    plan = D.Plan(seed=7, garments=100, sequences_per_garment=2)
    a = [D.garment_spec(plan, i) for i in range(100)]
    b = [D.garment_spec(plan, i) for i in range(100)]
    assert [x.style for x in a] == [x.style for x in b] and [x.body_shape for x in a] == [x.body_shape for x in b]
    assert D.garment_spec(D.Plan(seed=8), 0).style != a[0].style
    splits = {s.split for s in a}
    assert splits == {"train", "val", "test"}
    # every garment has its own body
    assert len({tuple(x.body_shape.values()) for x in a}) == 100
    n = len(plan.kinds)
    train_motions = {q.motion for i in range(100) if D.split_of(i, n) != "test" for q in D.sequence_specs(plan, i)}
    test_motions = {q.motion for i in range(100) if D.split_of(i, n) == "test" for q in D.sequence_specs(plan, i)}
    assert test_motions - train_motions  # at least one unseen motion
    assert not train_motions & set(plan.test_motions)
    for x in a:
        for k, (lo, hi) in D.PHENOTYPE_RANGES.items():
            assert lo <= x.body_shape[k] <= hi


def test_unknown_kind_and_missing_style(body):
    with pytest.raises(InputError):
        G.sample_style("cape", np.random.default_rng(0))
    with pytest.raises(InputError):
        _build(body, "upper", {"sleeve": 0.5})


def test_shards_round_trip(tmp_path):
    arrays = dict(
        a=np.arange(12, dtype=np.float32).reshape(3, 4),
        kind=np.array("skirt"),
        names=np.array(["x", "yy"]),
        i=np.array([1, 2], np.int64),
    )
    h1 = D.write_shard(tmp_path / "s.npz", arrays)
    h2 = D.write_shard(tmp_path / "t.npz", arrays)
    assert h1 == h2 == D.sha256_file(tmp_path / "s.npz")  # deterministic bytes
    back = D.read_shard(tmp_path / "s.npz")
    assert set(back) == set(arrays)
    for k in arrays:
        assert back[k].dtype == arrays[k].dtype and np.array_equal(back[k], arrays[k])
    with pytest.raises(StorageError):
        D.write_shard(tmp_path / "bad.npz", dict(o=np.array([{"a": 1}], dtype=object)))
    assert not list(tmp_path.glob(".*.tmp"))


def test_synth_init_cli_writes_and_guards_the_plan(tmp_path):
    from typer.testing import CliRunner

    from deepcloth.commands.synth import app
    from deepcloth.errors import UsageError

    runner = CliRunner()
    out = tmp_path / "ds"
    r = runner.invoke(app, ["init", str(out), "--garments", "3", "--kinds", "upper,skirt", "--seed", "4"])
    assert r.exit_code == 0, r.output
    plan = D.load_plan(out)
    assert plan.garments == 3 and plan.kinds == ("upper", "skirt") and plan.seed == 4
    assert runner.invoke(app, ["init", str(out), "--garments", "3", "--kinds", "upper,skirt"]).exit_code == 0
    r = runner.invoke(app, ["init", str(out), "--garments", "5"])  # the same plan with more garments grows
    assert r.exit_code == 0, r.output
    assert D.load_plan(out).garments == 5 and D.load_plan(out).seed == 4
    for other in (["--garments", "2"], ["--seed", "9"]):  # shrinking or changing anything else is refused
        r = runner.invoke(app, ["init", str(out), *other])
        assert isinstance(r.exception, UsageError)
    assert D.load_plan(out).garments == 5


def test_covered_vertices_mark_what_the_garment_hides(body):
    from deepcloth.synth.simulate import covered_vertices

    b, v, _ = body
    g = _build(body, "pants", MID["pants"])
    cov = covered_vertices(g.vertices, g.faces, v)
    z = v[:, 2]
    legs = (z < g.vertices[:, 2].max() - 0.05) & (z > g.vertices[:, 2].min() + 0.05) & (np.abs(v[:, 0]) < 0.3)
    assert cov[legs].mean() > 0.8
    assert not cov[z > 0.3].any()  # chest, arms, head are not under the pants


def test_neck_hole_stays_inside_the_shoulders(body):
    # a hole reaching the shoulders lets a top slide off once the arms come down
    _, _, lm = body
    widest = dict(MID["upper"], looseness=1.0, neck_width=1.0)
    g = _build(body, "upper", widest)
    to_shoulder = min(abs(lm.shoulder[s][0] - lm.neck[0]) for s in ("l", "r"))
    assert g.physical["neck_radius"] < to_shoulder - 0.04
    narrow = _build(body, "upper", dict(widest, neck_width=0.0))
    assert narrow.physical["neck_radius"] < g.physical["neck_radius"]


def test_collapse_short_edges_keeps_a_manifold_and_its_border():
    # a 6 x 6 grid whose border vertex 1 sits 0.5 mm from vertex 0 (the sliver a level-set cut leaves)
    n = 6
    v = np.array([[x, y, 0.0] for y in range(n) for x in range(n)], dtype=np.float64) * 0.01
    f = np.array(
        [[y * n + x, y * n + x + 1, (y + 1) * n + x + 1] for y in range(n - 1) for x in range(n - 1)]
        + [[y * n + x, (y + 1) * n + x + 1, (y + 1) * n + x] for y in range(n - 1) for x in range(n - 1)]
    )
    v[1] = [0.0005, 0.0, 0.0]
    v2, f2 = G.collapse_short_edges(v, f, 0.003)
    e = edges(f2)
    assert np.linalg.norm(v2[e[:, 0]] - v2[e[:, 1]], axis=1).min() > 0.003
    assert len(v2) == len(v) - 1 and G.manifold_report(v2, f2)["manifold"]
    assert G.manifold_report(v2, f2)["boundary_loops"] == 1
    # the corner stays where it was (border vertices keep their place)
    assert np.linalg.norm(v2, axis=1).min() < 0.0003
    # nothing short: unchanged
    v3, f3 = G.collapse_short_edges(v2, f2, 0.003)
    assert len(v3) == len(v2) and len(f3) == len(f2)


def test_cli_options_read_the_dataclass_defaults_and_docs():
    import dataclasses

    from deepcloth.commands.synth import dataclass_fields
    from deepcloth.synth.virtual_scan import ScanConfig

    for module, cls in (("deepcloth.synth.dataset", D.Plan), ("deepcloth.synth.virtual_scan", ScanConfig)):
        read = dataclass_fields(module, cls.__name__)
        assert set(read) == {f.name for f in dataclasses.fields(cls)}
        for f in dataclasses.fields(cls):
            default, doc = read[f.name]
            assert doc, f.name
            if isinstance(default, str) and not isinstance(f.default, str):
                continue  # a constant's name (Plan.kinds = SYNTH_KINDS)
            assert default == f.default, f.name
