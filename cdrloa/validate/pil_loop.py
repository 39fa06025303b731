"""``cdrloa validate --pil``'s loop: the checks of its input and the runner that closes the
exported C on the emulated target (``validate.pil``) with the vessel plants; kept out of
``validate.command`` (which imports this only for ``--pil``). Bad input raises
``PilSetupError``, one line, which the command turns into its exit 2."""

from __future__ import annotations

from pathlib import Path

from ..policy.metadata import PolicyMetadata
from .closed_loop import PolicyLoop
from .pil import PilSetupError
from .policies import onnx_policy


def check_pil(pil: str, policy_dir) -> PolicyMetadata:
    """Bad input of ``--pil`` before any work (the target, the toolchain, the folder); the
    metadata of the folder's policy.onnx."""
    from .pil import PIL_TARGETS, check_toolchain, export_files

    if pil not in PIL_TARGETS:
        raise PilSetupError(f"--pil {pil!r} must be one of {', '.join(PIL_TARGETS)}")
    check_toolchain()
    onnx_path, _, _ = export_files(policy_dir)
    return onnx_policy(onnx_path).metadata


def pil_runner(
    policy_dir: Path,
    metadata: PolicyMetadata,
    plant_fmu: Path,
    batch_size: int,
    steps: int,
    bar,
    cflags: str = "",
):
    """The exported C on one QEMU (its lanes: the episodes of a batch) closed with the plants
    (``metadata``: the folder's policy.onnx's, checked against the plant by the caller); the
    image must hold that policy (its ONNX hash). Returns (runner, metadata, close)."""
    import shutil

    from .pil import MAX_LANES, PilController, build, export_files

    _, c_dir, sha = export_files(policy_dir)
    lanes = max(1, min(batch_size, MAX_LANES))
    image, folder = build(c_dir, lanes, cflags)
    target = None
    try:
        target = PilController(
            image, sha, n_sensors=len(metadata.sensors), allow_test_hooks=bool(cflags)
        )
        loop = PolicyLoop(
            None, metadata, plant_fmu, batch_size=lanes, steps=steps, controller=target
        )
    except BaseException:
        if target is not None:  # QEMU started: stop it
            target.close()
        shutil.rmtree(folder, ignore_errors=True)
        raise

    def runner(scenarios, conditions, offset=0):
        update = bar.update if bar is not None else None
        return loop.run(scenarios, conditions, progress=update, offset=offset)

    def close() -> None:
        try:
            loop.close()
            target.close()
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    return runner, metadata, close


__all__ = ["check_pil", "pil_runner"]
