"""Stage segment: runs by the stage contract on a body wearing an analytic torso shell, writes every
declared output and one mesh per garment listed in garments.json, and refuses a plane."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepcloth.body import BodyConfig, load_body
from deepcloth.errors import InputError
from deepcloth.pipeline.stage import Context, check_stage_module
from deepcloth.scan import io
from deepcloth.stages import segment
from tests.unit.test_segment import shell_scene


@pytest.fixture(scope="module")
def body():
    return load_body("anny")


def _run(tmp_path, v, f, body_v, shape, body):
    mesh = io.write_mesh(tmp_path / "mesh.ply", v, f)
    bply = io.write_mesh(tmp_path / "body.ply", body_v, body.faces)
    fit = tmp_path / "fit.json"
    fit.write_text(
        json.dumps(
            {
                "pose": np.zeros((len(body.bone_names), 3)).tolist(),
                "shape": list(map(float, shape)),
                "translation": [0.0, 0.0, 0.0],
            }
        )
    )
    out = tmp_path / "out"
    out.mkdir()
    m = segment.run(
        {"mesh": mesh, "fit": fit, "body": bply}, segment.Config(), out, Context(sections={"body": BodyConfig()})
    )
    return out, m


def test_contract():
    check_stage_module(segment)
    assert segment.INPUTS == {"mesh": "cleanup.mesh", "fit": "align.fit", "body": "align.body"}


def test_segment_writes_labels_and_garments(body, tmp_path):
    v, f, truth, body_v, shape = shell_scene(body)
    out, metrics = _run(tmp_path, v, f, body_v, shape, body)
    for name in segment.OUTPUTS.values():
        assert (out / name).is_file()
    labels = np.load(out / "labels.npy")
    assert (labels == truth).mean() > 0.995
    doc = json.loads((out / "garments.json").read_text())
    assert [g["label"] for g in doc["garments"]] == ["upper"]
    shell = io.read_scan(out / doc["garments"][0]["file"])
    assert shell.n_faces == doc["garments"][0]["faces"] > 1000
    with np.load(out / "garments.npz") as z:
        assert set(z.files) == {"upper_vertices", "upper_faces"}
    assert metrics["garments"] == 1 and abs(metrics["fraction_upper"] - (truth == 1).mean()) < 0.01


def test_segment_refuses_a_plane(body, tmp_path):
    n = 30
    a, b = np.meshgrid(np.linspace(-0.85, 0.85, n), np.linspace(0, 1.7, n))
    v = np.stack([a.ravel(), np.zeros(n * n), b.ravel()], 1)
    f = np.array([(i * n + j, i * n + j + 1, i * n + j + n) for i in range(n - 1) for j in range(n - 1)])
    with pytest.raises(InputError, match="flat|person"):
        _run(tmp_path, v, f, body.forward().vertices, body.default_shape(), body)
