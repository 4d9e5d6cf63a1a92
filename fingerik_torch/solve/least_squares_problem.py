"""A bounded least-squares problem: its residual terms, its settings and its solution (``solve_least_squares``).

A problem is a list of terms. Each term gives, from the positions of the model's links ``(N, L, 3)``,
their Jacobians ``(N, L, 3, D)`` and the joints theta ``(N, D)``, a ``Residual``: G groups of k
residuals r_g ``(N, G, k)``, their Jacobian ``(N, G, k, D)`` (or None: the joints themselves), a weight
w_g >= 0 per group and an optional Huber threshold delta; a ``LinkResidual`` may also carry a tolerance,
within which its groups count as met (a unit whose counted groups all are stops). ``Units`` / ``units_of``
split the joints into units that no residual group couples (from the model's tips and the terms' links),
each solved as its own problem. The batched solver (``least_squares``) and its path on NumPy floats
(``least_squares_floats``) both read these.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol

import torch
from torch import Tensor

from .._checks import check_count
from ..tree.protocol import KinematicModel
from .structure import structure_of

__all__ = [
    "JOINT_SCALE_MIN",
    "JointResidual",
    "LeastSquaresSettings",
    "LeastSquaresSolution",
    "LinkResidual",
    "Residual",
    "SelectableTerm",
    "Term",
    "Units",
    "group_units",
    "squared_norms",
    "tip_units",
    "units_of",
]


JOINT_SCALE_MIN = 1e-3
"""With ``damping_scale="joint"``, a joint's damping scale is at least this fraction of its unit's mean diagonal."""
PREDICTED_AFTER = 1e-6
"""With ``LeastSquaresSettings.predicted_tolerance``, a unit's step is tested only after an accepted step that lowered
its cost by at most this fraction of it: Newton's steps converge quadratically, so the step after a larger decrease
is not flat to rounding, and the test's cost per step is spared until the end."""


@dataclass(frozen=True)
class LeastSquaresSettings:
    """Settings of ``solve_least_squares``; ``LeastSquaresSettings.of(**options)`` rejects unknown keys.

    Attributes:
        damping: initial mu, relative to the mean diagonal of the Gauss-Newton matrix over the free joints.
        unit_damping: each unit's initial mu in place of ``damping`` (in the units' order, ``Units``), or None.
        damping_increase, damping_decrease: factors on mu after a rejected (> 1) / accepted (in (0, 1]) step.
        damping_min, damping_max: bounds of mu; a unit whose mu reaches ``damping_max`` stops (converged).
        max_iterations: steps per sample (0 returns the projected initial joints).
        cost_tolerance: a step that changes a unit's cost by at most this fraction (either way) ends the unit,
            unless a group of a term with a tolerance came closer by more than this fraction of its own.
        predicted_tolerance: where > 0, a unit whose step d changes its cost to first order by at most this
            fraction of it, abs(g^T d), also ends, at its joints and before the step is evaluated (not a unit with
            a group of a term with a tolerance: it stops on that or on the flat cost; tested after a step that
            lowered its cost by at most ``PREDICTED_AFTER`` of it). Where the model curves up
            along d (d^T (H + S) d >= 0), -g^T d bounds the decrease that the undamped model predicts,
            -g^T d - 1/2 d^T (H + S) d: for problems without a tolerance whose iteration ends at a minimum, where
            that last evaluation would only confirm it (``solve_least_squares`` problems, not a sequence's frames).
        gradient_tolerance: a projected gradient within this (cost per radian) ends a unit.
        step_tolerance: a step within this (radians) ends a unit.
        projection_passes: solves per step at most, each putting the joints that left their range on it.
        damping_scale: s of the damping mu s I: ``"mean"``, the mean diagonal of the Gauss-Newton matrix over a
            unit's free joints, or ``"joint"``, each joint's own diagonal entry, at least ``JOINT_SCALE_MIN`` of
            that mean (Marquardt's scaling: a joint that moves only a residual of small weight beside one of
            large weight still moves).
        second_order: add the residual-weighted second derivatives of the link positions to the Gauss-Newton
            matrix (a Newton step on the kinematics, where the residuals do not vanish at the minimum), on the
            Gauss-Newton matrix alone where that damped sum is not positive definite (a ``KinematicTree``
            with fixed coupling and ``jacobian="model"`` only).
        chunk_size: samples iterated at a time (None: 2^13 on the CPU, 2^20 on CUDA); finished samples make
            room for the next ones.
        jacobian: ``"model"`` (the model's Jacobian) or ``"differences"`` (forward differences of ``model(q)``,
            one evaluation per joint of the largest unit).
    """

    damping: float = 1e-3
    damping_increase: float = 10.0
    damping_decrease: float = 0.1
    damping_min: float = 1e-9
    damping_max: float = 1e8
    max_iterations: int = 100
    cost_tolerance: float = 1e-10
    predicted_tolerance: float = 0.0
    gradient_tolerance: float = 1e-12
    step_tolerance: float = 1e-10
    projection_passes: int = 4
    second_order: bool = True
    damping_scale: str = "mean"
    chunk_size: int | None = None
    jacobian: str = "model"
    unit_damping: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        dampings = (self.damping, *(self.unit_damping or ()))
        if not all(0.0 < self.damping_min <= value <= self.damping_max for value in dampings):
            raise ValueError(
                "LeastSquaresSettings needs 0 < damping_min <= damping, unit_damping <= damping_max, got "
                f"{self.damping_min}, {self.damping}, {self.unit_damping}, {self.damping_max}"
            )
        if not self.damping_increase > 1.0:
            raise ValueError(f"LeastSquaresSettings.damping_increase must be > 1, got {self.damping_increase}")
        if not 0.0 < self.damping_decrease <= 1.0:
            raise ValueError(f"LeastSquaresSettings.damping_decrease must be in (0, 1], got {self.damping_decrease}")
        check_count("LeastSquaresSettings.max_iterations", self.max_iterations, minimum=0)
        check_count("LeastSquaresSettings.projection_passes", self.projection_passes, minimum=1)
        check_count("LeastSquaresSettings.chunk_size", self.chunk_size, minimum=1, optional=True)
        if self.damping_scale not in ("mean", "joint"):
            raise ValueError(
                f"LeastSquaresSettings.damping_scale must be 'mean' or 'joint', got {self.damping_scale!r}"
            )
        if self.jacobian not in ("model", "differences"):
            raise ValueError(f"LeastSquaresSettings.jacobian must be 'model' or 'differences', got {self.jacobian!r}")
        for name in ("cost_tolerance", "predicted_tolerance", "gradient_tolerance", "step_tolerance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"LeastSquaresSettings.{name} must be a finite number >= 0, got {value!r}")

    @classmethod
    def of(cls, settings: LeastSquaresSettings | None = None, **options: Any) -> LeastSquaresSettings:
        """``settings`` (default: the defaults) with ``options`` replaced; unknown keys raise ``TypeError``."""
        names = [field.name for field in fields(cls)]
        unknown = sorted(set(options) - set(names))
        if unknown:
            raise TypeError(f"unknown least-squares option(s) {unknown}; valid options: {names}")
        return replace(settings or cls(), **options) if options else settings or cls()


def squared_norms(values: Tensor) -> Tensor:
    """``(N, G)`` abs(r_g)^2 of ``values`` ``(N, G, k)``, ``values.square().sum(-1)`` in the same order by
    elementwise adds (on the CPU a reduction over a last axis of 3 is several times slower)."""
    squares = values.square()
    total = squares[..., 0]
    for index in range(1, squares.shape[-1]):
        total = total + squares[..., index]
    return total


@dataclass
class Residual:
    """G groups of k residuals of N samples: ``values`` ``(N, G, k)``, their Jacobian ``(N, G, k, D)`` (None:
    the joints themselves, G k = D, the Jacobian the identity), ``weight`` ``(N, G)`` >= 0 and ``huber``
    (delta of a robust term, None for a quadratic one)."""

    values: Tensor
    jacobian: Tensor | None
    weight: Tensor
    huber: float | None = None

    def cost(self) -> Tensor:
        """``(N,)`` the term's cost (module docstring), differentiable (no NaN gradient at a zero residual)."""
        return self.group_cost().sum(-1)

    def group_cost(self, square: Tensor | None = None) -> Tensor:
        """``(N, G)`` each group's cost, w_g abs(r_g)^2 or w_g h(abs(r_g)); ``square``: abs(r_g)^2 where the caller
        holds it (``squared_norms(values)``)."""
        square = squared_norms(self.values) if square is None else square  # (N, G)
        if self.huber is None:
            return self.weight * square
        delta = self.huber
        distance = torch.where(square > delta * delta, square, delta * delta).sqrt()
        loss = torch.where(square > delta * delta, distance - 0.5 * delta, 0.5 * square / delta)
        return self.weight * loss

    def reweighted(self, square: Tensor | None = None) -> Tensor:
        """``(N, G)`` the group weights W_g of the Gauss-Newton model at the current residuals (``square``: as in
        ``group_cost``)."""
        if self.huber is None:
            return 2.0 * self.weight
        distance = (squared_norms(self.values) if square is None else square).sqrt()
        return self.weight / torch.clamp_min(distance, self.huber)


class Term(Protocol):
    """One residual term of a problem (optionally with ``select(index)``, the term of some samples, which
    lets the loop drop finished samples from its working set)."""

    def residual(self, links: Tensor, jacobian: Tensor | None, theta: Tensor) -> Residual:
        """The term at link positions ``(N, L, 3)``, their Jacobian ``(N, L, 3, D)`` (None: the values only)
        and joints ``(N, D)``."""
        ...


class SelectableTerm(Term, Protocol):
    """A term with ``select(index)``, the term of some samples, which lets the loop drop finished samples from
    its working set (``LinkResidual``, ``JointResidual``)."""

    def select(self, index: Tensor) -> SelectableTerm:
        """The term of the samples ``index``."""
        ...


@dataclass
class LinkResidual:
    """r_g = p(task_g) - p(origin_g) - target_g (``origin`` None: r_g = p(task_g) - target_g), by group of
    3 (the distance) or, ``per_coordinate``, of 1 (each coordinate on its own, as SmoothL1Loss of positions).

    Attributes:
        task, origin: ``(G,)`` long indices into the model's links.
        target: ``(N, G, 3)``; weight: ``(N, G)`` (repeated over the coordinates when ``per_coordinate``).
        tolerance: None, or the distance abs(r_g) within which a group is met: a unit whose groups of
            weight > 0 in such terms are all met stops (tip IK's SOLVED test).
    """

    task: Tensor
    origin: Tensor | None
    target: Tensor
    weight: Tensor
    huber: float | None = None
    per_coordinate: bool = False
    tolerance: float | None = None

    def residual(self, links: Tensor, jacobian: Tensor | None, theta: Tensor) -> Residual:
        values = links.index_select(1, self.task) - self.target
        derivative: Tensor | None = None
        if jacobian is not None:
            derivative = jacobian.index_select(1, self.task)
            if self.origin is not None:
                derivative = derivative - jacobian.index_select(1, self.origin)
        if self.origin is not None:
            values = values - links.index_select(1, self.origin)
        weight = self.weight
        if self.per_coordinate:
            values = values.reshape(values.shape[0], -1, 1)
            weight = weight.repeat_interleave(3, dim=-1)
            if derivative is not None:
                derivative = derivative.reshape(derivative.shape[0], -1, 1, derivative.shape[-1])
        return Residual(values, derivative, weight, self.huber)

    def select(self, index: Tensor) -> LinkResidual:
        """The term of the samples ``index``."""
        return replace(self, target=self.target[index], weight=self.weight[index])

    def forces(self, weighted: Tensor, links: int) -> Tensor:
        """``(N, links, 3)`` the groups' weighted residuals W_g r_g (``weighted``, as ``residual``'s values)
        gathered on the links, + on each task link and - on its origin: the term's second derivative through
        the link positions is sum_l force_l . d^2 p_l / dtheta^2."""
        weighted = weighted.reshape(weighted.shape[0], -1, 3)
        forces = weighted.new_zeros(weighted.shape[0], links, 3)
        forces.index_add_(1, self.task, weighted)
        if self.origin is not None:
            forces.index_add_(1, self.origin, -weighted)
        return forces


@dataclass
class JointResidual:
    """weight * |theta - target|^2: the term toward a previous solution. ``target`` ``(N, D)``, ``weight``
    ``(N,)`` or a number."""

    target: Tensor
    weight: Tensor | float

    def residual(self, links: Tensor, jacobian: Tensor | None, theta: Tensor) -> Residual:
        weight = torch.as_tensor(self.weight, dtype=theta.dtype, device=theta.device)
        weight = weight.reshape(-1, 1).expand(theta.shape[0], theta.shape[1])
        return Residual((theta - self.target)[..., None], None, weight, None)

    def select(self, index: Tensor) -> JointResidual:
        """The term of the samples ``index``."""
        weight = self.weight
        if isinstance(weight, Tensor) and weight.numel() > 1:
            weight = weight[index]
        return JointResidual(self.target[index], weight)


@dataclass
class LeastSquaresSolution:
    """Per sample: joints ``(N, D)``, the cost ``(N,)``, iterations ``(N,)`` int32, converged ``(N,)`` bool (every
    unit stopped by a test, not by ``max_iterations``) and ``held`` ``(N, D)`` bool (the joints held at the end:
    on an active bound or held throughout); the units: ``unit`` ``(D,)`` long, each joint's unit, and
    ``unit_converged`` ``(N, C)`` bool, whether each unit stopped by a test (within its terms' tolerance, or
    at a minimum: its gradient, step or change of cost below the tolerances, or its damping at the most);
    ``unit_iterations`` ``(N, C)`` int32, the iterations each unit stepped in (``iterations`` is their largest;
    None where a caller does not count them)."""

    theta: Tensor
    cost: Tensor
    iterations: Tensor
    converged: Tensor
    held: Tensor
    unit: Tensor
    unit_converged: Tensor
    unit_iterations: Tensor | None = None


@dataclass(frozen=True)
class Units:
    """The units of a problem's D joints (module docstring).

    Attributes:
        joint_unit: ``(D,)`` long, the unit of each joint, numbered 0, 1, ... by first joint.
        count: C, the number of units.
        blocks: the units by size b: ``(b, k)`` long, joint i of each of k units of b joints.
        block_units: ``(k,)`` long, the units of each block.
    """

    joint_unit: Tensor
    count: int
    blocks: tuple[Tensor, ...]
    block_units: tuple[Tensor, ...]

    @staticmethod
    def of(joint_unit: Sequence[int], device: torch.device) -> Units:
        """The units of labels ``joint_unit`` (any integers; renumbered by first joint), kept per labels and
        device (a solve of one target would otherwise build them at every call)."""
        return _units(tuple(joint_unit), torch.device(device))

    def reduce(self, values: Tensor, reduce: str) -> Tensor:
        """``(N, C)`` the sum or the max of ``values`` ``(N, D)`` over each unit's joints."""
        if self.count == 1:
            return values.sum(-1, keepdim=True) if reduce == "sum" else values.amax(-1, keepdim=True)
        out = values.new_zeros(values.shape[0], self.count)
        if reduce == "sum":
            return out.index_add_(1, self.joint_unit, values)
        return out.scatter_reduce_(1, self.joint_unit.expand_as(values), values, "amax")

    def spread(self, values: Tensor) -> Tensor:
        """``(N, D)`` each joint's unit's value of ``values`` ``(N, C)``."""
        return values if self.count == 1 else values.index_select(1, self.joint_unit)


@functools.lru_cache(maxsize=256)
def _units(joint_unit: tuple[int, ...], device: torch.device) -> Units:
    """``Units.of`` computed afresh."""
    numbering = {value: index for index, value in enumerate(dict.fromkeys(joint_unit))}
    labels = [numbering[value] for value in joint_unit]
    members: dict[int, list[int]] = {}
    for joint, unit in enumerate(labels):
        members.setdefault(unit, []).append(joint)
    by_size: dict[int, list[int]] = {}
    for unit, joints in members.items():
        by_size.setdefault(len(joints), []).append(unit)
    blocks = tuple(
        torch.tensor([[members[unit][i] for unit in units] for i in range(size)], dtype=torch.long, device=device)
        for size, units in by_size.items()
    )
    block_units = tuple(torch.tensor(units, dtype=torch.long, device=device) for units in by_size.values())
    return Units(torch.tensor(labels, dtype=torch.long, device=device), len(members), blocks, block_units)


def units_of(model: KinematicModel, terms: Sequence[Term], dof: int, device: torch.device) -> Units:
    """The units of ``terms`` on ``model``: the model's tips split its joints (``structure.structure_of``: the
    joints that move one tip share a unit), and a ``LinkResidual`` group with an origin joins the units of
    its two links. A problem with a term of another kind, or a model whose tips the probe cannot read, is
    one unit."""
    if dof == 0:
        return Units.of([], device)
    known = all(isinstance(term, (LinkResidual, JointResidual)) for term in terms)
    if not known or not hasattr(model, "jacobian") or not hasattr(model, "limits"):
        return Units.of([0] * dof, device)
    structure = structure_of(model)
    joint_units = int(structure.joint_unit.max()) + 1
    tip_unit = [unit if unit < joint_units else -1 for unit in structure.tip_unit.tolist()]
    parent = list(range(joint_units))  # the union-find over the model's units

    def root(unit: int) -> int:
        while parent[unit] != unit:
            unit = parent[unit]
        return unit

    for term in terms:
        if isinstance(term, LinkResidual) and term.origin is not None:
            for task, origin in zip(term.task.tolist(), term.origin.tolist(), strict=True):
                first, second = tip_unit[task], tip_unit[origin]
                if first >= 0 and second >= 0:
                    parent[root(first)] = root(second)
    return Units.of([root(unit) for unit in structure.joint_unit.tolist()], device)


def tip_units(model: KinematicModel, units: Units) -> Tensor:
    """``(T,)`` long the unit of each of the model's tips (C where no joint moves it)."""
    structure = structure_of(model).to(units.joint_unit.device)
    first = torch.full((structure.units,), units.count, dtype=torch.long, device=units.joint_unit.device)
    first.scatter_(0, structure.joint_unit.flip(0), units.joint_unit.flip(0))  # a joint of each model unit
    return first.index_select(0, structure.tip_unit)


def group_units(term: Term, units: Units, tip_unit: Tensor | None) -> Tensor:
    """``(G,)`` long the unit of each of ``term``'s residual groups (C: a group no joint moves)."""
    if isinstance(term, JointResidual):
        return units.joint_unit
    assert isinstance(term, LinkResidual) and tip_unit is not None
    unit = tip_unit.index_select(0, term.task)
    if term.origin is not None:
        unit = torch.minimum(unit, tip_unit.index_select(0, term.origin))  # joined (or one fixed link: C)
    return unit.repeat_interleave(3) if term.per_coordinate else unit
