"""What the generalisation preset trains with: potential-based progress shaping, missions that end
at the goal, ez-greedy exploration, and keeping the best policy by a validation set."""

from __future__ import annotations

import csv
import json
import math
import tomllib

import gymnasium as gym
import numpy as np
import pytest

import cdrloa
from cdrloa.agent import DQN
from cdrloa.agent.dqn import DQNConfig
from cdrloa.control.rule_based import RuleBasedController
from cdrloa.cosim.trace import EpisodeTrace
from cdrloa.env.reward import make_reward, proximity
from cdrloa.training.config import ConfigError, resolved, to_toml
from cdrloa.training.presets import preset
from cdrloa.training.train import train
from cdrloa.validate.metrics import episode_metrics
from cdrloa.world.scenario import Scenario

pytestmark = pytest.mark.usefixtures("library_fmu")

GOAL_ENV = dict(
    scenario="random",
    obs_mode="relative",
    reward="goal",
    terminate_on_goal=True,
    terminate_on_collision=True,
)


def episode_terms(env, seed, gamma, actions):
    """Sums of every reward term over one episode discounted by ``gamma``, the distance and
    clearance at the start and at the end, and whether the episode terminated; ``actions`` is
    a cycle of actions or "rule" (the rule-based controller)."""
    obs, _ = env.reset(seed=seed)
    rule = RuleBasedController.from_env(env)
    start = env.unwrapped._distance, env.unwrapped._clearance
    sums, g = {}, 1.0
    for t in range(env.unwrapped.max_steps):
        action = rule.predict(obs) if actions == "rule" else actions[t % len(actions)]
        obs, _, terminated, truncated, info = env.step(action)
        for k, v in info["reward_terms"].items():
            sums[k] = sums.get(k, 0.0) + g * v
        g *= gamma
        if terminated or truncated:
            end = info["distance_to_goal"], info["min_clearance"]
            return sums, start, end, terminated
    raise AssertionError("the episode did not end")


@pytest.mark.parametrize("actions", ["rule", [0, 1]])
@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_shaping_terms_telescope(actions, gamma):
    """Potential-based: discounted by gamma_s, the shaping terms of any episode sum to the
    potential at the start minus gamma_s^T times the potential at the end, whatever was done
    in between, so they cannot change which policy is best (for a learner with gamma_s)."""
    env = gym.make(cdrloa.ENV_ID, **GOAL_ENV, shaping_gamma=gamma)
    ended = 0
    for seed in range(4):
        sums, (d0, c0), (d_end, c_end), terminated = episode_terms(env, seed, gamma, actions)
        steps = env.unwrapped._steps
        assert sums["progress"] == pytest.approx(d0 - gamma**steps * d_end, rel=1e-9)
        p0, p_end = proximity(c0), proximity(c_end)
        assert sums["clearance"] == pytest.approx(p0 - gamma**steps * p_end, abs=1e-9)
        ended += terminated
    env.close()
    assert ended >= 1


def test_goal_reward_terms_and_checks():
    reward = make_reward("goal", shaping_gamma=0.5)
    names = ("distance", "obstacles", "end", "drift", "goal", "time", "progress", "clearance")
    assert reward.term_names == names
    terms = reward.terms(2.0, False, True, 1.0, 0.0, clearance=0.75, previous=(3.0, 3.0))
    assert terms["goal"] == 1.0 and terms["time"] == 1.0
    assert terms["progress"] == 3.0 - 0.5 * 2.0
    assert terms["clearance"] == 0.0 - 0.5 * 0.5  # closing in from clear water to 0.75 m
    assert proximity(-0.2) == 1.0 and proximity(5.0) == 0.0
    assert make_reward("basic").term_names == ("distance", "obstacles", "end", "drift")
    with pytest.raises(ValueError, match="needs the previous distance"):
        reward.terms(2.0, False, False, 1.0, 0.0)
    for bad in (1.5, -0.1, True, "0.9"):
        with pytest.raises(ValueError, match="shaping_gamma"):
            make_reward("goal", shaping_gamma=bad)


def test_a_resolved_config_writes_every_setting_out():
    """Every setting is in config.toml, at its default too (None: the env's own default)."""
    data = tomllib.loads(to_toml(resolved(preset("smoke"))))
    assert data["selection_seeds"] == [] and data["start_noise"] == [0.0, 0.0]
    assert data["curriculum_episodes"] == 0 and data["verification_starts"] == 0
    assert "shaping_gamma" not in data["env"] and data["agent"]["mirror_augment"] is False
    # written only when set, so the configs (and digests) of runs from before it stay the same
    assert "mirror_symmetric" not in data["agent"]
    for name in ("generalise", "avoid"):
        symmetric = preset(name).replace(agent={**preset(name).agent, "mirror_symmetric": True})
        assert tomllib.loads(to_toml(resolved(symmetric)))["agent"]["mirror_symmetric"] is True
    assert tomllib.loads(to_toml(resolved(preset("paper"))))["selection_seeds"] == list(range(20))


def test_ez_greedy_holds_exploratory_actions():
    env = gym.make(cdrloa.ENV_ID)
    config = DQNConfig(eps_start=1.0, eps_end=1.0, explore_repeat="zeta", repeat_max=20)
    agent = DQN.from_env(env, config)
    obs, _ = env.reset(seed=0)
    actions = [agent._act(obs, 1.0) for _ in range(2000)]
    runs = np.diff(np.flatnonzero(np.diff(actions) != 0))
    plain = DQN.from_env(env, DQNConfig(eps_start=1.0, eps_end=1.0))
    flat = [plain._act(obs, 1.0) for _ in range(2000)]
    plain_runs = np.diff(np.flatnonzero(np.diff(flat) != 0))
    # uniform one-step actions change 3 times in 4 (mean run 4/3); ez-greedy holds them
    assert np.mean(plain_runs) < 1.6 < 2.5 < np.mean(runs)
    # segments of one step are uniform one-step exploration again
    one = DQN.from_env(
        env, DQNConfig(eps_start=1.0, eps_end=1.0, explore_repeat="zeta", repeat_max=1)
    )
    ones = [one._act(obs, 1.0) for _ in range(2000)]
    assert np.mean(np.diff(np.flatnonzero(np.diff(ones) != 0))) < 1.6
    env.close()
    with pytest.raises(ValueError, match="explore_repeat"):
        DQNConfig(explore_repeat="sometimes")
    with pytest.raises(ValueError, match="repeat_exponent"):
        DQNConfig(repeat_exponent=1.0)


def sonar_readings(env_settings: dict, scenario: Scenario) -> np.ndarray:
    """The normalised beam ranges of the first observation, beam 0 dead astern."""
    env = gym.make(cdrloa.ENV_ID, **{**env_settings, "scenario": scenario})
    obs, _ = env.reset(seed=0)
    features = env.unwrapped.observation_config.features
    env.close()
    return np.array([obs[0, j] for j, name in enumerate(features) if name.startswith("sonar_")])


def test_the_long_sonar_preset_is_generalise_with_a_longer_finer_sonar():
    """Only the sonar differs: 32 beams reaching 5 m, where the paper's 3 m sees nothing; and
    fine enough that a disc between two of the 16 beams is still on one."""
    base, long = resolved(preset("generalise")), resolved(preset("generalise-long-sonar"))
    assert {**long.env, "sonar_range": 3.0, "n_beams": 16} == base.env
    assert long.replace(name="generalise", env=base.env) == base

    def obstacle_at(distance, bearing):
        return Scenario(
            "one",
            start=(0.0, 0.0, 0.0),
            goal=(20.0, 0.0),
            obstacles=((distance * math.cos(bearing), distance * math.sin(bearing), 0.8),),
        )

    ahead = obstacle_at(5.0, 0.0)  # its surface 4.2 m dead ahead
    assert np.all(sonar_readings(base.env, ahead) == 1.0)
    readings = sonar_readings(long.env, ahead)
    assert len(readings) == 32 and readings[16] == pytest.approx(4.2 / 5.0)
    between = obstacle_at(4.5, math.radians(11.25))  # halfway between the 16 beams' 0 and 22.5°
    assert np.all(sonar_readings({**long.env, "n_beams": 16}, between) == 1.0)
    assert sonar_readings(long.env, between)[17] == pytest.approx(3.7 / 5.0)


SMALL = preset("generalise").replace(
    episodes=8,
    eval_every=2,
    checkpoint_every=4,
    eval_seeds=[1_000_000_000, 1_000_000_001],
    selection_seeds=[1_000_000_000, 1_000_000_001],
    agent={**preset("generalise").agent, "learning_starts": 50, "eps_decay": 200},
)


def read(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_selection_keeps_the_best_evaluated_policy_and_resumes_to_the_same(tmp_path):
    run = train(SMALL, tmp_path / "a", progress=False).run_dir
    evaluations = read(run / "evaluations.csv")
    assert "selection_success_rate" in evaluations[0]
    scores = [
        (float(r["selection_success_rate"]), float(r["selection_mean_return"])) for r in evaluations
    ]
    best = int(evaluations[scores.index(max(scores))]["episode"])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["selected_episode"] == best
    assert (run / "policy.pt").read_bytes() == (run / "best_policy.pt").read_bytes()
    assert (run / "last_policy.pt").is_file()
    metrics = read(run / "metrics.csv")
    assert {"term_goal", "term_progress"} <= set(metrics[0])
    # interrupted after the checkpoint at episode 4, then resumed: the same files
    half = tmp_path / "b"
    train(SMALL.replace(episodes=4), half, progress=False)
    train(SMALL, half, resume=True, progress=False)
    for name in ("metrics.csv", "evaluations.csv"):
        assert read(half / name) == read(run / name)
    assert (half / "policy.pt").read_bytes() == (run / "policy.pt").read_bytes()


def test_a_best_policy_newer_than_the_checkpoint_is_not_kept(tmp_path):
    """Killed after an evaluation saved a better policy but before its checkpoint: the resumed
    run keeps the best policy of the evaluations the checkpoint covers."""
    half = tmp_path / "run"
    train(SMALL.replace(episodes=4), half, progress=False)
    at_checkpoint = (half / "best_policy.pt").read_bytes()
    assert DQN.load_checkpoint(half / "checkpoint.pt").attachments == {"best_policy": at_checkpoint}
    (half / "best_policy.pt").write_bytes(b"written by an evaluation after the checkpoint")
    train(SMALL.replace(episodes=4), half, resume=True, progress=False)
    assert (half / "policy.pt").read_bytes() == at_checkpoint


def test_selection_on_perturbed_starts_of_the_paper_scenario(tmp_path):
    config = preset("smoke").replace(
        episodes=4,
        eval_every=2,
        checkpoint_every=2,
        selection_seeds=[0, 1, 2],
        selection_start_noise=[0.3, 0.2],
    )
    run = train(config, tmp_path / "p", progress=False).run_dir
    assert len(read(run / "evaluations.csv")) == 2
    assert json.loads((run / "summary.json").read_text())["selected_episode"] in (2, 4)
    with pytest.raises(ConfigError, match="fixed scenario"):
        train(SMALL.replace(selection_start_noise=[0.3, 0.0]), tmp_path / "r", progress=False)


def test_training_starts_are_perturbed_by_the_episode_seed_and_nothing_else_is(tmp_path):
    from cdrloa.training.wrappers import StartNoise
    from cdrloa.world.scenario import paper_scenario

    paper = paper_scenario()
    env = StartNoise(gym.make(cdrloa.ENV_ID), paper, 0.5, 0.3)
    starts = []
    for seed in (0, 1, 0):
        env.reset(seed=seed)
        starts.append(env.unwrapped.scenario.start)
    assert starts[0] == starts[2] != starts[1]  # the reset seed decides, so resume repeats it
    for start in starts:
        offsets = np.subtract(start, paper.start)
        assert np.all(np.abs(offsets) <= [0.5, 0.5, 0.3]) and np.any(offsets != 0)
    assert env.unwrapped.scenario.obstacles == paper.obstacles
    env.reset(seed=0, options={"scenario": "paper"})  # an explicit scenario wins
    assert env.unwrapped.scenario.start == paper.start
    env.close()

    config = preset("smoke").replace(episodes=4, eval_every=2, start_noise=[0.5, 0.3])
    run = train(config, tmp_path / "p", progress=False).run_dir
    assert tomllib.loads((run / "config.toml").read_text())["start_noise"] == [0.5, 0.3]
    assert len(read(run / "metrics.csv")) == 4 and len(read(run / "evaluations.csv")) == 2
    with pytest.raises(ConfigError, match="start_noise perturbs the start of a fixed scenario"):
        train(SMALL.replace(start_noise=[0.3, 0.0]), tmp_path / "r", progress=False)


def test_a_run_whose_kept_policy_is_not_robust_trains_on_until_the_limit(tmp_path):
    """The SMALL runs never succeed, so the kept policy never reaches the target: the run
    trains its extra episodes; continued with the extension from a run that ended at the
    budget, it is that same run (the training before the budget's end does not depend on it);
    a reused run with another extension is continued, not reused."""
    from cdrloa.training.train import train_or_reuse

    extended = SMALL.replace(episodes=4, selection_target=1.0, extra_episodes=4)
    run = train(extended, tmp_path / "a", progress=False).run_dir
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["episodes"], summary["episodes_trained"]) == (4, 8)
    assert [int(r["episode"]) for r in read(run / "evaluations.csv")] == [2, 4, 6, 8]
    assert tomllib.loads((run / "config.toml").read_text())["extra_episodes"] == 4

    budget_only = train(SMALL.replace(episodes=4), tmp_path / "b", progress=False).run_dir
    assert json.loads((budget_only / "summary.json").read_text())["episodes_trained"] == 4
    train_or_reuse(extended, budget_only)  # another extension: continued from its checkpoint
    for name in ("metrics.csv", "evaluations.csv"):
        assert read(budget_only / name) == read(run / name)
    assert (budget_only / "policy.pt").read_bytes() == (run / "policy.pt").read_bytes()
    mtime = (run / "summary.json").stat().st_mtime_ns
    train_or_reuse(extended, run)  # the same extension: reused as it is
    assert (run / "summary.json").stat().st_mtime_ns == mtime


def test_a_robust_kept_policy_ends_the_run_at_the_budget(tmp_path, monkeypatch):
    from cdrloa.training.selection import PolicySelector

    monkeypatch.setattr(PolicySelector, "robust", lambda self: True)
    config = SMALL.replace(episodes=4, selection_target=1.0, extra_episodes=4)
    run = train(config, tmp_path / "a", progress=False).run_dir
    assert json.loads((run / "summary.json").read_text())["episodes_trained"] == 4
    train(config, run, resume=True, progress=False)  # ended: nothing more to train
    assert len(read(run / "metrics.csv")) == 4


VERIFIED = preset("smoke").replace(
    selection_seeds=[0, 1, 2], selection_start_noise=[0.3, 0.2], verification_starts=2
)


class IdlePolicy:
    """Always the first action, in the agent's place: a policy whose episodes fail, so the
    selection scores it 0 and only the evaluation row decides whether it is verified."""

    saved = 0

    def predict(self, obs):
        return 0

    def save(self, path):
        self.saved += 1
        path.write_bytes(b"kept")


@pytest.mark.parametrize(
    "kept, success, verified",
    [
        ([], 1.0, True),  # succeeds, and scores as well as the (no) kept policy
        ([], 0.0, False),  # its evaluation failed
        # succeeds, but its 0 of 3 selection starts score below the kept policy's 1 of 2
        (
            [
                {
                    "episode": 2,
                    "success_rate": 1.0,
                    "robust_success_rate": 0.5,
                    "robust_mean_return": 0.0,
                }
            ],
            1.0,
            False,
        ),
    ],
)
def test_a_policy_is_verified_when_it_could_be_kept(tmp_path, kept, success, verified):
    from cdrloa.training.selection import PolicySelector

    selector = PolicySelector(VERIFIED, tmp_path, kept)
    selection = {sc.start for sc in selector._scenarios}
    assert len(selection | {sc.start for sc in selector._verification}) == 5  # streams apart
    env, policy = gym.make(cdrloa.ENV_ID), IdlePolicy()
    row = selector.evaluate(policy, env, {"episode": 4, "success_rate": success}, [])
    env.close()
    assert row["selection_success_rate"] == 0.0
    assert row["robust_starts"] == (5 if verified else 3)
    assert row["robust_success_rate"] == 0.0
    # kept when it beats the kept policy on (evaluation, robust success, robust return)
    assert (selector.best_episode == 4) is (not kept) and policy.saved == (not kept)


def test_verified_selection_resumes_to_the_same_run(tmp_path):
    config = VERIFIED.replace(episodes=4, eval_every=2, checkpoint_every=2)
    run = train(config, tmp_path / "a", progress=False).run_dir
    rows = read(run / "evaluations.csv")
    assert [int(r["robust_starts"]) for r in rows] == [3, 3]  # the smoke runs never succeed
    summary = json.loads((run / "summary.json").read_text())
    assert summary["selected_robust_starts"] == 3 and summary["selected_robust_success_rate"] == 0
    half = tmp_path / "b"
    train(config.replace(episodes=2), half, progress=False)
    train(config, half, resume=True, progress=False)
    assert read(half / "evaluations.csv") == rows
    assert json.loads((half / "summary.json").read_text())["selected_robust_starts"] == 3


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"extra_episodes": 4}, "set both"),
        ({"extra_episodes": 4, "selection_target": 1.0}, "set both"),  # no selection seeds
        ({"extra_episodes": -1}, "extra_episodes"),
        ({"selection_target": 1.5}, "selection_target"),
        ({"selection_target": True}, "selection_target"),
        ({"verification_starts": -1}, "verification_starts = -1 must be"),
        ({"verification_starts": True}, "verification_starts = True must be"),
        ({"verification_starts": 3}, "needs selection_seeds"),  # smoke selects on none
        ({"verification_starts": 3, "selection_seeds": [0]}, "selection_start_noise"),
    ],
)
def test_extension_config_errors(changes, match):
    with pytest.raises(ConfigError, match=match):
        preset("smoke").replace(**changes)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"start_noise": [0.3, -0.1]}, "start_noise"),
        ({"start_noise": "0.3"}, "start_noise"),
        ({"selection_seeds": [-1]}, "selection_seeds"),
        ({"selection_seeds": "0"}, "selection_seeds"),
        ({"selection_start_noise": [0.3]}, "selection_start_noise"),
        ({"selection_start_noise": [0.3, math.inf]}, "selection_start_noise"),
    ],
)
def test_selection_config_errors(changes, match):
    with pytest.raises(ConfigError, match=match):
        preset("smoke").replace(**changes)


def test_until_goal_judges_the_mission_up_to_the_goal():
    n = 6
    reached = np.array([0, 0, 1, 1, 0, 0, 0], bool)
    collided = np.array([0, 0, 0, 0, 0, 1, 0], bool)
    states = np.zeros((n + 1, 6))
    states[:, 0] = np.arange(n + 1)
    trace = EpisodeTrace(
        states,
        np.zeros(n, int),
        np.zeros((n, 2)),
        collided,
        reached,
        np.ones(n + 1),
        np.arange(n + 1.0)[::-1],
    )
    whole = episode_metrics(trace, "s", 0.5)
    mission = episode_metrics(trace, "s", 0.5, until_goal=True)
    assert whole.collision and not whole.success
    assert mission.success and not mission.collision
    assert mission.steps == 2 and mission.path_length == 2.0 and mission.time_to_goal == 1.0
    never = EpisodeTrace(
        states,
        np.zeros(n, int),
        np.zeros((n, 2)),
        collided,
        np.zeros(n + 1, bool),
        np.ones(n + 1),
        np.ones(n + 1),
    )
    assert episode_metrics(never, "s", 0.5, until_goal=True).collision


def test_novelty_bonus_counts_cells_and_resumes_with_its_counts(tmp_path):
    agent_cfg = {**preset("smoke").agent, "novelty_bonus": 2.0, "novelty_features": [4, 5]}
    config = preset("smoke").replace(episodes=4, eval_every=2, checkpoint_every=2, agent=agent_cfg)
    straight = train(config, tmp_path / "a", progress=False).run_dir
    half = tmp_path / "b"
    train(config.replace(episodes=2), half, progress=False)
    resumed = DQN.load_checkpoint(half / "checkpoint.pt")
    assert resumed.novelty is not None and sum(resumed.novelty.counts.values()) == 100
    train(config, half, resume=True, progress=False)
    assert read(half / "metrics.csv") == read(straight / "metrics.csv")
    plain = train(
        preset("smoke").replace(episodes=4, eval_every=2, checkpoint_every=2),
        tmp_path / "c",
        progress=False,
    ).run_dir
    # the bonus is the learner's only: the logged returns are the env's, the learning differs
    losses = [r["mean_loss"] for r in read(straight / "metrics.csv")]
    assert losses != [r["mean_loss"] for r in read(plain / "metrics.csv")]
    with pytest.raises(ConfigError, match="novelty_features"):
        preset("smoke").replace(agent={**preset("smoke").agent, "novelty_bonus": 1.0})
    env = gym.make(cdrloa.ENV_ID)
    with pytest.raises(ValueError, match="index past the 9 features"):
        DQN.from_env(env, DQNConfig(novelty_bonus=1.0, novelty_features=(4, 9)))
    env.close()


def test_visit_counts_bonus_decays_with_visits():
    from cdrloa.agent.novelty import VisitCounts

    counts = VisitCounts(4.0, (0, 1), 1.0)
    obs = np.array([[0.5, 0.5, 9.0]])
    assert [counts.bonus(obs) for _ in range(4)] == [
        4.0,
        4.0 / math.sqrt(2),
        4.0 / math.sqrt(3),
        2.0,
    ]
    assert counts.bonus(np.array([[-0.5, 0.5, 0.0]])) == 4.0  # another cell (floor, not trunc)
    again = VisitCounts(4.0, (0, 1), 1.0)
    again.load_state_dict(counts.state_dict())
    assert again.counts == counts.counts
