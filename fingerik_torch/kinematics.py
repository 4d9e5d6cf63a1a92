"""The planar finger's formulas (eqs 2-5), one place: tensor kernels without state or checks, their
Python-float twin, and the 2 x 2 solve.

Geometry broadcasts against the angles: ``lengths`` is ``(..., 3)`` and ``coupling`` ``(...)``,
so one finger uses shapes ``(3,)`` and ``()``, and a hand of F fingers ``(F, 3)`` and ``(F,)``
against angles ``(..., F, 2)``. Every tensor function works in any float dtype, on any device, and
is differentiable in the angles and the geometry.

The link phases are theta1 + rate_i theta2 with rates (0, 1, 1 + lambda) (``link_rates``); the fingertip
(eqs 2-3) is sum_i l_i (cos, sin)(phase_i). Two contractions of these sums serve two kinds of caller:

* ``fingertip`` and ``fingertip_jacobian`` write the sums out elementwise, from ``lengths`` and
  ``coupling`` as they are (a learnable geometry keeps its gradient); elementwise ops are the fastest
  form for large batches, of a finger or a hand.
* ``tip_and_turned_jacobian`` forms both at once as [cos phases; sin phases] @ arms from constants made
  once (``link_rates``, ``link_arms``; ``workspace.constants.FingerConstants`` caches them per finger):
  seven ops, for the solvers' iterations.

``FingerFloats`` is the same fingertip and Jacobian on Python floats, for ``solve_exact``'s latency path (a few
targets, where a tensor op's overhead would dominate). ``solve_2x2`` is the one 2 x 2 solve (the SPD solves of the
least-squares core, the implicit gradients).
"""

from __future__ import annotations

import math
from typing import TypeVar

import torch
from torch import Tensor

__all__ = [
    "QUARTER_TURN",
    "FingerFloats",
    "fingertip",
    "fingertip_jacobian",
    "jacobian_determinant",
    "joint_angles",
    "link_arms",
    "link_rates",
    "posture",
    "proximal_frame_tip",
    "solve_2x2",
    "stretch_deficit",
    "tip_and_turned_jacobian",
]

QUARTER_TURN = ((0.0, -1.0), (1.0, 0.0))
"""R, the rotation by +90 degrees: J = R M for the M of ``tip_and_turned_jacobian``."""

Number = TypeVar("Number", Tensor, float)


def _phases(theta: Tensor, coupling: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    theta1, theta2 = theta[..., 0], theta[..., 1]
    return theta1, theta1 + theta2, theta1 + (1.0 + coupling) * theta2


def fingertip(theta: Tensor, lengths: Tensor, coupling: Tensor) -> Tensor:
    """Fingertip position, eqs 2-3.

    Args:
        theta: ``(..., 2)`` joint angles (theta1, theta2) in radians.
        lengths: ``(..., 3)`` link lengths (l1, l2, l3) in metres.
        coupling: ``(...)`` lambda of eq. 1.

    Returns:
        ``(..., 2)`` fingertip (x_f, y_f) in metres.
    """
    phase1, phase2, phase3 = _phases(theta, coupling)
    l1, l2, l3 = lengths.unbind(-1)
    x = l1 * torch.cos(phase1) + l2 * torch.cos(phase2) + l3 * torch.cos(phase3)  # eq. 2
    y = l1 * torch.sin(phase1) + l2 * torch.sin(phase2) + l3 * torch.sin(phase3)  # eq. 3
    return torch.stack((x, y), dim=-1)


def fingertip_jacobian(theta: Tensor, lengths: Tensor, coupling: Tensor) -> Tensor:
    """Analytic Jacobian d(x_f, y_f) / d(theta1, theta2) of eqs 2-3.

    Returns:
        ``(..., 2, 2)``: rows (x, y), columns (theta1, theta2).
    """
    phase1, phase2, phase3 = _phases(theta, coupling)
    l1, l2, l3 = lengths.unbind(-1)
    cos1, cos2, cos3 = torch.cos(phase1), torch.cos(phase2), torch.cos(phase3)
    sin1, sin2, sin3 = torch.sin(phase1), torch.sin(phase2), torch.sin(phase3)
    l3_coupled = l3 * (1.0 + coupling)
    x_dot1 = -(l1 * sin1 + l2 * sin2 + l3 * sin3)  # -y_f
    y_dot1 = l1 * cos1 + l2 * cos2 + l3 * cos3  # x_f
    x_dot2 = -(l2 * sin2 + l3_coupled * sin3)
    y_dot2 = l2 * cos2 + l3_coupled * cos3
    return torch.stack((torch.stack((x_dot1, x_dot2), -1), torch.stack((y_dot1, y_dot2), -1)), -2)


def link_rates(coupling: Tensor) -> Tensor:
    """``(..., 3)`` d phase_i / d theta2 = (0, 1, 1 + lambda): the link phases are theta1 + rates theta2."""
    return torch.stack((torch.zeros_like(coupling), torch.ones_like(coupling), 1.0 + coupling), dim=-1)


def link_arms(lengths: Tensor, coupling: Tensor) -> Tensor:
    """``(..., 3, 2)``: columns (l1, l2, l3) and (0, l2, (1 + lambda) l3), the arms of the fingertip and of
    d tip / d theta2 (``tip_and_turned_jacobian``)."""
    return torch.stack((lengths, lengths * link_rates(coupling)), dim=-1)


def tip_and_turned_jacobian(theta: Tensor, rates: Tensor, arms: Tensor) -> tuple[Tensor, Tensor]:
    """The fingertip ``(..., 2)`` (eqs 2-3) and M ``(..., 2, 2)`` = R^T J, R the quarter turn (``QUARTER_TURN``).

    M = [cos phases; sin phases] @ arms: its first column is the tip (d tip / d theta1 = R tip), its
    second R^T d tip / d theta2, so that J^T J = M^T M and J^T r = M^T R^T r without J itself.

    Args:
        theta: ``(..., 2)`` joint angles.
        rates: ``(..., 3)`` ``link_rates(coupling)``; arms: ``(..., 3, 2)`` ``link_arms(lengths, coupling)``,
            in theta's dtype, broadcasting against it.
    """
    phases = torch.addcmul(theta[..., :1], theta[..., 1:], rates)  # (..., 3)
    matrix = torch.stack((torch.cos(phases), torch.sin(phases)), dim=-2) @ arms  # (..., 2, 2)
    return matrix[..., 0], matrix


def proximal_frame_tip(theta2: Tensor, lengths: Tensor, coupling: Tensor) -> tuple[Tensor, Tensor]:
    """g(theta2) = (g_x, g_y), the fingertip at theta1 = 0 (eqs 2-3), i.e. in the frame of the proximal
    link: the fingertip is exp(i theta1) g(theta2). ``theta2`` ``(...)`` against ``lengths`` ``(..., 3)``."""
    l1, l2, l3 = lengths.unbind(-1)
    coupled = (1.0 + coupling) * theta2
    return l2 * torch.cos(theta2) + l3 * torch.cos(coupled) + l1, l2 * torch.sin(theta2) + l3 * torch.sin(coupled)


def solve_2x2(a: Number, b: Number, c: Number, d: Number, u: Number, v: Number) -> tuple[Number, Number, Number]:
    """[[a, b], [c, d]]^-1 (u, v) by Cramer's rule, and the determinant ad - bc: ``(x, y, determinant)``.

    Tensors (broadcasting, any dtype; inf or NaN where the determinant is 0) or Python floats (the
    determinant must not be 0: Python raises ``ZeroDivisionError``), with the same arithmetic.
    """
    determinant = a * d - b * c
    return (d * u - b * v) / determinant, (a * v - c * u) / determinant, determinant


class FingerFloats:
    """One finger's fingertip and Jacobian (eqs 2-3) on Python floats, the twin of ``fingertip``,
    ``fingertip_jacobian`` and ``proximal_frame_tip`` (same arithmetic, float64)."""

    __slots__ = ("arm", "coupling", "l1", "l2", "l3", "rate")

    def __init__(self, l1: float, l2: float, l3: float, coupling: float) -> None:
        self.l1, self.l2, self.l3, self.coupling = l1, l2, l3, coupling
        self.rate = 1.0 + coupling  # d phase3 / d theta2
        self.arm = l3 * (1.0 + coupling)

    def __repr__(self) -> str:
        return f"FingerFloats(l1={self.l1!r}, l2={self.l2!r}, l3={self.l3!r}, coupling={self.coupling!r})"

    def tip_and_jacobian(self, theta1: float, theta2: float) -> tuple[float, float, tuple[float, float, float, float]]:
        """The fingertip (x, y) (eqs 2-3) and J = ((dx/dtheta1, dx/dtheta2), (dy/dtheta1, dy/dtheta2)), flat."""
        phase2, phase3 = theta1 + theta2, theta1 + self.rate * theta2
        cos1, sin1 = math.cos(theta1), math.sin(theta1)
        cos2, sin2 = math.cos(phase2), math.sin(phase2)
        cos3, sin3 = math.cos(phase3), math.sin(phase3)
        x = self.l1 * cos1 + self.l2 * cos2 + self.l3 * cos3  # eq. 2
        y = self.l1 * sin1 + self.l2 * sin2 + self.l3 * sin3  # eq. 3
        return x, y, (-y, -(self.l2 * sin2 + self.arm * sin3), x, self.l2 * cos2 + self.arm * cos3)

    def proximal_frame_tip(self, theta2: float) -> tuple[float, float]:
        """g(theta2), the fingertip at theta1 = 0 (``proximal_frame_tip``)."""
        coupled = self.rate * theta2
        g_x = self.l2 * math.cos(theta2) + self.l3 * math.cos(coupled) + self.l1
        return g_x, self.l2 * math.sin(theta2) + self.l3 * math.sin(coupled)


def joint_angles(theta: Tensor, coupling: Tensor) -> Tensor:
    """All three joints ``(..., 3)`` = (theta1, theta2, theta3 = lambda * theta2), eq. 4."""
    return torch.cat((theta, coupling[..., None] * theta[..., 1:]), dim=-1)


def posture(theta: Tensor, coupling: Tensor) -> Tensor:
    """Posture ``(...)`` theta_f = theta1 + (1 + lambda) theta2, eq. 5."""
    return theta[..., 0] + (1.0 + coupling) * theta[..., 1]


def stretch_deficit(theta2: Tensor, lengths: Tensor, coupling: Tensor) -> Tensor:
    """``sqrt(r_max^2 - abs(g(theta2))^2)``, written without cancellation.

    With g(t) = l1 + l2 exp(i t) + l3 exp(i (1 + lambda) t) (the tip at theta1 = 0),
    r_max^2 - abs(g)^2 = 4 (l1 l2 sin^2(t/2) + l1 l3 sin^2((1+lambda) t/2) + l2 l3 sin^2(lambda t/2)).
    It grows linearly from 0 at theta2 = 0, where abs(g) itself is flat, and increases strictly
    up to the singular angle theta2*.
    """
    l1, l2, l3 = lengths.unbind(-1)
    terms = (
        l1 * l2 * torch.sin(0.5 * theta2) ** 2
        + l1 * l3 * torch.sin(0.5 * (1.0 + coupling) * theta2) ** 2
        + l2 * l3 * torch.sin(0.5 * coupling * theta2) ** 2
    )
    return 2.0 * torch.sqrt(terms)


def jacobian_determinant(theta2: Tensor, lengths: Tensor, coupling: Tensor) -> Tensor:
    """det J = -(1/2) d abs(g)^2 / d theta2, which depends on theta2 alone:
    l1 l2 sin t + l1 l3 (1+lambda) sin((1+lambda) t) + l2 l3 lambda sin(lambda t).

    It is positive just above theta2 = 0 and vanishes at theta2 = 0 and at theta2*.
    """
    l1, l2, l3 = lengths.unbind(-1)
    return (
        l1 * l2 * torch.sin(theta2)
        + l1 * l3 * (1.0 + coupling) * torch.sin((1.0 + coupling) * theta2)
        + l2 * l3 * coupling * torch.sin(coupling * theta2)
    )
