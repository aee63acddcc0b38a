"""The layering of docs/architecture.md, checked on the source: library packages never import a
stage or the CLI, nobody imports another module's private helper, the geometry module depends on
nothing of deepcloth but its errors, and its helpers have no second implementation elsewhere."""

from __future__ import annotations

import ast
from pathlib import Path

import deepcloth.geometry as geometry

ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / "deepcloth"
LIBRARY = ("body", "garment", "geometry", "segment", "synth", "scan", "render", "export", "nets", "train")
TOP = ("stages", "cli", "commands")


def _modules(*folders: Path):
    for folder in folders:
        yield from sorted(folder.rglob("*.py"))


def _imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module, [a.name for a in node.names], node.lineno
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], node.lineno


def test_library_packages_never_import_stages_or_the_cli():
    bad = []
    for pkg in LIBRARY:
        for path in _modules(PKG / pkg) if (PKG / pkg).is_dir() else ():
            for module, _, line in _imports(path):
                if any(module == f"deepcloth.{t}" or module.startswith(f"deepcloth.{t}.") for t in TOP):
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not bad, bad


def test_no_module_imports_a_private_helper_of_another():
    bad = []
    for path in _modules(PKG, ROOT / "bench"):
        for module, names, line in _imports(path):
            if module.startswith("deepcloth"):
                bad += [
                    f"{path.relative_to(ROOT)}:{line} imports {module}.{n}"
                    for n in names
                    if n.startswith("_") and not n.startswith("__")
                ]
    assert not bad, bad


def test_geometry_depends_on_nothing_of_deepcloth_but_errors():
    # deepcloth._warp (warp's banner kept quiet) imports nothing of deepcloth either
    for path in _modules(PKG / "geometry"):
        for module, _, line in _imports(path):
            assert not module.startswith("deepcloth.") or module.startswith(
                ("deepcloth.geometry", "deepcloth.errors", "deepcloth._warp")
            ), f"{path.name}:{line} imports {module}"
    assert not [m for m, _, _ in _imports(PKG / "_warp.py") if m.startswith("deepcloth")]


def test_geometry_helpers_have_one_implementation():
    names = set(geometry.__all__)
    dup = []
    for path in _modules(PKG):
        if path.parent.name == "geometry":
            continue
        for node in ast.parse(path.read_text()).body:  # module-level functions only (methods may wrap)
            if isinstance(node, ast.FunctionDef) and node.name.lstrip("_") in names:
                dup.append(f"{path.relative_to(ROOT)}:{node.lineno} defines {node.name}")
    assert not dup, dup
