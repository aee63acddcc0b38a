"""The ordered registry of stages and of the shared config sections.

``STAGE_ORDER`` is the one chain of the product; a stage module that does not exist yet (a later
issue) is simply not registered. Every stage input must be the output of an earlier stage (checked
here and by a test)."""

from __future__ import annotations

import functools
import importlib
from types import ModuleType

from deepcloth.errors import UsageError
from deepcloth.pipeline.stage import check_stage_module

STAGE_ORDER: tuple[str, ...] = ("cleanup", "align", "segment", "encode", "edit", "animate")

SHARED_SECTIONS: dict[str, str] = {
    "body": "deepcloth.body:BodyConfig",
    "representation": "deepcloth.garment.config:RepresentationConfig",
}
"""Config sections that are not a stage's own: section name → ``module:dataclass``. A stage reads
one by naming it in ``SECTIONS``; its values are then part of that stage's cache key."""


@functools.lru_cache(maxsize=1)
def stages() -> dict[str, ModuleType]:
    """name → stage module, in pipeline order (only the stages that exist)."""
    found: dict[str, ModuleType] = {}
    for name in STAGE_ORDER:
        try:
            mod = importlib.import_module(f"deepcloth.stages.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"deepcloth.stages.{name}":
                continue
            raise
        check_stage_module(mod)
        if mod.NAME != name:
            raise TypeError(f"deepcloth.stages.{name} declares NAME={mod.NAME!r}")
        found[name] = mod
    check_chain(found)
    return found


def check_chain(found: dict[str, ModuleType]) -> None:
    """Raise TypeError unless every input is 'user' or an output of an earlier stage."""
    seen: dict[str, set[str]] = {}
    for name, mod in found.items():
        for inp, src in mod.INPUTS.items():
            if src == "user":
                continue
            stage, _, output = src.partition(".")
            if stage not in seen or output not in seen[stage]:
                raise TypeError(f"stage {name} input {inp!r} = {src!r} is not an earlier stage's output")
        seen[name] = set(mod.OUTPUTS)


def get(name: str) -> ModuleType:
    all_stages = stages()
    if name not in all_stages:
        raise UsageError(f"unknown stage {name!r}; the stages are: {', '.join(all_stages)}.")
    return all_stages[name]


@functools.lru_cache(maxsize=1)
def shared_sections() -> dict[str, type]:
    """The dataclasses of ``SHARED_SECTIONS`` (read by stages through SECTIONS)."""
    out = {}
    for name, spec in SHARED_SECTIONS.items():
        module, _, cls = spec.partition(":")
        out[name] = getattr(importlib.import_module(module), cls)
    return out


def section_classes() -> dict[str, type]:
    out = dict(shared_sections())
    for name, mod in stages().items():
        out[name] = mod.Config
    return out


def upstream(name: str) -> list[str]:
    """Stages whose outputs ``name`` reads directly."""
    mod = get(name)
    return sorted({src.split(".")[0] for src in mod.INPUTS.values() if src != "user"}, key=STAGE_ORDER.index)


def downstream_closure(names: set[str]) -> set[str]:
    out = set(names)
    for name in stages():
        if set(upstream(name)) & out:
            out.add(name)
    return out
