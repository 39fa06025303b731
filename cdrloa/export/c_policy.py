"""The generated C policy on the host, through ctypes: for parity tests and benchmarks.

``CPolicy.build(c_dir)`` compiles ``c_dir``'s sources into a shared library with the flags the
kit promises (``-std=c99 -Wall -Wextra -Werror``) and loads it; the state struct is allocated
here, sized by the library itself."""

from __future__ import annotations

import ctypes
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ..fmi.builder import find_compiler
from .errors import ExportError

C_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC", "-shared")


def compile_shared_library(c_dir: Path, output: Path, sources: tuple[str, ...]) -> Path:
    cmd = [
        find_compiler(),
        *C_FLAGS,
        f"-I{c_dir}",
        *(str(c_dir / s) for s in sources),
        "-o",
        str(output),
        "-lm",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise ExportError(f"compiling the C policy failed ({' '.join(cmd)}):\n{result.stderr}")
    return output


class CPolicy:
    """One ``cdrloa_policy_state`` driven through the generated library."""

    def __init__(self, library: Path, n_sensors: int, obs_shape: tuple[int, int], n_actions: int):
        self._lib = ctypes.CDLL(str(library))
        lib = self._lib
        lib.cdrloa_policy_state_size.restype = ctypes.c_size_t
        lib.cdrloa_policy_step.restype = ctypes.c_int
        lib.cdrloa_policy_evaluate.restype = ctypes.c_int
        self._state = ctypes.create_string_buffer(lib.cdrloa_policy_state_size())
        self._sensors = np.zeros(n_sensors, np.float64)
        self._obs = np.zeros(obs_shape, np.float32)
        self.q_values = np.zeros(n_actions, np.float32)
        self._tau = (ctypes.c_double(), ctypes.c_double())
        self._tau_refs = tuple(ctypes.byref(t) for t in self._tau)
        self._sensor_ptr = self._sensors.ctypes.data_as(ctypes.c_void_p)
        self._obs_ptr = self._obs.ctypes.data_as(ctypes.c_void_p)
        self._q_ptr = self.q_values.ctypes.data_as(ctypes.c_void_p)
        self.reset()

    @classmethod
    def build(
        cls, c_dir: str | Path, metadata, sources: tuple[str, ...], workdir: Path | None = None
    ):
        c_dir = Path(c_dir)
        workdir = Path(workdir or tempfile.mkdtemp(prefix="cdrloa-cpolicy-"))
        library = compile_shared_library(c_dir, workdir / "libcdrloa_policy.so", sources)
        return cls(library, len(metadata.sensors), metadata.obs_shape, metadata.n_actions)

    def reset(self) -> None:
        self._lib.cdrloa_policy_reset(self._state)

    def step(self, sensors) -> tuple[int, float, float]:
        """(action, tau_u, tau_r) for one control step; action -1 for non-finite sensors."""
        self._sensors[...] = sensors
        action = self._lib.cdrloa_policy_step(self._state, self._sensor_ptr, *self._tau_refs)
        return action, self._tau[0].value, self._tau[1].value

    def evaluate(self, obs: np.ndarray) -> int:
        """The network alone on one stack; Q-values land in ``self.q_values``."""
        self._obs[...] = obs
        return self._lib.cdrloa_policy_evaluate(self._obs_ptr, self._q_ptr)
