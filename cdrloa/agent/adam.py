"""Adam (Kingma & Ba) on one flat parameter tensor, written out.

Why not ``torch.optim.Adam``: for the ~22k-parameter Q-network its ``step()`` spends about as
much time in generic bookkeeping (param groups, grouping tensors by device and dtype, hooks) as
in the arithmetic. This is the same arithmetic without the bookkeeping: the update
``torch.optim.Adam(foreach=False)`` performs, operation for operation, so results are
bit-identical to it (tested); no weight decay, AMSGrad or param groups.
"""

from __future__ import annotations

import math
from typing import Any

import torch


class FlatAdam:
    """Adam without weight decay or AMSGrad for a single tensor ``param`` with ``param.grad``."""

    def __init__(
        self,
        param: torch.Tensor,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not all(0.0 <= b < 1.0 for b in betas) or len(betas) != 2:
            raise ValueError(f"betas must be two numbers in [0, 1), got {betas}")
        if not eps >= 0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        self.param = param
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.steps = 0
        self.exp_avg = torch.zeros_like(param, memory_format=torch.contiguous_format)
        self.exp_avg_sq = torch.zeros_like(self.exp_avg)
        self._denom = torch.empty_like(self.exp_avg)  # scratch, reused every step

    @torch.no_grad()
    def step(self) -> None:
        grad = self.param.grad
        if grad is None:
            raise RuntimeError("FlatAdam.step() needs param.grad; compute the gradient first")
        beta1, beta2 = self.betas
        self.steps += 1
        self.exp_avg.lerp_(grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        bias_correction1 = 1 - beta1**self.steps
        bias_correction2_sqrt = math.sqrt(1 - beta2**self.steps)
        torch.sqrt(self.exp_avg_sq, out=self._denom)
        self._denom.div_(bias_correction2_sqrt).add_(self.eps)
        self.param.addcdiv_(self.exp_avg, self._denom, value=-self.lr / bias_correction1)

    def state_dict(self) -> dict[str, Any]:
        return {
            "lr": self.lr,
            "betas": self.betas,
            "eps": self.eps,
            "steps": self.steps,
            "exp_avg": self.exp_avg.clone(),
            "exp_avg_sq": self.exp_avg_sq.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("exp_avg", "exp_avg_sq"):
            if tuple(state[name].shape) != tuple(self.param.shape):
                raise ValueError(
                    f"optimizer state {name} has shape {tuple(state[name].shape)}, the "
                    f"parameter has {tuple(self.param.shape)}"
                )
        self.lr, self.betas, self.eps = state["lr"], tuple(state["betas"]), state["eps"]
        self.steps = int(state["steps"])
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
