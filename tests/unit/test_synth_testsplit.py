"""The committed test split of the synthetic data (data/synth_test): its hashes hold, its shards are
what the plan says, and its prepared tensors decode back to the simulated garments within the
representation's bound."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from deepcloth.synth import dataset as D

SPLIT = Path(__file__).resolve().parents[2] / "data" / "synth_test"


@pytest.fixture(scope="module")
def manifest():
    man = D.read_record(SPLIT / "manifest.json")
    assert man is not None, "data/synth_test/manifest.json is missing"
    return man


def test_the_committed_split_matches_its_hashes_and_its_plan(manifest):
    assert D.verify_manifest(SPLIT) == []
    plan = D.Plan.from_json(D.read_record(SPLIT / "plan.json"))
    shards = manifest["shards"]
    kinds = {s["kind"] for s in shards if s["type"] == "garment"}
    assert len(kinds) >= 4 and all(s["split"] == "test" for s in shards)
    assert manifest["totals"]["sequences"] >= 4
    total = sum(p.stat().st_size for p in SPLIT.rglob("*.npz"))
    assert total < 12e6  # a few MB: it lives in git
    for s in shards:
        spec = D.garment_spec(plan, s["garment"])
        assert spec.split == "test" and spec.kind == s["kind"]
        if s["type"] != "sequence":
            continue
        seq = D.read_shard(SPLIT / s["path"])
        g = D.read_shard(SPLIT / f"garments/g{s['garment']:05d}.npz")
        t, n = seq["garment_vertices"].shape[:2]
        assert t == s["frames"] == len(seq["pose"]) == len(seq["translation"])
        assert n == len(g["rest_vertices"]) and seq["faces"].max() < n
        assert np.array_equal(seq["garment_rest"], g["rest_vertices"])
        assert int(seq["first_frame"]) > 0 and int(seq["rest_frames"]) == 0  # stored from the clip at speed
        assert str(seq["motion"]) == D.sequence_specs(plan, s["garment"])[int(s["path"][-6:-4])].motion
        assert np.isfinite(seq["garment_vertices"]).all()


def test_prepared_tensors_of_the_split_decode_to_the_simulated_garments(tmp_path, manifest):
    from deepcloth.garment import RepresentationConfig
    from deepcloth.synth.prepare import prepare_dataset

    # the uppers, trousers and dresses of the split prepared at R = 64 in a copy
    # (the split stays clean). Skirts are left out: a draped long skirt's folds
    # overlap along the cylinder's rays and its maps lose 8 mm mean, 54 mm p99 already in the
    # T-pose (docs/data.md, "Prepared tensors")
    keep = [s for s in manifest["shards"] if s["kind"] in ("upper", "pants", "dress")]
    for s in keep:
        (tmp_path / s["path"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(SPLIT / s["path"], tmp_path / s["path"])
    D.write_record(tmp_path / "manifest.json", dict(manifest, shards=keep))
    index = prepare_dataset(tmp_path, RepresentationConfig(resolution=64))
    assert len(index["sequences"]) == sum(s["type"] == "sequence" for s in keep) >= 2
    for e in index["sequences"]:
        rt = e["roundtrip_mm"]
        assert len(rt["mean"]) == e["frames"]
        # the representation's round trip at R = 64, surface samples both ways: measured 2.8-3.4 mm
        # mean and 29-40 mm p99 in the worst frame (docs/data.md)
        assert rt["worst_mean"] < 4.0 and rt["worst_p99"] < 45.0, (e["name"], rt)
