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

Joints at a bound of their limits are held fixed: the solvers keep a joint on its bound when the
descent direction points out of its range (the projected-Newton active set), and such a joint does not
move when the target moves a little. The implicit system is then the free joints' block alone,

    d theta_F / d p = (J_F^T W J_F)^-1 J_F^T W,    d theta_H / d p = 0,

(J_F the columns of the free joints; the same for d theta / d phi). A joint is at a bound when it lies
within sqrt(eps) times its range of it (``joints_at_bounds``; a locked joint, lower = upper, always is).
At a SOLVED target the residual and so its gradient vanish, so every joint on a bound is held: where
a joint rests on its limit, the derivative given is one-sided, the one for perturbations of the target
(or the geometry) that keep the joint at its bound; perturbations that push the joint back inside its
range follow the full system instead, and no single derivative serves both sides.

Where no derivative exists the gradient is zero or truncated, never NaN:

* targets that are not SOLVED (UNREACHABLE, INVALID, NOT_CONVERGED) get zero gradient: for an
  unreachable target the least-squares point also moves with p, but the solvers do not differentiate
  it (its derivative would need the second derivatives of fk).
* the paper's planar fingers (2 x 2 systems, ``attach_implicit_gradient``): zero gradient where J is
  singular to working precision, abs(det J) <= sqrt(eps) ||J||_F^2 (condition number above about
  1 / sqrt(eps); theta2 within about 1e-7 rad of 0 or theta2*, where theta2 itself is known only to
  about that precision), unless theta2 is held at a bound there (theta1's column alone is regular);
  zero where both joints are held.
* whole-hand models (``attach_least_squares_gradient``): (J^T W J)^-1 J^T W is taken as the
  pseudo-inverse of W^1/2 J, with the singular values below sqrt(eps) times the largest dropped. At a
  singular pose the gradient keeps the regular directions; for a redundant model (more joints than
  weighted tip coordinates, or tips of weight 0) it is the minimum-norm joint change, the first step a
  solver warm-started at theta* takes towards the moved target.

Only first-order reverse mode is supported (``backward``, ``torch.autograd.grad``, ``torch.func.grad``,
``jacrev``, ``vjp``). Forward mode (``torch.func.jacfwd``, ``jvp``, ``torch.autograd.forward_ad``) raises
at the call, and a second derivative (``jacrev(jacrev(...))``, backward through a gradient taken with
``create_graph=True``) raises when it is taken, both with ``NotImplementedError``: the derivatives above
hold J fixed, so higher derivatives built on them would be silently wrong. ``torch.func.hessian`` is
forward mode over reverse mode and raises at the call with the second-derivative message.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.autograd.forward_ad as forward_ad
from torch import Tensor

from .. import kinematics
from .._checks import nothing_traced
from ..status import Status

__all__ = [
    "attach_implicit_gradient",
    "attach_solution",
    "attach_least_squares_gradient",
    "joints_at_bounds",
    "needs_gradient",
    "tensors_need_gradient",
    "solve_2x2",
]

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
    first, second, determinant = kinematics.solve_2x2(
        matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 1, 0], matrix[..., 1, 1], rhs[..., 0], rhs[..., 1]
    )
    return torch.stack((first, second), dim=-1), determinant


def joints_at_bounds(theta: Tensor, limits: Tensor) -> Tensor:
    """Bool ``(..., D)``: the joints of ``theta`` ``(..., D)`` held at a bound of ``limits`` ``(..., D, 2)``.

    A joint is at a bound within sqrt(eps) of its range (1 where the range is infinite), eps of
    ``theta``'s dtype, so that a solution that rests on a bound to within the solver's precision
    counts; a locked joint (lower = upper) always is. Infinite bounds are never reached.
    """
    limits = limits.to(theta)
    lower, upper = limits[..., 0], limits[..., 1]
    span = upper - lower
    margin = torch.finfo(theta.dtype).eps ** 0.5 * torch.where(span.isfinite(), span, 1.0)
    return (theta <= lower + margin) | (theta >= upper - margin)


def _forward_refusal() -> str:
    """The message of a forward-mode derivative taken here: second order where a reverse-mode transform
    runs inside a forward-mode one (``torch.func.hessian`` is ``jacfwd(jacrev(...))``), else forward mode."""
    keys = [interpreter.key() for interpreter in torch._C._functorch.get_interpreter_stack() or ()]
    forward, reverse = torch._C._functorch.TransformType.Jvp, torch._C._functorch.TransformType.Grad
    nested = forward in keys and reverse in keys[keys.index(forward) :]
    return SECOND_ORDER_REFUSED if nested else FORWARD_MODE_REFUSED


def _traced(tensor: Tensor) -> bool:
    """Whether a ``torch.func`` transform or forward-mode AD follows ``tensor`` (whatever the grad mode)."""
    return torch._C._functorch.is_functorch_wrapped_tensor(tensor) or forward_ad.unpack_dual(tensor).tangent is not None


def needs_gradient(model: Any, targets: Tensor) -> bool:
    """Whether the solution must carry derivatives: autograd is on and the targets or any parameter of
    the model require grad, or a ``torch.func`` transform or forward-mode AD follows them (which the
    solution then refuses with a clear error instead of returning zeros)."""
    return tensors_need_gradient([targets, *(model.parameters() if hasattr(model, "parameters") else ())])


def tensors_need_gradient(tensors: Sequence[Tensor]) -> bool:
    """``needs_gradient`` of the ``tensors`` themselves (the targets and the model's parameters)."""
    if torch.is_grad_enabled() and any(tensor.requires_grad for tensor in tensors):
        return True
    return not nothing_traced() and any(_traced(tensor) for tensor in tensors)  # no transform: none is traced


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

    ``adjoint(v)`` maps dL/dtheta ``(..., D)`` to dL/dr ``(..., *residual event)``, i.e. -M^T v;
    ``refusal`` is the message a forward-mode derivative raises (``_forward_refusal``, read at the call).
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(residual: Tensor, theta: Tensor, adjoint: Callable[[Tensor], Tensor], refusal: str) -> Tensor:
        return theta.clone()

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Tensor) -> None:
        residual, _, adjoint, refusal = inputs
        ctx.adjoint, ctx.refusal = adjoint, refusal
        ctx.save_for_backward(residual)

    @staticmethod
    def backward(ctx: Any, gradient: Tensor) -> tuple[Tensor, None, None, None]:
        (residual,) = ctx.saved_tensors
        grad_residual = ctx.adjoint(gradient)
        if torch.is_grad_enabled():  # create_graph=True or a torch.func transform above this one
            grad_residual = _SecondOrderGuard.apply(grad_residual, residual)
        return grad_residual, None, None, None

    @staticmethod
    def jvp(ctx: Any, *_: Tensor) -> None:
        raise NotImplementedError(ctx.refusal)


def attach_implicit_gradient(finger: Any, theta: Tensor, targets: Tensor, status: Tensor) -> Tensor:
    """Re-attach a solution ``theta`` ``(..., 2)`` of a planar finger to the targets and the finger's geometry.

    Args:
        finger: a ``PlanarClosedForm``: ``finger(theta)`` -> ``(..., 2)``, ``finger.jacobian(theta)`` ->
            ``(..., 2, 2)`` and ``finger.limits`` ``(D, 2)``, (theta1, theta2) of each finger.
        theta: ``(..., 2)`` solved joints (their graph, if any, is dropped).
        targets: ``(..., 2)`` the targets solved for, possibly requiring grad.
        status: ``(...)`` per-target ``Status``; only SOLVED targets get a gradient.

    Returns:
        ``(..., 2)`` equal in value to ``theta``, with the implicit gradient d theta / d p = J^-1 (and
        -J^-1 d fk / d phi for the geometry); with one joint held at a bound, the least-squares map of
        the other's column c alone, c^T / abs(c)^2, and 0 for the held one; zero at singular or failed
        targets and where both joints are held.
    """
    theta = theta.detach()
    with torch.no_grad():
        jacobian = finger.jacobian(theta)  # (..., 2, 2)
        held = joints_at_bounds(theta, finger.limits.reshape(*finger.event_shape, 2))  # (..., 2)
        # J^T, whose row k is column k of J; a held joint's row becomes the free column turned by a quarter
        # turn: J'^-T (v * free) = c v_c / abs(c)^2, the free column's least-squares map
        columns = jacobian.mT
        turned = torch.stack((-columns[..., 1], columns[..., 0]), dim=-1).flip(-2)  # row k: R c_(1-k)
        columns = torch.where(held[..., None], turned, columns)
        determinant = columns[..., 0, 0] * columns[..., 1, 1] - columns[..., 0, 1] * columns[..., 1, 0]
        scale = columns.square().sum((-2, -1)) * torch.finfo(columns.dtype).eps ** 0.5
        differentiable = (status == Status.SOLVED) & ~held.all(-1) & (determinant.abs() > scale)
        identity = torch.eye(2, dtype=columns.dtype, device=columns.device)
        # singular or failed targets: solve with the identity so that no inf/NaN reaches backward
        transposed = torch.where(differentiable[..., None, None], columns, identity)
        free = (~held).to(columns.dtype)

    def adjoint(gradient: Tensor) -> Tensor:
        step, _ = solve_2x2(transposed, gradient * free)  # J^-T v (free block: J'^-T v_F)
        return torch.where(differentiable[..., None], -step, 0.0)

    residual = finger(theta) - torch.where(targets.isfinite(), targets, 0.0)  # (..., 2)
    return _ImplicitSolution.apply(residual, theta, adjoint, _forward_refusal())


def attach_least_squares_gradient(
    model: Any, theta: Tensor, targets: Tensor, weights: Tensor, status: Tensor
) -> Tensor:
    """Re-attach a whole-hand solution ``theta`` ``(..., D)`` to the targets and the model's parameters.

    Args:
        model: any model with ``model(theta)`` -> ``(..., T, d)``, ``model.jacobian(theta)`` -> ``(..., T, d, D)``
            and ``model.limits`` ``(D, 2)``.
        theta: ``(..., D)`` solved joints (their graph, if any, is dropped).
        targets: ``(..., T, d)`` the targets solved for, possibly requiring grad.
        weights: ``(..., T)`` tip weights (>= 0; held constant: no gradient reaches them).
        status: ``(...)`` per-target ``Status``; only SOLVED targets get a gradient.

    Returns:
        ``(..., D)`` equal in value to ``theta``, with the implicit gradient of the module docstring:
        (J_F^T W J_F)^-1 J_F^T W as the truncated pseudo-inverse of W^1/2 J_F, J_F the columns of the
        joints not held at a bound (``joints_at_bounds``), 0 for the held joints; zero for targets not SOLVED.
    """
    theta = theta.detach()
    weights = weights.detach()
    with torch.no_grad():
        free = ~joints_at_bounds(theta, model.limits)  # (..., D)

    def adjoint(gradient: Tensor) -> Tensor:
        with torch.no_grad():
            jacobian = model.jacobian(theta)  # (..., T, d, D)
            root = weights.to(jacobian.dtype).sqrt()[..., None, None]
            scaled = (root * jacobian * free[..., None, None, :]).flatten(-3, -2)  # W^1/2 J_F (..., m, D)
            rtol = torch.finfo(scaled.dtype).eps ** 0.5
            inverse = torch.linalg.pinv(scaled, rtol=rtol) * free[..., None]  # (..., D, m): held joints' rows 0
            keep = (status == Status.SOLVED).to(scaled.dtype)[..., None]
            operator = root * (inverse.mT * keep[..., None]).unflatten(-2, jacobian.shape[-3:-1])  # (..., T, d, D)
        return -(operator @ gradient[..., None, :, None])[..., 0]

    finite = targets.isfinite().all(-1, keepdim=True)
    residual = model(theta) - torch.where(finite, targets, 0.0)  # (..., T, d)
    return _ImplicitSolution.apply(residual, theta, adjoint, _forward_refusal())


def attach_solution(residual: Tensor, theta: Tensor, adjoint: Callable[[Tensor], Tensor]) -> Tensor:
    """``theta`` ``(..., D)`` in value, whose gradient reaches the graph of ``residual`` (the optimality
    condition r(theta*, x) = 0 of any solver, e.g. a cost's projected gradient) through ``adjoint``, which
    maps dL/dtheta to dL/dr (-M^T v for theta = theta* - M r); forward mode and second derivatives are
    refused as above."""
    return _ImplicitSolution.apply(residual, theta, adjoint, _forward_refusal())
