"""Blender reads what deepcloth.export writes: the GLB through Blender's own glTF importer (object
names, vertex counts, one shape key per frame, the animated frame range, and the evaluated
positions at a frame), and PC2 / MDD through the Mesh Cache modifier on a mesh of the same vertex
order. Needs Blender as a module: ``pip install "deepcloth[blender]"`` (bpy 5.0.1, Python 3.11)."""

from __future__ import annotations

import numpy as np
import pytest

from deepcloth.export import AnimatedMesh, write_animated_glb, write_mdd, write_pc2

pytestmark = pytest.mark.slow

bpy = pytest.importorskip(
    "bpy", reason="Blender as a Python module (bpy) is not installed: pip install 'deepcloth[blender]'"
)

FPS = 24


def _sheet(rows: int, cols: int, t: int, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """An open (rows x cols) grid in the x-z plane (a garment-like open surface), waving in y."""
    u, v = np.meshgrid(np.linspace(0.0, 0.6, cols), np.linspace(0.8, 1.6, rows))
    base = np.stack([u.ravel(), np.zeros(u.size), v.ravel()], axis=1)
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    k = np.arange(t)[:, None]
    frames = np.repeat(base[None], t, axis=0)
    frames[..., 1] = 0.05 * np.sin(0.4 * k + phase + 6.0 * base[None, :, 0])  # forward / back wave
    frames[..., 2] += 0.01 * k  # and a slow rise (Z is up)
    return faces, frames


def _reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = FPS
    bpy.context.scene.render.fps_base = 1.0


def _evaluated_positions(obj, frame: int) -> np.ndarray:
    scene = bpy.context.scene
    scene.frame_set(frame)
    deps = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(deps)
    mesh = ev.to_mesh()
    co = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    co = co.reshape(-1, 3)
    m = np.array(obj.matrix_world)
    return co @ m[:3, :3].T + m[:3, 3]


@pytest.fixture
def scene(tmp_path):
    t = 9
    meshes = [
        AnimatedMesh("body", *_sheet(12, 10, t, 0.0), color=(0.8, 0.6, 0.5)),
        AnimatedMesh("upper", *_sheet(8, 9, t, 1.0), color=(0.1, 0.2, 0.7)),
    ]
    meshes[1].uv = np.random.default_rng(0).random((len(meshes[1].frames[0]), 2))
    return meshes, write_animated_glb(tmp_path / "anim.glb", meshes, FPS)


def test_blender_imports_the_animated_glb(scene):
    meshes, path = scene
    _reset()
    assert bpy.ops.import_scene.gltf(filepath=str(path)) == {"FINISHED"}
    objs = {o.name: o for o in bpy.data.objects if o.type == "MESH"}
    assert sorted(objs) == ["body", "upper"]
    for m in meshes:
        obj = objs[m.name]
        t, n = m.frames.shape[:2]
        assert len(obj.data.vertices) == n
        assert len(obj.data.polygons) == len(m.faces)
        keys = obj.data.shape_keys.key_blocks
        assert len(keys) == t  # the basis (frame 0) and one key per later frame
        assert [k.name for k in keys[1:]] == [f"frame_{k:04d}" for k in range(1, t)]
        action = obj.data.shape_keys.animation_data.action
        lo, hi = action.frame_range
        assert hi - lo == pytest.approx(t - 1)
        mat = obj.data.materials[0]
        assert mat.name.startswith(m.name) and mat.use_backface_culling is False
        base_color = mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value
        assert np.allclose(base_color[:3], m.color, atol=1e-6)
        # The evaluated mesh at each key is that frame, in deepcloth's (= Blender's) Z-up frame.
        for k in (0, 3, t - 1):
            got = _evaluated_positions(obj, int(round(lo)) + k)
            np.testing.assert_allclose(got, m.frames[k], atol=1e-5)


@pytest.mark.parametrize("fmt", ["PC2", "MDD"])
def test_mesh_cache_modifier_plays_the_point_cache(scene, tmp_path, fmt):
    meshes, _ = scene
    faces, frames = meshes[1].faces, meshes[1].frames
    path = tmp_path / f"upper.{fmt.lower()}"
    write_pc2(path, frames) if fmt == "PC2" else write_mdd(path, frames, FPS)
    _reset()
    me = bpy.data.meshes.new("upper")
    me.from_pydata(frames[0].tolist(), [], faces.tolist())
    obj = bpy.data.objects.new("upper", me)
    bpy.context.scene.collection.objects.link(obj)
    mod = obj.modifiers.new("cache", "MESH_CACHE")
    mod.cache_format, mod.filepath = fmt, str(path)
    mod.time_mode, mod.play_mode, mod.frame_start, mod.interpolation = "FRAME", "SCENE", 0.0, "NONE"
    for k in (0, 4, len(frames) - 1):
        got = _evaluated_positions(obj, k)
        np.testing.assert_array_equal(got.astype(np.float32), frames[k].astype(np.float32))
