"""Singular angles and reach of the coupled finger (Sec. 7.2), as pure tensor functions.

Every function broadcasts over the geometry: ``lengths`` ``(..., 3)``, ``coupling`` ``(...)``.
The angles are found under ``torch.no_grad()``; ``reach`` stays differentiable in the geometry
(at theta2*, d abs(g) / d theta2 = 0, so the angle's own dependence drops out).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from .kinematics import fingertip, jacobian_determinant

__all__ = ["theta2_max", "theta2_singular", "reach", "first_positive_root"]

_COARSE_POINTS = 2048  # first scan of (0, pi]: roots closer than pi / 2048 are not told apart
_FINE_POINTS = 64  # each refinement shrinks the bracket 64-fold
_REFINEMENTS = 5  # bracket width pi / 2048 / 64^5, about 1e-12 rad, before the final secant step


@torch.no_grad()
def first_positive_root(fn: Callable[[Tensor], Tensor], batch_shape: torch.Size, like: Tensor) -> Tensor:
    """The first t in (0, pi] where ``fn(t)`` stops being positive, or pi where it never does.

    ``fn`` maps angles ``(K, *batch_shape)`` to values of that shape and must be positive just
    above 0. A scan of 2048 points finds the first sign change; five 64-point scans of the bracket
    and a secant step refine it, each a single vectorized evaluation.

    Returns:
        ``batch_shape`` angles, float64 on ``like``'s device.
    """
    options = {"dtype": torch.float64, "device": like.device}
    lower = torch.zeros(batch_shape, **options)
    width = torch.full(batch_shape, math.pi, **options)
    has_root = torch.ones(batch_shape, dtype=torch.bool, device=like.device)
    for points in (_COARSE_POINTS, *[_FINE_POINTS] * _REFINEMENTS):
        fractions = torch.arange(1, points + 1, **options).reshape(-1, *([1] * len(batch_shape))) / points
        grid = lower + width * fractions  # (K, *batch); fn(lower) > 0 and, with a root, fn(upper) <= 0
        non_positive = fn(grid) <= 0.0
        has_root &= non_positive.any(dim=0)
        first = non_positive.to(torch.int8).argmax(dim=0, keepdim=True)  # first True along K
        width = width / points
        lower = torch.where(has_root, grid.gather(0, first).squeeze(0) - width, lower)
    upper = lower + width
    value_lower, value_upper = fn(torch.stack((lower, upper))).unbind(0)
    secant = lower + width * value_lower / (value_lower - value_upper).clamp_min(torch.finfo(torch.float64).tiny)
    return torch.where(has_root, secant.clamp(lower, upper), math.pi)


def _float64(lengths: Tensor, coupling: Tensor) -> tuple[Tensor, Tensor, torch.Size]:
    lengths = lengths.detach().to(torch.float64)
    coupling = coupling.detach().to(torch.float64)
    return lengths, coupling, torch.broadcast_shapes(lengths.shape[:-1], coupling.shape)


def theta2_max(lengths: Tensor, coupling: Tensor) -> Tensor:
    """The paper's theta2,max: first root of l2 sin t + l3 sin((1 + lambda) t) = 0 (Sec. 7.2).

    This is where the tip returns to the line of the first link, near but not at the singularity.
    """
    lengths64, coupling64, shape = _float64(lengths, coupling)
    l2, l3 = lengths64[..., 1], lengths64[..., 2]
    root = first_positive_root(lambda t: l2 * torch.sin(t) + l3 * torch.sin((1.0 + coupling64) * t), shape, lengths)
    return root.to(lengths.dtype)


def theta2_singular(lengths: Tensor, coupling: Tensor) -> Tensor:
    """theta2*: the first theta2 > 0 with det J = 0, a local minimum of abs(g) (PAPER-NOTES).

    abs(g) decreases strictly on [0, theta2*], so each reachable target has exactly one solution
    there. Where det J stays positive on all of (0, pi], theta2* is pi.
    """
    lengths64, coupling64, shape = _float64(lengths, coupling)
    root = first_positive_root(lambda t: jacobian_determinant(t, lengths64, coupling64), shape, lengths)
    return root.to(lengths.dtype)


def reach(lengths: Tensor, coupling: Tensor, singular: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``(r_min, r_max)``: the distances from the MCP joint reached with theta2 in [0, theta2*].

    r_max = l1 + l2 + l3 and r_min = abs(g(theta2*)), each of shape ``(...)``; ``singular`` is
    theta2* where the caller already has it.
    """
    theta2 = theta2_singular(lengths, coupling) if singular is None else singular
    theta = torch.stack((torch.zeros_like(theta2), theta2), dim=-1)  # (..., 2) at theta1 = 0
    r_min = torch.linalg.vector_norm(fingertip(theta, lengths, coupling), dim=-1)
    return r_min, lengths.sum(-1)
