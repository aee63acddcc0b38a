"""Configuration: a packaged ``default.yaml``, an optional user file, ``--set section.key=value``.

Every section is a frozen dataclass (a stage's ``Config`` or a shared section such as ``body``);
validation is strict and happens when the config is read, before any stage runs: unknown sections
or keys, wrong types, values outside a ``Literal``'s choices and non-finite numbers (unless the
field's metadata sets ``allow_nonfinite``) are a ConfigError naming the key; then each section's
``__post_init__`` and optional ``validate()`` check ranges (raising ConfigError naming the key and
what is allowed).
The resolved configuration is a plain dict {section: {key: value}} with every key present, which
is what the cache keys and the run folder's ``config.yaml`` are made of, so key order and writing a
default explicitly change nothing.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import textwrap
import typing
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from deepcloth.errors import ConfigError, MissingInputError

_SCALARS = (bool, int, float, str)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring string-literal written under each field of a dataclass (and of the
    dataclasses it derives from; the most derived one wins)."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__):
        if base is not object and dataclasses.is_dataclass(base):
            docs.update(_own_field_docs(base))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    tree = ast.parse(src)
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node, nxt in zip(body, body[1:] + [None]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _type_of(cls: type, name: str) -> Any:
    hints = typing.get_type_hints(cls)
    return hints[name]


def _coerce(value: Any, typ: Any, where: str, finite: bool = True) -> Any:
    """Check ``value`` against the annotation ``typ`` (ints are accepted for floats, lists for
    tuples; with ``finite`` a float must not be NaN or infinite); return the normalised value or
    raise ConfigError."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if typ is Any:
        return value
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        errors = []
        for a in args:
            if a is type(None) and value is None:
                return None
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where, finite)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"config key {where} has the wrong type: got {value!r}, expected {typ}.")
    if origin is typing.Literal:
        if value in args:
            return value
        raise ConfigError(f"config key {where} must be one of {list(args)}, got {value!r}.")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {where} must be a list, got {value!r}.")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            items = [_coerce(v, args[0], where, finite) for v in value]
        elif origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"config key {where} must have {len(args)} items, got {len(value)}.")
            items = [_coerce(v, a, where, finite) for v, a in zip(value, args)]
        else:
            items = [_coerce(v, args[0], where, finite) if args else v for v in value]
        return tuple(items)
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {where} must be a number, got {value!r}.")
        try:
            number = float(value)
        except OverflowError:
            raise ConfigError(f"config key {where} must be a finite number, got {value!r}.") from None
        if finite and not math.isfinite(number):
            raise ConfigError(f"config key {where} must be a finite number, got {value!r}.")
        return number
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"config key {where} must be an integer, got {value!r}.")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key {where} must be true or false, got {value!r}.")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {where} must be a string, got {value!r}.")
        return value
    raise ConfigError(f"config key {where} has an unsupported type {typ}.")


def build_section(cls: type, values: dict[str, Any], section: str) -> Any:
    """Instantiate the dataclass ``cls`` from ``values``, strictly."""
    if not isinstance(values, dict):
        raise ConfigError(f"config section {section} must be a mapping of keys to values.")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in values:
        if key not in fields:
            raise ConfigError(f"unknown config key {section}.{key} (known keys: {', '.join(sorted(fields))}).")
    kwargs = {
        k: _coerce(v, _type_of(cls, k), f"{section}.{k}", not fields[k].metadata.get("allow_nonfinite", False))
        for k, v in values.items()
    }
    try:
        obj = cls(**kwargs)
        validate = getattr(obj, "validate", None)
        if callable(validate):
            validate()
    except (TypeError, ValueError, ArithmeticError) as e:
        raise ConfigError(f"config section {section} is invalid: {e}") from None
    return obj


def section_dict(obj: Any) -> dict[str, Any]:
    """A config dataclass as a JSON-able dict (tuples become lists)."""

    def conv(v):
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return {f.name: conv(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def load_yaml(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise MissingInputError(f"config file {path} does not exist.")
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {path} is not valid YAML ({str(e).splitlines()[0]}).") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must be a mapping of sections.")
    return data


def default_yaml_text() -> str:
    return resources.files("deepcloth.configs").joinpath("default.yaml").read_text()


def parse_set(items: Iterable[str]) -> dict[str, dict[str, Any]]:
    """``["align.iterations=300", "body.model=smpl"]`` → nested dict (values parsed as YAML)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set expects section.key=value, got {item!r}.")
        lhs, rhs = item.split("=", 1)
        section, key = lhs.strip().split(".", 1)
        try:
            value = yaml.safe_load(rhs) if rhs.strip() else ""
        except yaml.YAMLError:
            value = rhs
        out.setdefault(section, {})[key] = value
    return out


def merge(base: dict, extra: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for section, values in extra.items():
        if not isinstance(values, dict):
            raise ConfigError(f"config section {section} must be a mapping of keys to values.")
        out.setdefault(section, {}).update(values)
    return out


def resolve(
    section_classes: dict[str, type],
    config_file: Path | None = None,
    sets: Iterable[str] = (),
) -> dict[str, Any]:
    """Defaults (dataclass defaults, then default.yaml) ← user file ← --set; returns
    {section: dataclass instance} for every known section."""
    raw = merge(yaml.safe_load(default_yaml_text()) or {}, {})
    if config_file is not None:
        raw = merge(raw, load_yaml(Path(config_file)))
    raw = merge(raw, parse_set(sets))
    for section in raw:
        if section not in section_classes:
            raise ConfigError(f"unknown config section {section!r} (known: {', '.join(section_classes)}).")
    return {name: build_section(cls, raw.get(name, {}) or {}, name) for name, cls in section_classes.items()}


def to_plain(resolved: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: section_dict(obj) for name, obj in resolved.items()}


def render_default_yaml(section_classes: dict[str, type]) -> str:
    """The documented default configuration (every key with its docstring as a comment)."""
    lines = [
        "# deepcloth default configuration: every key, its default and what it means.",
        "# Override with --config FILE (same layout, any subset) or --set section.key=value.",
        "",
    ]
    for name, cls in section_classes.items():
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        if doc and not doc.startswith(cls.__name__ + "("):
            lines.append(f"# {doc}")
        lines.append(f"{name}:")
        docs = field_docs(cls)
        obj = cls()
        for f in dataclasses.fields(cls):
            for chunk in textwrap.wrap(docs.get(f.name, ""), 96):
                lines.append(f"  # {chunk}")
            value = section_dict(obj)[f.name]
            dumped = yaml.safe_dump({f.name: value}, default_flow_style=True, sort_keys=False).strip()
            if dumped.startswith("{") and dumped.endswith("}"):
                dumped = dumped[1:-1]
            lines.append(f"  {dumped}")
        lines.append("")
    return "\n".join(lines)
