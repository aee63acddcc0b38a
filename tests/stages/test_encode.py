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
    assert set(encode.INPUTS.values()) <= {
        "segment.garments",
        "segment.meshes",
        "segment.labels",
        "align.fit",
        "cleanup.mesh",
    }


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


def _copy_run(example_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(example_run, run, symlinks=True)
    return run


def test_infernet_and_auto_on_the_bundled_scan(example_run, tmp_path):
    """encode.method infernet: both garments come from InferNet's code and, skinned back into the
    scan's pose, lie within a bound of the scan pieces (both ways); auto keeps the direct garment
    where the scan covers what InferNet expects, and says so."""
    from tests.conftest import run_cli

    run = _copy_run(example_run, tmp_path)
    r = run_cli("-q", "stage", "encode", "--run", run, "--set", "encode.method=infernet")
    assert r.returncode == 0, r.stderr
    doc = json.loads((run / "encode" / "garments.json").read_text())
    assert doc["method"] == "infernet"
    for g in doc["garments"]:
        m = g["metrics"]
        assert g["method"] == "infernet" and 0 < g["scan_coverage"] <= 1
        # a learned code is not the scan's own shape; it is within a few centimetres of it
        assert m["piece_to_decoded_mean_mm"] < 25 and m["decoded_to_piece_mean_mm"] < 25, (g["label"], m)
        assert m["coverage"] > 0.35, (g["label"], m)  # within 1 cm of the scan piece
    direct = json.loads((example_run / "encode" / "garments.json").read_text())
    assert [g["type"] for g in doc["garments"]] == [g["type"] for g in direct["garments"]]
    r = run_cli("-q", "stage", "encode", "--run", run, "--set", "encode.method=auto")
    assert r.returncode == 0, r.stderr
    auto = json.loads((run / "encode" / "garments.json").read_text())
    for g in auto["garments"]:
        assert g["method"] == ("direct" if g["scan_coverage"] >= encode.Config().auto_coverage else "completed")
    # weights that are named but absent are a missing input, nothing cached
    r = run_cli(
        "-q", "stage", "encode", "--run", run, "--set", "encode.method=infernet",
        "--set", f"encode.weights_infernet_body_atlas={tmp_path / 'none.safetensors'}",
    )  # fmt: skip
    assert r.returncode == 66 and "none.safetensors" in r.stderr


def test_completion_adds_only_unseen_texels():
    from dataclasses import replace

    from deepcloth.garment.encode import complete_maps, scan_coverage

    r = 16
    base = np.zeros((r, r), dtype=bool)
    base[2:14, 2:14] = True
    inferred_mask = base.copy()
    direct_mask = base.copy()
    direct_mask[2:14, 9:14] = False  # the scan missed a third
    maps = load_maps_like(r)
    direct = replace(maps, mask=direct_mask, tpose=np.where(direct_mask[..., None], 0.05, 0.0))
    inferred = replace(maps, mask=inferred_mask, tpose=np.where(inferred_mask[..., None], 0.03, 0.0))
    assert abs(scan_coverage(direct.mask, inferred.mask) - 7 / 12) < 1e-9
    seen = np.zeros((r, r), dtype=bool)
    seen[2:4, 9:14] = True  # the scanner saw skin there
    done, added = complete_maps(direct, inferred, seen)
    assert added == 10 * 5
    assert done.mask[5, 12] and not done.mask[3, 12]
    # inferred values shifted onto the direct map's level: no step at the seam
    assert np.allclose(done.tpose[done.mask], 0.05)
    assert done.field[5, 12] > 0 and done.field[3, 12] < 0


def load_maps_like(r):
    """A small body-atlas GarmentMaps to edit."""
    from deepcloth.garment.maps import GarmentMaps
    from deepcloth.garment.masks import bidistance

    mask = np.zeros((r, r), dtype=bool)
    return GarmentMaps("upper", "body_atlas", r, mask, np.zeros((r, r, 1)), bidistance(mask), np.full(6, 0.5))


def test_auto_without_infernet_weights_keeps_direct_and_says_why(monkeypatch, tmp_path):
    from deepcloth.errors import MissingInputError
    from deepcloth.nets import infernet

    monkeypatch.setattr(infernet, "default_weights", lambda layout: tmp_path / f"none_{layout}.safetensors")
    why = encode.infer_models(encode.Config(method="auto"), "body_atlas", 128, {})
    assert isinstance(why, str) and "none_body_atlas" in why
    with pytest.raises(MissingInputError):
        encode.infer_models(encode.Config(method="infernet"), "body_atlas", 128, {})
    # the shipped weights are found and trained at the default resolution; another resolution is a reason
    monkeypatch.undo()
    got = encode.infer_models(encode.Config(method="auto"), "cylinder", 128, {})
    assert not isinstance(got, str) and got[0].cfg.layout == "cylinder"
    assert "R64" in encode.infer_models(encode.Config(method="auto"), "cylinder", 64, {})
