"""AnimNet and its PointNet baseline: inputs, the skinned shift maps, a tiny network that overfits a
short sequence, resumable training, and weights files checked tensor by tensor."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest

from deepcloth.errors import ConfigError, ModelError
from deepcloth.garment.config import DEFAULT_REPRESENTATION
from deepcloth.nets import animnet as an
from tests.conftest import REPO

torch = pytest.importorskip("torch")
R = 64


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """The committed test split prepared at R = 64 (4 sequences × 10 frames)."""
    from deepcloth.synth.prepare import PreparedSet, prepare_dataset

    root = tmp_path_factory.mktemp("animnet") / "synth_test"
    shutil.copytree(REPO / "data" / "synth_test", root, ignore=shutil.ignore_patterns("prepared"))
    cfg = replace(DEFAULT_REPRESENTATION, resolution=R)
    prepare_dataset(root, cfg)
    return PreparedSet.of(root, cfg)


@pytest.fixture(scope="module")
def atlas_sequences(prepared):
    from deepcloth.train.animnet import load_sequences

    return load_sequences(prepared, "test", "body_atlas")


def test_skinned_shift_maps_decode_back_to_the_skinned_garment(atlas_sequences):
    from deepcloth.garment.mesh_from_map import maps_to_arrays
    from deepcloth.garment.tensors import tensor_to_shift
    from deepcloth.train.animnet import _body

    for seq in atlas_sequences:
        _, v, _ = maps_to_arrays(
            seq.maps, _body(), seq.shape, seq.pose, seq.translation, shift=tensor_to_shift(seq.skinned_shift)
        )
        d = np.linalg.norm(v - seq.skinned, axis=-1)
        # texels decode to their own vertex; seam vertices average both sides' entries
        assert np.median(d) < 1e-6 and d.mean() < 0.002, (seq.name, d.mean())
        # the ground truth lies on the decoded mesh's vertices, and skinning is far from it
        assert seq.truth.shape == seq.skinned.shape
        assert np.linalg.norm(seq.skinned - seq.truth, axis=-1).mean() > 0.01


def test_inputs_have_the_documented_channels(atlas_sequences):
    seq = atlas_sequences[0]
    for dyn in (0, 2):
        cfg = an.Config(resolution=R, dynamics=dyn)
        x = seq.animnet_inputs(dyn)
        assert x.shape == (seq.frames, cfg.in_channels, R, R) and x.dtype == np.float32
    v = an.velocity_maps(seq.body, seq.root, seq.fps, 1)
    assert np.abs(v[0]).max() == 0  # no history before the first frame
    world = seq.body[:, :3] + seq.root[:, :, None, None]
    valid = np.abs(seq.body[:, 3:]).sum(1) > 0
    want = (world[3] - world[2]) * seq.fps
    assert np.allclose(v[3][:, valid[3]], want[:, valid[3]], atol=1e-4)


def test_an_untrained_network_is_the_skinning_baseline(atlas_sequences):
    seq = atlas_sequences[0]
    net = an.create(an.Config(resolution=R, width=8))
    x = torch.from_numpy(seq.animnet_inputs(2)[:2])
    with torch.inference_mode():
        out = net.predict(x).numpy()
    assert np.allclose(out, seq.skinned_shift[:2] * seq.mask[None], atol=1e-6)


def test_a_tiny_animnet_overfits_a_short_sequence_and_beats_pointnet(prepared, atlas_sequences, tmp_path):
    from deepcloth.train.animnet import TrainConfig, train

    seqs = [s for s in atlas_sequences if s.kind == "upper"]
    cards = {}
    for network, cfg in (
        ("animnet", an.Config(resolution=R, width=8)),
        ("pointnet", an.PointNetConfig(width=16, body_points=256)),
    ):
        cards[network] = train(
            prepared.folder,
            tmp_path / network,
            "body_atlas",
            network,
            cfg,
            TrainConfig(epochs=25, batch=2, lr=3e-3),
            sequences=(seqs, seqs),
        )
    a, p = cards["animnet"]["metrics"], cards["pointnet"]["metrics"]
    lbs = a["val_lbs_vertex_error_mm"]
    assert a["val_vertex_error_mm"] < 0.6 * lbs, (a, lbs)
    assert p["val_vertex_error_mm"] < lbs
    assert (tmp_path / "animnet" / "loss.png").stat().st_size > 5000
    net = an.load(tmp_path / "animnet" / "animnet_body_atlas.safetensors")
    assert net.cfg == an.Config(resolution=R, width=8)
    assert an.load(tmp_path / "pointnet" / "pointnet_body_atlas.safetensors", "pointnet").cfg.body_points == 256


def test_training_resumes_where_it_stopped(prepared, atlas_sequences, tmp_path):
    from deepcloth.train.animnet import TrainConfig, train

    seqs = atlas_sequences[:1]
    cfg, tc = an.Config(resolution=R, width=4, blocks=(1, 1)), TrainConfig(epochs=3, batch=4)
    whole = train(prepared.folder, tmp_path / "a", "body_atlas", "animnet", cfg, tc, sequences=(seqs, seqs))
    part = train(
        prepared.folder, tmp_path / "b", "body_atlas", "animnet", cfg, tc, sequences=(seqs, seqs), max_epochs=2
    )
    assert part["epochs_done"] == 2
    rest = train(prepared.folder, tmp_path / "b", "body_atlas", "animnet", cfg, tc, sequences=(seqs, seqs))
    assert rest["metrics"]["final_train_loss"] == pytest.approx(whole["metrics"]["final_train_loss"], rel=1e-4)


def test_wrong_or_damaged_weights_are_a_model_error_naming_the_tensor(tmp_path):
    net = an.create(an.Config(resolution=32, width=8, blocks=(1, 1)))
    path = tmp_path / "animnet_body_atlas.safetensors"
    an.save(path, net)
    assert an.load(path).cfg == net.cfg
    # a tensor of another shape under the same config
    from deepcloth.nets.weights import load_tensors, read_metadata, save_tensors

    tensors, meta = load_tensors(path)
    tensors["head.weight"] = torch.zeros(3, 5, 3, 3)
    save_tensors(tmp_path / "wrong.safetensors", tensors, meta)
    with pytest.raises(ModelError, match="head.weight"):
        an.load(tmp_path / "wrong.safetensors")
    del tensors["head.weight"]
    save_tensors(tmp_path / "lacks.safetensors", tensors, meta)
    with pytest.raises(ModelError, match="head.weight"):
        an.load(tmp_path / "lacks.safetensors")
    # truncated file, a ParamNet file, garbage
    raw = path.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ModelError):
        an.load(tmp_path / "cut.safetensors")
    from deepcloth.nets import paramnet as pn

    pn.save(tmp_path / "paramnet.safetensors", pn.create(pn.Config(resolution=32, width=4, latent=8)))
    with pytest.raises(ModelError, match="animnet"):
        an.load(tmp_path / "paramnet.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(ModelError):
        an.load(tmp_path / "junk.safetensors")
    assert read_metadata(path)["network"] == "animnet"


def test_config_is_checked():
    with pytest.raises(ConfigError):
        an.Config(resolution=48).validate()
    with pytest.raises(ConfigError):
        an.Config(dynamics=7).validate()
    with pytest.raises(ModelError):
        an.Config.from_json('{"width": 8, "colour": 1}')


def test_a_derived_cache_of_another_decoder_is_made_again(prepared, atlas_sequences):
    # the cache is keyed by the shards' hashes; a decoder whose topology changed since (the hem
    # strip of 2026-12-22) must not hand back truth and faces of the old triangulation
    from deepcloth.synth.dataset import read_shard, write_shard
    from deepcloth.train.animnet import load_sequences

    name = atlas_sequences[0].name
    cache = prepared.folder / "animnet" / f"{name}.npz"
    old = read_shard(cache)
    stale = {k: np.asarray(v) for k, v in old.items()}
    stale["faces"] = stale["faces"][:-5]
    stale["truth"] = stale["truth"][:, :-3]
    write_shard(cache, stale)
    again = [s for s in load_sequences(prepared, "test", "body_atlas") if s.name == name][0]
    np.testing.assert_array_equal(again.faces, atlas_sequences[0].faces)
    assert again.truth.shape == atlas_sequences[0].truth.shape
    assert read_shard(cache)["faces"].shape == old["faces"].shape
