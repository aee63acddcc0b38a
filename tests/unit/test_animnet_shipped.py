"""The shipped AnimNet and PointNet weights: they load, carry a model card, and animate the committed
test split (garments and motions no network was trained on) within a bound of skinning's error:
below it on the body atlas, within 12 % of it on the cylinder (where the shipped AnimNet does not
beat skinning yet; docs/animnet.md)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from deepcloth.nets import animnet as an
from tests.conftest import REPO

torch = pytest.importorskip("torch")
WEIGHTS = REPO / "deepcloth" / "weights"


@pytest.mark.parametrize("layout", ["body_atlas", "cylinder"])
@pytest.mark.parametrize("network", ["animnet", "pointnet"])
def test_shipped_weights_load_with_their_model_card(layout, network):
    path = WEIGHTS / f"{network}_{layout}.safetensors"
    net = an.load(path, network)
    assert net.cfg.layout == layout
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["network"] == network and card["weights"] == path.name
    for key in ("config", "training", "data", "metrics", "hardware", "command"):
        assert card[key], key
    assert card["data"]["train_sequences"] > 0 and card["command"].startswith("deepcloth train animnet")
    assert path.stat().st_size < 20_000_000


@pytest.fixture(scope="module")
def test_split(tmp_path_factory):
    """The committed test split prepared at the shipped networks' resolution (R = 128)."""
    from deepcloth.synth.prepare import PreparedSet, prepare_dataset
    from deepcloth.train.animnet import load_sequences

    root = tmp_path_factory.mktemp("shipped") / "synth_test"
    shutil.copytree(REPO / "data" / "synth_test", root, ignore=shutil.ignore_patterns("prepared"))
    prepare_dataset(root)
    ps = PreparedSet.of(root)
    return {lay: load_sequences(ps, "test", lay) for lay in ("body_atlas", "cylinder")}


def test_shipped_animnet_animates_the_test_split_within_its_bound_of_skinning(test_split):
    from deepcloth.train.animnet import predict_sequence

    for layout, seqs in test_split.items():
        net = an.load(WEIGHTS / f"animnet_{layout}.safetensors")
        run = an.Predictor(net)
        for seq in seqs:
            v = predict_sequence(net, seq, predictor=run)
            err = np.linalg.norm(v - seq.truth, axis=-1).mean()
            lbs = np.linalg.norm(seq.skinned - seq.truth, axis=-1).mean()
            assert np.isfinite(v).all() and v.shape == seq.truth.shape
            assert err < BOUND[layout] * lbs, (seq.name, seq.kind, 1e3 * err, 1e3 * lbs)


BOUND = {"body_atlas": 1.0, "cylinder": 1.12}
"""AnimNet's mean vertex error on each committed test sequence as a share of skinning's, before
collision resolving (measured with ``python bench/animnet.py --quick``, after resolving: upper 0.97,
pants 0.76, skirt 1.01, dress 1.05; docs/animnet.md)."""
