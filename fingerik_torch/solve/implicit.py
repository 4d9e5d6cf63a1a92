"""Gradients of a solved IK by implicit differentiation (one Newton step re-attached to the graph).

At a solution, F(theta, p, phi) = fk(theta; phi) - p = 0, so the implicit function theorem gives

    d theta / d p = J^-1,    d theta / d phi = -J^-1 d fk / d phi,

with J = d fk / d theta. The solvers find theta* without a graph and return

    theta = theta* - (s - s.detach()),    s = J(theta*)^-1 (fk(theta*; phi) - p),

with theta* and J detached: the value is exactly theta*, and autograd through ``fk`` yields exactly
the two derivatives above, for the targets and for any learnable geometry of the finger, without a
hand-written backward. The gradient is first order (second derivatives are not those of theta(p)).

Only SOLVED targets with a regular Jacobian get a gradient. Unreachable, invalid and unconverged
targets get zero gradient, and so do targets on the singular circles, where d theta / d p does not
exist: those where J is singular to working precision, abs(det J) <= sqrt(eps) * ||J||_F^2 (a condition
number above about 1 / sqrt(eps); for the coupled finger theta2 within about 1e-7 rad of 0 or theta2*,
where theta2 itself is known only to about that precision).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..status import Status

__all__ = ["attach_implicit_gradient", "needs_gradient", "solve_2x2"]


def solve_2x2(matrix: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-form ``matrix^-1 rhs`` for ``(..., 2, 2)`` matrices and ``(..., 2)`` right-hand sides.

    Returns:
        ``(solution (..., 2), determinant (...))``; the solution is inf/NaN where the determinant is 0.
    """
    a, b, c, d = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 1, 0], matrix[..., 1, 1]
    u, v = rhs[..., 0], rhs[..., 1]
    determinant = a * d - b * c
    return torch.stack((d * u - b * v, a * v - c * u), dim=-1) / determinant[..., None], determinant


def needs_gradient(finger: Any, targets: Tensor) -> bool:
    """Whether autograd is on and the targets or any parameter of the finger require grad."""
    if not torch.is_grad_enabled():
        return False
    parameters = finger.parameters() if hasattr(finger, "parameters") else ()
    return targets.requires_grad or any(parameter.requires_grad for parameter in parameters)


def attach_implicit_gradient(finger: Any, theta: Tensor, targets: Tensor, status: Tensor) -> Tensor:
    """Re-attach a solution ``theta`` ``(..., 2)`` to the graph of ``targets`` and the finger's geometry.

    Args:
        finger: any finger with ``finger(theta)`` and ``finger.jacobian(theta)``.
        theta: ``(..., 2)`` solved joints (their graph, if any, is dropped).
        targets: ``(..., 2)`` the targets solved for, possibly requiring grad.
        status: ``(...)`` per-target ``Status``; only SOLVED targets get a gradient.

    Returns:
        ``(..., 2)`` equal in value to ``theta``, with the implicit gradient of the module docstring.
    """
    theta = theta.detach()
    with torch.no_grad():
        jacobian = finger.jacobian(theta)  # (..., 2, 2)
        determinant = jacobian[..., 0, 0] * jacobian[..., 1, 1] - jacobian[..., 0, 1] * jacobian[..., 1, 0]
        scale = jacobian.square().sum((-2, -1)) * torch.finfo(jacobian.dtype).eps ** 0.5
        differentiable = (status == Status.SOLVED) & (determinant.abs() > scale)
        identity = torch.eye(2, dtype=jacobian.dtype, device=jacobian.device)
        # singular or failed targets: solve with the identity so that no inf/NaN reaches backward
        jacobian = torch.where(differentiable[..., None, None], jacobian, identity)
    residual = finger(theta) - torch.where(targets.isfinite(), targets, 0.0)  # (..., 2)
    step, _ = solve_2x2(jacobian, residual)
    step = torch.where(differentiable[..., None], step, 0.0)
    return theta - (step - step.detach())
