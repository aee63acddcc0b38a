"""The artefact store: one folder per stage inside a run folder, committed atomically.

Layout of a run folder::

    <run>/run.json          the scan it was made from (path, content hash)
    <run>/config.yaml       the resolved configuration of the last run
    <run>/logs/*.log        one log file per invocation
    <run>/<stage>/          the stage's output files + manifest.json (written last)
    <run>/.lock             held (flock) by the one process writing this run folder

A stage folder is valid only if it holds deepcloth's marker file, its ``manifest.json`` parses,
names the stage, and every file it lists (the declared outputs and every other file the stage
wrote) exists with the recorded size and sha256. Anything else is a miss: it is removed (only if
the marker proves deepcloth wrote it) and recomputed. Writing goes to
``<run>/.tmp-<stage>-<12 hex>/`` (marker written first); outputs are validated (present,
non-empty, finite), the manifest is written last, then the folder is renamed into place.

Nothing is ever deleted unless deepcloth can prove it wrote it: a leftover must have deepcloth's
temp name pattern *and* hold the marker, and the caller works only in a folder whose ``run.json``
carries deepcloth's signature (``runner.RunInfo``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import math
import os
import re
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
MARKER = ".deepcloth-stage"
"""Written first into every temp folder (so it is in every stage folder and every leftover): the
proof that deepcloth made the folder, without which nothing in it is deleted."""
MARKER_TEXT = "written by deepcloth: a stage folder of a run folder\n"
LEFTOVER = re.compile(r"^\.(tmp|old)-[A-Za-z0-9_]+-[0-9a-f]{12}$")
"""The names of deepcloth's temp (``.tmp-``) and swap (``.old-``) folders."""
_NOT_LISTED = {MANIFEST, MANIFEST + ".part", MARKER}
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


_DIGESTS: dict[tuple, str] = {}


def file_digest(path: Path) -> str:
    """sha256 of a file, hashed once per process while its identity, size and mtime stay the same
    (a truncated or rewritten file is hashed again)."""
    st = os.stat(path)
    ident = (os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    digest = _DIGESTS.get(ident)
    if digest is None:
        digest = _DIGESTS[ident] = sha256_file(Path(path))
    return digest


def sha256_files(root: Path, files: list[Path]) -> str:
    """Content hash of the given files of a folder (relative names + contents, sorted)."""
    h = hashlib.sha256()
    for p in sorted(files, key=lambda q: q.relative_to(root).as_posix()):
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + file_digest(p).encode())
    return h.hexdigest()


def maybe_fault(stage: str, point: str) -> None:
    want = os.environ.get(FAULT_ENV, "")
    if want == f"{stage}:{point}":
        os.kill(os.getpid(), signal.SIGKILL)


def owned(path: Path) -> bool:
    """True if ``path`` is a real folder (not a link) holding deepcloth's marker file."""
    path = Path(path)
    try:
        return (
            path.is_dir()
            and not path.is_symlink()
            and (path / MARKER).is_file()
            and not (path / MARKER).is_symlink()
            and (path / MARKER).stat().st_size == len(MARKER_TEXT)
        )
    except OSError:
        return False


def is_empty_dir(path: Path) -> bool:
    """True if ``path`` is a real folder (not a link) with nothing in it (removing it loses nothing;
    Snakemake makes a job's output folder before the job runs)."""
    path = Path(path)
    try:
        return path.is_dir() and not path.is_symlink() and not any(path.iterdir())
    except OSError:
        return False


def is_lock_file(path: Path) -> bool:
    """True if ``path`` looks like deepcloth's lock file: a small regular file holding a pid or nothing."""
    path = Path(path)
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > 32:
            return False
        return path.read_bytes().strip().isdigit() or path.stat().st_size == 0
    except OSError:
        return False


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
    if not owned(stage_dir):
        return None
    mpath = stage_dir / MANIFEST
    try:
        manifest = json.loads(mpath.read_text())
        if manifest.get("stage") != stage or not isinstance(manifest.get("key"), str):
            return None
        files = manifest["files"]
        extra = manifest["extra_files"]
        if set(files) != set(outputs) or not isinstance(extra, dict):
            return None
        if any(info["path"] != outputs[name] for name, info in files.items()):
            return None
        listed = [(info["path"], info) for info in files.values()] + list(extra.items())
        # sizes first (cheap, catches truncation), then the content hashes (once per process)
        for rel, info in listed:
            p = stage_dir / rel
            if Path(rel).is_absolute() or ".." in Path(rel).parts or not p.is_file():
                return None
            if p.stat().st_size != info["bytes"]:
                return None
        for rel, info in listed:
            if file_digest(stage_dir / rel) != info["sha256"]:
                return None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return Entry(stage, manifest["key"], files, manifest.get("metrics", {}), manifest.get("timings", {}), manifest)


def remove_tree(path: Path) -> None:
    """Delete a folder deepcloth made (it must hold the marker); anything else is left alone."""
    path = Path(path)
    if not owned(path):
        return
    shutil.rmtree(path, ignore_errors=True)


def clean_leftovers(run_dir: Path) -> tuple[list[str], list[str]]:
    """Remove the temp and swap folders a killed writer left behind (call under the lock, in a run
    folder): only entries with deepcloth's temp name pattern that hold its marker. Returns the
    names removed and the names that match the pattern but are not provably deepcloth's (kept)."""
    removed, kept = [], []
    for p in sorted(run_dir.iterdir()):
        if not LEFTOVER.match(p.name):
            continue
        if owned(p):
            remove_tree(p)
            removed.append(p.name)
        else:
            kept.append(p.name)
    return removed, kept


def new_temp_dir(run_dir: Path, stage: str) -> Path:
    tmp = run_dir / f".tmp-{stage}-{uuid.uuid4().hex[:12]}"
    tmp.mkdir(parents=True)
    (tmp / MARKER).write_text(MARKER_TEXT)
    return tmp


def _written_files(tmp: Path) -> list[str]:
    """Every regular file under ``tmp`` (relative posix paths), except the manifest and the marker."""
    out = []
    for p in sorted(tmp.rglob("*")):
        rel = p.relative_to(tmp).as_posix()
        if rel in _NOT_LISTED or p.is_dir():
            continue
        if p.is_symlink() or not p.is_file():
            raise StageError(f"stage output {rel} is not a regular file.")
        out.append(rel)
    return out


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
        files[name] = {"path": fname, "bytes": p.stat().st_size, "sha256": file_digest(p)}
    declared = set(outputs.values())
    unexpected = {
        rel: {"bytes": (tmp / rel).stat().st_size, "sha256": file_digest(tmp / rel)}
        for rel in _written_files(tmp)
        if rel not in declared
    }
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
    if is_empty_dir(final):
        final.rmdir()
    if final.exists() or final.is_symlink():
        if not owned(final):
            raise StorageError(f"{final} was not written by deepcloth; move it away to run stage {stage} here.")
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
LOCK = ".lock"
_HELD: dict[tuple[int, str], int] = {}
"""Run folders whose lock this process holds ((pid, real path) -> depth; the pid, because a forked
child inherits the dict but not the lock): taking it again is a no-op."""


@contextlib.contextmanager
def run_lock(run_dir: Path, timeout: float = 0.0) -> Iterator[None]:
    """Exclusive lock of a run folder; waits up to ``timeout`` seconds, then StorageError.
    Re-entrant within a process. Creates nothing but the folder (if missing) and ``.lock``."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise StorageError(f"cannot create the run folder {run_dir} ({e.strerror}).") from None
    real = (os.getpid(), os.path.realpath(run_dir))
    if _HELD.get(real):
        _HELD[real] += 1
        try:
            yield
        finally:
            _HELD[real] -= 1
        return
    path = run_dir / LOCK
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
        _HELD[real] = 1
        try:
            yield
        finally:
            _HELD.pop(real, None)
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
