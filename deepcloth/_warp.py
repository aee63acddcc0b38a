"""Keep NVIDIA Warp's start-up banner and "no CUDA driver" notice out of the user's way.

Warp (used by Anny's skinning and by newton) prints a greeting on initialisation unless its log
level is above INFO, and its native library writes a CUDA-driver warning straight to file
descriptor 2 on machines without a GPU. ``quiet_warp()`` raises the log level and initialises Warp
once with descriptor 2 pointed at /dev/null. Set DEEPCLOTH_WARP_VERBOSE=1 to see everything."""

from __future__ import annotations

import contextlib
import os
import sys

_DONE = False


@contextlib.contextmanager
def silenced_fd(fd: int = 2):
    """Point a C-level file descriptor at /dev/null for the duration."""
    (sys.stderr if fd == 2 else sys.stdout).flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def quiet_warp() -> None:
    global _DONE
    if _DONE or os.environ.get("DEEPCLOTH_WARP_VERBOSE"):
        return
    import warp

    cfg = warp.config
    if hasattr(cfg, "log_level"):
        cfg.log_level = getattr(warp, "LOG_ERROR", getattr(warp, "LOG_WARNING", cfg.log_level))
    if hasattr(cfg, "quiet"):
        cfg.quiet = True
    with silenced_fd(2), silenced_fd(1):
        warp.init()
    _DONE = True
