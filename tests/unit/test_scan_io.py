"""scan.io readers (every format, round trips against trimesh/open3d/pycolmap writers) and
scan.frame (units, up axis on rotated bodies, transform round trip, frame.json)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh

from deepcloth.errors import ConfigError, InputError
from deepcloth.scan.frame import UP_AXES, Frame, detect_frame, detect_units
from deepcloth.scan.io import read_scan, write_mesh
from tests.conftest import SHARED_DATA as SHARED  # noqa: E402
from tests.robustness import corpus  # noqa: E402


@pytest.fixture(scope="module")
def person():
    return corpus.person_mesh("A")


def _same_surface(scan, mesh, tol=1e-5):
    assert scan.kind == "mesh"
    assert scan.n_vertices == len(mesh.vertices) and scan.n_faces == len(mesh.faces)
    np.testing.assert_allclose(scan.vertices, mesh.vertices, atol=tol)
    np.testing.assert_array_equal(scan.faces, mesh.faces)


# ----------------------------------------------------------------------------------------------
# formats


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply_roundtrip_trimesh(tmp_path, person, encoding):
    p = tmp_path / "p.ply"
    p.write_bytes(person.export(file_type="ply", encoding=encoding))
    scan = read_scan(p)
    _same_surface(scan, person)
    assert scan.format == "ply" and scan.vertices.dtype == np.float64 and scan.faces.dtype == np.int64


def _handmade_ply(fmt: str, order: str = "<") -> bytes:
    """Two faces (a triangle and a quad), uchar colours, normals, an extra element."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]], float)
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30], [255, 255, 255]], np.uint8)
    header = (
        f"ply\nformat {fmt} 1.0\ncomment made in a test\nelement vertex 5\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 2\nproperty list uchar uint vertex_indices\nproperty int flags\n"
        "element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n"
    ).encode()
    faces = [[0, 1, 4], [0, 1, 2, 3]]
    if fmt == "ascii":
        rows = [" ".join(map(str, [*v[i], 0, 0, 1, *rgb[i]])) for i in range(5)]
        rows += [" ".join(map(str, [len(f), *f, 7])) for f in faces] + ["0 1"]
        return header + ("\n".join(rows) + "\n").encode()
    body = b"".join(struct.pack(order + "3d3f3B", *v[i], 0, 0, 1, *rgb[i]) for i in range(5))
    body += b"".join(struct.pack(order + f"B{len(f)}Ii", len(f), *f, 7) for f in faces)
    body += struct.pack(order + "ii", 0, 1)
    return header + body


@pytest.mark.parametrize("fmt,order", [("ascii", "<"), ("binary_little_endian", "<"), ("binary_big_endian", ">")])
def test_ply_handmade_mixed_polygons(tmp_path, fmt, order):
    p = tmp_path / "h.ply"
    p.write_bytes(_handmade_ply(fmt, order))
    scan = read_scan(p)
    assert scan.n_vertices == 5 and scan.n_faces == 3  # quad fan-triangulated
    np.testing.assert_array_equal(scan.faces, [[0, 1, 4], [0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(scan.colors[0], [1, 0, 0])
    np.testing.assert_allclose(scan.colors[3], [10 / 255, 20 / 255, 30 / 255])
    np.testing.assert_allclose(scan.normals, np.tile([0, 0, 1.0], (5, 1)))
    assert scan.notes["ignored_elements"] == ["edge"]


def test_ply_degenerate_faces_dropped_and_reported(tmp_path):
    p = tmp_path / "d.ply"
    body = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 0 3\n3 1 2 3\n"
    p.write_bytes(corpus._ply_header("ascii", 4, 3) + body.encode())
    scan = read_scan(p)
    assert scan.n_faces == 2 and scan.notes["degenerate_faces_dropped"] == 1


def test_obj_quads_slashes_negative_indices_colours(tmp_path):
    p = tmp_path / "q.obj"
    p.write_text(
        "# test\nmtllib nothing.mtl\no thing\n"
        "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\n"
        "vt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1 4/1/1\nf -4//1 -3//1 -1//1\nl 1 2\n"
    )
    scan = read_scan(p)
    np.testing.assert_array_equal(scan.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 3]])
    np.testing.assert_allclose(scan.colors[1], [0, 1, 0])


def test_obj_composite_from_shared_data():
    path = SHARED / "composites" / "mh_male_casualsuit01.obj"
    if not path.exists():
        pytest.skip("shared data (../shared/data/composites) is not present beside the checkout")
    scan = read_scan(path)
    assert scan.n_vertices == 17854 and scan.n_faces == 35308  # 17,654 quads and triangles, fanned
    ref = trimesh.load(path, process=False)
    np.testing.assert_allclose(scan.vertices, ref.vertices, atol=1e-9)


@pytest.mark.parametrize("ft", ["stl", "stl_ascii", "off", "glb"])
def test_mesh_formats_via_trimesh(tmp_path, person, ft):
    p = tmp_path / f"m.{ft.split('_')[0]}"
    if ft == "stl_ascii":
        p.write_bytes(trimesh.exchange.stl.export_stl_ascii(person).encode())
    else:
        person.export(p)
    scan = read_scan(p)
    assert scan.format == ft.split("_")[0]
    if ft.startswith("stl"):
        # STL stores a float32 triangle soup: corners are welded (slivers of the boolean union
        # collapse to degenerate faces, which are dropped and counted), the surface is the same
        assert scan.n_faces + scan.notes.get("degenerate_faces_dropped", 0) == len(person.faces)
        assert scan.n_vertices == len(np.unique(np.asarray(person.vertices, np.float32), axis=0))
        assert abs(trimesh.Trimesh(scan.vertices, scan.faces).area - person.area) < 1e-4
    else:
        _same_surface(scan, person)


def test_glb_scene_transform_applied():
    path = SHARED / "characters" / "cesiumman" / "CesiumMan.glb"
    if not path.exists():
        pytest.skip("shared data (../shared/data/characters) is not present beside the checkout")
    scan = read_scan(path)
    # the glb's root node turns its Z-up mesh into Y up: the tallest extent must be Y
    ext = scan.vertices.max(axis=0) - scan.vertices.min(axis=0)
    assert np.argmax(ext) == 1 and 1.4 < ext[1] < 1.6


@pytest.mark.parametrize(
    "ext,ascii_", [("pcd", True), ("pcd", False), ("ply", False), ("xyz", True), ("xyzn", True), ("xyzrgb", True)]
)
def test_point_clouds_via_open3d(tmp_path, person, ext, ascii_):
    import open3d as o3d

    pts, fi = trimesh.sample.sample_surface_even(person, 2000, seed=1)
    rng = np.random.default_rng(0)
    cols = rng.random((len(pts), 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(person.face_normals[fi])
    pcd.colors = o3d.utility.Vector3dVector(cols)
    p = tmp_path / f"c.{ext}"
    assert o3d.io.write_point_cloud(str(p), pcd, write_ascii=ascii_)
    scan = read_scan(p)
    assert scan.kind == "points" and scan.n_faces == 0 and scan.n_vertices == len(pts)
    np.testing.assert_allclose(scan.vertices, pts, atol=1e-5)
    if ext in ("pcd", "ply", "xyzn"):
        np.testing.assert_allclose(scan.normals, person.face_normals[fi], atol=1e-5)
    if ext in ("pcd", "ply", "xyzrgb"):
        np.testing.assert_allclose(scan.colors, cols, atol=1 / 255 + 1e-6)


def test_pcd_nan_points_of_organised_cloud_dropped(tmp_path):
    p = tmp_path / "o.pcd"
    rows = "\n".join(f"{x} {x * 2} 1" for x in range(5)) + "\nnan nan nan\n"
    p.write_text(
        "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 6\nHEIGHT 1\n"
        "POINTS 6\nDATA ascii\n" + rows
    )
    scan = read_scan(p)
    assert scan.n_vertices == 5 and scan.notes["invalid_points_dropped"] == 1


def _colmap_model(folder: Path, text: bool = False) -> np.ndarray:
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48, params=[40, 32, 24], camera_id=1))
    pts = corpus.person_mesh().vertices[::7]
    for x in pts:
        rec.add_point3D(np.asarray(x, float), pycolmap.Track(), np.array([200, 100, 50], np.uint8))
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write)(str(folder))
    return pts


@pytest.mark.parametrize("text", [False, True])
def test_colmap_workspace_and_sparse_folder(tmp_path, text):
    pts = _colmap_model(tmp_path / "ws" / "sparse" / "0", text=text)
    for folder in (tmp_path / "ws", tmp_path / "ws" / "sparse" / "0"):
        scan = read_scan(folder)
        assert scan.format == "colmap" and scan.kind == "points" and scan.n_vertices == len(pts)
        order = np.lexsort(scan.vertices.T)
        np.testing.assert_allclose(scan.vertices[order], pts[np.lexsort(pts.T)], atol=1e-9)
        np.testing.assert_allclose(scan.colors[0], [200 / 255, 100 / 255, 50 / 255])


def test_colmap_prefers_dense_fused_ply(tmp_path, person):
    _colmap_model(tmp_path / "ws" / "sparse" / "0")
    (tmp_path / "ws" / "dense").mkdir()
    cloud = trimesh.PointCloud(person.vertices)
    (tmp_path / "ws" / "dense" / "fused.ply").write_bytes(cloud.export(file_type="ply"))
    scan = read_scan(tmp_path / "ws")
    assert scan.format == "colmap" and scan.n_vertices == len(person.vertices)
    assert "dense" in scan.notes["colmap"]


def test_write_mesh_roundtrip(tmp_path, person):
    cols = np.random.default_rng(2).random((len(person.vertices), 3))
    p = write_mesh(tmp_path / "w.ply", person.vertices, person.faces, person.vertex_normals, cols)
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian")
    scan = read_scan(p)
    _same_surface(scan, person)
    np.testing.assert_allclose(scan.colors, cols, atol=0.5 / 255 + 1e-9)
    np.testing.assert_allclose(scan.normals, person.vertex_normals, atol=1e-6)


def test_absurd_sizes_rejected(tmp_path, person):
    huge = tmp_path / "huge.obj"
    corpus.to_user_frame(person, "+z", 1e7).export(huge)
    with pytest.raises(InputError, match="too large"):
        read_scan(huge)


# ----------------------------------------------------------------------------------------------
# frame


@pytest.mark.parametrize("pose", ["A", "T"])
@pytest.mark.parametrize("up", UP_AXES)
def test_up_axis_detected_on_rotated_bodies(pose, up):
    body = corpus.person_mesh(pose)
    user = corpus.to_user_frame(body, up, 1.0)
    frame = detect_frame(user.vertices, user.faces)
    assert frame.up == up and frame.up_source == "auto"
    assert frame.up_confidence > 0.5
    # in the pipeline frame the body stands on z = 0 with its head up at 1.75 m
    v = frame.apply(user.vertices)
    assert abs(v[:, 2].min()) < 1e-9 and abs(v[:, 2].max() - 1.75) < 1e-6
    head = v[v[:, 2] > 1.6]
    assert np.abs(head[:, 0]).max() < 0.15  # the head (not a foot) is at the top


@pytest.mark.parametrize("unit,scale", [("m", 1.0), ("dm", 10.0), ("cm", 100.0), ("mm", 1000.0)])
def test_units_detected(unit, scale):
    body = corpus.to_user_frame(corpus.person_mesh(), "+y", scale)
    frame = detect_frame(body.vertices, body.faces)
    assert frame.units == unit and frame.up == "+y" and frame.units_confidence == 1.0
    assert abs(frame.height_m - 1.75) < 1e-3


def test_units_for_child_and_odd_sizes():
    pts = np.array([[0, 0, 0], [0.3, 0.2, 90.0]])  # a 0.9 m child in cm
    assert detect_units(pts)[0] == "cm"
    unit, conf = detect_units(np.array([[0, 0, 0], [0, 0, 3.5]]))  # 3.5 units: nothing fits
    assert unit == "m" and conf < 0.5


def test_overrides_win_and_bad_overrides_refused():
    body = corpus.to_user_frame(corpus.person_mesh(), "+y", 1000.0)
    frame = detect_frame(body.vertices, body.faces, units="cm", up="-x")
    assert (frame.units, frame.up, frame.units_source, frame.up_source) == ("cm", "-x", "config", "config")
    with pytest.raises(ConfigError):
        detect_frame(body.vertices, units="inch")
    with pytest.raises(ConfigError):
        detect_frame(body.vertices, up="y")


@pytest.mark.parametrize("up", UP_AXES)
@pytest.mark.parametrize("unit", ["m", "mm"])
def test_transform_roundtrip(tmp_path, up, unit):
    frame = Frame(unit, up, (0.3, -0.2, 1.1))
    np.testing.assert_allclose(frame.to_user @ frame.to_pipeline, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(frame.to_pipeline @ frame.to_user, np.eye(4), atol=1e-12)
    assert np.isclose(np.linalg.det(frame.to_pipeline[:3, :3]), frame.scale**3)  # proper rotation
    pts = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_allclose(frame.invert(frame.apply(pts)), pts, atol=1e-9)
    homog = np.c_[pts, np.ones(len(pts))] @ frame.to_pipeline.T
    np.testing.assert_allclose(homog[:, :3], frame.apply(pts), atol=1e-12)
    back = Frame.load(frame.save(tmp_path / "frame.json"))
    assert back == frame
    d = json.loads((tmp_path / "frame.json").read_text())
    np.testing.assert_allclose(np.array(d["to_user"]) @ np.array(d["to_pipeline"]), np.eye(4), atol=1e-12)


def test_frame_json_malformed(tmp_path):
    p = tmp_path / "frame.json"
    p.write_text('{"units": "furlong", "up": "+z", "translation": [0, 0, 0]}')
    with pytest.raises(InputError):
        Frame.load(p)


def test_up_axis_and_units_on_anny_body():
    anny = pytest.importorskip("anny")
    model = anny.Anny()
    out = model()
    body = trimesh.Trimesh(
        out["vertices"][0].detach().cpu().numpy().astype(np.float64),
        np.asarray(model.get_triangular_faces(), dtype=np.int64),
        process=False,
    )
    for up in UP_AXES:
        for unit, scale in (("m", 1.0), ("cm", 100.0)):
            user = corpus.to_user_frame(body, up, scale)
            frame = detect_frame(user.vertices, user.faces)
            assert (frame.up, frame.units) == (up, unit)
