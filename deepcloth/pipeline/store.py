"""The artefact store: one folder per stage inside a run folder, committed atomically.

Layout of a run folder::

    <run>/run.json          the scan it was made from (path, content hash)
    <run>/config.yaml       the resolved configuration of the last run
    <run>/logs/*.log        one log file per invocation
    <run>/<stage>/          the stage's output files + manifest.json (written last)
    <run>/.lock             held (flock) by the one process writing this run folder

A stage folder is valid only if its ``manifest.json`` parses, names the stage, and every file it
lists exists with the recorded size and sha256. Anything else is a miss: it is removed and
recomputed. Writing goes to ``<run>/.tmp-<stage>-<uuid>/``; outputs are validated (present,
non-empty, finite), the manifest is written last, then the folder is renamed into place.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import math
import os
import shutil
import signal
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deepcloth.errors import StageError, StorageError

MANIFEST = "manifest.json"
FAULT_ENV = "DEEPCLOTH_FAULT"
"""Fault injection for tests: ``<stage>:<point>`` with point one of ``after-outputs`` (outputs in
the temp folder, nothing validated), ``mid-manifest`` (half a manifest on disk) or ``mid-swap``
(old folder moved away, new one not yet in place). The process SIGKILLs itself there."""


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_path(path: Path) -> str:
    """Content hash of a file, or of a folder (names + contents of every file, sorted)."""
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    h = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(path)).encode() + b"\0" + sha256_file(p).encode())
    return h.hexdigest()


def maybe_fault(stage: str, point: str) -> None:
    want = os.environ.get(FAULT_ENV, "")
    if want == f"{stage}:{point}":
        os.kill(os.getpid(), signal.SIGKILL)


# --------------------------------------------------------------------------- validation
def _finite_json(path: Path) -> None:
    def bad_constant(name: str):
        raise ValueError(f"non-finite number {name}")

    json.loads(path.read_text(), parse_constant=bad_constant)


def _finite_array(arr) -> bool:
    import numpy as np

    return not (np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all())


def validate_output(path: Path) -> None:
    """Raise StageError if an output file is missing, empty or holds NaN/Inf."""
    if not path.exists():
        raise StageError(f"stage output {path.name} was not written.")
    if path.is_file() and path.stat().st_size == 0:
        raise StageError(f"stage output {path.name} is empty.")
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            _finite_json(path)
        elif suffix in (".npy", ".npz"):
            import numpy as np

            data = np.load(path, allow_pickle=False)
            arrays = [data[k] for k in data.files] if suffix == ".npz" else [data]
            if not all(_finite_array(a) for a in arrays):
                raise ValueError("non-finite values")
        elif suffix in (".ply", ".obj", ".off", ".stl", ".glb"):
            import numpy as np
            import trimesh

            geom = trimesh.load(path, process=False, force="mesh")
            if len(geom.vertices) == 0:
                raise ValueError("no vertices")
            if not np.isfinite(geom.vertices).all():
                raise ValueError("non-finite vertex coordinates")
    except StageError:
        raise
    except Exception as e:  # noqa: BLE001 - any parse failure means the output is bad
        raise StageError(f"stage output {path.name} is invalid ({e}).") from None


# --------------------------------------------------------------------------- entries
@dataclass
class Entry:
    stage: str
    key: str
    files: dict[str, dict[str, Any]]
    metrics: dict[str, Any]
    timings: dict[str, float]
    manifest: dict[str, Any]


def read_entry(stage_dir: Path, stage: str, outputs: dict[str, str]) -> Entry | None:
    """The valid entry in ``stage_dir``, or None (missing, partial, corrupt or altered)."""
    mpath = stage_dir / MANIFEST
    try:
        manifest = json.loads(mpath.read_text())
        if manifest.get("stage") != stage or not isinstance(manifest.get("key"), str):
            return None
        files = manifest["files"]
        if set(files) != set(outputs):
            return None
        for name, info in files.items():
            p = stage_dir / info["path"]
            if info["path"] != outputs[name] or not p.is_file():
                return None
            if p.stat().st_size != info["bytes"] or sha256_file(p) != info["sha256"]:
                return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return Entry(stage, manifest["key"], files, manifest.get("metrics", {}), manifest.get("timings", {}), manifest)


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
    if path.exists() and not path.is_dir():
        path.unlink()


def clean_leftovers(run_dir: Path) -> list[str]:
    """Remove temp and swap folders a crashed writer left behind (call under the lock)."""
    removed = []
    for p in run_dir.glob(".tmp-*"):
        remove_tree(p)
        removed.append(p.name)
    for p in run_dir.glob(".old-*"):
        remove_tree(p)
        removed.append(p.name)
    return removed


def new_temp_dir(run_dir: Path, stage: str) -> Path:
    tmp = run_dir / f".tmp-{stage}-{uuid.uuid4().hex[:12]}"
    tmp.mkdir(parents=True)
    return tmp


def _json_safe(metrics: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in metrics.items():
        if hasattr(v, "item"):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            raise StageError(f"stage metric {k} is not finite ({v}).")
        if not isinstance(v, (int, float, str, bool)) and v is not None:
            v = str(v)
        out[k] = v
    return out


def commit(
    run_dir: Path,
    stage: str,
    tmp: Path,
    outputs: dict[str, str],
    key: str,
    metrics: dict[str, Any],
    timings: dict[str, float],
    extra: dict[str, Any],
) -> Entry:
    """Validate the outputs in ``tmp``, write the manifest last, move the folder into place."""
    maybe_fault(stage, "after-outputs")
    files = {}
    for name, fname in outputs.items():
        p = tmp / fname
        validate_output(p)
        files[name] = {"path": fname, "bytes": p.stat().st_size, "sha256": sha256_file(p)}
    unexpected = sorted(q.name for q in tmp.iterdir() if q.name not in set(outputs.values()) and q.name != MANIFEST)
    manifest = {
        "stage": stage,
        "key": key,
        "files": files,
        "extra_files": unexpected,
        "metrics": _json_safe(metrics),
        "timings": timings,
        **extra,
    }
    text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False)
    part = tmp / (MANIFEST + ".part")
    with open(part, "w") as f:
        if os.environ.get(FAULT_ENV) == f"{stage}:mid-manifest":
            f.write(text[: len(text) // 2])
            f.flush()
            os.fsync(f.fileno())
            maybe_fault(stage, "mid-manifest")
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(part, tmp / MANIFEST)
    final = run_dir / stage
    old = None
    if final.exists():
        old = run_dir / f".old-{stage}-{uuid.uuid4().hex[:12]}"
        os.replace(final, old)
    maybe_fault(stage, "mid-swap")
    os.replace(tmp, final)
    _fsync_dir(run_dir)
    if old is not None:
        remove_tree(old)
    return Entry(stage, key, files, manifest["metrics"], timings, manifest)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------- lock
@contextlib.contextmanager
def run_lock(run_dir: Path, timeout: float = 0.0) -> Iterator[None]:
    """Exclusive lock of a run folder; waits up to ``timeout`` seconds, then StorageError."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / ".lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise StorageError(f"cannot open the lock file {path} ({e.strerror}).") from None
    deadline = time.monotonic() + timeout
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as e:
                if e.errno not in (errno.EAGAIN, errno.EACCES):
                    raise StorageError(f"cannot lock {run_dir} ({e.strerror}).") from None
                if time.monotonic() >= deadline:
                    try:
                        holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
                    except OSError:
                        holder = "?"
                    raise StorageError(
                        f"run folder {run_dir} is in use by another deepcloth process "
                        f"(pid {holder or '?'}); wait for it or pass a longer --lock-timeout."
                    ) from None
                time.sleep(0.2)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
