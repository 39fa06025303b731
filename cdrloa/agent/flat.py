"""A module's parameters as views into one contiguous tensor.

Why: the Q-network has 10 small parameter tensors, and on CPU every per-tensor operation of a
training step (zeroing gradients, the gradient norm, Adam, the target-network copy or Polyak
average) costs its dispatch overhead ten times over. With the parameters stored in one flat
tensor, each of those is a single operation on ~22k floats (measured on the 2-core target:
~400 us of a ~1.5 ms update saved, see BENCHMARKS.md). The module itself is unchanged: its
``nn.Parameter``s keep their shapes and names (``state_dict``, ``load_state_dict``, ONNX export
work as before); they merely share storage with ``FlatParameters.flat``.

Gradients are written into ``flat.grad`` explicitly by ``set_grad_from`` (via
``torch.autograd.grad``), not accumulated by ``.backward()``, so nothing depends on whether a
user left ``param.grad`` set or ``None``.
"""

from __future__ import annotations

import torch
from torch import nn


class FlatParameters:
    """Re-seats ``module``'s parameters as views of ``self.flat`` (a leaf ``nn.Parameter``)."""

    def __init__(self, module: nn.Module) -> None:
        self.params = list(module.parameters())
        if not self.params:
            raise ValueError(f"{type(module).__name__} has no parameters to flatten")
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

    def set_grad_from(self, loss: torch.Tensor) -> None:
        """``flat.grad = d loss / d params`` (overwritten, not accumulated)."""
        grads = torch.autograd.grad(loss, self.params)
        torch.cat([g.reshape(-1) for g in grads], out=self.flat.grad)

    @torch.no_grad()
    def clip_grad_norm_(self, max_norm: float) -> float:
        """Scale ``flat.grad`` to L2 norm <= ``max_norm`` (as ``torch.nn.utils.clip_grad_norm_``:
        factor ``max_norm / (norm + 1e-6)`` when above); returns the norm before clipping."""
        grad = self.flat.grad
        norm = float(torch.linalg.vector_norm(grad))
        if norm > max_norm:
            grad.mul_(max_norm / (norm + 1e-6))
        return norm

    def copy_from(self, other: FlatParameters) -> None:
        """Hard target update: theta <- theta_other, one copy."""
        with torch.no_grad():
            self.flat.copy_(other.flat)

    def lerp_towards(self, other: FlatParameters, tau: float) -> None:
        """Polyak target update: theta <- tau * theta_other + (1 - tau) * theta, one op."""
        with torch.no_grad():
            self.flat.lerp_(other.flat, tau)
