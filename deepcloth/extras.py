"""Optional parts of deepcloth (``pip install 'deepcloth[EXTRA]'``) and the one clear error a user
gets when one is missing. The extras are listed in pyproject.toml: colmap, smpl, synth, batch."""

from __future__ import annotations

import importlib
from types import ModuleType

from deepcloth.errors import ConfigError

EXTRAS: dict[str, tuple[str, str]] = {
    "pycolmap": ("colmap", "reading COLMAP workspaces"),
    "smplx": ("smpl", "the SMPL / SMPL-X body models"),
    "newton": ("synth", "simulating training data"),
    "skimage": ("synth", "building procedural garments"),
    "snakemake": ("batch", "batches through the Snakefile"),
}
"""Importable module → (extra that installs it, what needs it)."""


def require(module: str) -> ModuleType:
    """Import an optional module, or raise ConfigError naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        if err.name is not None and err.name.split(".")[0] != module.split(".")[0]:
            raise
        extra, purpose = EXTRAS.get(module.split(".")[0], ("all", "this"))
        raise ConfigError(
            f"{purpose[0].upper() + purpose[1:]} needs the optional package {module.split('.')[0]}; "
            f"install it with: pip install 'deepcloth[{extra}]'."
        ) from None
