"""Exported-policy cost, measured side by side in one run, for a committed policy:

1. torch eager (the training code's network, one thread, inference mode);
2. onnxruntime on the exported ``policy.onnx`` (``cdrloa.policy.onnx_policy.OnnxPolicy``: tuned
   session, IOBinding at batch 1);
3. the generated C on the host, timed in C (``benchmarks/c/bench_policy.c``);
4. a ``Controller.fmu`` control step through ``cdrloa.fmi.fmu`` (set sensors, doStep, get commands).

Single-observation latency p50/p99 (Q-values + greedy action) and batch-1000 throughput, over
observations recorded from closed-loop rollouts. Targets: onnxruntime >= 5x faster than torch
eager, the C >= 2x faster than onnxruntime at batch 1, the FMU's step <= 2x the bare C step.
Run: `python benchmarks/bench_policy.py`.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import cdrloa  # noqa: F401  (registers the environment)
from cdrloa.export import export
from cdrloa.export.recording import record_episodes
from cdrloa.export.run import load_run
from cdrloa.fmi.builder import find_compiler
from cdrloa.fmi.fmu import FMU
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.util.threads import configure_torch_threads

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
IMPLEMENTATIONS = (
    ("torch eager", "torch"),
    ("onnxruntime (tuned, IOBinding)", "ort"),
    ("generated C, -O2 (as the kit and the FMU build it), timed in C", "c_o2"),
    ("generated C, -O3 -march=native (a host build), timed in C", "c"),
    ("C runtime step, -O3 -march=native, timed in C", "c_step"),
    ("Controller.fmu set + doStep + get", "fmu"),
)
HOST_FLAGS = ("-O3", "-march=native")  # what a host deployment would compile with; ORT uses AVX too
RUNS = {
    "paper": REPO / "research" / "results" / "reproduction" / "runs" / "basic-disturbed" / "seed0",
    "relative": REPO / "research" / "results" / "generalisation" / "seed0",
}


def percentiles(ns: list[float]) -> tuple[float, float]:
    return float(np.percentile(ns, 50)), float(np.percentile(ns, 99))


def time_calls(fn, items, repeats: int) -> tuple[float, float]:
    ns = []
    for _ in range(repeats):
        for item in items:
            t0 = time.perf_counter_ns()
            fn(item)
            ns.append(time.perf_counter_ns() - t0)
    return percentiles(ns)


def time_torch(net, obs: np.ndarray, repeats: int) -> tuple[float, float]:
    def greedy(o):
        return int(net(torch.from_numpy(o[None])).argmax(dim=1))

    with torch.inference_mode():
        return time_calls(greedy, obs, repeats)


def time_batch(fn, batch: np.ndarray, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn(batch)
        best = min(best, time.perf_counter_ns() - t0)
    return best


def time_c(c_dir: Path, sources, obs, sensors, repeats: int, tmp: Path, flags=("-O2",)):
    binary = tmp / f"bench_policy{''.join(flags)}"
    cmd = [
        find_compiler(),
        "-std=c99",
        *flags,
        "-Wall",
        "-Wextra",
        "-Werror",
        f"-I{c_dir}",
        str(REPO / "benchmarks" / "c" / "bench_policy.c"),
        *(str(c_dir / s) for s in sources),
        "-o",
        str(binary),
        "-lm",
    ]
    subprocess.run(cmd, check=True)
    obs.astype(np.float32).tofile(tmp / "obs.bin")
    sensors.astype(np.float64).tofile(tmp / "sensors.bin")
    out = subprocess.run(
        [str(binary), str(tmp / "obs.bin"), str(tmp / "sensors.bin"), str(repeats)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    fields = {line.split()[0]: line.split()[1:] for line in out.splitlines()}
    return {
        "evaluate": (float(fields["evaluate"][1]), float(fields["evaluate"][3])),
        "step": (float(fields["step"][1]), float(fields["step"][3])),
        "batch_ns": float(fields["batch"][2]),
    }


def time_fmu(fmu_path: Path, sensor_names, sensors: np.ndarray, repeats: int):
    with FMU(fmu_path, instance_name="bench") as fmu:
        inputs, outputs = fmu.port(sensor_names), fmu.port(("tau_u", "tau_r", "action"))
        period = fmu.step_size
        ns = []
        for _ in range(repeats):
            fmu.reset()
            for k, row in enumerate(sensors):
                if k % 50 == 0:
                    fmu.reset()
                t0 = time.perf_counter_ns()
                inputs.values[:] = row
                fmu.set(inputs)
                fmu.do_step(period)
                fmu.get(outputs)
                ns.append(time.perf_counter_ns() - t0)
    return percentiles(ns)


def measure(mode: str, episodes: int, repeats: int, tmp: Path) -> dict:
    result = export(RUNS[mode], tmp / mode, fmu_versions=(2,))
    policy = OnnxPolicy(result.onnx_path)
    env = gym.make("cdrloa/VesselAvoid-v0", scenario="random", obs_mode=mode, disturbance=True)
    recording = record_episodes(env, policy, range(episodes))
    env.close()
    obs, sensors = recording.all_observations(), np.concatenate(recording.sensors)
    net = load_run(RUNS[mode]).agent.q_net.eval()
    batch = np.ascontiguousarray(np.resize(obs, (1000, *obs.shape[1:])))
    with torch.inference_mode():
        torch_batch = time_batch(lambda b: net(torch.from_numpy(b)).argmax(dim=1), batch, repeats)
    c_dir, sources = result.c.directory, result.c.sources
    c_o2 = time_c(c_dir, sources, obs, sensors, repeats, tmp / mode)
    c = time_c(c_dir, sources, obs, sensors, repeats, tmp / mode, HOST_FLAGS)
    return {
        "observations": len(obs),
        "torch": time_torch(net, obs, repeats),
        "ort": time_calls(policy, obs, repeats),
        "c_o2": c_o2["evaluate"],
        "c_step_o2": c_o2["step"],
        "c": c["evaluate"],
        "c_step": c["step"],
        "fmu": time_fmu(result.fmus[2], result.metadata.sensors, sensors, repeats),
        "batch": {
            "torch": torch_batch,
            "ort": time_batch(policy.predict, batch, repeats),
            "c": c["batch_ns"],
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=40, help="recorded episodes per mode")
    parser.add_argument("--repeats", type=int, default=5, help="passes over the observations")
    args = parser.parse_args()
    configure_torch_threads(1)
    with tempfile.TemporaryDirectory(prefix="cdrloa-bench-policy-") as tmp:
        results = {mode: measure(mode, args.episodes, args.repeats, Path(tmp)) for mode in RUNS}

    rows, ratios = [], []
    for mode, r in results.items():
        shape = "4×9" if mode == "paper" else "4×24"
        for name, key in IMPLEMENTATIONS:
            p50, p99 = r[key]
            rows.append(f"| {mode} ({shape}) | {name} | {p50 / 1e3:.2f} | {p99 / 1e3:.2f} |")
        b = r["batch"]
        ratios.append(
            f"| {mode} | {r['torch'][0] / r['ort'][0]:.1f}× | {r['ort'][0] / r['c_o2'][0]:.1f}× / "
            f"{r['ort'][0] / r['c'][0]:.1f}× | {r['fmu'][0] / r['c_step_o2'][0]:.2f}× | "
            f"{1000 / b['torch'] * 1e9 / 1e3:.0f}k / {1000 / b['ort'] * 1e9 / 1e3:.0f}k / "
            f"{1000 / b['c'] * 1e9 / 1e3:.0f}k |"
        )
    n_obs = sum(r["observations"] for r in results.values())
    body = "\n".join(
        [
            "## Exported policy (`python benchmarks/bench_policy.py`)",
            "",
            f"Committed policies (`basic-disturbed/seed0`, paper mode; `generalisation/seed0`, "
            f"relative mode) exported with `cdrloa export`; {n_obs} observations recorded from "
            f"{args.episodes} closed-loop episodes per mode (random scenarios, disturbance on), "
            f"{args.repeats} passes. Latency = Q-values + greedy action for one observation.",
            "",
            "| policy | implementation | p50 µs | p99 µs |",
            "|---|---|---|---|",
            *rows,
            "",
            "Ratios at p50 (targets: ORT ≥ 5× faster than torch, C ≥ 2× faster than ORT, FMU "
            "step ≤ 2× the bare C step; ORT / C for the -O2 and the host build, FMU vs the -O2 "
            "step it is built with) and batch-1000 throughput in observations/s (torch / ORT / "
            "C host build):",
            "",
            "| policy | torch / ORT | ORT / C (-O2 / host) | FMU step / C step "
            "| batch 1000 (obs/s) |",
            "|---|---|---|---|---|",
            *ratios,
            "",
            "The FMU row is timed from Python through `cdrloa.fmi.fmu` ports (ctypes calls "
            "included), the C rows inside C.",
        ]
    )
    print(body)
    update_section("bench_policy", body)


if __name__ == "__main__":
    main()
