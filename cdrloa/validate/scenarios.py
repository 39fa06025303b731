"""The scenario sets a validation runs on: ``paper``, ``random:N[:SEED]``,
``certified:N[:SEED]``, a scenario file, or a directory of them.

Random sets are held out from training: training draws its layouts from the env's
``np_random`` (seeded with the episode seed); here each set comes from
``np.random.default_rng([SEED, HELD_OUT_TAG])``, a stream training never uses.

Certified sets come from the same held-out stream through ``certified_random_scenario``: the
first N layouts of ``random:M:SEED`` (for a large enough M) that ``cdrloa.planner`` certifies
solvable within an episode, in order, named ``certified-SEED-i``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..scenario import (
    SUFFIXES,
    Scenario,
    ScenarioError,
    certified_random_scenario,
    load_scenario,
    paper_scenario,
    random_scenario,
)

HELD_OUT_TAG = 0x5CE9A  # separates validation streams from every training seed
DEFAULT_RANDOM_SEED = 2026


def parse_scenarios(spec: str) -> list[Scenario]:
    """``paper`` | ``random:N[:SEED]`` | ``certified:N[:SEED]`` | a .toml/.json file | a
    directory of them."""
    if spec == "paper":
        return [paper_scenario()]
    if spec.startswith("random:"):
        return random_set(*_random_spec(spec))
    if spec.startswith("certified:"):
        return certified_set(*_random_spec(spec))
    path = Path(spec)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in SUFFIXES)
        if not files:
            raise ScenarioError(f"{path}: no scenario files ({' or '.join(SUFFIXES)}) in it")
        return [load_scenario(p) for p in files]
    if path.suffix.lower() in SUFFIXES:
        if not path.is_file():
            raise ScenarioError(f"{path}: no such scenario file")
        return [load_scenario(path)]
    raise ScenarioError(
        f"--scenarios {spec!r} is not 'paper', 'random:N[:SEED]', 'certified:N[:SEED]', a "
        ".toml/.json file or a directory of them"
    )


def _random_spec(spec: str) -> tuple[int, int]:
    """N and SEED of ``random:N[:SEED]`` or ``certified:N[:SEED]``."""
    parts = spec.split(":")
    kind = parts[0]
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        n = int(parts[1])
        seed = int(parts[2]) if len(parts) == 3 else DEFAULT_RANDOM_SEED
    except ValueError:
        raise ScenarioError(f"--scenarios {spec!r}: expected {kind}:N or {kind}:N:SEED") from None
    if not 1 <= n <= 1_000_000 or seed < 0:
        raise ScenarioError(f"--scenarios {spec!r}: N must be in 1..1e6 and SEED >= 0")
    return n, seed


def random_set(n: int, seed: int = DEFAULT_RANDOM_SEED) -> list[Scenario]:
    rng = np.random.default_rng([seed, HELD_OUT_TAG])
    return [random_scenario(rng, name=f"random-{seed}-{i}") for i in range(n)]


def certified_set(n: int, seed: int = DEFAULT_RANDOM_SEED) -> list[Scenario]:
    """The first ``n`` certified layouts of the held-out stream ``[seed, HELD_OUT_TAG]``."""
    rng = np.random.default_rng([seed, HELD_OUT_TAG])
    return [certified_random_scenario(rng, name=f"certified-{seed}-{i}") for i in range(n)]
