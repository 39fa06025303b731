"""A count-based exploration bonus (Strehl & Littman 2008; Bellemare et al. 2016): the learner's
reward for reaching a cell of the observation it has visited n times gains ``beta / sqrt(n)``.

Cells are a grid over chosen features of the newest frame (the paper observation's x and y:
the vessel's own position, which the policy sees anyway), so the bonus needs nothing the policy
does not observe. The counts belong to the training state: the checkpoint carries them."""

from __future__ import annotations

import math

import numpy as np
import torch


class VisitCounts:
    def __init__(self, beta: float, features: tuple[int, ...], cell: float):
        self.beta, self.features, self.cell = float(beta), tuple(features), float(cell)
        self.counts: dict[tuple[int, ...], int] = {}

    def bonus(self, obs: np.ndarray) -> float:
        """Counts the visit of ``obs``'s cell and returns its bonus."""
        frame = obs[0]
        key = tuple(math.floor(float(frame[i]) / self.cell) for i in self.features)
        n = self.counts.get(key, 0) + 1
        self.counts[key] = n
        return self.beta / math.sqrt(n)

    def state_dict(self) -> dict[str, torch.Tensor]:
        cells = np.array(list(self.counts), dtype=np.int64).reshape(-1, len(self.features))
        counts = np.array(list(self.counts.values()), dtype=np.int64)
        return {"cells": torch.from_numpy(cells), "counts": torch.from_numpy(counts)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        cells, counts = state["cells"].numpy(), state["counts"].numpy()
        if cells.shape != (len(counts), len(self.features)):
            raise ValueError(f"novelty cells {cells.shape} do not fit {len(counts)} counts")
        pairs = zip(cells.tolist(), counts.tolist(), strict=True)
        self.counts = {tuple(row): n for row, n in pairs}
