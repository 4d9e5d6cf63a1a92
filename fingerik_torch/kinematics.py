"""Pure tensor kernels of the coupled finger (eqs 2-5), without state or checks.

Geometry broadcasts against the angles: ``lengths`` is ``(..., 3)`` and ``coupling`` ``(...)``,
so one finger uses shapes ``(3,)`` and ``()``, and a hand of F fingers ``(F, 3)`` and ``(F,)``
against angles ``(..., F, 2)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "fingertip",
    "fingertip_jacobian",
    "jacobian_determinant",
    "joint_angles",
    "posture",
    "stretch_deficit",
]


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
