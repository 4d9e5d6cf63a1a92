"""The latency path of ``solve_dls``: a few planar targets of a ``CoupledChain`` on Python floats.

A controller or a simulator step calls IK one target at a time, where the batched loop's cost is
per-op overhead (about a hundred tensor ops per iteration at a microsecond or two each). For at most
``SCALAR_MAX_TARGETS`` targets ``solve_dls`` runs this loop instead: the same Levenberg-Marquardt
iteration, default guess, projection, acceptance, damping, freezing and statuses as the batched
loop (``fingerik_torch.solve.dls``), on Python floats in float64 arithmetic, with the fingertip and
the Jacobian of eqs 2-3 written out per finger. Its results equal the batched loop's to rounding
(tests/test_solve_dls.py checks them side by side).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from .dls_settings import DLSSettings

__all__ = ["SCALAR_MAX_TARGETS", "PlanarFloats", "solve_planar_floats", "tensor_of"]

SCALAR_MAX_TARGETS = 8
_EPS = 2.0**-52  # the damping floor's eps (float64 arithmetic)
_ARRAY_CODES = {torch.float64: "d", torch.float32: "f", torch.int32: "i", torch.int8: "b"}


def tensor_of(values: Iterable[float], dtype: torch.dtype, shape: tuple[int, ...], device: torch.device) -> Tensor:
    """A tensor of ``shape`` on ``device`` holding the Python numbers ``values`` (float64/float32/int32/int8).

    On the CPU it shares the memory of one ``array``: ``torch.frombuffer`` costs a third of ``torch.tensor``
    of a list, which matters on the latency paths.
    """
    buffer = array(_ARRAY_CODES[dtype], values)
    if not buffer:
        return torch.empty(shape, dtype=dtype, device=device)
    tensor = torch.frombuffer(buffer, dtype=dtype).view(shape)
    return tensor if device.type == "cpu" else tensor.to(device)


@dataclass(frozen=True)
class PlanarFloats:
    """One finger as floats: lengths, coupling lambda, limits ((lo, hi) of theta1 and theta2, +-inf
    where none), theta2* and the reach (r_min, r_max)."""

    l1: float
    l2: float
    l3: float
    coupling: float
    limits: tuple[tuple[float, float], tuple[float, float]]
    theta2_singular: float
    r_min: float
    r_max: float

    def tip_and_jacobian(self, theta1: float, theta2: float) -> tuple[float, float, tuple[float, float, float, float]]:
        """The fingertip (x, y) (eqs 2-3) and J = ((dx/dtheta1, dx/dtheta2), (dy/dtheta1, dy/dtheta2)), flat."""
        phase2, phase3 = theta1 + theta2, theta1 + (1.0 + self.coupling) * theta2
        cos1, sin1 = math.cos(theta1), math.sin(theta1)
        cos2, sin2 = math.cos(phase2), math.sin(phase2)
        cos3, sin3 = math.cos(phase3), math.sin(phase3)
        coupled = self.l3 * (1.0 + self.coupling)
        x = self.l1 * cos1 + self.l2 * cos2 + self.l3 * cos3
        y = self.l1 * sin1 + self.l2 * sin2 + self.l3 * sin3
        return x, y, (-y, -(self.l2 * sin2 + coupled * sin3), x, self.l2 * cos2 + coupled * cos3)

    def project(self, theta1: float, theta2: float) -> tuple[float, float]:
        (lo1, hi1), (lo2, hi2) = self.limits
        return min(max(theta1, lo1), hi1), min(max(theta2, lo2), hi2)

    def default_initial(self, x: float, y: float) -> tuple[float, float]:
        """``dls.default_initial`` for one target: theta2 mid-range (or theta2* / 2), theta1 onto its ray."""
        lo2, hi2 = self.limits[1]
        theta2 = 0.5 * (lo2 + hi2) if math.isfinite(lo2) and math.isfinite(hi2) else 0.5 * self.theta2_singular
        tip_x, tip_y, _ = self.tip_and_jacobian(0.0, theta2)
        turn = math.atan2(y, x) - math.atan2(tip_y, tip_x)
        return self.project(math.atan2(math.sin(turn), math.cos(turn)), theta2)


def solve_planar_floats(
    finger: PlanarFloats,
    x: float,
    y: float,
    start: tuple[float, float],
    settings: DLSSettings,
    tolerance: float,
) -> tuple[float, float, float, int, bool]:
    """One finite target from a start inside the limits: (theta1, theta2, error, iterations, stalled)."""
    theta1, theta2 = start
    tip_x, tip_y, jacobian = finger.tip_and_jacobian(theta1, theta2)
    r0, r1 = tip_x - x, tip_y - y
    error = math.sqrt(r0 * r0 + r1 * r1)
    damping, iterations, stalled = settings.initial_damping(whole_hand=False), 0, False
    active = error > tolerance
    for _ in range(settings.max_iterations):
        if not active:
            break
        j00, j01, j10, j11 = jacobian
        a, b, c = j00 * j00 + j10 * j10, j00 * j01 + j10 * j11, j01 * j01 + j11 * j11
        g0, g1 = j00 * r0 + j10 * r1, j01 * r0 + j11 * r1
        shift = damping * (0.5 * (a + c) + _EPS)
        a, c = a + shift, c + shift
        (lo1, hi1), (lo2, hi2) = finger.limits
        held1 = (theta1 <= lo1 and g0 > 0.0) or (theta1 >= hi1 and g0 < 0.0)  # descent leads out: held
        held2 = (theta2 <= lo2 and g1 > 0.0) or (theta2 >= hi2 and g1 < 0.0)
        if held1 or held2:  # the free joint's own damped step
            step1, step2 = (0.0 if held1 else -g0 / a), (0.0 if held2 else -g1 / c)
        else:
            determinant = a * c - b * b
            step1, step2 = (b * g1 - c * g0) / determinant, (b * g0 - a * g1) / determinant
        candidate1, candidate2 = finger.project(theta1 + step1, theta2 + step2)
        tip_x, tip_y, candidate_jacobian = finger.tip_and_jacobian(candidate1, candidate2)
        c0, c1 = tip_x - x, tip_y - y
        candidate_error = math.sqrt(c0 * c0 + c1 * c1)
        stalled = stalled or math.hypot(candidate1 - theta1, candidate2 - theta2) <= settings.step_tolerance
        if candidate_error < error:
            theta1, theta2, r0, r1, error = candidate1, candidate2, c0, c1, candidate_error
            jacobian = candidate_jacobian
            damping = max(damping * settings.damping_decrease, settings.damping_min)
        else:
            damping = min(damping * settings.damping_increase, settings.damping_max)
        iterations += 1
        active = error > tolerance and not stalled
    return theta1, theta2, error, iterations, stalled
