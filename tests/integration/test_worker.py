"""The stage worker (deepcloth/pipeline/worker.py): a command sent to it behaves as the same command
in its own process (exit code, stdout, stderr, working folder, stdin), a cancelled client ends its
job's process, and without a worker the client runs the command itself."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deepcloth.pipeline import worker
from tests.conftest import EXAMPLE_SCAN, REPO

ENV = {**os.environ, "WARP_QUIET": "1", "OMP_NUM_THREADS": "1"}


def client(*args, cwd: Path, path: str | None, stdin: str | None = None, timeout=120):
    env = {k: v for k, v in ENV.items() if k != worker.ENV}
    if path:
        env[worker.ENV] = path
    return subprocess.run(
        [sys.executable, "-m", "deepcloth.pipeline.worker", *map(str, args)],
        capture_output=True, text=True, cwd=cwd, env=env, input=stdin, timeout=timeout,
    )  # fmt: skip


def children_of(pid: int) -> list[int]:
    """The live (not zombie) child processes of ``pid``."""
    out = []
    for task in Path("/proc").iterdir():
        if task.name.isdigit():
            try:
                fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
                out.append(int(task.name))
    return out


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    folder = tmp_path_factory.mktemp("worker")
    path = str(folder / "socket")
    proc = subprocess.Popen(
        [sys.executable, "-m", "deepcloth.pipeline.worker", "serve", "--socket", path, "--quiet"],
        # as if started from a colour terminal: its jobs must still write plain logs
        env={**ENV, "FORCE_COLOR": "1", "TERM": "xterm-256color"}, cwd=REPO, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    if not worker.listening(path, 180, proc):
        proc.kill()
        pytest.fail("the worker did not listen within 180 s")
    assert oct(os.stat(path).st_mode & 0o777) == "0o600"
    yield proc, path
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    assert not os.path.exists(path), "the socket outlived the worker"


def test_same_result_as_own_process(served, tmp_path):
    _, path = served
    (tmp_path / "not a run").mkdir()
    for args in (
        ("stage", "segment", "--run", "not a run"),  # relative to the client's folder: exit 66
        ("config", "--resolved", "--set", "cleanup.target_faces=5000"),
        ("config", "--resolved", "--set", "nosuch.key=1"),  # exit 78
        ("--version",),
    ):
        via = client(*args, cwd=tmp_path, path=path)
        own = client(*args, cwd=tmp_path, path=None)
        assert via.returncode == own.returncode, (args, via.stderr, own.stderr)
        assert via.stdout == own.stdout, args
        assert via.stderr == own.stderr, args
        assert "\x1b[" not in via.stderr, args
    assert client("stage", "segment", "--run", "not a run", cwd=tmp_path, path=path).returncode == 66


def test_stdin_and_environment_reach_the_job(served, tmp_path):
    _, path = served
    cfg = "cleanup:\n  target_faces: 7000\n"
    via = client("config", "--resolved", "--config", "/dev/stdin", cwd=tmp_path, path=path, stdin=cfg)
    assert via.returncode == 0, via.stderr
    own = client("config", "--resolved", "--config", "/dev/stdin", cwd=tmp_path, path=None, stdin=cfg)
    assert via.stdout == own.stdout
    assert "target_faces: 7000" in via.stdout
    # the job's environment, not the worker's, sets how messages are wrapped and coloured
    wide = {**ENV, "COLUMNS": "300"}
    for env in (wide, {**ENV, "FORCE_COLOR": "1"}, ENV):
        args = [
            sys.executable,
            "-m",
            "deepcloth.pipeline.worker",
            "stage",
            "segment",
            "--run",
            str(tmp_path / ("a long folder name " * 3)),
        ]
        via = subprocess.run(args, capture_output=True, text=True, env={**env, worker.ENV: path}, timeout=60)
        own = subprocess.run(args, capture_output=True, text=True, env=env, timeout=60)
        assert via.returncode == own.returncode == 66
        assert via.stderr == own.stderr
    assert len(via.stderr.splitlines()) > 1  # wrapped at 80 columns without COLUMNS


def test_a_cancelled_client_ends_its_job(served, tmp_path):
    proc, path = served
    env = {**ENV, worker.ENV: path}
    job = subprocess.Popen(
        [sys.executable, "-m", "deepcloth.pipeline.worker", "-q", "run", str(EXAMPLE_SCAN), "--out", str(tmp_path / "r")],
        env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 30
    while not children_of(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    kids = children_of(proc.pid)
    assert kids, "the worker forked no job"
    time.sleep(1.0)
    job.send_signal(signal.SIGTERM)
    assert job.wait(timeout=10) == 128 + signal.SIGTERM
    deadline = time.monotonic() + 20
    while set(kids) & set(children_of(proc.pid)):
        assert time.monotonic() < deadline, "the job's process outlived its cancelled client"
        time.sleep(0.1)


def test_without_a_worker_the_client_runs_the_command(tmp_path):
    gone = str(tmp_path / "no socket here")
    r = client("config", "--resolved", cwd=tmp_path, path=gone)
    assert r.returncode == 0 and "align:" in r.stdout
    assert worker.call(["--version"], path=gone) is None
