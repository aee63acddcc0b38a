"""The stage contract.

A stage is a module in ``deepcloth/stages/`` with:

- ``NAME: str`` and ``VERSION: int`` (bump when the meaning of its outputs changes),
- ``Config``: a frozen dataclass, one docstring (string literal right below) per field; its
  values come from the config section of the same name,
- ``SECTIONS: tuple[str, ...]``: other config sections it reads (e.g. ``("body",)``); they are part
  of its cache key,
- ``INPUTS: dict[str, str]``: input name -> ``"user"`` (the scan given on the command line) or
  ``"<stage>.<output>"`` (an output of an earlier stage),
- ``OUTPUTS: dict[str, str]``: output name -> file name inside the stage folder,
- ``run(inputs: dict[str, Path], cfg: Config, out: Path, ctx: Context) -> dict[str, float]``:
  reads ``inputs``, writes every file of ``OUTPUTS`` into ``out`` and returns metrics (numbers or
  short strings) for the manifest and ``deepcloth status``. It raises deepcloth errors, never
  prints or exits; heavy logic lives in the library packages.

Optional: ``FILE_FIELDS: tuple[str, ...]`` — config fields that hold a name or a file path (e.g.
``animate.motion``); when one names a file, its content is part of the cache key (fields called
``*_path`` always are); ``show(stage_dir, out) -> Path`` — the stage's own ``deepcloth show``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

log = logging.getLogger("deepcloth")


@dataclass
class Context:
    """What the engine hands a stage besides its inputs and config."""

    sections: dict[str, Any] = field(default_factory=dict)
    """Resolved config dataclasses of the sections the stage declared in ``SECTIONS``."""
    progress_factory: Callable[[str, int | None], Any] | None = None
    run_dir: Path | None = None
    _body: Any = None

    @property
    def log(self) -> logging.Logger:
        return log

    def section(self, name: str) -> Any:
        return self.sections[name]

    def body(self):
        """The body model named by the ``body`` config section (loaded once, cached)."""
        if self._body is None:
            from deepcloth.body import load_body

            self._body = load_body(self.sections["body"])
        return self._body

    @contextlib.contextmanager
    def progress(self, description: str, total: int | None = None) -> Iterator[Callable[[float], None]]:
        """``with ctx.progress("fitting", total=200) as advance: ... advance(1)``."""
        if self.progress_factory is None:
            yield lambda n=1: None
            return
        with self.progress_factory(description, total) as advance:
            yield advance


def config_fields(cfg_cls: type) -> list[dataclasses.Field]:
    return list(dataclasses.fields(cfg_cls))


def check_stage_module(mod: ModuleType) -> None:
    """Raise TypeError if a stage module does not follow the contract (used by the registry)."""
    for attr in ("NAME", "VERSION", "Config", "INPUTS", "OUTPUTS", "run"):
        if not hasattr(mod, attr):
            raise TypeError(f"stage module {mod.__name__} lacks {attr}")
    if not (dataclasses.is_dataclass(mod.Config) and mod.Config.__dataclass_params__.frozen):
        raise TypeError(f"{mod.__name__}.Config must be a frozen dataclass")
