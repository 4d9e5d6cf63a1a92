"""Batched damped least squares (Levenberg-Marquardt) on the analytic Jacobian, for any finger.

Each target runs its own Levenberg-Marquardt iteration on the fingertip residual r = fk(theta) - p:

    step = -(J^T J + mu s I)^-1 J^T r,    s = trace(J^T J) / 2,

solved in closed form (2 x 2), then projected onto the joint limits. A step that lowers the
fingertip error is accepted and mu shrinks; otherwise it is rejected and mu grows (per target,
``torch.where`` under ``torch.no_grad()``, theseus style). Targets that reach the tolerance, or whose
projected step falls below ``step_tolerance`` (a local minimum of the error, e.g. the nearest
reachable point of an unreachable target), are frozen; the loop ends when none is left or at
``max_iterations``.

Any finger with ``finger(theta)`` -> (..., 2), ``finger.jacobian(theta)`` -> (..., 2, 2),
``finger.joints(theta)``, ``finger.limits`` (2, 2) or (F, 2, 2) (+-inf where none), ``event_shape`` and
``check_targets`` works: ``CoupledFinger``, ``Hand``, learnable fingers, ``load_urdf`` fingers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor

from ..status import Status
from .implicit import attach_implicit_gradient, needs_gradient
from .result import IKResult, default_tolerance

__all__ = ["DLSSettings", "default_initial", "solve_dls"]

_INTERFACE = ("forward", "jacobian", "joints", "limits", "event_shape", "check_targets")


@dataclass(frozen=True)
class DLSSettings:
    """Settings of ``solve_dls``; ``DLSSettings.of(**options)`` rejects unknown keys.

    Attributes:
        damping: initial mu, relative to the mean diagonal of J^T J.
        damping_increase: factor on mu after a rejected step (> 1).
        damping_decrease: factor on mu after an accepted step (in (0, 1]).
        damping_min, damping_max: bounds of mu.
        max_iterations: iteration cap (0 returns the projected initial guess).
        tolerance: fingertip error in metres below which a target is SOLVED (None: 1e-9 in float64,
            1e-6 in float32).
        step_tolerance: a projected step shorter than this (radians) ends a target's iteration.
    """

    damping: float = 1e-3
    damping_increase: float = 10.0
    damping_decrease: float = 0.1
    damping_min: float = 1e-12
    damping_max: float = 1e8
    max_iterations: int = 100
    tolerance: float | None = None
    step_tolerance: float = 1e-13

    def __post_init__(self) -> None:
        if not 0.0 < self.damping_min <= self.damping <= self.damping_max:
            raise ValueError(
                f"DLSSettings needs 0 < damping_min <= damping <= damping_max, got "
                f"{self.damping_min}, {self.damping}, {self.damping_max}"
            )
        if not self.damping_increase > 1.0:
            raise ValueError(f"DLSSettings.damping_increase must be > 1, got {self.damping_increase}")
        if not 0.0 < self.damping_decrease <= 1.0:
            raise ValueError(f"DLSSettings.damping_decrease must be in (0, 1], got {self.damping_decrease}")
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 0):
            raise ValueError(f"DLSSettings.max_iterations must be an int >= 0, got {self.max_iterations!r}")
        if self.tolerance is not None and not self.tolerance > 0.0:
            raise ValueError(f"DLSSettings.tolerance must be > 0 metres (or None), got {self.tolerance}")
        if not self.step_tolerance >= 0.0:
            raise ValueError(f"DLSSettings.step_tolerance must be >= 0, got {self.step_tolerance}")

    @classmethod
    def of(cls, settings: DLSSettings | None = None, **options: Any) -> DLSSettings:
        """``settings`` (default: the defaults) with ``options`` replaced; unknown keys raise ``TypeError``."""
        names = [field.name for field in fields(cls)]
        unknown = sorted(set(options) - set(names))
        if unknown:
            raise TypeError(f"unknown solve_dls option(s) {unknown}; valid options: {names}")
        return replace(settings or cls(), **options)


def _limits(finger: Any, like: Tensor) -> tuple[Tensor, Tensor]:
    limits = finger.limits.to(like.dtype)  # (*fingers, 2 joints, lo/hi)
    return limits[..., 0], limits[..., 1]


def _project(theta: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    return torch.minimum(torch.maximum(theta, lower), upper)


def default_initial(finger: Any, targets: Tensor) -> Tensor:
    """A posture ``(..., 2)`` that points the fingertip along each target's direction.

    theta2 is the middle of its limits where they are finite, else theta2* / 2 where the finger
    knows theta2*, else pi / 4; theta1 turns the tip of (0, theta2) onto the target's ray.
    """
    lower, upper = _limits(finger, targets)
    if hasattr(finger, "theta2_singular"):
        bend = 0.5 * finger.theta2_singular.to(targets.dtype)
    else:
        bend = torch.full_like(lower[..., 1], 0.25 * math.pi)
    bounded = lower[..., 1].isfinite() & upper[..., 1].isfinite()
    theta2 = torch.where(bounded, 0.5 * (lower[..., 1] + upper[..., 1]), bend).expand(targets.shape[:-1])
    bent = torch.stack((torch.zeros_like(theta2), theta2), dim=-1)
    tip = finger(bent)
    turn = torch.atan2(targets[..., 1], targets[..., 0]) - torch.atan2(tip[..., 1], tip[..., 0])
    theta1 = torch.atan2(torch.sin(turn), torch.cos(turn))  # wrapped to [-pi, pi]
    return _project(torch.stack((theta1, theta2), dim=-1), lower, upper)


def _damped_step(jacobian: Tensor, residual: Tensor, damping: Tensor) -> Tensor:
    """``-(J^T J + mu s I)^-1 J^T r`` ``(..., 2)`` in closed form, s = trace(J^T J) / 2 + eps."""
    j00, j01, j10, j11 = jacobian.flatten(-2).unbind(-1)
    r0, r1 = residual.unbind(-1)
    a, b, c = j00 * j00 + j10 * j10, j00 * j01 + j10 * j11, j01 * j01 + j11 * j11  # J^T J
    g0, g1 = j00 * r0 + j10 * r1, j01 * r0 + j11 * r1  # J^T r
    shift = damping * (0.5 * (a + c) + torch.finfo(a.dtype).eps)
    a, c = a + shift, c + shift
    determinant = a * c - b * b  # > 0
    return torch.stack((b * g1 - c * g0, b * g0 - a * g1), dim=-1) / determinant[..., None]


def _error(finger: Any, theta: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
    residual = finger(theta) - goal
    return residual, torch.linalg.vector_norm(residual, dim=-1)


def solve_dls(
    finger: Any,
    targets: Tensor,
    *,
    initial: Tensor | None = None,
    strict: bool = False,
    settings: DLSSettings | None = None,
    **options: Any,
) -> IKResult:
    """Batched Levenberg-Marquardt inverse kinematics for any finger (see the module docstring).

    Args:
        finger: a ``CoupledFinger``, ``Hand``, learnable or URDF-loaded finger.
        targets: ``(..., *finger.event_shape)`` fingertip positions (x, y) in metres.
        initial: ``(..., *finger.event_shape)`` starting joints (default ``default_initial``),
            projected onto the joint limits.
        strict: raise ``ValueError`` if any target is not SOLVED.
        settings: a ``DLSSettings``; ``options`` override its fields by name (``damping``,
            ``max_iterations``, ``tolerance``, ...). Unknown names raise ``TypeError``.

    Returns:
        ``IKResult``: SOLVED where the fingertip error <= tolerance; INVALID (theta = 0) for non-finite
        targets; UNREACHABLE where ``finger.is_reachable`` (if the finger has one) says so, or where the
        iteration stopped at a local minimum of the error above the tolerance (the nearest point it
        can reach within the joint limits); NOT_CONVERGED at ``max_iterations``. ``iterations``
        counts each target's iterations until it was frozen. With targets or finger parameters that
        require grad, theta carries the implicit gradient (``fingerik_torch.solve.implicit``).
    """
    missing = [name for name in _INTERFACE if not hasattr(finger, name)]
    if missing:
        raise TypeError(f"solve_dls needs a finger with {list(_INTERFACE)}; {type(finger).__name__} lacks {missing}")
    settings = DLSSettings.of(settings, **options)
    targets = finger.check_targets(targets)
    tolerance = default_tolerance(targets.dtype) if settings.tolerance is None else settings.tolerance
    if initial is not None:
        if not isinstance(initial, Tensor) or initial.shape != targets.shape or initial.device != targets.device:
            got = (tuple(initial.shape), str(initial.device)) if isinstance(initial, Tensor) else type(initial).__name__
            raise ValueError(
                f"initial must be a tensor of the targets' shape {tuple(targets.shape)} on {targets.device} "
                f"= (theta1, theta2), got {got}"
            )
        initial = initial.to(targets.dtype)
    with torch.no_grad():
        theta, error, iterations, stalled, valid = _iterate(finger, targets.detach(), initial, settings, tolerance)
        solved = error <= tolerance
        unreachable = stalled
        if hasattr(finger, "is_reachable"):
            unreachable = unreachable | ~finger.is_reachable(targets.detach())
        status = torch.full_like(iterations, Status.NOT_CONVERGED, dtype=torch.int8)
        status.masked_fill_(unreachable, Status.UNREACHABLE)
        status.masked_fill_(solved, Status.SOLVED)
        status.masked_fill_(~valid, Status.INVALID)
        error.masked_fill_(~valid, math.inf)
    if needs_gradient(finger, targets):
        theta = attach_implicit_gradient(finger, theta, targets, status)
    result = IKResult(theta=theta, joints=finger.joints(theta), error=error, iterations=iterations, status=status)
    return result.raise_if_failed() if strict else result


def _iterate(
    finger: Any, targets: Tensor, initial: Tensor | None, settings: DLSSettings, tolerance: float
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The Levenberg-Marquardt loop; returns theta, error, iterations, stalled and the finite mask."""
    valid = targets.isfinite().all(-1)
    goal = torch.where(valid[..., None], targets, 0.0)
    lower, upper = _limits(finger, targets)
    theta = default_initial(finger, goal) if initial is None else _project(initial.detach(), lower, upper)
    theta = torch.where(valid[..., None], theta.nan_to_num(0.0, 0.0, 0.0), 0.0)
    residual, error = _error(finger, theta, goal)
    jacobian = finger.jacobian(theta)
    damping = torch.full_like(error, settings.damping)
    iterations = torch.zeros(error.shape, dtype=torch.int32, device=error.device)
    stalled = torch.zeros_like(valid)
    active = valid & (error > tolerance)
    for _ in range(settings.max_iterations):
        if not bool(active.any()):
            break
        candidate = _project(theta + _damped_step(jacobian, residual, damping), lower, upper)
        candidate_residual, candidate_error = _error(finger, candidate, goal)
        accept = active & (candidate_error < error)
        moved = torch.linalg.vector_norm(candidate - theta, dim=-1)
        stalled |= active & (moved <= settings.step_tolerance)
        theta = torch.where(accept[..., None], candidate, theta)
        residual = torch.where(accept[..., None], candidate_residual, residual)
        error = torch.where(accept, candidate_error, error)
        jacobian = torch.where(accept[..., None, None], finger.jacobian(candidate), jacobian)
        damping = torch.where(
            accept,
            (damping * settings.damping_decrease).clamp_min(settings.damping_min),
            torch.where(active, (damping * settings.damping_increase).clamp_max(settings.damping_max), damping),
        )
        iterations += active.to(torch.int32)
        active &= (error > tolerance) & ~stalled
    return theta, error, iterations, stalled & (error > tolerance), valid
