"""``atomic_torch_save``: ``torch.save`` through ``cdrloa.util.atomic``. (The torch thread count
of a process is set by ``cdrloa.util.threads.configure_torch_threads``.)"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..util.atomic import atomic_open


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save`` through ``cdrloa.util.atomic``: readers see the old or the complete new file
    (temp file named with the writer's pid, fsync, replace, folder fsync; see that module)."""
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)
    return Path(path)
