"""The shipped ParamNet weights: they load, carry a complete model card, reconstruct committed test
garments (never trained on) under a bound, and their named edits move the asked parameter the asked
way (read with the independent style probe)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deepcloth.nets.space import WEIGHTS_DIR, GarmentSpace, valid_texels  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
TEST_SPLIT = REPO / "data" / "synth_test"
LAYOUTS = ("body_atlas", "cylinder")

pytestmark = pytest.mark.skipif(
    not all((WEIGHTS_DIR / f"paramnet_{lay}.safetensors").is_file() for lay in LAYOUTS), reason="no shipped weights"
)


@pytest.fixture(scope="module")
def body():
    from deepcloth.body import load_body

    return load_body("anny")


@pytest.fixture(scope="module")
def test_garments(body):
    from deepcloth.synth.dataset import read_record, read_shard
    from deepcloth.synth.prepare import garment_maps

    man = read_record(TEST_SPLIT / "manifest.json")
    out = []
    for s in man["shards"]:
        if s["type"] == "garment":
            shard = read_shard(TEST_SPLIT / s["path"])
            assert str(shard["split"]) == "test"
            out.append((s["kind"], shard, garment_maps(shard, body, _rep())))
    return out


def _rep():
    from deepcloth.garment.config import DEFAULT_REPRESENTATION

    return DEFAULT_REPRESENTATION


@pytest.mark.parametrize("layout", LAYOUTS)
def test_shipped_weights_load_with_a_complete_model_card(layout):
    space = GarmentSpace.load(layout=layout)
    assert space.layout == layout and space.pca.dims == 32 and space.net.cfg.latent == 256
    card = json.loads((WEIGHTS_DIR / f"paramnet_{layout}.json").read_text())
    for key in ("data", "config", "training", "metrics", "wall_seconds", "hardware", "command", "directions"):
        assert key in card, key
    assert "train paramnet" in card["command"]
    assert card["data"]["train_garments"] >= 100
    assert space.directions, "no named directions"


def test_shipped_weights_reconstruct_the_committed_test_garments(body, test_garments):
    from deepcloth.garment import maps_to_mesh
    from deepcloth.garment.metrics import surface_error

    spaces = {lay: GarmentSpace.load(layout=lay) for lay in LAYOUTS}
    for kind, shard, maps in test_garments:
        sp = spaces[maps.layout]
        z = sp.encode([maps])[0]
        dec = sp.decode(z[None], maps.garment_type, maps.shape, body)[0]
        iou = (dec.mask & maps.mask).sum() / (dec.mask | maps.mask).sum()
        mesh = maps_to_mesh(dec, body, maps.shape)
        err = surface_error(shard["rest_vertices"], shard["faces"], mesh.vertices, mesh.faces, n=5000)
        bound = BOUNDS[kind]
        assert iou > bound["iou"], (kind, iou)
        assert err["surface_mean"] < bound["mean_mm"], (kind, err["surface_mean"])


BOUNDS = {
    "upper": {"iou": 0.85, "mean_mm": 10.0},  # measured 0.906, 4.6 mm (bench/paramnet.py --quick)
    "pants": {"iou": 0.90, "mean_mm": 10.0},  # 0.950, 4.2 mm
    "jumpsuit": {"iou": 0.85, "mean_mm": 15.0},  # 0.911, 8.8 mm
    # the cylinder network in ray distances (2026-12-22): 0.851, 27.9 mm (the maps alone lose 5.8 mm);
    # the 3-channel network it replaced read these two at 0.958 / 35.0 mm and 0.964 / 34.9 mm
    "skirt": {"iou": 0.80, "mean_mm": 45.0},
    "dress": {"iou": 0.80, "mean_mm": 45.0},  # 0.863, 28.2 mm
}
"""Per kind, a bound well inside what bench/paramnet.py measures on these garments (docs/paramnet.md)."""


def test_named_edits_move_the_asked_parameter_the_asked_way(body, test_garments):
    from deepcloth.train.probe import StyleProbe, features

    moved = []
    for kind, _shard, maps in test_garments:
        sp = GarmentSpace.load(layout=maps.layout)
        probe = StyleProbe.load(WEIGHTS_DIR / f"probe_{maps.layout}.safetensors")
        valid = valid_texels(maps, body)
        s0 = sp.to_s(sp.encode([maps])[0])
        pred = sp.predict_style(s0, kind)
        card = json.loads((WEIGHTS_DIR / f"paramnet_{maps.layout}.json").read_text())
        offered = {p: d["val_r2"] for p, d in card["directions"][kind].items() if d["offered"]}
        param = max(offered, key=offered.get)  # the kind's best-held named parameter
        from deepcloth.nets.space import PARAM_EDIT

        name = PARAM_EDIT.get(param, param)
        t = 0.3 if pred[name] < 0.5 else -0.3
        s1 = sp.edit(s0, kind, [(name, t)])
        m, f = sp.decode_arrays(np.stack([sp.to_z(s0), sp.to_z(s1)]))
        mask = ((f > 0) & valid[None, None]).astype(np.float64)
        before, after = probe.predict(kind, features(m, f, mask))
        moved.append((kind, name, t, after[param] - before[param]))
    for kind, name, t, d in moved:
        # the body atlas's edits reach most of what is asked (bench/paramnet.py: 0.27-0.46 for 0.3);
        # the cylinder's only go the right way (0.03-0.06 for 0.3: docs/paramnet.md)
        least = 0.15 if kind in ("upper", "pants", "jumpsuit") else 0.0
        assert d * np.sign(t) > least, (kind, name, t, d)
