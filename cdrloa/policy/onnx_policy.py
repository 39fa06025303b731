"""An exported ``policy.onnx`` run by onnxruntime: Q-values and greedy actions, no torch.

The session is tuned for one small network called once per control step: one intra- and one
inter-op thread, sequential execution, thread spinning off (spinning pools burn the idle core
another worker could use), CPU provider only. Batch 1 goes through an IOBinding over
preallocated arrays; larger batches through ``session.run``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from . import contract
from .metadata import PolicyMetadata, PolicyMetadataError

INPUT_NAME, OUTPUT_NAME = "obs", "q_values"
PROBES = 16  # observations check_q_values tries


class PolicyFileError(ValueError):
    """The ONNX file is missing, unreadable or not a CDRLOA policy; the message says which."""


class PolicyInputError(ValueError):
    """An observation of the wrong shape or dtype."""


def session_options() -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    options.log_severity_level = 3  # errors only: warnings go to stderr, not to our callers
    return options


class OnnxPolicy:
    """Greedy policy over ``policy.onnx``; ``policy(obs)`` is the action for one stack."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise PolicyFileError(f"{self.path}: no such ONNX file")
        try:
            self.session = ort.InferenceSession(
                str(self.path), session_options(), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf types
            raise PolicyFileError(f"{self.path}: onnxruntime cannot load it: {exc}") from None
        props = self.session.get_modelmeta().custom_metadata_map
        try:
            self.metadata = PolicyMetadata.from_props(props, str(self.path))
        except PolicyMetadataError as exc:
            raise PolicyFileError(str(exc)) from None
        self._check_trained()
        self._check_signature()
        frames, features = self.metadata.obs_shape
        self._obs1 = np.zeros((1, frames, features), np.float32)
        self._q1 = np.zeros((1, self.metadata.n_actions), np.float32)
        self._binding = self.session.io_binding()
        self._binding.bind_cpu_input(INPUT_NAME, self._obs1)
        self._binding.bind_output(
            OUTPUT_NAME, "cpu", 0, np.float32, self._q1.shape, self._q1.ctypes.data
        )

    def _check_trained(self) -> None:
        """The model metadata must be what the network records it was trained with (the graph's
        ``cdrloa.trained``, ``contract.trained_problem``): an edited field is refused by name."""
        import onnx

        try:
            graph = onnx.load(str(self.path), load_external_data=False).graph
        except Exception as exc:  # onnx raises DecodeError and others
            raise PolicyFileError(f"{self.path}: onnx cannot read it: {exc}") from None
        record = {p.key: p.value for p in graph.metadata_props}.get(contract.TRAINED_KEY)
        problem = contract.trained_problem(self.metadata.document(), record)
        if problem:
            raise PolicyFileError(f"{self.path}: {problem}")

    def _check_signature(self) -> None:
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        frames, features = self.metadata.obs_shape
        want_in = [INPUT_NAME, "tensor(float)", frames, features]
        got_in = [inputs[0].name, inputs[0].type, *inputs[0].shape[1:]] if len(inputs) == 1 else []
        if got_in != want_in or len(inputs[0].shape) != 3:
            raise PolicyFileError(
                f"{self.path}: metadata cdrloa.frames = {frames} and cdrloa.features ({features}"
                f" names) describe an input {INPUT_NAME!r} float32 [batch, {frames}, {features}]"
                f", but the network has {[(i.name, i.type, i.shape) for i in inputs]}"
            )
        n = self.metadata.n_actions
        if len(outputs) != 1 or outputs[0].name != OUTPUT_NAME or outputs[0].shape[1:] != [n]:
            raise PolicyFileError(
                f"{self.path}: metadata cdrloa.actions ({n} rows) describes an output "
                f"{OUTPUT_NAME!r} [batch, {n}], but the network has "
                f"{[(o.name, o.type, o.shape) for o in outputs]}"
            )

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q-values (B, n_actions) for a batch (B, frames, features) or one stack (frames,
        features) -> (1, n_actions). The input must be float32 (as the environment gives it)."""
        obs = self._checked(obs)
        if obs.ndim == 2 or obs.shape[0] == 1:
            return self._bound_q(obs).copy()
        return self.session.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]

    def check_q_values(self, probes: int = PROBES) -> None:
        """Raise ``PolicyFileError`` unless the network gives finite Q-values on probe
        observations: the zero stack (an episode's padding) and ``probes - 1`` stacks drawn
        (seeded) within each feature's typical magnitude. A network with NaN or infinite
        Q-values has no greedy action (argmax of NaN is whatever index comes first)."""
        frames, features = self.metadata.obs_shape
        _, _, scale = self.metadata.observation_config().feature_bounds()
        rng = np.random.default_rng(0)
        obs = rng.uniform(-1.0, 1.0, (probes, frames, features)).astype(np.float32) * scale
        obs[0] = 0.0
        q = self.session.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]
        bad = ~np.isfinite(q).all(axis=1)
        if bad.any():
            raise PolicyFileError(
                f"{self.path}: the network's Q-values are not finite ({_kinds(q)}) on "
                f"{int(bad.sum())} of {probes} probe observations (the zero stack "
                f"{'among them' if bad[0] else 'not among them'}): no greedy action; the "
                "network is broken, re-export it"
            )

    def _bound_q(self, obs: np.ndarray) -> np.ndarray:
        """One stack through the IOBinding; the preallocated (1, n_actions) output."""
        self._obs1[...] = obs.reshape(self._obs1.shape)
        self.session.run_with_iobinding(self._binding)
        return self._q1

    def predict(self, obs: np.ndarray):
        """Greedy action: an int for one stack, an int64 array for a batch."""
        actions = self.q_values(obs).argmax(axis=1)
        return int(actions[0]) if np.ndim(obs) == 2 else actions.astype(np.int64)

    def __call__(self, obs: np.ndarray) -> int:
        """The greedy action for one stack (the env's observation): the allocation-free path."""
        return int(self._bound_q(self._checked(obs))[0].argmax())

    def _checked(self, obs) -> np.ndarray:
        if not isinstance(obs, np.ndarray):
            obs = np.asarray(obs, dtype=np.float32)
        if obs.dtype != np.float32:
            raise PolicyInputError(f"observation dtype is {obs.dtype}; the policy takes float32")
        shape = self.metadata.obs_shape
        if obs.shape != shape and (obs.ndim != 3 or obs.shape[1:] != shape or not len(obs)):
            raise PolicyInputError(
                f"observation shape {obs.shape}; the policy takes {shape} or (batch, *{shape})"
            )
        return obs


def _kinds(q: np.ndarray) -> str:
    kinds = [name for name, hit in (("NaN", np.isnan(q).any()), ("inf", np.isinf(q).any())) if hit]
    return " and ".join(kinds)
