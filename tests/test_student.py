"""The teacher-student method (method = "distill"): DAgger from the privileged teacher, PPO
fine-tuning, a run directory that export and validate take, resume to the uninterrupted files."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cdrloa.export.run import load_run
from cdrloa.training.config import ConfigError, TrainConfig, load_config
from cdrloa.training.distill import soft_targets, state_weights
from cdrloa.training.finetune import value_inputs
from cdrloa.training.presets import preset
from cdrloa.training.student import CHECKPOINT_FORMAT, eval_fields, metric_fields
from cdrloa.training.train import train

pytestmark = pytest.mark.slow
FILES = ("metrics.csv", "evaluations.csv", "policy.pt", "last_policy.pt", "config.toml")


def _smoke(**changes) -> TrainConfig:
    return preset("avoid-smoke").replace(**changes)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("student") / "run"
    result = train(_smoke(), out, progress=False)
    return out, result


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_a_run_writes_the_files_export_and_validate_read(smoke_run):
    out, result = smoke_run
    for name in (*FILES, "summary.json", "checkpoint.pt"):
        assert (out / name).is_file(), name
    config = _smoke()
    distill, tune = config.distill_settings(), config.finetune_settings()
    metrics = _rows(out / "metrics.csv")
    expected = distill.first_episodes + distill.episodes * (distill.iterations - 1)
    expected += tune.lanes * tune.updates
    assert [int(r["episode"]) for r in metrics] == list(range(1, expected + 1))
    assert tuple(metrics[0]) == metric_fields()
    evaluations = _rows(out / "evaluations.csv")
    assert tuple(evaluations[0]) == eval_fields(config)
    rounds = [(int(r["stage"]), int(r["round"])) for r in evaluations]
    assert rounds == [(0, 1), (0, 2), (1, 2), (1, 4)]  # every iteration, every eval_every
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == expected == result.episodes
    assert summary["dagger_iterations"] == 2 and summary["ppo_updates"] == 4
    labelled = np.load(out / "dagger" / "iteration-000.npz")
    assert labelled["observations"].shape[1:] == (4, 40) and labelled["scores"].shape[1] == 4
    run = load_run(out)  # what export and validate --run read
    assert run.config.method == "distill" and run.agent.q_net.n_actions == 4


def test_the_kept_policy_is_the_best_evaluation_and_the_summary_says_what_it_meets(smoke_run):
    out, _ = smoke_run
    evaluations = _rows(out / "evaluations.csv")
    summary = json.loads((out / "summary.json").read_text())
    scores = [(float(r["success_rate"]), -float(r["collided_rate"])) for r in evaluations]
    best = scores.index(max(scores))
    kept = summary["selected_evaluation"]
    assert (kept["stage"], kept["round"]) == (
        int(evaluations[best]["stage"]),
        int(evaluations[best]["round"]),
    )
    by_condition = summary["selected_success_by_condition"]
    assert len(by_condition) == 4
    # meets the targets only when every condition reaches the threshold (a smoke run does not)
    meets = all(v >= summary["success_threshold"] for v in by_condition.values())
    assert summary["selected_meets_targets"] is meets


def test_a_killed_run_resumes_to_the_uninterrupted_files(smoke_run, tmp_path):
    """SIGKILL after the first checkpoint, then --resume: the same files as a run never
    interrupted (every draw is seeded by the run's seed and the round)."""
    out, _ = smoke_run
    killed = tmp_path / "killed"
    script = (
        "import sys; from cdrloa.training.presets import preset; "
        "from cdrloa.training.train import train; "
        "train(preset('avoid-smoke'), sys.argv[1], progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(killed)])
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        path = killed / "evaluations.csv"
        if path.exists() and len(path.read_text().splitlines()) >= 3:  # header + 2 rows
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    train(_smoke(), killed, resume=True, progress=False)
    for name in FILES:
        assert (killed / name).read_bytes() == (out / name).read_bytes(), name


def test_resume_refuses_other_settings_and_a_missing_labelled_file(smoke_run, tmp_path):
    out, _ = smoke_run
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(out), str(copy)], check=True)
    other = _smoke(finetune={"updates": 4, "lanes": 8, "eval_every": 2, "lr": 1e-3})
    with pytest.raises(ValueError, match="finetune"):
        train(other, copy, resume=True, progress=False)
    (copy / "dagger" / "iteration-001.npz").unlink()
    with pytest.raises(ValueError, match="iteration-001.npz is missing"):
        train(_smoke(), copy, resume=True, progress=False)
    with pytest.raises(FileExistsError, match="already holds a run"):
        train(_smoke(), copy, progress=False)


def test_the_checkpoint_carries_its_format(smoke_run):
    import torch

    state = torch.load(smoke_run[0] / "checkpoint.pt", weights_only=False)
    assert state["format"] == CHECKPOINT_FORMAT and state["update"] == 4


def _continued(start_from, **finetune) -> TrainConfig:
    tune = {"updates": 2, "lanes": 8, "eval_every": 2, "value_warmup": 1, **finetune}
    return _smoke(distill={"iterations": 0}, finetune={**tune, "start_from": str(start_from)})


def test_a_run_continues_from_a_given_policy_and_keeps_it_unless_beaten(smoke_run, tmp_path):
    """start_from: no DAgger stage; the given policy is evaluated before any update, so the
    kept policy is never worse on the validation layouts than the one the run started from."""
    import torch

    out, _ = smoke_run
    run = tmp_path / "continued"
    train(_continued(out / "policy.pt"), run, progress=False)
    evaluations = _rows(run / "evaluations.csv")
    assert [(int(r["stage"]), int(r["round"])) for r in evaluations] == [(1, 0), (1, 2)]
    given, first = _best(out), evaluations[0]
    assert [first[k] for k in FIELDS_PER_CONDITION] == [given[k] for k in FIELDS_PER_CONDITION]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["dagger_iterations"] == 0 and summary["labelled_states"] == 0
    assert summary["start_from"] == str(out / "policy.pt")
    assert len(summary["start_from_sha256"]) == 64
    assert not (run / "dagger").exists()
    anchor = torch.load(run / "checkpoint.pt", weights_only=False)["anchor"]
    start = load_run(out).agent.q_net.state_dict()
    assert all(torch.equal(anchor[k], start[k]) for k in start)


def test_a_privileged_value_network_is_told_the_conditions_and_the_policy_is_not(
    smoke_run, tmp_path
):
    """privileged_value: the checkpoint's value network reads 3 more features per frame (the
    drawn delay, latency and gain); the kept policy keeps the run's observation, so export and
    validate take it as before."""
    import torch

    out, _ = smoke_run
    run = tmp_path / "privileged"
    train(_continued(out / "policy.pt", privileged_value=True), run, progress=False)
    value = torch.load(run / "checkpoint.pt", weights_only=False)["value"]
    assert value["obs_scale"].shape == (4, 43)
    assert value["obs_scale"][0, 40:].tolist() == pytest.approx([0.5, 0.2, 1.0])
    assert load_run(run).agent.q_net.obs_shape == (4, 40)
    assert "privileged_value = true" in (run / "config.toml").read_text()
    assert "privileged_value" not in (out / "config.toml").read_text()  # unset: not written


def test_a_mirror_symmetric_student_continues_a_plain_policy_and_stays_symmetric(
    smoke_run, tmp_path
):
    """[agent] mirror_symmetric: the plain start's weights, symmetrised from the first update;
    the kept policy loads symmetric, so its export and validation take the symmetric network."""
    import numpy as np
    import torch

    out, _ = smoke_run
    run = tmp_path / "symmetric"
    config = _continued(out / "policy.pt")
    config = config.replace(agent={**config.agent, "mirror_symmetric": True})
    train(config, run, progress=False)
    agent = load_run(run).agent
    assert agent.q_net.symmetric and "mirror_symmetric = true" in (run / "config.toml").read_text()
    obs = np.random.default_rng(0).normal(size=(32, 4, 40)).astype(np.float32)
    with torch.inference_mode():
        q = agent.q_net(torch.as_tensor(obs)).numpy()
        q_mirror = agent.q_net(torch.as_tensor(agent.mirror.observations(obs))).numpy()
    np.testing.assert_array_equal(q_mirror[:, list(agent.mirror.action_order)], q)


FIELDS_PER_CONDITION = [f"{m}_c{c}" for c in range(4) for m in ("success", "collided")]


def _best(run: Path) -> dict:
    """The evaluation row of a run's kept policy."""
    kept = json.loads((run / "summary.json").read_text())["selected_evaluation"]
    rows = _rows(run / "evaluations.csv")
    return next(r for r in rows if [int(r["stage"]), int(r["round"])] == [kept[k] for k in KEY])


KEY = ("stage", "round")


def test_a_start_policy_that_does_not_fit_the_run_is_refused_in_one_line(smoke_run, tmp_path):
    out, _ = smoke_run
    with pytest.raises(ConfigError, match="start_from = .*missing.pt.: no such file"):
        train(_continued(tmp_path / "missing.pt"), tmp_path / "a", progress=False)
    other = _continued(out / "policy.pt").replace(agent={"hidden": 64})
    with pytest.raises(ConfigError, match="its network is not this run's"):
        train(other, tmp_path / "b", progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"assume_delay": 0.2}, "unexpected keyword argument 'assume_delay'"),
        ({"assume_delays": [0.0, 0.9]}, r"must lie within one control interval \(0.5 s\)"),
    ],
)
def test_teacher_settings_it_does_not_take_are_refused_before_the_run_starts(
    settings, message, tmp_path
):
    config = _smoke(distill={"iterations": 1, "lanes": 2, "teacher_settings": settings})
    with pytest.raises(ConfigError, match="distill.teacher_settings: .*" + message):
        train(config, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(episodes=50), "episodes = 50 is a setting of method = 'dqn'"),
        (dict(agent={"gamma": 0.5}), r"agent keys \['gamma'\] are settings of method = 'dqn'"),
        (dict(distill={"iterations": -1}), "distill.iterations = -1 must be an integer >= 0"),
        (dict(distill={"iterations": 0}), "a run either distills .* or fine-tunes"),
        (
            dict(finetune={"updates": 4, "start_from": "policy.pt"}),
            "distill.iterations = 2 with finetune.start_from = 'policy.pt'",
        ),
        (dict(finetune={"start_from": 3}), "finetune.start_from = 3 must be a file path"),
        (dict(distill={"teacher_share": [1.5]}), "must lie within"),
        (dict(finetune={"gamma": 2.0}), "finetune.gamma = 2.0 must lie within"),
        (dict(finetune={"privileged_value": 1}), "privileged_value = 1 must be true or false"),
        (dict(distill={"critical_weight": -1}), "distill.critical_weight = -1 must be"),
        (dict(finetune={"bogus": 1}), r"unknown finetune keys \['bogus'\]"),
        (dict(eval_conditions=[[0.5, 0.0]]), "eval_conditions = "),
        (dict(method="ppo"), "method = 'ppo' must be one of"),
    ],
)
def test_bad_distill_settings_are_refused_naming_them(changes, message):
    with pytest.raises(ConfigError, match=message):
        _smoke(**changes)
    with pytest.raises(ConfigError, match="is a setting of method = 'distill'"):
        TrainConfig(distill={"iterations": 2})


def test_a_distill_config_reads_back_as_written(tmp_path):
    from cdrloa.training.config import resolved, to_toml

    config = resolved(_smoke())
    path = tmp_path / "config.toml"
    path.write_text(to_toml(config))
    import tomllib

    data = tomllib.loads(path.read_text())
    assert not {"episodes", "guide", "eval_every", "selection_seeds"} & set(data)
    assert set(data["agent"]) == {"conv_channels", "kernel_sizes", "hidden", "dueling"}
    assert resolved(load_config(path)) == config


def test_the_value_input_appends_the_drawn_conditions_to_every_frame():
    states = np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3)
    info = {"actuation_delay": 0.4, "sensor_latency": 0.1, "disturbance_gain": 1.5}
    told = value_inputs(states, info, privileged=True)
    assert told.shape == (2, 4, 6)
    assert np.array_equal(told[..., :3], states)
    assert np.allclose(told[..., 3:], [0.4, 0.1, 1.5])
    assert value_inputs(states, info, privileged=False) is states


def test_a_state_weighs_by_what_the_wrong_action_costs_there_capped():
    scores = np.array(
        [[1.0, 1.1, np.inf, 2.0], [0.0, 1000.0, 0.0, 0.0], [np.inf] * 4, [3.0, 3.0, 3.0, 3.0]]
    )
    assert state_weights(scores, 0.5).tolist() == pytest.approx([1.5, 6.0, 1.0, 1.0])
    assert state_weights(scores, 0.0).tolist() == [1.0] * 4


def test_a_weighted_fit_sides_with_the_state_where_the_wrong_action_costs_more():
    """The same observation labelled twice, once where action 0 is the only safe one (spread
    10) and once where action 1 is marginally better (spread 0.1): unweighted, the fit averages
    the two targets; with critical_weight = 1 it weighs them 11 : 1.1."""
    import torch

    from cdrloa.agent.network import QNetwork
    from cdrloa.training.distill import Labelled, fit

    obs = np.zeros((2, 1, 3), np.float32)
    scores = np.array([[0.0, 10.0, 10.0, 10.0], [0.1, 0.0, 0.1, 0.1]])
    p0 = {}
    for k in (0.0, 1.0):
        settings = _smoke(distill={"critical_weight": k, "epochs": 300, "lr": 0.01})
        torch.manual_seed(0)
        net = QNetwork((1, 3), 4, conv_channels=(), kernel_sizes=(), hidden=8)
        optimizer = torch.optim.Adam(net.parameters(), lr=0.01)
        s = settings.distill_settings()
        fit(net, optimizer, [Labelled(obs, scores)], s, torch.Generator().manual_seed(0))
        with torch.no_grad():
            p0[k] = float(torch.softmax(net(torch.as_tensor(obs[:1])), dim=1)[0, 0])
    # the soft targets' p(action 0): 1 for the first label, 0.175 for the second
    assert p0[0.0] == pytest.approx((1 + 0.175) / 2, abs=0.02)
    assert p0[1.0] == pytest.approx((11 * 1 + 1.1 * 0.175) / 12.1, abs=0.02)


def test_critical_weight_is_written_only_when_set():
    from cdrloa.training.config import resolved, to_toml

    assert "critical_weight = 1.0" in to_toml(resolved(_smoke(distill={"critical_weight": 1.0})))
    assert "critical_weight" not in to_toml(resolved(_smoke()))


def test_soft_targets_weigh_near_equal_actions_alike_and_pruned_ones_not_at_all():
    p = soft_targets(np.array([[1.0, 1.0, 2.0, np.inf]]), temperature=0.1)
    assert p[0, 0] == pytest.approx(p[0, 1]) and p[0, 2] < 1e-4 and p[0, 3] == 0.0
    assert p.sum() == pytest.approx(1.0)
