"""``export(run_dir, out_dir)``: run directory -> policy.onnx -> c/ -> Controller.fmu, each
generated from the one before, with a manifest of what was written and checked. Several run
directories export their Q-mean ensemble (``ensemble.py``) the same way."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..policy.metadata import PolicyMetadata
from ..policy.onnx_policy import OnnxPolicy
from ..util.atomic import write_text_atomic
from .c_code import GeneratedC, generate_c
from .ensemble import QMeanEnsemble, ensemble_metadata
from .errors import ExportError
from .kit_figures import kit_figures, readme
from .metadata import check_metadata, metadata_for
from .onnx_graph import export_onnx, torch_q_values
from .run import TrainedRun, load_run

MANIFEST = "export.json"
README = "README.md"  # what the folder holds, the embedded figures
# |Q_torch - Q_ort| / max(1, max |Q| of the observation's row): float32 networks of this size
# agree to ~1e-7 of that. Per row, not per value: the dueling head computes Q = V + A - mean(A),
# so a small Q beside large ones carries their rounding (measured: 1.9e-5 on a Q of 1.34 in a
# row reaching 231, 2.8e-7 of the row, on the random inputs below)
SELF_CHECK_TOLERANCE = 1e-5


@dataclass
class ExportResult:
    out_dir: Path
    onnx_path: Path
    metadata: PolicyMetadata
    members: tuple[TrainedRun, ...] = ()  # the runs the policy came from
    c: GeneratedC | None = None
    fmus: dict[int, Path] = field(default_factory=dict)  # FMI version -> Controller FMU
    self_check_max_rel: float = 0.0
    kit: dict | None = None  # the embedded kit's figures (kit_figures); None without C


def export(
    run_dir: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    *,
    c_code: bool = True,
    fmu_versions: tuple[int, ...] = (2, 3),
) -> ExportResult:
    """Writes ``out_dir/policy.onnx``, ``out_dir/c/`` and ``out_dir/Controller.fmu`` (FMI 2)
    / ``Controller3.fmu`` (FMI 3) from a finished training run, or from the Q-mean ensemble
    of several (``run_dir`` a sequence of run directories)."""
    runs = _load_runs(run_dir)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    if len(runs) == 1:
        net, metadata = runs[0].agent.policy_net, metadata_for(runs[0])
    else:
        net = QMeanEnsemble([run.agent.policy_net for run in runs])
        metadata = ensemble_metadata(runs)
    check_metadata(metadata)  # the contract's schema and consistency: a failure is a bug
    onnx_path = export_onnx(net, metadata, out / "policy.onnx")
    result = ExportResult(out, onnx_path, metadata, members=tuple(runs))
    result.self_check_max_rel = _self_check(net, onnx_path, metadata)
    if fmu_versions and not c_code:
        raise ExportError("the controller FMU is built from the generated C: keep c_code on")
    if c_code:
        result.c = generate_c(onnx_path, out / "c", metadata, _sha256(onnx_path))
        if not result.c.verify_ok:
            raise ExportError(
                f"emx-onnx-cgen verify failed for {onnx_path}; see {out / 'c' / 'verify.txt'}"
            )
    for version in fmu_versions:
        from .controller_fmu import build_controller_fmu

        name = "Controller.fmu" if version == 2 else f"Controller{version}.fmu"
        result.fmus[version] = build_controller_fmu(result.c, metadata, out / name, version)
    if result.c is not None:
        result.kit = kit_figures(result.c.directory, metadata)
    _write_readme(result)
    _write_manifest(result)
    return result


def _load_runs(run_dir: str | Path | Sequence[str | Path]) -> list[TrainedRun]:
    if isinstance(run_dir, (str, Path)):
        return [load_run(run_dir)]
    if not run_dir:
        raise ExportError("no run directory given")
    return [load_run(path) for path in run_dir]


def _self_check(net, onnx_path: Path, metadata: PolicyMetadata) -> float:
    """torch and onnxruntime on the same observations, before anything is built on the file."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, *metadata.obs_shape)).astype(np.float32) * 5.0
    reference = torch_q_values(net, obs)
    difference = np.abs(reference - OnnxPolicy(onnx_path).q_values(obs))
    row_scale = np.maximum(1.0, np.abs(reference).max(axis=1, keepdims=True))
    worst = float(np.max(difference / row_scale))
    if not worst <= SELF_CHECK_TOLERANCE:
        raise ExportError(
            f"{onnx_path}: onnxruntime's Q-values differ from torch's by {worst:.3g} relative "
            f"(> {SELF_CHECK_TOLERANCE:g}); the export is not the trained policy"
        )
    return worst


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write_readme(result: ExportResult) -> None:
    out = result.out_dir
    files = [result.onnx_path, *result.fmus.values()]
    if result.c is not None:
        files.append(result.c.directory)
    names = [p.relative_to(out).as_posix() + ("/" if p.is_dir() else "") for p in files]
    write_text_atomic(out / README, readme(result.metadata, result.kit, names))


def _write_manifest(result: ExportResult) -> None:
    out = result.out_dir
    files = [result.onnx_path, *result.fmus.values(), out / README]
    if result.c is not None:
        files += sorted(p for p in result.c.directory.iterdir() if p.is_file())
    manifest = {
        "format": "cdrloa.export/1",
        "metadata": json.loads(json.dumps(result.metadata.__dict__, default=list)),
        "members": [
            {
                "run": str(run.path),
                "policy": run.policy_path.name,
                "config_sha256": run.config_sha256,
                "policy_sha256": _sha256(run.policy_path),
            }
            for run in result.members
        ],
        "torch_vs_onnxruntime_max_rel_random_inputs": result.self_check_max_rel,
        "c": None
        if result.c is None
        else {
            "network_symbol": result.c.network_symbol,
            "sources": list(result.c.sources),
            "emx_onnx_cgen_verify": "OK" if result.c.verify_ok else "FAILED",
            "emx_onnx_cgen_verify_max_ulp": result.c.verify_max_ulp,
        },
        "fmus": {str(v): p.name for v, p in result.fmus.items()},
        "embedded": result.kit
        if result.kit is not None
        else {"measured": False, "reason": "no C generated (--no-c)"},
        "files": {str(p.relative_to(out)): _sha256(p) for p in files},
    }
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
