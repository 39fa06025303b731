"""Torch thread count on this machine: 1 vs 2 intra-op threads for the agent's operations.

Times, per thread count, in a fresh process each: a batch-1 greedy action, one training update
(default ``DQNConfig``: Double DQN, dueling, 3-step, batch 64) and one 50-step training episode;
then the episode time with two such processes running side by side (two training seeds on a
2-core machine). Medians of 5 repeats. Backs the default of ``configure_torch_threads``.
Run: `python research/torch_threads.py`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402


def measure(threads: int) -> dict[str, float]:
    import gymnasium as gym

    import cdrloa
    from cdrloa.agent import DQN, DQNConfig, configure_torch_threads

    configure_torch_threads(threads)
    env = gym.make(cdrloa.ENV_ID)
    agent = DQN.from_env(env, DQNConfig(learning_starts=200))
    agent.learn(env, 8)  # past learning_starts, so updates happen
    obs, _ = env.reset(seed=0)

    def median_seconds(fn, n: int) -> float:
        times = []
        for _ in range(5):
            start = time.perf_counter()
            for _ in range(n):
                fn()
            times.append((time.perf_counter() - start) / n)
        return statistics.median(times)

    return {
        "act_us": 1e6 * median_seconds(lambda: agent.predict(obs), 2000),
        "update_ms": 1e3 * median_seconds(agent._train_step, 500),
        "episode_ms": 1e3 * median_seconds(lambda: agent.learn(env, 1), 10),
    }


def run_children(threads: int, count: int) -> list[dict[str, float]]:
    """``count`` measuring processes started together."""
    cmd = [sys.executable, __file__, "--child", str(threads)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(count)]
    outs = [p.communicate()[0] for p in procs]
    if any(p.returncode for p in procs):
        raise RuntimeError(f"a measuring process failed: {outs}")
    return [json.loads(o.strip().splitlines()[-1]) for o in outs]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--no-write", action="store_true", help="do not update research/RESULTS.md")
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.child)))
        return

    alone = {t: run_children(t, 1)[0] for t in (1, 2)}
    paired = {t: run_children(t, 2) for t in (1, 2)}
    lines = [
        "## Torch threads per process (`python research/torch_threads.py`)",
        "",
        "Default `DQNConfig` (Double DQN, dueling, 3-step, batch 64), medians of 5 repeats, one "
        "fresh process per measurement.",
        "",
        "| operation | 1 thread | 2 threads |",
        "|---|---|---|",
        f"| act, batch 1 | {alone[1]['act_us']:.0f} µs | {alone[2]['act_us']:.0f} µs |",
        f"| training update | {alone[1]['update_ms']:.2f} ms | {alone[2]['update_ms']:.2f} ms |",
        f"| one 50-step training episode | {alone[1]['episode_ms']:.0f} ms "
        f"| {alone[2]['episode_ms']:.0f} ms |",
        "| same, two processes side by side | "
        + " | ".join(
            " / ".join(f"{r['episode_ms']:.0f}" for r in paired[t]) + " ms" for t in (1, 2)
        )
        + " |",
    ]
    report = "\n".join(lines)
    print(report)
    if not args.no_write:
        update_section("torch_threads", report)


if __name__ == "__main__":
    main()
