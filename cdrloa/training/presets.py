"""The named run configurations (``cdrloa train --preset NAME``): the paper's, its unguided
variants and the ones for layouts never seen in training. ``preset(name)`` builds one."""

from __future__ import annotations

from typing import Any

from .config import AGENT_DEFAULTS, ConfigError, TrainConfig

# Reset seeds of validation layouts: far above any training episode's seed (seed + episode),
# so the layouts a policy is selected on are never trained on.
VALIDATION_SEED = 1_000_000_000


def _preset(name: str, episodes: int, **kwargs: Any) -> TrainConfig:
    return TrainConfig(name=name, episodes=episodes, **kwargs)


# The paper presets train from starts perturbed within +-0.5 m, +-0.3 rad (StartNoise in
# cdrloa.training.wrappers), so the policy learns a route from around the start, not from one point;
# and they keep the best-evaluated policy: nominal success first, then success from 20 perturbed
# starts (+-0.3 m, +-0.2 rad), so a final policy that only just found the nominal route (or lost it
# late) is not the one kept.
def _paper_robustness() -> dict[str, Any]:
    return {
        "selection_seeds": list(range(20)),
        "selection_start_noise": [0.3, 0.2],
        "start_noise": [0.5, 0.3],
    }


# Exploration without the hand-coded guide (README "Training"): ez-greedy, and a count bonus
# beta / sqrt(visits) on the 1 m cell of the observed x, y (frame features 4, 5). With the
# perturbed training starts it learns the paper scenario in 4 of 5 seeds calm and disturbed
# within 300 episodes (research/unguided.py).
UNGUIDED_AGENT: dict[str, Any] = {
    **AGENT_DEFAULTS,
    "guide_fraction": 0.0,
    "explore_repeat": "zeta",
    "novelty_bonus": 10.0,
    "novelty_features": [4, 5],
}


def _unguided(name: str, episodes: int, env: dict[str, Any]) -> TrainConfig:
    return _preset(
        name, episodes, env=env, agent=dict(UNGUIDED_AGENT), guide="none", **_paper_robustness()
    )


# Not the paper: a policy for layouts it has never seen (README "Training"). The mission
# ends at the goal or at a collision; the reward is the `goal` one, a collision costing 40
# instead of 10; exploration is ez-greedy, no guide; layouts grow by a curriculum; the kept
# policy is the best on 100 validation layouts (seeds far above any training seed; the
# held-out test sets of `cdrloa validate` come from another stream altogether).
def _generalise(name: str, **sonar: Any) -> TrainConfig:
    """The `generalise` preset; ``sonar`` overrides its sonar (``sonar_range``, ``n_beams``)."""
    return _preset(
        name,
        30000,
        env={
            "scenario": "random",
            "obs_mode": "relative",
            "reward": "goal",
            "reward_weights": {"obstacles": -40.0},
            "terminate_on_goal": True,
            "terminate_on_collision": True,
            # not the paper's 30 N: capped, the policy keeps a speed at which an obstacle
            # between two beams is seen in time (README "Results", "Layouts never seen")
            "thrust_range": [-10.0, 15.0],
            **sonar,
        },
        agent={
            **AGENT_DEFAULTS,
            "reward_scale": 1.0,
            "gamma": 0.97,
            "lr": 5e-4,
            "buffer_size": 300_000,
            "batch_size": 128,
            "train_freq": 2,
            "eps_decay": 50_000,
            "eps_end": 0.02,
            "explore_repeat": "zeta",
            "guide_fraction": 0.0,
            "tau": 0.01,
        },
        guide="none",
        curriculum_episodes=2000,
        eval_every=250,
        eval_seeds=list(range(VALIDATION_SEED, VALIDATION_SEED + 100)),
        selection_seeds=list(range(VALIDATION_SEED, VALIDATION_SEED + 100)),
        success_threshold=0.9,
        reliable_window=3,
        checkpoint_every=250,
    )


# The first stage of the product's policy (policies/avoid/stage1; the second continues it as a
# symmetric network, policies/avoid/config.toml): one network that holds under actuation delay,
# sensor latency, disturbance and cluttered layouts. Not Algorithm 1 but the teacher-student method
# (cdrloa.training.student): DAgger from the privileged model-predictive controller, then PPO on
# the `goal` reward, every episode drawing its layout (certified or cluttered), its delay
# (0-0.6 s), latency (0-0.2 s) and disturbance gain (0-1.5). Kept: the best of the evaluations
# on 100 validation layouts under four conditions (calm; 0.5 s delay with gain 1; 0.1 s delay
# and latency, a Jacobi co-simulation at 0.1 s; gain 1).
AVOID_CONDITIONS = [[0.0, 0.0, 0.0], [0.5, 0.0, 1.0], [0.1, 0.1, 0.0], [0.0, 0.0, 1.0]]


def _avoid(name: str = "avoid", **budget: Any) -> TrainConfig:
    return TrainConfig(
        name=name,
        method="distill",
        env={
            "scenario": ["certified", "cluttered"],
            "obs_mode": "relative",
            "sonar_range": 5.0,
            "n_beams": 32,
            "thrust_range": [-10.0, 15.0],
            "reward": "goal",
            "reward_weights": {"obstacles": -40.0},
            "terminate_on_goal": True,
            "terminate_on_collision": True,
            "actuation_delay": [0.0, 0.6],
            "sensor_latency": [0.0, 0.2],
            "disturbance": [0.0, 1.5],
        },
        distill=budget.get("distill", {}),
        finetune=budget.get("finetune", {}),
        eval_seeds=list(range(VALIDATION_SEED, VALIDATION_SEED + budget.get("layouts", 100))),
        eval_conditions=AVOID_CONDITIONS,
        success_threshold=0.95,
    )


PRESETS = {
    "paper": lambda: _preset("paper", 300, env={"reward": "basic"}, **_paper_robustness()),
    "paper-unguided": lambda: _unguided("paper-unguided", 300, {"reward": "basic"}),
    "paper-disturbed-unguided": lambda: _unguided(
        "paper-disturbed-unguided", 1000, {"reward": "basic", "disturbance": True}
    ),
    "paper-end": lambda: _preset(
        "paper-end", 300, env={"reward": "end_enhancement"}, **_paper_robustness()
    ),
    "paper-comprehensive": lambda: _preset(
        "paper-comprehensive", 300, env={"reward": "comprehensive"}, **_paper_robustness()
    ),
    "paper-disturbed": lambda: _preset(
        "paper-disturbed",
        1000,
        env={"reward": "basic", "disturbance": True},
        **_paper_robustness(),
    ),
    "random-relative": lambda: _preset(
        "random-relative",
        1500,
        # the paper's -30 makes ploughing through an obstacle cheaper than a detour around it
        env={
            "scenario": "random",
            "obs_mode": "relative",
            "reward": "basic",
            "reward_weights": {"obstacles": -200.0},
        },
        eval_every=50,
        eval_seeds=list(range(10_000, 10_020)),
        success_threshold=0.8,
        reliable_window=3,
    ),
    "generalise": lambda: _generalise("generalise"),
    # Not the paper's sensor either: the sonar reaches 5 m instead of r_d = 3 m, on 32 beams
    # so that an obstacle is on a beam anywhere within that reach (README "Layouts never seen")
    "generalise-long-sonar": lambda: _generalise(
        "generalise-long-sonar", sonar_range=5.0, n_beams=32
    ),
    "avoid": _avoid,
    # the avoid preset in miniature, for tests and a first look (a minute or two)
    "avoid-smoke": lambda: _avoid(
        "avoid-smoke",
        distill={"iterations": 2, "first_episodes": 8, "episodes": 8, "epochs": 2, "lanes": 4},
        finetune={"updates": 4, "lanes": 8, "eval_every": 2, "value_warmup": 1},
        layouts=4,
    ),
    "smoke": lambda: _preset(
        "smoke",
        6,
        agent={**AGENT_DEFAULTS, "learning_starts": 100},
        eval_every=2,
        checkpoint_every=2,
    ),
}


# One line per preset for ``cdrloa train --help`` (tests/test_cli.py: every preset has one)
DESCRIPTIONS = {
    "paper": "the paper's calm-water run: basic reward, guided, 300 episodes",
    "paper-unguided": "as paper, exploring without the rule-based guide (ez-greedy + count bonus)",
    "paper-disturbed-unguided": "as paper-disturbed, without the guide",
    "paper-end": "as paper, with the end-enhancement reward (eq. 36)",
    "paper-comprehensive": "as paper, with the comprehensive reward (eq. 31)",
    "paper-disturbed": "as paper, with the disturbance of eq. 11, 1000 episodes",
    "random-relative": "relative observation on random layouts, 1500 episodes",
    "generalise": "layouts never seen: relative observation, curriculum, 30000 episodes",
    "generalise-long-sonar": "as generalise, with 32 sonar beams reaching 5 m",
    "avoid": "MPC-distilled, then PPO; cluttered layouts, delay and disturbance drawn",
    "avoid-smoke": "the avoid preset in miniature (a minute or two)",
    "smoke": "6 episodes, for checking a set-up",
}


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"preset = {name!r} is not one of {sorted(PRESETS)}")
    return PRESETS[name]()
