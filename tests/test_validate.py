"""`cdrloa validate` with a policy in the loop: exactly the training environment's closed loop,
batched or not, onnxruntime or torch; metrics, intervals, families, report, exit codes."""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest

import cdrloa  # noqa: F401  (registers the environment)
from cdrloa.cli import main as cli_main
from cdrloa.env.observation import ObservationConfig, ObservationPipeline, measure
from cdrloa.export import export
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.evaluation import run_episode
from cdrloa.util.stats import wilson_interval
from cdrloa.validate.closed_loop import Conditions, PolicyLoop
from cdrloa.validate.command import ValidationInputError, disturbance_gain, validate
from cdrloa.validate.lanes import LaneBatch
from cdrloa.validate.metrics import episode_metrics
from cdrloa.validate.policies import onnx_policy, torch_policy
from cdrloa.validate.runner import Thresholds, plan
from cdrloa.world.layouts import random_scenario
from cdrloa.world.scenario import Scenario, ScenarioError, paper_scenario, save_scenario
from cdrloa.world.sets import parse_scenarios, random_set

# the library's own FMU is the session's, not build/Vessel.fmu in the checkout
pytestmark = pytest.mark.usefixtures("library_fmu")
RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}


def _env_episode(mode, vessel_fmu, policy, scenario, gain):
    env = gym.make(
        "cdrloa/VesselAvoid-v0",
        scenario=scenario,
        obs_mode=mode,
        disturbance=gain,
        reward="basic",
        fmu_path=str(vessel_fmu),
    )
    result = run_episode(env, policy, seed=0, keep_arrays=True)
    env.close()
    return result


@pytest.mark.parametrize("mode", sorted(RUNS))
@pytest.mark.parametrize("gain", [0.0, 1.0])
def test_policy_loop_is_the_training_environment(onnx_files, vessel_fmu, mode, gain):
    """Same scenario, same policy: the validator's loop and the env give the same trajectory
    bit for bit, and the training code's evaluation agrees with the validator's metrics."""
    loaded = onnx_policy(onnx_files[mode])
    scenarios = [paper_scenario()] if mode == "paper" else random_set(6, seed=3)
    with PolicyLoop(loaded.act, loaded.metadata, vessel_fmu, batch_size=4) as loop:
        traces = loop.run(scenarios, Conditions(disturbance_gain=gain))
    policy = OnnxPolicy(onnx_files[mode])
    for scenario, trace in zip(scenarios, traces, strict=True):
        expected = _env_episode(mode, vessel_fmu, policy, scenario, gain)
        assert np.array_equal(trace.states[:, :3], expected.trajectory)
        assert np.array_equal(trace.taus, expected.controls)
        metrics = episode_metrics(trace, scenario.name, 0.5)
        assert metrics.success == expected.success and metrics.collision == expected.collided
        if expected.first_collision_step is None:
            assert metrics.path_length == pytest.approx(expected.path_length, rel=1e-12)
            assert metrics.terminal_speed == pytest.approx(expected.terminal_speed, rel=1e-12)
            assert metrics.final_distance == pytest.approx(expected.final_distance, rel=1e-12)
        else:  # the validator's metrics stop at the first contact (issue 25 item 5)
            hit = expected.first_collision_step
            xy = expected.trajectory[: hit + 1, :2]
            assert metrics.steps == hit and metrics.time_to_contact == hit * 0.5
            assert metrics.path_length == pytest.approx(
                float(np.sum(np.hypot(*np.diff(xy, axis=0).T))), rel=1e-12
            )
            assert metrics.final_distance == trace.distance_to_goal[hit]
        if expected.first_reach_step is not None:
            assert metrics.time_to_goal == expected.first_reach_step * 0.5
        hits = np.flatnonzero(trace.collided[1:])  # row 0 is the start, not judged
        assert expected.first_collision_step == (hits[0] + 1 if hits.size else None)


def test_batched_and_one_at_a_time_give_identical_traces(onnx_files, vessel_fmu):
    loaded = onnx_policy(onnx_files["relative"])
    scenarios = random_set(10, seed=5)
    conditions = Conditions(disturbance_gain=0.5, sensor_noise=1.0, seed=4)
    runs = []
    for batch_size in (1, 7):
        with PolicyLoop(loaded.act, loaded.metadata, vessel_fmu, batch_size=batch_size) as loop:
            runs.append(loop.run(scenarios, conditions))
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)


def test_torch_run_and_onnx_policy_fly_the_same_episodes(onnx_files, vessel_fmu):
    scenarios = random_set(8, seed=11)
    traces = {}
    for name, loaded in (
        ("onnx", onnx_policy(onnx_files["relative"])),
        ("torch", torch_policy(RUNS["relative"])),
    ):
        with PolicyLoop(loaded.act, loaded.metadata, vessel_fmu) as loop:
            traces[name] = loop.run(scenarios, Conditions())
    for a, b in zip(traces["onnx"], traces["torch"], strict=True):
        assert np.array_equal(a.actions, b.actions)
        assert np.max(np.abs(a.states - b.states)) <= 1e-9


def test_actuation_delay_applies_each_command_one_sample_late(onnx_files, vessel_fmu):
    loaded = onnx_policy(onnx_files["paper"])
    with PolicyLoop(loaded.act, loaded.metadata, vessel_fmu) as loop:
        (delayed,) = loop.run([paper_scenario()], Conditions(actuation_delay=0.5))
    assert tuple(delayed.taus[0]) == (0.0, 0.0)
    thrust, commanded = 0.0, []
    for a in delayed.actions:
        thrust = min(max(thrust + (5.0 if a < 2 else -5.0), -10.0), 30.0)  # saturating integrator
        commanded.append((thrust, 5.0 if a in (0, 2) else -5.0))
    assert np.array_equal(delayed.taus[1:], np.array(commanded)[:-1])


def test_wilson_interval_known_values():
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def test_scenario_sets(tmp_path):
    assert [s.name for s in parse_scenarios("paper")] == ["paper"]
    a, b = parse_scenarios("random:5:7"), parse_scenarios("random:5:7")
    assert a == b and len(a) == 5 and a != parse_scenarios("random:5:8")
    # held out: not the layouts a training env draws for its episode seeds
    training = [random_scenario(np.random.default_rng(seed)) for seed in range(50)]
    assert not {s.obstacles for s in a} & {s.obstacles for s in training}
    save_scenario(a[0], tmp_path / "one.toml")
    save_scenario(a[1], tmp_path / "two.json")
    assert parse_scenarios(str(tmp_path)) == [a[0], a[1]]
    assert parse_scenarios(str(tmp_path / "one.toml")) == [a[0]]


def test_drawn_sets_are_seekable_and_pickle_as_numbers():
    import pickle

    from cdrloa.world.sets import DrawnSet, drawn_scenario

    long, lazy = random_set(12, seed=4), parse_scenarios("random:12:4", lazy=True)
    assert isinstance(lazy, DrawnSet) and list(lazy) == long  # drawn when read
    assert random_set(5, seed=4) == long[:5]  # random:N is the first N of random:M
    assert drawn_scenario("random", 4, 9) == long[9] and long[9].name == "random-4-9"
    piece = lazy[8:11]
    assert isinstance(piece, DrawnSet) and list(piece) == long[8:11] and len(lazy * 3) == 36
    assert len(pickle.dumps(lazy)) < 200 and pickle.loads(pickle.dumps(piece)) == piece
    assert list(parse_scenarios("certified:3:4", lazy=True)) == parse_scenarios("certified:3:4")
    with pytest.raises(ValueError, match="kind = 'grid' must be one of"):
        drawn_scenario("grid", 4, 0)


def test_mirrored_sets_are_the_reflections_of_the_sets_drawn_or_read(tmp_path):
    import pickle

    plain, mirrored = parse_scenarios("certified:4:3"), parse_scenarios("mirrored:certified:4:3")
    assert mirrored == [s.mirrored() for s in plain]
    assert [s.name for s in mirrored] == [f"certified-3-{i}-mirrored" for i in range(4)]
    lazy = parse_scenarios("mirrored:certified:4:3", lazy=True)
    assert list(lazy) == mirrored and list(lazy[1:3]) == mirrored[1:3]
    assert list(lazy * 2) == mirrored * 2 and pickle.loads(pickle.dumps(lazy)) == lazy
    assert parse_scenarios("mirrored:paper")[0].goal == (10.0, -8.0)
    save_scenario(plain[0], tmp_path / "one.toml")
    assert parse_scenarios(f"mirrored:{tmp_path / 'one.toml'}") == mirrored[:1]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("random:x", "expected random:N"),
        ("random:0", "N must be in"),
        ("nope", "is not 'paper'"),
        ("missing.toml", "no such scenario file"),
        ("mirrored:nope", "optionally after 'mirrored:'"),
        ("mirrored:mirrored:paper", "mirrored twice is the set itself"),
    ],
)
def test_bad_scenario_specs_are_named(spec, message):
    with pytest.raises(ScenarioError, match=message):
        parse_scenarios(spec)


def test_bad_scenario_file_and_empty_dir(tmp_path):
    (tmp_path / "bad.toml").write_text("goal = [1, 2")
    with pytest.raises(ScenarioError, match="bad.toml"):
        parse_scenarios(str(tmp_path / "bad.toml"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScenarioError, match="no scenario files"):
        parse_scenarios(str(tmp_path / "empty"))


def test_thresholds_and_disturbance_options_are_checked():
    for bad in (1.5, -0.1, math.nan):
        with pytest.raises(ValueError, match="must be in \\[0, 1\\]"):
            Thresholds(min_success=bad)
    assert (disturbance_gain("off"), disturbance_gain("on"), disturbance_gain("2.5")) == (0, 1, 2.5)
    with pytest.raises(ValidationInputError, match="--disturbance 'strong'"):
        disturbance_gain("strong")


def test_families_plan_puts_nominal_first():
    runs = plan([paper_scenario()], Conditions(), ("disturbance", "delay", "latency"))
    assert [(f, label) for f, label, _, _ in runs] == [
        ("nominal", "nominal"),
        ("disturbance", "gain 0"),
        ("disturbance", "gain 0.5"),
        ("disturbance", "gain 1"),
        ("disturbance", "gain 2"),
        ("delay", "actuation delay 0.25 s"),
        ("delay", "actuation delay 0.5 s"),
        ("delay", "actuation delay 1 s"),
        ("latency", "sensor latency 0.1 s"),
        ("latency", "sensor latency 0.25 s"),
        ("latency", "sensor latency 0.5 s"),
    ]
    assert [c.actuation_delay for f, _, _, c in runs if f == "delay"] == [0.25, 0.5, 1.0]
    assert [c.sensor_latency for f, _, _, c in runs if f == "latency"] == [0.1, 0.25, 0.5]
    with pytest.raises(ValueError, match="unknown families \\['wind'\\]"):
        plan([paper_scenario()], Conditions(), ("wind",))


def test_report_files(onnx_files, vessel_fmu, tmp_path):
    validate(
        policy=onnx_files["relative"],
        fmu=vessel_fmu,
        scenarios="random:12:1",
        families=("paper", "noise"),
        report=tmp_path / "rep",
        figures=False,
        thresholds=Thresholds(min_success=0.0),
    )
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert summary["verdict"] == "pass" and summary["coupling"] == "gauss-seidel"
    assert [r["label"] for r in summary["runs"]] == ["nominal", "paper scenario", "sensor noise ×1"]
    nominal = summary["runs"][0]
    assert nominal["episodes"] == 12 and len(nominal["success"]["ci95"]) == 2
    rows = list(csv.DictReader((tmp_path / "rep" / "episodes.csv").open()))
    assert len(rows) == 12 + 1 + 60 and rows[0]["coupling"] == "gauss-seidel"  # noise: 5 draws
    assert sum(r["success"] == "True" for r in rows[:12]) == nominal["success"]["count"]
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "**Verdict: PASS**" in report and "gauss-seidel" in report


def test_cli_exit_codes(onnx_files, vessel_fmu, tmp_path, capsys):
    base = [
        "validate",
        "--policy",
        str(onnx_files["paper"]),
        "--fmu",
        str(vessel_fmu),
        "--scenarios",
        "paper",
        "--quiet",
    ]
    assert cli_main([*base, "--min-success", "0.5"]) == 0
    assert "verdict: pass" in capsys.readouterr().out
    assert cli_main([*base, "--families", "delay", "--max-collision", "0.0"]) == 0  # nominal only
    assert cli_main(
        [
            *base,
            "--disturbance",
            "on",
            "--min-success",
            "1.0",
            "--report",
            str(tmp_path / "r"),
            "--no-figures",
        ]
    ) in (0, 1)
    assert cli_main([*base, "--min-success", "1.5"]) == 2
    assert "must be in [0, 1]" in capsys.readouterr().err
    missing = ["validate", "--policy", str(tmp_path / "none.onnx"), "--scenarios", "paper"]
    assert cli_main(missing) == 2
    assert "no such ONNX file" in capsys.readouterr().err
    assert cli_main([*base, "--scenarios", "random:abc"]) == 2


def test_cli_fails_when_thresholds_fail(onnx_files, vessel_fmu, capsys):
    args = [
        "validate",
        "--policy",
        str(onnx_files["paper"]),
        "--fmu",
        str(vessel_fmu),
        "--scenarios",
        "random:20:3",
        "--quiet",
        "--min-success",
        "0.99",
    ]
    assert cli_main(args) == 1  # the paper-mode policy does not generalise
    assert "verdict: FAIL: success" in capsys.readouterr().out


def test_policy_whose_actuators_do_not_fit_the_plant_is_refused(onnx_files, vessel_fmu, tmp_path):
    model = onnx.load(onnx_files["paper"])
    for prop in model.metadata_props:
        if prop.key == "cdrloa.thrust_range":
            prop.value = "[-10.0, 3000.0]"
    onnx.save(model, tmp_path / "wide.onnx")
    args = [
        "validate",
        "--policy",
        str(tmp_path / "wide.onnx"),
        "--fmu",
        str(vessel_fmu),
        "--scenarios",
        "paper",
        "--quiet",
    ]
    assert cli_main(args) == 2


@pytest.mark.parametrize("obs_mode", ["paper", "relative"])
def test_lane_batch_is_measure_and_pipeline_bit_for_bit(obs_mode):
    """The batched observation equals cdrloa.env.observation lane by lane, over layouts with 0 to 5
    obstacles and poses anywhere (headings on many branches, inside discs too)."""
    config = ObservationConfig(obs_mode=obs_mode)
    rng = np.random.default_rng(7)
    scenarios = [*random_set(40, seed=9), Scenario("empty", (0.0, 0.0, 0.0), (9.0, 1.0))]
    lanes = LaneBatch(config, scenarios)
    pipelines = [ObservationPipeline(config) for _ in scenarios]
    for _ in range(30):
        states = np.column_stack(
            [
                rng.uniform(-2, 14, (len(scenarios), 2)),
                rng.uniform(-40, 40, len(scenarios)),
                rng.normal(0, 1, (len(scenarios), 3)),
            ]
        )
        sensors, outcome = lanes.measure(states)
        stacks = lanes.observe(sensors)
        actions = rng.integers(4, size=len(scenarios))
        taus = lanes.act(actions)
        for i, (s, p) in enumerate(zip(scenarios, pipelines, strict=True)):
            m = measure(config, states[i], s.obstacle_array(), s.goal, s.goal_tolerance)
            assert np.array_equal(sensors[i], m.sensors)
            assert tuple(outcome[i]) == (m.collided, m.reached, m.min_clearance, m.distance_to_goal)
            assert np.array_equal(stacks[i], p.observe(m.sensors))
            assert tuple(taus[i]) == p.act(int(actions[i]))[:2]


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_torch_onnx_and_fmu_cosimulation_fly_identical_episodes(tmp_path, vessel_fmu, mode):
    """`--run`, `--policy` and `--controller-fmu` (Gauss–Seidel, with Sensors.fmu) on the same
    scenarios: the same actions and states within 1e-9."""
    exported = export(RUNS[mode], tmp_path / "export", fmu_versions=(2,))
    spec = "paper" if mode == "paper" else "random:5:21"
    common = dict(fmu=vessel_fmu, scenarios=spec, disturbance="on", families=("start",))
    outcomes = {
        "torch": validate(run=RUNS[mode], **common),
        "onnx": validate(policy=exported.onnx_path, **common),
        "fmu": validate(controller_fmu=exported.fmus[2], **common),
    }
    reference = outcomes["onnx"].results
    for name in ("torch", "fmu"):
        for got, want in zip(outcomes[name].results, reference, strict=True):
            for a, b in zip(got.traces, want.traces, strict=True):
                assert np.array_equal(a.actions, b.actions), name
                assert np.max(np.abs(a.states - b.states)) <= 1e-9, name
            assert got.summary == want.summary, name
    assert outcomes["fmu"].info.coupling == "gauss-seidel"


def test_bad_fmus_and_files_exit_2(onnx_files, tmp_path, capsys):
    from cdrloa.cosim.sensors_fmu import build_sensors_fmu

    not_a_vessel = build_sensors_fmu(tmp_path / "Sensors.fmu", ObservationConfig())
    base = ["validate", "--policy", str(onnx_files["paper"]), "--scenarios", "paper", "--quiet"]
    assert cli_main([*base, "--fmu", str(not_a_vessel)]) == 2
    assert "lacks the vessel variables" in capsys.readouterr().err
    (tmp_path / "junk.fmu").write_bytes(b"junk")
    assert cli_main([*base, "--fmu", str(tmp_path / "junk.fmu")]) == 2
    assert "junk.fmu" in capsys.readouterr().err
    assert cli_main([*base, "--fmu", str(tmp_path / "none.fmu")]) == 2
    assert "none.fmu: no such FMU" in capsys.readouterr().err
    not_controller = ["validate", "--controller-fmu", str(onnx_files["paper"]), "--quiet"]
    assert cli_main(not_controller) == 2
    assert "not a Controller FMU exported by `cdrloa export`" in capsys.readouterr().err


def _env_timed_episode(mode, vessel_fmu, policy, scenario, conditions):
    env = gym.make(
        "cdrloa/VesselAvoid-v0",
        scenario=scenario,
        obs_mode=mode,
        reward="basic",
        actuation_delay=conditions.actuation_delay,
        sensor_latency=conditions.sensor_latency,
        fmu_path=str(vessel_fmu),
    )
    actions = []

    def recorded(obs):
        actions.append(int(policy(obs)))
        return actions[-1]

    try:
        return run_episode(env, recorded, seed=0, keep_arrays=True), np.array(actions)
    finally:
        env.close()


@pytest.mark.parametrize("mode", sorted(RUNS))
def test_delay_and_latency_families_are_the_environments_timing(onnx_files, vessel_fmu, mode):
    """Every run of the ``delay`` and ``latency`` families (LoopTiming in both) flies the
    training environment's episode step for step: same actions, same states, same commands."""
    loaded = onnx_policy(onnx_files[mode])
    scenarios = [paper_scenario()] if mode == "paper" else random_set(3, seed=8)
    runs = plan(scenarios, Conditions(), ["delay", "latency"])[1:]  # [0]: nominal
    assert {r[0] for r in runs} == {"delay", "latency"} and len(runs) == 6
    policy = OnnxPolicy(onnx_files[mode])
    with PolicyLoop(loaded.act, loaded.metadata, vessel_fmu, batch_size=4) as loop:
        for _family, label, run_scenarios, conditions in runs:
            assert conditions.timed, label
            traces = loop.run(run_scenarios, conditions)
            for scenario, trace in zip(run_scenarios, traces, strict=True):
                expected, actions = _env_timed_episode(
                    mode, vessel_fmu, policy, scenario, conditions
                )
                assert np.array_equal(trace.actions, actions), label
                assert np.array_equal(trace.states[:, :3], expected.trajectory), label


def test_workers_are_capped_by_the_chunks_and_the_cpus(onnx_files, vessel_fmu):
    """Issue 27 item 8: ``--workers 1000`` on 4 episodes starts one worker, not 1000."""
    from cdrloa.validate.command import capped_workers

    runs = plan(random_set(4, seed=2), Conditions(), ())
    assert capped_workers(1000, runs, 128, None) == 1
    many = plan(random_set(600, seed=2), Conditions(), ())
    assert capped_workers(1000, many, 1, None) == os.cpu_count()
    assert capped_workers(None, runs, 128, None) is None
    with pytest.raises(ValidationInputError, match="--workers 0"):
        capped_workers(0, runs, 128, None)
    outcome = validate(
        policy=onnx_files["relative"], fmu=vessel_fmu, scenarios="random:4:3", workers=1000
    )
    assert outcome.info.workers == 1 and len(outcome.results[0].episodes) == 4


def test_a_nominal_delay_and_latency_fly_the_family_runs_episodes(onnx_files, vessel_fmu, capsys):
    """``--actuation-delay`` / ``--sensor-latency`` set the nominal run's timing: the same
    episodes as the ``delay`` / ``latency`` family run at that value; a value LoopTiming
    refuses exits 2 naming the option."""
    common = dict(policy=onnx_files["relative"], fmu=vessel_fmu, scenarios="random:3:8")
    family = validate(**common, families=["delay"]).results
    run = next(r for r in family if r.label == "actuation delay 0.5 s")
    nominal = validate(**common, actuation_delay=0.5).results[0]
    assert [e.success for e in nominal.episodes] == [e.success for e in run.episodes]
    assert [e.path_length for e in nominal.episodes] == [e.path_length for e in run.episodes]
    latent = validate(**common, sensor_latency=0.25).results[0]
    later = next(r for r in validate(**common, families=["latency"]).results if "0.25" in r.label)
    assert [e.path_length for e in latent.episodes] == [e.path_length for e in later.episodes]
    args = ["validate", "--policy", str(onnx_files["relative"]), "--fmu", str(vessel_fmu)]
    assert cli_main([*args, "--actuation-delay", "-1", "--quiet"]) == 2
    assert "--actuation-delay" in capsys.readouterr().err
