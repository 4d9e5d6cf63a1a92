"""Batched damped least squares (Levenberg-Marquardt) for any finger, hand or kinematic model.

``solve_dls(model, targets)`` runs every model through the one least-squares core
(``fingerik_torch.solve.least_squares``) and serves two kinds of model:

* the paper's planar fingers (``CoupledFinger``, ``PlanarHand``, learnable or ``load_urdf`` fingers: any
  ``protocol.PlanarClosedForm``, ``protocol.has_closed_forms``; targets ``(..., 2)`` or ``(..., F, 2)``):
  the core on ``planar_model.PlanarTips`` (D = 2 F joints, the F fingertips (x, y, 0), each finger a unit of
  its own), on the fingertip residual r = fk(theta) - p of each finger,

      step = -(J^T J + mu s I)^-1 J^T r,    s = trace(J^T J) / 2 (the mean diagonal),

  projected onto the joint limits (a joint at a limit whose descent leads outward is held, the other takes its
  own step). A step that lowers the fingertip error is accepted and mu shrinks; otherwise it is rejected and mu
  grows (per finger). A finger stops within the tolerance, or at a least-squares minimum (a step below
  ``step_tolerance`` or one that changes its error by rounding: e.g. the nearest reachable point of an
  unreachable target), or at ``max_iterations``. Up to ``planar_few.FEW_FINGERS_MAX`` fingertips of a
  ``PlanarFingers`` on the CPU run the same iteration on NumPy floats, the samples' fingers the units of one
  problem (``planar_few``; a plain call passes one cheap test instead of the checks), any other batch on torch
  (``planar_model.solve_planar_core``); around either: the ray-pointing start ``default_initial``, the restarts,
  UNREACHABLE from the closed form ``is_reachable``, the implicit gradients.
* any other ``KinematicModel`` (``load_hand``, ``CoupledFinger.to_tree()``: ``dof``,
  ``tip_names``, ``limits`` ``(D, 2)``, ``model(q)`` -> ``(..., T, d)``, ``model.jacobian(q)``; targets
  ``(..., T, d)``): the same iteration on the weighted residual of every tip at once, bounded, finger
  by finger (``fingerik_torch.solve.lm``).
"""

from __future__ import annotations

import math
from typing import Any, cast

import torch
from torch import Tensor

from ..finger import PlanarFingers
from ..result import IKResult, default_tolerance
from ..status import Status
from ..tree.protocol import KinematicModel, PlanarClosedForm, has_closed_forms
from ..workspace.constants import FingerConstants
from .dls_settings import DLSSettings
from .implicit import attach_implicit_gradient, needs_gradient
from .lm import DEFAULT_CHUNK_SIZE, IMPROVEMENT
from .lm_few import solve_model
from .planar_few import constants_of, plain_constants, serves_few, solve_planar_few
from .planar_model import default_initial, planar_limits, project, solve_planar_core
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
            ``iterations`` sums all starts (a hand's fingers iterate together, each reporting its own).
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


def _planar_extent(finger: PlanarClosedForm, geometry: FingerConstants | None) -> float | None:
    """The farthest the finger's tip reaches from its base (r_max), for the default tolerance; ``geometry``: the
    ``FingerConstants`` of a ``PlanarFingers``."""
    if geometry is not None:
        return max(r_max for _, _, r_max in geometry.reach_floats)
    reach = getattr(finger, "reach", None)
    return float(reach[1].detach().max()) if isinstance(reach, tuple) else None


def _reachable(finger: PlanarClosedForm, targets: Tensor) -> Tensor | None:
    """``finger.is_reachable(targets)`` (the workspace inside the joint limits), or None where it has none."""
    return finger.is_reachable(targets) if hasattr(finger, "is_reachable") else None


def _solve_planar(
    finger: PlanarClosedForm, targets: Tensor, initial: Tensor | None, restarts: int, settings: DLSSettings
) -> IKResult:
    constants = plain_constants(finger, targets, initial) if isinstance(finger, PlanarFingers) else None
    if constants is not None:  # a plain call of a few targets: the checks would pass them unchanged
        finger = cast(PlanarFingers, finger)
        tolerance = constants.tolerance if settings.tolerance is None else settings.tolerance
        few = solve_planar_few(finger, constants, targets, initial, settings, tolerance)
        if not (few.retry and restarts > 1 and settings.max_iterations > 0):
            return IKResult(
                theta=few.theta, joints=few.joints, error=few.error, iterations=few.iterations, status=few.status
            )
    targets = finger.check_targets(targets)
    geometry = FingerConstants.of(finger.lengths, finger.coupling) if isinstance(finger, PlanarFingers) else None
    tolerance = _tolerance(settings, targets.dtype, _planar_extent(finger, geometry))
    if initial is not None:
        if not isinstance(initial, Tensor) or initial.shape != targets.shape or initial.device != targets.device:
            got = (tuple(initial.shape), str(initial.device)) if isinstance(initial, Tensor) else type(initial).__name__
            raise ValueError(
                f"initial must be a tensor of the targets' shape {tuple(targets.shape)} on {targets.device} "
                f"= (theta1, theta2), got {got}"
            )
        initial = initial.detach().to(targets.dtype)
    detached = targets.detach()
    few_result = None
    if constants is None and geometry is not None and serves_few(finger, detached, initial):
        # a few targets on floats; restarts, where one is needed, by the batched path
        kept = constants_of(cast(PlanarFingers, finger), geometry, targets.dtype)
        few_result = solve_planar_few(cast(PlanarFingers, finger), kept, detached, initial, settings, tolerance)
    if few_result is not None and not (few_result.retry and restarts > 1 and settings.max_iterations > 0):
        theta, error, iterations, status = few_result.theta, few_result.error, few_result.iterations, few_result.status
    else:
        theta, error, iterations, status = _solve_batched(finger, detached, initial, restarts, settings, tolerance)
    if needs_gradient(finger, targets):
        theta = attach_implicit_gradient(finger, theta, targets, status)
    return IKResult(theta=theta, joints=finger.joints(theta), error=error, iterations=iterations, status=status)


def _solve_batched(
    finger: PlanarClosedForm,
    targets: Tensor,
    initial: Tensor | None,
    restarts: int,
    settings: DLSSettings,
    tolerance: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """theta, error, iterations and status of detached targets, by the batched core (``solve_planar_core``)."""
    with torch.no_grad():
        goal = targets
        valid = goal.isfinite().all(-1)
        goal = torch.where(valid[..., None], goal, 0.0)
        lower, upper = planar_limits(finger, goal)
        if initial is None:
            start = default_initial(finger, goal)
        else:
            start = project(initial, lower, upper)
            if not bool(initial.isfinite().all()):
                start = torch.where(initial.isfinite().all(-1, keepdim=True), start, default_initial(finger, goal))
        start = torch.where(valid[..., None], start, project(torch.zeros_like(start), lower, upper))
        theta, error, iterations, stalled = solve_planar_core(finger, goal, start, valid, settings, tolerance)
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
            again = _restarted(finger, goal, torch.where(failed[..., None], drawn, theta), failed, settings, tolerance)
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


def _restarted(
    finger: PlanarClosedForm, goal: Tensor, start: Tensor, failed: Tensor, settings: DLSSettings, tolerance: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``solve_planar_core`` of the ``failed`` fingers ``(..., *fingers)`` from ``start``; only the samples with one
    iterate (the other fingers keep their start: error inf, 0 iterations, not stalled)."""
    event = finger.event_shape
    count = goal.numel() // math.prod(event)
    flat_failed = failed.reshape(count, *event[:-1])
    rows = flat_failed.reshape(count, -1).any(-1).nonzero()[:, 0]
    flat_start = start.reshape(count, *event)
    picked = solve_planar_core(
        finger, goal.reshape(count, *event)[rows], flat_start[rows], flat_failed[rows], settings, tolerance
    )
    theta = flat_start.clone()
    error = torch.full(flat_failed.shape, math.inf, dtype=goal.dtype, device=goal.device)
    iterations = torch.zeros(flat_failed.shape, dtype=torch.int32, device=goal.device)
    stalled = torch.zeros_like(flat_failed)
    for out, value in zip((theta, error, iterations, stalled), picked, strict=True):
        out[rows] = value
    return (
        theta.reshape(start.shape),
        error.reshape(failed.shape),
        iterations.reshape(failed.shape),
        stalled.reshape(failed.shape),
    )
