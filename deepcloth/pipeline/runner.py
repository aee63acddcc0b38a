"""Running stages: cache keys, the run folder, the order of work.

The same functions serve ``deepcloth run`` (a range of stages), ``deepcloth stage`` (one stage,
for debugging and for Snakemake) and ``deepcloth status`` (keys computed without running).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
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


# --------------------------------------------------------------------------- run folder
@dataclass
class RunInfo:
    """What ``run.json`` records: the user's scan, by path and content hash."""

    scan: str
    scan_sha256: str
    created: str = ""

    @staticmethod
    def read(run_dir: Path) -> RunInfo | None:
        try:
            d = json.loads((run_dir / RUN_JSON).read_text())
            return RunInfo(d["scan"], d["scan_sha256"], d.get("created", ""))
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def write(self, run_dir: Path) -> None:
        tmp = run_dir / (RUN_JSON + ".part")
        tmp.write_text(json.dumps(dataclasses.asdict(self), indent=2))
        tmp.replace(run_dir / RUN_JSON)


def hash_scan(path: Path) -> str:
    if not path.exists():
        raise MissingInputError(f"scan {path} does not exist.")
    try:
        return store.sha256_path(path)
    except OSError as e:
        raise StorageError(f"cannot read scan {path} ({e.strerror}).") from None


def prepare_run_dir(run_dir: Path, scan: Path | None) -> RunInfo:
    """Record (or check) the scan of a run folder."""
    info = RunInfo.read(run_dir)
    if scan is None:
        if info is None:
            raise MissingInputError(
                f"{run_dir} is not a deepcloth run folder (no {RUN_JSON}); give the scan with --scan."
            )
        return info
    scan = scan.resolve()
    digest = hash_scan(scan)
    if info is None or info.scan != str(scan) or info.scan_sha256 != digest:
        info = RunInfo(str(scan), digest, time.strftime("%Y-%m-%dT%H:%M:%S"))
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            info.write(run_dir)
        except OSError as e:
            raise StorageError(f"cannot write to run folder {run_dir} ({e.strerror}).") from None
    return info


def resolve_config(
    run_dir: Path | None, config_file: Path | None, sets: tuple[str, ...] | list[str], reuse_saved: bool
) -> dict[str, Any]:
    """Defaults ← (the run folder's saved config, if ``reuse_saved``) ← --config ← --set."""
    classes = registry.section_classes()
    layers: list[str] = []
    if reuse_saved and run_dir is not None and (run_dir / CONFIG_YAML).exists() and config_file is None:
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
    return {Path(p).name: store.sha256_file(Path(p)) for p in fn(cfg)}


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
        payload = {
            "stage": name,
            "version": mod.VERSION,
            "package": deepcloth.__version__,
            "config": plain[name],
            "sections": {s: plain[s] for s in getattr(mod, "SECTIONS", ())},
            "weights": weights_hashes(mod, resolved[name]),
            "inputs": inputs,
        }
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
    if stage_dir.exists() and entry is None:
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
        removed = store.clean_leftovers(run_dir)
        if removed:
            log.warning("removed leftovers of an interrupted run: %s", ", ".join(removed))
        save_config(run_dir, resolved)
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
        results = []
        for name in sorted(names, key=all_names.index):
            res = _run_one(run_dir, name, resolved, keys[name], progress_factory, force)
            results.append(res)
            if on_result:
                on_result(res)
        return results
