"""Process-level helpers: torch thread count and atomic file writes."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..atomic import atomic_open


def configure_torch_threads(num_threads: int | None = None) -> int:
    """Set torch's intra-op (and, if still possible, inter-op) thread count; returns it.

    Default 1, from measurements on the 2-core CPU target (torch 2.13 CPU, default ``DQNConfig``
    and ``QNetwork`` of ~22k parameters, medians of 5 repeats on a shared VM, 2026-12-12):

    =============================================  ==========  ===========
    operation                                      1 thread    2 threads
    =============================================  ==========  ===========
    act, batch 1 (inference)                       ~90 us      ~100 us
    train step, batch 64 (Double DQN, 3-step)      ~1.6 ms     ~1.7 ms
    learn, one 50-step episode (1 update/step)     ~94 ms      ~103 ms
    same, two training processes side by side      ~95 ms      1300-1600 ms
    =============================================  ==========  ===========

    The tensors are too small for a second thread to pay off (it measured slower), while two
    processes with two threads each oversubscribe the cores and run ~15x slower. One thread per
    process leaves the other core to the environment/FMU or to a second seed.
    ``CDRLOA_TORCH_THREADS`` overrides the default. Bit-reproducibility holds at a fixed count.
    """
    if num_threads is None:
        num_threads = int(os.environ.get("CDRLOA_TORCH_THREADS", "1"))
    if num_threads < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    torch.set_num_threads(num_threads)
    try:
        torch.set_num_interop_threads(num_threads)
    except RuntimeError:
        pass  # only settable before the first parallel op; the intra-op count is what matters
    return num_threads


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save`` through ``cdrloa.atomic``: readers see the old or the complete new file."""
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)
    return Path(path)
