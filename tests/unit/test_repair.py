"""scan.repair: floating pieces, duplicate and degenerate faces, close vertices, non-manifold
edges, decimation, point-cloud reconstruction, the report; and the cleanup stage end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from deepcloth.errors import ConfigError, InputError
from deepcloth.pipeline.config import build_section, field_docs
from deepcloth.pipeline.stage import Context, check_stage_module
from deepcloth.scan.io import Scan, read_scan
from deepcloth.scan.repair import CleanConfig, clean, reconstruct_points, repair_mesh, small_components
from deepcloth.stages import cleanup
from tests.conftest import SHARED_DATA as SHARED  # noqa: E402
from tests.robustness import corpus  # noqa: E402


@pytest.fixture(scope="module")
def person():
    return corpus.person_mesh("A")


def _scan(v, f, kind="mesh"):
    return Scan(np.asarray(v, float), np.asarray(f, np.int64).reshape(-1, 3), kind, Path("test.ply"), "ply")


def test_floating_piece_and_duplicate_faces_removed(person):
    blob = trimesh.creation.icosphere(subdivisions=1, radius=0.02)
    blob.apply_translation([0.6, 0.3, 1.0])  # a floating bit of scanner noise
    v = np.concatenate([person.vertices, blob.vertices])
    f = np.concatenate([person.faces, blob.faces + len(person.vertices), person.faces[:25]])  # 25 duplicates
    steps: dict = {}
    vv, ff, nn, cc = repair_mesh(v, f, None, steps)
    assert steps["duplicate_faces"]["faces_removed"] == 25
    assert steps["small_components"]["components_removed"] == 1
    assert steps["small_components"]["faces_removed"] == len(blob.faces)
    assert len(ff) <= len(person.faces)
    assert vv[:, 0].max() < 0.55  # the blob at x = 0.6 is gone
    assert cc is None and nn.shape == vv.shape
    np.testing.assert_allclose(np.linalg.norm(nn, axis=1), 1.0, atol=1e-9)


def test_close_vertices_merged_and_zero_area_faces_dropped():
    # two triangles sharing an edge whose shared vertices are duplicated 0.01 mm apart
    v = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1.00001, 0, 0], [0, 1.00001, 0], [1, 1, 0], [2, 2, 0], [3, 3, 0], [4, 4, 0]],
        float,
    )
    f = np.array([[0, 1, 2], [3, 5, 4], [6, 7, 8]])  # the last one has zero area
    steps: dict = {}
    vv, ff, _, _ = repair_mesh(v, f, None, steps, merge_distance=1e-4, min_component_fraction=0.0)
    assert steps["merge_close_vertices"]["vertices_removed"] == 2
    assert steps["degenerate_faces"]["faces_removed"] == 1
    assert len(ff) == 2 and len(vv) == 4


def test_non_manifold_edge_repaired():
    # three triangles on one edge (a fin): a non-manifold edge
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]], float)
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    steps: dict = {}
    vv, ff, _, _ = repair_mesh(v, f, None, steps, min_component_fraction=0.0)
    assert steps["non_manifold"]["faces_removed"] >= 1
    edges = np.sort(np.concatenate([ff[:, [0, 1]], ff[:, [1, 2]], ff[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() <= 2


def test_small_components_by_area():
    a = trimesh.creation.box(extents=[1, 1, 1])
    b = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    b.apply_translation([3, 0, 0])
    m = trimesh.util.concatenate([a, b])
    drop, n = small_components(np.asarray(m.vertices), np.asarray(m.faces), 0.01)
    assert n == 1 and drop.sum() == 12 and drop[len(a.faces) :].all()
    drop, n = small_components(np.asarray(m.vertices), np.asarray(m.faces), 0.001)
    assert n == 0


def test_decimation_to_face_budget_keeps_shape(person):
    fine = person.subdivide()
    steps: dict = {}
    vv, ff, _, _ = repair_mesh(fine.vertices, fine.faces, None, steps, target_faces=2000)
    assert 1900 <= len(ff) <= 2000
    assert steps["decimate"]["faces_removed"] > 0
    out = trimesh.Trimesh(vv, ff, process=False)
    assert abs(out.area - fine.area) / fine.area < 0.05
    assert np.abs(out.bounds - fine.bounds).max() < 0.02


def test_orientation_made_outward(person):
    inverted = person.faces[:, ::-1]
    steps: dict = {}
    vv, ff, nn, _ = repair_mesh(person.vertices, inverted, None, steps)
    assert steps["normals"]["orientation_flipped"] == 1
    assert trimesh.Trimesh(vv, ff, process=False).volume > 0
    # normals at the top of the head point up
    assert nn[np.argmax(vv[:, 2])][2] > 0.9


def test_colours_survive_repair(person):
    cols = np.tile([0.2, 0.4, 0.6], (len(person.vertices), 1))
    _, _, _, cc = repair_mesh(person.vertices, person.faces, cols, {})
    np.testing.assert_allclose(cc, np.broadcast_to([0.2, 0.4, 0.6], cc.shape), atol=2e-3)


def test_point_cloud_reconstruction_with_outliers_and_no_normals(person):
    pts, _ = trimesh.sample.sample_surface_even(person, 8000, seed=4)
    rng = np.random.default_rng(5)
    noise = rng.uniform([-1, -1, 0], [1, 1, 2], size=(40, 3))  # stray points in the room
    steps: dict = {}
    v, f, _ = reconstruct_points(np.concatenate([pts, noise]), None, None, steps, poisson_depth=7)
    assert steps["outliers"]["points_removed"] >= 30
    assert steps["normals_estimate"]["estimated"] is True
    rec = trimesh.Trimesh(v, f, process=False)
    # the reconstruction lies on the person: mean distance of its vertices to the true surface
    _, dist, _ = trimesh.proximity.closest_point(person, rec.vertices[::10])
    assert np.median(dist) < 0.01
    # and it is not inside out anywhere: face normals agree with the true surface's
    centres = rec.triangles_center[::10]
    _, _, tri = trimesh.proximity.closest_point(person, centres)
    agree = np.einsum("ij,ij->i", rec.face_normals[::10], person.face_normals[tri]) > 0
    assert agree.mean() > 0.97
    # the same points give the same surface, bit for bit (the cache and R27 rely on it)
    v2, f2, _ = reconstruct_points(np.concatenate([pts, noise]), None, None, {}, poisson_depth=7)
    assert np.array_equal(v, v2) and np.array_equal(f, f2)


def test_too_few_points_refused():
    with pytest.raises(InputError, match="usable points"):
        reconstruct_points(np.random.default_rng(0).random((50, 3)), None, None, {})


def test_clean_report_fields(person):
    user = corpus.to_user_frame(person, "-x", 100.0)  # cm, -X up
    out = clean(_scan(user.vertices, user.faces))
    r = out.report
    for key in (
        "input_vertices",
        "input_faces",
        "output_vertices",
        "output_faces",
        "bbox_min",
        "bbox_max",
        "units",
        "up",
        "units_confidence",
        "up_confidence",
        "steps",
        "seconds",
        "height_m",
    ):
        assert key in r
    assert (r["units"], r["up"]) == ("cm", "-x")
    assert r["bbox_min"][2] == 0.0 and abs(r["bbox_min"][0] + r["bbox_max"][0]) < 1e-9
    # the recorded frame maps the user's file onto the cleaned mesh
    np.testing.assert_allclose(out.frame.apply(user.vertices).min(axis=0), out.vertices.min(axis=0), atol=1e-3)
    np.testing.assert_allclose(out.frame.invert(out.vertices).max(axis=0), user.vertices.max(axis=0), atol=0.1)
    json.dumps(r)  # the report is JSON-able


def test_bad_options_are_config_errors(person):
    with pytest.raises(ConfigError, match="poisson_depth"):
        clean(_scan(person.vertices, person.faces), poisson_depth=40)
    with pytest.raises(ConfigError, match="max_points"):
        clean(_scan(person.vertices, person.faces), CleanConfig(max_points=10))
    with pytest.raises(ConfigError, match="target_faces"):
        build_section(cleanup.Config, {"target_faces": 10}, "cleanup")


# ----------------------------------------------------------------------------------------------
# the stage


def test_stage_contract():
    check_stage_module(cleanup)
    assert cleanup.NAME == "cleanup" and cleanup.VERSION == 1 and cleanup.SECTIONS == ()
    assert cleanup.INPUTS == {"scan": "user"}
    assert cleanup.OUTPUTS == {"mesh": "mesh.ply", "frame": "frame.json", "report": "report.json"}
    docs = field_docs(cleanup.Config)
    assert set(docs) == {f.name for f in dataclasses.fields(cleanup.Config)}
    assert cleanup.Config is CleanConfig  # the stage reuses the library's config


def test_stage_run_writes_outputs(tmp_path):
    scan = corpus.write_mm_scan(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    seen = []

    class _Bar:
        def __init__(self, desc, total):
            seen.append(desc)

        def __enter__(self):
            return lambda n=1: None

        def __exit__(self, *exc):
            return False

    metrics = cleanup.run({"scan": scan}, cleanup.Config(target_faces=1000), out, Context(progress_factory=_Bar))
    assert {p.name for p in out.iterdir()} == set(cleanup.OUTPUTS.values())
    mesh = read_scan(out / "mesh.ply")
    assert mesh.n_faces <= 1000 and mesh.normals is not None
    assert abs(mesh.vertices[:, 2].max() - 1.75) < 0.01 and abs(mesh.vertices[:, 2].min()) < 1e-6
    frame = json.loads((out / "frame.json").read_text())
    assert frame["units"] == "mm" and frame["up"] == "+z"
    report = json.loads((out / "report.json").read_text())
    assert report["output_faces"] == metrics["faces"] == mesh.n_faces
    assert metrics["units"] == "mm" and metrics["up"] == "+z" and metrics["decimate_faces_removed"] > 0
    assert all(isinstance(v, (int, float)) or (isinstance(v, str) and len(v) < 40) for v in metrics.values())
    assert "reading the scan" in seen and "repairing the mesh" in seen


def test_stage_on_composite_y_up(tmp_path):
    path = SHARED / "composites" / "mh_male_casualsuit01.obj"
    if not path.exists():
        pytest.skip("shared data (../shared/data/composites) is not present beside the checkout")
    metrics = cleanup.run({"scan": path}, cleanup.Config(), tmp_path, Context())
    assert metrics["units"] == "m" and metrics["up"] == "+y"
    assert abs(metrics["height_m"] - 1.673) < 0.005
    assert metrics["faces"] == 35308  # a clean input loses nothing


def test_clean_point_cloud_with_room_clutter_in_mm_y_up(person):
    """Stray points are removed before units and up axis are measured, so clutter around the
    person does not spoil the frame."""
    pts, _ = trimesh.sample.sample_surface_even(person, 12000, seed=2)
    clutter = np.random.default_rng(0).uniform([-2, -2, -0.5], [2, 2, 3], size=(200, 3))
    user = corpus.to_user_frame(trimesh.PointCloud(np.concatenate([pts, clutter])), "+y", 1000.0)
    out = clean(_scan(user.vertices, np.zeros((0, 3)), kind="points"), CleanConfig(poisson_depth=7))
    assert (out.frame.units, out.frame.up) == ("mm", "+y")
    assert out.report["steps"]["outliers"]["points_removed"] >= 190
    assert abs(out.report["height_m"] - 1.75) < 0.03
    assert np.abs(out.vertices[:, :2]).max() < 0.6  # no clutter left in the mesh


def test_stage_warns_on_uncertain_units(tmp_path, caplog):
    odd = corpus.to_user_frame(corpus.person_mesh(), "+z", 2.0)  # 3.5 units tall: no unit fits
    path = tmp_path / "odd.ply"
    odd.export(path, file_type="ply", encoding="binary")
    out = tmp_path / "out"
    out.mkdir()
    with caplog.at_level("WARNING", logger="deepcloth"):
        metrics = cleanup.run({"scan": path}, cleanup.Config(), out, Context())
    assert metrics["units_confidence"] < cleanup.LOW_CONFIDENCE
    assert "units are uncertain" in caplog.text and "cleanup.units" in caplog.text
    assert "up axis is uncertain" not in caplog.text


def test_a_large_mesh_is_thinned_first_with_a_warning(person, caplog):
    """cleanup.prethin_faces: a mesh far above the face budget is thinned by fast quadric
    simplification before repair (said in the log), and keeps its shape and a clean topology."""
    import logging

    fine = person.subdivide().subdivide()
    cfg = CleanConfig(units="m", up="+z", target_faces=2000, prethin_faces=8000)
    with caplog.at_level(logging.WARNING, logger="deepcloth.cleanup"):
        out = clean(_scan(fine.vertices, fine.faces), cfg)
    assert "thinned to" in caplog.text and f"{len(fine.faces):,}" in caplog.text
    steps = out.report["steps"]
    assert steps["prethin"]["faces_removed"] > len(fine.faces) - 4100
    assert 1800 <= len(out.faces) <= 2000
    m = trimesh.Trimesh(out.vertices, out.faces, process=False)
    assert abs(m.area - fine.area) / fine.area < 0.05 and m.is_winding_consistent
    # small meshes never take the fast path
    plain = clean(_scan(person.vertices, person.faces), dataclasses.replace(cfg, target_faces=0))
    assert "prethin" not in plain.report["steps"]


@pytest.mark.slow
def test_a_5m_vertex_scan_cleans_in_bounded_time_and_memory(tmp_path):
    """R18: a generated 4.5M-vertex, 9M-face scan (the bundled example subdivided four times) goes
    through cleanup in a subprocess under 3 GB peak RSS and 60 s (measured 1.8 GB, ~40 s on 2 cores:
    vertex clustering before the quadric thinning), and the cleaned mesh is still the person."""
    import subprocess
    import sys

    from tests.conftest import EXAMPLE_SCAN

    m = trimesh.load(EXAMPLE_SCAN, process=False)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    for _ in range(4):
        v, f = trimesh.remesh.subdivide(v, f)
    big = tmp_path / "big.ply"
    trimesh.Trimesh(v, f, process=False).export(big)
    code = (
        "import resource, sys, time; from deepcloth.scan import io, repair; t = time.perf_counter(); "
        f"c = repair.clean(io.read_scan({str(big)!r})); "
        "print(len(c.faces), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter() - t, "
        "c.report['steps']['prethin']['clustered']['voxel_mm'], c.report['height_m'])"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    faces, rss_kb, seconds, voxel_mm, height = r.stdout.split()
    assert int(faces) <= 200_000 and int(rss_kb) < 3 * 1024 * 1024 and float(seconds) < 60, r.stdout
    assert 0.5 < float(voxel_mm) < 3 and 1.5 < float(height) < 2.0, r.stdout
