"""The latency path of ``solve_exact``: a few targets on Python floats.

A controller or a simulator step calls IK one target at a time, where the batched solver's cost is
per-op overhead (some hundred tensor ops per chunk at a few microseconds each, for a few hundred flops
per target). For at most ``SCALAR_MAX_TARGETS`` targets (``fingerik_torch.solve.scalar``)
``solve_exact`` runs this path instead: the same table guess, Newton step, settling test, safeguarded
iteration, theta1, joint limits (``fingerik_torch.workspace.limits``: the pieces of the domain, the search
and the nearest point), error and statuses as the batched solver (``fingerik_torch.solve.exact``),
each written out on Python floats in float64 arithmetic, with the geometry and the Hermite rows of the
cached ``StretchTable`` read out once per finger and joint limits (``StretchTable.floats``). Its results
equal the batched solver's to rounding (tests/test_exact_small.py checks them side by side). The result
tensors are built at the end, each from an ``array`` of its values.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..kinematics import FingerFloats
from ..status import Status
from ..workspace.limits import NEAREST_BASINS, NEAREST_SAMPLES, NEWTON_STEPS
from .scalar import tensor_of

__all__ = ["ExactFloats", "solve_exact_floats"]

_EPS = 2.0**-52
_TINY = 1e-300  # as in fingerik_torch.solve.exact
_RADIAL_ULPS = 8.0
_ANGLE_ULPS = 64.0  # as in fingerik_torch.workspace.limits
_TURN = 2.0 * math.pi


def _divide(numerator: float, denominator: float) -> float:
    """``numerator / denominator`` with the tensor path's IEEE results at a zero denominator (inf or NaN),
    where Python raises."""
    if denominator != 0.0:
        return numerator / denominator
    if numerator == 0.0 or numerator != numerator:
        return math.nan
    return math.copysign(math.inf, numerator) * math.copysign(1.0, denominator)


def _slack(bound: float) -> float:
    """``workspace.limits.angle_slack``."""
    return _ANGLE_ULPS * _EPS * (1.0 + (abs(bound) if math.isfinite(bound) else 0.0))


def _into_arc(theta1: float, lower: float, upper: float, snap: bool = True) -> tuple[float, float]:
    """``workspace.limits.into_arc``: theta1 turned into [lower, upper], and the angle left to the arc."""
    if lower <= theta1 <= upper:
        return theta1, 0.0
    turn = (theta1 - lower) % _TURN
    beyond, short = turn - (upper - lower), _TURN - turn
    turned = lower + turn if beyond <= 0.0 else (lower if short < beyond else upper)
    gap = max(min(beyond, short), 0.0)
    return min(max(turned, lower), upper), (0.0 if snap and gap <= _slack(lower) + _slack(upper) else gap)


def _turn(x: float, y: float, g_x: float, g_y: float) -> float:
    """theta1 = arg(p conj(g)), (0, 0) taken as the +x direction."""
    nudged = x + _TINY
    return math.atan2(y * g_x - nudged * g_y + 0.0, nudged * g_x + y * g_y)


@dataclass(frozen=True)
class LimitFloats:
    """``workspace.limits.Branches`` of one finger as floats: theta1's limits (both finite or both infinite),
    theta2's domain, the pieces (start, end, abs(g) at both) in the order tried, and the range of abs(g)
    (low, high, the theta2 of each)."""

    theta1: tuple[float, float]
    theta2: tuple[float, float]
    pieces: tuple[tuple[float, float, float, float], ...]
    extremes: tuple[float, float, float, float]


def _round(values: Sequence[float], dtype: torch.dtype) -> Sequence[float]:
    """``values`` rounded to ``dtype`` (float32 or float64), as Python floats."""
    return array("f", values).tolist() if dtype == torch.float32 else values


@dataclass(frozen=True)
class ExactFloats:
    """One finger of a ``StretchTable`` as floats: its fingertip (``kinematics.FingerFloats``), theta2*, the
    reach (r_min, r_max), the joint limits, the radial settling tolerance, the weights of D^2 / 4 and det J,
    and the finger's ``TABLE_CELLS`` Hermite rows (a0, a1, a2, a3, t_k+1)."""

    finger: FingerFloats
    theta2_singular: float
    r_min: float
    r_max: float
    limits: LimitFloats | None  # None: the branch's solution stands as it is (no limits, abs(g) >= r_min)
    radial_tolerance: float
    weights: tuple[float, float, float, float, float]  # l1 l2, l1 l3, l2 l3, l1 l3 (1 + lambda), l2 l3 lambda
    cells: tuple[tuple[float, float, float, float, float], ...]

    def evaluate(self, theta2: float) -> tuple[float, float, float]:
        """D(theta2), S(theta2) and det J, as ``_Geometry.evaluate`` (the half angles a, b, c)."""
        finger = self.finger
        half = 0.5 * theta2
        lagging = half * finger.coupling
        sin_a, cos_a, sin_c, cos_c = math.sin(half), math.cos(half), math.sin(lagging), math.cos(lagging)
        sin_b = sin_a * cos_c + cos_a * sin_c
        cos_b = cos_a * cos_c - sin_a * sin_c
        square_a, square_b, square_c = sin_a * sin_a, sin_b * sin_b, sin_c * sin_c
        twice_a, twice_b, twice_c = sin_a * cos_a, sin_b * cos_b, sin_c * cos_c
        l1l2, l1l3, l2l3, l1l3_coupled, l2l3_lagging = self.weights
        terms = l1l2 * square_a + l1l3 * square_b + l2l3 * square_c  # D^2 / 4
        determinant = l1l2 * twice_a + l1l3_coupled * twice_b + l2l3_lagging * twice_c
        g_x = -2.0 * (finger.l2 * square_a + finger.l3 * square_b) + self.r_max
        half_g_y = finger.l2 * twice_a + finger.l3 * twice_b
        rest = max(g_x * g_x - self.r_min * self.r_min + 4.0 * half_g_y * half_g_y, 0.0)
        return 2.0 * math.sqrt(terms), math.sqrt(rest), 2.0 * determinant

    def guess(self, position: float) -> tuple[float, float, float]:
        """Hermite guess of theta2 and its cell (lower, upper) at w = ``position`` in [0, 1]."""
        position *= len(self.cells)
        cell = min(math.floor(position), len(self.cells) - 1)
        position -= cell
        a0, a1, a2, a3, upper = self.cells[cell]
        return a0 + position * (a1 + position * (a2 + position * a3)), a0, upper

    def settle(
        self, theta2: float, lower: float, upper: float, deficit_target: float, rest_target: float, max_iterations: int
    ) -> tuple[float, int]:
        """``_safeguarded_solve`` for one target: theta2 and the iterations it took."""
        resolution = 4.0 * _EPS * self.theta2_singular
        r_min_squared, reach_rounding = self.r_min * self.r_min, 2.0 * _EPS * self.r_max
        step_before_last = last_step = upper - lower
        iterations = 0
        for _ in range(max_iterations):
            deficit, rest, determinant = self.evaluate(theta2)
            residual = deficit * rest_target - rest * deficit_target
            if residual < 0.0:
                lower = theta2
            else:
                upper = theta2
            slope = determinant * (rest_target * rest + deficit_target * deficit)
            newton_step = _divide(-residual * deficit * rest, slope)
            newton = theta2 + newton_step
            inside = lower <= newton <= upper and 0.0 < theta2 < self.theta2_singular
            still = inside and abs(determinant * newton_step) <= reach_rounding * math.sqrt(rest * rest + r_min_squared)
            bisect = not (inside and 2.0 * abs(newton_step) <= abs(step_before_last)) and not still
            candidate = 0.5 * (lower + upper) if bisect else newton
            step_before_last, last_step = last_step, candidate - theta2
            theta2 = candidate
            iterations += 1
            if upper - lower <= resolution or still:
                break
        return theta2, iterations

    def solve(self, x: float, y: float, max_iterations: int) -> tuple[float, float, float, float, bool, int]:
        """``_solve_chunk`` for one finite target: theta1, theta2, g(theta2), whether it lies outside the
        annulus, and the iterations after the first Newton step."""
        reach = math.sqrt(x * x + y * y)
        distance = min(max(reach, self.r_min), self.r_max)
        deficit_target = math.sqrt((self.r_max - distance) * (self.r_max + distance))
        rest_target = math.sqrt((distance - self.r_min) * (distance + self.r_min))
        theta2, lower, upper = self.guess(deficit_target / (deficit_target + rest_target))
        iterations = 0
        if max_iterations > 0:  # the Newton step of _Geometry.newton_step
            deficit, rest, determinant = self.evaluate(theta2)
            residual = deficit * rest_target - rest * deficit_target
            slope = determinant * (rest_target * rest + deficit_target * deficit) + _TINY
            theta2 -= _divide(residual * deficit * rest, slope)
        theta2 = min(max(theta2, lower), upper)
        g_x, g_y = self.finger.proximal_frame_tip(theta2)
        if max_iterations > 1 and abs(g_x * g_x + g_y * g_y - distance * distance) > self.radial_tolerance * distance:
            theta2, iterations = self.settle(theta2, lower, upper, deficit_target, rest_target, max_iterations - 1)
            g_x, g_y = self.finger.proximal_frame_tip(theta2)
        nudged = x + _TINY
        theta1 = math.atan2(y * g_x - nudged * g_y + 0.0, nudged * g_x + y * g_y)
        limits = self.limits
        if limits is None:
            return theta1, theta2, g_x, g_y, distance != reach, iterations
        (lower1, upper1), (lower2, upper2) = limits.theta1, limits.theta2
        if distance == reach:  # the branch's theta2, or its mirror (``exact._within_limits``)
            turned, gap = _into_arc(theta1, lower1, upper1)
            if lower2 - _slack(lower2) <= theta2 <= upper2 + _slack(upper2) and gap == 0.0:
                return turned, self.along_the_limit(limits, turned, theta2, x, y), g_x, g_y, False, iterations
            mirror = math.atan2(y * g_x + nudged * g_y + 0.0, nudged * g_x - y * g_y)
            turned, gap = _into_arc(mirror, lower1, upper1)
            if lower2 - _slack(lower2) <= -theta2 <= upper2 + _slack(upper2) and gap == 0.0:
                return turned, self.along_the_limit(limits, turned, -theta2, x, y), g_x, g_y, False, iterations
        theta1, theta2, outside, extra = self.resolve(limits, x, y, reach, max_iterations)
        return theta1, theta2, g_x, g_y, outside, iterations + extra

    def along_the_limit(self, limits: LimitFloats, theta1: float, theta2: float, x: float, y: float) -> float:
        """theta2 inside its limits, after ``workspace.limits.along_the_limit``'s step where theta1 is on a limit."""
        lower2, upper2 = limits.theta2
        theta2 = min(max(theta2, lower2), upper2)
        if theta1 not in limits.theta1:
            return theta2
        tip_x, tip_y, (_, column_x, _, column_y) = self.finger.tip_and_jacobian(theta1, theta2)
        step = _divide((tip_x - x) * column_x + (tip_y - y) * column_y, column_x * column_x + column_y * column_y)
        return min(max(theta2 - (step if math.isfinite(step) else 0.0), lower2), upper2)

    def root(
        self, start: float, end: float, reach_start: float, reach_end: float, distance: float, max_iterations: int
    ) -> tuple[float, int]:
        """``workspace.limits._root``: theta2 in [start, end] with abs(g(theta2)) = distance, and the iterations."""
        rising = reach_end >= reach_start
        square = distance * distance
        spread = reach_end * reach_end - reach_start * reach_start
        fraction = _divide(square - reach_start * reach_start, spread)
        fraction = 0.5 if fraction != fraction else min(max(fraction, 0.0), 1.0)
        theta2 = start + (end - start) * fraction
        lower, upper = start, end
        tolerance = _RADIAL_ULPS * _EPS * self.r_max * distance
        resolution = 4.0 * _EPS * max(abs(start), abs(end))
        step_before_last = last_step = end - start
        iterations = 0
        settled = upper - lower <= resolution
        for _ in range(max_iterations):
            if settled:
                break
            g_x, g_y = self.finger.proximal_frame_tip(theta2)
            miss = g_x * g_x + g_y * g_y - square
            slope = -2.0 * self.evaluate(theta2)[2]
            if (miss < 0.0) == rising:
                lower = theta2
            else:
                upper = theta2
            newton_step = _divide(-miss, slope)
            newton = theta2 + newton_step
            inside = lower <= newton <= upper and 2.0 * abs(newton_step) <= abs(step_before_last)
            candidate = newton if inside else 0.5 * (lower + upper)
            if abs(miss) <= tolerance:
                break
            step_before_last, last_step = last_step, candidate - theta2
            theta2 = candidate
            iterations += 1
            settled = upper - lower <= resolution
        return min(max(theta2, start), end), iterations

    def distance_to_arc(
        self, limits: LimitFloats, theta2: float, x: float, y: float, distance: float
    ) -> tuple[float, float]:
        """``workspace.limits._distance_to_arc``: the squared distance to the arc at theta2, and its theta1."""
        g_x, g_y = self.finger.proximal_frame_tip(theta2)
        lower1, upper1 = limits.theta1
        turned, gap = _into_arc(_turn(x, y, g_x, g_y), lower1, upper1, snap=False)
        radius = math.sqrt(g_x * g_x + g_y * g_y)
        half = math.sin(0.5 * gap)
        return (radius - distance) ** 2 + 4.0 * radius * distance * half * half, turned

    def resolve(
        self, limits: LimitFloats, x: float, y: float, distance: float, max_iterations: int
    ) -> tuple[float, float, bool, int]:
        """``workspace.limits.resolve``: theta1, theta2, whether the target lies outside the limited workspace,
        and the iterations."""
        lower1, upper1 = limits.theta1
        slack = _RADIAL_ULPS * _EPS * self.r_max
        iterations = 0
        for start, end, reach_start, reach_end in limits.pieces:
            if not min(reach_start, reach_end) - slack <= distance <= max(reach_start, reach_end) + slack:
                continue
            root, taken = self.root(start, end, reach_start, reach_end, distance, max_iterations)
            iterations += taken
            turned, gap = _into_arc(_turn(x, y, *self.finger.proximal_frame_tip(root)), lower1, upper1)
            if gap == 0.0:
                return turned, self.along_the_limit(limits, turned, root, x, y), False, iterations
        return (*self.nearest(limits, x, y, distance), True, iterations)

    def edge_minimum(self, limits: LimitFloats, edge: float, x: float, y: float) -> tuple[float, float]:
        """``workspace.limits._edge_minimum`` for one target: theta2 and h(theta2) along theta1 = ``edge``."""
        finger = self.finger
        l1, l2, l3, rate = finger.l1, finger.l2, finger.l3, finger.rate
        cos_edge, sin_edge = math.cos(edge), math.sin(edge)
        target_x, target_y = x * cos_edge + y * sin_edge, y * cos_edge - x * sin_edge
        lower2, upper2 = limits.theta2
        grid = [lower2 + (upper2 - lower2) * (k / NEAREST_SAMPLES) for k in range(NEAREST_SAMPLES + 1)]

        def squared(t: float) -> float:
            g_x, g_y = self.finger.proximal_frame_tip(t)
            return (g_x - target_x) ** 2 + (g_y - target_y) ** 2

        values = [squared(t) for t in grid]
        padded = [math.inf, *values, math.inf]
        local = [k for k in range(len(values)) if values[k] <= padded[k] and values[k] <= padded[k + 2]]
        basins = sorted(local, key=values.__getitem__)[:NEAREST_BASINS]
        basins += basins[:1] * (NEAREST_BASINS - len(basins))  # fewer: the lowest again
        found = []
        for k in basins:
            t, lower, upper = grid[k], grid[max(k - 1, 0)], grid[min(k + 1, NEAREST_SAMPLES)]
            for _ in range(NEWTON_STEPS):
                cos1, sin1, cos2, sin2 = math.cos(t), math.sin(t), math.cos(rate * t), math.sin(rate * t)
                offset_x, offset_y = l1 + l2 * cos1 + l3 * cos2 - target_x, l2 * sin1 + l3 * sin2 - target_y
                slope_x, slope_y = -(l2 * sin1 + l3 * rate * sin2), l2 * cos1 + l3 * rate * cos2
                bend = rate * rate * l3
                curve_x, curve_y = -(l2 * cos1 + bend * cos2), -(l2 * sin1 + bend * sin2)
                first = offset_x * slope_x + offset_y * slope_y
                second = slope_x * slope_x + slope_y * slope_y + offset_x * curve_x + offset_y * curve_y
                if first > 0.0:
                    upper = t
                else:
                    lower = t
                newton = t - _divide(first, second)
                step = newton if second > 0.0 and lower <= newton <= upper else 0.5 * (lower + upper)
                if step == t:
                    break
                t = step
            found.append((squared(t), t))
        value, t = min(found, key=lambda item: item[0])
        return t, value

    def nearest(self, limits: LimitFloats, x: float, y: float, distance: float) -> tuple[float, float]:
        """``workspace.limits._nearest`` for one target: theta1, theta2 of the nearest point of the workspace."""
        lower1, upper1 = limits.theta1
        candidates = [end for piece in limits.pieces for end in piece[:2]]
        candidates = candidates[::2] + candidates[1::2]  # the starts, then the ends (the batched order)
        value, theta1, theta2 = math.inf, 0.0, 0.0
        for end in candidates:
            squared, turned = self.distance_to_arc(limits, end, x, y, distance)
            if squared < value:
                value, theta1, theta2 = squared, turned, end
        reach_low, reach_high, angle_low, angle_high = limits.extremes
        if upper1 - lower1 >= _TURN:
            if not reach_low <= distance <= reach_high:  # theta1 free: the extreme of abs(g) nearest to r
                theta2 = angle_low if distance < reach_low else angle_high
                theta1 = self.distance_to_arc(limits, theta2, x, y, distance)[1]
            return theta1, theta2
        for edge in (lower1, upper1):
            angle, squared = self.edge_minimum(limits, edge, x, y)
            if squared < value:
                value, theta1, theta2 = squared, edge, angle
        return theta1, theta2


def solve_exact_floats(
    fingers: tuple[ExactFloats, ...], targets: Tensor, tolerance: float, max_iterations: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """theta, joints, error, iterations and status of a few detached targets ``(..., F, 2)`` of the F
    ``fingers`` (``(..., 2)`` for one), as ``_solve_batch`` gives them."""
    dtype = targets.dtype
    exact_output = dtype == torch.float64 and all(item.limits is None for item in fingers)  # as in _solve_batch
    couplings = _round([item.finger.coupling for item in fingers], dtype)
    thetas: list[float] = []
    joints: list[float] = []
    errors: list[float] = []
    counts: list[int] = []
    statuses: list[Status] = []
    for index, (x, y) in enumerate(targets.reshape(-1, 2).tolist()):
        model = fingers[index % len(fingers)]
        valid = math.isfinite(x) and math.isfinite(y)
        if not valid:
            x, y = 0.0, 0.0  # solved as the origin, then reported INVALID with theta = 0
        theta1, theta2, g_x, g_y, unreachable, iterations = model.solve(x, y, max_iterations)
        iterations += valid and max_iterations > 0  # the first step counts for finite targets only
        if exact_output:
            cos1, sin1 = math.cos(theta1), math.sin(theta1)
            tip_x, tip_y = cos1 * g_x - sin1 * g_y, sin1 * g_x + cos1 * g_y
        else:
            theta1, theta2 = _round((theta1, theta2), dtype)
            tip_x, tip_y, _ = model.finger.tip_and_jacobian(theta1, theta2)
        error = math.sqrt((tip_x - x) * (tip_x - x) + (tip_y - y) * (tip_y - y))
        if not valid:
            theta1, theta2, error = 0.0, 0.0, math.inf
        thetas += (theta1, theta2)
        joints += (theta1, theta2, theta2 * couplings[index % len(fingers)])  # eq. 4
        errors.append(error)
        counts.append(iterations)
        if not error > tolerance:
            statuses.append(Status.SOLVED)
        elif not valid:
            statuses.append(Status.INVALID)
        else:  # UNREACHABLE outside the annulus or the joint limits, NOT_CONVERGED inside them
            statuses.append(Status.UNREACHABLE if unreachable else Status.NOT_CONVERGED)
    shape, device = targets.shape[:-1], targets.device
    return (
        tensor_of(thetas, dtype, (*shape, 2), device),
        tensor_of(joints, dtype, (*shape, 3), device),
        tensor_of(errors, dtype, shape, device),
        tensor_of(counts, torch.int32, shape, device),
        tensor_of(statuses, torch.int8, shape, device),
    )
