"""A stage worker: one long-lived process that has imported deepcloth and its heavy libraries once
and forks a child for every ``deepcloth`` command it is sent.

A stage in its own process pays 4-6 s of start-up before it computes (torch, Anny, whose ``roma``
pulls in ``torch._dynamo``, open3d, the CLI); the Snakefile runs every stage of every scan in its
own process, so on a small machine start-up ate the gain of running scans side by side. With the
worker a job's process is this module's small client: it sends its arguments, working folder and
environment and hands over its stdin, stdout and stderr (``SCM_RIGHTS``); the worker forks, the
child takes those three descriptors as its own and runs ``deepcloth.cli.main`` on the arguments,
and its exit code goes back to the client, which exits with it. Each job is still its own process
(a fork of a parent that has computed nothing, so no thread pool or renderer is shared), its log
is its own, and killing the client (Snakemake cancelling the job) terminates the child.

The client falls back to running the CLI itself whenever no worker answers (none started, a cluster
node that cannot reach the submitting machine's socket, a worker that has gone): the worker only
ever saves start-up, it is never needed for a result.

    python -m deepcloth.pipeline.worker serve --socket PATH [--parent PID]
    DEEPCLOTH_WORKER=PATH python -m deepcloth.pipeline.worker <deepcloth arguments…>

This module imports nothing heavy at import time: the client must start in milliseconds.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import struct
import sys
import time

ENV = "DEEPCLOTH_WORKER"
"""The environment variable that names the worker's socket for the client."""

PRELOAD = (
    "numpy",
    "scipy.spatial",
    "scipy.sparse",
    "torch",
    "anny",
    "trimesh",
    "open3d",
    "cv2",
    "PIL.Image",
    "safetensors.torch",
    "pygltflib",
    "onnxruntime",
    "deepcloth.cli",
)
"""Imported by the worker before it serves: what the stages' processes spend their start-up on."""

PACKAGES = ("body", "scan", "segment", "garment", "geometry", "export", "render", "nets", "stages")
"""deepcloth's library packages a stage reaches (every module of each is imported)."""

_HEADER = struct.Struct("!I")
_RC = struct.Struct("!i")


def _say(line: str) -> None:
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def listening(path: str, timeout: float, proc=None) -> bool:
    """Whether a worker accepts connections on ``path`` within ``timeout`` seconds (False at once
    when ``proc``, its ``subprocess.Popen``, has exited)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return False
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(path)
            return True
        except OSError:
            time.sleep(0.2)
        finally:
            probe.close()
    return False


# --------------------------------------------------------------------------- client
def call(argv: list[str], path: str | None = None) -> int | None:
    """Run ``deepcloth <argv>`` in the worker at ``path`` (default: ``$DEEPCLOTH_WORKER``) with this
    process's stdin/stdout/stderr, working folder and environment; its exit code, or None where no
    worker answers (nothing was run)."""
    path = path or os.environ.get(ENV)
    if not path:
        return None
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        conn.connect(path)
    except OSError:
        conn.close()
        return None
    request = json.dumps({"argv": list(argv), "cwd": os.getcwd(), "env": dict(os.environ)}).encode()
    try:
        socket.send_fds(conn, [_HEADER.pack(len(request))], [0, 1, 2])
        conn.sendall(request)
    except OSError:
        conn.close()
        return None

    def _stop(signum, _frame):  # Snakemake cancelling the job: the child sees the socket close
        conn.close()
        os._exit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, _stop)
    data = b""
    while len(data) < _RC.size:
        chunk = conn.recv(_RC.size - len(data))
        if not chunk:  # the child died without answering (killed)
            _say("deepcloth worker: the job's process ended without an exit code.")
            return 70
        data += chunk
    conn.close()
    return _RC.unpack(data)[0]


def client_main(argv: list[str]) -> None:
    """The job's process: the worker if one answers, else the CLI in this process."""
    rc = call(argv)
    if rc is None:
        os.environ.pop(ENV, None)
        from deepcloth import cli

        rc = cli.main(argv)
    sys.exit(rc)


# --------------------------------------------------------------------------- worker
def preload() -> list[str]:
    """Import what the stages need; the names that could not be imported (optional extras)."""
    import importlib
    import pkgutil

    missing = []
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    import deepcloth

    for pkg in PACKAGES:
        mod = importlib.import_module(f"deepcloth.{pkg}")
        for info in pkgutil.walk_packages(mod.__path__, prefix=f"deepcloth.{pkg}."):
            try:
                importlib.import_module(info.name)
            except ImportError:
                missing.append(info.name)
    del deepcloth
    return missing


class _Probe(Exception):
    """A connection that closed without a request."""


def _recv_request(conn: socket.socket) -> tuple[dict, list[int]]:
    msg, fds, _flags, _addr = socket.recv_fds(conn, _HEADER.size, 3)
    if not msg and not fds:  # a connection that sent nothing (a readiness probe)
        raise _Probe
    if len(msg) != _HEADER.size or len(fds) != 3:
        raise OSError("malformed request")
    (size,) = _HEADER.unpack(msg)
    body = b""
    while len(body) < size:
        chunk = conn.recv(min(1 << 16, size - len(body)))
        if not chunk:
            raise OSError("truncated request")
        body += chunk
    return json.loads(body), fds


def _child(conn: socket.socket) -> None:
    """In the forked child: become the client's process, run the CLI, answer the exit code."""
    rc = 70
    try:
        try:
            request, fds = _recv_request(conn)
        except _Probe:
            os._exit(0)
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
            os.close(fd)
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        os.environ.pop(ENV, None)
        argv = list(request["argv"])
        sys.argv = ["deepcloth", *argv]
        threads = os.environ.get("OMP_NUM_THREADS", "")
        if threads.isdigit() and int(threads) > 0:
            import torch

            torch.set_num_threads(int(threads))

        def _watch():  # the client closing its end (cancelled job) ends this process as SIGTERM would
            try:
                while conn.recv(1):
                    pass
            except OSError:
                pass
            os.kill(os.getpid(), signal.SIGTERM)

        import threading

        threading.Thread(target=_watch, daemon=True).start()
        from deepcloth import cli

        cli.reset_consoles()  # the job's stderr, terminal and COLUMNS, not the worker's
        rc = cli.main(argv)
    except BaseException as e:  # noqa: BLE001 - the child must answer whatever happened
        rc = e.code if isinstance(e, SystemExit) and isinstance(e.code, int) else 70
        if not isinstance(e, SystemExit):
            _say(f"deepcloth worker: {type(e).__name__}: {e}")
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except Exception:  # noqa: BLE001
            pass
        try:
            conn.sendall(_RC.pack(int(rc)))
        except OSError:
            pass
        os._exit(0)


def serve(path: str, parent: int | None = None, quiet: bool = False) -> int:
    """Preload, listen on the Unix socket ``path`` (mode 0600) and fork a child per request until
    SIGTERM/SIGINT, or until the process ``parent`` is gone (the Snakemake that started it)."""
    missing = preload()
    if os.path.exists(path):
        os.unlink(path)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old_umask = os.umask(0o177)
    try:
        listener.bind(path)
    finally:
        os.umask(old_umask)
    listener.listen(64)
    stopping = []

    def _stop(signum, _frame):
        stopping.append(signum)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    children: set[int] = set()
    if not quiet:
        note = f" (not installed: {', '.join(missing)})" if missing else ""
        _say(f"deepcloth worker ready on {path}{note}")
    try:
        while not stopping:
            if parent is not None and os.getppid() != parent:
                break
            ready, _, _ = select.select([listener], [], [], 1.0)
            for pid in list(children):
                done, _status = os.waitpid(pid, os.WNOHANG)
                if done:
                    children.discard(pid)
            if not ready:
                continue
            conn, _ = listener.accept()
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                listener.close()
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                signal.signal(signal.SIGINT, signal.default_int_handler)
                _child(conn)
            conn.close()
            children.add(pid)
    finally:
        listener.close()
        if os.path.exists(path):
            os.unlink(path)
        for pid in children:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 10
        for pid in children:
            while time.monotonic() < deadline:
                try:
                    if os.waitpid(pid, os.WNOHANG)[0]:
                        break
                except ChildProcessError:
                    break
                time.sleep(0.05)
    return 0


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["serve"]:
        import argparse

        ap = argparse.ArgumentParser(prog="python -m deepcloth.pipeline.worker serve")
        ap.add_argument("--socket", required=True, help="the Unix socket to listen on")
        ap.add_argument("--parent", type=int, help="exit when this process (the Snakemake run) is gone")
        ap.add_argument("--quiet", action="store_true")
        args = ap.parse_args(argv[1:])
        sys.exit(serve(args.socket, args.parent, args.quiet))
    client_main(argv)


if __name__ == "__main__":
    main()
