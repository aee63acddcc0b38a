"""Network weights on disk: safetensors only, checked name by name and shape by shape.

A weights file holds named tensors plus string metadata (the network's config as JSON); a model
card (``<name>.json`` beside it) says what data trained it, how, and what it measured. Nothing here
unpickles: a file that is not a safetensors file is refused before any tensor is read.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from dataclasses import fields
from pathlib import Path

from deepcloth.errors import ConfigError, ModelError

MAX_HEADER = 100 * 1024 * 1024
"""The largest safetensors JSON header read (bytes); a bigger one is not a weights file of ours."""


def _check_header(path: Path) -> dict:
    """The safetensors header of ``path`` (ModelError when the file is not one)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            if len(head) < 8:
                raise ModelError(f"{str(path)!r} is not a safetensors weights file (it is {len(head)} bytes long).")
            (n,) = struct.unpack("<Q", head)
            if not 2 <= n <= MAX_HEADER:
                raise ModelError(f"{str(path)!r} is not a safetensors weights file (no valid header).")
            raw = fh.read(n)
    except OSError as err:
        raise ModelError(f"Cannot read the weights file {str(path)!r}: {err.strerror or err}.") from None
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ModelError(f"{str(path)!r} is not a safetensors weights file (its header is not JSON).") from None
    if not isinstance(header, dict):
        raise ModelError(f"{str(path)!r} is not a safetensors weights file (its header is not a table).")
    return header


def read_metadata(path: str | Path) -> dict[str, str]:
    """The string metadata of a weights file (without reading its tensors)."""
    meta = _check_header(Path(path)).get("__metadata__") or {}
    return {str(k): str(v) for k, v in meta.items()}


def load_tensors(path: str | Path, expected: dict[str, tuple[int, ...]] | None = None) -> tuple[dict, dict[str, str]]:
    """(tensors, metadata) of a safetensors file. With ``expected`` (name → shape), every expected
    tensor must be there with that shape and nothing else may be: the first mismatch is a
    ModelError naming it."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"The weights file {str(path)!r} does not exist.")
    header = _check_header(path)
    meta = {str(k): str(v) for k, v in (header.get("__metadata__") or {}).items()}
    try:
        tensors = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise ModelError(f"The weights file {str(path)!r} is damaged: {str(err).splitlines()[0]}.") from None
    if expected is not None:
        for name, shape in expected.items():
            if name not in tensors:
                raise ModelError(f"The weights file {str(path)!r} lacks the tensor {name!r}.")
            if tuple(tensors[name].shape) != tuple(shape):
                raise ModelError(
                    f"The tensor {name!r} of {str(path)!r} has shape {tuple(tensors[name].shape)}, "
                    f"the network expects {tuple(shape)}."
                )
        extra = sorted(set(tensors) - set(expected))
        if extra:
            raise ModelError(f"The weights file {str(path)!r} holds a tensor the network lacks: {extra[0]!r}.")
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(t.isfinite().all()):
            raise ModelError(f"The tensor {name!r} of {str(path)!r} holds NaN or Inf.")
    return tensors, meta


def save_tensors(path: str | Path, tensors: dict, metadata: dict[str, str] | None = None) -> None:
    """Write ``tensors`` (name → torch tensor) atomically as safetensors with string ``metadata``."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata=metadata or {})
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a weights file is as readable as any
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_card(path: str | Path, card: dict) -> None:
    """Write a model card (JSON) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(card, indent=2, sort_keys=False, default=float) + "\n")
    os.replace(tmp, path)


def read_card(path: str | Path) -> dict | None:
    """A model card, or None when there is none."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def config_from_json(cls, text: str, what: str):
    """A network config dataclass ``cls`` from the JSON stored with its weights (ModelError when it
    is not JSON, has unknown keys or does not validate)."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError:
        raise ModelError(f"The {what} config stored with the weights is not JSON.") from None
    if not isinstance(d, dict):
        raise ModelError(f"The {what} config stored with the weights is not a table.")
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise ModelError(f"The stored {what} config has unknown keys {sorted(unknown)}.")
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    try:
        cfg = cls(**d)
        cfg.validate()
    except (ConfigError, TypeError) as err:
        raise ModelError(f"The stored {what} config is invalid: {err}") from None
    return cfg
