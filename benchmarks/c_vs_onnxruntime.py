"""How closely the generated C network matches onnxruntime, in ULP and relative terms, on the
committed runs' exports: the paper-mode run (research/results/reproduction/runs/basic/seed0), the
relative-mode run (research/results/generalisation/seed0) and the 12-member Q-mean ensemble the
long-sonar preset adopts (research/results/generalisation/generalise-long-sonar seeds 0-5, kept and
last policies; levers.md "A Q-value ensemble, exported").

For each export: emx-onnx-cgen's own verify result (``c/verify.txt``: the compiled C against
onnxruntime on the generator's random inputs), and the C (host build, ``CPolicy``: -O2) against
onnxruntime on closed-loop observations (the policy flying random layouts, calm and disturbed),
as the parity tests see them: the largest ULP distance over all Q-values, over the Q-values with
|Q| >= 1 (near 0 a ULP is tiny, so the count there says little), and the tests' measure
|Q_C - Q_ort| / max(1, |Q_ort|).

Writes the "Generated C against onnxruntime" section of BENCHMARKS.md. Run:
`python benchmarks/c_vs_onnxruntime.py [--episodes N] [--no-write]`.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np

import cdrloa
from cdrloa.export import export
from cdrloa.export.c_policy import CPolicy
from cdrloa.export.recording import record_episodes
from cdrloa.policy.onnx_policy import OnnxPolicy
from cdrloa.training.config import load_config

sys.path.insert(0, str(Path(__file__).parent))
from report import update_section  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
LONG_SONAR = REPO / "research/results/generalisation/generalise-long-sonar"
EXPORTS = {  # label -> (what cdrloa export gets, first seed of the random layouts)
    "paper, basic/seed0": ([REPO / "research/results/reproduction/runs/basic/seed0"], 0),
    "relative, generalisation/seed0": ([REPO / "research/results/generalisation/seed0"], 10000),
    "relative, 12-member ensemble (long sonar)": (
        [
            p
            for s in range(6)
            for p in (LONG_SONAR / f"seed{s}", LONG_SONAR / f"seed{s}" / "last_policy.pt")
        ],
        10000,
    ),
}


def ulp_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Representable float32 values between a and b (0: the same bits, or +0 / -0)."""

    def ordered(x: np.ndarray) -> np.ndarray:
        bits = np.ascontiguousarray(x, dtype=np.float32).view(np.int32).astype(np.int64)
        return np.where(bits < 0, -(bits & 0x7FFFFFFF), bits)

    return np.abs(ordered(a) - ordered(b))


def measure(label: str, members: list[Path], first_seed: int, work: Path, episodes: int) -> dict:
    result = export(members if len(members) > 1 else members[0], work / "export", fmu_versions=())
    verify = (result.c.directory / "verify.txt").read_text()
    found = re.findall(r"max ULP (\d+)", verify)
    ort = OnnxPolicy(result.onnx_path)
    run_dir = members[0] if members[0].is_dir() else members[0].parent
    observations = []
    for disturbance in (False, True):
        settings = {
            **load_config(run_dir / "config.toml").env,
            "scenario": "random",
            "disturbance": disturbance,
        }
        env = gym.make(cdrloa.ENV_ID, **settings)
        try:
            rec = record_episodes(env, ort, range(first_seed, first_seed + episodes))
        finally:
            env.close()
        observations.append(rec.all_observations())
    obs = np.concatenate(observations)
    q_ort = ort.q_values(obs)
    (work / "cpolicy").mkdir()
    c = CPolicy.build(result.c.directory, result.metadata, result.c.sources, work / "cpolicy")
    q_c = np.empty_like(q_ort)
    for i, o in enumerate(obs):
        c.evaluate(o)
        q_c[i] = c.q_values
    ulps = ulp_distance(q_c, q_ort)
    big = np.abs(q_ort) >= 1.0
    worst = int(np.argmax(ulps))
    return {
        "label": label,
        "members": len(members),
        "verify": int(found[-1]) if found else None,
        "observations": len(obs),
        "max_ulp": int(ulps.max()),
        "max_ulp_at": float(q_ort.reshape(-1)[worst]),
        "max_ulp_big": int(ulps[big].max()) if big.any() else 0,
        "median_ulp": float(np.median(ulps)),
        "identical": float(np.mean(ulps == 0)),
        "max_rel": float(np.max(np.abs(q_c - q_ort) / np.maximum(1.0, np.abs(q_ort)))),
        "max_abs_q": float(np.abs(q_ort).max()),
        "same_actions": bool(np.array_equal(q_c.argmax(axis=1), q_ort.argmax(axis=1))),
    }


def report(results: list[dict], episodes: int) -> str:
    lines = [
        "## Generated C against onnxruntime (`python benchmarks/c_vs_onnxruntime.py`)",
        "",
        "The network C that `cdrloa export` generates (emx-onnx-cgen, `c/cdrloa_qnet_<hash>.c`, "
        "built for the host with `-O2`) against onnxruntime on the same `policy.onnx`. verify: "
        "emx-onnx-cgen's own check (`c/verify.txt`, its random inputs). Closed loop: the "
        f"observations of {episodes} calm + {episodes} disturbed episodes on random layouts "
        "flown by the policy itself; ULP = representable float32 values between the two "
        "results; relative = |Q_C − Q_ort| / max(1, |Q_ort|), the measure the tests bound "
        "(1e-5).",
        "",
        "| export | members | verify: max ULP | observations | max ULP (at Q =) | max ULP, "
        "\\|Q\\| ≥ 1 | median ULP | bit-identical | max relative | max \\|Q\\| | same greedy "
        "actions |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['label']} | {r['members']} | {r['verify']} | {r['observations']:,} | "
            f"{r['max_ulp']} ({r['max_ulp_at']:.3g}) | {r['max_ulp_big']} | "
            f"{r['median_ulp']:g} | {r['identical']:.1%} | {r['max_rel']:.2g} | "
            f"{r['max_abs_q']:.3g} | {'yes' if r['same_actions'] else 'NO'} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=25, help="per setting (default 25)")
    parser.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md")
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="cdrloa-ulp-") as tmp:
        for i, (label, (members, seed)) in enumerate(EXPORTS.items()):
            work = Path(tmp) / str(i)
            work.mkdir()
            results.append(measure(label, members, seed, work, args.episodes))
            print(results[-1], flush=True)
    body = report(results, args.episodes)
    print(body)
    if not args.no_write:
        update_section("c_vs_onnxruntime", body)


if __name__ == "__main__":
    main()
