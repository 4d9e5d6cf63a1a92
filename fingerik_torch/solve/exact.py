"""The exact batched solver of the coupled finger: theta2 from abs(p) by a 1-D root find, then theta1.

Every reachable target has exactly one solution with theta2 in [0, theta2*] (PAPER-NOTES):
abs(g(theta2)) = abs(p), theta1 = atan2(y, x) - arg g(theta2), with
g(t) = l1 + l2 exp(i t) + l3 exp(i (1 + lambda) t).

The root is found in variables that stay linear at both singular circles. With
D(t) = sqrt(r_max^2 - abs(g(t))^2) (``kinematics.stretch_deficit``, linear in t at t = 0) and
S(t) = sqrt(abs(g(t))^2 - r_min^2) (linear in theta2* - t at t = theta2*), D^2 + S^2 = R^2 is constant,
and a target gives D_p = sqrt((r_max - abs(p)) (r_max + abs(p))) and S_p alike, without cancellation.

* w = D / (D + S) runs from 0 to 1 over [0, theta2*] and t(w) is smooth at both ends. A cubic
  Hermite table of t(w) on a uniform grid of ``TABLE_CELLS`` cells, built once per geometry (and
  cached), gives a first guess good to about 1e-11 rad; its cell [t_k, t_k+1] brackets the root.
* ``newton_steps`` safeguarded Newton steps (bisection where a step leaves the bracket, which is
  narrowed at every step) solve h(t) = D(t) S_p - S(t) D_p = R^2 sin(phi(t) - phi_p) = 0 with
  phi = atan2(D, S): h increases on [0, theta2*] and its slope det J (S_p S + D_p D) / (D S) stays
  finite at both ends. The table nodes themselves are found by the same step from [0, theta2*].

The work is done in float64 for every input dtype, chunk by chunk (``chunk_size`` targets), so the
memory above the inputs and outputs stays a few MB for any batch; on a multi-threaded CPU the chunks
go to single-threaded workers (``_chunk_workers``).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
from torch import Tensor

from .. import kinematics, workspace
from ..finger import CoupledChain
from .implicit import attach_implicit_gradient, needs_gradient
from .result import IKResult, default_tolerance

__all__ = ["solve_exact", "StretchTable", "stretch_table"]

TABLE_CELLS = 256
DEFAULT_CHUNK_SIZE = {"cpu": 1 << 16, "cuda": 1 << 21}
_TABLE_NEWTON_STEPS = 48  # from [0, theta2*]; bisection alone would need 53 to reach rounding
_BRACKET_SLACK = 1e-10  # rad: a Newton step this close outside its bracket is still taken
_TINY = 1e-300  # keeps 0/0 Newton steps at the singular circles at 0; nudges the origin to +x
_CACHE_SIZE = 16
_cache: dict[tuple, StretchTable] = {}
_workers: dict[int, ThreadPoolExecutor] = {}
_PER_THREAD_SETTINGS = "ATen parallel backend: OpenMP" in torch.__config__.parallel_info()
os.register_at_fork(after_in_child=_workers.clear)  # a forked child (e.g. a DataLoader worker) has no threads


def _choose(mask: Tensor, chosen: Tensor, other: Tensor) -> Tensor:
    """``torch.where(mask, chosen, other)`` for finite values, as a 0/1 blend (several times faster on CPU)."""
    return torch.lerp(other, chosen, mask.to(other.dtype))


@dataclass(frozen=True)
class _Geometry:
    """Float64 constants of F fingers as ``(F, 1)`` columns, broadcasting against ``(F, n)`` batches."""

    lengths: Tensor  # (F, 1, 3)
    l1: Tensor
    l2: Tensor
    l3: Tensor
    coupling: Tensor
    theta2_singular: Tensor
    r_min: Tensor
    r_max: Tensor
    deficit_max: Tensor  # R = D(theta2*)
    weights: tuple[Tensor, ...]  # l1 l2, l1 l3, l2 l3, l1 l3 (1 + lambda), l2 l3 lambda

    @staticmethod
    def of(lengths: Tensor, coupling: Tensor) -> _Geometry:
        """From ``lengths`` ``(F, 3)`` and ``coupling`` ``(F,)``."""
        lengths = lengths.detach().to(torch.float64)
        coupling = coupling.detach().to(torch.float64)
        singular = workspace.theta2_singular(lengths, coupling)
        r_min, r_max = (r[:, None] for r in workspace.reach(lengths, coupling, singular))
        theta2_singular = singular[:, None]
        deficit_max = kinematics.stretch_deficit(theta2_singular, lengths[:, None, :], coupling[:, None])
        l1, l2, l3 = lengths[:, None, :].unbind(-1)
        coupling = coupling[:, None]
        weights = (l1 * l2, l1 * l3, l2 * l3, l1 * l3 * (1.0 + coupling), l2 * l3 * coupling)
        return _Geometry(lengths[:, None, :], l1, l2, l3, coupling, theta2_singular, r_min, r_max, deficit_max, weights)

    def deficit_and_determinant(self, theta2: Tensor) -> tuple[Tensor, Tensor]:
        """D(theta2) (``kinematics.stretch_deficit``) and det J (``kinematics.jacobian_determinant``)
        from the sines and cosines of a = theta2 / 2 and c = lambda theta2 / 2 (and of their sum,
        the coupled half angle b = (1 + lambda) theta2 / 2, by the addition theorems)."""
        half = 0.5 * theta2
        lagging = half * self.coupling
        sin_a, cos_a, sin_c, cos_c = torch.sin(half), torch.cos(half), torch.sin(lagging), torch.cos(lagging)
        sin_b = sin_a * cos_c + cos_a * sin_c
        cos_b = cos_a * cos_c - sin_a * sin_c
        l1l2, l1l3, l2l3, l1l3_coupled, l2l3_lagging = self.weights
        weighted_a, weighted_b, weighted_c = l1l2 * sin_a, l1l3 * sin_b, l2l3 * sin_c
        terms = weighted_a * sin_a + weighted_b * sin_b + weighted_c * sin_c  # D^2 / 4, no cancellation
        determinant = weighted_a * cos_a + (l1l3_coupled * sin_b) * cos_b + (l2l3_lagging * sin_c) * cos_c
        return 2.0 * torch.sqrt(terms), 2.0 * determinant

    def newton_step(
        self, theta2: Tensor, lower: Tensor, upper: Tensor, deficit_target: Tensor, rest_target: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One safeguarded Newton step on h(t) = D(t) S_p - S(t) D_p; returns (theta2, lower, upper)."""
        radius = self.deficit_max
        deficit, determinant = self.deficit_and_determinant(theta2)
        rest = torch.sqrt(((radius - deficit) * (radius + deficit)).clamp_min_(0.0))  # S(t)
        residual = deficit * rest_target - rest * deficit_target  # h(t), increasing in t
        below = residual < 0.0  # the root lies above theta2
        lower, upper = _choose(below, theta2, lower), _choose(below, upper, theta2)
        # t - h / h' with h' = det J (S_p S + D_p D) / (D S)
        slope = determinant * (rest_target * rest + deficit_target * deficit) + _TINY
        candidate = theta2 - residual * deficit * rest / slope
        middle, half_width = 0.5 * (lower + upper), 0.5 * (upper - lower) + _BRACKET_SLACK
        return _choose((candidate - middle).abs_() > half_width, middle, candidate), lower, upper

    def target_deficit_and_rest(self, distance: Tensor) -> tuple[Tensor, Tensor]:
        """(D_p, S_p) of targets at ``distance`` in [r_min, r_max], without cancellation."""
        deficit = torch.sqrt((self.r_max - distance) * (self.r_max + distance))
        rest = torch.sqrt((distance - self.r_min) * (distance + self.r_min))
        return deficit, rest


@dataclass(frozen=True)
class StretchTable:
    """The geometry of F fingers and the Hermite table of t(w) on ``TABLE_CELLS`` cells per finger.

    ``cells`` ``(F * TABLE_CELLS, 5)``: rows (a0, a1, a2, a3, t_k+1), t = a0 + a1 s + a2 s^2 + a3 s^3
    on cell k with s = K w - k in [0, 1].
    """

    geometry: _Geometry
    cells: Tensor

    @property
    def fingers(self) -> int:
        return self.geometry.coupling.shape[0]

    @staticmethod
    def build(lengths: Tensor, coupling: Tensor) -> StretchTable:
        """The table of geometry ``lengths`` ``(F, 3)``, ``coupling`` ``(F,)``."""
        geometry = _Geometry.of(lengths, coupling)
        nodes = _solve_nodes(geometry)  # (F, K+1) t_k at w_k = k / K
        return StretchTable(geometry, _hermite_cells(nodes, _node_slopes(geometry, nodes)))

    def guess(self, position: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Hermite guess of theta2 and its bracket (lower, upper) at w = ``position`` ``(F, n)`` in [0, 1]."""
        position = position * TABLE_CELLS
        cell = position.floor().clamp_(max=TABLE_CELLS - 1)
        position -= cell  # s in [0, 1]
        row = cell.to(torch.int64)
        if self.fingers > 1:
            row += torch.arange(0, self.fingers * TABLE_CELLS, TABLE_CELLS, device=row.device)[:, None]
        a0, a1, a2, a3, upper = self.cells.index_select(0, row.view(-1)).view(*row.shape, 5).unbind(-1)
        return a0 + position * (a1 + position * (a2 + position * a3)), a0, upper


def _solve_nodes(geometry: _Geometry) -> Tensor:
    """``(F, K+1)`` roots t_k of the nodes w_k = k / K, by safeguarded Newton from [0, theta2*]."""
    w = torch.linspace(0.0, 1.0, TABLE_CELLS + 1, dtype=torch.float64, device=geometry.coupling.device)
    norm = torch.sqrt(w * w + (1.0 - w) * (1.0 - w))
    deficit_target, rest_target = geometry.deficit_max * (w / norm), geometry.deficit_max * ((1.0 - w) / norm)
    lower = torch.zeros_like(deficit_target)
    upper = geometry.theta2_singular.expand_as(lower)
    theta2 = w * upper
    for _ in range(_TABLE_NEWTON_STEPS):
        theta2, lower, upper = geometry.newton_step(theta2, lower, upper, deficit_target, rest_target)
    theta2[:, :1], theta2[:, -1:] = 0.0, geometry.theta2_singular
    return theta2


def _node_slopes(geometry: _Geometry, nodes: Tensor) -> Tensor:
    """``(F, K+1)`` dt/dw = (D S / det J) (D + S)^2 / R^2 at the nodes, and its limits at both ends,
    R / sqrt(abs(d det J / dt)), where D and S are linear in t."""
    radius, coupling = geometry.deficit_max, geometry.coupling
    deficit, determinant = geometry.deficit_and_determinant(nodes)
    rest = torch.sqrt(((radius - deficit) * (radius + deficit)).clamp_min(0.0))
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


def stretch_table(finger: CoupledChain) -> StretchTable:
    """The ``StretchTable`` of ``finger``'s current geometry (cached by value and device)."""
    lengths = finger.lengths.detach().reshape(-1, 3)
    coupling = finger.coupling.detach().reshape(-1)
    key = (tuple(lengths.flatten().tolist()), tuple(coupling.tolist()), str(lengths.device))
    table = _cache.get(key)
    if table is None:
        table = StretchTable.build(lengths, coupling)
        if len(_cache) >= _CACHE_SIZE:
            _cache.pop(next(iter(_cache)))
        _cache[key] = table
    return table


def _solve_chunk(table: StretchTable, xy: Tensor, newton_steps: int) -> tuple[Tensor, ...]:
    """Solve float64 targets ``xy`` ``(2, F, n)``; non-finite ones are set to the origin in place.

    Returns:
        theta1, theta2, g_x, g_y (g at theta2) and the finite mask, each ``(F, n)``.
    """
    geometry = table.geometry
    x, y = xy.unbind(0)
    valid = (x * 0.0 + y * 0.0) == 0.0  # 0 * inf and 0 * nan are nan (cheaper than isfinite on CPU)
    x, y = xy.nan_to_num_(0.0, 0.0, 0.0).unbind(0)
    distance = torch.addcmul(x * x, y, y).sqrt_()
    distance = torch.clamp(distance, geometry.r_min, geometry.r_max)  # nearest reachable, same direction
    deficit_target, rest_target = geometry.target_deficit_and_rest(distance)
    theta2, lower, upper = table.guess(deficit_target / (deficit_target + rest_target))
    for _ in range(newton_steps):
        theta2, lower, upper = geometry.newton_step(theta2, lower, upper, deficit_target, rest_target)
    theta2 = torch.minimum(theta2.clamp_min_(0.0), geometry.theta2_singular)  # the bracket's slack
    coupled = theta2 * (1.0 + geometry.coupling)
    g_x = geometry.l2 * torch.cos(theta2) + geometry.l3 * torch.cos(coupled) + geometry.l1
    g_y = geometry.l2 * torch.sin(theta2) + geometry.l3 * torch.sin(coupled)
    # theta1 = arg(p) - arg(g) = arg(p conj(g)); (0, 0) is taken as the +x direction. Adding +0.0
    # turns a -0.0 imaginary part into +0.0, so that atan2 stays in (-pi, pi].
    nudged = x + _TINY
    theta1 = torch.atan2((y * g_x - nudged * g_y).add_(0.0), nudged * g_x + y * g_y)
    return theta1, theta2, g_x, g_y, valid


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


def _solve_batch(
    finger: CoupledChain, targets: Tensor, tolerance: float, newton_steps: int, chunk_size: int
) -> IKResult:
    """The result for detached targets, every field filled chunk by chunk."""
    table = stretch_table(finger)
    geometry = table.geometry
    batch_shape = targets.shape[:-1]
    flat = targets.reshape(-1, table.fingers, 2)  # (M, F, 2)
    like = dict(dtype=targets.dtype, device=targets.device)
    theta, joints = torch.empty_like(flat), torch.empty((*flat.shape[:-1], 3), **like)
    error = torch.empty(flat.shape[:-1], **like)
    iterations = torch.empty(flat.shape[:-1], dtype=torch.int32, device=targets.device)
    status = torch.empty(flat.shape[:-1], dtype=torch.int8, device=targets.device)
    limits = finger.limits.to(torch.float64).reshape(-1, 1, 2, 2)  # (F, 1, joint, lo/hi)
    coupling = geometry.coupling[:, 0].to(targets.dtype)  # (F,)
    # the fingertip exp(i theta1) g(theta2) is the forward kinematics of the returned theta, unless
    # theta changes after the solve (joint limits, float32 rounding): then it is recomputed
    exact_output = targets.dtype == torch.float64 and not bool(torch.isfinite(finger.limits).any())

    def solve_rows(rows: slice) -> None:
        chunk = flat[rows]
        xy = torch.empty((2, *chunk.shape[1::-1]), dtype=torch.float64, device=targets.device)
        xy.copy_(chunk.permute(2, 1, 0))  # (2, F, n)
        theta1, theta2, g_x, g_y, valid = _solve_chunk(table, xy, newton_steps)
        out = theta[rows].permute(2, 1, 0)  # (2, F, n) view of the output
        if exact_output:
            out[0], out[1] = theta1, theta2
            cos1, sin1 = torch.cos(theta1), torch.sin(theta1)
            tip_x, tip_y = cos1 * g_x - sin1 * g_y, sin1 * g_x + cos1 * g_y
        else:
            solution = torch.stack((theta1, theta2), dim=-1)  # (F, n, 2)
            solution = torch.minimum(torch.maximum(solution, limits[..., 0]), limits[..., 1])
            out.copy_(solution.permute(2, 0, 1))
            solution = out.permute(1, 2, 0).to(torch.float64)  # as returned
            tip_x, tip_y = kinematics.fingertip(solution, geometry.lengths, geometry.coupling).unbind(-1)
        out.mul_(valid)  # zeros for non-finite targets
        offset_x, offset_y = tip_x - xy[0], tip_y - xy[1]
        distance = torch.addcmul(offset_x * offset_x, offset_y, offset_y).sqrt_()  # (F, n)
        # + 0 where valid, + inf where not (1 / 0 - 1), without the slow torch.where/masked_fill
        distance += valid.to(torch.float64).reciprocal_().sub_(1.0)
        error[rows].T.copy_(distance)
        # SOLVED = 0 / UNREACHABLE = 1 from the error; + 1 gives INVALID = 2 to non-finite targets
        status[rows].T.copy_(distance > tolerance).add_(~valid)
        iterations[rows].T.copy_(valid).mul_(newton_steps)
        joints[rows, :, :2] = theta[rows]
        torch.mul(theta[rows, :, 1], coupling, out=joints[rows, :, 2])  # eq. 4

    step = max(1, chunk_size // table.fingers)
    chunks = [slice(start, start + step) for start in range(0, flat.shape[0], step)]
    workers = _chunk_workers(targets.device) if len(chunks) > 1 else None
    if workers is None:
        for rows in chunks:
            solve_rows(rows)
    else:
        for done in [workers.submit(solve_rows, rows) for rows in chunks]:
            done.result()
    return IKResult(
        theta=theta.reshape(*batch_shape, 2),
        joints=joints.reshape(*batch_shape, 3),
        error=error.reshape(batch_shape),
        iterations=iterations.reshape(batch_shape),
        status=status.reshape(batch_shape),
    )


def solve_exact(
    finger: CoupledChain,
    targets: Tensor,
    *,
    strict: bool = False,
    tolerance: float | None = None,
    newton_steps: int = 1,
    chunk_size: int | None = None,
) -> IKResult:
    """Exact inverse kinematics of a ``CoupledFinger`` or a ``Hand`` for a batch of targets.

    Args:
        finger: a ``CoupledFinger`` (targets ``(..., 2)``) or a ``Hand`` of F fingers (targets
            ``(..., F, 2)``); any ``CoupledChain``.
        targets: fingertip positions (x, y) in metres, float32 or float64, on the finger's device.
        strict: raise ``ValueError`` if any target is not SOLVED.
        tolerance: fingertip error in metres up to which a target is SOLVED (default 1e-9 in float64,
            1e-6 in float32), so that a target a rounding error outside the annulus is SOLVED and one
            farther out UNREACHABLE.
        newton_steps: safeguarded Newton steps after the table guess (0 keeps the guess, good to
            about 1e-11 m; 1 reaches rounding).
        chunk_size: targets per chunk (default 2^16 on CPU, 2^21 on CUDA); any batch size works.

    Returns:
        ``IKResult`` of batch shape ``targets.shape[:-1]``, theta2 in [0, theta2*], theta1 in (-pi, pi].
        An unreachable target gets the solution of the nearest point of the annulus along its
        direction (+x for the origin) and UNREACHABLE; so does a target whose solution breaks the
        finger's joint limits, with theta clamped into them (``solve_dls`` finds the nearest point
        within limits). A non-finite target is INVALID with theta = 0. When the targets or the
        finger's parameters require grad, theta carries the implicit gradient
        (``fingerik_torch.solve.implicit``).

    Example:
        >>> finger = CoupledFinger("index")
        >>> theta = torch.tensor([0.3, 0.8], dtype=torch.float64)
        >>> solve_exact(finger, finger(theta)).theta
        tensor([0.3000, 0.8000], dtype=torch.float64)
    """
    if not isinstance(finger, CoupledChain):
        raise TypeError(
            f"solve_exact needs a CoupledFinger or a Hand, got {type(finger).__name__}; use solve_dls for other fingers"
        )
    targets = finger.check_targets(targets)
    if newton_steps < 0:
        raise ValueError(f"newton_steps must be >= 0, got {newton_steps}")
    chunk_size = chunk_size or DEFAULT_CHUNK_SIZE.get(targets.device.type, DEFAULT_CHUNK_SIZE["cpu"])
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    tolerance = default_tolerance(targets.dtype) if tolerance is None else float(tolerance)
    with torch.no_grad():
        result = _solve_batch(finger, targets.detach(), tolerance, newton_steps, chunk_size)
    if needs_gradient(finger, targets):
        result.theta = attach_implicit_gradient(finger, result.theta, targets, result.status)
        result.joints = kinematics.joint_angles(result.theta, finger.geometry(result.theta)[1])
    return result.raise_if_failed() if strict else result
