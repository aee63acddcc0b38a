"""encode (direct): types, maps, the filled T-pose garment, on the bundled example and on masks
made in code."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepcloth.garment.encode import EncodeConfig, decide_type, enclosed_holes, grow_values
from deepcloth.garment.maps import load_maps
from deepcloth.pipeline import registry
from deepcloth.scan import io
from deepcloth.stages import encode


def test_contract():
    assert registry.get("encode") is encode
    assert set(encode.INPUTS.values()) <= {"segment.garments", "segment.meshes", "align.fit"}


def test_enclosed_holes_are_filled_and_openings_kept():
    valid = np.zeros((40, 40), dtype=bool)
    valid[5:35, 5:35] = True  # one island
    mask = np.zeros_like(valid)
    mask[10:30, 10:30] = True
    mask[18:21, 18:21] = False  # a hole the garment encloses (an armpit the scanner missed)
    mask[10:14, 24:30] = False  # a notch open to the rest of the island (a neckline)
    holes = enclosed_holes(mask, valid, 0.1)
    assert holes[18:21, 18:21].all() and holes.sum() == 9
    # a hole bigger than the allowed share of the garment stays open
    assert not enclosed_holes(mask, valid, 9 / mask.sum() * 0.5).any()
    # a hole touching a texel off the island is an opening too
    v2 = valid.copy()
    v2[19, 19] = False
    assert not enclosed_holes(mask, v2, 0.1)[18:21, 18:21].any()


def test_grow_values_fills_from_the_garment_only():
    values = np.zeros((20, 20, 1))
    known = np.zeros((20, 20), dtype=bool)
    known[5:15, 5:15] = True
    values[known] = 0.02
    target = np.zeros_like(known)
    target[9:11, 9:11] = True
    known[9:11, 9:11] = False
    values[9:11, 9:11] = 0.0
    out = grow_values(values, known, target)
    assert np.allclose(out[9:11, 9:11, 0], 0.02)  # from the garment's 2 cm, not the zeros outside
    assert np.allclose(out[~target & ~known], 0.0)


def test_lower_garments_are_shorts_or_pants_by_their_hem():
    from deepcloth.body import load_body

    body = load_body("anny")
    shape = body.default_shape()
    sj = body.semantic_joints()
    knee = body.tpose_joints(shape)[sj["l_knee"], 2]
    legs = np.array([[0.1, 0, z] for z in np.linspace(knee - 0.3, 0.0, 20)])
    short = np.array([[0.1, 0, z] for z in np.linspace(knee + 0.15, 0.0, 20)])
    cfg = EncodeConfig()
    assert decide_type("lower", legs, body, shape, False, cfg) == "pants"
    assert decide_type("lower", short, body, shape, False, cfg) == "shorts"
    assert decide_type("skirt", legs, body, shape, True, cfg) == "dress"
    assert decide_type("upper", legs, body, shape, False, cfg) == "upper"


def test_example_encodes_a_top_and_pants(example_run):
    d = example_run / "encode"
    doc = json.loads((d / "garments.json").read_text())
    types = {g["label"]: g["type"] for g in doc["garments"]}
    assert types == {"upper": "upper", "lower": "pants"}
    for g in doc["garments"]:
        m = g["metrics"]
        # the decoded garment, skinned back into the scan's pose, lies on the scan piece both ways
        assert m["coverage"] > 0.9, m
        assert m["piece_to_decoded_mean_mm"] < 5 and m["decoded_to_piece_mean_mm"] < 5, m
        assert m["piece_to_decoded_p99_mm"] < 40 and m["decoded_to_piece_p99_mm"] < 40, m
        maps = load_maps(d / g["maps"])
        mesh = io.read_scan(d / g["mesh"])
        assert maps.mask.sum() == m["texels"] and mesh.n_vertices == m["vertices"]
        assert maps.garment_type == g["type"] and maps.correspondence is None
    entries = encode.read_encoded(d)
    assert [e["label"] for e in entries] == [g["label"] for g in doc["garments"]]


def test_no_garment_is_a_clear_error(tmp_path):
    from deepcloth.errors import InputError

    seg = tmp_path / "garments.json"
    seg.write_text(json.dumps({"garments": [{"label": "shoes"}], "dress": False}))
    np.savez(tmp_path / "garments.npz", shoes_vertices=np.zeros((3, 3)), shoes_faces=np.array([[0, 1, 2]]))
    doc, pieces = encode.read_segment(seg, tmp_path / "garments.npz")
    assert list(pieces) == ["shoes"]
    seg.write_text("{not json")
    with pytest.raises(InputError):
        encode.read_segment(seg, tmp_path / "garments.npz")
