"""`cdrloa export`: policy.onnx, generated C and the runtime held to the trained torch policy.

Parity is checked on observations recorded from real closed-loop rollouts of the committed
policies (both observation modes, calm and disturbed): torch vs onnxruntime vs the ONNX
reference evaluator vs the generated C, and the C runtime fed raw sensors vs the Python
observation pipeline + onnxruntime over whole episodes.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest
from onnx.reference import ReferenceEvaluator

import cdrloa  # noqa: F401  (registers the environment)
from cdrloa.cli import main as cli_main
from cdrloa.export import ExportError, export
from cdrloa.export.c_policy import CPolicy
from cdrloa.export.metadata import metadata_for
from cdrloa.export.onnx_graph import torch_q_values
from cdrloa.export.recording import Recording, record_episodes
from cdrloa.export.run import load_run
from cdrloa.policy.metadata import PolicyMetadata, PolicyMetadataError
from cdrloa.policy.onnx_policy import OnnxPolicy, PolicyFileError, PolicyInputError

RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
# |ΔQ| <= 1e-5 * max(1, |Q|): an absolute 1e-5 is below float32 resolution for the relative-mode
# policy, whose Q-values reach |Q| ~ 70 (one ulp at 64 is 7.6e-6; torch and onnxruntime sum
# in other orders and differ by a few ulp there). The generated C against onnxruntime on
# closed-loop observations (benchmarks/c_vs_onnxruntime.py): at most 8.3e-7 (paper), 2.4e-6
# (relative) and 5.9e-6 (a 12-member ensemble) of max(1, |Q|) - up to 39 ulp on |Q| >= 1,
# thousands of ulp on Q near 0 - so a ulp count would be the wrong bound
Q_TOLERANCE = 1e-5
EPISODES_PER_SETTING = 50  # x 50 steps x 2 settings x 2 modes = 10,000 observations


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict:
    """Each committed policy exported once (ONNX + C; the FMUs are tested elsewhere)."""
    out = {}
    for mode, run in RUNS.items():
        target = tmp_path_factory.mktemp(f"export-{mode}")
        out[mode] = export(run, target, fmu_versions=())
    return out


def _env(mode: str, vessel_fmu: Path, disturbance: bool):
    # paper-mode policies see other layouts too: the parity checks want varied states
    return gym.make(
        "cdrloa/VesselAvoid-v0",
        scenario="random",
        obs_mode=mode,
        disturbance=disturbance,
        reward="basic",
        fmu_path=str(vessel_fmu),
    )


def _epsilon_greedy(policy, seed: int, epsilon: float = 0.25):
    rng = np.random.default_rng(seed)
    return lambda obs: int(rng.integers(4)) if rng.random() < epsilon else policy(obs)


@pytest.fixture(scope="module")
def rollouts(exports, vessel_fmu) -> dict[str, Recording]:
    """Per mode, 5,000 observations from epsilon-greedy rollouts, calm and disturbed."""
    recordings = {}
    for mode, result in exports.items():
        policy = OnnxPolicy(result.onnx_path)
        parts = []
        for k, disturbance in enumerate((False, True)):
            env = _env(mode, vessel_fmu, disturbance)
            seeds = range(1000 * k, 1000 * k + EPISODES_PER_SETTING)
            parts.append(record_episodes(env, _epsilon_greedy(policy, k), seeds))
            env.close()
        merged = Recording(parts[0].sensor_names)
        for part in parts:
            merged.sensors += part.sensors
            merged.observations += part.observations
            merged.actions += part.actions
            merged.taus += part.taus
        recordings[mode] = merged
    return recordings


def test_parity_covers_ten_thousand_recorded_observations(rollouts):
    assert sum(r.steps for r in rollouts.values()) >= 10_000


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_onnx_model_is_valid_with_dynamic_batch_and_metadata(exports, mode):
    model = onnx.load(exports[mode].onnx_path)
    onnx.checker.check_model(model, full_check=True)
    (inp,), (out,) = model.graph.input, model.graph.output
    dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert inp.name == "obs" and dims == ["batch", *exports[mode].metadata.obs_shape]
    assert out.name == "q_values"
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["batch", 4]
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert {o.domain or "ai.onnx": o.version for o in model.opset_import}["ai.onnx"] == 17


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_metadata_round_trips_and_describes_the_run(exports, mode):
    props = {p.key: p.value for p in onnx.load(exports[mode].onnx_path).metadata_props}
    read = PolicyMetadata.from_props(props)
    assert read == exports[mode].metadata == metadata_for(load_run(RUNS[mode]))
    assert read.obs_mode == mode and read.frames == 4 and read.stack_order == "newest_first"
    assert read.actions == ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))
    assert (read.delta_thrust, read.rudder_moment, read.thrust_range) == (5.0, 5.0, (-10.0, 30.0))
    assert read.control_interval == 0.5 and len(read.config_sha256) == 64
    assert set(read.versions) == {"cdrloa", "torch", "onnx"}
    if mode == "relative":
        assert read.n_beams == 16 and len(read.beam_angles) == 16
        assert read.sensors[:5] == ("goal_distance", "goal_bearing", "u", "v", "r")
    else:
        assert read.sensors == ("sigma", "u", "v", "r", "x", "y", "psi")


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_torch_and_onnxruntime_agree_on_recorded_observations(exports, rollouts, mode):
    obs = rollouts[mode].all_observations()
    reference = torch_q_values(load_run(RUNS[mode]).agent.q_net, obs)
    ort_q = OnnxPolicy(exports[mode].onnx_path).q_values(obs)
    assert _worst_difference(ort_q, reference) <= Q_TOLERANCE
    _assert_same_greedy_actions(reference, ort_q, f"{mode}: torch vs onnxruntime")


def _worst_difference(q: np.ndarray, reference: np.ndarray) -> float:
    return float(np.max(np.abs(q - reference) / np.maximum(1.0, np.abs(reference))))


def _assert_same_greedy_actions(reference: np.ndarray, other: np.ndarray, what: str) -> None:
    """Identical argmax, except where the top two Q-values are closer than the two
    implementations' own difference (a tie): those are reported, and must stay ties."""
    differ = reference.argmax(axis=1) != other.argmax(axis=1)
    top2 = np.sort(reference, axis=1)[:, -2:]
    gap = (top2[:, 1] - top2[:, 0]) / np.maximum(1.0, np.abs(top2[:, 1]))
    if differ.any():
        print(f"{what}: {differ.sum()} tie case(s), Q-gaps {gap[differ]}")
    assert np.all(gap[differ] <= 2 * Q_TOLERANCE), f"{what}: actions differ beyond a tie"


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_onnxruntime_matches_the_onnx_reference_evaluator(exports, rollouts, mode):
    obs = rollouts[mode].all_observations()[::5]  # the reference evaluator is pure numpy
    (reference,) = ReferenceEvaluator(str(exports[mode].onnx_path)).run(None, {"obs": obs})
    ort_q = OnnxPolicy(exports[mode].onnx_path).q_values(obs)
    assert _worst_difference(ort_q, reference) <= Q_TOLERANCE
    _assert_same_greedy_actions(reference, ort_q, f"{mode}: reference vs onnxruntime")


@pytest.fixture(scope="module")
def c_policies(exports, tmp_path_factory) -> dict[str, CPolicy]:
    return {
        mode: CPolicy.build(r.c.directory, r.metadata, r.c.sources, tmp_path_factory.mktemp(mode))
        for mode, r in exports.items()
    }


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_generated_c_matches_onnxruntime(exports, rollouts, c_policies, mode):
    obs = rollouts[mode].all_observations()
    ort_q = OnnxPolicy(exports[mode].onnx_path).q_values(obs)
    c = c_policies[mode]
    c_q = np.empty_like(ort_q)
    c_actions = np.empty(len(obs), np.int64)
    for i, o in enumerate(obs):
        c_actions[i] = c.evaluate(o)
        c_q[i] = c.q_values
    assert _worst_difference(c_q, ort_q) <= Q_TOLERANCE
    assert np.array_equal(c_actions, c_q.argmax(axis=1))  # C's argmax: first maximum
    _assert_same_greedy_actions(ort_q, c_q, f"{mode}: onnxruntime vs C")


@pytest.mark.parametrize("mode", sorted(RUNS))
@pytest.mark.parametrize("disturbance", [False, True], ids=["calm", "disturbed"])
def test_c_runtime_on_raw_sensors_takes_the_pipelines_actions(
    exports, c_policies, vessel_fmu, mode, disturbance
):
    """Closed loop: the env (Python observation pipeline) + onnxruntime pick every action; the
    C runtime, fed only the raw sensors of the same instants, must pick the same ones and
    command the same thrusts, over whole episodes."""
    env = _env(mode, vessel_fmu, disturbance)
    recording = record_episodes(env, OnnxPolicy(exports[mode].onnx_path), range(10))
    env.close()
    c = c_policies[mode]
    for sensors, actions, taus in zip(
        recording.sensors, recording.actions, recording.taus, strict=True
    ):
        c.reset()
        got = np.array([c.step(s) for s in sensors])
        assert np.array_equal(got[:, 0].astype(int), actions)
        assert np.array_equal(got[:, 1:], taus)


def test_c_runtime_refuses_non_finite_sensors_and_keeps_its_state(exports, c_policies):
    c = c_policies["paper"]
    c.reset()
    sensors = np.array([0.0, 0.5, 0.0, 0.1, 1.0, 2.0, 0.3])
    first = c.step(sensors)
    for bad in (np.nan, np.inf):
        broken = sensors.copy()
        broken[4] = bad
        assert c.step(broken)[0] == -1
    c.reset()
    assert c.step(sensors) == first


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_onnx_policy_runs_batch_one_and_batch_n(exports, rollouts, mode):
    policy = OnnxPolicy(exports[mode].onnx_path)
    obs = rollouts[mode].all_observations()[:64]
    batch = policy.q_values(obs)
    singles = np.concatenate([policy.q_values(o) for o in obs])
    assert batch.shape == (64, 4) and np.array_equal(policy.predict(obs), batch.argmax(axis=1))
    assert _worst_difference(batch, singles) <= Q_TOLERANCE
    assert policy(obs[0]) == policy.predict(obs[0]) == int(singles[0].argmax())


def test_onnx_policy_rejects_wrong_shape_and_dtype(exports):
    policy = OnnxPolicy(exports["paper"].onnx_path)
    with pytest.raises(PolicyInputError, match=r"shape \(4, 8\)"):
        policy(np.zeros((4, 8), np.float32))
    with pytest.raises(PolicyInputError, match="float64"):
        policy(np.zeros((4, 9)))


def test_policy_metadata_checks_the_env_it_is_used_with(exports, vessel_fmu):
    metadata = exports["paper"].metadata
    env = gym.make("cdrloa/VesselAvoid-v0", fmu_path=str(vessel_fmu))
    metadata.check_matches(env.unwrapped.observation_config, 0.5, "the env")
    other = gym.make("cdrloa/VesselAvoid-v0", fmu_path=str(vessel_fmu), delta_thrust=2.0)
    with pytest.raises(PolicyMetadataError, match="delta_thrust: 5.0 in the policy, 2.0"):
        metadata.check_matches(other.unwrapped.observation_config, 0.5, "the env")
    with pytest.raises(PolicyMetadataError, match="control_interval"):
        metadata.check_matches(env.unwrapped.observation_config, 0.25, "the env")
    env.close()
    other.close()


def test_generator_verify_result_is_recorded(exports):
    for result in exports.values():
        text = (result.c.directory / "verify.txt").read_text()
        assert result.c.verify_ok and "Result: OK" in text
        assert result.c.verify_max_ulp is not None and result.c.verify_max_ulp <= 100


# --- bad input ------------------------------------------------------------------------------


def test_export_refuses_a_missing_or_unfinished_run(tmp_path):
    with pytest.raises(ExportError, match="no such run directory"):
        export(tmp_path / "nowhere", tmp_path / "out")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.toml").write_text((RUNS["paper"] / "config.toml").read_text())
    with pytest.raises(ExportError, match="policy.pt is missing"):
        export(tmp_path / "run", tmp_path / "out")


@pytest.mark.parametrize("content", [b"", b"\x00garbage\xff" * 10], ids=["empty", "garbage"])
def test_export_refuses_a_corrupt_policy(tmp_path, content):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text((RUNS["paper"] / "config.toml").read_text())
    (run / "policy.pt").write_bytes(content)
    with pytest.raises(ExportError, match="policy.pt: not a readable policy"):
        export(run, tmp_path / "out")


def test_onnx_policy_refuses_missing_corrupt_and_foreign_files(tmp_path, exports):
    with pytest.raises(PolicyFileError, match="no such ONNX file"):
        OnnxPolicy(tmp_path / "none.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"not a protobuf")
    with pytest.raises(PolicyFileError, match="onnxruntime cannot load it"):
        OnnxPolicy(tmp_path / "bad.onnx")
    model = onnx.load(exports["paper"].onnx_path)
    del model.metadata_props[:]
    onnx.save(model, tmp_path / "bare.onnx")
    with pytest.raises(PolicyFileError, match="not a policy exported by `cdrloa export`"):
        OnnxPolicy(tmp_path / "bare.onnx")
    model = onnx.load(exports["paper"].onnx_path)
    kept = [p for p in model.metadata_props if p.key != "cdrloa.sensors"]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    onnx.save(model, tmp_path / "partial.onnx")
    with pytest.raises(PolicyFileError, match="'cdrloa.sensors' is missing"):
        OnnxPolicy(tmp_path / "partial.onnx")


def test_cli_export_exit_codes(tmp_path, capsys):
    assert cli_main(["export", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    assert cli_main(["export", str(RUNS["paper"]), "--out", str(tmp_path / "o"), "--no-c"]) == 0
    assert (tmp_path / "o" / "policy.onnx").is_file()
    assert not (tmp_path / "o" / "c").exists()
