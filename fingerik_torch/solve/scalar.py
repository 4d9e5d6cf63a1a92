"""The latency path of ``solve_dls``: a few planar targets of a ``PlanarFingers`` on Python floats.

A controller or a simulator step calls IK one target at a time, where the batched loop's cost is
per-op overhead (about a hundred tensor ops per iteration at a microsecond or two each). For at most
``SCALAR_MAX_TARGETS`` targets ``solve_dls`` runs this loop instead: the same Levenberg-Marquardt
iteration, default guess, projection, acceptance, damping, freezing and statuses as the batched
loop (``fingerik_torch.solve.dls``), on Python floats in float64 arithmetic: the fingertip and the
Jacobian of eqs 2-3 of ``kinematics.FingerFloats`` and the 2 x 2 solve of ``kinematics.solve_2x2``. Its
results equal the batched loop's to rounding (tests/test_solve_dls.py checks them side by side).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..kinematics import FingerFloats, solve_2x2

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
    """One finger as floats: its fingertip and Jacobian (``kinematics.FingerFloats``), the limits ((lo, hi) of
    theta1 and theta2, +-inf where none) and theta2*."""

    finger: FingerFloats
    limits: tuple[tuple[float, float], tuple[float, float]]
    theta2_singular: float

    def project(self, theta1: float, theta2: float) -> tuple[float, float]:
        (lo1, hi1), (lo2, hi2) = self.limits
        return min(max(theta1, lo1), hi1), min(max(theta2, lo2), hi2)

    def default_initial(self, x: float, y: float) -> tuple[float, float]:
        """``dls.default_initial`` for one target: theta2 mid-range (or theta2* / 2), theta1 onto its ray."""
        lo2, hi2 = self.limits[1]
        theta2 = 0.5 * (lo2 + hi2) if math.isfinite(lo2) and math.isfinite(hi2) else 0.5 * self.theta2_singular
        tip_x, tip_y, _ = self.finger.tip_and_jacobian(0.0, theta2)  # as dls.default_initial's fingertip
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
    tip_and_jacobian = finger.finger.tip_and_jacobian
    tip_x, tip_y, jacobian = tip_and_jacobian(theta1, theta2)
    r0, r1 = tip_x - x, tip_y - y
    error = math.sqrt(r0 * r0 + r1 * r1)
    damping, iterations, stalled = settings.initial_damping(whole_hand=False), 0, False
    active = error > tolerance
    for _ in range(settings.max_iterations):
        if not active:
            break
        j00, j01, j10, j11 = jacobian
        a, b, c = j00 * j00 + j10 * j10, j00 * j01 + j10 * j11, j01 * j01 + j11 * j11
        g0, g1 = j00 * r0 + j10 * r1, j01 * r0 + j11 * r1  # J^T r
        shift = damping * (0.5 * (a + c) + _EPS)
        a, c = a + shift, c + shift
        (lo1, hi1), (lo2, hi2) = finger.limits
        held1 = (theta1 <= lo1 and g0 > 0.0) or (theta1 >= hi1 and g0 < 0.0)  # descent leads out: held
        held2 = (theta2 <= lo2 and g1 > 0.0) or (theta2 >= hi2 and g1 < 0.0)
        if held1 or held2:  # the free joint's own damped step
            step1, step2 = (0.0 if held1 else -g0 / a), (0.0 if held2 else -g1 / c)
        else:  # -(J^T J + mu s I)^-1 J^T r, the determinant > 0
            step1, step2, _ = solve_2x2(a, b, b, c, -g0, -g1)
        candidate1, candidate2 = finger.project(theta1 + step1, theta2 + step2)
        tip_x, tip_y, candidate_jacobian = tip_and_jacobian(candidate1, candidate2)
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
