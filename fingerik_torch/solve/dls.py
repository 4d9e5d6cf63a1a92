"""Batched damped least squares (Levenberg-Marquardt) for any finger, hand or kinematic model.

``solve_dls(model, targets)`` serves two kinds of model:

* the paper's planar fingers (``CoupledFinger``, ``PlanarHand``, learnable or ``load_urdf`` fingers: any
  ``protocol.PlanarClosedForm``, ``protocol.has_closed_forms``; targets ``(..., 2)`` or ``(..., F, 2)``):
  each target runs its own Levenberg-Marquardt iteration on the fingertip residual r = fk(theta) - p,

      step = -(J^T J + mu s I)^-1 J^T r,    s = trace(J^T J) / 2,

  solved in closed form (2 x 2), then projected onto the joint limits. A step that lowers the
  fingertip error is accepted and mu shrinks; otherwise it is rejected and mu grows (per target,
  ``torch.where``, theseus style). Targets that reach the tolerance, or whose projected step falls
  below ``step_tolerance`` (a local minimum of the error, e.g. the nearest reachable point of an
  unreachable target), are frozen; the loop ends when none is left or at ``max_iterations``.
* any other ``KinematicModel`` (``load_hand``, ``CoupledFinger.to_tree()``: ``dof``,
  ``tip_names``, ``limits`` ``(D, 2)``, ``model(q)`` -> ``(..., T, d)``, ``model.jacobian(q)``; targets
  ``(..., T, d)``): the same iteration on the weighted residual of every tip at once, bounded, finger
  by finger (``fingerik_torch.solve.lm``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import Tensor

from .. import kinematics
from ..finger import PlanarFingers
from ..result import IKResult, default_tolerance
from ..status import Status
from ..tree.protocol import KinematicModel, PlanarClosedForm, has_closed_forms
from ..workspace.constants import FingerConstants
from .dls_settings import DLSSettings
from .implicit import attach_implicit_gradient, needs_gradient
from .lm import DEFAULT_CHUNK_SIZE, IMPROVEMENT, limits_in
from .lm_few import solve_model
from .scalar import SCALAR_MAX_TARGETS, PlanarFloats, solve_planar_floats, tensor_of
from .structure import random_inside

__all__ = ["SINGLE_THREAD_MAX", "DLSSettings", "default_initial", "solve_dls"]

SINGLE_THREAD_MAX = 1 << 14
"""A CPU call that iterates at most about this many targets at once (a whole-hand model: its working set,
``chunk_size``, whatever the batch) runs on one torch thread, the caller's setting restored after it: its small
elementwise kernels gain nothing from a second thread and lose several times over on a loaded machine."""


def solve_dls(
    model: KinematicModel,
    targets: Tensor,
    *,
    weights: Tensor | None = None,
    initial: Tensor | None = None,
    restarts: int | None = None,
    strict: bool = False,
    settings: DLSSettings | None = None,
    **options: Any,
) -> IKResult:
    """Batched Levenberg-Marquardt inverse kinematics for any finger or whole-hand model (module docstring).

    Args:
        model: a ``KinematicModel``: a ``CoupledFinger``, ``PlanarHand``, learnable or URDF-loaded finger (a
            ``PlanarClosedForm``; targets ``(..., 2)``, ``(..., F, 2)``), or a whole-hand model such as
            ``load_hand(...)`` (targets ``(..., T, d)``).
        targets: fingertip positions in metres.
        weights: whole-hand models only: ``(T,)`` or ``(..., T)`` per-tip weights >= 0 of the
            residual (default 1); a tip of weight 0 is ignored (its target may then be NaN).
        initial: starting joints, ``(..., 2)`` / ``(..., F, 2)`` for a finger or ``(..., D)`` for a
            model (default ``default_initial``: for a model, the middle of each joint's limits),
            projected onto the joint limits; a row with a non-finite entry gets the default.
        restarts: starts per target at most (>= 1; None: ``settings.restarts``, 32). After the first,
            the targets (whole-hand: the fingers) left unsolved, and not proven unreachable, restart
            from joints drawn uniformly inside the limits (``seed``), each keeping its best: SOLVED
            first, then the lowest residual; ``restart_patience`` ends a finger's restarts early.
            ``iterations`` sums all starts.
        strict: raise ``ValueError`` if any target is not SOLVED.
        settings: a ``DLSSettings``; ``options`` override its fields by name (``damping``,
            ``max_iterations``, ``tolerance``, ``seed``, ...). Unknown names raise ``TypeError``.

    Returns:
        ``IKResult``: SOLVED where the fingertip error (whole-hand: the worst tip of non-zero weight)
        <= tolerance; INVALID (theta = 0 projected onto the limits) for non-finite targets;
        UNREACHABLE where it is proven: outside the finger's workspace by ``is_reachable`` (the
        closed form of the paper's finger), or, for a whole-hand model, a tip's target farther from
        its chain's first moving joint than the chain's greatest reach (``structure.reach_bounds``);
        LOCAL_MINIMUM where the iteration stopped at a least-squares minimum above the tolerance
        without such a proof (the best found inside the limits); NOT_CONVERGED at ``max_iterations``. Every
        returned joint lies inside its limits. With targets or model parameters that require grad,
        theta carries the implicit gradient (``fingerik_torch.solve.implicit``; first-order reverse
        mode only).
    """
    settings = DLSSettings.of(settings, **options)
    threads = torch.get_num_threads()
    planar = has_closed_forms(model)
    few = threads > 1 and isinstance(targets, Tensor) and targets.device.type == "cpu"
    if few and _working_set(targets, planar, settings) <= SINGLE_THREAD_MAX:
        torch.set_num_threads(1)
        try:
            result = _solve(model, planar, targets, weights, initial, restarts, settings)
        finally:
            torch.set_num_threads(threads)
    else:
        result = _solve(model, planar, targets, weights, initial, restarts, settings)
    return result.raise_if_failed() if strict else result


def _working_set(targets: Tensor, planar: bool, settings: DLSSettings) -> int:
    """The number of targets iterated at once, about: a finger's batch (..., 2), a whole-hand batch (..., T, d) up
    to ``chunk_size`` (its working set, whatever the batch size)."""
    working = targets.numel() // max(1, math.prod(targets.shape[-2:]))
    return working if planar else min(working, settings.chunk_size or DEFAULT_CHUNK_SIZE["cpu"])


def _solve(
    model: KinematicModel,
    planar: bool,
    targets: Tensor,
    weights: Tensor | None,
    initial: Tensor | None,
    restarts: int | None,
    settings: DLSSettings,
) -> IKResult:
    """``solve_dls`` without the thread choice and ``strict``; ``planar``: the model is a ``PlanarClosedForm``."""
    if restarts is None:
        restarts = settings.restarts
    if not (isinstance(restarts, int) and not isinstance(restarts, bool) and restarts >= 1):
        raise ValueError(f"restarts must be an int >= 1, got {restarts!r}")
    if not planar:
        result = solve_model(model, targets, weights, initial, restarts, settings)
    else:
        if weights is not None:
            raise ValueError(
                f"weights apply to whole-hand models (targets (..., T, d)); each fingertip of a {type(model).__name__} "
                "is a target of its own: leave a finger out by not solving it"
            )
        result = _solve_planar(cast(PlanarClosedForm, model), targets, initial, restarts, settings)
    return result


def _tolerance(settings: DLSSettings, dtype: torch.dtype | None, extent: float | None) -> float:
    if settings.tolerance is not None:
        return settings.tolerance
    return default_tolerance(dtype or torch.float64, extent)


def _planar_extent(finger: PlanarClosedForm) -> float | None:
    """The farthest the finger's tip reaches from its base (r_max), for the default tolerance."""
    if isinstance(finger, PlanarFingers):
        return float(FingerConstants.of(finger.lengths, finger.coupling).r_max.max())
    reach = getattr(finger, "reach", None)
    return float(reach[1].detach().max()) if isinstance(reach, tuple) else None


# the paper's planar fingers -----------------------------------------------------------------------
def _limits(finger: PlanarClosedForm, like: Tensor) -> tuple[Tensor, Tensor]:
    limits = limits_in(finger.limits, like.dtype).reshape(*finger.event_shape, 2)  # (*fingers, 2, lo/hi), inwards
    return limits[..., 0], limits[..., 1]


def _project(theta: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    return torch.minimum(torch.maximum(theta, lower), upper)


def default_initial(finger: PlanarClosedForm, targets: Tensor) -> Tensor:
    """A posture ``(..., 2)`` that points the fingertip along each target's direction.

    theta2 is the middle of its limits where they are finite, else theta2* / 2 where the finger
    knows theta2*, else pi / 4; theta1 turns the tip of (0, theta2) onto the target's ray.
    """
    lower, upper = _limits(finger, targets)
    if isinstance(finger, PlanarFingers):
        bend = 0.5 * FingerConstants.of(finger.lengths, finger.coupling).theta2_singular.to(targets.dtype)
    elif hasattr(finger, "theta2_singular"):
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


_PlanarKinematics = Callable[[Tensor], tuple[Tensor, Tensor]]
"""theta ``(..., 2)`` -> the tip ``(..., 2)`` and M = R^T J ``(..., 2, 2)`` (``_planar_kinematics``)."""


def _damped_step(
    matrix: Tensor, residual: Tensor, damping: Tensor, turn: Tensor, bounds: tuple[Tensor, Tensor, Tensor] | None
) -> Tensor:
    """``-(J^T J + mu s I)^-1 J^T r`` ``(..., 2)`` in closed form from M = R^T J (``_planar_kinematics``)
    and ``turn`` = R, s = trace(J^T J) / 2 + eps. With ``bounds`` (theta, lower, upper), a joint at a limit
    whose descent leads outward is held and the other takes its own damped step (the active set)."""
    normal = matrix.mT @ matrix  # J^T J = M^T M
    gradient = ((residual @ turn)[..., None, :] @ matrix)[..., 0, :]  # J^T r = M^T (R^T r)
    g0, g1 = gradient.neg().unbind(-1)
    a, b, c = normal[..., 0, 0], normal[..., 0, 1], normal[..., 1, 1]
    shift = damping * (0.5 * (a + c) + torch.finfo(a.dtype).eps)
    a, c = a + shift, c + shift
    step = torch.stack(kinematics.solve_2x2(a, b, b, c, g0, g1)[:2], dim=-1)  # determinant > 0
    if bounds is None:
        return step
    theta, lower, upper = bounds
    held = ((theta <= lower) & (gradient > 0)) | ((theta >= upper) & (gradient < 0))  # (..., 2)
    own = -gradient / torch.stack((a, c), dim=-1)
    return torch.where(held, 0.0, torch.where(held.any(-1, keepdim=True), own, step))


def _planar_kinematics(finger: PlanarClosedForm, like: Tensor) -> _PlanarKinematics:
    """``theta -> (tip (..., 2), M (..., 2, 2))`` with J = R M, R the quarter turn
    (``kinematics.tip_and_turned_jacobian``): J^T J = M^T M and J^T r = M^T R^T r, so the loop never needs
    J itself. For a ``PlanarFingers`` M comes from its cached rates and arms (``FingerConstants``): seven ops
    for the tip and the Jacobian."""
    if not isinstance(finger, PlanarFingers):
        turn_back = torch.tensor(kinematics.QUARTER_TURN, dtype=like.dtype, device=like.device).mT

        def evaluate_any(theta: Tensor) -> tuple[Tensor, Tensor]:
            return finger(theta), turn_back @ finger.jacobian(theta)

        return evaluate_any
    constants = FingerConstants.of(finger.lengths, finger.coupling)
    rates, arms = constants.rates.to(like.dtype), constants.arms.to(like.dtype)

    def evaluate(theta: Tensor) -> tuple[Tensor, Tensor]:
        return kinematics.tip_and_turned_jacobian(theta, rates, arms)

    return evaluate


def _reachable(finger: PlanarClosedForm, targets: Tensor) -> Tensor | None:
    """``finger.is_reachable(targets)`` (the workspace inside the joint limits), or None where it has none."""
    return finger.is_reachable(targets) if hasattr(finger, "is_reachable") else None


def _solve_planar(
    finger: PlanarClosedForm, targets: Tensor, initial: Tensor | None, restarts: int, settings: DLSSettings
) -> IKResult:
    targets = finger.check_targets(targets)
    tolerance = _tolerance(settings, targets.dtype, _planar_extent(finger))
    if initial is not None:
        if not isinstance(initial, Tensor) or initial.shape != targets.shape or initial.device != targets.device:
            got = (tuple(initial.shape), str(initial.device)) if isinstance(initial, Tensor) else type(initial).__name__
            raise ValueError(
                f"initial must be a tensor of the targets' shape {tuple(targets.shape)} on {targets.device} "
                f"= (theta1, theta2), got {got}"
            )
        initial = initial.detach().to(targets.dtype)
    detached = targets.detach()
    chain = finger if isinstance(finger, PlanarFingers) and targets.numel() <= 2 * SCALAR_MAX_TARGETS else None
    few = chain is not None
    if chain is not None:  # a few targets on floats; restarts, where one is needed, by the batched loop
        theta, error, iterations, status = _solve_floats(chain, detached, initial, settings, tolerance)
    restart = (
        few
        and restarts > 1
        and settings.max_iterations > 0
        and bool(((status == Status.LOCAL_MINIMUM) | (status == Status.NOT_CONVERGED)).any())
    )
    if not few or restart:
        theta, error, iterations, status = _solve_batched(finger, detached, initial, restarts, settings, tolerance)
    if needs_gradient(finger, targets):
        theta = attach_implicit_gradient(finger, theta, targets, status)
    return IKResult(theta=theta, joints=finger.joints(theta), error=error, iterations=iterations, status=status)


def _solve_floats(
    finger: PlanarFingers, targets: Tensor, initial: Tensor | None, settings: DLSSettings, tolerance: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``_solve_batched`` for a few targets, on Python floats (``fingerik_torch.solve.scalar``)."""
    constants = FingerConstants.of(finger.lengths, finger.coupling)
    limits = finger.limits.reshape(-1, 2, 2).tolist()
    fingers = [
        PlanarFloats(floats, (tuple(lim[0]), tuple(lim[1])), singular)
        for floats, (singular, _, _), lim in zip(constants.fingers, constants.reach_floats, limits, strict=True)
    ]
    starts = [None] * (targets.numel() // 2) if initial is None else initial.reshape(-1, 2).tolist()
    thetas: list[float] = []
    errors: list[float] = []
    counts: list[int] = []
    statuses: list[Status] = []
    for index, ((x, y), start) in enumerate(zip(targets.reshape(-1, 2).tolist(), starts, strict=True)):
        model = fingers[index % len(fingers)]
        if not (math.isfinite(x) and math.isfinite(y)):
            thetas += model.project(0.0, 0.0)
            errors.append(math.inf)
            counts.append(0)
            statuses.append(Status.INVALID)
            continue
        if start is None or not all(map(math.isfinite, start)):
            start = model.default_initial(x, y)
        theta1, theta2, error, iterations, stalled = solve_planar_floats(
            model, x, y, model.project(*start), settings, tolerance
        )
        thetas += (theta1, theta2)
        errors.append(error)
        counts.append(iterations)
        if error <= tolerance:
            statuses.append(Status.SOLVED)
        else:
            statuses.append(Status.LOCAL_MINIMUM if stalled else Status.NOT_CONVERGED)
    dtype, device, shape = targets.dtype, targets.device, targets.shape[:-1]
    status = tensor_of(statuses, torch.int8, shape, device)
    unsolved = (status == Status.LOCAL_MINIMUM) | (status == Status.NOT_CONVERGED)
    if bool(unsolved.any()):  # proven outside the workspace inside the limits
        status.masked_fill_(unsolved & ~finger.is_reachable(targets), Status.UNREACHABLE)
    theta = tensor_of(thetas, dtype, targets.shape, device)
    if dtype != torch.float64:  # rounded inside the limits, and the error of the theta returned
        theta = _project(theta, *_limits(finger, theta))
        errors = _float_errors(fingers, theta, targets, errors)
    return (
        theta,
        tensor_of(errors, dtype, shape, device),
        tensor_of(counts, torch.int32, shape, device),
        status,
    )


def _float_errors(fingers: list[PlanarFloats], theta: Tensor, targets: Tensor, errors: list[float]) -> list[float]:
    rounded = theta.reshape(-1, 2).tolist()
    points = targets.reshape(-1, 2).tolist()
    out = []
    for index, ((theta1, theta2), (x, y), error) in enumerate(zip(rounded, points, errors, strict=True)):
        tip_x, tip_y, _ = fingers[index % len(fingers)].finger.tip_and_jacobian(theta1, theta2)
        out.append(math.hypot(tip_x - x, tip_y - y) if math.isfinite(error) else error)
    return out


def _solve_batched(
    finger: PlanarClosedForm,
    targets: Tensor,
    initial: Tensor | None,
    restarts: int,
    settings: DLSSettings,
    tolerance: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """theta, error, iterations and status of detached targets, by the batched loop (``_PlanarRun``)."""
    with torch.no_grad():
        goal = targets
        valid = goal.isfinite().all(-1)
        goal = torch.where(valid[..., None], goal, 0.0)
        lower, upper = _limits(finger, goal)
        bounded = bool(lower.isfinite().any() | upper.isfinite().any())
        if initial is None:
            start = default_initial(finger, goal)
        else:
            start = _project(initial, lower, upper)
            if not bool(initial.isfinite().all()):
                start = torch.where(initial.isfinite().all(-1, keepdim=True), start, default_initial(finger, goal))
        start = torch.where(valid[..., None], start, _project(torch.zeros_like(start), lower, upper))
        kinematics = _planar_kinematics(finger, goal)
        run = _PlanarRun(kinematics, goal, lower, upper, bounded, settings, tolerance, valid)
        theta, error, iterations, stalled = run(start)
        generator = torch.Generator().manual_seed(settings.seed)
        batch_shape = goal.shape[: goal.dim() - len(finger.event_shape)]
        reachable = _reachable(finger, goal)
        possible = valid if reachable is None else valid & reachable
        stale = torch.zeros_like(iterations)  # restarts in a row that did not lower a target's error
        for _ in range(restarts - 1 if settings.max_iterations else 0):
            failed = possible & (error > tolerance) & (stale < settings.restart_patience)
            if not bool(failed.any()):
                break
            drawn = random_inside(lower, upper, tuple(batch_shape), generator).to(goal)
            again = run(torch.where(failed[..., None], drawn, theta))
            better = failed & ((again[1] <= tolerance) | (again[1] < error))
            improved = failed & ((again[1] <= tolerance) | (again[1] < (1.0 - IMPROVEMENT) * error))
            stale = torch.where(improved, 0, stale + failed.to(stale.dtype))
            theta = torch.where(better[..., None], again[0], theta)
            error, stalled = torch.where(better, again[1], error), torch.where(better, again[3], stalled)
            iterations = iterations + again[2]
        status = torch.full_like(iterations, Status.NOT_CONVERGED, dtype=torch.int8)
        status.masked_fill_(stalled & (error > tolerance), Status.LOCAL_MINIMUM)
        if reachable is not None:
            status.masked_fill_(~reachable, Status.UNREACHABLE)
        status.masked_fill_(error <= tolerance, Status.SOLVED)
        status.masked_fill_(~valid, Status.INVALID)
        error = error.masked_fill(~valid, math.inf)
    return theta, error, iterations, status


@dataclass
class _PlanarRun:
    """The Levenberg-Marquardt loop of the planar fingers from a start ``(..., 2)`` inside the limits;
    returns theta, error, iterations and stalled."""

    kinematics: _PlanarKinematics
    goal: Tensor
    lower: Tensor
    upper: Tensor
    bounded: bool
    settings: DLSSettings
    tolerance: float
    valid: Tensor

    def __call__(self, theta: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        settings, tolerance = self.settings, self.tolerance
        turn = torch.tensor(kinematics.QUARTER_TURN, dtype=theta.dtype, device=theta.device)
        tips, matrix = self.kinematics(theta)
        residual = tips - self.goal
        error = torch.linalg.vector_norm(residual, dim=-1)
        damping = torch.full_like(error, settings.initial_damping(whole_hand=False))
        iterations = torch.zeros(error.shape, dtype=torch.int32, device=error.device)
        stalled = torch.zeros_like(self.valid)
        active = self.valid & (error > tolerance)
        for _ in range(settings.max_iterations):
            if not bool(active.any()):
                break
            bounds = (theta, self.lower, self.upper) if self.bounded else None
            candidate = theta + _damped_step(matrix, residual, damping, turn, bounds)
            if self.bounded:
                candidate = _project(candidate, self.lower, self.upper)
            candidate_tips, candidate_matrix = self.kinematics(candidate)
            candidate_residual = candidate_tips - self.goal
            candidate_error = torch.linalg.vector_norm(candidate_residual, dim=-1)
            accept = active & (candidate_error < error)
            stalled |= active & (torch.linalg.vector_norm(candidate - theta, dim=-1) <= settings.step_tolerance)
            theta = torch.where(accept[..., None], candidate, theta)
            residual = torch.where(accept[..., None], candidate_residual, residual)
            error = torch.where(accept, candidate_error, error)
            matrix = torch.where(accept[..., None, None], candidate_matrix, matrix)
            damping = torch.where(
                accept,
                (damping * settings.damping_decrease).clamp_min(settings.damping_min),
                torch.where(active, (damping * settings.damping_increase).clamp_max(settings.damping_max), damping),
            )
            iterations += active.to(torch.int32)
            active &= (error > tolerance) & ~stalled
        return theta, error, iterations, stalled
