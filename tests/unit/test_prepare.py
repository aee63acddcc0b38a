"""Batch tensors (deepcloth.garment.tensors) and the prepare step (deepcloth.synth.prepare): a tiny
hand-made dataset (a T-shirt shell skinned over three frames) becomes map tensors that decode back
to the posed garment without touching its mesh; prepared items are reused and re-keyed by the
representation config."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from deepcloth.body import BodyConfig, load_body
from deepcloth.body.base import skin_points
from deepcloth.errors import ConfigError
from deepcloth.garment import RepresentationConfig, maps_to_arrays, tpose_maps
from deepcloth.garment.procedural_simple import tshirt_shell
from deepcloth.garment.tensors import maps_to_tensors, tensor_to_shift, tensors_to_maps
from deepcloth.synth.dataset import write_record, write_shard
from deepcloth.synth.prepare import PreparedSet, prepare_dataset, prepared_dir

CFG = RepresentationConfig(resolution=64)


@pytest.fixture(scope="module")
def body():
    return load_body(BodyConfig())


def _dataset(root, body):
    shape = body.default_shape()
    shell = tshirt_shell(body, shape)
    tv = body.tpose_vertices(shape)
    _, nearest = cKDTree(tv).query(shell.vertices)
    weights = body.skin_weights[nearest]
    t = 3
    pose = np.zeros((t, len(body.bone_names), 3))
    sj = body.semantic_joints()
    for k in range(t):  # raise the left upper arm a little more each frame
        pose[k, sj["l_shoulder"]] = [0.0, 0.25 * k, 0.0]
    trans = np.tile([0.0, 0.0, 0.02], (t, 1)) * np.arange(t)[:, None]
    out = body.forward(pose, shape, trans)
    posed = np.stack([skin_points(shell.vertices, weights, out.skinning[k]) for k in range(t)])
    common = dict(
        kind=np.array("upper"),
        split=np.array("train"),
        style_names=np.array(["sleeve"]),
        style_values=np.array([0.5]),
        body_shape=shape,
        body_shape_names=np.array(["x"] * len(shape)),
    )
    g = dict(
        common,
        rest_vertices=shell.vertices.astype(np.float32),
        faces=shell.faces.astype(np.int32),
        built_vertices=shell.vertices.astype(np.float32),
        pinned=np.zeros(0, np.int32),
    )
    s = dict(
        common,
        motion=np.array("test"),
        pose=pose.astype(np.float32),
        translation=trans.astype(np.float32),
        fps=np.array(30.0),
        rest_frames=np.array(0),
        garment_rest=g["rest_vertices"],
        faces=g["faces"],
        pinned=g["pinned"],
        garment_vertices=posed.astype(np.float32),
        bone_names=np.array(body.bone_names),
    )
    shards = []
    for sub, name, arrays in (("garments", "g00000", g), ("sequences", "g00000_s00", s)):
        sha = write_shard(root / sub / f"{name}.npz", arrays)
        shards.append(
            dict(
                path=f"{sub}/{name}.npz",
                sha256=sha,
                type=sub[:-1],
                kind="upper",
                split="train",
                motion="test" if sub == "sequences" else None,
                frames=t,
                garment=0,
            )
        )
    write_record(root / "manifest.json", dict(shards=shards))
    return shell, posed, pose, trans, shape


def test_prepared_tensors_decode_to_the_posed_garment_and_are_reused(tmp_path, body):
    shell, posed, pose, trans, shape = _dataset(tmp_path, body)
    index = prepare_dataset(tmp_path, CFG, body=body)
    assert len(index["garments"]) == 1 and len(index["sequences"]) == 1
    ps = PreparedSet.of(tmp_path, CFG)
    g = ps.load(ps.items("garments", split="train")[0])
    s = ps.load(ps.items("sequences", layout="body_atlas")[0])
    assert tuple(g["tpose"].shape) == (1, 64, 64) and tuple(g["field"].shape) == (1, 64, 64)
    assert tuple(s["shift"].shape) == (3, 3, 64, 64) and tuple(s["body"].shape) == (3, 6, 64, 64)
    n = s["body"][:, 3:].numpy()
    on = np.linalg.norm(n, axis=1) > 0
    assert np.allclose(np.linalg.norm(n, axis=1)[on], 1.0, atol=1e-4)
    # decode from the tensors alone: no source garment, no correspondence
    maps = tensors_to_maps(g["tpose"][None], g["field"][None], kind="upper", shape=shape, body=body, config=CFG)[0]
    assert maps.correspondence is None
    _, verts, _ = maps_to_arrays(maps, body, pose=pose, translation=trans, shift=tensor_to_shift(s["shift"]))
    for k in range(3):
        d, _ = cKDTree(posed[k]).query(verts[k])
        assert np.median(d) < 0.01 and np.percentile(d, 95) < 0.03, (k, np.median(d), np.percentile(d, 95))
    # the recorded round trip is the decoded mesh against the shard's, per frame, both ways
    from deepcloth.garment.metrics import surface_error

    rt = index["sequences"][0]["roundtrip_mm"]
    assert len(rt["mean"]) == len(rt["p99"]) == len(rt["max"]) == 3
    f_dec = maps_to_arrays(maps, body)[0]  # the decoded triangulation (the same in every frame)
    for k in range(3):
        want = surface_error(posed[k], shell.faces, verts[k], f_dec, rt["samples"], seed=k)
        assert abs(want["surface_mean"] - rt["mean"][k]) < 0.05 and abs(want["surface_max"] - rt["max"][k]) < 0.05
    # within the representation's bound at R=64 (docs/representation.md: surface mean a few mm)
    assert rt["worst_mean"] < 3.0 and rt["worst_p99"] < 20.0, rt
    # a second run reuses every item; another config prepares into another folder
    stamp = {p: p.stat().st_mtime_ns for p in prepared_dir(tmp_path, CFG).rglob("*.npz")}
    prepare_dataset(tmp_path, CFG, body=body)
    assert {p: p.stat().st_mtime_ns for p in prepared_dir(tmp_path, CFG).rglob("*.npz")} == stamp
    other = RepresentationConfig(resolution=32)
    assert prepared_dir(tmp_path, other) != prepared_dir(tmp_path, CFG)
    idx2 = prepare_dataset(tmp_path, other, body=body)
    assert json.loads((prepared_dir(tmp_path, other) / "index.json").read_text())["key"] == idx2["key"] != index["key"]


def test_maps_and_tensors_round_trip(body):
    shell = tshirt_shell(body)
    maps = tpose_maps(shell, body, kind="upper", config=CFG)
    batch = maps_to_tensors([maps, maps])
    assert tuple(batch["tpose"].shape) == (2, 1, 64, 64) and batch["mask"].sum() == 2 * maps.mask.sum()
    back = tensors_to_maps(batch["tpose"], batch["field"], kind="upper", shape=maps.shape, body=body, config=CFG)
    assert (back[0].mask == maps.mask).all() and np.allclose(back[1].tpose, maps.tpose, atol=1e-6)
    with pytest.raises(ConfigError):
        tensors_to_maps(batch["tpose"].repeat(1, 3, 1, 1), batch["field"], kind="upper", shape=maps.shape, body=body)


def test_cli_prepare_takes_the_representation_section(tmp_path, body):
    import subprocess
    import sys

    _dataset(tmp_path, body)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "deepcloth.cli",
            "synth",
            "prepare",
            str(tmp_path),
            "--set",
            "representation.resolution=32",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    idx = json.loads((prepared_dir(tmp_path, RepresentationConfig(resolution=32)) / "index.json").read_text())
    assert idx["representation"]["resolution"] == 32 and len(idx["sequences"]) == 1
    bad = subprocess.run(
        [sys.executable, "-m", "deepcloth.cli", "synth", "prepare", str(tmp_path / "nowhere")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert bad.returncode == 66 and "manifest.json" in bad.stderr and "Traceback" not in bad.stderr


def test_prepare_refuses_a_sequence_made_on_another_skeleton(tmp_path, body):
    from deepcloth.errors import InputError
    from deepcloth.synth.dataset import read_record, read_shard

    _dataset(tmp_path, body)
    man = read_record(tmp_path / "manifest.json")
    seq = read_shard(tmp_path / "sequences" / "g00000_s00.npz")
    seq["bone_names"] = np.array(["Hips"] + list(body.bone_names[1:]))  # another rig's names
    man["shards"][1]["sha256"] = write_shard(tmp_path / "sequences" / "g00000_s00.npz", seq)
    write_record(tmp_path / "manifest.json", man)
    with pytest.raises(InputError, match="another skeleton"):
        prepare_dataset(tmp_path, CFG, body=body)
