"""The scenario sets a validation runs on: ``paper``, ``random:N[:SEED]``,
``certified:N[:SEED]``, ``cluttered:N[:SEED]``, a scenario file, or a directory of them;
``mirrored:`` before any of them reflects each scenario in its start's centre line
(``Scenario.mirrored``).

Random sets are held out from training: training draws its layouts from the env's
``np_random`` (seeded with the episode seed); here scenario ``i`` of a set comes from its own
``np.random.default_rng([SEED, HELD_OUT_TAG, i])``, a stream training never uses. One stream
per scenario makes a set seekable: ``random:N`` is the first N of ``random:M`` (N < M), any
scenario can be drawn alone by its name (``random-SEED-i``), and the workers of a distributed
validation draw their own chunks (``DrawnSet``) instead of waiting for one process to draw
them all in order.

Certified sets likewise: scenario ``i`` of ``certified:N:SEED`` is the first layout of its
stream that ``cdrloa.world.planner`` certifies solvable within an episode
(``certified_random_scenario``), named ``certified-SEED-i``; and scenario ``i`` of
``cluttered:N:SEED`` the first certified *cluttered* layout of its stream
(``certified_cluttered_scenario``: collision discs may overlap), named ``cluttered-SEED-i``.

The tuning stream ``[SEED, TUNING_TAG]`` (``tuning_scenarios``) is where the controllers'
defaults were tuned: disjoint from these held-out sets and from training's streams.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..util import checks
from .layouts import certified_cluttered_scenario, certified_random_scenario, random_scenario
from .scenario import SUFFIXES, Scenario, ScenarioError, load_scenario, paper_scenario

HELD_OUT_TAG = 0x5CE9A  # separates validation streams from every training seed
TUNING_TAG = 0x7C0A5  # the tuning stream's tag: not HELD_OUT_TAG, not a training seed stream
DEFAULT_RANDOM_SEED = 2026
MIRRORED = "mirrored:"


def parse_scenarios(spec: str, *, lazy: bool = False) -> Sequence[Scenario]:
    """``paper`` | ``random:N[:SEED]`` | ``certified:N[:SEED]`` | ``cluttered:N[:SEED]`` | a
    .toml/.json file | a
    directory of them, each optionally after ``mirrored:``. ``lazy``: a drawn set (random,
    certified) as a ``DrawnSet``, whose scenarios are drawn when read (by whoever reads them);
    otherwise a list."""
    if spec.startswith(MIRRORED):
        inner = spec[len(MIRRORED) :]
        if inner.startswith(MIRRORED):
            raise ScenarioError(f"--scenarios {spec!r}: mirrored twice is the set itself")
        scenarios = parse_scenarios(inner, lazy=lazy)
        if isinstance(scenarios, DrawnSet):
            return dataclasses.replace(scenarios, mirrored=True)
        return [s.mirrored() for s in scenarios]
    if spec == "paper":
        return [paper_scenario()]
    for kind in DRAWN_KINDS:
        if spec.startswith(f"{kind}:"):
            n, seed = _random_spec(spec)
            return DrawnSet(kind, seed, range(n)) if lazy else _draw_set(kind, seed, n)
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
        f"--scenarios {spec!r} is not 'paper', 'random:N[:SEED]', 'certified:N[:SEED]', "
        "'cluttered:N[:SEED]', a .toml/.json file or a directory of them (each optionally after "
        "'mirrored:')"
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


_DRAWERS = {
    "random": random_scenario,
    "certified": certified_random_scenario,
    "cluttered": certified_cluttered_scenario,
}
DRAWN_KINDS = tuple(_DRAWERS)


def _draw(kind: str, seed: int, index: int, mirrored: bool = False) -> Scenario:
    if kind not in _DRAWERS:
        raise ValueError(f"kind = {kind!r} must be one of {DRAWN_KINDS}")
    rng = np.random.default_rng([seed, HELD_OUT_TAG, index])
    scenario = _DRAWERS[kind](rng, name=f"{kind}-{seed}-{index}")
    return scenario.mirrored() if mirrored else scenario


# What a DrawnSet reads. A worker validating several families on one set (disturbance gains,
# delay) reads the same scenarios again; drawing one costs ~0.2 ms (certified ~0.5 ms),
# keeping it ~1 kB. Sets drawn whole (random_set, certified_set) are not cached.
@lru_cache(maxsize=20_000)
def drawn_scenario(kind: str, seed: int, index: int, mirrored: bool = False) -> Scenario:
    """Scenario ``index`` of the held-out set ``kind:N:seed`` (any N > index), or its mirror
    image."""
    return _draw(kind, seed, index, mirrored)


@dataclass(frozen=True)
class DrawnSet(Sequence):
    """Scenarios ``indices`` of the held-out set ``kind:N:seed``, drawn when read: slicing or
    repeating it (``plan``'s stochastic families) draws nothing, so it pickles as a few
    numbers and a worker draws its own chunk."""

    kind: str
    seed: int
    indices: Sequence[int]
    mirrored: bool = False

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, item):
        if isinstance(item, slice):
            return dataclasses.replace(self, indices=self.indices[item])
        return drawn_scenario(self.kind, self.seed, self.indices[item], self.mirrored)

    def __iter__(self) -> Iterator[Scenario]:
        return (drawn_scenario(self.kind, self.seed, i, self.mirrored) for i in self.indices)

    def __mul__(self, times: int) -> DrawnSet:
        if times == 1:
            return self
        return dataclasses.replace(self, indices=tuple(self.indices) * times)


def _draw_set(kind: str, seed: int, n: int) -> list[Scenario]:
    """The held-out set ``kind:n:seed`` drawn whole (not cached)."""
    return [_draw(kind, seed, i) for i in range(n)]


def random_set(n: int, seed: int = DEFAULT_RANDOM_SEED) -> list[Scenario]:
    """The held-out random layouts ``random:n:seed``."""
    return _draw_set("random", seed, n)


def certified_set(n: int, seed: int = DEFAULT_RANDOM_SEED) -> list[Scenario]:
    """The held-out certified layouts ``certified:n:seed``."""
    return _draw_set("certified", seed, n)


def tuning_scenarios(n: int, seed: int = 0) -> list[Scenario]:
    """``n`` certified scenarios of the tuning stream ``[seed, TUNING_TAG]``, disjoint from the
    held-out validation sets and from training's streams."""
    checks.count("n", n, error=ScenarioError)
    rng = np.random.default_rng([seed, TUNING_TAG])
    return [certified_random_scenario(rng, name=f"tuning-{seed}-{i}") for i in range(n)]
