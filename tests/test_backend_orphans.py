"""A worker of a SIGKILLed pool owner ends too (issue 27 item 11): the pipe closing reaches a
worker only between tasks, so a SIGKILLed sweep or validate left its workers running their
tasks as orphans. Real processes, a real SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

OWNER = """
import os, sys, time
from cdrloa.backend import make_backend

def nap(folder):
    open(os.path.join(folder, str(os.getpid())), "w").close()
    time.sleep(300)  # far longer than the test waits
    return os.getpid()

if __name__ == "__main__":
    with make_backend("local", 2) as backend:
        backend.map(nap, [sys.argv[1]] * 2)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")  # a zombie has ended; only its exit status is left


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_end_soon_after_their_owner_is_killed(tmp_path):
    script = tmp_path / "owner.py"  # a file: the workers import the owner's __main__ again
    script.write_text(OWNER)
    folder = tmp_path / "pids"
    folder.mkdir()
    owner = subprocess.Popen([sys.executable, str(script), str(folder)], cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        while len(os.listdir(folder)) < 2:
            assert owner.poll() is None, "the owner ended on its own"
            assert time.monotonic() < deadline, "the workers never started their tasks"
            time.sleep(0.05)
        workers = [int(name) for name in os.listdir(folder)]
        assert all(_alive(pid) for pid in workers)
        owner.send_signal(signal.SIGKILL)
        owner.wait(timeout=30)
        # the watcher reacts at once; 30 s of margin for a loaded machine, far below the
        # 300 s the orphaned tasks would run
        deadline = time.monotonic() + 30
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in workers if _alive(pid)], "orphaned workers still run"
    finally:
        if owner.poll() is None:
            owner.kill()
        for name in os.listdir(folder):
            try:
                os.kill(int(name), signal.SIGKILL)
            except ProcessLookupError:
                pass
