"""Atomic file writes: a reader sees the old file or the complete new one, never a partial one.

Everything a later step reads (checkpoints, configs, scenarios, figures, reports) goes through
``atomic_open``:

1. a temp file ``.<name>.<pid>.<random>.tmp`` is created beside the target with mode
   ``0o666``, so the kernel applies the process umask exactly as for a plain ``open(path, "w")``
   (``0o666 & ~umask``: 0644 under the usual 022, 0640 under 027) without a racy
   ``os.umask()`` read-and-restore;
2. the caller writes it; it is flushed and fsynced;
3. ``os.replace`` puts it in place, and the folder is fsynced so the new name survives a power
   cut too.

On an exception the temp file is removed. A writer that is SIGKILLed (or loses power) leaves its
temp file behind; the pid in the name says whose it was, and ``remove_stale_temp_files`` deletes
those whose writer is no longer alive (a training run calls it on its run directory at every
start). A pid reused by an unrelated live process keeps its file until that process is gone: the
clean-up errs on the side of leaving a file.

Test hook (fault injection, never set in normal use): with ``CDRLOA_TEST_KILL_IN_WRITE=NAME:N``
the process SIGKILLs itself inside its N-th atomic write of a file called NAME, after the new
content is in the temp file and before the replace -- a crash in the middle of a write, at a
moment a test can choose (tests/test_run_integrity.py).
"""

from __future__ import annotations

import os
import re
import secrets
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_TEMP_NAME = re.compile(r"^\.(?P<target>.+)\.(?P<pid>[0-9]+)\.(?P<token>[0-9a-z]{8})\.tmp$")
_KILL_HOOK = "CDRLOA_TEST_KILL_IN_WRITE"
_writes_seen: dict[str, int] = {}


def _create_temp(path: Path) -> tuple[int, Path]:
    """An exclusive new temp file beside ``path``, named with this process's pid."""
    while True:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            # 0o666: the umask applies at creation, as for open(); O_EXCL: never someone else's
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
        except FileExistsError:  # pragma: no cover - a 32-bit token collision
            continue
        return fd, tmp


def fsync_directory(directory: str | os.PathLike) -> None:
    """Make a rename or new file in ``directory`` durable (a no-op where folders cannot be
    opened, e.g. on Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # pragma: no cover - platform without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on a directory
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs) -> Iterator:
    """Opens a temp file beside ``path`` (``mode`` "w" or "wb", plus ``open`` keyword arguments);
    on a clean exit it replaces ``path``, durably; on an exception ``path`` is left as it was."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(path)
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            _maybe_kill_for_test(path.name)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_directory(path.parent)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)
    return Path(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def temp_file_writer(path: str | os.PathLike) -> int | None:
    """The pid in an ``atomic_open`` temp file's name, or None if it is not one."""
    match = _TEMP_NAME.match(Path(path).name)
    return int(match["pid"]) if match else None


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists (on this host, in this pid namespace)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temp_files(directory: str | os.PathLike) -> list[Path]:
    """Deletes the ``atomic_open`` temp files in ``directory`` (not its subfolders) whose writer
    is dead; returns them. Files of live writers, this process included, are left alone."""
    removed = []
    try:
        entries = sorted(Path(directory).iterdir())
    except FileNotFoundError:
        return removed
    for entry in entries:
        pid = temp_file_writer(entry)
        if pid is None or pid == os.getpid() or pid_alive(pid) or not entry.is_file():
            continue
        try:
            entry.unlink()
        except FileNotFoundError:  # another clean-up got there first
            continue
        removed.append(entry)
    return removed


def _maybe_kill_for_test(name: str) -> None:
    spec = os.environ.get(_KILL_HOOK)
    if not spec:
        return
    target, _, nth = spec.rpartition(":")
    if target != name:
        return
    _writes_seen[name] = _writes_seen.get(name, 0) + 1
    if _writes_seen[name] == int(nth):
        os.kill(os.getpid(), signal.SIGKILL)
