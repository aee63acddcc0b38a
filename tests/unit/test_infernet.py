"""3DInferNet: its inputs (root frame, fixed body points, density-independent sampling), shapes, a
tiny network that overfits a few examples, the scanner effects of its training data, and weights
files checked tensor by tensor."""

from __future__ import annotations

import numpy as np
import pytest

from deepcloth.errors import ConfigError, ModelError
from deepcloth.nets import infernet as inf

torch = pytest.importorskip("torch")
SMALL = inf.Config(latent=16, points=64, body_points=48, width=8)


def _rotation_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _cloud(n: int, seed: int, centre=(0, 0, 1.0), radius=0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return np.asarray(centre) + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_root_frame_undoes_the_root_transform():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    m = np.eye(4)
    m[:3, :3] = 1.3 * _rotation_z(0.7)
    m[:3, 3] = [0.5, -2.0, 0.1]
    moved = pts @ m[:3, :3].T + m[:3, 3]
    assert np.allclose(inf.root_frame(moved, m), pts)


def test_inputs_are_the_same_for_a_turned_and_shifted_scan():
    body = _cloud(500, 1, radius=0.25)
    garment = _cloud(3000, 2, radius=0.3)
    m = np.eye(4)
    m[:3, :3] = _rotation_z(1.1)
    m[:3, 3] = [1.0, 2.0, 0.0]
    g0, b0 = inf.make_inputs(garment, body, np.eye(4), SMALL, np.random.default_rng(0))
    assert g0.shape == (SMALL.points, 6) and b0.shape == (SMALL.body_points, 3)
    assert g0.dtype == np.float32
    # the offset to the nearest body point: a sphere 5 cm outside a sphere
    assert np.allclose(np.linalg.norm(g0[:, 3:], axis=1).mean(), 0.05, atol=0.02)
    g1, b1 = inf.make_inputs(
        garment @ m[:3, :3].T + m[:3, 3], body @ m[:3, :3].T + m[:3, 3], m, SMALL, np.random.default_rng(0)
    )
    assert np.allclose(b0, b1, atol=1e-5)
    # thinning happens in the scan frame, so the sampled points differ; their spread does not
    assert np.allclose(
        np.sort(np.linalg.norm(g0[:, :3] - [0, 0, 1], axis=1)).mean(),
        np.sort(np.linalg.norm(g1[:, :3] - [0, 0, 1], axis=1)).mean(),
        atol=0.01,
    )


def test_thinning_removes_the_density_of_the_sampling():
    """Ten times as many points on half of a sphere do not give that half ten times the samples."""
    pts = _cloud(4000, 3)
    dense = np.concatenate([pts, np.repeat(pts[pts[:, 0] > 0], 9, axis=0) + 1e-4])
    t = inf.thin_points(dense)
    share = (t[:, 0] > 0).mean()
    assert 0.4 < share < 0.65, share


def test_an_almost_empty_garment_is_refused():
    with pytest.raises(ModelError):
        inf.make_inputs(np.zeros((3, 3)), _cloud(100, 0), np.eye(4), SMALL, np.random.default_rng(0))


def test_shapes_and_a_tiny_network_overfits_four_examples():
    net = inf.create(SMALL, seed=0)
    rng = np.random.default_rng(0)
    ins = [
        inf.make_inputs(_cloud(2000, i, radius=0.25 + 0.03 * i), _cloud(400, 9), np.eye(4), SMALL, rng)
        for i in range(4)
    ]
    g = torch.from_numpy(np.stack([a for a, _ in ins]))
    b = torch.from_numpy(np.stack([c for _, c in ins]))
    z = torch.from_numpy(rng.normal(size=(4, SMALL.latent)).astype(np.float32))
    net.set_normalisation(g, b, z)
    assert net(g, b).shape == (4, SMALL.latent)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = float(net.loss(g, b, z).detach())
    for _ in range(300):
        loss = net.loss(g, b, z)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(net.loss(g, b, z).detach()) < 0.15 * first
    assert float((net.predict(g, b) - z).abs().mean().detach()) < 0.15 * float(z.abs().mean())


def test_weights_round_trip_and_are_checked(tmp_path):
    net = inf.create(SMALL, seed=3)
    path = tmp_path / "w.safetensors"
    inf.save(path, net)
    back = inf.load(path)
    assert back.cfg == SMALL
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k])
    other = tmp_path / "other.safetensors"
    inf.save(other, inf.create(inf.Config(latent=16, points=64, body_points=48, width=4)))
    raw = other.read_bytes()
    # a file whose config says one width but holds tensors of another is refused by name
    from deepcloth.nets.weights import load_tensors, save_tensors

    tensors, meta = load_tensors(other)
    meta["config"] = SMALL.to_json()
    save_tensors(other, tensors, meta)
    with pytest.raises(ModelError, match="tensor"):
        inf.load(other)
    assert raw  # the original was a valid file
    with pytest.raises(ConfigError):
        inf.Config(layout="sideways").validate()


def test_scanner_effects_remove_what_they_say():
    """A body and a garment shell around it: a full scan misses little of the shell; with a wall and
    patches forced the missing share rises, and it matches the points that are gone."""
    import trimesh

    from deepcloth.synth.scanned import ScanEffects, missing_share, scanned_garment

    body = trimesh.creation.capsule(height=1.2, radius=0.15)
    body.apply_translation([0, 0, 0.9])
    shell = trimesh.creation.cylinder(radius=0.2, height=0.6, sections=48)
    shell = trimesh.Trimesh(shell.vertices, shell.faces[np.abs(shell.face_normals[:, 2]) < 0.5], process=False)
    shell = shell.subdivide().subdivide()
    shell.apply_translation([0, 0, 1.0])
    full = ScanEffects(full_share=1.0, border=0.0, extra_noise_mm=0.0)
    pts, miss_full = scanned_garment(
        body.vertices, body.faces, shell.vertices, shell.faces, np.random.default_rng(0), full
    )
    assert len(pts) > 500 and miss_full < 0.1
    walled = ScanEffects(full_share=0.0, wall=1.0, wall_degrees=(120.0, 120.0), patches=0.0, border=0.0)
    pts2, miss_wall = scanned_garment(
        body.vertices, body.faces, shell.vertices, shell.faces, np.random.default_rng(0), walled
    )
    assert 0.25 < miss_wall < 0.45, miss_wall
    assert abs(missing_share(shell.vertices, shell.faces, pts2) - miss_wall) < 1e-9


def test_examples_build_resume_and_training_resumes_into_weights_and_a_card(tmp_path, monkeypatch):
    """Ten garment-space garments, one scanned pose each (chunks of 4: a rebuild keeps them), then two
    epochs in two calls: the second resumes the checkpoint and writes the weights and model card."""
    import json

    from deepcloth.train import infernet as ti

    monkeypatch.setattr(ti, "CHUNK", 4)
    cfg = ti.DataConfig(garments=10, poses=1, seed=3)
    files = ti.build_examples(tmp_path / "data", "body_atlas", cfg)
    assert [f.name for f in files] == ["space_000.npz", "space_001.npz", "space_002.npz"]
    stamp = files[0].stat().st_mtime_ns
    assert ti.build_examples(tmp_path / "data", "body_atlas", cfg) == files and files[0].stat().st_mtime_ns == stamp
    data = ti.load_examples(tmp_path / "data" / "body_atlas")
    assert data["garment"].shape[1:] == (ti.SAMPLES, 6) and set(data["split"]) == {"train", "val", "test"}
    assert data["z"].shape[1] == 256 and np.isfinite(data["missing"]).all()
    tcfg = ti.TrainConfig(epochs=2, batch=4)
    part = ti.train(tmp_path / "data", tmp_path / "out", "body_atlas", cfg=tcfg, max_epochs=1, test_decodes=0)
    assert part["epochs_done"] == 1
    card = ti.train(tmp_path / "data", tmp_path / "out", "body_atlas", cfg=tcfg, test_decodes=1)
    history = json.loads((tmp_path / "out" / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2] and history[1]["lr"] < history[0]["lr"]
    assert card["data"]["train_examples"] == int((data["split"] == "train").sum())
    assert card["metrics"]["test_examples"] == 1 and np.isfinite(card["metrics"]["test_decoded_mean_mm"])
    net = inf.load(tmp_path / "out" / "infernet_body_atlas.safetensors")
    assert net.cfg.layout == "body_atlas" and (tmp_path / "out" / "loss.png").is_file()
