"""A bounded least-squares problem: its residual terms, its settings and its solution (``solve_least_squares``).

A problem is a list of terms. Each term gives, from the positions of the model's links ``(N, L, 3)``,
their Jacobians ``(N, L, 3, D)`` and the joints theta ``(N, D)``, a ``Residual``: G groups of k
residuals r_g ``(N, G, k)``, their Jacobian ``(N, G, k, D)`` (or None: the joints themselves), a weight
w_g >= 0 per group and an optional Huber threshold delta. The batched solver (``least_squares``) and its
path on NumPy floats (``least_squares_floats``) both read these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol

import torch
from torch import Tensor

from .._checks import check_count

__all__ = ["JointResidual", "LeastSquaresSettings", "LeastSquaresSolution", "LinkResidual", "Residual", "Term"]


@dataclass(frozen=True)
class LeastSquaresSettings:
    """Settings of ``solve_least_squares``; ``LeastSquaresSettings.of(**options)`` rejects unknown keys.

    Attributes:
        damping: initial mu, relative to the mean diagonal of the Gauss-Newton matrix over the free joints.
        damping_increase, damping_decrease: factors on mu after a rejected (> 1) / accepted (in (0, 1]) step.
        damping_min, damping_max: bounds of mu; a sample whose mu reaches ``damping_max`` stops (converged).
        max_iterations: steps per sample (0 returns the projected initial joints).
        cost_tolerance: a step that changes the cost by at most this fraction (either way) ends a sample.
        gradient_tolerance: a projected gradient within this (cost per radian) ends a sample.
        step_tolerance: a step within this (radians) ends a sample.
        projection_passes: solves per step at most, each putting the joints that left their range on it.
        second_order: add the residual-weighted second derivatives of the link positions to the Gauss-Newton
            matrix (a Newton step on the kinematics, where the residuals do not vanish at the minimum), on the
            Gauss-Newton matrix alone where that damped sum is not positive definite.
    """

    damping: float = 1e-3
    damping_increase: float = 10.0
    damping_decrease: float = 0.1
    damping_min: float = 1e-9
    damping_max: float = 1e8
    max_iterations: int = 100
    cost_tolerance: float = 1e-10
    gradient_tolerance: float = 1e-12
    step_tolerance: float = 1e-10
    projection_passes: int = 4
    second_order: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.damping_min <= self.damping <= self.damping_max:
            raise ValueError(
                "LeastSquaresSettings needs 0 < damping_min <= damping <= damping_max, got "
                f"{self.damping_min}, {self.damping}, {self.damping_max}"
            )
        if not self.damping_increase > 1.0:
            raise ValueError(f"LeastSquaresSettings.damping_increase must be > 1, got {self.damping_increase}")
        if not 0.0 < self.damping_decrease <= 1.0:
            raise ValueError(f"LeastSquaresSettings.damping_decrease must be in (0, 1], got {self.damping_decrease}")
        check_count("LeastSquaresSettings.max_iterations", self.max_iterations, minimum=0)
        check_count("LeastSquaresSettings.projection_passes", self.projection_passes, minimum=1)
        for name in ("cost_tolerance", "gradient_tolerance", "step_tolerance"):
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
        square = self.values.square().sum(-1)  # (N, G)
        if self.huber is None:
            return (self.weight * square).sum(-1)
        delta = self.huber
        distance = torch.where(square > delta * delta, square, delta * delta).sqrt()
        loss = torch.where(square > delta * delta, distance - 0.5 * delta, 0.5 * square / delta)
        return (self.weight * loss).sum(-1)

    def reweighted(self) -> Tensor:
        """``(N, G)`` the group weights W_g of the Gauss-Newton model at the current residuals."""
        if self.huber is None:
            return 2.0 * self.weight
        distance = self.values.square().sum(-1).sqrt()
        return self.weight / torch.clamp_min(distance, self.huber)


class Term(Protocol):
    """One residual term of a problem (optionally with ``select(index)``, the term of some samples, which
    lets the loop drop finished samples from its working set)."""

    def residual(self, links: Tensor, jacobian: Tensor | None, theta: Tensor) -> Residual:
        """The term at link positions ``(N, L, 3)``, their Jacobian ``(N, L, 3, D)`` (None: the values only)
        and joints ``(N, D)``."""
        ...


@dataclass
class LinkResidual:
    """r_g = p(task_g) - p(origin_g) - target_g (``origin`` None: r_g = p(task_g) - target_g), by group of
    3 (the distance) or, ``per_coordinate``, of 1 (each coordinate on its own, as SmoothL1Loss of positions).

    Attributes:
        task, origin: ``(G,)`` long indices into the model's links.
        target: ``(N, G, 3)``; weight: ``(N, G)`` (repeated over the coordinates when ``per_coordinate``).
    """

    task: Tensor
    origin: Tensor | None
    target: Tensor
    weight: Tensor
    huber: float | None = None
    per_coordinate: bool = False

    def residual(self, links: Tensor, jacobian: Tensor | None, theta: Tensor) -> Residual:
        values = links.index_select(1, self.task) - self.target
        derivative = None if jacobian is None else jacobian.index_select(1, self.task)
        if self.origin is not None:
            values = values - links.index_select(1, self.origin)
            if derivative is not None:
                derivative = derivative - jacobian.index_select(1, self.origin)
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
    """Per sample: joints ``(N, D)``, the cost ``(N,)``, iterations ``(N,)`` int32, converged ``(N,)`` bool and
    ``held`` ``(N, D)`` bool (the joints held at the end: on an active bound or held throughout)."""

    theta: Tensor
    cost: Tensor
    iterations: Tensor
    converged: Tensor
    held: Tensor
