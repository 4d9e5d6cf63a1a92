"""Singular angles and reach of the coupled finger (Sec. 7.2), as pure tensor functions.

Every function broadcasts over the geometry: ``lengths`` ``(..., 3)``, ``coupling`` ``(...)``.
The angles are found under ``torch.no_grad()``; ``reach`` stays differentiable in the geometry
(at theta2* and the other turning points d abs(g) / d theta2 = 0, so the angle's own dependence drops out).

With joint limits the fingertip exp(i theta1) g(theta2) spans theta2 over ``theta2_domain`` (the limits,
an unbounded side stopping at -pi or pi). abs(g) is even in theta2 and monotone between the turning
points, the zeros of det J (``turning_points``): the distances reached are the range of abs(g) over the
domain, attained at its ends, at 0 or at a turning point inside it. Where theta1's limits turn the
fingertip away from a target's direction, ``fingerik_torch.workspace.limits`` tells which solution lies
inside them, and the nearest point where none does.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..kinematics import fingertip, jacobian_determinant

__all__ = ["theta2_max", "theta2_singular", "reach", "first_sine_root", "theta2_domain", "turning_points"]

MAX_SEARCH_STEPS = 4096  # the walk of ``first_sine_root``; fingers with abs(lambda) <= 1e5 need a few tens
_NOISE_ULPS = 8.0  # rounding of a sum of sines, in units of eps times its amplitudes
TURNING_SAMPLES = 256  # samples of det J per pi / max(1, abs(1 + lambda)) beyond theta2*
_MAX_TURNING_SAMPLES = 1 << 16
_REFINE_STEPS = 16  # safeguarded Newton steps from a sample's bracket onto a later turning point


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


def theta2_domain(limits: Tensor) -> Tensor:
    """``(..., 2)`` float64 (lower, upper) of theta2 from joint limits ``(..., 2, 2)`` (rows theta1, theta2):
    the limits, an unbounded side stopping at -pi or pi (or at the other bound, where that lies beyond)."""
    lower, upper = limits.detach().to(torch.float64)[..., 1, :].unbind(-1)
    lower, upper = (
        torch.where(lower.isfinite(), lower, upper.clamp(max=-math.pi)),
        torch.where(upper.isfinite(), upper, lower.clamp(min=math.pi)),
    )
    return torch.stack((lower, upper), dim=-1)


@torch.no_grad()
def turning_points(lengths: Tensor, coupling: Tensor, upto: Tensor, singular: Tensor | None = None) -> Tensor:
    """``(..., K)`` the zeros of det J in (0, ``upto``], ascending, padded with +inf: theta2* (certified,
    ``theta2_singular``; pi where det J stays positive up to pi) and the later ones, where abs(g) turns again.

    The later ones come from the sign changes of det J on a grid of ``TURNING_SAMPLES`` samples per
    pi / max(1, abs(1 + lambda)) (at most 2^16 in all), refined by Newton kept inside each bracket: two
    zeros closer than a sample (a dip of abs(g) by about (pi / 256)^3 of its scale) are not told apart.

    Args:
        upto: ``(...)`` the largest abs(theta2) of interest, e.g. ``theta2_domain(limits).abs().amax(-1)``.
        singular: theta2* where the caller already has it.
    """
    shape = torch.broadcast_shapes(lengths.shape[:-1], coupling.shape, upto.shape)
    l1, l2, l3, coupling64 = (value.expand(shape).reshape(-1) for value in _float64(lengths, coupling))
    first = theta2_singular(lengths, coupling) if singular is None else singular
    first = first.detach().to(torch.float64).expand(shape).reshape(-1)
    upto = upto.detach().to(torch.float64).expand(shape).reshape(-1)
    span = (upto - first).clamp_min(0.0)
    density = TURNING_SAMPLES * torch.maximum((1.0 + coupling64).abs(), torch.ones_like(coupling64)) / math.pi
    samples = int(min(max(math.ceil(float((span * density).max()) if span.numel() else 0.0), 1), _MAX_TURNING_SAMPLES))
    fraction = torch.linspace(0.0, 1.0, samples + 1, dtype=torch.float64, device=upto.device)[1:]
    grid = first[:, None] + span[:, None] * fraction  # (F, n), from one sample above theta2*
    lengths64 = torch.stack((l1, l2, l3), -1)[:, None, :]

    def determinant(t: Tensor, rows: Tensor) -> Tensor:
        return jacobian_determinant(t, lengths64[rows, 0], coupling64[rows])

    signs = determinant(grid, torch.arange(grid.shape[0], device=grid.device)[:, None]) >= 0.0
    rows, columns = torch.nonzero(signs[:, 1:] != signs[:, :-1], as_tuple=True)
    lower, upper = grid[rows, columns], grid[rows, columns + 1]
    rising = ~signs[rows, columns]
    t = 0.5 * (lower + upper)
    rates = coupling64[rows]
    curvatures = (l1[rows] * l2[rows], l1[rows] * l3[rows] * (1.0 + rates) ** 2, l2[rows] * l3[rows] * rates**2)
    for _ in range(_REFINE_STEPS):  # Newton on det J, kept inside the bracket (bisection where it would leave)
        value = determinant(t, rows)
        below = (value >= 0.0) != rising  # the zero lies above t
        lower, upper = torch.where(below, t, lower), torch.where(below, upper, t)
        slope = curvatures[0] * torch.cos(t) + curvatures[1] * torch.cos((1.0 + rates) * t)
        newton = t - value / (slope + curvatures[2] * torch.cos(rates * t))
        step = torch.where((newton >= lower) & (newton <= upper), newton, 0.5 * (lower + upper))
        if bool((step == t).all()):
            break
        t = step
    counts = torch.bincount(rows, minlength=grid.shape[0])
    width = 1 + (int(counts.max()) if counts.numel() else 0)
    points = torch.full((grid.shape[0], width), math.inf, dtype=torch.float64, device=grid.device)
    points[:, 0] = torch.where(first <= upto, first, math.inf)
    if rows.numel():
        order = torch.arange(rows.numel(), device=rows.device) - (torch.cumsum(counts, 0) - counts)[rows]
        points[rows, 1 + order] = t
    return points.reshape(*shape, width)


def reach(
    lengths: Tensor, coupling: Tensor, singular: Tensor | None = None, limits: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """``(r_min, r_max)``: the distances from the MCP joint the fingertip reaches, each of shape ``(...)``.

    Without ``limits``: those of theta2 in [0, theta2*], r_max = l1 + l2 + l3 and r_min = abs(g(theta2*))
    (the solution branch); ``singular`` is theta2* where the caller already has it. With joint limits
    ``(..., 2, 2)``: the range of abs(g) over ``theta2_domain(limits)``, where a target inside it is
    reachable unless theta1's limits turn the fingertip away from its direction.
    """
    theta2 = theta2_singular(lengths, coupling) if singular is None else singular
    if limits is None:
        theta = torch.stack((torch.zeros_like(theta2), theta2), dim=-1)  # (..., 2) at theta1 = 0
        r_min = torch.linalg.vector_norm(fingertip(theta, lengths, coupling), dim=-1)
        return r_min, lengths.sum(-1)
    angles, present = extreme_candidates(lengths, coupling, limits, theta2)
    theta = torch.stack((torch.zeros_like(angles), angles.to(lengths.dtype)), dim=-1)
    distance = torch.linalg.vector_norm(fingertip(theta, lengths[..., None, :], coupling[..., None]), dim=-1)
    stretched = present[..., 0]  # theta2 = 0 inside the domain: abs(g(0)) = l1 + l2 + l3 exactly
    r_max = torch.where(stretched, lengths.sum(-1), distance.masked_fill(~present, -math.inf).amax(-1))
    return distance.masked_fill(~present, math.inf).amin(-1), r_max


def extreme_candidates(
    lengths: Tensor, coupling: Tensor, limits: Tensor, singular: Tensor | None = None, points: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """``(..., C)`` float64 angles theta2 where abs(g) may take its extremes over ``theta2_domain(limits)``,
    and whether each lies in the domain: 0, the domain's ends, and +- every turning point (``points``
    where the caller already has them)."""
    domain = theta2_domain(limits)
    lower, upper = domain.unbind(-1)
    if points is None:
        points = turning_points(lengths, coupling, domain.abs().amax(-1), singular)
    points = torch.where(points.isfinite(), points, 0.0)
    zero = torch.zeros_like(lower)[..., None]
    angles = torch.cat((zero, lower[..., None], upper[..., None], points, -points), dim=-1)
    present = (angles >= lower[..., None]) & (angles <= upper[..., None])
    return angles, present
