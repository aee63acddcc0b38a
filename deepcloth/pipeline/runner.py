"""Running stages: cache keys, the run folder, the order of work.

The same functions serve ``deepcloth run`` (a range of stages), ``deepcloth stage`` (one stage,
for debugging and for Snakemake) and ``deepcloth status`` (keys computed without running).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

import deepcloth
from deepcloth.errors import DeepclothError, MissingInputError, StageError, StorageError, UsageError
from deepcloth.pipeline import config as cfgmod
from deepcloth.pipeline import registry, store
from deepcloth.pipeline.stage import Context

log = logging.getLogger("deepcloth")

RUN_JSON = "run.json"
CONFIG_YAML = "config.yaml"
RUN_SIGNATURE = "deepcloth run folder"
"""The ``deepcloth`` field of ``run.json``: what makes a folder a run folder deepcloth may write
into (and clean up in). A folder without it is never written into unless it is empty."""
RUN_FORMAT = 1
KEY_SCHEME = 2
"""Version of how cache keys are computed: bumping it invalidates every stored entry.
2: the scheme itself, the content of files named by ``*_path`` config fields, COLMAP folders
hashed by the files the reader reads."""


# --------------------------------------------------------------------------- run folder
@dataclass
class RunInfo:
    """What ``run.json`` records: the user's scan, by path and content hash (plus deepcloth's
    signature, which is what makes the folder a run folder)."""

    scan: str
    scan_sha256: str
    created: str = ""

    @staticmethod
    def read(run_dir: Path) -> RunInfo | None:
        """The run folder's record, or None if ``run_dir`` is not a run folder deepcloth made."""
        try:
            p = run_dir / RUN_JSON
            if p.is_symlink() or not p.is_file() or p.stat().st_size > 1 << 16:
                return None
            d = json.loads(p.read_text())
            if d.get("deepcloth") != RUN_SIGNATURE or not isinstance(d.get("format"), int):
                return None
            if not isinstance(d["scan"], str) or not isinstance(d["scan_sha256"], str):
                return None
            return RunInfo(d["scan"], d["scan_sha256"], d.get("created", ""))
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None

    def write(self, run_dir: Path) -> None:
        doc = {"deepcloth": RUN_SIGNATURE, "format": RUN_FORMAT, "version": deepcloth.__version__}
        doc.update(dataclasses.asdict(self))
        tmp = run_dir / (RUN_JSON + ".part")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(run_dir / RUN_JSON)


def scan_files(path: Path) -> list[Path]:
    """The files the scan reader will read for ``path`` (``deepcloth.scan.io.scan_files``: checked
    cheaply first, so that a wrong path fails fast and nothing else is hashed)."""
    from deepcloth.scan.io import scan_files as reader_files

    return reader_files(path)


def hash_scan(path: Path) -> str:
    """Content hash of the scan: of the file, or of the files of a COLMAP folder the reader reads
    (validated first: nothing else in the folder is read)."""
    files = scan_files(path)
    try:
        if path.is_dir():
            return store.sha256_files(path, files)
        return store.file_digest(path)
    except OSError as e:
        raise StorageError(f"cannot read scan {path} ({e.strerror}).") from None


def check_run_folder(run_dir: Path) -> RunInfo | None:
    """The run folder's record; None if ``run_dir`` is missing or empty (deepcloth may make it a
    run folder); StorageError if it holds anything else (deepcloth never writes into, or deletes
    from, a folder it did not make)."""
    info = RunInfo.read(run_dir)
    if info is not None:
        return info
    if not run_dir.exists() and not run_dir.is_symlink():
        return None
    if not run_dir.is_dir():
        raise StorageError(f"--out {run_dir} is not a folder.")
    try:
        entries = list(run_dir.iterdir())
    except OSError as e:
        raise StorageError(f"cannot read the folder {run_dir} ({e.strerror}).") from None
    stages = set(registry.stages())
    if all(
        (e.name == store.LOCK and store.is_lock_file(e)) or (e.name in stages and store.is_empty_dir(e))
        for e in entries
    ):
        return None  # only what a deepcloth run (or Snakemake for it) makes before run.json
    if _legacy_run_json(run_dir):
        raise StorageError(
            f"{run_dir} was made by an older deepcloth (its {RUN_JSON} has no signature) whose results cannot be "
            f"reused; remove it or give a new folder."
        )
    raise StorageError(
        f"{run_dir} is not empty and is not a deepcloth run folder (no {RUN_JSON} written by deepcloth); "
        f"give a new or empty folder."
    )


def _legacy_run_json(run_dir: Path) -> bool:
    try:
        d = json.loads((run_dir / RUN_JSON).read_text())
        return isinstance(d, dict) and set(d) == {"scan", "scan_sha256", "created"}
    except (OSError, ValueError):
        return False


@contextlib.contextmanager
def open_run(run_dir: Path, scan: Path | None, lock_timeout: float = 0.0) -> Iterator[RunInfo]:
    """Hold the run folder's lock and yield its record: the scan is validated and hashed first, the
    folder must be new, empty or a run folder, and nothing is written before the lock is held
    (``run.json`` is rewritten only when the scan changed)."""
    run_dir = Path(run_dir)
    digest = None
    if scan is not None:
        scan = Path(scan).resolve()
        digest = hash_scan(scan)
    info = check_run_folder(run_dir)
    if info is None and scan is None:
        raise MissingInputError(f"{run_dir} is not a deepcloth run folder (no {RUN_JSON}); give the scan with --scan.")
    with store.run_lock(run_dir, timeout=lock_timeout):
        info = check_run_folder(run_dir)  # again, under the lock
        if scan is not None and (info is None or info.scan != str(scan) or info.scan_sha256 != digest):
            info = RunInfo(str(scan), digest, time.strftime("%Y-%m-%dT%H:%M:%S"))
            try:
                info.write(run_dir)
            except OSError as e:
                raise StorageError(f"cannot write to run folder {run_dir} ({e.strerror}).") from None
        if info is None:
            raise MissingInputError(
                f"{run_dir} is not a deepcloth run folder (no {RUN_JSON}); give the scan with --scan."
            )
        yield info


def prepare_run_dir(run_dir: Path, scan: Path | None, lock_timeout: float = 0.0) -> RunInfo:
    """Record (or check) the scan of a run folder (under its lock, released on return)."""
    with open_run(run_dir, scan, lock_timeout) as info:
        return info


def resolve_config(
    run_dir: Path | None, config_file: Path | None, sets: tuple[str, ...] | list[str], reuse_saved: bool
) -> dict[str, Any]:
    """Defaults ← (the run folder's saved config, if ``reuse_saved``) ← --config ← --set."""
    classes = registry.section_classes()
    layers: list[str] = []
    saved_ok = run_dir is not None and RunInfo.read(run_dir) is not None  # never a stranger's config.yaml
    if reuse_saved and saved_ok and (run_dir / CONFIG_YAML).exists() and config_file is None:
        saved = cfgmod.load_yaml(run_dir / CONFIG_YAML)
        # keep only sections that still exist; keys are validated below
        for section, values in saved.items():
            if section in classes and isinstance(values, dict):
                layers.extend(
                    f"{section}.{k}={json.dumps(v)}"
                    for k, v in values.items()
                    if k in {f.name for f in dataclasses.fields(classes[section])}
                )
    return cfgmod.resolve(classes, config_file, [*layers, *sets])


def save_config(run_dir: Path, resolved: dict[str, Any]) -> None:
    text = yaml.safe_dump(cfgmod.to_plain(resolved), sort_keys=True)
    tmp = run_dir / (CONFIG_YAML + ".part")
    tmp.write_text("# resolved configuration of the last run in this folder\n" + text)
    tmp.replace(run_dir / CONFIG_YAML)


# --------------------------------------------------------------------------- keys
def weights_hashes(mod, cfg) -> dict[str, str]:
    fn = getattr(mod, "weights", None)
    if fn is None:
        return {}
    return {Path(p).name: store.file_digest(Path(p)) for p in fn(cfg)}


def file_hashes(sections: dict[str, Any], may_name_files: dict[str, tuple[str, ...]] | None = None) -> dict[str, str]:
    """Content hash of every file a config field names (fields called ``*_path``, e.g.
    ``body.model_path``, ``body.uv_path``), keyed ``section.field``; a path that is not a file is
    recorded as such (the stage then fails with its own error). ``may_name_files`` lists, per
    section, fields that hold either a name or a file (a stage's ``FILE_FIELDS``, e.g.
    ``animate.motion``): they are hashed when they name an existing file."""
    out = {}
    extra = may_name_files or {}
    for section, cfg in sections.items():
        for f in dataclasses.fields(cfg):
            value = getattr(cfg, f.name)
            if not isinstance(value, str) or not value:
                continue
            optional = f.name in extra.get(section, ())
            if not (f.name.endswith("_path") or optional):
                continue
            p = Path(value).expanduser()
            if optional and not p.is_file():
                continue
            try:
                out[f"{section}.{f.name}"] = "sha256:" + store.file_digest(p) if p.is_file() else "not a file"
            except OSError as e:
                raise StorageError(f"cannot read {section}.{f.name} = {value} ({e.strerror}).") from None
    return out


def key_parts(name: str, resolved: dict[str, Any], plain: dict[str, Any] | None = None) -> dict[str, Any]:
    """What stage ``name``'s cache key is made of besides its inputs: the hashing scheme, the stage
    and its VERSION, the package version, its resolved config section and the shared sections it
    declares, its weights' hashes and the content of files its config names. The Snakefile puts
    exactly this in each rule's params."""
    mod = registry.get(name)
    plain = cfgmod.to_plain(resolved) if plain is None else plain
    sections = (name, *getattr(mod, "SECTIONS", ()))
    return {
        "scheme": KEY_SCHEME,
        "stage": name,
        "version": mod.VERSION,
        "package": deepcloth.__version__,
        "config": plain[name],
        "sections": {s: plain[s] for s in getattr(mod, "SECTIONS", ())},
        "weights": weights_hashes(mod, resolved[name]),
        "files": file_hashes({s: resolved[s] for s in sections}, {name: tuple(getattr(mod, "FILE_FIELDS", ()))}),
    }


def stage_keys(resolved: dict[str, Any], info: RunInfo) -> dict[str, str]:
    """The cache key of every registered stage, in order (pure: runs nothing)."""
    plain = cfgmod.to_plain(resolved)
    keys: dict[str, str] = {}
    for name, mod in registry.stages().items():
        inputs = {}
        for inp, src in mod.INPUTS.items():
            if src == "user":
                inputs[inp] = "sha256:" + info.scan_sha256
            else:
                stage, _, output = src.partition(".")
                inputs[inp] = f"{keys[stage]}:{output}"
        payload = {**key_parts(name, resolved, plain), "inputs": inputs}
        keys[name] = store.sha256_bytes(store.canonical_json(payload).encode())
    return keys


# --------------------------------------------------------------------------- status
@dataclass
class StageStatus:
    stage: str
    state: str  # done | stale | missing
    key: str
    stored_key: str | None = None
    wall_s: float | None = None
    metrics: dict[str, Any] = field(default_factory=dict)


def status(run_dir: Path, resolved: dict[str, Any] | None = None) -> list[StageStatus]:
    info = RunInfo.read(run_dir)
    if info is None:
        raise MissingInputError(f"{run_dir} is not a deepcloth run folder (no {RUN_JSON}).")
    if resolved is None:
        resolved = resolve_config(run_dir, None, (), reuse_saved=True)
    keys = stage_keys(resolved, info)
    out = []
    upstream_ok = True
    for name, mod in registry.stages().items():
        entry = store.read_entry(run_dir / name, name, mod.OUTPUTS)
        if entry is None:
            out.append(StageStatus(name, "missing", keys[name]))
            upstream_ok = False
            continue
        state = "done" if entry.key == keys[name] and upstream_ok else "stale"
        upstream_ok = upstream_ok and state == "done"
        out.append(StageStatus(name, state, keys[name], entry.key, entry.timings.get("wall_s"), entry.metrics))
    return out


# --------------------------------------------------------------------------- running
@dataclass
class StageResult:
    stage: str
    outcome: str  # cached | computed
    wall_s: float
    metrics: dict[str, Any]
    key: str


Reporter = Callable[[str, str], None]  # (stage, message)


def select(from_stage: str | None, until_stage: str | None) -> list[str]:
    names = list(registry.stages())
    for s in (from_stage, until_stage):
        if s is not None and s not in names:
            raise UsageError(f"unknown stage {s!r}; the stages are: {', '.join(names)}.")
    lo = names.index(from_stage) if from_stage else 0
    hi = names.index(until_stage) if until_stage else len(names) - 1
    if lo > hi:
        raise UsageError(f"--from {from_stage} comes after --until {until_stage}.")
    return names[lo : hi + 1]


def _run_one(
    run_dir: Path, name: str, resolved: dict[str, Any], key: str, progress_factory, force: bool
) -> StageResult:
    mod = registry.get(name)
    stage_dir = run_dir / name
    entry = store.read_entry(stage_dir, name, mod.OUTPUTS)
    if entry is not None and entry.key == key and not force:
        log.info("%s: cached (key %s)", name, key[:12])
        return StageResult(name, "cached", 0.0, entry.metrics, key)
    if (stage_dir.exists() or stage_dir.is_symlink()) and entry is None and not store.is_empty_dir(stage_dir):
        if not store.owned(stage_dir):
            raise StorageError(
                f"{stage_dir} was not written by deepcloth (no {store.MARKER}); move it away to run stage {name} here."
            )
        log.warning("%s: removing an invalid or partial entry", name)
        store.remove_tree(stage_dir)
    inputs: dict[str, Path] = {}
    info = RunInfo.read(run_dir)
    for inp, src in mod.INPUTS.items():
        if src == "user":
            inputs[inp] = Path(info.scan)
            continue
        up, _, output = src.partition(".")
        up_mod = registry.get(up)
        up_entry = store.read_entry(run_dir / up, up, up_mod.OUTPUTS)
        if up_entry is None:
            raise MissingInputError(
                f"stage {name} needs {up}.{output}, but stage {up} has not run in {run_dir}; "
                f"run it first (deepcloth run … --until {up})."
            )
        inputs[inp] = run_dir / up / up_mod.OUTPUTS[output]
    ctx = Context(
        sections={s: resolved[s] for s in getattr(mod, "SECTIONS", ())},
        progress_factory=progress_factory,
        run_dir=run_dir,
    )
    tmp = store.new_temp_dir(run_dir, name)
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    try:
        log.info("%s: computing (key %s)", name, key[:12])
        metrics = mod.run(inputs, resolved[name], tmp, ctx) or {}
        wall = time.perf_counter() - t0
        entry = store.commit(
            run_dir,
            name,
            tmp,
            mod.OUTPUTS,
            key,
            metrics,
            {"wall_s": round(wall, 4), "started": started, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")},
            {
                "version": mod.VERSION,
                "package_version": deepcloth.__version__,
                "config": cfgmod.section_dict(resolved[name]),
                "inputs": {k: str(v) for k, v in inputs.items()},
            },
        )
    except DeepclothError:
        store.remove_tree(tmp)
        raise
    except MemoryError:
        store.remove_tree(tmp)
        raise StageError(f"stage {name} ran out of memory.") from None
    except OSError as e:
        store.remove_tree(tmp)
        raise StorageError(f"stage {name} could not read or write a file ({e}).") from e
    except BaseException:
        store.remove_tree(tmp)
        raise
    log.info("%s: done in %.2f s", name, wall)
    log.debug("%s metrics: %s", name, entry.metrics)
    return StageResult(name, "computed", wall, entry.metrics, key)


def run_stages(
    run_dir: Path,
    names: list[str],
    resolved: dict[str, Any],
    *,
    force: bool = False,
    progress_factory=None,
    lock_timeout: float = 0.0,
    on_result: Callable[[StageResult], None] | None = None,
) -> list[StageResult]:
    """Run ``names`` (in pipeline order) in ``run_dir``; earlier stages must be done."""
    info = RunInfo.read(run_dir)
    if info is None:
        raise MissingInputError(f"{run_dir} is not a deepcloth run folder (no {RUN_JSON}).")
    all_names = list(registry.stages())
    with store.run_lock(run_dir, timeout=lock_timeout):
        info = RunInfo.read(run_dir)  # again, under the lock
        if info is None:
            raise MissingInputError(f"{run_dir} is not a deepcloth run folder (no {RUN_JSON}).")
        removed, kept = store.clean_leftovers(run_dir)
        if removed:
            log.warning("removed leftovers of an interrupted run: %s", ", ".join(removed))
        if kept:
            log.warning("left alone (not provably deepcloth's): %s", ", ".join(kept))
        keys = stage_keys(resolved, info)
        first = min(all_names.index(n) for n in names)
        for before in all_names[:first]:
            mod = registry.get(before)
            if before in {src.split(".")[0] for n in names for src in registry.get(n).INPUTS.values()}:
                entry = store.read_entry(run_dir / before, before, mod.OUTPUTS)
                if entry is None or entry.key != keys[before]:
                    raise MissingInputError(
                        f"stage {before} is not up to date in {run_dir}; run it first "
                        f"(deepcloth run … --until {before}, or drop --from)."
                    )
        save_config(run_dir, resolved)  # after the checks: a refused run leaves config.yaml as it was
        results = []
        for name in sorted(names, key=all_names.index):
            res = _run_one(run_dir, name, resolved, keys[name], progress_factory, force)
            results.append(res)
            if on_result:
                on_result(res)
        return results
