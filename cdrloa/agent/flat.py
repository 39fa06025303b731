"""A module's parameters as views into one contiguous tensor.

Why: the Q-network has 10 small parameter tensors, and on CPU every per-tensor step of an update
(the gradient norm, Adam, the target-network copy or Polyak average) pays its dispatch overhead
once per tensor, inside torch's generic per-tensor code. With the parameters stored in one flat
tensor each of those is a single operation on ~22k floats; together with ``FlatAdam`` this
raised training throughput from 1.48x to 1.65x Stable-Baselines3's
(``benchmarks/bench_train.py`` before and after; see the README).

The module keeps its ``nn.Parameter`` objects, names and shapes (``state_dict``,
``load_state_dict`` and ONNX export work as before); their storage is now shared with
``FlatParameters.flat``. Two consequences:

- ``param.grad`` stays ``None``: gradients are written into ``flat.grad`` by ``set_grad_from``
  (``torch.autograd.grad``), so nothing depends on what ``.grad`` a user left behind.
- Anything that gives a parameter storage of its own (``copy.deepcopy`` of the module,
  ``.double()``, ``load_state_dict(assign=True)``) detaches it from ``flat``; updates would then
  no longer reach the network. ``check_attached`` (called by every update) raises instead.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class FlatParameters:
    """Re-seats ``module``'s parameters as views of ``self.flat`` (a leaf ``nn.Parameter``)."""

    def __init__(self, module: nn.Module) -> None:
        self.module_name = type(module).__name__
        # (submodule, name) of every parameter, to notice when one is replaced (assign=True)
        self._slots = [
            (m, name)
            for m in module.modules()
            for name, p in m._parameters.items()
            if p is not None
        ]
        self.params = [m._parameters[name] for m, name in self._slots]
        if len({id(p) for p in self.params}) != len(self.params):
            raise ValueError(f"{self.module_name} shares parameters between layers; not supported")
        if sum(p.numel() for p in self.params) == 0:
            raise ValueError(f"{self.module_name} has no parameters to flatten")
        dtypes = {p.dtype for p in self.params}
        if len(dtypes) != 1:
            raise ValueError(f"parameters must share one dtype to be flattened, got {dtypes}")
        with torch.no_grad():
            flat = torch.cat([p.detach().reshape(-1) for p in self.params])
        offset = 0
        for p in self.params:
            n = p.numel()
            p.data = flat[offset : offset + n].view_as(p)  # same values, now shared storage
            offset += n
        self.flat = nn.Parameter(flat, requires_grad=any(p.requires_grad for p in self.params))
        self.flat.grad = torch.zeros_like(flat)
        self._offsets = [p.storage_offset() for p in self.params]

    def check_attached(self) -> None:
        """Raise if a parameter no longer lives in ``flat`` (see the module docstring)."""
        storage = self.flat.untyped_storage().data_ptr()  # may move (share_memory_) with them
        if any(
            m._parameters.get(name) is not p
            or p.untyped_storage().data_ptr() != storage
            or p.storage_offset() != offset
            for (m, name), p, offset in zip(self._slots, self.params, self._offsets, strict=True)
        ):
            raise RuntimeError(
                f"the {self.module_name}'s parameters no longer share storage with its flat "
                "parameter tensor (was the network deep-copied, pickled, converted or loaded "
                "with assign=True?), so updates would not reach it; build a new agent, or "
                "DQN.load a saved policy"
            )

    def set_grad_from(self, loss: torch.Tensor) -> None:
        """``flat.grad = d loss / d params`` (overwritten, not accumulated)."""
        self.check_attached()
        grads = torch.autograd.grad(loss, self.params)
        torch.cat([g.reshape(-1) for g in grads], out=self.flat.grad)

    @torch.no_grad()
    def clip_grad_norm_(self, max_norm: float) -> float:
        """Scale ``flat.grad`` to L2 norm <= ``max_norm`` like ``torch.nn.utils.clip_grad_norm_``
        (factor ``max_norm / (norm + 1e-6)`` where that is < 1; equal up to rounding of the
        factor) and return the norm before clipping. A non-finite norm raises
        ``FloatingPointError`` instead of spreading NaN into the network (torch would scale
        every gradient to NaN and carry on). ``max_norm = inf`` only checks finiteness."""
        grad = self.flat.grad
        norm = float(torch.linalg.vector_norm(grad))
        if not math.isfinite(norm):
            raise FloatingPointError(
                f"gradient norm of the {self.module_name} is {norm}: the loss or the network "
                "produced non-finite values (check rewards, observations and the learning rate)"
            )
        factor = max_norm / (norm + 1e-6)
        if factor < 1.0:
            grad.mul_(factor)
        return norm

    def copy_from(self, other: FlatParameters) -> None:
        """Hard target update: theta <- theta_other, one copy."""
        self.check_attached()
        with torch.no_grad():
            self.flat.copy_(other.flat)

    def lerp_towards(self, other: FlatParameters, tau: float) -> None:
        """Polyak target update: theta <- tau * theta_other + (1 - tau) * theta, one op."""
        self.check_attached()
        with torch.no_grad():
            self.flat.lerp_(other.flat, tau)
