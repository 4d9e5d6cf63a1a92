"""Batched bounded Levenberg-Marquardt over a sum of residual terms read from a model's link positions.

A problem is a list of terms. Each term gives, from the positions of the model's links ``(N, L, 3)``,
their Jacobians ``(N, L, 3, D)`` and the joints theta ``(N, D)``, a ``Residual``: G groups of k
residuals r_g ``(N, G, k)``, their Jacobian ``(N, G, k, D)`` (or None: the joints themselves, r = theta -
target), a weight w_g >= 0 per group and an optional Huber threshold delta. A term's cost is

    quadratic:  sum_g w_g |r_g|^2,
    robust:     sum_g w_g h(|r_g|),  h(d) = d^2 / (2 delta) for d < delta, d - delta / 2 above
                (``torch.nn.SmoothL1Loss(beta=delta)`` of the distance),

and the problem's cost the sum over its terms: tip-position IK is one quadratic term on the tips
(``LinkResidual(tips, None, targets, weights)``), retargeting robust terms on vectors between links plus
a quadratic term toward the previous solution (``JointResidual``).

Robust terms go through iteratively reweighted least squares: at every step each group's weight is
W_g = w_g h'(d_g) / d_g at its current distance d_g (2 w_g for a quadratic group), so that the gradient
g = sum_g W_g J_g^T r_g is the cost's exact gradient and H = sum_g W_g J_g^T J_g its Gauss-Newton matrix.
A step solves (H + S + mu s I) delta = -g, s the mean diagonal of H over the free joints and S the
kinematics' curvature sum_g W_g r_g . d^2 r_g / dtheta^2 (``least_squares_curvature``; with it the
step is Newton's on the kinematics, quadratic where the robot cannot match its targets and Gauss-Newton
is linear at the rate of the residual over the lever arm; on H alone where H + S + mu s I is not
positive definite, or with ``second_order=False``), and is accepted when it lowers the true (robust)
cost; mu shrinks after an accepted step, grows after a rejected one.

Bounds by an active set: a joint at a bound whose descent direction -g points out of its range is held
(as is every joint of ``held``); a free joint that the step would carry past a bound is put on the bound
and held, and the others are solved again given that move (up to ``projection_passes`` times), so a step
never leaves the limits and no joint is merely clipped.

Samples are independent and batched on the first axis, with no per-sample Python (up to
``FLOAT_MAX_SAMPLES`` samples on the CPU go through the same iteration on NumPy floats instead,
``least_squares_floats``, where torch's per-op overhead would dominate); the one host
synchronisation per iteration is the test whether any sample is still going (on the CPU, also whether a
projection pass put a new joint on a bound). A sample stops when a step changes its cost by at most
``cost_tolerance`` relative (lowers it, or raises it by rounding at a minimum), its projected gradient
is within ``gradient_tolerance``, its step is within ``step_tolerance``, or mu reaches ``damping_max``
(a minimum to rounding): converged; or at ``max_iterations``: not converged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .least_squares_curvature import TreeCurvature, tree_curvature
from .least_squares_problem import (
    JointResidual,
    LeastSquaresSettings,
    LeastSquaresSolution,
    LinkResidual,
    Residual,
    Term,
)
from .spd import solve_spd

__all__ = [
    "FLOAT_MAX_SAMPLES",
    "JointResidual",
    "LeastSquaresSettings",
    "LeastSquaresSolution",
    "LinkResidual",
    "Residual",
    "Term",
    "links_and_jacobian",
    "problem_cost",
    "solve_least_squares",
]


COMPACT_MIN_SAMPLES = 64
"""A working set of at least this many samples drops its finished ones when they are half of it."""
FLOAT_MAX_SAMPLES = 4
"""Up to this many samples on the CPU, a ``KinematicTree`` with fixed coupling is solved on NumPy floats
(``least_squares_floats``): the same iteration without per-op torch overhead."""


@dataclass
class _Outputs:
    """The finished samples' values, written at their places in the batch as samples leave the working set."""

    theta: Tensor
    cost: Tensor
    gradient: Tensor
    iterations: Tensor
    converged: Tensor
    held: Tensor

    @staticmethod
    def like(theta: Tensor, cost: Tensor) -> _Outputs:
        count = theta.shape[0]
        return _Outputs(
            torch.empty_like(theta),
            torch.empty_like(cost),
            torch.empty_like(theta),
            torch.zeros(count, dtype=torch.int32, device=theta.device),
            torch.zeros(count, dtype=torch.bool, device=theta.device),
            torch.zeros_like(theta, dtype=torch.bool),  # set at the end
        )

    def put(
        self, index: Tensor, theta: Tensor, cost: Tensor, gradient: Tensor, iterations: Tensor, converged: Tensor
    ) -> None:
        for name, value in zip(self.__annotations__, (theta, cost, gradient, iterations, converged), strict=False):
            getattr(self, name).index_copy_(0, index, value)


def links_and_jacobian(model: Any, theta: Tensor, jacobian: bool = True) -> tuple[Tensor, Tensor | None]:
    """The model's tip (link) positions ``(N, L, 3)`` and, with ``jacobian``, their Jacobian ``(N, L, 3, D)``,
    from one pass where the model has ``tips_and_entries`` (``protocol.JacobianEntries``)."""
    if not jacobian:
        return model(theta), None
    if hasattr(model, "tips_and_entries"):
        tips, entries = model.tips_and_entries(theta)
        count, dof = theta.shape
        dense = entries.new_zeros(count, tips.shape[1] * tips.shape[2] * dof)
        dense.index_copy_(1, model.jacobian_entries, entries)
        return tips, dense.view(count, tips.shape[1], tips.shape[2], dof)
    return model(theta), model.jacobian(theta)


def problem_cost(terms: Sequence[Term], links: Tensor, theta: Tensor) -> Tensor:
    """``(N,)`` the sum of the terms' costs at link positions ``(N, L, 3)`` and joints ``(N, D)``
    (differentiable: what the implicit gradient differentiates twice)."""
    return sum(term.residual(links, None, theta).cost() for term in terms)


def _measure(
    terms: Sequence[Term], links: Tensor, jacobian: Tensor, theta: Tensor, forces: bool = False
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """The cost ``(N,)``, the gradient g ``(N, D)``, the Gauss-Newton matrix H ``(N, D, D)`` and, with ``forces``,
    the weighted residuals gathered on the links ``(N, L, 3)`` (``LinkResidual.forces``; else None)."""
    count, dof = theta.shape
    cost = theta.new_zeros(count)
    gradient = theta.new_zeros(count, dof)
    normal = theta.new_zeros(count, dof, dof)
    force = links.new_zeros(links.shape) if forces else None
    for term in terms:
        residual = term.residual(links, jacobian, theta)
        cost = cost + residual.cost()
        weight = residual.reweighted()  # (N, G)
        if residual.jacobian is None:  # the joints themselves
            values, diagonal = residual.values.reshape(count, dof), weight.reshape(count, dof)
            gradient = gradient + diagonal * values
            normal = normal + torch.diag_embed(diagonal)
            continue
        root = weight.sqrt()[..., None]  # (N, G, 1)
        rows = (residual.jacobian * root[..., None]).reshape(count, -1, dof)  # W^1/2 J (N, G k, D)
        weighted = (residual.values * root).reshape(count, -1, 1)  # W^1/2 r
        gradient = gradient + (rows.mT @ weighted)[..., 0]
        normal = normal + rows.mT @ rows
        if force is not None:
            force = force + term.forces(residual.values * weight[..., None], links.shape[1])
    return cost, gradient, normal, force


def _evaluate(
    model: Any, curvature: TreeCurvature | None, terms: Sequence[Term], theta: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """The cost, gradient and Gauss-Newton matrix at ``theta`` (``_measure``) and, with ``curvature``, the
    kinematics' curvature term ``(N, D, D)`` (``least_squares_curvature``; else None)."""
    if curvature is None:
        links, jacobian = links_and_jacobian(model, theta)
        return _measure(terms, links, jacobian, theta)
    links, jacobian, columns, axes = curvature.kinematics(model, theta)
    cost, gradient, normal, force = _measure(terms, links, jacobian, theta, forces=True)
    return cost, gradient, normal, curvature.curvature(columns, axes, force)


def _solve(system: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """``system^-1 rhs`` for ``(N, D, D)`` positive definite systems (0 where one is not, to rounding) and
    ``(N,)`` whether each was (``solve_spd`` gives 0 for a system that is not; a zero ``rhs`` counts as one)."""
    solution = solve_spd(system.permute(1, 2, 0), rhs.T).T
    return solution, (solution != 0).any(-1) | (rhs == 0).all(-1)


def _step(
    normal: Tensor,
    curvature: Tensor | None,
    gradient: Tensor,
    theta: Tensor,
    lower: Tensor,
    upper: Tensor,
    damping: Tensor,
    held: Tensor,
    passes: int,
) -> tuple[Tensor, Tensor]:
    """The projected damped step's candidate joints ``(N, D)`` and the joints it holds ``(N, D)`` (module
    docstring): each pass puts the free joints that the solved step carries past a bound on that bound. The
    step is on ``normal + curvature`` where that damped system is positive definite, on ``normal`` elsewhere."""
    eps = torch.finfo(theta.dtype).eps
    fixed = torch.zeros_like(theta)  # the step of the held joints: 0, or onto the bound they would cross
    model = normal if curvature is None else normal + curvature
    for _ in range(passes):
        free = (~held).to(theta.dtype)
        diagonal = normal.diagonal(dim1=-2, dim2=-1)
        scale = (diagonal * free).sum(-1) / free.sum(-1).clamp_min(1.0)
        mask = free[:, :, None] * free[:, None, :]
        shift = torch.diag_embed(free * (damping * scale + eps)[:, None] + (1.0 - free))
        rhs = -(gradient + (model @ fixed[..., None])[..., 0]) * free
        solved, definite = _solve(model * mask + shift, rhs)
        if curvature is not None and (theta.device.type != "cpu" or not bool(definite.all())):
            model = torch.where(definite[:, None, None], model, normal)  # Gauss-Newton from here on
            rhs = -(gradient + (model @ fixed[..., None])[..., 0]) * free
            solved = torch.where(definite[:, None], solved, _solve(model * mask + shift, rhs)[0])
        step = torch.where(held, fixed, solved)
        moved = theta + step
        crossing = ~held & ((moved < lower) | (moved > upper))
        if theta.device.type == "cpu" and not bool(crossing.any()):
            break
        fixed = torch.where(crossing, torch.minimum(torch.maximum(moved, lower), upper) - theta, fixed)
        held = held | crossing
    return torch.minimum(torch.maximum(theta + step, lower), upper), held


def solve_least_squares(
    model: Any,
    terms: Sequence[Term],
    initial: Tensor,
    lower: Tensor,
    upper: Tensor,
    *,
    held: Tensor | None = None,
    settings: LeastSquaresSettings | None = None,
) -> LeastSquaresSolution:
    """Minimize the sum of ``terms`` over the joints of ``model`` inside ``lower`` <= theta <= ``upper``.

    Args:
        model: a model whose tips are the links the terms read (``model(q)`` -> ``(N, L, 3)``, ``jacobian``),
            e.g. a ``KinematicTree`` over those links.
        terms: the residual terms (``LinkResidual``, ``JointResidual`` or any ``Term``).
        initial: ``(N, D)`` the starting joints (projected onto the limits).
        lower, upper: ``(D,)`` the limits (+-inf where none).
        held: ``(D,)`` bool, joints held at their initial value throughout.
        settings: ``LeastSquaresSettings``.

    Returns:
        ``LeastSquaresSolution``, without a graph (run under ``torch.no_grad``).
    """
    settings = settings or LeastSquaresSettings()
    if initial.shape[0] <= FLOAT_MAX_SAMPLES and initial.device.type == "cpu":
        from .least_squares_floats import float_tree, solve_few

        tree = float_tree(model)
        if tree is not None and all(isinstance(term, (LinkResidual, JointResidual)) for term in terms):
            return solve_few(tree, terms, initial, lower, upper, held, settings)
    with torch.no_grad():
        theta = torch.minimum(torch.maximum(initial.detach(), lower), upper)
        count, dof = theta.shape
        always = torch.zeros(dof, dtype=torch.bool, device=theta.device) if held is None else held
        always = always.expand(count, dof)
        second = settings.second_order and all(isinstance(term, (LinkResidual, JointResidual)) for term in terms)
        geometry = tree_curvature(model, theta) if second else None
        cost, gradient, normal, curvature = _evaluate(model, geometry, terms, theta)
        damping = torch.full_like(cost, settings.damping)
        floor = max(settings.damping_min, 10.0 * torch.finfo(theta.dtype).eps)
        iterations = torch.zeros(count, dtype=torch.int32, device=theta.device)
        converged = torch.zeros(count, dtype=torch.bool, device=theta.device)
        active = torch.ones(count, dtype=torch.bool, device=theta.device)
        columns = torch.arange(count, device=theta.device)  # the working samples' places in the batch
        out = _Outputs.like(theta, cost)
        compact = all(hasattr(term, "select") for term in terms)
        for _ in range(settings.max_iterations):
            bound = always | ((theta <= lower) & (gradient > 0)) | ((theta >= upper) & (gradient < 0))
            small = torch.where(bound, 0.0, gradient).abs().amax(-1) <= settings.gradient_tolerance
            converged |= active & small
            active &= ~small
            remaining = int(active.sum())
            if remaining == 0:
                break
            if compact and 2 * remaining <= active.shape[0] and active.shape[0] >= COMPACT_MIN_SAMPLES:
                finished = (~active).nonzero()[:, 0]
                out.put(
                    columns[finished], *(value[finished] for value in (theta, cost, gradient, iterations, converged))
                )
                keep = active.nonzero()[:, 0]
                theta, cost, gradient, normal, damping, iterations, converged, always, active, columns = (
                    value[keep]
                    for value in (
                        theta,
                        cost,
                        gradient,
                        normal,
                        damping,
                        iterations,
                        converged,
                        always,
                        active,
                        columns,
                    )
                )
                terms = [term.select(keep) for term in terms]
                bound = bound[keep]
                curvature = None if curvature is None else curvature[keep]
            candidate, _ = _step(
                normal, curvature, gradient, theta, lower, upper, damping, bound, settings.projection_passes
            )
            new_cost, new_gradient, new_normal, new_curvature = _evaluate(model, geometry, terms, candidate)
            accept = active & (new_cost < cost)
            tiny_step = (candidate - theta).abs().amax(-1) <= settings.step_tolerance
            flat = active & ((cost - new_cost).abs() <= settings.cost_tolerance * cost)
            stuck = active & ~accept & (damping >= settings.damping_max)
            theta = torch.where(accept[:, None], candidate, theta)
            cost = torch.where(accept, new_cost, cost)
            gradient = torch.where(accept[:, None], new_gradient, gradient)
            normal = torch.where(accept[:, None, None], new_normal, normal)
            if curvature is not None:
                curvature = torch.where(accept[:, None, None], new_curvature, curvature)
            factor = torch.where(accept, settings.damping_decrease, settings.damping_increase)
            damping = torch.where(active, (damping * factor).clamp(floor, settings.damping_max), damping)
            iterations += active.to(torch.int32)
            done = active & (tiny_step | flat | stuck)
            converged |= done
            active &= ~done
        out.put(columns, theta, cost, gradient, iterations, converged)
        at_lower, at_upper = (out.theta <= lower) & (out.gradient >= 0), (out.theta >= upper) & (out.gradient <= 0)
        out.held = at_lower | at_upper | (False if held is None else held)
    return LeastSquaresSolution(out.theta, out.cost, out.iterations, out.converged, out.held)
