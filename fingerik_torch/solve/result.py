"""The result type shared by every solver, and the helpers every solver uses to fill it in."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

from ..status import Status

__all__ = ["IKResult", "default_tolerance"]

_SHOWN_INDICES = 5
_DEFAULT_TOLERANCE = {torch.float64: 1e-9, torch.float32: 1e-6}  # metres


def default_tolerance(dtype: torch.dtype) -> float:
    """The fingertip error (metres) below which a solver calls a target SOLVED: 1 nm in float64,
    1 um in float32 and narrower types."""
    return _DEFAULT_TOLERANCE.get(dtype, 1e-6)


@dataclass
class IKResult:
    """Joint angles and per-target diagnostics for a batch of fingertip targets.

    The batch shape ``(...)`` is that of the targets without their last dimension, so a hand's
    results carry the finger dimension: ``(..., F)``.

    Attributes:
        theta: ``(..., 2)`` solved (theta1, theta2) in radians, in the targets' dtype. Never NaN:
            an unreachable target gets the solution of its nearest reachable point, a non-finite
            target zeros.
        joints: ``(..., 3)`` all three joints (theta1, theta2, theta3), eq. 4.
        error: ``(...)`` fingertip error abs(fk(theta) - target) in metres, measured against the
            target as given (so an unreachable target shows its distance to the workspace); +inf for
            a non-finite target. A diagnostic: it carries no gradient.
        iterations: ``(...)`` int32 iterations spent on each target.
        status: ``(...)`` int8 codes of ``fingerik_torch.Status``.
    """

    theta: Tensor
    joints: Tensor
    error: Tensor
    iterations: Tensor
    status: Tensor

    @property
    def shape(self) -> torch.Size:
        """The batch shape ``(...)``."""
        return self.status.shape

    @property
    def solved(self) -> Tensor:
        """Boolean ``(...)``: the target was reached within the solver's tolerance."""
        return self.status == Status.SOLVED

    @property
    def failed(self) -> Tensor:
        """Boolean ``(...)``: any status other than SOLVED."""
        return self.status != Status.SOLVED

    def success_rate(self) -> float:
        """Fraction of targets SOLVED (1.0 for an empty batch)."""
        return float(self.solved.double().mean()) if self.status.numel() else 1.0

    def counts(self) -> dict[str, int]:
        """How many targets carry each status, by name."""
        return {member.name: int((self.status == member).sum()) for member in Status}

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Every field as a detached CPU NumPy array, keyed by field name."""
        return {field.name: getattr(self, field.name).detach().cpu().numpy() for field in fields(self)}

    def raise_if_failed(self) -> IKResult:
        """Raise ``ValueError`` naming how many targets failed and the first indices; else return self."""
        failed = self.failed
        count = int(failed.sum())
        if count:
            first = [tuple(index) for index in failed.nonzero()[:_SHOWN_INDICES].tolist()]
            shown = ", ".join(str(index[0] if len(index) == 1 else index) for index in first)
            more = ", ..." if count > _SHOWN_INDICES else ""
            reasons = ", ".join(f"{name} {n}" for name, n in self.counts().items() if n and name != Status.SOLVED.name)
            raise ValueError(
                f"{count} of {failed.numel()} targets were not solved ({reasons}); first indices: {shown}{more}"
            )
        return self

    def __repr__(self) -> str:
        dtype = str(self.theta.dtype).removeprefix("torch.")
        counts = ", ".join(f"{name}={n}" for name, n in self.counts().items() if n)
        return f"IKResult(shape={tuple(self.shape)}, dtype={dtype}, {counts or 'empty'})"
