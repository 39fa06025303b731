"""Training throughput, cdrloa.agent.DQN vs Stable-Baselines3 DQN, side by side in one run.

Environment steps per second *including learning* on ``cdrloa/VesselAvoid-v0`` (paper defaults),
both agents in this process on 1 torch thread, with the same

- network: SB3 gets our ``QNetwork`` (normalisation, two temporal convs, hidden layer) as its
  features extractor and ``net_arch=[]``, so its Q-network is that extractor + ``Linear(128, 4)``:
  exactly the layers of our ``QNetwork(dueling=False)``, same parameter count;
- algorithm: plain DQN (no Double DQN, no dueling, 1-step targets), Huber loss, gradient norm
  clipped at 10, Adam with lr 5e-4 (ours: ``FlatAdam``, the update of
  ``torch.optim.Adam(foreach=False)`` on one flat tensor; SB3: ``torch.optim.Adam``), gamma
  0.99, batch 64, 1 update per env step, hard target copy every 50 steps/updates,
  learning_starts 500, buffer 50 000, epsilon fixed at 0.05 (the late-training regime: a greedy
  forward pass on 95 % of the steps).

Each repeat builds fresh agents, warms them up (learning_starts plus some updates, untimed) and
times ``--steps`` further env steps per agent, the agents taking turns of ``--chunk`` steps so
that load from other processes hits them alike; the headline is the median per-repeat ratio.
Also times our default algorithm (Double DQN + dueling + 3-step returns) for context and splits
our time into env.step, learning updates and the rest. Target: ours >= 1.5x SB3.
Run: `python benchmarks/bench_train.py` (`--steps`, `--repeats`, `--chunk`, `--no-write`).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch
from stable_baselines3 import DQN as SB3DQN
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

import cdrloa
from cdrloa.agent import DQN, DQNConfig, QNetwork, configure_torch_threads

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

# Shared hyperparameters; each agent's own spelling is derived from these.
COMMON = dict(
    lr=5e-4,
    gamma=0.99,
    batch_size=64,
    buffer_size=50_000,
    learning_starts=500,
    target_update_interval=50,
    epsilon=0.05,
    max_grad_norm=10.0,
    train_freq=1,
)
NET = dict(conv_channels=(32, 64), kernel_sizes=(2, 2), hidden=128)


def ours_config(matched: bool) -> DQNConfig:
    """``matched``: SB3's algorithm; otherwise our default extras (Double, dueling, 3-step)."""
    c = COMMON
    extras = dict(double_dqn=False, dueling=False, n_step=1) if matched else {}
    return DQNConfig(
        lr=c["lr"],
        gamma=c["gamma"],
        batch_size=c["batch_size"],
        buffer_size=c["buffer_size"],
        learning_starts=c["learning_starts"],
        train_freq=c["train_freq"],
        gradient_steps=1,
        target_update="hard",
        target_update_interval=c["target_update_interval"],
        eps_start=c["epsilon"],
        eps_end=c["epsilon"],
        huber=True,
        max_grad_norm=c["max_grad_norm"],
        **NET,
        **extras,
    )


class QNetworkFeatures(BaseFeaturesExtractor):
    """Our QNetwork without its output layer: (B, 4, 9) -> normalise -> convs -> (B, 128)."""

    def __init__(self, observation_space: gym.spaces.Box, obs_scale=None) -> None:
        super().__init__(observation_space, features_dim=NET["hidden"])
        self.net = QNetwork(observation_space.shape, 1, obs_scale=obs_scale, dueling=False, **NET)
        self.net.q = nn.Identity()  # SB3 adds the Linear(128, n_actions) head itself

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


def make_sb3(env: gym.Env) -> SB3DQN:
    c = COMMON
    scale = env.unwrapped.observation_scale
    return SB3DQN(
        "MlpPolicy",
        env,
        learning_rate=c["lr"],
        gamma=c["gamma"],
        batch_size=c["batch_size"],
        buffer_size=c["buffer_size"],
        learning_starts=c["learning_starts"],
        train_freq=c["train_freq"],
        gradient_steps=1,
        tau=1.0,
        # SB3 counts its target interval in env steps, we count updates
        target_update_interval=c["target_update_interval"] * c["train_freq"],
        exploration_initial_eps=c["epsilon"],
        exploration_final_eps=c["epsilon"],
        max_grad_norm=c["max_grad_norm"],
        n_steps=1,
        device="cpu",
        seed=0,
        verbose=0,
        policy_kwargs=dict(
            net_arch=[],
            features_extractor_class=QNetworkFeatures,
            features_extractor_kwargs=dict(obs_scale=scale),
        ),
    )


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


class TimedDQN(DQN):
    """Our DQN, also accumulating the wall time of its learning updates (for the breakdown)."""

    train_seconds = 0.0

    def _train_step(self) -> float:
        start = time.perf_counter()
        loss = super()._train_step()
        self.train_seconds += time.perf_counter() - start
        return loss


class StepTimer(gym.Wrapper):
    """Accumulates the wall time spent in env.step (for our time breakdown)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seconds = 0.0

    def step(self, action):
        start = time.perf_counter()
        out = self.env.step(action)
        self.seconds += time.perf_counter() - start
        return out


class OursRunner:
    """``advance(n)``: ``DQN.learn`` for whole episodes until ``n`` more env steps are done."""

    def __init__(self, matched: bool) -> None:
        self.env = StepTimer(gym.make(cdrloa.ENV_ID))
        self.agent = TimedDQN.from_env(self.env, ours_config(matched))

    def advance(self, n: int) -> int:
        first = self.agent.num_timesteps
        self.agent.learn(self.env, 10**9, callback=lambda st: st.total_timesteps < first + n)
        return self.agent.num_timesteps - first

    def breakdown(self) -> tuple[float, float]:
        """Seconds in env.step and in learning updates so far; ``reset_breakdown`` zeroes them."""
        return self.env.seconds, self.agent.train_seconds

    def reset_breakdown(self) -> None:
        self.env.seconds = self.agent.train_seconds = 0.0

    def close(self) -> None:
        self.env.close()


class SB3Runner:
    """``advance(n)``: SB3 ``DQN.learn(n)``, continuing the same run (and episode)."""

    def __init__(self) -> None:
        self.env = gym.make(cdrloa.ENV_ID)
        self.model = make_sb3(self.env)

    def advance(self, n: int) -> int:
        first = self.model.num_timesteps
        self.model.learn(n, reset_num_timesteps=first == 0)
        return self.model.num_timesteps - first

    def close(self) -> None:
        self.env.close()


def run_repeat(warmup: int, steps: int, chunk: int) -> dict[str, dict[str, float]]:
    """Fresh agents, an untimed warm-up each, then ``steps`` timed env steps per agent, taken in
    ``chunk``-step turns (ours, SB3, ours default, ours, ...) so that load from other processes
    hits all of them alike."""
    runners = {"ours": OursRunner(True), "sb3": SB3Runner(), "ours_default": OursRunner(False)}
    for runner in runners.values():
        runner.advance(warmup)
        if isinstance(runner, OursRunner):
            runner.reset_breakdown()
    done = dict.fromkeys(runners, 0)
    wall, cpu = dict.fromkeys(runners, 0.0), dict.fromkeys(runners, 0.0)
    while min(done.values()) < steps:
        for name, runner in runners.items():
            if done[name] >= steps:
                continue
            start, cpu_start = time.perf_counter(), time.process_time()
            done[name] += runner.advance(min(chunk, steps - done[name]))
            wall[name] += time.perf_counter() - start
            cpu[name] += time.process_time() - cpu_start
    result = {}
    for name, runner in runners.items():
        result[name] = dict(sps=done[name] / wall[name], cpu_sps=done[name] / cpu[name])
        if isinstance(runner, OursRunner):
            env_s, learn_s = runner.breakdown()
            result[name].update(env=env_s / wall[name], learn=learn_s / wall[name])
        runner.close()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5_000, help="timed env steps per run")
    parser.add_argument("--warmup", type=int, default=800, help="untimed env steps per run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--chunk", type=int, default=500, help="env steps per interleaved turn")
    parser.add_argument("--train-freq", type=int, default=1, help="env steps per update, both")
    parser.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = parser.parse_args()
    COMMON["train_freq"] = args.train_freq
    if args.warmup <= COMMON["learning_starts"]:
        parser.error(f"--warmup must exceed learning_starts = {COMMON['learning_starts']}")
    configure_torch_threads(1)

    probe = gym.make(cdrloa.ENV_ID)
    p_ours = n_params(DQN.from_env(probe, ours_config(True)).q_net)
    p_default = n_params(DQN.from_env(probe, ours_config(False)).q_net)
    p_sb3 = n_params(make_sb3(probe).q_net)
    probe.close()

    runs = {"ours": [], "sb3": [], "ours_default": []}
    for r in range(args.repeats):
        for name, result in run_repeat(args.warmup, args.steps, args.chunk).items():
            runs[name].append(result)
        line = ", ".join(f"{k} {v[-1]['sps']:.0f}" for k, v in runs.items())
        print(f"repeat {r + 1}/{args.repeats}: steps/s {line}", flush=True)

    def median(name: str, key: str = "sps") -> float:
        return statistics.median(run[key] for run in runs[name])

    def best(name: str) -> float:
        return max(run["sps"] for run in runs[name])

    # ours and SB3 of one repeat ran in alternating turns, so their ratio is a paired measurement
    ratios = [o["sps"] / b["sps"] for o, b in zip(runs["ours"], runs["sb3"], strict=True)]

    rows = [
        ("cdrloa DQN, matched (plain DQN, 1-step)", "ours", p_ours),
        ("SB3 DQN, same network via features extractor", "sb3", p_sb3),
        ("cdrloa DQN, default extras (Double + dueling + 3-step)", "ours_default", p_default),
    ]
    lines = [
        "## Training throughput, one update every "
        f"{args.train_freq} env step{'s' if args.train_freq > 1 else ''} "
        f"(`python benchmarks/bench_train.py --train-freq {args.train_freq}`)",
        "",
        f"Env steps/s including learning on `{cdrloa.ENV_ID}`, {args.steps} timed steps per run "
        f"after {args.warmup} untimed (learning_starts {COMMON['learning_starts']}), "
        f"{args.repeats} repeats with fresh agents, the agents taking turns of {args.chunk} "
        "steps within a repeat; one process, 1 torch thread. Both agents: "
        f"batch 64, 1 update per {args.train_freq} env step(s), hard target copy every 50 "
        "updates, buffer 50 000, Adam "
        "lr 5e-4, Huber loss, grad-norm clip 10, epsilon fixed at 0.05. SB3 gets our "
        "`QNetwork` layers as its features extractor (`net_arch=[]`), so both Q-networks have "
        "the same layers. Target: ours ≥ 1.5× SB3 (matched algorithm)."
        f" Load average at the end of the run: {os.getloadavg()[0]:.1f} (other processes "
        "share the cores, so absolute numbers vary; the ratio is the result).",
        "",
        "| agent | Q-net params | median steps/s | best steps/s | median ms/step "
        "| median steps per CPU-s |",
        "|---|---|---|---|---|---|",
    ]
    for label, name, params in rows:
        lines.append(
            f"| {label} | {params:,} | {median(name):.0f} | {best(name):.0f} "
            f"| {1e3 / median(name):.2f} | {median(name, 'cpu_sps'):.0f} |"
        )
    lines += [
        "",
        f"Ours / SB3 (matched): **{statistics.median(ratios):.2f}×** (median over repeats; "
        f"range {min(ratios):.2f}–{max(ratios):.2f}×), "
        f"{median('ours', 'cpu_sps') / median('sb3', 'cpu_sps'):.2f}× in process CPU time "
        "(less sensitive to other load on the machine).",
        "",
        "Where our time goes (median share of the timed run): "
        + "; ".join(
            f"{label}: env.step {median(name, 'env'):.0%}, learning updates "
            f"{median(name, 'learn'):.0%}, acting + replay + loop "
            f"{1 - median(name, 'env') - median(name, 'learn'):.0%}"
            for label, name in (("matched", "ours"), ("default", "ours_default"))
        )
        + ".",
    ]
    report = "\n".join(lines)
    print(report)
    if not args.no_write:
        section = "bench_train" if args.train_freq == 1 else f"bench_train_freq{args.train_freq}"
        update_section(section, report)


if __name__ == "__main__":
    main()
