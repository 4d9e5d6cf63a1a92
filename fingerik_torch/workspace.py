"""Singular angles and reach of the coupled finger (Sec. 7.2), as pure tensor functions.

Every function broadcasts over the geometry: ``lengths`` ``(..., 3)``, ``coupling`` ``(...)``.
The angles are found under ``torch.no_grad()``; ``reach`` stays differentiable in the geometry
(at theta2*, d abs(g) / d theta2 = 0, so the angle's own dependence drops out).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .kinematics import fingertip

__all__ = ["theta2_max", "theta2_singular", "reach", "first_sine_root"]

MAX_SEARCH_STEPS = 4096  # the walk of ``first_sine_root``; fingers with abs(lambda) <= 1e5 need a few tens
_NOISE_ULPS = 8.0  # rounding of a sum of sines, in units of eps times its amplitudes


@torch.no_grad()
def first_sine_root(amplitudes: Tensor, frequencies: Tensor) -> Tensor:
    """The first t in (0, pi] where f(t) = sum_k a_k sin(omega_k t) stops being positive, or pi where it never does.

    f(0) = 0 and f must rise there (sum_k a_k omega_k > 0). The search walks up from 0 in steps that f
    provably cannot cross: with M = sum_k abs(a_k) omega_k^2 >= abs(f''),
    f(t + s) >= f(t) + f'(t) s - M s^2 / 2, which stays positive for s < (f' + sqrt(f'^2 + 2 M f)) / M.
    So no dip of f to zero is stepped over, however narrow (a high coupling makes det J dip within
    pi / (1 + lambda) of 0). The walk converges quadratically to a simple root, where it stops once f is
    within rounding of zero, and a last Newton step lands on the root.

    Args:
        amplitudes: ``(..., K)`` a_k.
        frequencies: ``(..., K)`` omega_k, broadcasting against ``amplitudes``.

    Returns:
        ``(...)`` angles, float64 on the inputs' device.

    Raises:
        ValueError: the walk needs more than ``MAX_SEARCH_STEPS`` steps (f oscillates much faster than
            its amplitude allows to bound, e.g. lambda above 1e4 with a tiny distal link).
    """
    amplitudes, frequencies = torch.broadcast_tensors(amplitudes.double(), frequencies.double())
    rates = amplitudes * frequencies  # f'(t) = sum_k a_k omega_k cos(omega_k t)
    curvature = (rates * frequencies).abs().sum(-1)  # M >= abs(f'')
    eps = torch.finfo(torch.float64).eps
    t = torch.zeros(amplitudes.shape[:-1], dtype=torch.float64, device=amplitudes.device)
    slope_noise = _NOISE_ULPS * eps * rates.abs().sum(-1)
    step = 2.0 * (rates.sum(-1) - slope_noise).clamp_min(0.0) / curvature  # from f(0) = 0: f(s) >= f'(0) s - M s^2/2
    done = torch.zeros_like(t, dtype=torch.bool)
    for _ in range(MAX_SEARCH_STEPS):
        t = torch.where(done, t, (t + step).clamp_max(math.pi))
        phase = frequencies * t[..., None]  # (..., K)
        value, slope = (amplitudes * torch.sin(phase)).sum(-1), (rates * torch.cos(phase)).sum(-1)
        spread = 1.0 + frequencies.abs() * t[..., None]  # sin(omega t) loses omega t ulps of its argument
        noise = _NOISE_ULPS * eps * (amplitudes.abs() * spread).sum(-1)
        done |= (value <= 2.0 * noise) | (t >= math.pi)
        if bool(done.all()):
            break
        margin, low_slope = value - noise, slope - _NOISE_ULPS * eps * (rates.abs() * spread).sum(-1)
        step = (low_slope + torch.sqrt(low_slope * low_slope + 2.0 * curvature * margin)) / curvature
    else:
        raise ValueError(
            f"first_sine_root: the first root of sum_k a_k sin(omega_k t) with frequencies up to "
            f"{float(frequencies.abs().max()):.4g} needs more than {MAX_SEARCH_STEPS} certified steps; a coupling "
            f"this high against its link lengths is not supported"
        )
    # one Newton step from the rising side onto the root (f falls through zero there)
    falling = (slope < 0.0) & (t < math.pi)
    correction = torch.where(falling, value / -slope.clamp_max(-torch.finfo(torch.float64).tiny), 0.0)
    return torch.minimum(t + correction.clamp_min(0.0), torch.full_like(t, math.pi))


def _float64(lengths: Tensor, coupling: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """l1, l2, l3 and lambda as float64, detached."""
    lengths = lengths.detach().to(torch.float64)
    coupling = coupling.detach().to(torch.float64)
    l1, l2, l3 = lengths.unbind(-1)
    return l1, l2, l3, coupling


def theta2_max(lengths: Tensor, coupling: Tensor) -> Tensor:
    """The paper's theta2,max: first root of l2 sin t + l3 sin((1 + lambda) t) = 0 (Sec. 7.2).

    This is where the tip returns to the line of the first link, near but not at the singularity.
    """
    _, l2, l3, coupling64 = _float64(lengths, coupling)
    amplitudes = torch.stack(torch.broadcast_tensors(l2, l3, coupling64)[:2], -1)
    frequencies = torch.stack(torch.broadcast_tensors(torch.ones_like(coupling64), 1.0 + coupling64), -1)
    return first_sine_root(amplitudes, frequencies).to(lengths.dtype)


def theta2_singular(lengths: Tensor, coupling: Tensor) -> Tensor:
    """theta2*: the first theta2 > 0 with det J = 0, a local minimum of abs(g).

    det J = l1 l2 sin t + l1 l3 (1 + lambda) sin((1 + lambda) t) + l2 l3 lambda sin(lambda t)
    (``kinematics.jacobian_determinant``) is positive just above 0, and ``first_sine_root`` finds its
    first root without stepping over any. abs(g) decreases strictly on [0, theta2*], so each reachable
    target has exactly one solution there. Where det J stays positive on all of (0, pi], theta2* is pi.
    """
    l1, l2, l3, coupling64 = _float64(lengths, coupling)
    coupled = 1.0 + coupling64
    amplitudes = torch.stack(torch.broadcast_tensors(l1 * l2, l1 * l3 * coupled, l2 * l3 * coupling64), -1)
    frequencies = torch.stack(torch.broadcast_tensors(torch.ones_like(coupling64), coupled, coupling64), -1)
    return first_sine_root(amplitudes, frequencies).to(lengths.dtype)


def reach(lengths: Tensor, coupling: Tensor, singular: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``(r_min, r_max)``: the distances from the MCP joint reached with theta2 in [0, theta2*].

    r_max = l1 + l2 + l3 and r_min = abs(g(theta2*)), each of shape ``(...)``; ``singular`` is
    theta2* where the caller already has it.
    """
    theta2 = theta2_singular(lengths, coupling) if singular is None else singular
    theta = torch.stack((torch.zeros_like(theta2), theta2), dim=-1)  # (..., 2) at theta1 = 0
    r_min = torch.linalg.vector_norm(fingertip(theta, lengths, coupling), dim=-1)
    return r_min, lengths.sum(-1)
