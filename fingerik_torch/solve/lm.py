"""Whole-hand tip IK over the least-squares core: every fingertip at once.

For a model with D independent joints and T tips of dimension d (``model(q)`` -> ``(..., T, d)``,
``model.jacobian(q)`` -> ``(..., T, d, D)``, ``model.limits`` ``(D, 2)``), each target minimizes the
weighted fingertip residual sum_t w_t abs(fk_t(q) - p_t)^2 inside the limits: one ``LinkResidual`` on the
tips, with the tolerance as its stop, solved by ``least_squares.solve_least_squares`` (bounded
Levenberg-Marquardt with an active set at the limits, streamed through a working set of ``chunk_size``
targets). The units are the model's (``structure``: fingers that share no joint), each with its own
damping, step acceptance and convergence: a unit is done when its worst weighted tip is within the
tolerance, or at a constrained least-squares minimum (its step below ``step_tolerance``, or its cost
changed by rounding only: LOCAL_MINIMUM when above the tolerance). A target is UNREACHABLE only where
that is proven: some tip's target lies beyond its chain's greatest reach (``structure.reach_bounds``).
Weights scale the residuals only: each unit's are divided by their largest, so that no weight's size
sets the damping or the stall test.

This module is the layer over the core: the checks of the targets, weights and initial guess, the reach
proof, the restarts (``_restart``: new starts inside the limits for the units a start left unsolved, in
batched rounds, each unit keeping its best), the statuses and the implicit gradients, batched on torch
(``solve_checked``); a few targets of a ``KinematicTree`` on the CPU run the same layer on NumPy (``lm_few``).
A target with a tip proven out of reach iterates with Newton steps (the kinematics' curvature, ``core_settings``):
its residual does not vanish at the minimum, where Gauss-Newton converges slowly.
"""

from __future__ import annotations

import contextlib
import functools
import math
import weakref
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import torch
from torch import Tensor

from ..result import IKResult
from ..status import Status
from ..tree.protocol import KinematicModel
from .implicit import attach_least_squares_gradient, needs_gradient
from .least_squares import (
    DEFAULT_CHUNK_SIZE,
    FLOAT_MAX_SAMPLES,
    LeastSquaresSettings,
    LinkResidual,
    solve_least_squares,
)
from .least_squares_floats import float_tree
from .structure import Structure, random_inside, reach_bounds, structure_of

if TYPE_CHECKING:
    from .dls_settings import DLSSettings

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "IMPROVEMENT",
    "MODEL_INTERFACE",
    "default_model_initial",
    "limits_in",
    "check_problem",
    "model_extent",
    "solve_checked",
]

MODEL_INTERFACE = ("dof", "tip_names", "limits", "jacobian", "joints")


@dataclass
class _Problem:
    """Targets, samples last: goal ``(T, d, N)`` (0 where not finite), weights ``(T, N)`` (each unit's divided
    by their largest), ``counted`` ``(T, N)`` (weight > 0), and the limits ``(D, 1)``."""

    goal: Tensor
    weight: Tensor
    counted: Tensor
    lower: Tensor
    upper: Tensor

    def columns(self, index: Tensor) -> _Problem:
        goal, weight, counted = (value.index_select(-1, index) for value in (self.goal, self.weight, self.counted))
        return replace(self, goal=goal, weight=weight, counted=counted)


@dataclass
class _Outcome:
    """Per target, samples last: joints ``(D, N)``, tip distances ``(T, N)``, per unit ``(C, N)`` the weighted
    cost, the worst counted tip distance, the stall flag (stopped at a minimum) and whether a joint is on a limit;
    iterations ``(N,)``."""

    theta: Tensor
    distance: Tensor
    cost: Tensor
    error: Tensor
    stalled: Tensor
    bounded: Tensor
    iterations: Tensor


def _by_unit(values: Tensor, unit: Tensor, units: int, reduce: str) -> Tensor:
    """``(C, N)`` sum or max of ``values`` ``(k, N)`` over the entries of each unit."""
    out = values.new_zeros(units, values.shape[-1])
    if reduce == "sum":
        return out.index_add_(0, unit, values)
    return out.scatter_reduce_(0, unit[:, None].expand_as(values), values, "amax")


@functools.lru_cache(maxsize=64)
def core_settings(
    settings: DLSSettings,
    dtype: torch.dtype,
    chunk: int,
    several_tips: bool = True,
    warm: bool = False,
    newton: bool = False,
    determined: tuple[bool, ...] = (),
) -> LeastSquaresSettings:
    """The core's settings for ``solve_dls``'s: Gauss-Newton steps (no curvature: the residuals vanish at a
    reachable target), or with the kinematics' curvature (``newton``: for a target proven out of reach, whose
    residual does not vanish at its minimum, where Gauss-Newton converges slowly: the cold unreachable targets of
    the latency suite took 100 iterations and take 6 to 21), damping on each joint's own scale where a unit
    moves ``several_tips`` (tips of very different weights; else the mean diagonal: one tip, one weight), the
    initial damping of a ``warm`` start (the caller's initial guess) or of the default one, per unit by its
    ``determined`` flag (``initial_damping``), no gradient test, and a unit at a minimum when a step changes its cost
    by rounding (with Newton's steps, also where its step's first-order change is a fraction of the cost's rounding,
    without evaluating it: ``predicted_tolerance``; kept per settings: both are frozen)."""
    damping, unit_damping = initial_damping(settings, warm, determined)
    return LeastSquaresSettings(
        damping=damping,
        damping_increase=settings.damping_increase,
        damping_decrease=settings.damping_decrease,
        damping_min=settings.damping_min,
        damping_max=settings.damping_max,
        max_iterations=settings.max_iterations,
        cost_tolerance=_ROUNDING * torch.finfo(dtype).eps,
        gradient_tolerance=0.0,
        step_tolerance=settings.step_tolerance,
        second_order=newton,
        predicted_tolerance=_PREDICTED * torch.finfo(dtype).eps if newton else 0.0,
        damping_scale="joint" if several_tips else "mean",
        chunk_size=chunk,
        jacobian=settings.jacobian,
        unit_damping=unit_damping,
    )


def initial_damping(
    settings: DLSSettings, warm: bool, determined: tuple[bool, ...]
) -> tuple[float, tuple[float, ...] | None]:
    """The core's ``damping`` and ``unit_damping`` of a whole-hand model whose units with joints are ``determined``
    or not (``determined_units``; empty: one unit, not determined): ``settings.initial_damping`` of each unit, one
    value (no ``unit_damping``) where they agree: an explicit ``damping``, a ``warm`` start, units of one kind."""
    values = tuple(settings.initial_damping(True, warm, unit) for unit in determined or (False,))
    return values[0], None if len(set(values)) == 1 else values


def determined_units(model: KinematicModel, structure: Structure) -> tuple[bool, ...]:
    """Per unit with joints of ``model`` (``structure``'s): whether it is determined, starting from the default start
    at ``DLSSettings``' smaller damping: not ``Structure.redundant``, and every joint with finite limits (whose middle
    is that start; a joint without one starts at 0, the paper's finger stretched, a singular pose)."""
    unbounded = ~model.limits.detach().isfinite().all(-1).cpu()
    open_units = set(structure.joint_unit.cpu()[unbounded].tolist())
    return tuple(not redundant and unit not in open_units for unit, redundant in enumerate(structure.redundant))


_ROUNDING = 16.0
"""A step that changes a unit's cost by at most this many eps of the dtype (relative) ends it: a minimum."""
_PREDICTED = 0.125
"""With Newton's steps, a step whose first-order change in its unit's cost is at most this many eps (relative) ends
the unit unevaluated: at 1 eps, joints up to 1e-7 rad from where the evaluated step would end on the latency suite's
cold unreachable targets (a flat minimum), at most 2.1e-8 at this."""


def _run(
    model: KinematicModel,
    problem: _Problem,
    structure: Structure,
    starts: Tensor,
    settings: LeastSquaresSettings,
    tolerance: float,
    fan: int = 1,
) -> _Outcome:
    """The core on every target of ``problem`` from ``starts`` ``(D, N)``: each target stops on its own
    (tolerance, a minimum, or ``max_iterations`` of its own). With ``fan`` > 1 the targets are ``fan``
    consecutive replicas of each target (restarts): a unit solved in one replica stops in the others."""
    tips = torch.arange(structure.tip_unit.numel(), device=starts.device)
    term = LinkResidual(tips, None, problem.goal.permute(2, 0, 1), problem.weight.T, tolerance=tolerance)
    solution = solve_least_squares(
        model,
        [term],
        starts.T,
        problem.lower[:, 0],
        problem.upper[:, 0],
        settings=settings,
        units=structure.joint_unit,
        race=fan,
    )
    theta = solution.theta.T
    distance = (_tips(model, solution.theta).permute(1, 2, 0) - problem.goal).square().sum(1).sqrt()  # (T, N)
    cost = (problem.weight * distance.square()).to(distance.dtype)
    error = torch.where(problem.counted, distance, 0.0)
    cost = _by_unit(cost, structure.tip_unit, structure.units, "sum")
    error = _by_unit(error, structure.tip_unit, structure.units, "max")
    converged = solution.unit_converged.T  # (C', N): the units with joints
    fixed = converged.new_ones(structure.units - converged.shape[0], converged.shape[1])  # tips no joint moves
    stalled = torch.cat((converged, fixed)) & (error > tolerance)
    limit = ((theta <= problem.lower) | (theta >= problem.upper)).to(cost.dtype)
    bounded = _by_unit(limit, structure.joint_unit, structure.units, "max") > 0
    return _Outcome(theta, distance, cost, error, stalled, bounded, solution.iterations)


def _first_run(
    model: KinematicModel,
    problem: _Problem,
    structure: Structure,
    starts: Tensor,
    settings: tuple[LeastSquaresSettings, LeastSquaresSettings],
    tolerance: float,
    proven: Tensor,
) -> _Outcome:
    """``_run`` from ``starts`` ``(D, N)`` with the core's ``settings`` (Gauss-Newton, Newton): Newton steps for the
    targets with a tip ``proven`` ``(N,)`` out of reach (``core_settings``), Gauss-Newton for the others."""
    plain, newton = settings
    if not bool(proven.any()) or bool(proven.all()):
        return _run(model, problem, structure, starts, newton if bool(proven.any()) else plain, tolerance)
    parts = [proven.nonzero()[:, 0], (~proven).nonzero()[:, 0]]
    runs = [_run(model, problem.columns(part), structure, starts[:, part], core, tolerance)
            for part, core in zip(parts, (newton, plain), strict=True)]  # fmt: skip
    merged = {}
    for name in ("theta", "distance", "cost", "error", "stalled", "bounded", "iterations"):
        first = getattr(runs[0], name)
        values = first.new_empty((*first.shape[:-1], proven.shape[0]))
        for part, run in zip(parts, runs, strict=True):
            values.index_copy_(-1, part, getattr(run, name))
        merged[name] = values
    return _Outcome(**merged)


def _tips(model: KinematicModel, theta: Tensor) -> Tensor:
    """``model(theta)`` ``(N, T, d)`` for joints ``(N, D)``; a few samples of a ``KinematicTree`` on the CPU by its
    float64 arrays (``least_squares_floats.FloatTree``, as the core's few-sample path; one torch forward costs
    several times more at N = 1)."""
    few = theta.shape[0] <= FLOAT_MAX_SAMPLES and theta.device.type == "cpu"
    tree = float_tree(model) if few and not torch._C._functorch.is_functorch_wrapped_tensor(theta) else None
    if tree is None:
        return model(theta)
    tips = [tree.tips(joints) for joints in theta.double().numpy()]
    return torch.from_numpy(np.stack(tips)).to(theta.dtype)


def _restart(
    model: KinematicModel,
    problem: _Problem,
    structure: Structure,
    best: _Outcome,
    settings: DLSSettings,
    core: LeastSquaresSettings,
    tolerance: float,
    restarts: int,
    proven: Tensor,
    near: float,
) -> _Outcome:
    """Up to ``restarts - 1`` new starts inside the limits for the units left unsolved, each unit keeping its
    best: SOLVED first, then the lowest weighted residual.

    The starts come in rounds, each giving every unit still unsolved 8, 16, ... starts at once (one batched
    run whatever their number). A unit proven unreachable (``proven`` ``(C, N)``) is not restarted, and a unit
    stops once ``settings.restart_patience`` starts in a row have not lowered its best residual (by more than
    ``IMPROVEMENT``): an unreachable target that no bound proves so stops after a few rounds. A unit that
    stalled within ``near`` metres of its targets, but not within a rounding's ``_ROUNDED`` tolerances, with no
    joint on a limit, is not restarted: it rests at the least-squares minimum beside a target just off the
    workspace (a trapped start misses by a link's length, not a hair); one with a joint on a limit may rest on
    a face of the limits' box beside a reachable target, and is restarted.
    """
    stale = torch.zeros_like(proven, dtype=torch.int32)  # (C, N) starts in a row without improvement
    capped, generator = None, None  # the restarts' settings and their draws (``settings.seed``) once needed
    used, fan = 1, _FIRST_FAN
    while used < restarts and settings.max_iterations:
        unsolved = (best.error > tolerance) & ~proven & (stale < settings.restart_patience)  # (C, N)
        beside = best.stalled & ~best.bounded & (best.error > _ROUNDED * tolerance) & (best.error <= near)
        unsolved &= ~beside
        columns = unsolved.any(0).nonzero()[:, 0]
        if columns.numel() == 0:
            break
        fan = min(fan, restarts - used)
        capped = capped or replace(
            core,
            damping=settings.initial_damping(whole_hand=True),  # a random start lies far from the target
            unit_damping=None,
            max_iterations=min(settings.restart_iterations, settings.max_iterations),
        )
        generator = generator or torch.Generator().manual_seed(settings.seed)
        count = columns.numel()
        replicas = columns.repeat_interleave(fan)
        drawn = random_inside(problem.lower[:, 0], problem.upper[:, 0], (replicas.numel(),), generator)
        redraw = unsolved[:, replicas].index_select(0, structure.joint_unit)
        kept_theta = best.theta.index_select(-1, replicas)
        start = torch.where(redraw, drawn.T.to(kept_theta), kept_theta)
        trial = _run(model, problem.columns(replicas), structure, start, capped, tolerance, fan)
        pick = _best_replica(trial, structure, tolerance, count, fan)
        old_cost = best.cost.index_select(-1, columns)
        solved = pick.error <= tolerance
        improved = solved | (pick.cost < (1.0 - IMPROVEMENT) * old_cost)
        better = unsolved[:, columns] & improved  # an equal minimum to rounding keeps the first
        stale_columns = stale.index_select(-1, columns)
        stale.index_copy_(-1, columns, torch.where(unsolved[:, columns] & ~improved, stale_columns + fan, 0))
        masks = {
            "theta": better.index_select(0, structure.joint_unit),
            "distance": better.index_select(0, structure.tip_unit),
            "cost": better,
            "error": better,
            "stalled": better,
            "bounded": better,
        }
        for name, mask in masks.items():
            merged = torch.where(mask, getattr(pick, name), getattr(best, name).index_select(-1, columns))
            getattr(best, name).index_copy_(-1, columns, merged)
        best.iterations.index_add_(0, columns, pick.iterations)
        used += fan
        fan *= 2
    return best


IMPROVEMENT = 1e-6
"""A restart improves a unit when it lowers its best weighted residual by more than this fraction."""
NEAR_MINIMUM = 1e-4
"""A unit that stalls within this fraction of the model's extent of its targets is not restarted (``_restart``)."""
_ROUNDED = 100.0
"""A unit stalled within this many tolerances (float32 rounding under uneven weights) is still restarted."""
_FIRST_FAN = 8
"""Starts per unsolved unit in the first round of restarts: one batched run of a few more columns costs about
as much as one of fewer, and most units are solved by then."""


def _best_replica(trial: _Outcome, structure: Structure, tolerance: float, count: int, fan: int) -> _Outcome:
    """Per unit, the best of each target's ``fan`` consecutive replicas in ``trial`` (SOLVED first, then the
    lowest weighted residual); iterations summed over the replicas."""
    units = trial.cost.shape[0]
    score = torch.where(trial.error <= tolerance, -1.0, trial.cost).view(units, count, fan)
    choice = score.argmin(-1, keepdim=True)  # (C, n, 1)

    def gather(values: Tensor, unit: Tensor | None) -> Tensor:
        index = choice if unit is None else choice.index_select(0, unit)
        return values.view(*values.shape[:-1], count, fan).gather(-1, index)[..., 0]

    return _Outcome(
        theta=gather(trial.theta, structure.joint_unit),
        distance=gather(trial.distance, structure.tip_unit),
        cost=gather(trial.cost, None),
        error=gather(trial.error, None),
        stalled=gather(trial.stalled, None),
        bounded=gather(trial.bounded, None),
        iterations=trial.iterations.view(count, fan).sum(-1, dtype=torch.int32),
    )


def default_model_initial(model: KinematicModel, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """``(*shape, D)``: the middle of each joint's limits, or 0 projected onto them where one is infinite."""
    limits = model.limits.to(dtype)
    lower, upper = limits[:, 0], limits[:, 1]
    middle = torch.where(lower.isfinite() & upper.isfinite(), 0.5 * (lower + upper), torch.zeros_like(lower))
    return torch.minimum(torch.maximum(middle, lower), upper).expand(*shape, -1)


def check_model(model: object) -> None:
    missing = [name for name in MODEL_INTERFACE if not hasattr(model, name)]
    if missing or not callable(model):
        raise TypeError(
            f"solve_dls needs a CoupledFinger / PlanarHand or a kinematic model with {list(MODEL_INTERFACE)} "
            f"(e.g. from fingerik_torch.load_hand); {type(model).__name__} lacks {missing or ['__call__']}"
        )


def _check_targets(model: KinematicModel, targets: object, dim: int) -> Tensor:
    def expected() -> str:
        return f"(..., {len(model.tip_names)}, {dim}) = one position per tip {tuple(model.tip_names)} in metres"

    if not isinstance(targets, Tensor):
        raise TypeError(f"targets must be a torch.Tensor of shape {expected()}, got {type(targets).__name__}")
    if targets.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"targets must be float32 or float64, got {targets.dtype}")
    if targets.dim() < 2 or targets.shape[-2] != len(model.tip_names) or targets.shape[-1] != dim:
        raise ValueError(f"targets must have shape {expected()}, got {tuple(targets.shape)}")
    device = model.limits.device
    if targets.device != device:
        raise ValueError(f"targets are on {targets.device} but the model is on {device}; move one with .to()")
    return targets


def _check_weights(weights: object, targets: Tensor) -> Tensor:
    """``weights`` ``(..., T)`` broadcast to the targets' batch, in their dtype (None: every tip's 1)."""
    batch, tips = targets.shape[:-2], targets.shape[-2]
    expected = f"({tips},) or (..., {tips}) broadcasting to the targets' {(*batch, tips)}"
    if weights is None:
        return targets.new_ones(()).expand(*batch, tips)
    if not isinstance(weights, Tensor):
        try:
            weights = torch.as_tensor(weights, dtype=targets.dtype, device=targets.device)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(
                f"weights must be a tensor or a sequence of numbers of shape {expected}, got {weights!r}"
            ) from None
    if weights.is_complex():
        raise TypeError(f"weights must be real numbers, got {weights.dtype}")
    try:
        weights = weights.to(device=targets.device, dtype=targets.dtype).expand(*batch, tips)
    except RuntimeError:
        raise ValueError(f"weights must have shape {expected}, got {tuple(weights.shape)}") from None
    if not bool((weights.isfinite() & (weights >= 0)).all()):
        raise ValueError("weights must be finite and >= 0 (0 ignores a tip)")
    return weights


def _check_initial(model: KinematicModel, initial: object, targets: Tensor) -> Tensor:
    shape = (*targets.shape[:-2], model.dof)
    if not isinstance(initial, Tensor) or tuple(initial.shape) != shape or initial.device != targets.device:
        got = (tuple(initial.shape), str(initial.device)) if isinstance(initial, Tensor) else type(initial).__name__
        raise ValueError(
            f"initial must be a tensor of shape {shape} on {targets.device}: the joints {tuple(model.joint_names)} "
            f"for each target, got {got}"
        )
    return initial.detach().to(targets.dtype)


def limits_in(limits: Tensor, dtype: torch.dtype) -> Tensor:
    """``(..., 2)`` (lower, upper) ``limits`` in ``dtype``, rounded inwards: a joint inside them is inside the
    given limits too (a float32 cast rounds to the nearest, which may lie outside)."""
    limits = limits.detach()
    cast = limits.to(dtype)
    if dtype == limits.dtype:
        return cast
    lower, upper = cast.unbind(-1)
    wide_lower, wide_upper = limits.double().unbind(-1)
    lower = torch.where(lower.double() < wide_lower, torch.nextafter(lower, torch.full_like(lower, math.inf)), lower)
    upper = torch.where(upper.double() > wide_upper, torch.nextafter(upper, torch.full_like(upper, -math.inf)), upper)
    return torch.stack((lower, upper), -1)


def model_extent(model: KinematicModel, bounds: tuple[Tensor, Tensor] | None = None) -> float | None:
    """The greatest distance from the root frame's origin that a tip can reach (metres; None where unknown):
    the scale of the model's coordinates, for the default tolerance (``result.default_tolerance``); ``bounds``:
    the model's ``reach_bounds`` where the caller holds them."""
    bounds = bounds or reach_bounds(model)
    if bounds is None or bounds[1].numel() == 0:
        return None
    try:
        found = _extent_cache.get(model)
    except TypeError:  # not weakly referenceable
        found = None
    if found is not None and found[0] is bounds:  # kept as long as the reach bounds are
        return found[1]
    largest = float((bounds[0].norm(dim=-1) + bounds[1]).max())
    extent = largest if math.isfinite(largest) else None
    with contextlib.suppress(TypeError):
        _extent_cache[model] = (bounds, extent)
    return extent


_extent_cache: weakref.WeakKeyDictionary[Any, tuple[tuple[Tensor, Tensor], float | None]] = weakref.WeakKeyDictionary()


_FAR = 1e6
"""A tip's target farther than this many times the model's extent from its chain's center is moved onto that
sphere (along the same ray) for the iteration, so that squares never overflow; it is UNREACHABLE either way."""


def check_problem(
    model: KinematicModel, targets: object, weights: object, initial: object
) -> tuple[Structure, Tensor, Tensor | None, Tensor | None]:
    """``solve_dls``' checks of a whole-hand problem: the model's ``Structure`` (on the targets' device), the
    targets ``(..., T, d)``, the weights broadcast to ``(..., T)`` (None where none are given: every tip's 1,
    ``_check_weights`` builds them) and the initial guess ``(..., D)`` detached in the targets' dtype (None: the
    default start)."""
    check_model(model)
    structure = structure_of(model)
    targets = _check_targets(model, targets, structure.dim)
    structure = structure.to(targets.device)
    checked = None if weights is None else _check_weights(weights, targets)
    return structure, targets, checked, None if initial is None else _check_initial(model, initial, targets)


def solve_checked(
    model: KinematicModel,
    structure: Structure,
    targets: Tensor,
    weights: Tensor | None,
    given: Tensor | None,
    restarts: int,
    settings: DLSSettings,
    tolerance: float,
) -> IKResult:
    """``solve_dls`` for a whole-hand model (see ``fingerik_torch.solve.dls.solve_dls``) of the problem that
    ``check_problem`` returns, batched on torch."""
    batch, dof, tips = targets.shape[:-2], model.dof, targets.shape[-2]
    if weights is None:
        weights = _check_weights(None, targets)
    count = math.prod(batch)
    warm = False  # every start the caller's (a row with a non-finite entry gets the default)
    if given is None:
        start = default_model_initial(model, batch, targets.dtype).to(targets.device)
    else:
        start = given
        finite = start.isfinite().all(-1, keepdim=True)
        warm = bool(finite.all())
        if not warm:
            start = torch.where(finite, start, default_model_initial(model, batch, targets.dtype).to(targets.device))
    with torch.no_grad():
        flat_targets = targets.detach().reshape(count, tips, structure.dim).permute(1, 2, 0)  # (T, d, N)
        flat_weights = weights.reshape(count, tips).T  # (T, N)
        finite_tips = flat_targets.isfinite().all(1)  # (T, N)
        valid = (finite_tips | (flat_weights == 0)).all(0)
        limits = limits_in(model.limits, targets.dtype)
        lower, upper = limits[:, :1], limits[:, 1:]  # (D, 1)
        theta = torch.minimum(torch.maximum(start.reshape(count, dof).T, lower), upper)  # (D, N)
        theta = torch.where(valid, theta, torch.minimum(torch.maximum(torch.zeros_like(lower), lower), upper))
        goal = torch.where(finite_tips[:, None], flat_targets, 0.0)
        bounds = reach_bounds(model)
        beyond, far, goal = _beyond_reach(model, bounds, structure, goal, finite_tips & (flat_weights > 0))
        # weights scale the residuals only: each unit's are divided by their largest, so that the damping,
        # the acceptance and the stall test see the same numbers whatever the weights' scale
        largest = _by_unit(flat_weights, structure.tip_unit, structure.units, "max").index_select(0, structure.tip_unit)
        scaled = torch.where(largest > 0, flat_weights / largest, 0.0)
        problem = _Problem(goal, scaled, flat_weights > 0, lower, upper)
        proven = _by_unit(beyond.to(targets.dtype), structure.tip_unit, structure.units, "max") > 0  # (C, N)
        chunk = settings.chunk_size or DEFAULT_CHUNK_SIZE.get(targets.device.type, DEFAULT_CHUNK_SIZE["cpu"])
        several, determined = structure.several_tips, determined_units(model, structure)
        core = core_settings(settings, targets.dtype, chunk, several, warm, determined=determined)
        columns = valid.nonzero()[:, 0]
        if columns.numel() and structure.moving:
            every = columns.numel() == count  # the usual case: no copy of the targets
            local, start = (problem, theta) if every else (problem.columns(columns), theta[:, columns])
            local_proven = proven if every else proven[:, columns]
            newton = core_settings(settings, targets.dtype, chunk, several, warm, True, determined)
            outcome = _first_run(model, local, structure, start, (core, newton), tolerance, local_proven.any(0))
            near = max(tolerance, NEAR_MINIMUM * (model_extent(model, bounds) or 0.0))
            outcome = _restart(
                model, local, structure, outcome, settings, core, tolerance, restarts, local_proven, near
            )
            if every:  # the loop's results are the targets'
                theta, iterations, distance = outcome.theta, outcome.iterations, outcome.distance
                stalled, measure = outcome.stalled.any(0), far.any(0)
            else:
                distance, stalled, iterations, measure = _unsolved(finite_tips, targets.dtype)
                theta[:, columns], iterations[columns] = outcome.theta, outcome.iterations
                distance[:, columns] = outcome.distance
                stalled[columns] = outcome.stalled.any(0)
                measure[columns] = far[:, columns].any(0)  # the loop's goal was moved: measure against the target
        else:
            distance, stalled, iterations, measure = _unsolved(finite_tips, targets.dtype)
        again = measure.nonzero()[:, 0]
        if again.numel():  # invalid targets, a model without moving joints, moved goals
            tips_again = _tips(model, theta[:, again].T).permute(1, 2, 0)
            distance[:, again] = _distance(tips_again, flat_targets[..., again])
        tip_error = torch.where(finite_tips, distance, math.inf)
        counted = torch.where(flat_weights > 0, tip_error, 0.0)
        error = torch.where(valid, counted.amax(0) if tips else counted.new_zeros(count), math.inf)
        status = status_codes(stalled, proven.any(0) & valid, error <= tolerance, valid)
        theta, tip_error = theta.T, tip_error.T
    theta, status = theta.reshape(*batch, dof), status.reshape(batch)
    if needs_gradient(model, targets):
        theta = attach_least_squares_gradient(model, theta, targets, weights, status)
    return IKResult(
        theta=theta,
        joints=model.joints(theta),
        error=error.reshape(batch),
        iterations=iterations.reshape(batch),
        status=status,
        tip_error=tip_error.reshape(*batch, tips),
    )


_Flags = TypeVar("_Flags", Tensor, np.ndarray)


def status_codes(stalled: _Flags, unreachable: _Flags, solved: _Flags, valid: _Flags) -> _Flags:
    """``(N,)`` int8 statuses from ``(N,)`` bool flags (tensors, or NumPy arrays for an array), by precedence: INVALID
    where not ``valid``, else SOLVED, else UNREACHABLE (proven), else LOCAL_MINIMUM (some unit ``stalled`` short of the
    tolerance), else NOT_CONVERGED."""
    flags = (stalled, unreachable, solved, ~valid)
    if isinstance(stalled, np.ndarray):  # the few targets of ``lm_few``: on Python bools (cheaper than NumPy's masks)
        codes = []
        for raised in zip(*(flag.tolist() for flag in flags), strict=True):
            code = _NOT_CONVERGED
            for flag, value in zip(raised, _PRECEDENCE, strict=True):
                if flag:
                    code = value
            codes.append(code)
        return np.array(codes, dtype=np.int8)
    status = torch.full(stalled.shape, _NOT_CONVERGED, dtype=torch.int8, device=stalled.device)
    for flag, code in zip(flags, _PRECEDENCE, strict=True):
        status.masked_fill_(flag, code)
    return status


_PRECEDENCE = tuple(int(code) for code in (Status.LOCAL_MINIMUM, Status.UNREACHABLE, Status.SOLVED, Status.INVALID))
"""``status_codes``' codes as ints (an enum member costs a lookup and a conversion at each use), each overriding
those before it."""
_NOT_CONVERGED = int(Status.NOT_CONVERGED)


def _unsolved(finite_tips: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """For targets ``(T, N)`` that the loop has not run on: the tip distances (inf, in ``dtype``), stalled (no),
    iterations (0) and whether to measure them after the loop (yes)."""
    count, device = finite_tips.shape[1], finite_tips.device
    return (
        torch.full(finite_tips.shape, math.inf, dtype=dtype, device=device),
        torch.zeros(count, dtype=torch.bool, device=device),
        torch.zeros(count, dtype=torch.int32, device=device),
        torch.ones(count, dtype=torch.bool, device=device),
    )


def _distance(tips: Tensor, targets: Tensor) -> Tensor:
    """``(T, N)`` abs(tips - targets) over the coordinates (dim 1), without overflow for huge targets."""
    difference = tips - targets
    scale = difference.abs().amax(1, keepdim=True)
    scale = torch.where(scale.isfinite() & (scale > 0), scale, 1.0)
    return (difference / scale).square().sum(1).sqrt() * scale[:, 0]


def _beyond_reach(
    model: KinematicModel, bounds: tuple[Tensor, Tensor] | None, structure: Structure, goal: Tensor, counted: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """``(T, N)`` the counted tips whose target is proven out of reach (``structure.reach_bounds``; for another
    model, the tips that no joint moves, which reach only their fixed place), ``(T, N)`` the targets farther
    than ``_FAR`` extents from their chain's center, and the goal ``(T, d, N)`` with those moved onto that
    sphere along the same ray; ``bounds``: the model's ``reach_bounds``."""
    if bounds is None:
        joint_units = int(structure.joint_unit.max()) + 1 if structure.joint_unit.numel() else 0
        fixed = (structure.tip_unit >= joint_units).cpu()
        if not bool(fixed.any()):
            return torch.zeros_like(counted), torch.zeros_like(counted), goal
        zero = torch.zeros(1, model.dof, dtype=goal.dtype, device=goal.device)
        centers = model(zero).detach()[0].double().cpu()
        reach = torch.where(fixed, 0.0, math.inf).double()
    else:
        centers, reach = bounds
    centers, reach = centers.to(goal), reach.to(device=goal.device)
    offset = goal - centers[:, :, None]
    distance = _distance(offset, torch.zeros_like(offset)).double()  # (T, N)
    limit, far_radius = reach_thresholds(centers, reach)
    beyond = counted & (distance > limit[:, None])
    far = beyond & (distance > far_radius[:, None])
    if bool(far.any()):
        shrink = torch.where(far, far_radius[:, None] / distance, 1.0).to(goal)
        goal = centers[:, :, None] + offset * shrink[:, None]
    return beyond, far, goal


def reach_thresholds(centers: Tensor, reach: Tensor) -> tuple[Tensor, Tensor]:
    """``(T,)`` float64 each tip's proof radius, its reach bound ``reach`` ``(T,)`` from its chain's center
    ``centers`` ``(T, 3)`` plus a margin for the rounding of the model's numbers (a target farther is proven out of
    reach), and the radius of ``_FAR`` extents beyond which a target is moved onto that sphere."""
    extent = reach + centers.double().norm(dim=-1)
    return reach + (1e-9 * extent + 1e-12), _FAR * extent.clamp_min(1e-3)
