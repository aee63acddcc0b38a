"""``deepcloth doctor``: is everything deepcloth needs here and working?"""

from __future__ import annotations

import importlib
import importlib.metadata
import platform
import time

PACKAGES = (
    "numpy",
    "scipy",
    "torch",
    "anny",
    "open3d",
    "pymeshlab",
    "trimesh",
    "cv2",
    "safetensors",
    "warp",
    "typer",
    "rich",
)
"""What ``deepcloth run`` needs."""
DIST = {"cv2": "opencv-contrib-python-headless", "warp": "warp-lang", "skimage": "scikit-image"}


def cpu_name() -> str:
    """The processor's model name (benchmarks print it with their tables)."""
    from pathlib import Path

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(name: str) -> str:
    try:
        return importlib.metadata.version(DIST.get(name, name))
    except importlib.metadata.PackageNotFoundError:
        mod = importlib.import_module(name)
        return getattr(mod, "__version__", "?")


def run_checks(console) -> bool:
    from rich.table import Table

    t = Table(
        title=f"deepcloth doctor ({platform.python_implementation()} {platform.python_version()}, {platform.machine()})"
    )
    for col in ("check", "result", "detail"):
        t.add_column(col)
    ok_all = True

    def optional(name, module):
        from deepcloth.extras import EXTRAS

        extra, purpose = EXTRAS[module]
        try:
            importlib.import_module(module)
            t.add_row(name, "[green]ok[/]", f"{_version(module)} (optional: {purpose})")
        except ImportError:
            t.add_row(name, "[yellow]absent[/]", f"optional, for {purpose}: pip install 'deepcloth[{extra}]'")

    def row(name, fn):
        nonlocal ok_all
        t0 = time.perf_counter()
        try:
            detail = fn()
            t.add_row(name, "[green]ok[/]", f"{detail} ({time.perf_counter() - t0:.1f} s)")
        except Exception as e:  # noqa: BLE001 - doctor reports every failure
            ok_all = False
            t.add_row(name, "[red]FAIL[/]", f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")

    from deepcloth._warp import quiet_warp

    row("warp init", lambda: (quiet_warp(), "quiet")[1])
    for pkg in PACKAGES:
        row(f"import {pkg}", lambda pkg=pkg: (importlib.import_module(pkg), _version(pkg))[1])
    from deepcloth.extras import EXTRAS

    for module in EXTRAS:
        optional(f"import {module}", module)

    def torch_threads():
        import torch

        return f"{torch.__version__}, {torch.get_num_threads()} threads, cuda={torch.cuda.is_available()}"

    def renderer():
        import numpy as np
        import trimesh

        from deepcloth.render.offscreen import render_array

        img = render_array([(trimesh.creation.icosphere(2), (0.5, 0.5, 0.5))], (0, -1, 0), size=64)
        if img.min() == img.max():
            raise RuntimeError("blank image")
        return f"ray-cast renderer, {img.shape[1]}x{img.shape[0]}, mean {float(np.mean(img)):.0f}"

    def body():
        from deepcloth.body import load_body

        b = load_body("anny")
        v = b.tpose_vertices()
        return f"anny: {len(v)} vertices, {len(b.faces)} faces, {len(b.bone_names)} bones, height {v[:, 2].max() - v[:, 2].min():.2f} m"

    row("torch", torch_threads)
    row("renderer", renderer)
    row("body model", body)
    console.print(t)
    return ok_all
