"""ParamNet, its PCA space, weights I/O and the trainer, on tiny maps made here."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deepcloth.errors import ConfigError, ModelError  # noqa: E402
from deepcloth.nets import paramnet as pn  # noqa: E402
from deepcloth.nets.pca import PcaSpace  # noqa: E402
from deepcloth.nets.weights import load_tensors, save_tensors  # noqa: E402

TINY = pn.Config(layout="body_atlas", resolution=16, latent=8, width=8, blocks=(1, 1))


def blobs(n: int, r: int = 16, channels: int = 1, seed: int = 0):
    """n maps of discs of varied centre and radius (a stand-in for garment masks), with a distance
    map that grows away from the centre and the plain bi-distance field of the mask."""
    from deepcloth.garment.masks import bidistance

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:r, 0:r] / r
    t, f, m = [], [], []
    for _ in range(n):
        cx, cy, rad = rng.uniform(0.35, 0.65), rng.uniform(0.35, 0.65), rng.uniform(0.15, 0.3)
        d = np.hypot(xx - cx, yy - cy)
        mask = d < rad
        val = 0.01 + 0.05 * d
        t.append(np.repeat((val * mask)[None], channels, 0))
        f.append(bidistance(mask)[None])
        m.append(mask[None].astype(np.float32))
    as_t = lambda a: torch.tensor(np.stack(a), dtype=torch.float32)
    return as_t(t), as_t(f), as_t(m)


def test_shapes_and_losses_on_tiny_maps():
    for layout, c in (("body_atlas", 1), ("cylinder", 3)):
        cfg = pn.Config(layout=layout, resolution=16, latent=8, width=8, blocks=(1, 1))
        net = pn.create(cfg)
        t, f, m = blobs(3, channels=c)
        net.set_normalisation(t, f, m)
        z = net.encode(t, f, m)
        assert z.shape == (3, 8)
        mp, fd = net.decode(z)
        # both families write one distance along the texel's ray
        assert mp.shape == (3, 1, 16, 16) and fd.shape == (3, 1, 16, 16)
        loss, lm, lf = net.loss(t, f, m)
        assert torch.isfinite(loss) and float(loss.detach()) == pytest.approx(
            float(lm.detach()) + float(lf.detach()), rel=1e-5
        )
    # the map term only looks inside the mask: changing the map outside it changes nothing
    net = pn.create(TINY)
    t, f, m = blobs(2)
    net.set_normalisation(t, f, m)
    t2 = t + (1 - m) * 5.0
    net.eval()
    with torch.no_grad():
        assert float(net.loss(t, f, m)[1]) == pytest.approx(float(net.loss(t2, f, m)[1]), rel=1e-6)


def test_cylinder_positions_are_one_distance_along_the_texel_ray():
    """A T-pose cylinder texel stores its ray's hit: the network's distance and ``tensors_to_maps``
    give the same positions back, on the ray of the garment type's layout (skirt and dress differ)."""
    from deepcloth.garment.config import DEFAULT_REPRESENTATION as rep
    from deepcloth.garment.layout import CylinderLayout
    from deepcloth.garment.tensors import tensors_to_maps

    r = 32
    net = pn.create(pn.Config(layout="cylinder", resolution=r, latent=8, width=8, blocks=(1, 1)))
    rng = np.random.default_rng(0)
    for kind in ("skirt", "dress"):
        org, d = CylinderLayout(y0=rep.y0(kind)).texel_rays(r, np.zeros(3))
        dist = rng.uniform(0.1, 0.4, (r, r))
        pos = org + dist[..., None] * d
        t = torch.tensor(np.moveaxis(pos, -1, 0)[None], dtype=torch.float32)
        got = net.ray_distance(t)
        assert got.shape == (1, 1, r, r)
        np.testing.assert_allclose(got[0, 0].numpy(), dist, atol=1e-6)
        field = torch.ones(1, 1, r, r)
        maps = tensors_to_maps(got, field, kind=kind, shape=np.zeros(3))[0]
        inside = maps.mask
        assert inside.sum() > 0.7 * r * r
        np.testing.assert_allclose(maps.tpose[inside], pos[inside], atol=1e-5)
    # the 3-channel positions are still accepted, and the body atlas takes no 1-channel shortcut of it
    with pytest.raises(ConfigError):
        tensors_to_maps(torch.zeros(1, 3, r, r), torch.ones(1, 1, r, r), kind="tshirt", shape=np.zeros(3))


def test_config_is_checked():
    with pytest.raises(ConfigError):
        pn.Config(resolution=100).validate()
    with pytest.raises(ConfigError):
        pn.Config(layout="sphere").validate()
    with pytest.raises(ConfigError):
        pn.Config(field_target="fuzzy").validate()
    assert pn.Config.from_json(TINY.to_json()) == TINY


def test_a_tiny_model_overfits_a_few_garments():
    torch.manual_seed(0)
    net = pn.create(TINY, seed=1)
    t, f, m = blobs(4, seed=3)
    net.set_normalisation(t, f, m)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = float(net.loss(t, f, m)[0])
    for _ in range(250):
        loss = net.loss(t, f, m)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = float(net.loss(t, f, m)[0])
    assert last < first / 8, (first, last)
    # and its decoded masks match the inputs'
    net.eval()
    with torch.no_grad():
        _, fd = net.decode(net.encode(t, f, m))
    iou = ((fd > 0) & (m > 0)).sum() / ((fd > 0) | (m > 0)).sum()
    assert float(iou) > 0.85


def test_binary_field_target_reads_and_learns_the_mask_as_plus_minus_one():
    cfg = pn.Config(layout="body_atlas", resolution=16, latent=8, width=8, blocks=(1, 1), field_target="binary")
    net = pn.create(cfg)
    t, f, m = blobs(2)
    net.set_normalisation(t, f, m)
    assert float(net.field_scale) == 1.0
    rep = net.field_repr(f, m)
    assert set(torch.unique(rep).tolist()) <= {-1.0, 1.0}


def test_pca_round_trip_and_units():
    rng = np.random.default_rng(0)
    basis = rng.standard_normal((3, 10))
    z = rng.standard_normal((50, 3)) * [3.0, 1.0, 0.3] @ basis + 2.0
    pca = PcaSpace.fit(z, n=3)
    s = pca.to_s(z)
    np.testing.assert_allclose(s.std(axis=0, ddof=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(pca.to_z(s), z, atol=1e-9)  # z lies in a 3-D subspace: exact
    assert pca.explained.sum() == pytest.approx(1.0)
    assert pca.explained[0] > pca.explained[1] > pca.explained[2]
    back = PcaSpace.from_tensors(pca.to_tensors(), 10)
    np.testing.assert_allclose(back.to_s(z), s, atol=1e-4)
    with pytest.raises(ConfigError):
        PcaSpace.fit(z[:1])


def test_weights_round_trip_and_refusals(tmp_path):
    net = pn.create(TINY)
    pca = PcaSpace.fit(np.random.default_rng(0).standard_normal((12, 8)), n=4)
    path = tmp_path / "p.safetensors"
    pn.save(path, net, pca)
    back, bpca = pn.load(path)
    for k, v in net.state_dict().items():
        assert torch.equal(back.state_dict()[k], v)
    assert bpca.dims == 4
    # damaged: truncated
    raw = path.read_bytes()
    bad = tmp_path / "cut.safetensors"
    bad.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ModelError):
        pn.load(bad)
    # not safetensors at all
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 3)
    with pytest.raises(ModelError):
        pn.load(junk)
    # a wrong shape names the tensor
    tensors, meta = load_tensors(path)
    tensors["to_latent.weight"] = torch.zeros(3, 3)
    wrong = tmp_path / "wrong.safetensors"
    save_tensors(wrong, tensors, meta)
    with pytest.raises(ModelError, match="to_latent.weight"):
        pn.load(wrong)
    # another network's config: the first mismatching tensor is named
    other = pn.Config(layout="body_atlas", resolution=16, latent=16, width=8, blocks=(1, 1))
    tensors, meta = load_tensors(path)
    meta["config"] = other.to_json()
    lied = tmp_path / "lied.safetensors"
    save_tensors(lied, tensors, meta)
    with pytest.raises(ModelError, match="shape"):
        pn.load(lied)


class _Trap:
    def __reduce__(self):
        import os

        return (os.mkdir, ("/tmp/deepcloth-unpickled-" + str(os.getpid()),))


def test_a_pickle_is_refused_without_being_unpickled(tmp_path):
    import os

    marker = f"/tmp/deepcloth-unpickled-{os.getpid()}"
    path = tmp_path / "evil.safetensors"
    path.write_bytes(pickle.dumps({"w": _Trap()}))
    with pytest.raises(ModelError):
        pn.load(path)
    assert not os.path.exists(marker)
    torch.save({"w": torch.zeros(2)}, tmp_path / "torch.pt")
    with pytest.raises(ModelError):
        pn.load(tmp_path / "torch.pt")


def test_nan_weights_are_refused(tmp_path):
    net = pn.create(TINY)
    tensors = dict(net.state_dict())
    tensors["map_head.bias"] = torch.full_like(tensors["map_head.bias"], float("nan"))
    path = tmp_path / "nan.safetensors"
    save_tensors(path, tensors, {"network": "paramnet", "config": TINY.to_json()})
    with pytest.raises(ModelError, match="NaN"):
        pn.load(path)


def _prepared(tmp_path, n=12, r=16):
    """A prepared folder of n blob 'garments' (body atlas, R16) with style = disc radius."""
    from deepcloth.garment.config import RepresentationConfig
    from deepcloth.synth.dataset import write_record, write_shard

    folder = tmp_path / "prepared"
    t, f, m = blobs(n, r=r, seed=5)
    items = []
    for i in range(n):
        split = "val" if i % 4 == 3 else "train"
        name = f"g{i:05d}"
        arrays = dict(
            tpose=t[i].numpy(),
            field=f[i].numpy(),
            mask=m[i].numpy(),
            kind=np.array("upper"),
            layout=np.array("body_atlas"),
            split=np.array(split),
            body_shape=np.zeros(3),
            style_names=np.array(["size"]),
            style_values=np.array([float(m[i].sum()) / r**2]),
        )
        sha = write_shard(folder / "garments" / f"{name}.npz", arrays)
        items.append(
            dict(
                name=name,
                path=f"garments/{name}.npz",
                split=split,
                kind="upper",
                layout="body_atlas",
                source=f"garments/{name}.npz",
                sha256=sha,
            )
        )
    rep = RepresentationConfig(resolution=r)
    from dataclasses import asdict

    write_record(
        folder / "index.json", dict(version=2, key="test", representation=asdict(rep), garments=items, sequences=[])
    )
    return folder


def test_training_resumes_after_a_stop_exactly_where_it_was(tmp_path):
    from deepcloth.train.paramnet import TrainConfig, train

    data = _prepared(tmp_path)
    cfg = TrainConfig(epochs=3, batch=4, pca_dims=4)
    straight = train(data, tmp_path / "a", "body_atlas", TINY, cfg)
    part = train(data, tmp_path / "b", "body_atlas", TINY, cfg, max_epochs=2)
    assert part["epochs_done"] == 2 and not (tmp_path / "b" / "paramnet_body_atlas.safetensors").exists()
    resumed = train(data, tmp_path / "b", "body_atlas", TINY, cfg)
    ha = json.loads((tmp_path / "a" / "history.json").read_text())
    hb = json.loads((tmp_path / "b" / "history.json").read_text())
    assert len(hb) == 3
    for x, y in zip(ha, hb):
        assert x["train_loss"] == pytest.approx(y["train_loss"], rel=1e-5)
    na, _ = pn.load(tmp_path / "a" / "paramnet_body_atlas.safetensors")
    nb, _ = pn.load(tmp_path / "b" / "paramnet_body_atlas.safetensors")
    for k, v in na.state_dict().items():
        torch.testing.assert_close(nb.state_dict()[k], v, atol=1e-5, rtol=1e-4)
    assert straight["data"]["train_garments"] == 9 and straight["data"]["val_garments"] == 3
    assert (tmp_path / "a" / "loss.png").stat().st_size > 1000
    assert (tmp_path / "a" / "probe_body_atlas.safetensors").is_file()
    assert resumed["metrics"]["val_iou"] is not None
    # a checkpoint of another training config is not silently continued
    with pytest.raises(ConfigError, match="restart"):
        train(data, tmp_path / "b", "body_atlas", TINY, TrainConfig(epochs=5, batch=4, pca_dims=4))


def test_style_directions_choose_their_ridge_by_cross_validation():
    """As many garments as a kind has in training (96) and 32 PCA coordinates: the parameter's
    coordinates are found, and the cross-validated ridge predicts held-out garments about as well as
    the best strength of the grid would (chosen with the held-out answers)."""
    from deepcloth.nets import space as sp

    rng = np.random.default_rng(0)
    n, dims = 96, 32

    def draw(m):
        s = rng.standard_normal((m, dims))
        y = 0.5 + 0.15 * s[:, 0] + 0.05 * s[:, 1] + rng.normal(0, 0.08, m)
        return s, [{"length": float(v)} for v in y], y

    s_tr, st_tr, y_tr = draw(n)
    s_te, st_te, y_te = draw(400)
    dirs = sp.fit_directions(s_tr, ["skirt"] * n, st_tr)
    grad = dirs["skirt"]["length"][0]
    assert list(np.argsort(-np.abs(grad))[:2]) == [0, 1] and grad[0] > 0 and grad[1] > 0
    held = sp.direction_r2(dirs, s_te, ["skirt"] * 400, st_te)["skirt"]["length"]
    x, xt = (np.hstack([a, np.ones((len(a), 1))]) for a in (s_tr, s_te))
    grid = []
    for g in sp.RIDGE_GRID:
        pred = xt @ sp._ridge(x, y_tr, g * n)
        grid.append(1 - ((y_te - pred) ** 2).sum() / ((y_te - y_te.mean()) ** 2).sum())
    assert held > 0.6 and held >= max(grid) - 0.02, (held, grid)
    assert max(grid) - min(grid) > 0.3  # the strength matters here: a wrong one would fail the line above
