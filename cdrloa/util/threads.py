"""The torch thread count of a process (training, worker processes of the backends).

``configure_torch_threads`` imports torch when it is called, not when this module is imported,
so the execution backends can set up their workers without loading torch themselves."""

from __future__ import annotations

import os


def configure_torch_threads(num_threads: int | None = None) -> int:
    """Set torch's intra-op (and, if still possible, inter-op) thread count; returns it.

    Default 1, from ``research/torch_threads.py`` on the 2-core CPU target (results in
    BENCHMARKS.md): with the ~22k-parameter ``QNetwork`` a second intra-op thread makes acting,
    an update and a training episode no faster (within noise), while two training processes
    with two threads each oversubscribe the cores and run ~10x slower than with one each. One
    thread per process leaves the other core to the environment/FMU or to a second seed.
    ``CDRLOA_TORCH_THREADS`` overrides the default. Bit-reproducibility holds at a fixed count.
    """
    if num_threads is None:
        text = os.environ.get("CDRLOA_TORCH_THREADS", "1")
        try:
            num_threads = int(text)
        except ValueError:
            raise ValueError(
                f"CDRLOA_TORCH_THREADS = {text!r} must be a positive integer"
            ) from None
    if num_threads < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    import torch  # only a process that uses torch calls this

    torch.set_num_threads(num_threads)
    try:
        torch.set_num_interop_threads(num_threads)
    except RuntimeError:
        pass  # only settable before the first parallel op; the intra-op count is what matters
    return num_threads
