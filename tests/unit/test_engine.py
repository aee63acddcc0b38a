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


def _toy(name: str, src: str, bad_output: bool = False, sections: tuple[str, ...] = (), extra: bool = False):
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
        if extra:  # files the stage writes besides its declared outputs (like segment's <garment>.ply)
            (out / "parts").mkdir()
            (out / "parts" / "extra.txt").write_text(f"extra of {name}: {value}\n")
        return {"value": value if not bad_output else 0.0}

    mod = types.ModuleType(f"toy_{name}")
    mod.NAME, mod.VERSION, mod.Config, mod.SECTIONS = name, 1, Config, sections
    mod.INPUTS = {"src": src}
    mod.OUTPUTS = {"out": "out.json"}
    mod.run = run
    return mod


@pytest.fixture
def toy(monkeypatch):
    # b reads the shared `body` section and writes a file besides its declared output
    mods = {"a": _toy("a", "user"), "b": _toy("b", "a.out", sections=("body",), extra=True), "c": _toy("c", "b.out")}
    monkeypatch.setattr(registry, "stages", lambda: mods)
    monkeypatch.setattr(cfgmod, "default_yaml_text", lambda: "{}")
    CALLS.clear()
    return mods


def _run(tmp_path: Path, sets=(), force=False, names=None, scan=None):
    scan = scan or tmp_path / "scan.ply"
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
    (tmp_path / "scan.ply").write_text("another scan")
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
    scan = tmp_path / "scan.ply"
    scan.write_text("x")
    run_dir = tmp_path / "run"
    runner.prepare_run_dir(run_dir, scan)
    resolved = runner.resolve_config(None, None, [], reuse_saved=False)
    with pytest.raises(MissingInputError, match="stage b is not up to date"):
        runner.run_stages(run_dir, runner.select("c", None), resolved)
    assert not (run_dir / "c").exists()


def test_bad_output_is_not_cached(toy, tmp_path, monkeypatch):
    toy["b"].run = _toy("b", "a.out", bad_output=True, sections=("body",)).run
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


# --------------------------------------------------------------------------- run folder: ownership
def _listing(root: Path) -> dict[str, bytes | None]:
    return {p.relative_to(root).as_posix(): (p.read_bytes() if p.is_file() else None) for p in root.rglob("*")}


def test_a_foreign_non_empty_folder_is_refused_and_left_untouched(toy, tmp_path):
    """Issue #13.1: a user's folder given as the run folder loses nothing."""
    user = tmp_path / "run"
    (user / "b").mkdir(parents=True)
    (user / "b" / "thesis.tex").write_text("x")
    (user / ".tmp-notes").write_text("x")
    (user / "config.yaml").write_text("mine")
    before = _listing(user)
    with pytest.raises(StorageError, match="not empty and is not a deepcloth run folder"):
        _run(tmp_path)
    assert _listing(user) == before  # nothing written (not even .lock), nothing deleted
    # a run.json without deepcloth's signature does not make a run folder
    (user / "run.json").write_text(json.dumps({"scan": "x", "scan_sha256": "y"}))
    with pytest.raises(StorageError, match="not a deepcloth run folder"):
        _run(tmp_path)
    (user / "run.json").write_text(json.dumps({"scan": "x", "scan_sha256": "y", "created": ""}))
    with pytest.raises(StorageError, match="made by an older deepcloth"):
        _run(tmp_path)
    assert runner.RunInfo.read(user) is None
    with pytest.raises(MissingInputError, match="not a deepcloth run folder"):
        runner.status(user)


def test_an_empty_folder_becomes_a_signed_run_folder(toy, tmp_path):
    (tmp_path / "run").mkdir()
    _, run_dir = _run(tmp_path)
    doc = json.loads((run_dir / "run.json").read_text())
    assert doc["deepcloth"] == runner.RUN_SIGNATURE and doc["format"] == runner.RUN_FORMAT
    assert all((run_dir / s / store.MARKER).is_file() for s in "abc")


def test_only_deepcloths_own_leftovers_are_removed(toy, tmp_path):
    _, run_dir = _run(tmp_path)
    (run_dir / ".tmp-notes").write_text("the user's")  # not deepcloth's name pattern
    (run_dir / "thesis.tex").write_text("the user's")
    lookalike = run_dir / ".tmp-b-0123456789ab"  # deepcloth's pattern, but no marker: not provably ours
    lookalike.mkdir()
    (lookalike / "data.txt").write_text("the user's")
    killed = store.new_temp_dir(run_dir, "b")  # what a killed writer leaves
    (killed / "out.json").write_text("{}")
    swapped = run_dir / ".old-c-abcdef012345"
    (run_dir / "c").rename(swapped)  # killed between the two renames of a commit
    CALLS.clear()
    res, _ = _run(tmp_path)
    assert [r.outcome for r in res] == ["cached", "cached", "computed"]
    assert not killed.exists() and not swapped.exists()
    assert (run_dir / ".tmp-notes").read_text() == "the user's"
    assert (run_dir / "thesis.tex").read_text() == "the user's"
    assert (lookalike / "data.txt").read_text() == "the user's"


def test_a_stage_folder_deepcloth_did_not_write_is_not_deleted(toy, tmp_path):
    _, run_dir = _run(tmp_path, names=["a"])
    (run_dir / "b").mkdir()
    (run_dir / "b" / "mine.txt").write_text("the user's")
    with pytest.raises(StorageError, match="was not written by deepcloth"):
        _run(tmp_path)
    assert (run_dir / "b" / "mine.txt").read_text() == "the user's"
    # a linked folder is not deepcloth's either, whatever it points to
    (run_dir / "b" / "mine.txt").unlink()
    (run_dir / "b").rmdir()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("keep")
    (run_dir / "b").symlink_to(elsewhere)
    with pytest.raises(StorageError, match="was not written by deepcloth"):
        _run(tmp_path)
    assert (elsewhere / "keep.txt").read_text() == "keep"


def test_a_refused_concurrent_run_changes_nothing(toy, tmp_path):
    """Issue #13.2: the lock is taken before run.json (or anything) is written."""
    import multiprocessing as mp

    _, run_dir = _run(tmp_path)
    before = _listing(run_dir)
    other = tmp_path / "other.ply"
    other.write_text("another scan")
    ctx = mp.get_context("fork")
    ready, done = ctx.Event(), ctx.Event()

    def hold(ready, done):
        with store.run_lock(run_dir):
            ready.set()
            done.wait(20)

    p = ctx.Process(target=hold, args=(ready, done))
    p.start()
    try:
        assert ready.wait(20)
        with pytest.raises(StorageError, match="in use by another deepcloth process"):
            runner.prepare_run_dir(run_dir, other)
        with pytest.raises(StorageError, match="in use by another deepcloth process"):
            runner.run_stages(run_dir, ["a"], runner.resolve_config(None, None, ["a.scale=5"], reuse_saved=False))
    finally:
        done.set()
        p.join(20)
    after = _listing(run_dir)
    before.pop(".lock"), after.pop(".lock")  # the holder wrote its pid
    assert after == before
    assert runner.RunInfo.read(run_dir).scan == str((tmp_path / "scan.ply").resolve())
    assert [s.state for s in runner.status(run_dir)] == ["done"] * 3


# --------------------------------------------------------------------------- artefacts are checked
def test_every_committed_file_is_in_the_manifest_and_checked(toy, tmp_path):
    """Issue #13.3: a file a stage wrote besides its declared outputs is hashed and verified."""
    _, run_dir = _run(tmp_path)
    manifest = json.loads((run_dir / "b" / "manifest.json").read_text())
    extra = run_dir / "b" / "parts" / "extra.txt"
    assert manifest["extra_files"]["parts/extra.txt"] == {
        "bytes": extra.stat().st_size,
        "sha256": store.sha256_file(extra),
    }
    extra.write_bytes(b"")  # truncate -s 0
    assert store.read_entry(run_dir / "b", "b", {"out": "out.json"}) is None
    assert [s.state for s in runner.status(run_dir)] == ["done", "missing", "stale"]
    CALLS.clear()
    res, _ = _run(tmp_path)
    assert [r.outcome for r in res] == ["cached", "computed", "cached"] and CALLS == ["b"]
    # same size, other bytes: the hash catches it
    text = extra.read_text()
    extra.write_text(text[:-2] + "x\n")
    CALLS.clear()
    res, _ = _run(tmp_path)
    assert CALLS == ["b"]


# --------------------------------------------------------------------------- cache keys
def _keys(tmp_path: Path, sets=()) -> dict[str, str]:
    scan = tmp_path / "scan.ply"
    scan.write_text("hello world")
    info = runner.RunInfo(str(scan), runner.hash_scan(scan))
    return runner.stage_keys(runner.resolve_config(None, None, list(sets), reuse_saved=False), info)


def test_a_declared_shared_section_is_part_of_the_key(toy, tmp_path):
    """Issue #13.11: changing body.gender recomputes the stage that declares `body` and downstream."""
    k0, k1 = _keys(tmp_path), _keys(tmp_path, ["body.gender=female"])
    assert k0["a"] == k1["a"] and k0["b"] != k1["b"] and k0["c"] != k1["c"]
    _run(tmp_path)
    CALLS.clear()
    res, _ = _run(tmp_path, sets=["body.gender=female"])
    assert [r.outcome for r in res] == ["cached", "computed", "computed"] and CALLS == ["b", "c"]


def test_the_real_stages_keys_follow_the_body_section(tmp_path):
    """align and segment declare `body`: a changed gender must change their keys, not cleanup's."""
    mods = registry.stages()
    assert "body" in mods["align"].SECTIONS and "body" in mods["segment"].SECTIONS
    k0, k1 = _keys(tmp_path), _keys(tmp_path, ["body.gender=female"])
    assert k0["cleanup"] == k1["cleanup"]
    assert k0["align"] != k1["align"] and k0["segment"] != k1["segment"]


def test_the_body_model_files_bytes_are_part_of_the_key(toy, tmp_path):
    """Issue #13.7: an SMPL .npz (or UV atlas) replaced at the same path changes the key."""
    import os

    model = tmp_path / "smpl.npz"
    uv = tmp_path / "uv.npz"
    model.write_bytes(b"model version 1")
    uv.write_bytes(b"atlas version 1")
    sets = [f"body.model_path={json.dumps(str(model))}", f"body.uv_path={json.dumps(str(uv))}"]
    k0 = _keys(tmp_path, sets)
    st = model.stat()
    model.write_bytes(b"model version 2")  # same path, same size
    os.utime(model, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a later write (timestamps are coarse)
    k1 = _keys(tmp_path, sets)
    assert k0["a"] == k1["a"] and k0["b"] != k1["b"] and k0["c"] != k1["c"]
    uv.write_bytes(b"atlas version two")
    k2 = _keys(tmp_path, sets)
    assert k2["b"] != k1["b"]
    # the same bytes under a new mtime keep the key
    os.utime(uv, ns=(st.st_atime_ns, st.st_mtime_ns + 5 * 10**9))
    assert _keys(tmp_path, sets) == k2


def test_the_hashing_scheme_version_is_part_of_every_key(toy, tmp_path, monkeypatch):
    k0 = _keys(tmp_path)
    monkeypatch.setattr(runner, "KEY_SCHEME", runner.KEY_SCHEME + 1)
    k1 = _keys(tmp_path)
    assert all(k0[s] != k1[s] for s in k0)


def test_from_refuses_an_out_of_date_upstream(toy, tmp_path):
    """Issue #13.11: --from c after b's config changed (b ran, but is stale) is refused, not served."""
    _run(tmp_path)
    CALLS.clear()
    for sets in (["b.scale=2"], ["a.scale=3"], ["body.gender=male"]):
        with pytest.raises(MissingInputError, match="stage b is not up to date"):
            _run(tmp_path, sets=sets, names=runner.select("c", None))
    assert CALLS == []
    assert [s.state for s in runner.status(tmp_path / "run")] == ["done"] * 3
    res, _ = _run(tmp_path, names=runner.select("c", None), force=True)  # up to date: allowed
    assert CALLS == ["c"]


# --------------------------------------------------------------------------- the scan is validated first
def test_a_folder_that_is_no_colmap_workspace_is_refused_before_any_hashing(toy, tmp_path, monkeypatch):
    """Issue #13.8: `deepcloth run .venv` must not read the folder before it is refused."""
    from deepcloth.errors import InputError

    folder = tmp_path / "venv"
    (folder / "lib").mkdir(parents=True)
    (folder / "lib" / "big.so").write_bytes(b"\0" * 1000)

    def no_hashing(*a, **k):
        raise AssertionError("hashed a file of a folder that is no scan")

    monkeypatch.setattr(store, "sha256_file", no_hashing)
    with pytest.raises(InputError, match="neither a COLMAP workspace"):
        runner.prepare_run_dir(tmp_path / "run", folder)
    assert not (tmp_path / "run").exists()
    for name in ("scan.exe", "empty.ply"):
        (tmp_path / name).write_bytes(b"" if name == "empty.ply" else b"x" * 100)
        with pytest.raises(InputError):
            runner.prepare_run_dir(tmp_path / "run", tmp_path / name)


def test_a_colmap_workspace_is_hashed_by_the_files_the_reader_reads(tmp_path):
    ws = tmp_path / "ws"
    sparse = ws / "sparse" / "0"
    sparse.mkdir(parents=True)
    for n in ("cameras", "images", "points3D"):
        (sparse / f"{n}.txt").write_text(f"# {n}\n")
    (ws / "images").mkdir()
    (ws / "images" / "0001.jpg").write_bytes(b"photo")
    assert runner.scan_files(ws) == [sparse / f"{n}.txt" for n in ("cameras", "images", "points3D")]
    h0 = runner.hash_scan(ws)
    (ws / "images" / "0002.jpg").write_bytes(b"another photo")  # not read: not hashed
    assert runner.hash_scan(ws) == h0
    (sparse / "points3D.txt").write_text("# points3D\n1 0 0 0 0 0 0 0\n")
    assert runner.hash_scan(ws) != h0
    (ws / "dense").mkdir()
    (ws / "dense" / "fused.ply").write_bytes(b"ply")
    assert runner.scan_files(ws) == [ws / "dense" / "fused.ply"]


def test_empty_stage_folders_made_before_the_job_are_no_obstacle(toy, tmp_path):
    """Snakemake makes a job's output folder before it runs `deepcloth stage`: empty, it loses nothing."""
    run_dir = tmp_path / "run"
    (run_dir / "a").mkdir(parents=True)
    _run(tmp_path, names=["a"])
    (run_dir / "b").mkdir()
    res, _ = _run(tmp_path)
    assert [r.outcome for r in res] == ["cached", "computed", "computed"]
    (run_dir / "unrelated").mkdir()  # but an empty folder of another name is not deepcloth's
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "unrelated").mkdir()
    with pytest.raises(StorageError, match="not a deepcloth run folder"):
        runner.prepare_run_dir(tmp_path / "other", tmp_path / "scan.ply")
