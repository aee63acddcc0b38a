"""The edit stage: edits parsed, planned and applied in the garment space; the shipped weights on
the bundled example (shorter sleeves change the sleeves, and nothing else)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deepcloth.errors import ConfigError  # noqa: E402
from deepcloth.nets import paramnet as pn  # noqa: E402
from deepcloth.nets.pca import PcaSpace  # noqa: E402
from deepcloth.nets.space import WEIGHTS_DIR, GarmentSpace, parse_edits  # noqa: E402
from deepcloth.stages.edit import plan_edits  # noqa: E402
from tests.conftest import EXAMPLE_SCAN, run_cli  # noqa: E402


def fake_space() -> GarmentSpace:
    rng = np.random.default_rng(0)
    net = pn.create(pn.Config(layout="body_atlas", resolution=16, latent=8, width=8, blocks=(1, 1)))
    pca = PcaSpace.fit(rng.standard_normal((20, 8)), n=4)
    g = np.array([0.2, -0.1, 0.05, 0.0])
    return GarmentSpace(
        layout="body_atlas",
        net=net,
        pca=pca,
        directions={"upper": {"sleeve": (g, 0.5, 0.9), "looseness": (np.array([0.0, 0.0, 0.3, 0.1]), 0.4, 0.8)}},
    )


def test_edits_are_parsed_or_refused_in_one_sentence():
    assert parse_edits(["sleeve_length=-0.5", "pc2=+1.5"]) == [("sleeve_length", -0.5), ("pc2", 1.5)]
    for bad in ("sleeve_length", "=1", "pc0=abc", "x=nan"):
        with pytest.raises(ConfigError, match="NAME=VALUE"):
            parse_edits([bad])


def test_named_edits_move_their_parameter_by_what_was_asked():
    sp = fake_space()
    s0 = np.array([0.3, -0.2, 0.1, 0.0])
    s1 = sp.edit(s0, "tshirt", [("sleeve_length", -0.3)])
    before, after = sp.predict_style(s0, "upper"), sp.predict_style(s1, "upper")
    assert after["sleeve_length"] - before["sleeve_length"] == pytest.approx(-0.3)
    assert after["looseness"] == pytest.approx(before["looseness"])  # the kind's other parameters stay
    s2 = sp.edit(s0, "upper", [("pc1", 1.5)])
    np.testing.assert_allclose(s2 - s0, [0, 1.5, 0, 0])
    with pytest.raises(ConfigError, match="sleeve_length, looseness"):
        sp.edit(s0, "upper", [("collar", 0.2)])
    with pytest.raises(ConfigError, match="within"):
        sp.edit(s0, "upper", [("sleeve_length", 3.0)])
    with pytest.raises(ConfigError, match="pc0 … pc3"):
        sp.edit(s0, "upper", [("pc9", 1.0)])


def test_an_edit_that_reaches_no_garment_lists_what_each_garment_has():
    sp = fake_space()
    entries = [{"label": "upper", "type": "upper"}, {"label": "lower", "type": "pants"}]
    spaces = {"upper": sp, "lower": sp}
    per = plan_edits([("sleeve_length", -0.2), ("pc0", 1.0)], entries, spaces)
    assert per["upper"] == [("sleeve_length", -0.2), ("pc0", 1.0)] and per["lower"] == [("pc0", 1.0)]
    with pytest.raises(ConfigError, match="upper \\(upper\\): sleeve_length, looseness"):
        plan_edits([("leg_length", 0.2)], entries, spaces)
    with pytest.raises(ConfigError, match="no garment 'hat'"):
        plan_edits([("hat.pc0", 0.2)], entries, spaces)


def test_transfer_edit_changes_the_garment_only_where_the_decodes_differ():
    from dataclasses import replace

    from deepcloth.body import load_body
    from deepcloth.garment import procedural_simple as ps
    from deepcloth.garment import tpose_maps
    from deepcloth.nets.space import transfer_edit

    body = load_body("anny")
    direct = tpose_maps(ps.tshirt_shell(body), body, kind="tshirt", resolution=64)
    same = transfer_edit(direct, direct, direct, body)
    assert (same.mask == direct.mask).all()
    np.testing.assert_allclose(same.tpose, np.maximum(direct.tpose, 0.002) * direct.mask[..., None])
    # an 'after' that lost a patch at the garment's lowest rows: only that patch goes
    rows = np.where(direct.mask.any(axis=1))[0]
    cut = direct.mask.copy()
    cut[rows[:3]] = False
    after = replace(direct.with_mask(cut), tpose=direct.tpose + 0.01)
    out = transfer_edit(direct, direct, after, body, local=True)
    assert not out.mask[rows[:3]].any() and (out.mask[rows[6:]] == direct.mask[rows[6:]]).all()
    # with local, the map moves only near the change; without, everywhere
    far = rows[-1]
    assert np.allclose(out.tpose[far][direct.mask[far]], np.maximum(direct.tpose[far][direct.mask[far]], 0.002))
    glob = transfer_edit(direct, direct, after, body, local=False)
    assert np.allclose(glob.tpose[far][direct.mask[far]], np.maximum(direct.tpose[far][direct.mask[far]] + 0.01, 0.002))
    # texels the direct garment has and the unedited decode lacks (its map is 0 there) keep their
    # value: the edited decode's whole value is no difference (it doubled a skirt's radius)
    before = replace(direct.with_mask(cut), tpose=np.where(cut[..., None], direct.tpose, 0.0))
    grown = replace(direct, tpose=direct.tpose + 0.01)
    kept = transfer_edit(direct, before, grown, body, local=True)
    lost = direct.mask & ~cut
    assert kept.mask[lost].all()
    np.testing.assert_allclose(kept.tpose[lost], np.maximum(direct.tpose[lost], 0.002))


SHIPPED = (WEIGHTS_DIR / "paramnet_body_atlas.safetensors").is_file()


def _dc(*args):
    return run_cli(*args, timeout=1200)


def _edit_run(example_run, tmp_path, *edits, quiet=False):
    """A copy of the example's run, run again through edit with ``edits``: (run folder, result)."""
    run = tmp_path / "run"
    shutil.copytree(example_run, run)
    flags = [a for e in edits for a in ("--edit", e)]
    return run, _dc(*(["-q"] if quiet else []), "run", EXAMPLE_SCAN, "--out", run, "--until", "edit", *flags)


@pytest.mark.skipif(not SHIPPED, reason="no shipped ParamNet weights")
def test_run_with_an_edit_shortens_the_sleeves_and_nothing_else(example_run, tmp_path):
    from deepcloth.garment.metrics import sampled_surface_distances
    from deepcloth.scan.io import read_scan

    run, r = _edit_run(example_run, tmp_path, "sleeve_length=-0.5", quiet=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads((run / "edit" / "garments.json").read_text())
    by = {g["label"]: g for g in doc["garments"]}
    assert by["upper"]["edited"] and not by["lower"]["edited"]
    assert by["upper"]["style_after"]["sleeve_length"] < by["upper"]["style_before"]["sleeve_length"]
    # the pants are passed through untouched
    assert (run / "edit" / "lower.ply").read_bytes() == (run / "encode" / "lower.ply").read_bytes()
    a, b = read_scan(run / "encode" / "upper.ply"), read_scan(run / "edit" / "upper.ply")
    d = sampled_surface_distances(a.vertices, a.faces, b.vertices, b.faces, n=20_000)
    # the arms reach less far out (the body's X is its left-right axis in the T-pose)
    assert np.abs(b.vertices[:, 0]).max() < np.abs(a.vertices[:, 0]).max() - 0.02
    # the torso (within 12 cm of the mid-plane, from the hem to 10 cm below the collar) is where it
    # was; the collar itself moves too: the decoded edit shifts the back neckline (docs/paramnet.md)
    top = a.vertices[:, 2].max()
    torso = (np.abs(d.a_points[:, 0]) < 0.12) & (d.a_points[:, 2] < top - 0.10)
    assert np.median(d.a_to_b[torso]) < 0.001
    assert np.percentile(d.a_to_b[torso], 99) < 0.012, np.percentile(d.a_to_b[torso], 99)


@pytest.mark.skipif(not SHIPPED, reason="no shipped ParamNet weights")
def test_an_edit_that_moves_nothing_says_so(example_run, tmp_path):
    run, r = _edit_run(example_run, tmp_path, "upper.pc31=+0.01")
    assert r.returncode == 0, r.stderr
    by = {g["label"]: g for g in json.loads((run / "edit" / "garments.json").read_text())["garments"]}
    assert by["upper"]["edited"] and by["upper"]["unchanged"]
    assert "left the upper garment unchanged" in " ".join(r.stderr.split())


@pytest.mark.skipif(not SHIPPED, reason="no shipped ParamNet weights")
def test_an_unknown_edit_is_a_config_error_naming_the_edits(example_run, tmp_path):
    _, r = _edit_run(example_run, tmp_path, "collar_size=0.2")
    assert r.returncode == 78, r.stderr
    text = " ".join(r.stderr.split())
    assert "collar_size" in text and "sleeve_length" in text and "Traceback" not in text


def test_damaged_weights_are_one_sentence_and_exit_70(example_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(example_run, run)
    junk = tmp_path / "paramnet_body_atlas.safetensors"
    junk.write_bytes(b"\x80\x04not a weights file" * 10)
    r = _dc("run", EXAMPLE_SCAN, "--out", run, "--until", "encode", "--set", f"encode.weights_body_atlas={junk}")
    assert r.returncode == 70, r.stderr
    text = " ".join(r.stderr.split())
    assert "not a safetensors weights file" in text and "Traceback" not in text
    # nothing of the failed encode is cached: the folder still holds the good encode of before
    assert (
        json.loads((run / "encode" / "manifest.json").read_text())["key"]
        == json.loads((example_run / "encode" / "manifest.json").read_text())["key"]
    )
