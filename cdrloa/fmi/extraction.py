"""Extractions shared by the instances of one FMU file, process-wide, and their clean-up.

An FMU file is extracted once per process into ``<tempdir>/cdrloa-fmu-<pid>-XXXXXX`` and its
library loaded once; every instance of that file (same path, size, mtime and inode) opened while
one is open shares them, each with its own instance memory (``fmiInstantiate``), so the 128
plants of a validation batch cost one extraction, not 128. The last instance to release it
removes the directory; instances release in any order. An FMU whose model description says
``canBeInstantiatedOnlyOncePerProcess`` gets an extraction (and so a library copy) of its own
per instance. A forked child never removes or reuses its parent's extraction. A process that
dies first leaves its directory behind; making a new extraction removes those whose pid is no
longer alive (POSIX only, best effort: a single listing of the temp dir; other users' dirs are
skipped).

``cdrloa.fmi.fmu.FMU`` is the one user: ``find`` before reading the model description,
``acquire`` / ``release`` around an instance, ``LOAD_LOCK`` (read it as ``extraction.LOAD_LOCK``:
a fork replaces it) while fmpy loads a library.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import tempfile
import threading
import zipfile
from pathlib import Path

from fmpy import extract
from fmpy import freeLibrary as _free_library
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

from ..util.atomic import pid_alive
from .errors import FMUFileError

_DIR_PREFIX = "cdrloa-fmu-"
# The most an FMU may unpack to (its members' sizes as the zip states them, which zipfile then
# holds them to): the vessel's is ~0.1 MB, a controller's a few MB. CDRLOA_FMU_MAX_BYTES
# overrides it. An archive stating more is refused before anything is written.
MAX_EXTRACTED_BYTES = 512 * 1024 * 1024


def _size_limit() -> int:
    value = os.environ.get("CDRLOA_FMU_MAX_BYTES", "")
    return int(value) if value.isdigit() else MAX_EXTRACTED_BYTES


def check_size(path: Path) -> None:
    """``FMUFileError`` naming ``path`` if its members unpack to more than the limit."""
    limit = _size_limit()
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise FMUFileError(f"{path}: cannot extract: {exc}") from None
    total = sum(m.file_size for m in members)
    if total > limit:
        biggest = max(members, key=lambda m: m.file_size)
        raise FMUFileError(
            f"{path}: unpacks to {total} bytes, more than the {limit} an FMU may "
            f"(largest member {biggest.filename}: {biggest.file_size} bytes; "
            "CDRLOA_FMU_MAX_BYTES raises the limit)"
        )


_DIR_PATTERN = re.compile(re.escape(_DIR_PREFIX) + r"(\d+)-")


class Extraction:
    """One FMU file unzipped by this process; ``users``: its open instances; ``functions``:
    the FMI functions fmpy bound for the first of them (the library is loaded once)."""

    __slots__ = ("key", "directory", "model_description", "users", "pid", "functions", "_handle")

    def __init__(self, key: tuple | None, directory: Path, model_description):
        self.key, self.directory, self.model_description = key, directory, model_description
        self.users, self.pid = 0, os.getpid()
        self.functions: dict | None = None
        self._handle: int | None = None

    def keep_library(self, slave) -> None:
        """Keeps ``slave``'s FMI functions for the next instances, and a reference of our own
        to its library (dlopen again: the same handle, one more reference), so that the
        library stays loaded at those addresses for as long as this extraction exists, also
        after ``slave``'s own instance has closed."""
        with _EXTRACTIONS_LOCK:
            if self.functions is not None:
                return
            handle = ctypes.CDLL(slave.dll._name)._handle
            if handle != slave.dll._handle:  # pragma: no cover - dlopen always shares it
                _free_library(handle)
                return
            self._handle, self.functions = handle, dict(slave._functions)

    def drop_library(self) -> None:
        handle, self._handle, self.functions = self._handle, None, None
        if handle is not None:
            _free_library(handle)


def _sharing(base):
    """``base`` (fmpy's FMU2Slave / FMU3Slave) that takes the FMI functions another instance
    of the same library bound, instead of binding them again (fmpy inspects the signature of
    every FMI function per instance: ~1 ms). Each instance still loads the library (dlopen
    counts the references, so it stays loaded while any instance is open) and has its own
    ``component``."""

    class Sharing(base):
        def __init__(self, *, functions: dict | None = None, **kwargs):
            self._shared_functions = functions
            super().__init__(**kwargs)

        def _loadFunctions(self) -> None:
            if self._shared_functions is None:
                super()._loadFunctions()
            else:
                self._functions.update(self._shared_functions)

    Sharing.__name__ = Sharing.__qualname__ = base.__name__  # fmpy picks the FMI prefix by name
    return Sharing


SharedFMU2Slave, SharedFMU3Slave = _sharing(FMU2Slave), _sharing(FMU3Slave)


_EXTRACTIONS: dict[tuple, Extraction] = {}  # file key -> this process's shared extraction
_EXTRACTIONS_LOCK = threading.Lock()
LOAD_LOCK = threading.Lock()  # fmpy's library loading changes the working directory


def _after_fork_in_child() -> None:
    """New locks (a fork while another thread held one would keep it held) and an empty
    registry: the parent's extractions are not this process's to share."""
    global _EXTRACTIONS_LOCK, LOAD_LOCK
    _EXTRACTIONS_LOCK, LOAD_LOCK = threading.Lock(), threading.Lock()
    _EXTRACTIONS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def file_key(path: Path) -> tuple | None:
    """What identifies the file's content for sharing (None: no such file; the model
    description check then says what is wrong)."""
    try:
        stat = path.stat()
        return (str(path.resolve()), stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns)
    except OSError:
        return None


def find(path: Path) -> tuple[tuple | None, Extraction | None]:
    """The file's key and this process's open extraction of it (None if there is none)."""
    key = file_key(path)
    with _EXTRACTIONS_LOCK:
        found = _EXTRACTIONS.get(key) if key is not None else None
    return key, found


def acquire(path: Path, key: tuple | None, model_description) -> Extraction:
    """A use of the shared extraction of ``path`` (made if there is none open), or one of its
    own if the FMU can be instantiated only once per process."""
    once = bool(
        getattr(model_description.coSimulation, "canBeInstantiatedOnlyOncePerProcess", False)
    )
    shared = key is not None and not once
    with _EXTRACTIONS_LOCK:
        found = _EXTRACTIONS.get(key) if shared else None
        if found is None:
            found = _extract(path, key if shared else None, model_description)
            if shared:
                _EXTRACTIONS[key] = found
        found.users += 1
        return found


def _extract(path: Path, key: tuple | None, model_description) -> Extraction:
    remove_stale_extractions()
    check_size(path)
    directory = Path(tempfile.mkdtemp(prefix=f"{_DIR_PREFIX}{os.getpid()}-"))
    try:
        extract(str(path), unzipdir=str(directory))
    except Exception as exc:  # fmpy raises a bare Exception for illegal member names
        shutil.rmtree(directory, ignore_errors=True)
        raise FMUFileError(f"{path}: cannot extract: {exc}") from None
    except BaseException:
        shutil.rmtree(directory, ignore_errors=True)
        raise
    return Extraction(key, directory, model_description)


def release(extraction: Extraction | None) -> None:
    """One instance less; the last one removes the directory (only in the process that made
    it: a forked child's copy of the registry does not own its parent's files)."""
    if extraction is None:
        return
    with _EXTRACTIONS_LOCK:
        extraction.users -= 1
        if extraction.users > 0:
            return
        if extraction.key is not None and _EXTRACTIONS.get(extraction.key) is extraction:
            del _EXTRACTIONS[extraction.key]
        extraction.drop_library()
    if extraction.pid == os.getpid():
        shutil.rmtree(extraction.directory, ignore_errors=True)


# --- stale extraction directories ---------------------------------------------------------


def remove_stale_extractions(directory: str | Path | None = None) -> list[Path]:
    """Removes the extraction directories of processes that are no longer alive (those exited
    without ``close()``, e.g. killed). POSIX only; best effort; returns what it removed."""
    if os.name != "posix":
        return []  # no cheap, side-effect-free liveness check by pid
    root = Path(directory) if directory is not None else Path(tempfile.gettempdir())
    removed = []
    try:
        entries = list(os.scandir(root))
    except OSError:
        return []
    for entry in entries:
        match = _DIR_PATTERN.match(entry.name)
        if match is None or int(match.group(1)) == os.getpid():
            continue
        try:
            if not entry.is_dir(follow_symlinks=False) or entry.stat().st_uid != os.getuid():
                continue
        except OSError:
            continue
        if not pid_alive(int(match.group(1))):
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(Path(entry.path))
    return removed
