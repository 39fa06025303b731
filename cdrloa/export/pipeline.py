"""``export(run_dir, out_dir)``: run directory -> policy.onnx -> c/ -> Controller.fmu, each
generated from the one before, with a manifest of what was written and checked. Several run
directories export their Q-mean ensemble (``ensemble.py``) the same way.

An export folder holds one policy, whole or not at all:

- the export holds the folder's lock (``cdrloa.training.rundir.lock_run_dir``, the training
  run directory's: ``OUT/.lock`` with its pid) from start to end; a second export into the same
  folder meanwhile is refused naming the holder's pid;
- everything is generated into a staging folder inside ``OUT`` (``.export-<pid>-*``) and only
  moved into place once every step and check has passed, so a failed export (NaN weights, a
  failed ``emx-onnx-cgen verify``, a build error) leaves ``OUT`` as it was, and no file of its
  own behind;
- the export owns ``policy.onnx``, ``export.json``, ``c/``, the controller FMUs and whatever the
  previous ``export.json`` listed: when the new export is moved in, the old ``export.json`` is
  removed first, then every owned name the new export does not write (a ``--no-c`` export after
  a full one leaves no ``Controller.fmu`` or ``c/`` of the old policy beside its
  ``policy.onnx``), then the new files are moved in and ``export.json`` is written last. A
  folder without ``export.json`` therefore holds no complete export (an export killed in those
  few renames); the next export into it cleans it up. Other files in ``OUT`` are left alone;
  a ``c/`` folder that is not an export's is refused rather than deleted;
- staging folders of exports that died (SIGKILL) are removed by the next export into ``OUT``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..policy.metadata import PolicyMetadata
from ..policy.onnx_policy import OnnxPolicy
from ..training.rundir import LOCK_FILE, lock_run_dir, remove_if_only_lock
from ..util import checks
from ..util.atomic import fsync_directory, write_text_atomic
from .c_code import CONFIG_HEADER, GeneratedC, generate_c
from .ensemble import QMeanEnsemble, ensemble_metadata
from .errors import ExportError
from .kit_figures import kit_figures, readme
from .metadata import check_metadata, metadata_for
from .onnx_graph import export_onnx, torch_q_values
from .run import TrainedRun, load_run

MANIFEST = "export.json"
README = "README.md"  # what the folder holds, the embedded figures
ONNX_NAME = "policy.onnx"
C_DIR = "c"
NETWORK_ONNX = ".network.onnx"  # a symmetric policy's network without the mirror, for the C
STAGING_PREFIX = ".export-"
# what an export writes, whichever of it this one writes: removed from OUT when not rewritten
OWNED = (
    MANIFEST,
    README,
    ONNX_NAME,
    C_DIR,
    "Controller.fmu",
    "Controller3.fmu",
    "Controller-asan.fmu",
    "Controller3-asan.fmu",
)
LOCK_HINT = "one export per folder at a time. Wait for it to finish, or use another --out"
# |Q_torch - Q_ort| / max(1, max |Q| of the observation's row): float32 networks of this size
# agree to ~1e-7 of that. Per row, not per value: the dueling head computes Q = V + A - mean(A),
# so a small Q beside large ones carries their rounding (measured: 1.9e-5 on a Q of 1.34 in a
# row reaching 231, 2.8e-7 of the row, on the random inputs below)
SELF_CHECK_TOLERANCE = 1e-5


def controller_fmu_name(version: int, sanitize: bool = False) -> str:
    """``Controller.fmu`` (FMI 2), ``Controller3.fmu`` (FMI 3); ``-asan`` before ``.fmu`` for
    a sanitizer build, so it is never taken for the deliverable."""
    stem = "Controller" if version == 2 else f"Controller{version}"
    return f"{stem}{'-asan' if sanitize else ''}.fmu"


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
    sanitize: bool = False  # the FMUs are AddressSanitizer + UBSan builds
    extra: tuple[Path, ...] = ()  # files the caller's ``extra`` step added


# ``extra(staging_dir, metadata, sanitize)``: more files for the export (e.g. the CLI's
# sanitized Sensors FMUs), written into the staging folder; returns their paths there
ExtraStep = Callable[[Path, PolicyMetadata, bool], Sequence[Path]]


def export(
    run_dir: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    *,
    c_code: bool = True,
    fmu_versions: tuple[int, ...] = (2, 3),
    sanitize: bool = False,
    extra: ExtraStep | None = None,
) -> ExportResult:
    """Writes ``out_dir/policy.onnx``, ``out_dir/c/`` and ``out_dir/Controller.fmu`` (FMI 2)
    / ``Controller3.fmu`` (FMI 3) from a finished training run, or from the Q-mean ensemble
    of several (``run_dir`` a sequence of run directories), whole or not at all (see the module
    docstring). ``sanitize``: the controller FMUs are built with AddressSanitizer + UBSan, as
    ``Controller-asan.fmu`` / ``Controller3-asan.fmu``."""
    out = checks.output_dir("--out", out_dir, error=ExportError)
    if fmu_versions and not c_code:
        raise ExportError("the controller FMU is built from the generated C: keep c_code on")
    _check_owned(out)
    runs = _load_runs(run_dir)
    created = not out.exists()
    with lock_run_dir(out, role="export", hint=LOCK_HINT):
        _remove_staging(out)
        _check_owned(out)  # again: another export may have written it meanwhile
        stage = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=out))
        try:
            result = _generate(runs, stage, c_code, fmu_versions, sanitize, extra)
            _write_manifest(result)
            result = _install(result, out)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            if created:
                remove_if_only_lock(out)
            raise
        shutil.rmtree(stage, ignore_errors=True)
    return result


def _generate(
    runs: list[TrainedRun],
    stage: Path,
    c_code: bool,
    fmu_versions: tuple[int, ...],
    sanitize: bool,
    extra: ExtraStep | None,
) -> ExportResult:
    """Every file of the export, in ``stage``."""
    if len(runs) == 1:
        net, metadata = runs[0].agent.policy_net, metadata_for(runs[0])
    else:
        net = QMeanEnsemble([run.agent.policy_net for run in runs])
        metadata = ensemble_metadata(runs)
    check_metadata(metadata)  # the contract's schema and consistency: a failure is a bug
    onnx_path = export_onnx(net, metadata, stage / ONNX_NAME)
    result = ExportResult(stage, onnx_path, metadata, members=tuple(runs), sanitize=sanitize)
    result.self_check_max_rel = _self_check(net, onnx_path, metadata)
    if c_code:
        result.c = _generate_c(net, onnx_path, stage, metadata)
        if not result.c.verify_ok:
            report = (result.c.directory / "verify.txt").read_text(errors="replace").split("\n")
            last = next((line.strip() for line in reversed(report) if line.strip()), "")
            raise ExportError(f"emx-onnx-cgen verify failed for the exported network: {last}")
    for version in fmu_versions:
        from .controller_fmu import build_controller_fmu

        name = controller_fmu_name(version, sanitize)
        result.fmus[version] = build_controller_fmu(
            result.c, metadata, stage / name, version, sanitize=sanitize
        )
    if extra is not None:
        result.extra = tuple(Path(p) for p in extra(stage, metadata, sanitize))
    if result.c is not None:
        result.kit = kit_figures(result.c.directory, metadata)
    _write_readme(result)
    return result


def _generate_c(net, onnx_path: Path, stage: Path, metadata: PolicyMetadata) -> GeneratedC:
    """``stage/c/``. A mirror-symmetric policy's C is its network without the mirror, which the
    runtime evaluates at the observation and at its mirror image: the graph of the symmetric
    network keeps both passes' temporaries at once, four times the kit's stack."""
    sha256 = _sha256(onnx_path)
    members = net.members if isinstance(net, QMeanEnsemble) else [net]
    mirrors = {getattr(member, "mirror", None) for member in members}
    if len(mirrors) != 1 or None in mirrors:  # plain, or symmetric and plain members mixed
        return generate_c(onnx_path, stage / C_DIR, metadata, sha256)
    plain = [member.without_mirror() for member in members]
    inner = QMeanEnsemble(plain) if isinstance(net, QMeanEnsemble) else plain[0]
    network_onnx = export_onnx(inner, metadata, stage / NETWORK_ONNX)
    try:
        return generate_c(network_onnx, stage / C_DIR, metadata, sha256, mirror=mirrors.pop())
    finally:
        network_onnx.unlink()


def _old_manifest_files(out: Path) -> set[str]:
    """The top-level names the folder's current ``export.json`` lists (an unreadable one:
    none; the owned names are removed anyway)."""
    try:
        files = json.loads((out / MANIFEST).read_text(encoding="utf-8")).get("files", {})
        tops = {Path(str(name)).parts[0] for name in files if Path(str(name)).parts}
    except (OSError, ValueError, AttributeError, TypeError):
        return set()
    # a name of this folder only: never "..", "/", a hidden name (the lock, staging folders)
    return {n for n in tops if n not in (".", "..") and not n.startswith((".", "/", os.sep))}


def _check_owned(out: Path) -> None:
    """Refuse a folder whose owned names are something an export would not have written:
    a ``c/`` that is not an export's C, a folder named like one of its files."""
    c_dir = out / C_DIR
    if c_dir.is_symlink() or (c_dir.exists() and not c_dir.is_dir()):
        raise ExportError(f"--out {out}: {c_dir} is not a folder of exported C; remove it")
    if c_dir.is_dir() and any(c_dir.iterdir()) and not (c_dir / CONFIG_HEADER).is_file():
        raise ExportError(
            f"--out {out}: {c_dir} holds files but no {CONFIG_HEADER}, so it is not the C of an "
            "export and would be replaced: use another --out, or remove it"
        )
    for name in OWNED:
        if name != C_DIR and (out / name).is_dir():
            raise ExportError(f"--out {out}: {out / name} is a folder; remove it")


def _install(result: ExportResult, out: Path) -> ExportResult:
    """Moves the staged export into ``out``: the old manifest out first, then every owned name
    the new export does not write, then the new files, the manifest last."""
    stage = result.out_dir
    new = sorted(p.name for p in stage.iterdir() if p.name != MANIFEST)
    owned = (set(OWNED) | _old_manifest_files(out)) - {LOCK_FILE}
    (out / MANIFEST).unlink(missing_ok=True)
    fsync_directory(out)
    for name in sorted(owned - set(new) - {MANIFEST}):
        _remove(out / name)
    for name in new:
        if (out / name).is_dir() and not (out / name).is_symlink():
            shutil.rmtree(out / name)  # a folder cannot be replaced by a rename
        os.replace(stage / name, out / name)
    os.replace(stage / MANIFEST, out / MANIFEST)
    fsync_directory(out)

    def moved(path: Path) -> Path:
        return out / path.relative_to(stage)

    c = dataclasses.replace(result.c, directory=moved(result.c.directory)) if result.c else None
    return dataclasses.replace(
        result,
        out_dir=out,
        onnx_path=moved(result.onnx_path),
        c=c,
        fmus={v: moved(p) for v, p in result.fmus.items()},
        extra=tuple(moved(p) for p in result.extra),
    )


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _remove_staging(out: Path) -> None:
    """Staging folders left by exports that died: under the lock, none is anyone's."""
    for entry in out.iterdir():
        if entry.name.startswith(STAGING_PREFIX) and entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)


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
    files = [result.onnx_path, *result.fmus.values(), *result.extra]
    if result.c is not None:
        files.append(result.c.directory)
    names = [p.relative_to(out).as_posix() + ("/" if p.is_dir() else "") for p in files]
    write_text_atomic(out / README, readme(result.metadata, result.kit, names))


def _write_manifest(result: ExportResult) -> None:
    """``export.json`` beside the files, which it names relative to their folder."""
    out = result.out_dir
    files = [result.onnx_path, *result.fmus.values(), *result.extra, out / README]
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
        "sanitize": result.sanitize,
        "files": {str(p.relative_to(out)): _sha256(p) for p in files},
    }
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n")
