"""Guards that keep the library quiet and safe (issue #13, item 10), checked on the AST of every
module under deepcloth/: no library module prints, exits or loads untrusted pickles. Only the code
that talks to the user (``deepcloth/cli.py`` and ``deepcloth/commands/``) may print or exit; the
library raises deepcloth's typed errors and logs. ruff's T20 (pyproject.toml) bans print() too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / "deepcloth"
# programs, not library: the CLI, its sub-apps, and the stage worker (a `python -m` entry point whose
# client exits with its job's exit code and whose forked children end with os._exit)
USER_FACING = ("deepcloth/cli.py", "deepcloth/commands/", "deepcloth/pipeline/worker.py")

PRINTS_OR_EXITS = {
    "print": "prints",
    "pprint.pprint": "prints",
    "sys.stdout.write": "prints",
    "sys.stderr.write": "prints",
    "traceback.print_exc": "prints",
    "exit": "exits",
    "quit": "exits",
    "sys.exit": "exits",
    "os._exit": "exits",
    "os.abort": "exits",
}
UNSAFE_LOADS = {
    "pickle.load": "unpickles",
    "pickle.loads": "unpickles",
    "_pickle.load": "unpickles",
    "_pickle.loads": "unpickles",
    "dill.load": "unpickles",
    "dill.loads": "unpickles",
    "joblib.load": "unpickles",
    "pandas.read_pickle": "unpickles",
    "marshal.load": "unmarshals",
    "marshal.loads": "unmarshals",
    "shelve.open": "unpickles",
    "yaml.load": "loads YAML unsafely (use yaml.safe_load)",
    "yaml.load_all": "loads YAML unsafely (use yaml.safe_load_all)",
    "yaml.full_load": "loads YAML unsafely (use yaml.safe_load)",
    "yaml.full_load_all": "loads YAML unsafely (use yaml.safe_load_all)",
    "yaml.unsafe_load": "loads YAML unsafely (use yaml.safe_load)",
    "yaml.unsafe_load_all": "loads YAML unsafely (use yaml.safe_load_all)",
}


def _aliases(tree: ast.AST) -> dict[str, str]:
    """Local name → dotted name it stands for (``import numpy as np``, ``from sys import exit``)."""
    names: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    names[a.asname] = a.name
                else:
                    names[a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                names[a.asname or a.name] = f"{node.module}.{a.name}"
    return names


def _dotted(node: ast.AST, aliases: dict[str, str]) -> str | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    parts.append(aliases.get(node.id, node.id))
    return ".".join(reversed(parts))


def _keyword_is(call: ast.Call, name: str, value: object) -> bool:
    return any(k.arg == name and isinstance(k.value, ast.Constant) and k.value.value is value for k in call.keywords)


def _keyword_given(call: ast.Call, name: str) -> bool:
    return any(k.arg == name or k.arg is None for k in call.keywords)


def violations(source: str, user_facing: bool = False) -> list[str]:
    """What ``source`` does that a library module must not: ``"line N: <call> <why>"`` each."""
    tree = ast.parse(source)
    aliases = _aliases(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and node.exc is not None:
            exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if _dotted(exc, aliases) in ("SystemExit", "builtins.SystemExit"):
                if not user_facing:
                    found.append(f"line {node.lineno}: raise SystemExit exits")
        if isinstance(node, ast.ClassDef):
            bases = {_dotted(b, aliases) for b in node.bases}
            if bases & {"pickle.Unpickler", "_pickle.Unpickler"} and not any(
                isinstance(b, ast.FunctionDef) and b.name == "find_class" for b in node.body
            ):
                found.append(f"line {node.lineno}: {node.name} unpickles without restricting find_class")
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func, aliases)
        if name is None:
            continue
        name = name.removeprefix("builtins.")
        if name in PRINTS_OR_EXITS and not user_facing:
            found.append(f"line {node.lineno}: {name}() {PRINTS_OR_EXITS[name]}")
        elif name in UNSAFE_LOADS:
            found.append(f"line {node.lineno}: {name}() {UNSAFE_LOADS[name]}")
        elif name == "pickle.Unpickler":
            found.append(f"line {node.lineno}: pickle.Unpickler() unpickles without restriction")
        elif name == "torch.load" and not _keyword_is(node, "weights_only", True):
            found.append(f"line {node.lineno}: torch.load() without weights_only=True unpickles")
        elif name in ("numpy.load", "numpy.lib.npyio.load") and _keyword_given(node, "allow_pickle"):
            if not _keyword_is(node, "allow_pickle", False):
                found.append(f"line {node.lineno}: numpy.load() with allow_pickle unpickles")
    return found


def _library_modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        yield rel, path, rel.startswith(USER_FACING)


def test_no_library_module_prints_exits_or_loads_pickles():
    bad = []
    for rel, path, user_facing in _library_modules():
        bad += [f"{rel} {v}" for v in violations(path.read_text(), user_facing=user_facing)]
    assert not bad, "\n".join(bad)


def test_the_guard_scans_the_whole_package():
    rels = [rel for rel, _, _ in _library_modules()]
    assert "deepcloth/cli.py" in rels and "deepcloth/pipeline/config.py" in rels and len(rels) > 40


@pytest.mark.parametrize(
    "source",
    [
        "print('hello')",
        "import builtins\nbuiltins.print(1)",
        "import sys\nsys.exit(2)",
        "from sys import exit as bye\nbye(1)",
        "exit()",
        "quit()",
        "import os\nos._exit(1)",
        "raise SystemExit(3)",
        "import sys\nsys.stderr.write('x')",
        "import pickle\npickle.load(open('f', 'rb'))",
        "from pickle import loads\nloads(b'')",
        "import pickle as pk\npk.loads(b'')",
        "import pickle\npickle.Unpickler(f).load()",
        "import pickle\nclass U(pickle.Unpickler):\n    pass",
        "import yaml\nyaml.load(text, Loader=yaml.Loader)",
        "import yaml\nyaml.unsafe_load(text)",
        "import torch\ntorch.load('w.pt')",
        "import torch\ntorch.load('w.pt', weights_only=False)",
        "import torch\ntorch.load('w.pt', **kw)",
        "import numpy as np\nnp.load('a.npy', allow_pickle=True)",
        "from numpy import load\nload('a.npz', allow_pickle=flag)",
    ],
)
def test_the_guard_catches(source):
    assert violations(source), source


@pytest.mark.parametrize(
    "source",
    [
        "import logging\nlogging.getLogger('x').info('hello')",
        "console.print('a method, not the builtin')",
        "import yaml\nyaml.safe_load(text)",
        "import torch\ntorch.load('w.pt', weights_only=True, map_location='cpu')",
        "import numpy as np\nnp.load('a.npz')",
        "import numpy as np\nnp.load('a.npz', allow_pickle=False)",
        "import pickle\nclass U(pickle.Unpickler):\n    def find_class(self, m, n):\n        raise ValueError",
        "def f(print):\n    return print",
    ],
)
def test_the_guard_allows(source):
    assert not violations(source), violations(source)


def test_user_facing_code_may_print_and_exit_but_not_unpickle():
    assert not violations("import sys\nprint('x')\nsys.exit(1)", user_facing=True)
    assert violations("import pickle\npickle.loads(b'')", user_facing=True)
