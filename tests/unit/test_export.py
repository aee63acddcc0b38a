"""deepcloth.export: the animated GLB round-trips through its own reader and pygltflib, passes the
Khronos validator, refuses bad input; PC2 and MDD round-trip with the byte layout Blender's Mesh
Cache modifier reads."""

from __future__ import annotations

import struct

import numpy as np
import pygltflib
import pytest

from deepcloth.errors import InputError, MissingInputError
from deepcloth.export import (
    AnimatedMesh,
    read_animated_glb,
    read_mdd,
    read_pc2,
    validate_glb,
    write_animated_glb,
    write_mdd,
    write_pc2,
)
from deepcloth.export import gltf as gltf_module

FPS = 30.0


def _sheet(rows: int, cols: int, t: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """An open grid (rows x cols vertices) in the x-z plane, moving differently at every frame."""
    u, v = np.meshgrid(np.linspace(-0.3, 0.3, cols), np.linspace(0.9, 1.5, rows))
    base = np.stack([u.ravel(), np.zeros(u.size), v.ravel()], axis=1)
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    rng = np.random.default_rng(seed)
    k = np.arange(t)[:, None, None]
    frames = base[None] + 0.02 * np.sin(0.5 * k + 4.0 * base[None, :, :1]) + 0.003 * rng.standard_normal((t, 1, 3)) * k
    return faces, frames


@pytest.fixture
def meshes() -> list[AnimatedMesh]:
    t = 7
    body = AnimatedMesh("body", *_sheet(9, 8, t, 0), color=(0.8, 0.6, 0.5))
    upper = AnimatedMesh("upper", *_sheet(6, 7, t, 1), color=(0.1, 0.2, 0.7))
    upper.uv = np.random.default_rng(2).random((len(upper.frames[0]), 2))
    lower = AnimatedMesh("lower", *_sheet(5, 5, t, 3), color=(0.05, 0.05, 0.05))
    return [body, upper, lower]


def test_glb_round_trip(meshes, tmp_path):
    path = write_animated_glb(tmp_path / "a.glb", meshes, FPS)
    back = read_animated_glb(path)
    assert list(back) == ["body", "upper", "lower"]
    for m in meshes:
        assert back[m.name].shape == m.frames.shape
        np.testing.assert_allclose(back[m.name], m.frames, rtol=0, atol=1e-6)
        assert np.abs(m.frames[-1] - m.frames[0]).max() > 0.01  # the frames do differ: the animation is decoded

    doc = pygltflib.GLTF2().load_binary(str(path))
    assert [n.name for n in doc.nodes] == [m.name for m in meshes]
    assert [x.name for x in doc.meshes] == [m.name for m in meshes]
    for gm, mat, m in zip(doc.meshes, doc.materials, meshes):
        assert mat.name == m.name and mat.doubleSided is True
        assert mat.pbrMetallicRoughness.baseColorFactor == pytest.approx([*m.color, 1.0])
        assert gm.extras["targetNames"] == [f"frame_{k:04d}" for k in range(1, len(m.frames))]
        prim = gm.primitives[0]
        assert len(prim.targets) == len(m.frames) - 1 and gm.weights == [0.0] * (len(m.frames) - 1)
        assert doc.accessors[prim.indices].componentType == pygltflib.UNSIGNED_SHORT
        assert (prim.attributes.TEXCOORD_0 is not None) == (m.uv is not None)
    (anim,) = doc.animations
    assert {ch.target.node for ch in anim.channels} == {0, 1, 2}
    assert all(ch.target.path == "weights" for ch in anim.channels)
    assert all(s.interpolation == "LINEAR" for s in anim.samplers)
    times = doc.accessors[anim.samplers[0].input]
    assert times.count == 7 and times.max == pytest.approx([6 / FPS])


def test_glb_is_y_up_with_flipped_v(meshes, tmp_path):
    """deepcloth is +Z up, glTF +Y up: (x, y, z) is stored as (x, z, -y); uv's v as 1 - v."""
    path = write_animated_glb(tmp_path / "a.glb", meshes[1:2], FPS)
    doc = pygltflib.GLTF2().load_binary(str(path))
    blob = doc.binary_blob()
    attrs = doc.meshes[0].primitives[0].attributes

    def read(index, width):
        acc, view = doc.accessors[index], doc.bufferViews[doc.accessors[index].bufferView]
        start = view.byteOffset + (acc.byteOffset or 0)
        return np.frombuffer(blob, "<f4", acc.count * width, start).reshape(-1, width)

    f0, uv = meshes[1].frames[0], meshes[1].uv
    np.testing.assert_allclose(read(attrs.POSITION, 3), np.column_stack([f0[:, 0], f0[:, 2], -f0[:, 1]]), atol=1e-6)
    np.testing.assert_allclose(read(attrs.TEXCOORD_0, 2), np.column_stack([uv[:, 0], 1 - uv[:, 1]]), atol=1e-6)
    normals = read(attrs.NORMAL, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert np.abs(normals[:, 2]).mean() > 0.9  # the sheet faces +-Y in deepcloth, +-Z in glTF


def test_single_frame_has_no_animation_and_large_meshes_use_uint32(tmp_path):
    faces, frames = _sheet(300, 230, 1, 0)  # 69,000 vertices: indices no longer fit uint16
    path = write_animated_glb(tmp_path / "still.glb", [AnimatedMesh("body", faces, frames, (1, 1, 1))], FPS)
    doc = pygltflib.GLTF2().load_binary(str(path))
    assert doc.animations == [] and not doc.meshes[0].primitives[0].targets
    assert doc.accessors[doc.meshes[0].primitives[0].indices].componentType == pygltflib.UNSIGNED_INT
    back = read_animated_glb(path)["body"]
    assert back.shape == (1, 69000, 3)
    np.testing.assert_allclose(back, frames, atol=1e-6)


def test_without_normals(meshes, tmp_path):
    a = write_animated_glb(tmp_path / "n.glb", meshes, FPS, normals=True)
    b = write_animated_glb(tmp_path / "f.glb", meshes, FPS, normals=False)
    with_n, without = (pygltflib.GLTF2().load_binary(str(p)) for p in (a, b))
    assert without.meshes[0].primitives[0].attributes.NORMAL is None
    assert all("NORMAL" not in tg for gm in without.meshes for tg in gm.primitives[0].targets)
    # the binary chunk loses exactly one float32 xyz per vertex per frame (base normals + deltas)
    saved = with_n.buffers[0].byteLength - without.buffers[0].byteLength
    assert saved == sum(12 * m.frames.shape[0] * m.frames.shape[1] for m in meshes)
    np.testing.assert_allclose(read_animated_glb(b)["upper"], meshes[1].frames, atol=1e-6)


def _bad(meshes, what):
    m = meshes[0]
    if what == "nan":
        m.frames = m.frames.copy()
        m.frames[2, 5, 1] = np.nan
    elif what == "shape":
        m.frames = m.frames[..., :2]
    elif what == "faces_range":
        m.faces = m.faces.copy()
        m.faces[0, 0] = len(m.frames[0])
    elif what == "faces_float":
        m.faces = m.faces.astype(float)
    elif what == "frame_count":
        meshes[1].frames = meshes[1].frames[:-1]
    elif what == "duplicate_name":
        meshes[1].name = m.name
    elif what == "color":
        m.color = (1.2, 0.0, 0.0)
    elif what == "uv":
        meshes[1].uv = meshes[1].uv[:-1]
    return meshes


@pytest.mark.parametrize(
    "what", ["nan", "shape", "faces_range", "faces_float", "frame_count", "duplicate_name", "color", "uv"]
)
def test_bad_input_raises_input_error(meshes, tmp_path, what):
    with pytest.raises(InputError) as err:
        write_animated_glb(tmp_path / "bad.glb", _bad(meshes, what), FPS)
    assert str(err.value).endswith(".") and "\n" not in str(err.value)
    assert not list(tmp_path.iterdir())  # nothing half-written


@pytest.mark.parametrize("fps", [0.0, -24.0, float("nan")])
def test_bad_fps_raises_input_error(meshes, tmp_path, fps):
    with pytest.raises(InputError):
        write_animated_glb(tmp_path / "bad.glb", meshes, fps)


def test_read_rejects_a_file_that_is_not_a_glb(tmp_path):
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"glTF" + b"\x02\x00\x00\x00" + b"\xff" * 40)
    with pytest.raises(InputError):
        read_animated_glb(bad)
    with pytest.raises(MissingInputError):
        read_animated_glb(tmp_path / "absent.glb")


def _validator_or_skip():
    if not (gltf_module.VALIDATOR_PACKAGE / "package.json").is_file():
        pytest.skip("the Khronos glTF validator is not installed (bash scripts/setup.sh installs it into .tools/)")


def test_khronos_validator_finds_no_error_or_warning(meshes, tmp_path):
    _validator_or_skip()
    report = validate_glb(write_animated_glb(tmp_path / "a.glb", meshes, FPS))
    assert report["numErrors"] == 0, report["messages"]
    assert report["numWarnings"] == 0, report["messages"]
    # What remains are infos: a TEXCOORD_0 without a texture to use it.
    assert {m["code"] for m in report["messages"]} <= {"UNUSED_OBJECT"}


def test_khronos_validator_reports_a_broken_file(meshes, tmp_path):
    _validator_or_skip()
    path = write_animated_glb(tmp_path / "a.glb", meshes, FPS)
    doc = pygltflib.GLTF2().load_binary(str(path))
    doc.accessors[doc.meshes[0].primitives[0].attributes.POSITION].max = [9.0, 9.0, 9.0]
    doc.save_binary(str(tmp_path / "broken.glb"))
    report = validate_glb(tmp_path / "broken.glb")
    assert report["numErrors"] >= 1
    assert "ACCESSOR_MAX_MISMATCH" in {m["code"] for m in report["messages"]}


def test_validate_names_the_setup_command_when_the_validator_is_missing(meshes, tmp_path, monkeypatch):
    monkeypatch.setattr(gltf_module, "VALIDATOR_PACKAGE", tmp_path / "nowhere" / "gltf-validator")
    path = write_animated_glb(tmp_path / "a.glb", meshes, FPS)
    with pytest.raises(MissingInputError, match="scripts/setup.sh"):
        validate_glb(path)


# ---------------------------------------------------------------- point caches


def test_pc2_round_trip_and_bytes(tmp_path):
    _, frames = _sheet(4, 5, 6, 0)
    t, n = frames.shape[:2]
    path = write_pc2(tmp_path / "g.pc2", frames, start_frame=1.0)
    raw = path.read_bytes()
    assert len(raw) == 32 + t * n * 12
    assert raw[:12] == b"POINTCACHE2\0"
    assert struct.unpack("<iiffi", raw[12:32]) == (1, n, 1.0, 1.0, t)
    # sample k, vertex i sits at 32 + 12 * (k * n + i), little-endian float32: the mesh's vertex order
    k, i = 4, 7
    assert struct.unpack_from("<3f", raw, 32 + 12 * (k * n + i)) == tuple(frames[k, i].astype(np.float32))
    back, start, rate = read_pc2(path)
    assert back.dtype == np.float32 and (start, rate) == (1.0, 1.0)
    np.testing.assert_array_equal(back, frames.astype(np.float32))


def test_mdd_round_trip_and_bytes(tmp_path):
    _, frames = _sheet(4, 5, 6, 0)
    t, n = frames.shape[:2]
    path = write_mdd(tmp_path / "g.mdd", frames, 24.0)
    raw = path.read_bytes()
    assert len(raw) == 8 + 4 * t + 12 * t * n
    assert struct.unpack(">ii", raw[:8]) == (t, n)
    assert struct.unpack_from(f">{t}f", raw, 8) == pytest.approx([k / 24.0 for k in range(t)])
    k, i = 5, 3
    assert struct.unpack_from(">3f", raw, 8 + 4 * t + 12 * (k * n + i)) == tuple(frames[k, i].astype(np.float32))
    back, times = read_mdd(path)
    np.testing.assert_array_equal(back, frames.astype(np.float32))
    np.testing.assert_allclose(times, np.arange(t) / 24.0, rtol=1e-6)


@pytest.mark.parametrize("writer", ["pc2", "mdd"])
@pytest.mark.parametrize("bad", ["nan", "shape", "empty"])
def test_point_cache_bad_input(tmp_path, writer, bad):
    _, frames = _sheet(3, 3, 4, 0)
    frames = {"nan": np.where(frames > 1.2, np.inf, frames), "shape": frames[0], "empty": frames[:0]}[bad]
    with pytest.raises(InputError):
        write_pc2(tmp_path / "x.pc2", frames) if writer == "pc2" else write_mdd(tmp_path / "x.mdd", frames, 24.0)
    assert not list(tmp_path.iterdir())


def test_point_cache_readers_reject_damaged_files(tmp_path):
    _, frames = _sheet(3, 3, 4, 0)
    pc2 = write_pc2(tmp_path / "g.pc2", frames)
    mdd = write_mdd(tmp_path / "g.mdd", frames, 24.0)
    raw = pc2.read_bytes()
    (tmp_path / "short.pc2").write_bytes(raw[:-4])
    (tmp_path / "magic.pc2").write_bytes(b"POINTCACHE3\0" + raw[12:])
    (tmp_path / "short.mdd").write_bytes(mdd.read_bytes()[:-12])
    for name in ("short.pc2", "magic.pc2"):
        with pytest.raises(InputError):
            read_pc2(tmp_path / name)
    with pytest.raises(InputError):
        read_mdd(tmp_path / "short.mdd")
    with pytest.raises(MissingInputError):
        read_pc2(tmp_path / "absent.pc2")


def test_point_caches_and_glb_share_the_vertex_order(meshes, tmp_path):
    m = meshes[1]
    glb = read_animated_glb(write_animated_glb(tmp_path / "a.glb", [m], FPS))[m.name]
    pc2, _, _ = read_pc2(write_pc2(tmp_path / "a.pc2", m.frames))
    mdd, _ = read_mdd(write_mdd(tmp_path / "a.mdd", m.frames, FPS))
    np.testing.assert_allclose(pc2, glb, atol=1e-6)
    np.testing.assert_array_equal(pc2, mdd)
