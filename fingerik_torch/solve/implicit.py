"""Gradients of a solved IK by implicit differentiation: first-order reverse mode, the rest refused.

The solvers find theta* without a graph. At a solution the weighted residual of every tip vanishes,
r(theta*, p, phi) = fk(theta*; phi) - p = 0, and the implicit function theorem on the normal equations
J^T W r = 0 (J = d fk / d theta, W the tip weights) gives

    d theta / d p = (J^T W J)^-1 J^T W,    d theta / d phi = -(J^T W J)^-1 J^T W d fk / d phi,

which is J^-1 for a square system (the paper's finger) and the weighted least-squares map for an
over-determined one (e.g. a 1-joint finger and a 3-D tip). The solvers return theta* through
``_ImplicitSolution``, a ``torch.autograd.Function`` of the residual r = fk(theta*; phi) - p (built with
autograd, so gradients reach the targets and any learnable geometry or coupling of the model) whose
backward maps dL/dtheta = v to dL/dr = -W J (J^T W J)^-1 v.

Where no derivative exists the gradient is zero or truncated, never NaN:

* targets that are not SOLVED (UNREACHABLE, INVALID, NOT_CONVERGED) get zero gradient: for an
  unreachable target the least-squares point also moves with p, but the solvers do not differentiate
  it (its derivative would need the second derivatives of fk).
* the paper's planar fingers (2 x 2 systems, ``attach_implicit_gradient``): zero gradient where J is
  singular to working precision, abs(det J) <= sqrt(eps) ||J||_F^2 (condition number above about
  1 / sqrt(eps); theta2 within about 1e-7 rad of 0 or theta2*, where theta2 itself is known only to
  about that precision).
* whole-hand models (``attach_least_squares_gradient``): (J^T W J)^-1 J^T W is taken as the
  pseudo-inverse of W^1/2 J, with the singular values below sqrt(eps) times the largest dropped. At a
  singular pose the gradient keeps the regular directions; for a redundant model (more joints than
  weighted tip coordinates, or tips of weight 0) it is the minimum-norm joint change, the first step a
  solver warm-started at theta* takes towards the moved target.

Only first-order reverse mode is supported (``backward``, ``torch.autograd.grad``, ``torch.func.grad``,
``jacrev``, ``vjp``). Forward mode (``torch.func.jacfwd``, ``jvp``, ``torch.autograd.forward_ad``) raises
at the call, and a second derivative (``jacrev(jacrev(...))``, ``hessian``, backward through a gradient
taken with ``create_graph=True``) raises when it is taken, both with ``NotImplementedError``: the
derivatives above hold J fixed, so higher derivatives built on them would be silently wrong.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.autograd.forward_ad as forward_ad
from torch import Tensor

from ..status import Status

__all__ = ["attach_implicit_gradient", "attach_least_squares_gradient", "needs_gradient", "solve_2x2"]

FORWARD_MODE_REFUSED = (
    "forward-mode derivatives (torch.func.jacfwd / jvp, torch.autograd.forward_ad) of solved IK joints are "
    "not supported; use reverse mode (backward, torch.autograd.grad, torch.func.jacrev / vjp)"
)
SECOND_ORDER_REFUSED = (
    "second derivatives of solved IK joints (jacrev of jacrev, hessian, backward through a gradient taken "
    "with create_graph=True) are not supported; the implicit gradient is first order"
)


def solve_2x2(matrix: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-form ``matrix^-1 rhs`` for ``(..., 2, 2)`` matrices and ``(..., 2)`` right-hand sides.

    Returns:
        ``(solution (..., 2), determinant (...))``; the solution is inf/NaN where the determinant is 0.
    """
    a, b, c, d = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 1, 0], matrix[..., 1, 1]
    u, v = rhs[..., 0], rhs[..., 1]
    determinant = a * d - b * c
    return torch.stack((d * u - b * v, a * v - c * u), dim=-1) / determinant[..., None], determinant


def _traced(tensor: Tensor) -> bool:
    """Whether a ``torch.func`` transform or forward-mode AD follows ``tensor`` (whatever the grad mode)."""
    return torch._C._functorch.is_functorch_wrapped_tensor(tensor) or forward_ad.unpack_dual(tensor).tangent is not None


def needs_gradient(model: Any, targets: Tensor) -> bool:
    """Whether the solution must carry derivatives: autograd is on and the targets or any parameter of
    the model require grad, or a ``torch.func`` transform or forward-mode AD follows them (which the
    solution then refuses with a clear error instead of returning zeros)."""
    tensors = [targets, *(model.parameters() if hasattr(model, "parameters") else ())]
    if torch.is_grad_enabled() and any(tensor.requires_grad for tensor in tensors):
        return True
    return any(_traced(tensor) for tensor in tensors)


class _SecondOrderGuard(torch.autograd.Function):
    """The identity on a first-order gradient, whose own derivative raises (``SECOND_ORDER_REFUSED``).

    ``anchor`` (the residual the gradient was taken for) ties the output to the graph, so that the
    error comes when a second derivative is taken, not an unrelated "does not require grad".
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(gradient: Tensor, anchor: Tensor) -> Tensor:
        return gradient.clone()

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Tensor) -> None:
        pass

    @staticmethod
    def backward(ctx: Any, *_: Tensor) -> None:
        raise NotImplementedError(SECOND_ORDER_REFUSED)

    @staticmethod
    def jvp(ctx: Any, *_: Tensor) -> None:
        raise NotImplementedError(SECOND_ORDER_REFUSED)


class _ImplicitSolution(torch.autograd.Function):
    """theta* in value; the derivative of theta = theta* - M r in the residual r is -M (module docstring).

    ``adjoint(v)`` maps dL/dtheta ``(..., D)`` to dL/dr ``(..., *residual event)``, i.e. -M^T v.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(residual: Tensor, theta: Tensor, adjoint: Callable[[Tensor], Tensor]) -> Tensor:
        return theta.clone()

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Tensor) -> None:
        residual, _, adjoint = inputs
        ctx.adjoint = adjoint
        ctx.save_for_backward(residual)

    @staticmethod
    def backward(ctx: Any, gradient: Tensor) -> tuple[Tensor, None, None]:
        (residual,) = ctx.saved_tensors
        grad_residual = ctx.adjoint(gradient)
        if torch.is_grad_enabled():  # create_graph=True or a torch.func transform above this one
            grad_residual = _SecondOrderGuard.apply(grad_residual, residual)
        return grad_residual, None, None

    @staticmethod
    def jvp(ctx: Any, *_: Tensor) -> None:
        raise NotImplementedError(FORWARD_MODE_REFUSED)


def attach_implicit_gradient(finger: Any, theta: Tensor, targets: Tensor, status: Tensor) -> Tensor:
    """Re-attach a solution ``theta`` ``(..., 2)`` of a planar finger to the targets and the finger's geometry.

    Args:
        finger: any finger with ``finger(theta)`` -> ``(..., 2)`` and ``finger.jacobian(theta)`` -> ``(..., 2, 2)``.
        theta: ``(..., 2)`` solved joints (their graph, if any, is dropped).
        targets: ``(..., 2)`` the targets solved for, possibly requiring grad.
        status: ``(...)`` per-target ``Status``; only SOLVED targets get a gradient.

    Returns:
        ``(..., 2)`` equal in value to ``theta``, with the implicit gradient d theta / d p = J^-1 (and
        -J^-1 d fk / d phi for the geometry), zero at singular or failed targets.
    """
    theta = theta.detach()
    with torch.no_grad():
        jacobian = finger.jacobian(theta)  # (..., 2, 2)
        determinant = jacobian[..., 0, 0] * jacobian[..., 1, 1] - jacobian[..., 0, 1] * jacobian[..., 1, 0]
        scale = jacobian.square().sum((-2, -1)) * torch.finfo(jacobian.dtype).eps ** 0.5
        differentiable = (status == Status.SOLVED) & (determinant.abs() > scale)
        identity = torch.eye(2, dtype=jacobian.dtype, device=jacobian.device)
        # singular or failed targets: solve with the identity so that no inf/NaN reaches backward
        transposed = torch.where(differentiable[..., None, None], jacobian, identity).mT

    def adjoint(gradient: Tensor) -> Tensor:
        step, _ = solve_2x2(transposed, gradient)  # J^-T v
        return torch.where(differentiable[..., None], -step, 0.0)

    residual = finger(theta) - torch.where(targets.isfinite(), targets, 0.0)  # (..., 2)
    return _ImplicitSolution.apply(residual, theta, adjoint)


def attach_least_squares_gradient(
    model: Any, theta: Tensor, targets: Tensor, weights: Tensor, status: Tensor
) -> Tensor:
    """Re-attach a whole-hand solution ``theta`` ``(..., D)`` to the targets and the model's parameters.

    Args:
        model: any model with ``model(theta)`` -> ``(..., T, d)`` and ``model.jacobian(theta)`` -> ``(..., T, d, D)``.
        theta: ``(..., D)`` solved joints (their graph, if any, is dropped).
        targets: ``(..., T, d)`` the targets solved for, possibly requiring grad.
        weights: ``(..., T)`` tip weights (>= 0; held constant: no gradient reaches them).
        status: ``(...)`` per-target ``Status``; only SOLVED targets get a gradient.

    Returns:
        ``(..., D)`` equal in value to ``theta``, with the implicit gradient of the module docstring:
        (J^T W J)^-1 J^T W as the truncated pseudo-inverse of W^1/2 J; zero for targets not SOLVED.
    """
    theta = theta.detach()
    weights = weights.detach()

    def adjoint(gradient: Tensor) -> Tensor:
        with torch.no_grad():
            jacobian = model.jacobian(theta)  # (..., T, d, D)
            root = weights.to(jacobian.dtype).sqrt()[..., None, None]
            scaled = (root * jacobian).flatten(-3, -2)  # W^1/2 J (..., m, D)
            rtol = torch.finfo(scaled.dtype).eps ** 0.5
            inverse = torch.linalg.pinv(scaled, rtol=rtol)  # (..., D, m)
            keep = (status == Status.SOLVED).to(scaled.dtype)[..., None]
            operator = root * (inverse.mT * keep[..., None]).unflatten(-2, jacobian.shape[-3:-1])  # (..., T, d, D)
        return -(operator @ gradient[..., None, :, None])[..., 0]

    finite = targets.isfinite().all(-1, keepdim=True)
    residual = model(theta) - torch.where(finite, targets, 0.0)  # (..., T, d)
    return _ImplicitSolution.apply(residual, theta, adjoint)
