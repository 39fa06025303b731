"""C for the exported policy: the network generated from ``policy.onnx`` by ``emx-onnx-cgen``,
plus the hand-written runtime (``export/runtime/``) and a config header that fixes its sizes,
sensor order and action table.

The generator runs with ``--large-temp-threshold 0 --large-weight-threshold 0`` (every
temporary on the stack, every weight a ``const`` array: no heap, no weight file) and batch 1
pinned (``--input-dim obs:0=1``; C has no dynamic shapes). Its own ``verify`` (the compiled C
against onnxruntime on random inputs, in ULP) is recorded in ``verify.txt``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from ..policy.metadata import PolicyMetadata
from ..util.atomic import write_text_atomic
from ..util.resources import resource_dir
from .errors import ExportError

RUNTIME_DIR = resource_dir("runtime")  # export/runtime/ in a checkout; installed: cdrloa/_data/
RUNTIME_FILES = ("cdrloa_policy.h", "cdrloa_policy.c")
CONFIG_HEADER = "cdrloa_policy_config.h"
GENERATOR_FLAGS = ("--large-temp-threshold", "0", "--large-weight-threshold", "0")
SENSOR_UNITS = {
    "sigma": None,
    "u": "m/s",
    "v": "m/s",
    "r": "rad/s",
    "x": "m",
    "y": "m",
    "psi": "rad",
    "goal_distance": "m",
    "goal_bearing": "rad",
}
SENSOR_DESCRIPTIONS = {
    "sigma": "sonar flag: 1 when an obstacle surface is within sonar_range",
    "u": "surge velocity",
    "v": "sway velocity",
    "r": "yaw rate",
    "x": "earth-fixed x position",
    "y": "earth-fixed y position",
    "psi": "heading (any branch; wrapped inside)",
    "goal_distance": "distance to the goal",
    "goal_bearing": "goal direction minus heading (any branch; only sin/cos are used)",
}


@dataclass(frozen=True)
class GeneratedC:
    directory: Path
    network_symbol: str  # the generated network function
    sources: tuple[str, ...]  # .c files to compile, relative to directory
    verify_ok: bool
    verify_max_ulp: int | None


def network_symbol(onnx_sha256: str) -> str:
    """A model-specific name, so the generated function says which policy it is."""
    return f"cdrloa_qnet_{onnx_sha256[:12]}"


def generate_c(
    onnx_path: Path, out_dir: Path, metadata: PolicyMetadata, onnx_sha256: str, mirror=None
) -> GeneratedC:
    """The C of the network in ``onnx_path``, for the policy whose ``policy.onnx`` hashes to
    ``onnx_sha256``. ``mirror`` (an ``ObservationMirror``): the runtime symmetrises that
    network, as ``QNetwork`` does with its mirror."""
    out_dir.mkdir(parents=True, exist_ok=True)
    symbol = network_symbol(onnx_sha256)
    network_c = out_dir / f"{symbol}.c"
    _generator(
        [
            "compile",
            str(onnx_path),
            str(network_c),
            "--model-name",
            symbol,
            *GENERATOR_FLAGS,
            "--input-dim",
            "obs:0=1",
        ],
        "compile",
    )
    for name in RUNTIME_FILES:
        shutil.copyfile(RUNTIME_DIR / name, out_dir / name)
    header = config_header(metadata, symbol, onnx_sha256, mirror)
    write_text_atomic(out_dir / CONFIG_HEADER, header)
    verify = _generator(
        ["verify", str(onnx_path), *GENERATOR_FLAGS, "--input-dim", "obs:0=1"],
        "verify",
        check=False,
    )
    text = verify.stdout + verify.stderr
    write_text_atomic(out_dir / "verify.txt", text)
    return GeneratedC(
        out_dir,
        symbol,
        (network_c.name, "cdrloa_policy.c"),
        verify.returncode == 0,
        _max_ulp(text),
    )


def _generator(args: list[str], what: str, check: bool = True) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable,
        "-c",
        "import sys; from emx_onnx_cgen.cli import main; sys.exit(main())",
        *args,
    ]
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        raise ExportError(f"emx-onnx-cgen {what} did not finish in 600 s") from None
    if check and result.returncode != 0:
        if "No module named" in result.stderr:
            raise ExportError("emx-onnx-cgen is not installed: pip install emx-onnx-cgen==1.4.0")
        raise ExportError(f"emx-onnx-cgen {what} failed:\n{result.stderr.strip()[-2000:]}")
    return result


def _max_ulp(text: str) -> int | None:
    marker = "max ULP "
    at = text.rfind(marker)
    if at < 0:
        return None
    digits = "".join(c for c in text[at + len(marker) :].split(")")[0] if c.isdigit())
    return int(digits) if digits else None


def _c_double(x: float) -> str:
    return repr(float(x))


def instantiation_token(onnx_sha256: str) -> str:
    """A GUID-shaped FMU token that changes with the policy file."""
    h = onnx_sha256
    return f"{{{h[0:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:32]}}}"


def config_header(m: PolicyMetadata, symbol: str, onnx_sha256: str, mirror=None) -> str:
    """``cdrloa_policy_config.h``: one exported policy's constants for the C runtime."""
    mode = "CDRLOA_POLICY_MODE_PAPER" if m.obs_mode == "paper" else "CDRLOA_POLICY_MODE_RELATIVE"
    actions = ", ".join(f"{{{_c_double(a)}, {_c_double(b)}}}" for a, b in m.actions)
    sensors = []
    for name in m.sensors:
        unit = "m" if name.startswith("range_") else SENSOR_UNITS.get(name)
        text = SENSOR_DESCRIPTIONS.get(name, "sonar beam range (sonar_range when nothing is hit)")
        sensors.append(
            f'    X("{name}", {f"{chr(34)}{unit}{chr(34)}" if unit else "NULL"}, "{text}")'
        )
    lines = [
        f"/* Generated by `cdrloa export` for run {m.run_name!r} (config sha256 "
        f"{m.config_sha256[:16]}...). Do not edit. */",
        "#ifndef CDRLOA_POLICY_CONFIG_H",
        "#define CDRLOA_POLICY_CONFIG_H",
        "",
        "#define CDRLOA_POLICY_MODE_PAPER 0",
        "#define CDRLOA_POLICY_MODE_RELATIVE 1",
        f"#define CDRLOA_POLICY_MODE {mode}",
        f"#define CDRLOA_POLICY_FRAMES {m.frames}",
        f"#define CDRLOA_POLICY_FEATURES {len(m.features)}",
        f"#define CDRLOA_POLICY_SENSORS {len(m.sensors)}",
        f"#define CDRLOA_POLICY_ACTIONS {m.n_actions}",
        f"#define CDRLOA_POLICY_N_BEAMS {m.n_beams}",
        f"#define CDRLOA_POLICY_SONAR_RANGE {_c_double(m.sonar_range)}",
        f"#define CDRLOA_POLICY_DELTA_THRUST {_c_double(m.delta_thrust)}",
        f"#define CDRLOA_POLICY_RUDDER_MOMENT {_c_double(m.rudder_moment)}",
        f"#define CDRLOA_POLICY_THRUST_MIN {_c_double(m.thrust_range[0])}",
        f"#define CDRLOA_POLICY_THRUST_MAX {_c_double(m.thrust_range[1])}",
        f"#define CDRLOA_POLICY_CONTROL_INTERVAL {_c_double(m.control_interval)}",
        f"#define CDRLOA_POLICY_ACTION_TABLE {{{actions}}}",
        f"#define CDRLOA_POLICY_NETWORK {symbol}",
        f'#define CDRLOA_POLICY_CONFIG_SHA256 "{m.config_sha256}"',
        f'#define CDRLOA_POLICY_ONNX_SHA256 "{onnx_sha256}"',
        f'#define CDRLOA_POLICY_TOKEN "{instantiation_token(onnx_sha256)}"',
        *_mirror_lines(mirror),
        "",
        "/* X(name, unit or NULL, description) for each sensor input, in order */",
        "#define CDRLOA_POLICY_SENSOR_LIST(X) \\",
        " \\\n".join(sensors),
        "",
        "#endif",
        "",
    ]
    return "\n".join(lines)


def _mirror_lines(mirror) -> list[str]:
    if mirror is None:
        return ["#define CDRLOA_POLICY_MIRROR 0"]
    return [
        "/* the network is evaluated at the frames and at their port-starboard mirror image:",
        "   mirrored[j] = MIRROR_SIGNS[j] * frame[MIRROR_FEATURES[j]], and action a of the",
        "   mirror image is action MIRROR_ACTIONS[a] */",
        "#define CDRLOA_POLICY_MIRROR 1",
        f"#define CDRLOA_POLICY_MIRROR_FEATURES {{{', '.join(map(str, mirror.feature_order))}}}",
        "#define CDRLOA_POLICY_MIRROR_SIGNS {"
        + ", ".join(f"{s:.1f}f" for s in mirror.feature_signs)
        + "}",
        f"#define CDRLOA_POLICY_MIRROR_ACTIONS {{{', '.join(map(str, mirror.action_order))}}}",
    ]
