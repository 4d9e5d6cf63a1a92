"""The result type shared by every solver, and the helpers every solver uses to fill it in."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from .status import Status

_Result = TypeVar("_Result", bound="IKResult")

__all__ = ["IKResult", "default_tolerance"]

_SHOWN_INDICES = 5
_SHOWN_STATUSES = 8  # a result of at most this many targets lists each status in its repr
_DEFAULT_TOLERANCE = {torch.float64: 1e-9, torch.float32: 1e-6}  # metres
_ROUNDING_ULPS = 32.0  # the forward kinematics' rounding at the model's extent, with room
_UNIT_HINT_M = 1.0  # an unreachable target missed by more than this is probably not in metres
_NAMES = np.array([member.name for member in Status])


def default_tolerance(dtype: torch.dtype, extent: float | None = None) -> float:
    """The fingertip error (metres) below which a solver calls a target SOLVED: 1 nm in float64, 1 um in
    float32 and narrower types, or ``_ROUNDING_ULPS`` rounding units of the dtype at the model's ``extent``
    (the farthest a fingertip reaches from the root, metres) where that is larger: float32 targets on a
    1 m finger get 3.8 um, on a 10 m one 38 um (its coordinates round to 0.6 um)."""
    base = _DEFAULT_TOLERANCE.get(dtype, 1e-6)
    if extent is None or not math.isfinite(extent) or not dtype.is_floating_point:
        return base
    return max(base, _ROUNDING_ULPS * torch.finfo(dtype).eps * extent)


@dataclass
class IKResult:
    """Joint values and per-target diagnostics for a batch of fingertip targets.

    The batch shape ``(...)`` is that of the targets without their event dimensions: ``(..., 2)``
    targets of a ``CoupledFinger`` give ``(...)``, a ``PlanarHand``'s ``(..., F, 2)`` give ``(..., F)`` (one
    entry per finger), and the ``(..., T, 3)`` fingertips of a whole-hand model give ``(...)``.

    Attributes:
        theta: ``(..., D)`` solved independent joints in radians (D = 2, (theta1, theta2), for the
            paper's finger), in the targets' dtype, inside the joint limits. Never NaN: an
            unreachable target gets the least-squares best inside the limits (for the paper's finger
            the solution of its nearest reachable point), a non-finite target zeros (projected onto
            the limits).
        joints: ``(..., n)`` every joint, coupled ones included ((theta1, theta2, theta3), eq. 4,
            for the paper's finger).
        error: ``(...)`` the worst fingertip error in metres, abs(fk(theta) - target) over the tips
            with a non-zero weight, measured against the target as given (so an unreachable target
            shows its distance to the workspace); +inf for a non-finite target. A diagnostic: it
            carries no gradient.
        iterations: ``(...)`` int32 iterations spent on each target.
        status: ``(...)`` int8 codes of ``fingerik_torch.Status`` (``status_names()`` spells them).
        tip_error: ``(..., T)`` the error of each fingertip of a whole-hand model in metres, ignored
            tips included (+inf where a tip's target is non-finite); None for the paper's fingers,
            whose batch entries each have one tip (its error is ``error``).
    """

    theta: Tensor
    joints: Tensor
    error: Tensor
    iterations: Tensor
    status: Tensor
    tip_error: Tensor | None = field(default=None, kw_only=True)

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
        """How many targets carry each status, keyed by the status name (every status, zeros included)."""
        tally = torch.bincount(self.status.reshape(-1).to(torch.int64).cpu(), minlength=len(Status)).tolist()
        return {member.name: tally[member] for member in Status}

    def status_names(self) -> np.ndarray:
        """The status of every target by name, a NumPy string array of the batch shape."""
        return _NAMES[self.status.cpu().numpy().astype(np.intp)]

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Every field that is set as a detached CPU NumPy array, keyed by field name."""
        values = {item.name: getattr(self, item.name) for item in fields(self)}
        return {name: value.detach().cpu().numpy() for name, value in values.items() if value is not None}

    def raise_if_failed(self: _Result) -> _Result:
        """Raise ``ValueError`` naming how many targets failed, why, and the first indices; else return self."""
        failed = self.failed
        count = int(failed.sum())
        if count:
            first = [tuple(index) for index in failed.nonzero()[:_SHOWN_INDICES].tolist()]
            shown = ", ".join(str(index[0] if len(index) == 1 else index) for index in first)
            more = ", ..." if count > _SHOWN_INDICES else ""
            counts = self.counts()
            reasons = "; ".join(
                f"{member.name} {counts[member.name]}: {member.explanation}"
                for member in Status
                if member != Status.SOLVED and counts[member.name]
            )
            raise ValueError(
                f"{count} of {failed.numel()} targets were not solved ({reasons}); "
                f"first indices: {shown}{more}{self._unit_hint()}"
            )
        return self

    def _unit_hint(self) -> str:
        """A hint where an unreachable target is missed by metres: the targets are probably in millimetres."""
        missed = self.error[self.status == Status.UNREACHABLE]
        worst = float(missed.max()) if missed.numel() else 0.0
        if not worst > _UNIT_HINT_M:
            return ""
        return f". An unreachable target is {worst:.3g} m from the workspace: were the targets given in millimetres?"

    def __repr__(self) -> str:
        dtype = str(self.theta.dtype).removeprefix("torch.")
        counts = ", ".join(f"{name}={n}" for name, n in self.counts().items() if n) or "empty"
        if 0 < self.status.numel() <= _SHOWN_STATUSES:
            counts += ", status=" + str(self.status_names().tolist()).replace("'", "")
        return f"{type(self).__name__}(shape={tuple(self.shape)}, dtype={dtype}, {counts})"
