"""The workspace inside the joint limits: which solution lies inside them, and the nearest point where none does.

The fingertip is exp(i theta1) g(theta2), so a target at distance r is reached at every theta2 of the
domain (``workspace.theta2_domain``) with abs(g(theta2)) = r, each with theta1 = arg(p) - arg(g(theta2)) up to
whole turns. abs(g) is even and monotone between its turning points (``workspace.turning_points``), so the
domain splits into pieces, each holding at most one such theta2: the solution branch [0, theta2*] and its
mirror [-theta2*, 0] first (``solve_exact``'s table settles those), then the later pieces, the positive
one before its mirror. The first piece whose theta2 gives a theta1 inside theta1's limits (by whole turns,
``into_arc``) is the solution.

Where no piece gives one the target lies outside the limited workspace, and the solution is its nearest
point, on the boundary of the limited workspace: with theta1 free, the extreme of abs(g) nearest to r
(exact); with theta1 limited, the nearest of the fingertips with theta2 at an end of a piece (theta1 as near
the target's direction as its limits allow) and the minima of the distance along both ends of theta1's arc
(``NEAREST_SAMPLES`` samples of the domain, then safeguarded Newton from the lowest few).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .. import kinematics, workspace

__all__ = [
    "Branches",
    "distance_to_workspace",
    "NEWTON_STEPS",
    "NEAREST_BASINS",
    "NEAREST_SAMPLES",
    "along_the_limit",
    "angle_slack",
    "into_arc",
    "resolve",
]

NEAREST_SAMPLES = 48  # samples of the theta2 domain along an end of theta1's arc (8 per turn of g at lambda = 3)
NEAREST_BASINS = 2  # the lowest local minima of those samples refined
NEWTON_STEPS = 32  # safeguarded Newton steps onto a minimum along an end of theta1's arc (a few suffice)
_EPS = torch.finfo(torch.float64).eps
_RADIAL_ULPS = 8.0  # a distance within 8 ulps of r_max abs(p) (abs(g)^2 against abs(p)^2) is reached
_ANGLE_ULPS = 64.0  # a joint within 64 ulps of its limit is at the limit
_TURN = 2.0 * math.pi


def angle_slack(bound: Tensor) -> Tensor:
    """How far outside a limit ``bound`` an angle may fall by rounding and still count as on it."""
    return _ANGLE_ULPS * _EPS * (1.0 + bound.abs().nan_to_num(0.0, 0.0, 0.0))


def into_arc(theta1: Tensor, lower: Tensor, upper: Tensor, snap: bool = True) -> tuple[Tensor, Tensor]:
    """theta1 turned by whole turns into [lower, upper] where it fits (kept where it already does), else
    onto the nearer end of the arc; and the angle ``gap`` that remains to that end (0 where it fits, and
    with ``snap`` also where it is within rounding of the arc, ``angle_slack``).

    ``lower`` and ``upper`` are ``Branches.theta1_lower`` / ``theta1_upper``: both infinite (free), or both finite.
    """
    width = upper - lower
    turn = torch.remainder(theta1 - lower, _TURN)  # in [0, 2 pi): theta1 = lower + turn up to whole turns
    beyond, short = turn - width, _TURN - turn  # past the upper end, short of the lower end
    turned = torch.where(beyond <= 0.0, lower + turn, torch.where(short < beyond, lower, upper))
    gap = torch.minimum(beyond, short).clamp_min(0.0)
    keep = (theta1 >= lower) & (theta1 <= upper)
    turned = torch.where(keep, theta1, turned).clamp(lower, upper)
    gap = torch.where(keep, 0.0, gap)
    if not snap:
        return turned, gap
    slack = angle_slack(lower) + angle_slack(upper)
    return turned, torch.where(gap <= slack, 0.0, gap)


def along_the_limit(
    lengths: Tensor, coupling: Tensor, theta: Tensor, x: Tensor, y: Tensor, lower2: Tensor, upper2: Tensor
) -> Tensor:
    """theta2 after one Gauss-Newton step on the fingertip's distance from p with theta1 held, kept inside
    [lower2, upper2]: where theta1 was put on its limit, the solution of abs(g(theta2)) = abs(p) leaves a
    tangential error of abs(p) times theta1's change, which the step removes (near a singular circle that
    solution is ill-conditioned, while the fingertip's path in theta2 is not). ``theta`` ``(..., 2)``."""
    tip = kinematics.fingertip(theta, lengths, coupling)
    column = kinematics.fingertip_jacobian(theta, lengths, coupling)[..., 1]  # d tip / d theta2
    offset_x, offset_y = tip[..., 0] - x, tip[..., 1] - y
    step = (offset_x * column[..., 0] + offset_y * column[..., 1]) / (column * column).sum(-1)
    return (theta[..., 1] - step.nan_to_num(0.0, 0.0, 0.0)).clamp(lower2, upper2)


@dataclass(frozen=True)
class Branches:
    """The joint limits of F fingers and the pieces of their theta2 domain, float64.

    theta1's limits are kept finite on both sides or infinite on both (one unbounded side is a whole
    turn and more away from the other). The pieces ``(F, P)`` are in the order in which they are tried:
    [starts, ends] with abs(g) monotone on each, ``present`` where a finger has that piece, and abs(g) at
    both ends. ``reach_low`` / ``reach_high`` ``(F,)`` are the range of abs(g) over the domain, taken at
    ``angle_low`` / ``angle_high``; ``simple`` marks the fingers without limits whose range is that of the
    solution branch, where the batched solver's answer stands as it is.
    """

    lengths: Tensor  # (F, 3)
    coupling: Tensor  # (F,)
    theta1_lower: Tensor
    theta1_upper: Tensor
    theta2_lower: Tensor
    theta2_upper: Tensor
    starts: Tensor  # (F, P)
    ends: Tensor
    present: Tensor
    reach_starts: Tensor
    reach_ends: Tensor
    reach_low: Tensor  # (F,)
    reach_high: Tensor
    angle_low: Tensor
    angle_high: Tensor
    simple: Tensor

    @staticmethod
    def of(lengths: Tensor, coupling: Tensor, limits: Tensor, singular: Tensor, r_min: Tensor) -> Branches:
        """From float64 ``lengths`` ``(F, 3)``, ``coupling`` ``(F,)``, ``limits`` ``(F, 2, 2)``, theta2* and
        r_min ``(F,)`` of the solution branch."""
        lower1, upper1 = limits[:, 0].unbind(-1)
        lower1, upper1 = (
            torch.where(lower1.isinf() & upper1.isfinite(), upper1 - 2.0 * _TURN, lower1),
            torch.where(upper1.isinf() & lower1.isfinite(), lower1 + 2.0 * _TURN, upper1),
        )
        domain = workspace.theta2_domain(limits)
        lower2, upper2 = domain.unbind(-1)
        points = workspace.turning_points(lengths, coupling, domain.abs().amax(-1), singular)  # (F, K)
        farthest = domain.abs().amax(-1, keepdim=True)
        bounds = torch.cat((torch.zeros_like(farthest), points.clamp(max=farthest), farthest), dim=1)  # [0, T]
        low, high = bounds[:, :-1], bounds[:, 1:]
        starts = torch.stack((low.clamp(min=lower2[:, None]), (-high).clamp(min=lower2[:, None])), -1).flatten(1)
        ends = torch.stack((high.clamp(max=upper2[:, None]), (-low).clamp(max=upper2[:, None])), -1).flatten(1)
        # (F, 2 K): each piece, then its mirror; a piece of no length only where theta2 is locked at 0
        spans = (high > low).repeat_interleave(2, dim=1)
        spans[:, 0] |= high[:, 0] == 0.0
        present = (starts <= ends) & spans
        starts, ends = torch.where(present, starts, 0.0), torch.where(present, ends, 0.0)
        reach_starts, reach_ends = (_abs_g(lengths[:, None, :], coupling[:, None], angle) for angle in (starts, ends))
        angles, inside = workspace.extreme_candidates(lengths, coupling, limits, singular, points)
        distance = _abs_g(lengths[:, None, :], coupling[:, None], angles)
        low_index = distance.masked_fill(~inside, math.inf).argmin(-1, keepdim=True)
        high_index = distance.masked_fill(~inside, -math.inf).argmax(-1, keepdim=True)
        reach_low, reach_high = distance.gather(-1, low_index)[:, 0], distance.gather(-1, high_index)[:, 0]
        unlimited = ~limits.isfinite().flatten(1).any(-1)
        return Branches(
            lengths,
            coupling,
            lower1,
            upper1,
            lower2,
            upper2,
            starts,
            ends,
            present,
            reach_starts,
            reach_ends,
            reach_low,
            reach_high,
            angles.gather(-1, low_index)[:, 0],
            angles.gather(-1, high_index)[:, 0],
            unlimited & (reach_low >= r_min),
        )

    def floats(self) -> tuple[tuple, ...]:
        """Per finger: theta1's and theta2's limits, the pieces (start, end, abs(g) there) present, and
        (reach_low, reach_high, angle_low, angle_high, simple), as Python floats for the latency path."""
        found = []
        for index in range(self.coupling.shape[0]):
            limits = tuple(float(v[index]) for v in (self.theta1_lower, self.theta1_upper))
            domain = tuple(float(v[index]) for v in (self.theta2_lower, self.theta2_upper))
            rows = zip(
                *(v[index].tolist() for v in (self.starts, self.ends, self.reach_starts, self.reach_ends)), strict=True
            )
            pieces = tuple(row for row, kept in zip(rows, self.present[index].tolist(), strict=True) if kept)
            extremes = tuple(
                float(v[index]) for v in (self.reach_low, self.reach_high, self.angle_low, self.angle_high)
            )
            found.append((limits, domain, pieces, extremes, bool(self.simple[index])))
        return tuple(found)


def _abs_g(lengths: Tensor, coupling: Tensor, theta2: Tensor) -> Tensor:
    """abs(g(theta2)), the distance of the fingertip from the MCP joint."""
    theta = torch.stack((torch.zeros_like(theta2), theta2), dim=-1)
    return torch.linalg.vector_norm(kinematics.fingertip(theta, lengths, coupling), dim=-1)


def _tip(lengths: Tensor, coupling: Tensor, theta2: Tensor) -> tuple[Tensor, Tensor]:
    """g(theta2), the fingertip at theta1 = 0 (``kinematics.proximal_frame_tip``)."""
    return kinematics.proximal_frame_tip(theta2, lengths, coupling)


def _turn(x: Tensor, y: Tensor, g_x: Tensor, g_y: Tensor) -> Tensor:
    """theta1 = arg(p conj(g)), (0, 0) taken as the +x direction (as the batched solver does)."""
    nudged = x + 1e-300
    return torch.atan2(torch.addcmul(y * g_x, nudged, g_y, value=-1.0).add_(0.0), torch.addcmul(nudged * g_x, y, g_y))


def _root(
    lengths: Tensor,
    coupling: Tensor,
    start: Tensor,
    end: Tensor,
    reach_start: Tensor,
    reach_end: Tensor,
    distance: Tensor,
    max_iterations: int,
) -> tuple[Tensor, Tensor]:
    """theta2 in [start, end] with abs(g(theta2)) = distance, abs(g) monotone there, by Newton on
    abs(g)^2 - distance^2 with bisection (as ``exact._safeguarded_solve``); and the iterations taken."""
    rising = reach_end >= reach_start
    square = distance * distance
    spread = reach_end * reach_end - reach_start * reach_start
    fraction = ((square - reach_start * reach_start) / spread).nan_to_num(0.5).clamp(0.0, 1.0)
    theta2 = torch.addcmul(start, end - start, fraction)
    lower, upper = start.clone(), end.clone()
    tolerance = _RADIAL_ULPS * _EPS * lengths.sum(-1) * distance
    resolution = 4.0 * _EPS * torch.maximum(start.abs(), end.abs())
    step_before_last = last_step = end - start
    settled = (upper - lower) <= resolution
    iterations = torch.zeros_like(theta2, dtype=torch.int32)
    for _ in range(max_iterations):
        if bool(settled.all()):
            break
        g_x, g_y = _tip(lengths, coupling, theta2)
        miss = torch.addcmul(g_x * g_x, g_y, g_y) - square
        slope = -2.0 * kinematics.jacobian_determinant(theta2, lengths, coupling)  # d abs(g)^2 / d theta2
        below = (miss < 0.0) == rising  # the root lies above theta2
        lower, upper = torch.where(below, theta2, lower), torch.where(below, upper, theta2)
        newton_step = -miss / slope
        newton = theta2 + newton_step
        inside = (newton >= lower) & (newton <= upper) & (2.0 * newton_step.abs() <= step_before_last.abs())
        candidate = torch.where(inside, newton, 0.5 * (lower + upper))  # NaN (0 / 0) bisects
        active = ~settled & (miss.abs() > tolerance)
        step = candidate - theta2
        theta2 = torch.where(active, candidate, theta2)
        iterations += active.to(torch.int32)
        step_before_last, last_step = (
            torch.where(active, last_step, step_before_last),
            torch.where(active, step, last_step),
        )
        settled |= ~active | ((upper - lower) <= resolution)
    return theta2.clamp(start, end), iterations


def _search(branches: Branches, fingers: Tensor, x: Tensor, y: Tensor, distance: Tensor, max_iterations: int):
    """theta1, theta2 ``(m,)`` from the first piece whose solution lies inside the limits, whether one did, and
    the iterations taken."""
    lengths, coupling = branches.lengths[fingers], branches.coupling[fingers]
    lower1, upper1 = branches.theta1_lower[fingers], branches.theta1_upper[fingers]
    theta1, theta2 = torch.zeros_like(x), torch.zeros_like(x)
    found = torch.zeros_like(x, dtype=torch.bool)
    iterations = torch.zeros_like(x, dtype=torch.int32)
    slack = _RADIAL_ULPS * _EPS * lengths.sum(-1)
    for piece in range(branches.starts.shape[1]):
        start, end = branches.starts[fingers, piece], branches.ends[fingers, piece]
        reach_start, reach_end = branches.reach_starts[fingers, piece], branches.reach_ends[fingers, piece]
        low, high = torch.minimum(reach_start, reach_end), torch.maximum(reach_start, reach_end)
        hit = ~found & branches.present[fingers, piece] & (distance >= low - slack) & (distance <= high + slack)
        if not bool(hit.any()):
            continue
        rows = hit.nonzero().squeeze(1)
        pick = (lengths[rows], coupling[rows])
        root, taken = _root(
            *pick, start[rows], end[rows], reach_start[rows], reach_end[rows], distance[rows], max_iterations
        )
        turned, gap = into_arc(_turn(x[rows], y[rows], *_tip(*pick, root)), lower1[rows], upper1[rows])
        inside = gap == 0.0
        iterations.index_add_(0, rows, taken)
        rows, root, turned = rows[inside], root[inside], turned[inside]
        held = (turned == lower1[rows]) | (turned == upper1[rows])
        if bool(held.any()):
            bounds = (branches.theta2_lower[fingers[rows]], branches.theta2_upper[fingers[rows]])
            moved = along_the_limit(
                lengths[rows, None],
                coupling[rows, None],
                torch.stack((turned, root), -1)[:, None],
                x[rows, None],
                y[rows, None],
                bounds[0][:, None],
                bounds[1][:, None],
            )[:, 0]
            root = torch.where(held, moved, root)
        theta1[rows], theta2[rows], found[rows] = turned, root, True
        if bool(found.all()):
            break
    return theta1, theta2, found, iterations


def _distance_to_arc(
    lengths: Tensor, coupling: Tensor, theta2: Tensor, x: Tensor, y: Tensor, distance: Tensor, lower1, upper1
) -> tuple[Tensor, Tensor]:
    """The squared distance from p to the nearest fingertip at ``theta2`` with theta1 inside its limits,
    (abs(g) - r)^2 + 4 abs(g) r sin^2(gap / 2), and that theta1."""
    g_x, g_y = _tip(lengths, coupling, theta2)
    turned, gap = into_arc(_turn(x, y, g_x, g_y), lower1, upper1, snap=False)  # no flat stretch at the minimum
    radius = torch.sqrt(g_x * g_x + g_y * g_y)
    half = torch.sin(0.5 * gap)
    return (radius - distance) ** 2 + 4.0 * radius * distance * half * half, turned


def _edge_minimum(
    lengths: Tensor, coupling: Tensor, edge: Tensor, x: Tensor, y: Tensor, lower2: Tensor, upper2: Tensor
) -> tuple[Tensor, Tensor]:
    """theta2 ``(m,)`` minimizing h(t) = abs(exp(i edge) g(t) - p)^2 over [lower2, upper2] with theta1 held at
    ``edge``, and h there: ``NEAREST_SAMPLES`` samples, then safeguarded Newton on h' in the brackets of the
    ``NEAREST_BASINS`` lowest local minima (h is smooth: the minimum to rounding in a few steps)."""
    cos_edge, sin_edge = torch.cos(edge), torch.sin(edge)
    target_x, target_y = x * cos_edge + y * sin_edge, y * cos_edge - x * sin_edge  # q = p exp(-i edge)
    fraction = torch.linspace(0.0, 1.0, NEAREST_SAMPLES + 1, dtype=x.dtype, device=x.device)
    grid = lower2[:, None] + (upper2 - lower2)[:, None] * fraction  # (m, K + 1)
    g_x, g_y = _tip(lengths[:, None], coupling[:, None], grid)
    squared = (g_x - target_x[:, None]) ** 2 + (g_y - target_y[:, None]) ** 2
    padded = torch.nn.functional.pad(squared, (1, 1), value=math.inf)
    local = (squared <= padded[:, :-2]) & (squared <= padded[:, 2:])
    lowest = squared.masked_fill(~local, math.inf).topk(NEAREST_BASINS, dim=-1, largest=False)  # (m, B)
    basins = torch.where(lowest.values.isinf(), lowest.indices[:, :1], lowest.indices)  # fewer: the lowest again
    t = grid.gather(-1, basins).reshape(-1)
    lower = grid.gather(-1, (basins - 1).clamp_min(0)).reshape(-1)
    upper = grid.gather(-1, (basins + 1).clamp_max(NEAREST_SAMPLES)).reshape(-1)
    lengths, coupling = lengths.repeat_interleave(NEAREST_BASINS, 0), coupling.repeat_interleave(NEAREST_BASINS)
    (l1, l2, l3), rate = lengths.unbind(-1), 1.0 + coupling
    target_x, target_y = target_x.repeat_interleave(NEAREST_BASINS), target_y.repeat_interleave(NEAREST_BASINS)
    for _ in range(NEWTON_STEPS):
        cos1, sin1, cos2, sin2 = torch.cos(t), torch.sin(t), torch.cos(rate * t), torch.sin(rate * t)
        offset_x, offset_y = l1 + l2 * cos1 + l3 * cos2 - target_x, l2 * sin1 + l3 * sin2 - target_y
        slope_x, slope_y = -(l2 * sin1 + l3 * rate * sin2), l2 * cos1 + l3 * rate * cos2  # g'
        bend = rate * rate * l3
        curve_x, curve_y = -(l2 * cos1 + bend * cos2), -(l2 * sin1 + bend * sin2)  # g''
        first = offset_x * slope_x + offset_y * slope_y  # h' / 2
        second = slope_x * slope_x + slope_y * slope_y + offset_x * curve_x + offset_y * curve_y  # h'' / 2
        rising = first > 0.0  # the minimum lies below t
        lower, upper = torch.where(rising, lower, t), torch.where(rising, t, upper)
        newton = t - first / second
        step = torch.where((second > 0.0) & (newton >= lower) & (newton <= upper), newton, 0.5 * (lower + upper))
        if bool((step == t).all()):
            break
        t = step
    g_x, g_y = _tip(lengths, coupling, t)
    values = ((g_x - target_x) ** 2 + (g_y - target_y) ** 2).view(-1, NEAREST_BASINS)
    best = values.argmin(-1, keepdim=True)
    return t.view(-1, NEAREST_BASINS).gather(-1, best)[:, 0], values.gather(-1, best)[:, 0]


def _nearest(branches: Branches, fingers: Tensor, x: Tensor, y: Tensor, distance: Tensor) -> tuple[Tensor, Tensor]:
    """theta1, theta2 ``(m,)`` of the nearest point of the limited workspace to targets it does not hold.

    It lies on the workspace's boundary: theta1 on a limit (``_edge_minimum`` for each), or theta2 at an
    end of a piece (a limit or a turning point) with theta1 as near the target's direction as its limits
    allow. With theta1 free of limits (a whole turn or more) it is the extreme of abs(g) nearest to r.
    """
    lengths, coupling = branches.lengths[fingers], branches.coupling[fingers]
    lower1, upper1 = branches.theta1_lower[fingers], branches.theta1_upper[fingers]
    lower2, upper2 = branches.theta2_lower[fingers], branches.theta2_upper[fingers]
    present = branches.present[fingers].repeat(1, 2)
    ends = torch.cat((branches.starts[fingers], branches.ends[fingers]), dim=1)  # (m, 2 P)
    columns = (x[:, None], y[:, None], distance[:, None], lower1[:, None], upper1[:, None])
    squared, turned = _distance_to_arc(lengths[:, None], coupling[:, None], ends, *columns)
    best = squared.masked_fill(~present, math.inf).argmin(-1, keepdim=True)
    theta1, theta2 = turned.gather(-1, best)[:, 0], ends.gather(-1, best)[:, 0]
    value = squared.gather(-1, best)[:, 0]
    free = (upper1 - lower1) >= _TURN  # includes two infinite limits
    low, high = branches.reach_low[fingers], branches.reach_high[fingers]
    extreme = torch.where(distance < low, branches.angle_low[fingers], branches.angle_high[fingers])
    radial = free & ((distance < low) | (distance > high))
    if bool(radial.any()):
        turn = _distance_to_arc(lengths, coupling, extreme, x, y, distance, lower1, upper1)[1]
        theta1, theta2 = torch.where(radial, turn, theta1), torch.where(radial, extreme, theta2)
    edges = ~free
    if bool(edges.any()):
        rows = edges.nonzero().squeeze(1)
        for edge in (lower1, upper1):
            bounds = (x[rows], y[rows], lower2[rows], upper2[rows])
            angle, squared = _edge_minimum(lengths[rows], coupling[rows], edge[rows], *bounds)
            nearer = squared < value[rows]
            better = rows[nearer]
            theta1[better], theta2[better], value[better] = edge[better], angle[nearer], squared[nearer]
    return theta1, theta2


def resolve(
    branches: Branches, fingers: Tensor, x: Tensor, y: Tensor, distance: Tensor, max_iterations: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """theta1, theta2, whether the target lies outside the limited workspace (then the nearest point's
    joints), and the iterations, for finite float64 targets ``(m,)`` of fingers ``fingers``."""
    theta1, theta2, found, iterations = _search(branches, fingers, x, y, distance, max_iterations)
    if not bool(found.all()):
        rows = (~found).nonzero().squeeze(1)
        theta1[rows], theta2[rows] = _nearest(branches, fingers[rows], x[rows], y[rows], distance[rows])
    return theta1, theta2, ~found, iterations


def distance_to_workspace(lengths: Tensor, coupling: Tensor, limits: Tensor, targets: Tensor) -> Tensor:
    """``(...)`` float64: how far each target ``(..., F, 2)`` lies from the workspace of its finger inside the
    joint limits, 0 where a solution lies inside them (``resolve``), inf for a non-finite target.

    Args:
        lengths, coupling, limits: ``(F, 3)``, ``(F,)``, ``(F, 2, 2)``, the F fingers (F = 1 for one finger).
    """
    lengths, coupling, limits = (value.detach().to(torch.float64) for value in (lengths, coupling, limits))
    singular = workspace.theta2_singular(lengths, coupling)
    r_min = workspace.reach(lengths, coupling, singular)[0]
    branches = Branches.of(lengths, coupling, limits, singular, r_min)
    points = targets.detach().to(torch.float64).reshape(-1, 2)
    fingers = torch.arange(points.shape[0], device=points.device) % coupling.shape[0]
    result = torch.full(points.shape[:1], math.inf, dtype=torch.float64, device=points.device)
    rows = points.isfinite().all(-1).nonzero().squeeze(1)
    x, y = points[rows].unbind(-1)
    distance = torch.sqrt(x * x + y * y)
    theta1, theta2, outside, _ = resolve(branches, fingers[rows], x, y, distance, 100)
    tips = kinematics.fingertip(torch.stack((theta1, theta2), -1), lengths[fingers[rows]], coupling[fingers[rows]])
    result[rows] = torch.where(outside, torch.linalg.vector_norm(tips - points[rows], dim=-1), 0.0)
    return result.reshape(targets.shape[:-1])
