"""The engine on a toy chain of three stages: cache keys, reuse, invalidation, corrupt entries,
config validation, the registry check."""

from __future__ import annotations

import dataclasses
import json
import types
from dataclasses import dataclass
from pathlib import Path

import pytest

from deepcloth.errors import ConfigError, MissingInputError, StageError, StorageError, UsageError
from deepcloth.pipeline import config as cfgmod
from deepcloth.pipeline import registry, runner, store

CALLS: list[str] = []


def _toy(name: str, src: str, bad_output: bool = False):
    @dataclass(frozen=True)
    class Config:
        scale: float = 1.0
        """Multiply the value by this."""
        label: str = name
        """A label written into the output."""

    def run(inputs, cfg, out, ctx):
        CALLS.append(name)
        if src == "user":
            value = len(Path(inputs["src"]).read_bytes())
        else:
            value = json.loads(Path(inputs["src"]).read_text())["value"]
        value = value * cfg.scale
        if bad_output:
            value = float("nan")
        (out / "out.json").write_text(json.dumps({"value": value, "label": cfg.label}, allow_nan=True))
        return {"value": value if not bad_output else 0.0}

    mod = types.ModuleType(f"toy_{name}")
    mod.NAME, mod.VERSION, mod.Config, mod.SECTIONS = name, 1, Config, ()
    mod.INPUTS = {"src": src}
    mod.OUTPUTS = {"out": "out.json"}
    mod.run = run
    return mod


@pytest.fixture
def toy(monkeypatch):
    mods = {"a": _toy("a", "user"), "b": _toy("b", "a.out"), "c": _toy("c", "b.out")}
    monkeypatch.setattr(registry, "stages", lambda: mods)
    monkeypatch.setattr(cfgmod, "default_yaml_text", lambda: "{}")
    CALLS.clear()
    return mods


def _run(tmp_path: Path, sets=(), force=False, names=None, scan=None):
    scan = scan or tmp_path / "scan.txt"
    if not scan.exists():
        scan.write_text("hello world")
    run_dir = tmp_path / "run"
    resolved = runner.resolve_config(None, None, list(sets), reuse_saved=False)
    runner.prepare_run_dir(run_dir, scan)
    return runner.run_stages(run_dir, names or list(registry.stages()), resolved, force=force), run_dir


def test_first_run_computes_then_everything_is_cached(toy, tmp_path):
    res, run_dir = _run(tmp_path)
    assert [r.outcome for r in res] == ["computed"] * 3
    assert CALLS == ["a", "b", "c"]
    CALLS.clear()
    res, _ = _run(tmp_path)
    assert [r.outcome for r in res] == ["cached"] * 3 and CALLS == []
    assert [s.state for s in runner.status(run_dir)] == ["done"] * 3
    assert json.loads((run_dir / "c" / "out.json").read_text())["value"] == 11.0


def test_changing_one_section_recomputes_it_and_downstream_only(toy, tmp_path):
    _run(tmp_path)
    CALLS.clear()
    res, run_dir = _run(tmp_path, sets=["b.scale=2"])
    assert [r.outcome for r in res] == ["cached", "computed", "computed"]
    assert CALLS == ["b", "c"]
    assert json.loads((run_dir / "c" / "out.json").read_text())["value"] == 22.0
    # status against the defaults again says b and c are stale
    states = [s.state for s in runner.status(run_dir, runner.resolve_config(None, None, [], False))]
    assert states == ["done", "stale", "stale"]


def test_cosmetic_config_changes_recompute_nothing(toy, tmp_path):
    _run(tmp_path)
    CALLS.clear()
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("c:\n  label: c\n  scale: 1\nb:\n  scale: 1.0\n")  # defaults, other order, int for float
    resolved = runner.resolve_config(None, cfg, [], reuse_saved=False)
    res = runner.run_stages(tmp_path / "run", ["a", "b", "c"], resolved)
    assert [r.outcome for r in res] == ["cached"] * 3 and CALLS == []


def test_changed_scan_recomputes_everything(toy, tmp_path):
    _run(tmp_path)
    (tmp_path / "scan.txt").write_text("another scan")
    CALLS.clear()
    res, _ = _run(tmp_path)
    assert [r.outcome for r in res] == ["computed"] * 3


@pytest.mark.parametrize("damage", ["truncate", "delete_manifest", "alter_manifest", "extra_garbage"])
def test_corrupt_entry_is_a_miss(toy, tmp_path, damage):
    _, run_dir = _run(tmp_path)
    target = run_dir / "b"
    if damage == "truncate":
        p = target / "out.json"
        p.write_bytes(p.read_bytes()[:5])
    elif damage == "delete_manifest":
        (target / "manifest.json").unlink()
    elif damage == "alter_manifest":
        m = json.loads((target / "manifest.json").read_text())
        m["files"]["out"]["sha256"] = "0" * 64
        (target / "manifest.json").write_text(json.dumps(m))
    else:
        (target / "manifest.json").write_text("{not json")
    assert store.read_entry(target, "b", {"out": "out.json"}) is None
    CALLS.clear()
    res, _ = _run(tmp_path)
    assert [r.outcome for r in res] == ["cached", "computed", "cached"] and CALLS == ["b"]
    assert store.read_entry(target, "b", {"out": "out.json"}) is not None


def test_force_recomputes_selected_stages(toy, tmp_path):
    _run(tmp_path)
    CALLS.clear()
    res, _ = _run(tmp_path, force=True, names=["b"])
    assert [r.outcome for r in res] == ["computed"] and CALLS == ["b"]


def test_from_needs_upstream_done(toy, tmp_path):
    scan = tmp_path / "scan.txt"
    scan.write_text("x")
    run_dir = tmp_path / "run"
    runner.prepare_run_dir(run_dir, scan)
    resolved = runner.resolve_config(None, None, [], reuse_saved=False)
    with pytest.raises(MissingInputError, match="stage b is not up to date"):
        runner.run_stages(run_dir, runner.select("c", None), resolved)
    assert not (run_dir / "c").exists()


def test_bad_output_is_not_cached(toy, tmp_path, monkeypatch):
    toy["b"].run = _toy("b", "a.out", bad_output=True).run
    with pytest.raises(StageError, match="out.json"):
        _run(tmp_path)
    run_dir = tmp_path / "run"
    assert not (run_dir / "b").exists()
    assert not list(run_dir.glob(".tmp-*"))


def test_select_and_unknown_stage(toy):
    assert runner.select("b", None) == ["b", "c"]
    assert runner.select(None, "b") == ["a", "b"]
    with pytest.raises(UsageError):
        runner.select("nope", None)
    with pytest.raises(UsageError):
        runner.select("c", "a")


def test_lock_prevents_two_writers(toy, tmp_path):
    run_dir = tmp_path / "run"
    with store.run_lock(run_dir):
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        q = ctx.Queue()

        def try_lock(q):
            try:
                with store.run_lock(run_dir, timeout=0.3):
                    q.put("got it")
            except StorageError as e:
                q.put(str(e))

        p = ctx.Process(target=try_lock, args=(q,))
        p.start()
        p.join(10)
        msg = q.get(timeout=5)
    assert "in use by another deepcloth process" in msg
    with store.run_lock(run_dir, timeout=0.1):  # free again
        pass


@pytest.mark.parametrize(
    "sets,match",
    [
        (["nosuch.key=1"], "unknown config section 'nosuch'"),
        (["a.nosuch=1"], "unknown config key a.nosuch"),
        (["a.scale=fast"], "a.scale must be a number"),
        (["a.label=3"], "a.label must be a string"),
        (["a_scale"], "section.key=value"),
    ],
)
def test_config_errors_name_the_key(toy, sets, match):
    with pytest.raises(ConfigError, match=match):
        runner.resolve_config(None, None, sets, reuse_saved=False)


def test_config_file_errors(toy, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        runner.resolve_config(None, bad, [], reuse_saved=False)
    bad.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="mapping"):
        runner.resolve_config(None, bad, [], reuse_saved=False)
    with pytest.raises(MissingInputError):
        runner.resolve_config(None, tmp_path / "none.yaml", [], reuse_saved=False)


def test_resolved_config_is_saved(toy, tmp_path):
    _, run_dir = _run(tmp_path, sets=["a.scale=3"])
    import yaml

    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["a"]["scale"] == 3.0 and saved["b"]["scale"] == 1.0
    # `stage` reuses the saved config by default
    resolved = runner.resolve_config(run_dir, None, [], reuse_saved=True)
    assert resolved["a"].scale == 3.0


def test_registry_chain_check():
    ok = {"a": _toy("a", "user"), "b": _toy("b", "a.out")}
    registry.check_chain(ok)
    bad = {"b": _toy("b", "a.out"), "a": _toy("a", "user")}
    with pytest.raises(TypeError, match="not an earlier stage's output"):
        registry.check_chain(bad)


def test_real_registry_inputs_come_from_earlier_stages():
    mods = registry.stages()
    assert list(mods)[0] == "cleanup"
    assert list(mods) == [s for s in registry.STAGE_ORDER if s in mods]
    seen: dict[str, set[str]] = {}
    for name, mod in mods.items():
        for src in mod.INPUTS.values():
            if src != "user":
                st, _, out = src.partition(".")
                assert out in seen[st], (name, src)
        seen[name] = set(mod.OUTPUTS)
        # every config field is documented
        docs = cfgmod.field_docs(mod.Config)
        assert set(docs) == {f.name for f in dataclasses.fields(mod.Config)}, name


def test_default_yaml_matches_the_dataclasses():
    text = cfgmod.default_yaml_text()
    assert text == cfgmod.render_default_yaml(registry.section_classes()), (
        "deepcloth/configs/default.yaml is out of date: regenerate it with "
        "`deepcloth config > deepcloth/configs/default.yaml`"
    )


def test_listing_the_stages_imports_no_heavy_library():
    """The CLI must start fast: stage modules import torch/open3d/warp only inside run()."""
    import subprocess
    import sys

    code = (
        "import sys; from deepcloth.pipeline import registry; registry.section_classes(); "
        "print(','.join(m for m in ('torch', 'open3d', 'warp', 'newton', 'pymeshlab') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"imported at registry time: {r.stdout.strip()}"
