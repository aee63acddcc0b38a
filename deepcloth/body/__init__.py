"""Body models: the ``BodyModel`` protocol, the Anny adapter (default) and SMPL / SMPL-X from user files.

``load_body(cfg)`` is the one entry point; ``BodyConfig`` is the ``body:`` config section.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from deepcloth.body.base import (
    REGIONS,
    ArticulatedBodyModel,
    BodyModel,
    BodyOutput,
    KinematicTree,
    lbs_torch,
    regions_from_weights,
    rotmat_to_rotvec,
    rotvec_to_rotmat_torch,
    skin_points,
)
from deepcloth.errors import ConfigError, MissingInputError, ModelError

MODELS = ("anny", "smpl", "smplx")
"""Body model names ``BodyConfig.model`` accepts."""

GENDERS = ("neutral", "female", "male")

RIG = "default"
"""The one rig: align fits it, motions are retargeted to it and training data are simulated on it
(Anny's own 104-bone skeleton, with twist bones and fingers; docs/body.md, "One rig")."""


@dataclass(frozen=True)
class BodyConfig:
    model: str = "anny"
    """Body model: "anny" (default, ships with deepcloth), "smpl" or "smplx" (needs model_path)."""
    model_path: str = ""
    """SMPL / SMPL-X model file (.npz, converted once with `deepcloth body convert` from a .pkl)."""
    gender: str = "neutral"
    """"neutral", "female" or "male": Anny's default gender phenotype (0.5, 1.0, 0.0); for SMPL the
    gender of the supplied file (informational, the file decides)."""
    rig: str = RIG
    """Anny skeleton: "default" (Anny's own rig: align fits it, BVH / DeepMimic motions are retargeted to
    it and the training data use it) or "cmu_mb" (Anny's CMU-named 31-bone rig; motions play on it too)."""
    uv_path: str = ""
    """SMPL / SMPL-X only: UV atlas file (.npz with `vt`, `ft`, or an .obj with vt/f) for the body UV layout."""
    tpose: bool = True
    """Zero pose = T-pose (arms horizontal along ±X); false keeps the model's own rest pose (Anny's A-pose)."""
    num_betas: int = 10
    """SMPL / SMPL-X only: how many shape coefficients (betas) to use."""

    def validate(self) -> None:
        """Raise ConfigError naming the ``body`` key of the first value outside its choices or range
        (run when the config is read, before any stage)."""
        from deepcloth.body.anny import RIGS

        for key, value, choices in (
            ("model", self.model, MODELS),
            ("gender", self.gender, GENDERS),
            ("rig", self.rig, RIGS),
        ):
            if value not in choices:
                raise ConfigError(f"body.{key} must be one of {', '.join(choices)}; got {value!r}.")
        if self.num_betas < 1:
            raise ConfigError(f"body.num_betas must be at least 1; got {self.num_betas}.")


def _check(cfg: BodyConfig) -> None:
    if cfg.model not in MODELS:
        raise ModelError(f"Unknown body model {cfg.model!r}; choose one of {', '.join(MODELS)}.")
    if cfg.gender not in GENDERS:
        raise ConfigError(f"Unknown body gender {cfg.gender!r}; choose one of {', '.join(GENDERS)}.")


@lru_cache(maxsize=8)
def _load(cfg: BodyConfig) -> BodyModel:
    if cfg.model == "anny":
        from deepcloth.body.anny import AnnyBody

        gender = {"neutral": 0.5, "female": 1.0, "male": 0.0}[cfg.gender]
        return AnnyBody(rig=cfg.rig, tpose=cfg.tpose, gender=gender)
    if not cfg.model_path:
        raise MissingInputError(
            f"The {cfg.model} body model needs its model file: pass --body-model PATH (body.model_path)."
        )
    path = Path(cfg.model_path).expanduser()
    if not path.is_file():
        raise MissingInputError(f"The {cfg.model} model file {str(path)!r} does not exist.")
    uv = Path(cfg.uv_path).expanduser() if cfg.uv_path else None
    if uv is not None and not uv.is_file():
        raise MissingInputError(f"The body UV file {str(uv)!r} does not exist.")
    from deepcloth.body.smpl import SMPLBody

    return SMPLBody(path, kind=cfg.model, uv_path=uv, num_betas=cfg.num_betas, gender=cfg.gender)


def load_body(cfg: BodyConfig | str = "anny") -> BodyModel:
    """The body model of a config section (or a model name with default settings); loaded once per
    process and config. Raises ModelError / MissingInputError / InputError with one sentence."""
    if isinstance(cfg, str):
        cfg = BodyConfig(model=cfg)
    if not isinstance(cfg, BodyConfig):
        raise ConfigError(f"load_body needs a BodyConfig or a model name, got {type(cfg).__name__}.")
    _check(cfg)
    return _load(cfg)


__all__ = [
    "REGIONS",
    "MODELS",
    "RIG",
    "ArticulatedBodyModel",
    "BodyConfig",
    "BodyModel",
    "BodyOutput",
    "KinematicTree",
    "lbs_torch",
    "load_body",
    "regions_from_weights",
    "rotmat_to_rotvec",
    "rotvec_to_rotmat_torch",
    "skin_points",
]
