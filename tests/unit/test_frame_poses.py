"""Up-axis detection on Anny bodies in poses that fool a convex-hull cue: arms raised (two hands
far apart make the top slab's hull wider than the feet), in every axis orientation."""

from __future__ import annotations

import numpy as np
import pytest

from deepcloth.geometry import surface_samples
from deepcloth.scan import frame
from tests.robustness.corpus import _ROT_TO_USER as ROTATIONS


@pytest.fixture(scope="module")
def anny():
    from deepcloth.body import load_body

    return load_body("anny")


@pytest.mark.parametrize("arms", ["up", "down", "out"])
@pytest.mark.parametrize("up", ["+z", "-y", "+x"])
def test_up_axis_of_posed_bodies(anny, arms, up):
    from deepcloth.synth.virtual_scan import random_pose

    rng = np.random.default_rng(7)
    pose = random_pose(anny, rng, arms=arms)
    v = anny.forward(pose).vertices
    user = v @ ROTATIONS[up].T
    pts = surface_samples(user, anny.faces, 30_000)
    axis, conf = frame.detect_up(pts)
    assert axis == up, (arms, up, axis, conf)
    assert conf > 0.3


@pytest.mark.parametrize("seed", range(4))
def test_up_axis_of_a_person_in_a_skirt_with_raised_arms(anny, seed):
    """The case that used to come out upside down (5 of 6 seeds read -z before occupied-area cues)."""
    from deepcloth.synth.virtual_scan import OUTFITS, anny_scene, random_pose, random_shape

    rng = np.random.default_rng(seed)
    parts, _ = anny_scene(
        anny, random_shape(anny, rng), random_pose(anny, rng, arms="up"), OUTFITS["tank_skirt"], seed=seed
    )
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    v = np.concatenate([p.vertices for p in parts])
    f = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    axis, _ = frame.detect_up(surface_samples(v, f, 30_000))
    assert axis == "+z"
