"""The exact batched solver of the coupled finger: theta2 from abs(p) by a 1-D root find, then theta1.

The fingertip at theta1 = 0 (eqs 2-3) is g(t) = l1 + l2 exp(i t) + l3 exp(i (1 + lambda) t) with
t = theta2, and det J = -(1/2) d abs(g)^2 / dt (Sec. 7.2 of Kim 2014 places the singularity). With
theta2* the first zero of det J above 0 (``workspace.theta2_singular``), abs(g) decreases strictly on
[0, theta2*], so every target of the annulus [r_min, r_max] has exactly one solution there: abs(g(theta2)) = abs(p),
theta1 = atan2(y, x) - arg g(theta2).

The root is found in variables that stay linear at both singular circles. With
D(t) = sqrt(r_max^2 - abs(g(t))^2) (``kinematics.stretch_deficit``, linear in t at t = 0) and
S(t) = sqrt(abs(g(t))^2 - r_min^2) (linear in theta2* - t at t = theta2*), D^2 + S^2 = R^2 is constant,
and a target gives D_p = sqrt((r_max - abs(p)) (r_max + abs(p))) and S_p alike, without cancellation.
h(t) = D(t) S_p - S(t) D_p = R^2 sin(phi(t) - phi_p), phi = atan2(D, S), increases on [0, theta2*], and
its slope det J (S_p S + D_p D) / (D S) stays finite at both ends. D comes from a sum of positive terms
and S from the components of g (``_Geometry.evaluate``), each exact to rounding where it is small.

* w = D / (D + S) runs from 0 to 1 over [0, theta2*] and t(w) is smooth at both ends. A cubic
  Hermite table of t(w) on a uniform grid of ``TABLE_CELLS`` cells, built once per geometry (and
  cached), gives the first guess; its cell [t_k, t_k+1] brackets the root. Where abs(g) is not nearly
  flat the guess is good to about 1e-10 rad (a few pm at the fingertip of the presets), and one Newton
  step on h, kept inside the cell, reaches rounding.
* Where abs(g) is nearly flat inside (0, theta2*) (det J has a deep minimum there), t(w) is steep and
  the guess can be far off. Every target is therefore checked after that step: where abs(g(theta2))^2
  misses abs(p)^2 by more than rounding (``_RADIAL_ULPS``), the target goes on with a safeguarded Newton
  iteration (``_safeguarded_solve``: a bisection of the bracket wherever Newton would leave it or stops
  halving its steps), which converges on every finger: the bracket halves at least every second step.
  A reachable target left above the tolerance (``max_iterations`` too small, or a tolerance below
  rounding) is NOT_CONVERGED, never UNREACHABLE. The table nodes are found by the same iteration.

With joint limits, or where abs(g) falls below r_min after theta2*, the solution is then checked against
the limits (``_within_limits``): the branch's theta2, its mirror -theta2, else the later pieces of
theta2's domain or the nearest point of the limited workspace (``fingerik_torch.workspace.limits``).

The work is done in float64 for every input dtype, chunk by chunk (``chunk_size`` targets), so the
memory above the inputs and outputs stays a few MB for any batch; on a multi-threaded CPU the chunks
go to single-threaded workers (``_chunk_workers``). A call of at most ``SCALAR_MAX_TARGETS`` targets
(a controller's step) runs the same steps on Python floats instead (``fingerik_torch.solve.exact_scalar``,
from the same cached table), where the batched solver's cost would be per-op overhead.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from dataclasses import field as dataclass_field

import torch
from torch import Tensor

from .. import kinematics
from .._checks import check_count, check_tolerance
from ..result import IKResult, default_tolerance
from ..tree.protocol import PlanarClosedForm, has_closed_forms
from ..workspace.constants import FingerConstants
from ..workspace.limits import Branches, along_the_limit, angle_slack, into_arc, resolve
from .exact_scalar import ExactFloats, LimitFloats, solve_exact_floats
from .implicit import attach_implicit_gradient, needs_gradient
from .scalar import SCALAR_MAX_TARGETS

__all__ = ["solve_exact", "ExactSettings", "StretchTable", "stretch_table"]

TABLE_CELLS = 256
DEFAULT_CHUNK_SIZE = {"cpu": 1 << 14, "cuda": 1 << 21}  # in one CPU thread, a chunk's temporaries stay in L2
_THREADED_CHUNK_SIZE = 1 << 16  # chunks for several CPU workers: fewer Python calls per target share the GIL
_TABLE_ITERATIONS = 128  # the nodes, from [0, theta2*]; the bracket halves at least every second step
_EPS = torch.finfo(torch.float64).eps
_RADIAL_ULPS = 8.0  # a target is settled when abs(abs(g)^2 - abs(p)^2) <= 8 eps r_max abs(p)
_TINY = 1e-300  # keeps 0/0 first Newton steps at the singular circles at 0; nudges the origin to +x
_CACHE_SIZE = 16
_cache: dict[int, StretchTable] = {}  # by id(table.constants)
_workers: dict[int, ThreadPoolExecutor] = {}
_PER_THREAD_SETTINGS = "ATen parallel backend: OpenMP" in torch.__config__.parallel_info()
os.register_at_fork(after_in_child=_workers.clear)  # a forked child (e.g. a DataLoader worker) has no threads


@dataclass(frozen=True)
class ExactSettings:
    """Settings of ``solve_exact``, checked when built (``ValueError`` naming the field).

    Attributes:
        tolerance: fingertip error in metres up to which a target is SOLVED (None: 1e-9 in float64,
            1e-6 in float32), so that a target a rounding error outside the annulus is SOLVED and one
            farther out UNREACHABLE.
        max_iterations: iterations per target: the first is the Newton step from the table guess,
            which settles a target wherever abs(g) is not nearly flat; the rest go to the targets it does
            not settle (0 keeps the table guess).
        chunk_size: targets per chunk (None: 2^14 on a CPU in one thread, 2^16 when the chunks go to
            several threads, 2^21 on CUDA); any batch size works.
    """

    tolerance: float | None = None
    max_iterations: int = 100
    chunk_size: int | None = None

    def __post_init__(self) -> None:
        check_tolerance("solve_exact tolerance", self.tolerance)
        check_count("solve_exact max_iterations", self.max_iterations, minimum=0)
        check_count("solve_exact chunk_size", self.chunk_size, minimum=1, optional=True)


@dataclass(frozen=True)
class _Geometry:
    """Float64 constants of F fingers as ``(F, 1)`` columns, broadcasting against ``(F, n)`` batches."""

    lengths: Tensor  # (F, 1, 3)
    l1: Tensor
    l2: Tensor
    l3: Tensor
    coupling: Tensor
    coupled: Tensor  # 1 + lambda
    theta2_singular: Tensor
    r_min: Tensor
    r_max: Tensor
    deficit_max: Tensor  # R = D(theta2*)
    radial_tolerance: Tensor  # _RADIAL_ULPS eps r_max
    weights: tuple[Tensor, ...]  # l1 l2, l1 l3, l2 l3, l1 l3 (1 + lambda), l2 l3 lambda

    @staticmethod
    def of(constants: FingerConstants) -> _Geometry:
        """The columns of a finger's or a hand's ``FingerConstants``."""
        lengths = constants.lengths.reshape(-1, 1, 3)
        coupling, theta2_singular, r_min, r_max, deficit_max = (
            value.reshape(-1, 1)
            for value in (
                constants.coupling,
                constants.theta2_singular,
                constants.r_min,
                constants.r_max,
                constants.deficit_max,
            )
        )
        l1, l2, l3 = lengths.unbind(-1)
        weights = tuple(constants.stretch_weights.reshape(-1, 1, 5).unbind(-1))
        return _Geometry(
            lengths,
            l1,
            l2,
            l3,
            coupling,
            1.0 + coupling,
            theta2_singular,
            r_min,
            r_max,
            deficit_max,
            _RADIAL_ULPS * _EPS * r_max,
            weights,
        )

    def take(self, fingers: Tensor) -> _Geometry:
        """The constants of finger ``fingers[j]`` in column j: ``(1, m)`` rows against ``(1, m)`` targets."""

        def pick(value: Tensor) -> Tensor:
            return value[fingers].transpose(0, 1)  # (F, 1, ...) -> (1, m, ...)

        columns = {field.name: pick(getattr(self, field.name)) for field in fields(self) if field.name != "weights"}
        return _Geometry(**columns, weights=tuple(pick(weight) for weight in self.weights))

    def evaluate(self, theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """D(theta2) (``kinematics.stretch_deficit``), S(theta2) and det J (``kinematics.jacobian_determinant``)
        from the sines and cosines of a = theta2 / 2 and c = lambda theta2 / 2 (and of their sum,
        the coupled half angle b = (1 + lambda) theta2 / 2, by the addition theorems).

        D^2 / 4 = l1 l2 sin^2 a + l1 l3 sin^2 b + l2 l3 sin^2 c is a sum of positive terms, exact to rounding
        near theta2 = 0. S^2 = abs(g)^2 - r_min^2 comes from the components g_x = r_max - 2 (l2 sin^2 a +
        l3 sin^2 b), g_y = 2 (l2 sin a cos a + l3 sin b cos b), whose rounding is that of the forward
        kinematics, about eps r_max (R^2 - D^2 would lose digits where abs(g) is small against R)."""
        half = 0.5 * theta2
        lagging = half * self.coupling
        sin_a, cos_a, sin_c, cos_c = torch.sin(half), torch.cos(half), torch.sin(lagging), torch.cos(lagging)
        sin_b = torch.addcmul(sin_a * cos_c, cos_a, sin_c)
        cos_b = torch.addcmul(cos_a * cos_c, sin_a, sin_c, value=-1.0)
        square_a, square_b, square_c = sin_a * sin_a, sin_b * sin_b, sin_c * sin_c
        twice_a, twice_b, twice_c = sin_a * cos_a, sin_b * cos_b, sin_c * cos_c  # sin(2 x) / 2
        l1l2, l1l3, l2l3, l1l3_coupled, l2l3_lagging = self.weights
        terms = (l1l2 * square_a).addcmul_(l1l3, square_b).addcmul_(l2l3, square_c)  # D^2 / 4, no cancellation
        determinant = (l1l2 * twice_a).addcmul_(l1l3_coupled, twice_b).addcmul_(l2l3_lagging, twice_c)
        g_x = (self.l2 * square_a).addcmul_(self.l3, square_b).mul_(-2.0).add_(self.r_max)
        half_g_y = (self.l2 * twice_a).addcmul_(self.l3, twice_b)
        rest = (g_x * g_x).sub_(self.r_min * self.r_min).addcmul_(half_g_y, half_g_y, value=4.0).clamp_min_(0.0)
        return 2.0 * torch.sqrt(terms), rest.sqrt_(), 2.0 * determinant

    def newton_step(
        self, theta2: Tensor, lower: Tensor, upper: Tensor, deficit_target: Tensor, rest_target: Tensor
    ) -> Tensor:
        """One Newton step on h(t) = D(t) S_p - S(t) D_p, kept inside [lower, upper]."""
        deficit, rest, determinant = self.evaluate(theta2)
        residual = deficit * rest_target - rest * deficit_target
        # t - h / h' with h' = det J (S_p S + D_p D) / (D S)
        slope = determinant * (rest_target * rest + deficit_target * deficit) + _TINY
        return torch.clamp(theta2 - residual * deficit * rest / slope, lower, upper)

    def target_deficit_and_rest(self, distance: Tensor) -> tuple[Tensor, Tensor]:
        """(D_p, S_p) of targets at ``distance`` in [r_min, r_max], without cancellation."""
        deficit = torch.sqrt((self.r_max - distance) * (self.r_max + distance))
        rest = torch.sqrt((distance - self.r_min) * (distance + self.r_min))
        return deficit, rest

    def tip(self, theta2: Tensor) -> tuple[Tensor, Tensor]:
        """g(theta2) = (g_x, g_y), the fingertip at theta1 = 0 (``kinematics.proximal_frame_tip``)."""
        return kinematics.proximal_frame_tip(theta2, self.lengths, self.coupling)

    def unsettled(self, g_x: Tensor, g_y: Tensor, distance: Tensor) -> Tensor:
        """Where abs(g)^2 misses distance^2 by more than rounding: abs(g) - distance above about
        ``_RADIAL_ULPS / 2`` eps r_max."""
        miss = (g_x * g_x).addcmul_(g_y, g_y).sub_(distance * distance).abs_()
        return miss > self.radial_tolerance * distance


def _safeguarded_solve(
    geometry: _Geometry,
    theta2: Tensor,
    lower: Tensor,
    upper: Tensor,
    deficit_target: Tensor,
    rest_target: Tensor,
    max_iterations: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Solve h(t) = 0 in the bracket [lower, upper] from ``theta2`` by Newton with bisection (rtsafe).

    A step bisects the bracket where Newton would leave it or would not halve the step before last, so
    the bracket halves at least every second step and the iteration converges on every finger, also
    where rounding makes the sign of h noisy (a flat stretch of abs(g)). A target is settled when a
    Newton step moves its fingertip by at most 2 eps r_max (abs(d abs(g) / dt) = abs(det J) / abs(g)),
    or its bracket is within 4 ulp of theta2*.

    Returns:
        theta2, the iterations each target took (int32) and whether it settled, all of ``theta2``'s shape.
    """
    resolution = 4.0 * _EPS * geometry.theta2_singular
    r_min_squared, reach_rounding = geometry.r_min * geometry.r_min, 2.0 * _EPS * geometry.r_max
    settled = torch.zeros_like(theta2, dtype=torch.bool)
    iterations = torch.zeros_like(theta2, dtype=torch.int32)
    step_before_last = last_step = upper - lower
    for _ in range(max_iterations):
        deficit, rest, determinant = geometry.evaluate(theta2)
        residual = deficit * rest_target - rest * deficit_target
        below = residual < 0.0  # the root lies above theta2
        lower, upper = torch.where(below, theta2, lower), torch.where(below, upper, theta2)
        newton_step = -residual * deficit * rest / (determinant * (rest_target * rest + deficit_target * deficit))
        newton = theta2 + newton_step
        # D S = 0 at t = 0 and t = theta2*, where Newton cannot leave them (at theta2* = pi with det J(pi) != 0,
        # S ~ sqrt(pi - t) and the step is 0): bisect there
        interior = (theta2 > 0.0) & (theta2 < geometry.theta2_singular)
        inside = (newton >= lower) & (newton <= upper) & interior
        # the Newton step moves the fingertip by rounding only: settled at Newton's point (also where
        # rounding keeps it from halving its steps)
        still = inside & ((determinant * newton_step).abs() <= reach_rounding * torch.sqrt(rest * rest + r_min_squared))
        bisect = ~(inside & (2.0 * newton_step.abs() <= step_before_last.abs())) & ~still  # NaN (0 / 0) bisects
        candidate = torch.where(bisect, 0.5 * (lower + upper), newton)
        step = candidate - theta2
        active = ~settled
        theta2 = torch.where(active, candidate, theta2)
        iterations += active.to(torch.int32)
        settled |= (upper - lower <= resolution) | still
        step_before_last, last_step = (
            torch.where(active, last_step, step_before_last),
            torch.where(active, step, last_step),
        )
        if bool(settled.all()):
            break
    return theta2, iterations, settled


@dataclass(frozen=True)
class StretchTable:
    """The geometry of F fingers and the Hermite table of t(w) on ``TABLE_CELLS`` cells per finger.

    ``cells`` ``(F * TABLE_CELLS, 5)``: rows (a0, a1, a2, a3, t_k+1), t = a0 + a1 s + a2 s^2 + a3 s^3
    on cell k with s = K w - k in [0, 1].
    """

    constants: FingerConstants
    geometry: _Geometry
    cells: Tensor
    _floats: dict[tuple[float, ...], tuple[ExactFloats, ...]] = dataclass_field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    _branches: dict[tuple[float, ...], Branches | None] = dataclass_field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    @property
    def fingers(self) -> int:
        return self.geometry.coupling.shape[0]

    def floats(self, limits: tuple[float, ...]) -> tuple[ExactFloats, ...]:
        """The table per finger as Python floats, with the joint limits ``limits`` (lo1, hi1, lo2, hi2 per
        finger, flat), for the latency path (cached by limits)."""
        found = self._floats.get(limits)
        if found is None:
            if len(self._floats) >= _CACHE_SIZE:
                self._floats.pop(next(iter(self._floats)))
            found = self._floats[limits] = self._build_floats(limits)
        return found

    def _build_floats(self, limits: tuple[float, ...]) -> tuple[ExactFloats, ...]:
        """Per finger, with the joint limits ``limits`` (lo1, hi1, lo2, hi2 per finger, flat)."""
        branches = self.branches(limits)
        pieces = (
            [None] * self.fingers
            if branches is None
            else [None if simple else LimitFloats(*rest) for *rest, simple in branches.floats()]
        )
        constants = self.constants
        radial = self.geometry.radial_tolerance.reshape(-1).tolist()
        weights = constants.stretch_weights.reshape(-1, 5).tolist()
        cells = self.cells.view(self.fingers, -1, 5).tolist()
        rows = zip(constants.fingers, constants.reach_floats, pieces, radial, weights, cells, strict=True)
        return tuple(
            ExactFloats(finger, singular, r_min, r_max, piece, tolerance, tuple(weight), tuple(map(tuple, cell_rows)))
            for finger, (singular, r_min, r_max), piece, tolerance, weight, cell_rows in rows
        )

    def branches(self, limits: tuple[float, ...]) -> Branches | None:
        """The ``Branches`` of the joint limits ``limits`` (lo1, hi1, lo2, hi2 per finger, flat), or None
        where every finger is ``simple`` (cached by limits)."""
        if limits not in self._branches:
            if len(self._branches) >= _CACHE_SIZE:
                self._branches.pop(next(iter(self._branches)))
            geometry = self.geometry
            bounds = torch.tensor(limits, dtype=torch.float64, device=geometry.coupling.device).view(-1, 2, 2)
            with torch._C._DisableFuncTorch():
                found = Branches.of(
                    geometry.lengths[:, 0],
                    geometry.coupling[:, 0],
                    bounds,
                    geometry.theta2_singular[:, 0],
                    geometry.r_min[:, 0],
                )
            self._branches[limits] = None if bool(found.simple.all()) else found
        return self._branches[limits]

    @staticmethod
    def build(constants: FingerConstants) -> StretchTable:
        """The table of a finger's or a hand's ``FingerConstants``."""
        geometry = _Geometry.of(constants)
        nodes = _solve_nodes(geometry)  # (F, K+1) t_k at w_k = k / K
        return StretchTable(constants, geometry, _hermite_cells(nodes, _node_slopes(geometry, nodes)))

    def guess(self, position: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Hermite guess of theta2 and its bracket (lower, upper) at w = ``position`` ``(F, n)`` in [0, 1]."""
        position = position * TABLE_CELLS
        cell = position.floor().clamp_(max=TABLE_CELLS - 1)
        position -= cell  # s in [0, 1]
        row = cell.to(torch.int64)
        if self.fingers > 1:
            row += torch.arange(0, self.fingers * TABLE_CELLS, TABLE_CELLS, device=row.device)[:, None]
        a0, a1, a2, a3, upper = self.cells.index_select(0, row.view(-1)).view(*row.shape, 5).unbind(-1)
        return torch.addcmul(a0, position, torch.addcmul(a1, position, torch.addcmul(a2, position, a3))), a0, upper


def _solve_nodes(geometry: _Geometry) -> Tensor:
    """``(F, K+1)`` roots t_k of the nodes w_k = k / K: t_0 = 0, t_K = theta2*, and the inner ones by
    ``_safeguarded_solve`` from [0, theta2*]."""
    w = torch.linspace(0.0, 1.0, TABLE_CELLS + 1, dtype=torch.float64, device=geometry.coupling.device)[1:-1]
    norm = torch.sqrt(w * w + (1.0 - w) * (1.0 - w))
    deficit_target, rest_target = geometry.deficit_max * (w / norm), geometry.deficit_max * ((1.0 - w) / norm)
    upper = geometry.theta2_singular.expand_as(deficit_target)
    lower = torch.zeros_like(upper)
    inner, _, _ = _safeguarded_solve(geometry, w * upper, lower, upper, deficit_target, rest_target, _TABLE_ITERATIONS)
    return torch.cat((lower[:, :1], inner, geometry.theta2_singular), dim=1)


def _node_slopes(geometry: _Geometry, nodes: Tensor) -> Tensor:
    """``(F, K+1)`` dt/dw = (D S / det J) (D + S)^2 / R^2 at the nodes, and its limits at both ends,
    R / sqrt(abs(d det J / dt)), where D and S are linear in t."""
    radius, coupling = geometry.deficit_max, geometry.coupling
    deficit, rest, determinant = geometry.evaluate(nodes)
    slopes = deficit * rest * (deficit + rest) ** 2 / (determinant * radius**2)
    ends = nodes[:, [0, -1]]
    curvature = (
        geometry.l1 * geometry.l2 * torch.cos(ends)
        + geometry.l1 * geometry.l3 * (1.0 + coupling) ** 2 * torch.cos((1.0 + coupling) * ends)
        + geometry.l2 * geometry.l3 * coupling**2 * torch.cos(coupling * ends)
    )  # d det J / dt at t = 0 and t = theta2*
    end_slopes = radius / torch.sqrt(curvature.abs())
    # where det J does not vanish at theta2* (then theta2* = pi), S^2 is linear in t and dt/dw = 0
    regular_end = determinant[:, -1:].abs() > 1e-9 * radius**2
    slopes[:, :1] = end_slopes[:, :1]
    slopes[:, -1:] = torch.where(regular_end, 0.0, end_slopes[:, 1:])
    return slopes


def _hermite_cells(nodes: Tensor, slopes: Tensor) -> Tensor:
    """``(F * K, 5)`` cubic coefficients of each cell in s = K w - k, and the cell's upper node."""
    width = 1.0 / TABLE_CELLS
    left, right = nodes[:, :-1], nodes[:, 1:]
    slope_left, slope_right = width * slopes[:, :-1], width * slopes[:, 1:]
    rise = right - left
    a2 = 3.0 * rise - 2.0 * slope_left - slope_right
    a3 = slope_left + slope_right - 2.0 * rise
    return torch.stack((left, slope_left, a2, a3, right), dim=-1).reshape(-1, 5)


def stretch_table(finger: PlanarClosedForm) -> StretchTable:
    """The ``StretchTable`` of ``finger``'s current geometry (cached with its ``FingerConstants``).

    The constants are plain float64 tensors made from the geometry's values (``FingerConstants.of``), and
    the table is built from them with ``torch.func`` transforms switched off (a factory function under
    ``jacrev`` or ``grad`` returns a wrapped tensor, which outlives its transform in the cache and breaks
    a later ``torch.compile``), so the cache holds plain float64 tensors only. It is keyed by the
    constants' identity, which its entry keeps alive.
    """
    constants = FingerConstants.of(finger.lengths, finger.coupling)
    table = _cache.get(id(constants))
    if table is None:
        with torch._C._DisableFuncTorch():
            table = StretchTable.build(constants)
        if len(_cache) >= _CACHE_SIZE:
            _cache.pop(next(iter(_cache)))
        _cache[id(constants)] = table
    return table


@dataclass(frozen=True)
class _Chunk:
    """The float64 solution of a chunk of targets, each field ``(F, n)``."""

    theta1: Tensor
    theta2: Tensor
    g_x: Tensor  # g(theta2)
    g_y: Tensor
    valid: Tensor  # finite target
    outside: Tensor  # outside the (limited) workspace: solved for its nearest point
    iterations: Tensor  # int32


def _solve_chunk(table: StretchTable, xy: Tensor, max_iterations: int, branches: Branches | None = None) -> _Chunk:
    """Solve float64 targets ``xy`` ``(2, F, n)``; non-finite ones are set to the origin in place.

    With ``max_iterations <= 1`` and no ``branches`` the work is elementwise, without data-dependent
    branches (so it compiles as one graph); beyond, the targets the first step leaves unsettled are
    gathered and go on with ``_safeguarded_solve``. With ``branches`` (joint limits, or a finger whose
    abs(g) falls below r_min after theta2*) the solution is checked against the limits
    (``_within_limits``).
    """
    geometry = table.geometry
    x, y = xy.unbind(0)
    valid = (x * 0.0 + y * 0.0) == 0.0  # 0 * inf and 0 * nan are nan (cheaper than isfinite on CPU)
    x, y = xy.nan_to_num_(0.0, 0.0, 0.0).unbind(0)
    reach = torch.addcmul(x * x, y, y).sqrt_()
    distance = torch.clamp(reach, geometry.r_min, geometry.r_max)  # nearest reachable, same direction
    outside = distance != reach
    deficit_target, rest_target = geometry.target_deficit_and_rest(distance)
    theta2, lower, upper = table.guess(deficit_target / (deficit_target + rest_target))
    if max_iterations > 0:
        theta2 = geometry.newton_step(theta2, lower, upper, deficit_target, rest_target)
    else:
        theta2 = torch.clamp(theta2, lower, upper)  # the cubic may overshoot its cell by rounding
    g_x, g_y = geometry.tip(theta2)
    iterations = valid.to(torch.int32) if max_iterations > 0 else torch.zeros_like(valid, dtype=torch.int32)
    if max_iterations > 1:
        unsettled_mask = geometry.unsettled(g_x, g_y, distance)
        if bool(unsettled_mask.any()):
            flat = unsettled_mask.view(-1).nonzero().squeeze(1)
            state = (lower, upper, deficit_target, rest_target)
            solved, tip_x, tip_y, extra = _settle(geometry, flat, theta2, state, max_iterations - 1)
            for field, value in ((theta2, solved), (g_x, tip_x), (g_y, tip_y)):
                field.view(-1)[flat] = value
            iterations.view(-1).index_add_(0, flat, extra)
    # theta1 = arg(p) - arg(g) = arg(p conj(g)); (0, 0) is taken as the +x direction. Adding +0.0
    # turns a -0.0 imaginary part into +0.0, so that atan2 stays in (-pi, pi].
    nudged = x + _TINY
    theta1 = torch.atan2(torch.addcmul(y * g_x, nudged, g_y, value=-1.0).add_(0.0), torch.addcmul(nudged * g_x, y, g_y))
    solution = _Chunk(theta1, theta2, g_x, g_y, valid, outside, iterations)
    return solution if branches is None else _within_limits(branches, x, y, reach, solution, max_iterations)


def _within_limits(
    branches: Branches, x: Tensor, y: Tensor, reach: Tensor, solution: _Chunk, max_iterations: int
) -> _Chunk:
    """The chunk's solution inside the joint limits: the branch's theta2 where it and its theta1 (by whole
    turns) lie inside them, else its mirror -theta2 (theta1 = arg(p g)), else the later pieces of the
    domain or the nearest point (``workspace.limits.resolve``, for the targets gathered). ``simple`` fingers
    keep the branch's solution as it is. ``g_x``, ``g_y`` are left as the branch's."""
    lower1, upper1, lower2, upper2 = (
        value[:, None]
        for value in (branches.theta1_lower, branches.theta1_upper, branches.theta2_lower, branches.theta2_upper)
    )
    simple = branches.simple[:, None]
    theta2, g_x, g_y, outside = solution.theta2, solution.g_x, solution.g_y, solution.outside
    low, high = lower2 - angle_slack(lower2), upper2 + angle_slack(upper2)
    turned, gap = into_arc(solution.theta1, lower1, upper1)
    nudged = x + _TINY
    mirror = torch.atan2(torch.addcmul(y * g_x, nudged, g_y).add_(0.0), torch.addcmul(nudged * g_x, y, g_y, value=-1.0))
    mirror_turned, mirror_gap = into_arc(mirror, lower1, upper1)
    on_branch = simple | (~outside & (theta2 >= low) & (theta2 <= high) & (gap == 0.0))
    on_mirror = ~outside & (theta2 <= -low) & (theta2 >= -high) & (mirror_gap == 0.0)
    theta1 = torch.where(on_branch, turned, mirror_turned)
    theta2 = torch.where(on_branch, theta2, -theta2).clamp_(lower2, upper2)
    held = (on_branch | on_mirror) & ((theta1 == lower1) | (theta1 == upper1))
    if bool(held.any()):
        angles = torch.stack((theta1, theta2), dim=-1)
        lengths, coupling = branches.lengths[:, None, :], branches.coupling[:, None]
        theta2 = torch.where(held, along_the_limit(lengths, coupling, angles, x, y, lower2, upper2), theta2)
    unreachable = outside & simple
    iterations = solution.iterations
    elsewhere = solution.valid & ~on_branch & ~on_mirror
    if bool(elsewhere.any()):
        flat = elsewhere.view(-1).nonzero().squeeze(1)
        fingers = flat // theta2.shape[1]
        angle1, angle2, off, extra = resolve(
            branches, fingers, x.reshape(-1)[flat], y.reshape(-1)[flat], reach.reshape(-1)[flat], max_iterations
        )
        for field, value in ((theta1, angle1), (theta2, angle2), (unreachable, off)):
            field.view(-1)[flat] = value
        iterations = iterations.clone()
        iterations.view(-1).index_add_(0, flat, extra)
    return _Chunk(theta1, theta2, g_x, g_y, solution.valid, unreachable, iterations)


def _settle(
    geometry: _Geometry, flat: Tensor, theta2: Tensor, state: tuple[Tensor, ...], max_iterations: int
) -> tuple[Tensor, ...]:
    """Run ``_safeguarded_solve`` on the targets at flat indices ``flat`` of the ``(F, n)`` chunk.

    Returns:
        ``(m,)`` theta2, g_x, g_y and the iterations of those targets.
    """
    fingers = flat // theta2.shape[1]
    local = geometry.take(fingers) if geometry.coupling.shape[0] > 1 else geometry
    lower, upper, deficit_target, rest_target = (value.reshape(-1)[flat][None] for value in state)
    solved, iterations, _ = _safeguarded_solve(
        local, theta2.view(-1)[flat][None], lower, upper, deficit_target, rest_target, max_iterations
    )
    return tuple(value.squeeze(0) for value in (solved, *local.tip(solved), iterations))


def _chunk_workers(device: torch.device) -> ThreadPoolExecutor | None:
    """Threads that solve whole chunks, each single-threaded, on a CPU with several intra-op threads.

    Splitting the batch by chunk instead of splitting every elementwise op across threads avoids one
    thread barrier per op, which on a loaded machine waits for a descheduled thread at every op.
    One worker per intra-op thread of the caller; none where ``torch.set_num_threads`` is not
    per-thread (a non-OpenMP ATen backend), so the caller's setting is never changed.
    """
    workers = torch.get_num_threads()
    if device.type != "cpu" or workers < 2 or not _PER_THREAD_SETTINGS:
        return None
    if workers not in _workers:
        _workers[workers] = ThreadPoolExecutor(
            workers, thread_name_prefix="fingerik-solve-exact", initializer=torch.set_num_threads, initargs=(1,)
        )
    return _workers[workers]


@dataclass(frozen=True)
class _Batch:
    """A batch of detached targets ``(M, F, 2)`` and the result tensors it fills, chunk by chunk of rows
    (``_solve_rows``): theta ``(M, F, 2)``, joints ``(M, F, 3)``, error, iterations (int32) and status (int8)
    ``(M, F)``, in the targets' dtype and on their device."""

    table: StretchTable
    branches: Branches | None  # None: the branch's solution stands (no limits, abs(g) >= r_min)
    targets: Tensor
    coupling: Tensor  # (F,) lambda in the targets' dtype
    tolerance: float
    max_iterations: int
    theta: Tensor
    joints: Tensor
    error: Tensor
    iterations: Tensor
    status: Tensor

    @staticmethod
    def of(finger: PlanarClosedForm, targets: Tensor, settings: ExactSettings) -> _Batch:
        """The batch of ``targets`` ``(..., F, 2)`` (``(..., 2)`` for one finger), its result tensors empty."""
        table = stretch_table(finger)
        rows = targets.reshape(-1, table.fingers, 2)  # (M, F, 2)
        shape, dtype, device = rows.shape[:-1], targets.dtype, targets.device
        return _Batch(
            table=table,
            branches=table.branches(tuple(finger.limits.reshape(-1).tolist())),
            targets=rows,
            coupling=table.geometry.coupling[:, 0].to(targets.dtype),
            tolerance=default_tolerance(targets.dtype) if settings.tolerance is None else settings.tolerance,
            max_iterations=settings.max_iterations,
            theta=torch.empty_like(rows),
            joints=torch.empty((*shape, 3), dtype=dtype, device=device),
            error=torch.empty(shape, dtype=dtype, device=device),
            iterations=torch.empty(shape, dtype=torch.int32, device=device),
            status=torch.empty(shape, dtype=torch.int8, device=device),
        )

    @property
    def exact_output(self) -> bool:
        """Whether the fingertip exp(i theta1) g(theta2) of the solve is that of the theta returned: unless
        theta is not the branch's (joint limits) or changes after the solve (float32 rounding)."""
        return self.targets.dtype == torch.float64 and self.branches is None

    def result(self, batch_shape: torch.Size) -> IKResult:
        """The filled result, of batch shape ``batch_shape``."""
        return IKResult(
            theta=self.theta.reshape(*batch_shape, 2),
            joints=self.joints.reshape(*batch_shape, 3),
            error=self.error.reshape(batch_shape),
            iterations=self.iterations.reshape(batch_shape),
            status=self.status.reshape(batch_shape),
        )


def _fingers_first(rows: Tensor) -> Tensor:
    """The view ``(k, F, n)`` of result rows ``(n, F, k)`` (``(F, n)`` of ``(n, F)``), the layout of a chunk's
    work (each field a contiguous row of targets per finger): a chunk's results are written into the result
    through it, one strided copy per field and no temporary."""
    return rows.permute(*reversed(range(rows.dim())))


def _solve_rows(batch: _Batch, rows: slice) -> None:
    """Solve the targets ``batch.targets[rows]`` and fill their rows of the result, in named steps."""
    targets = _fingers_first(batch.targets[rows])  # (2, F, n)
    xy = torch.empty(targets.shape, dtype=torch.float64, device=targets.device).copy_(targets)  # contiguous
    solution = _solve_chunk(batch.table, xy, batch.max_iterations, batch.branches)
    theta = _fingers_first(batch.theta[rows])  # (2, F, n): theta is written in the targets' dtype
    theta[0], theta[1] = solution.theta1, solution.theta2
    tip_x, tip_y = _returned_fingertip(batch, solution, theta)
    offset_x, offset_y = tip_x - xy[0], tip_y - xy[1]
    error = torch.addcmul(offset_x * offset_x, offset_y, offset_y).sqrt_()  # (F, n)
    if not bool(solution.valid.all()):
        theta.mul_(solution.valid)  # theta = 0 for non-finite targets
        error.masked_fill_(~solution.valid, math.inf)
    _fingers_first(batch.error[rows]).copy_(error)
    _status_codes(error > batch.tolerance, solution, _fingers_first(batch.status[rows]))
    _fingers_first(batch.iterations[rows]).copy_(solution.iterations)
    batch.joints[rows, :, :2] = batch.theta[rows]
    torch.mul(batch.theta[rows, :, 1], batch.coupling, out=batch.joints[rows, :, 2])  # eq. 4


def _returned_fingertip(batch: _Batch, solution: _Chunk, theta: Tensor) -> tuple[Tensor, Tensor]:
    """The float64 fingertip ``(F, n)`` x and y of the theta returned, ``theta`` ``(2, F, n)``: exp(i theta1)
    g(theta2) from the solve where that is it (``_Batch.exact_output``), else eqs 2-3 afresh."""
    if batch.exact_output:
        cos1, sin1 = torch.cos(solution.theta1), torch.sin(solution.theta1)
        return cos1 * solution.g_x - sin1 * solution.g_y, sin1 * solution.g_x + cos1 * solution.g_y
    geometry = batch.table.geometry
    returned = theta.permute(1, 2, 0).to(torch.float64)  # (F, n, 2), as returned
    tip_x, tip_y = kinematics.fingertip(returned, geometry.lengths, geometry.coupling).unbind(-1)
    return tip_x, tip_y


def _status_codes(failed: Tensor, solution: _Chunk, out: Tensor) -> None:
    """The status codes ``(F, n)`` into ``out``: SOLVED = 0 where the error is within the tolerance (also
    outside the annulus or the joint limits), else UNREACHABLE = 1 outside them, NOT_CONVERGED = 3 inside
    them and INVALID = 2 for non-finite targets (their error is inf, so they have ``failed``)."""
    if bool(failed.any()):
        valid = solution.valid
        out.copy_(failed).add_(~valid).add_(failed & valid & ~solution.outside, alpha=2)
    else:
        out.zero_()


def _solve_batch(finger: PlanarClosedForm, targets: Tensor, settings: ExactSettings) -> IKResult:
    """The result for detached targets, every field filled chunk by chunk (``_solve_rows``): in this thread,
    or by single-threaded workers (``_chunk_workers``) where the caller runs several intra-op threads."""
    batch = _Batch.of(finger, targets, settings)
    workers = _chunk_workers(targets.device)
    default = (
        _THREADED_CHUNK_SIZE if workers else DEFAULT_CHUNK_SIZE.get(targets.device.type, DEFAULT_CHUNK_SIZE["cpu"])
    )
    step = max(1, (settings.chunk_size or default) // batch.table.fingers)
    chunks = [slice(start, start + step) for start in range(0, batch.targets.shape[0], step)]
    if workers is None or len(chunks) == 1:
        for rows in chunks:
            _solve_rows(batch, rows)
    else:
        for done in [workers.submit(_solve_rows, batch, rows) for rows in chunks]:
            done.result()
    return batch.result(targets.shape[:-1])


def _solve_floats(finger: PlanarClosedForm, targets: Tensor, settings: ExactSettings) -> IKResult:
    """``_solve_batch`` for a few targets, on Python floats (``fingerik_torch.solve.exact_scalar``)."""
    fingers = stretch_table(finger).floats(tuple(finger.limits.reshape(-1).tolist()))
    tolerance = default_tolerance(targets.dtype) if settings.tolerance is None else settings.tolerance
    theta, joints, error, iterations, status = solve_exact_floats(fingers, targets, tolerance, settings.max_iterations)
    return IKResult(theta=theta, joints=joints, error=error, iterations=iterations, status=status)


@torch.compiler.disable
def solve_exact(
    finger: PlanarClosedForm,
    targets: Tensor,
    *,
    strict: bool = False,
    tolerance: float | None = None,
    max_iterations: int = ExactSettings.max_iterations,
    chunk_size: int | None = None,
) -> IKResult:
    """Exact inverse kinematics of a ``CoupledFinger`` or a ``PlanarHand`` for a batch of targets.

    In float64 the fingertip of every reachable target is found to rounding, about 1e-15 of the
    finger's size, on every finger ``FingerSpec`` accepts (see the module docstring).

    Args:
        finger: a model with the paper's closed forms, ``protocol.PlanarClosedForm``: a ``CoupledFinger``
            (targets ``(..., 2)``), a ``PlanarHand`` of F fingers (targets ``(..., F, 2)``), ``load_urdf``'s finger.
        targets: fingertip positions (x, y) in metres, float32 or float64, on the finger's device.
        strict: raise ``ValueError`` if any target is not SOLVED.
        tolerance, max_iterations, chunk_size: see ``ExactSettings``; bad values raise ``ValueError``.

    Returns:
        ``IKResult`` of batch shape ``targets.shape[:-1]``, the joints inside the finger's limits. Without
        limits theta2 spans [-pi, pi]: a target of the annulus [r_min, r_max] keeps theta2 in [0, theta2*]
        and theta1 in (-pi, pi]. With limits (any theta1 range, theta2 of either sign) the first piece of
        theta2's domain whose solution lies inside them gives it (``fingerik_torch.workspace.limits``), so
        the fingertip of any joints inside the limits is SOLVED. A target outside the (limited) workspace
        gets the joints of its nearest point and UNREACHABLE (along its direction, +x for the origin,
        where theta1 is free). A reachable target whose error stays above the tolerance (a tolerance below
        rounding, or ``max_iterations`` too small) is NOT_CONVERGED. A non-finite target is INVALID
        with theta = 0. When the targets or the finger's parameters require grad, theta carries the
        implicit gradient (``fingerik_torch.solve.implicit``).

    Under ``torch.compile`` it runs eagerly (a graph break): it looks its table up by value, hands chunks
    to threads and settles a data-dependent subset of targets. Its per-chunk kernel (``_solve_chunk``
    with ``max_iterations=1``) compiles as one graph.

    Example:
        >>> finger = CoupledFinger("index")
        >>> theta = torch.tensor([0.3, 0.8], dtype=torch.float64)
        >>> solve_exact(finger, finger(theta)).theta
        tensor([0.3000, 0.8000], dtype=torch.float64)
    """
    if not has_closed_forms(finger):
        raise TypeError(
            "solve_exact needs a model with the paper's closed forms (PlanarClosedForm: event_shape, lengths, "
            f"coupling), such as a CoupledFinger or a PlanarHand; got {type(finger).__name__}, which is not one: use "
            "solve_dls for any KinematicModel"
        )
    targets = finger.check_targets(targets)
    settings = ExactSettings(tolerance=tolerance, max_iterations=max_iterations, chunk_size=chunk_size)
    with torch.no_grad():
        if 0 < targets.numel() <= 2 * SCALAR_MAX_TARGETS:
            result = _solve_floats(finger, targets.detach(), settings)
        else:
            result = _solve_batch(finger, targets.detach(), settings)
    if needs_gradient(finger, targets):
        result.theta = attach_implicit_gradient(finger, result.theta, targets, result.status)
        result.joints = kinematics.joint_angles(result.theta, finger.coupling.to(result.theta.dtype))
    return result.raise_if_failed() if strict else result
