"""Several trained runs as one policy: a network whose Q-values are the mean of the members'.

The greedy action of the mean is a vote weighted by how sure each member is; members trained
from different seeds err in different layouts, so the mean errs in fewer (measured in
``research/results/generalisation/levers.md``, "A Q-value ensemble, exported"). Exported as one ONNX
graph: the members' subgraphs side by side, their outputs added and divided by their number,
so the C generator, the controller FMU and the validator take it as they take one network.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence

import torch

from ..policy.metadata import PolicyMetadata
from .errors import ExportError
from .metadata import metadata_for
from .run import TrainedRun

# what members may differ in: where they came from, not what they observe or command
PROVENANCE = ("config_sha256", "run_name", "reward")


class QMeanEnsemble(torch.nn.Module):
    """(B, frames, features) -> (B, actions): the mean of the members' Q-values."""

    def __init__(self, members: Sequence[torch.nn.Module]):
        super().__init__()
        if not members:
            raise ExportError("an ensemble needs at least one member")
        self.members = torch.nn.ModuleList(members)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        total = self.members[0](obs)
        for member in self.members[1:]:
            total = total + member(obs)
        return total / len(self.members)


def ensemble_metadata(runs: Sequence[TrainedRun]) -> PolicyMetadata:
    """The members' common contract; provenance names every member and hashes their configs.

    Raises ``ExportError`` naming each field in which a member observes or acts differently
    from the first, and a policy listed twice."""
    seen = set()
    for run in runs:
        key = run.policy_path.resolve()
        if key in seen:
            raise ExportError(f"{run.policy_path} is listed twice in the ensemble")
        seen.add(key)
    metadata = [metadata_for(run) for run in runs]
    first = metadata[0]
    for run, other in zip(runs[1:], metadata[1:], strict=True):
        diffs = [
            f"{f.name}: {getattr(first, f.name)!r} in {runs[0].path}, "
            f"{getattr(other, f.name)!r} in {run.path}"
            for f in dataclasses.fields(PolicyMetadata)
            if f.name not in PROVENANCE and getattr(first, f.name) != getattr(other, f.name)
        ]
        if diffs:
            raise ExportError(
                f"{run.path} cannot join an ensemble with {runs[0].path}: they observe or act "
                "differently (" + "; ".join(diffs) + ")"
            )
    names = ", ".join(run.label for run in runs)
    hashes = "\n".join(run.config_sha256 for run in runs)
    return dataclasses.replace(
        first,
        run_name=f"Q-mean ensemble of {len(runs)}: {names}",
        # of the members' config hashes, one per line in member order
        config_sha256=hashlib.sha256(hashes.encode()).hexdigest(),
        reward=", ".join(dict.fromkeys(m.reward for m in metadata)),
    )
