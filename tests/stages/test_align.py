"""Stage align: runs by the stage contract on a synthetic body, writes every declared output, its
fit.json reproduces body.ply through the body model, and a cube is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepcloth.body import BodyConfig, load_body
from deepcloth.body.fit import FitConfig, FitResult
from deepcloth.errors import InputError
from deepcloth.pipeline.stage import Context, check_stage_module
from deepcloth.scan import io
from deepcloth.stages import align


@pytest.fixture(scope="module")
def body():
    return load_body("anny")


def _ctx():
    return Context(sections={"body": BodyConfig()})


def _inputs(tmp_path, v, f):
    mesh = io.write_mesh(tmp_path / "mesh.ply", v, f)
    frame = tmp_path / "frame.json"
    frame.write_text("{}")
    return {"mesh": mesh, "frame": frame}


def test_contract():
    check_stage_module(align)
    assert align.SECTIONS == ("body",)
    assert align.INPUTS == {"mesh": "cleanup.mesh", "frame": "cleanup.frame"}
    assert align.Config is FitConfig  # the library's config, not a restatement


def test_align_writes_outputs_that_reproduce_the_body(body, tmp_path):
    sj = body.semantic_joints()
    pose = np.zeros((len(body.bone_names), 3))
    pose[0, 2] = -2.0
    pose[sj["l_shoulder"], 1], pose[sj["r_shoulder"], 1] = 1.0, -1.0
    v = body.forward(pose=pose, shape=body.default_shape()).vertices
    v = v - np.array([v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()])
    out = tmp_path / "out"
    out.mkdir()
    metrics = align.run(_inputs(tmp_path, v, body.faces), align.Config(), out, _ctx())
    for name in align.OUTPUTS.values():
        assert (out / name).is_file() and (out / name).stat().st_size > 0
    assert metrics["residual_mean_mm"] < 8.0
    fit = json.loads((out / "fit.json").read_text())
    fitted = io.read_scan(out / "body.ply").vertices
    again = body.forward(
        pose=np.array(fit["pose"]), shape=np.array(fit["shape"]), translation=np.array(fit["translation"])
    ).vertices
    assert fit["scale"] == 1.0
    assert np.abs(again - fitted).max() < 1e-5
    assert np.linalg.norm(fitted - v, axis=1).mean() < 0.02
    back = FitResult.from_json(out / "fit.json", body)
    assert np.abs(back.vertices - fitted).max() < 1e-5
    res = np.load(out / "residuals.npy")
    assert res.shape == (len(v),) and np.isfinite(res).all()


def test_align_refuses_a_cube(tmp_path):
    import trimesh

    m = trimesh.creation.box(extents=(1.8, 1.8, 1.8))
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 0.2)
    v[:, 2] -= v[:, 2].min()
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match="not a person"):
        align.run(_inputs(tmp_path, v, f), align.Config(), out, _ctx())
