"""The hand IK suite: whole-hand ``solve_dls`` against the route a pytorch-kinematics user would write.

Rows, for each hand (default: the bundled 6-independent/12-joint, 5-tip ``coupled_hand`` and the
16-joint, 4-tip ``hand16``), dtype (float32, float64) and N: ``solve_dls(load_hand(hand), targets)``
(its default starts per target, or ``--hand-ik-restarts``), with the model's Jacobian (the default) and with
``jacobian="differences"``, and the pytorch-kinematics route: one ``pk.SerialChain`` per
fingertip from the same URDF (pytorch-kinematics ignores ``<mimic>``, so each chain's joints are set to
q_full = A q + b and its positional Jacobian rows J_chain(A q + b) are multiplied by A), stacked into the
whole-hand Jacobian, and a batched Levenberg-Marquardt loop in plain torch (``torch.linalg.solve`` of
J^T J + mu s I, per-target damping, steps clamped to the limits, all targets stepped until every one
is within the tolerance or ``--hand-ik-pk-iterations``), from the middle of the limits like ours. Both
stop at half of ``--hand-ik-tolerance`` (a margin for float32 rounding; success is measured in float64).
The targets are the tips of seeded random joints inside the limits, 5% of each range away from them
(the same targets for every row of a hand); N above ``--hand-ik-max-n-pk`` runs ours only.

Columns: targets/s (best of a few repeats, wall clock), success (the worst tip within
``--hand-ik-tolerance``, measured here in float64 by the tree's FK of the returned joints), the method's
own SOLVED rate, the worst and median error, mean iterations; the speedup over the route at the same
hand, dtype and N. Then the latency of one call at N = 1 (median of ``--hand-ik-latency-calls`` calls)
for ``solve_exact`` and ``solve_dls`` on the paper's index finger (one hand target at a time: the
latency suite). A method that fails on a row is listed as skipped with its error; the rest is written.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import torch
from torch import Tensor

from ..finger import CoupledFinger
from ..solve.dls import solve_dls
from ..solve.exact import solve_exact
from ..tree.tree import KinematicTree
from ..urdf import load_hand, model_file
from .common import (
    HANDS,
    Suite,
    attempt,
    bar,
    check_hands,
    coupling_of,
    joints_within_limits,
    rate,
    synchronize,
    time_call,
)

TITLE = "whole-hand IK: solve_dls against the pytorch-kinematics route"
DEFAULT_SIZES = (1_000, 10_000, 100_000)
DEFAULT_HANDS = ("coupled_hand", "hand16")
SUCCESS_BAR = 0.999
SPEEDUP_BAR, SPEEDUP_AIM = 30.0, 100.0
LATENCY_BARS_MS = {"solve_exact": 0.1, "solve_dls": 0.5}
OURS, ROUTE = "solve_dls", "pytorch-kinematics route"
VARIANTS = {"model": OURS, "differences": f"{OURS} (differenced Jacobian)"}


@dataclass
class Row:
    hand: str
    method: str
    device: str
    dtype: str
    n: int
    targets_per_s: float
    seconds: float
    success_rate: float
    own_solved_rate: float
    max_error_m: float
    median_error_m: float
    mean_iterations: float
    speedup: float | None = None  # ours over the route, same hand, dtype, device and N


@dataclass
class Latency:
    method: str
    model: str
    dtype: str
    median_ms: float
    best_ms: float


def targets_of(tree: KinematicTree, n: int, seed: int, margin: float = 0.05) -> Tensor:
    """``(n, T, 3)`` float64 tips of joints uniform inside the limits, ``margin`` of each range away from them
    (on the tree's device; joints without limits within +-pi)."""
    q = joints_within_limits(tree, n, seed, margin)
    with torch.no_grad():
        return tree(q.to(tree.device))


class PytorchKinematicsRoute:
    """Whole-hand IK the way a pytorch-kinematics user would write it (module docstring)."""

    def __init__(self, hand: str, tree: KinematicTree, dtype: torch.dtype, device: torch.device) -> None:
        import pytorch_kinematics as pk

        text = model_file(hand).read_bytes()
        matrix, bias = (value.to(device) for value in coupling_of(tree))  # q_full = A q + b, (n, D) and (n,)
        self.chains = []
        for tip in tree.tip_names:
            chain = pk.build_serial_chain_from_urdf(text, tip).to(dtype=dtype, device=device)
            rows = [tree.full_joint_names.index(name) for name in chain.get_joint_parameter_names()]
            self.chains.append((chain, matrix[rows].to(dtype), bias[rows].to(dtype)))
        self.limits = tree.limits.to(device=device, dtype=dtype)
        self.dof = tree.dof

    def tips_and_jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(N, T, 3)`` tips and ``(N, T, 3, D)`` positional Jacobian: J_chain(A q + b) A per chain, stacked."""
        tips, jacobians = [], []
        for chain, matrix, bias in self.chains:
            jacobian, pose = chain.jacobian(q @ matrix.T + bias, ret_eef_pose=True)
            tips.append(pose[:, :3, 3])
            jacobians.append(jacobian[:, :3] @ matrix)
        return torch.stack(tips, 1), torch.stack(jacobians, 1)

    def solve(
        self, targets: Tensor, tolerance: float, max_iterations: int, initial: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """(q ``(N, D)``, iterations ``(N,)``) from ``initial`` ``(N, D)`` (default: the middle of the limits)."""
        count, lower, upper = targets.shape[0], self.limits[:, 0], self.limits[:, 1]
        start = 0.5 * (lower + upper) if initial is None else initial
        q = torch.minimum(torch.maximum(start.expand(count, self.dof), lower), upper)
        tips, jacobian = self.tips_and_jacobian(q)
        residual = (tips - targets).flatten(1)
        cost = residual.square().sum(-1)
        damping = torch.full((count,), 1e-3, dtype=q.dtype, device=q.device)
        iterations = torch.zeros(count, dtype=torch.int32, device=q.device)
        identity = torch.eye(self.dof, dtype=q.dtype, device=q.device)
        floor = 10.0 * torch.finfo(q.dtype).eps  # J^T J + mu s I stays positive definite in rounding
        for _ in range(max_iterations):
            active = (tips - targets).norm(dim=-1).amax(-1) > tolerance
            if not bool(active.any()):
                break
            flat = jacobian.flatten(1, 2)  # (N, 3T, D)
            normal = flat.mT @ flat
            scale = normal.diagonal(dim1=-2, dim2=-1).mean(-1) + floor
            step, info = torch.linalg.solve_ex(
                normal + (damping * scale)[:, None, None] * identity, -(flat.mT @ residual[..., None])
            )
            solved = (info == 0) & step.isfinite().all(-2)[..., 0]  # a singular system: the step is rejected
            candidate = torch.minimum(torch.maximum(q + step[..., 0].nan_to_num(0.0, 0.0, 0.0), lower), upper)
            new_tips, new_jacobian = self.tips_and_jacobian(candidate)
            new_residual = (new_tips - targets).flatten(1)
            new_cost = new_residual.square().sum(-1)
            accept = active & solved & (new_cost < cost)
            q = torch.where(accept[:, None], candidate, q)
            tips = torch.where(accept[:, None, None], new_tips, tips)
            jacobian = torch.where(accept[:, None, None, None], new_jacobian, jacobian)
            residual, cost = torch.where(accept[:, None], new_residual, residual), torch.where(accept, new_cost, cost)
            damping = torch.where(accept, damping * 0.1, torch.where(active, damping * 10.0, damping)).clamp(floor, 1e8)
            iterations += active.to(torch.int32)
        return q, iterations


def _errors(tree64: KinematicTree, theta: Tensor, targets64: Tensor) -> Tensor:
    """``(N,)`` the worst tip distance of the returned joints, in float64."""
    with torch.no_grad():
        return torch.linalg.vector_norm(tree64(theta.double()) - targets64, dim=-1).amax(-1).nan_to_num(math.inf)


def measure(
    hand: str,
    method: str,
    run: Callable[[Tensor], tuple[Tensor, Tensor, float]],
    tree64: KinematicTree,
    targets64: Tensor,
    dtype: torch.dtype,
    args: argparse.Namespace,
) -> Row:
    targets = targets64.to(dtype)
    seconds, (theta, iterations, own) = time_call(
        lambda: run(targets), targets.device, args.min_seconds, args.max_repeats
    )
    errors = _errors(tree64, theta, targets64)
    n = targets.shape[0]
    return Row(
        hand=hand,
        method=method,
        device=str(targets.device),
        dtype=str(dtype).removeprefix("torch."),
        n=n,
        targets_per_s=n / seconds,
        seconds=seconds,
        success_rate=float((errors <= args.hand_ik_tolerance).double().mean()),
        own_solved_rate=own,
        max_error_m=float(errors.max()),
        median_error_m=float(errors.median()),
        mean_iterations=float(iterations.double().mean()),
    )


def latencies(args: argparse.Namespace, device: torch.device, skipped: list[dict[str, str]]) -> list[Latency]:
    """One call at N = 1, repeated: solve_exact and solve_dls on the index finger (the hands' single targets
    are the latency suite's)."""
    finger = CoupledFinger("index").to(device)
    point = finger(torch.tensor([[0.3, 0.8]], dtype=torch.float64, device=device))
    cases: list[tuple[str, Callable[[], Any]]] = [
        ("solve_exact", lambda: solve_exact(finger, point)),
        ("solve_dls", lambda: solve_dls(finger, point)),
    ]
    rows = []
    for method, call in cases:
        timed = attempt(skipped, f"{method} index finger N = 1", partial(_median_call, call, device, args))
        if timed is not None:
            rows.append(Latency(method, "index finger", "float64", *timed))
    return rows


def _median_call(call: Callable[[], Any], device: torch.device, args: argparse.Namespace) -> tuple[float, float]:
    """(median, best) milliseconds of ``--hand-ik-latency-calls`` calls after 10 untimed ones."""
    for _ in range(10):  # caches, lazy imports
        call()
    times = []
    for _ in range(args.hand_ik_latency_calls):
        start = time.perf_counter()
        call()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def verdicts(rows: list[Row], latency: list[Latency], largest: int) -> list[dict[str, str]]:
    bars = []
    ours = [row for row in rows if row.method in VARIANTS.values() and row.device == "cpu"]
    for row in ours:
        if row.n != largest:
            continue
        name = f"{row.method} {row.hand} {row.dtype} N={row.n:,}: >= {SUCCESS_BAR:.1%} of targets solved to {1e-6:g} m"
        bars.append(
            bar(name, f"{row.success_rate:.3%} (max error {row.max_error_m:.1e} m)", row.success_rate >= SUCCESS_BAR)
        )
    groups: dict[tuple[str, str, str], list[Row]] = {}
    for row in ours:
        if row.speedup is not None:
            groups.setdefault((row.method, row.hand, row.dtype), []).append(row)
    for (method, hand, dtype), compared in groups.items():
        slowest = min(compared, key=lambda row: row.speedup or 0.0)
        name = f"{method} {hand} {dtype}: >= {SPEEDUP_BAR:g}x the pytorch-kinematics route at every N (aim "
        name += f"{SPEEDUP_AIM:g}x)"
        value = ", ".join(f"{row.speedup:.1f}x at N={row.n:,}" for row in compared)
        bars.append(bar(name, value, (slowest.speedup or 0.0) >= SPEEDUP_BAR))
    for item in latency:
        if item.model == "index finger":
            limit = LATENCY_BARS_MS[item.method]
            name = f"{item.method} N=1 latency < {limit:g} ms"
            bars.append(bar(name, f"{item.median_ms:.3f} ms (median)", item.median_ms < limit))
    return bars


def markdown(rows: list[Row], latency: list[Latency], args: argparse.Namespace) -> str:
    starts = "its default starts" if args.hand_ik_restarts is None else f"{args.hand_ik_restarts} start(s)"
    lines = [
        f"Targets: tips of random joints inside the limits, 5% of each range away from them; success = every "
        f"tip within {args.hand_ik_tolerance:g} m (float64 FK of the returned joints); own = the method's SOLVED "
        f"rate; {starts} per target for solve_dls.",
        "",
        "| hand | method | device | dtype | N | targets/s | speedup | success | own | max error | median error "
        "| iterations |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        speedup = "-" if row.speedup is None else f"{row.speedup:.1f}x"
        lines.append(
            f"| {row.hand} | {row.method} | {row.device} | {row.dtype} | {row.n:,} | {rate(row.targets_per_s)} "
            f"| {speedup} | {row.success_rate:.2%} | {row.own_solved_rate:.2%} | {row.max_error_m:.1e} m "
            f"| {row.median_error_m:.1e} m | {row.mean_iterations:.2f} |"
        )
    lines += ["", "| one call, N = 1 | model | dtype | median | best |", "|---|---|---|---:|---:|"]
    lines += [
        f"| {item.method} | {item.model} | {item.dtype} | {item.median_ms:.3f} ms | {item.best_ms:.3f} ms |"
        for item in latency
    ]
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("hand IK suite")
    group.add_argument(
        "--hand-ik-hands",
        nargs="+",
        default=list(DEFAULT_HANDS),
        help=f"bundled hands or URDF paths (default: {' '.join(DEFAULT_HANDS)}; every bundled hand: {' '.join(HANDS)})",
    )
    group.add_argument("--hand-ik-n", type=int, nargs="+", default=list(DEFAULT_SIZES), help="batch sizes N")
    group.add_argument(
        "--hand-ik-max-n-pk", type=int, default=10_000, help="largest N for the pytorch-kinematics route"
    )
    group.add_argument(
        "--hand-ik-restarts", type=int, default=None, help="solve_dls starts per target (default: solve_dls's own)"
    )
    group.add_argument(
        "--hand-ik-jacobian",
        nargs="+",
        choices=list(VARIANTS),
        default=list(VARIANTS),
        help="solve_dls jacobian settings",
    )
    group.add_argument(
        "--hand-ik-dtypes", nargs="+", choices=["float32", "float64"], default=["float32", "float64"], help="dtypes"
    )
    group.add_argument("--hand-ik-tolerance", type=float, default=1e-6, help="success: every tip within this, m")
    group.add_argument("--hand-ik-pk-iterations", type=int, default=100, help="iteration cap of the route's loop")
    group.add_argument("--hand-ik-latency-calls", type=int, default=200, help="calls timed for each N = 1 latency")


def check_arguments(args: argparse.Namespace) -> str | None:
    """The problem with the hand IK suite's arguments, or None."""
    restarts = 1 if args.hand_ik_restarts is None else args.hand_ik_restarts
    counts = (min(args.hand_ik_n), args.hand_ik_max_n_pk, restarts, args.hand_ik_pk_iterations)
    if min(counts) < 1 or args.hand_ik_latency_calls < 1:
        return (
            "--hand-ik-n, --hand-ik-max-n-pk, --hand-ik-restarts, --hand-ik-pk-iterations and "
            "--hand-ik-latency-calls must be >= 1"
        )
    if not (math.isfinite(args.hand_ik_tolerance) and args.hand_ik_tolerance > 0):
        return f"--hand-ik-tolerance must be a finite number > 0, got {args.hand_ik_tolerance}"
    return check_hands(args.hand_ik_hands)


Solver = Callable[[Tensor], tuple[Tensor, Tensor, float]]  # targets -> (joints, iterations, own SOLVED rate)


def methods_for(
    hand: str,
    tree: KinematicTree,
    tree64: KinematicTree,
    dtype: torch.dtype,
    args: argparse.Namespace,
    skipped: list[dict[str, str]],
) -> list[tuple[str, Solver, int | None]]:
    """(name, solver, largest N) of ours and the route for one hand and dtype; what cannot be built is skipped."""
    tolerance = 0.5 * args.hand_ik_tolerance  # both stop at half the success distance: float32 rounding's margin
    restarts = {} if args.hand_ik_restarts is None else {"restarts": args.hand_ik_restarts}

    def ours(jacobian: str) -> Solver:
        def solve(targets: Tensor) -> tuple[Tensor, Tensor, float]:
            result = solve_dls(tree, targets, tolerance=tolerance, jacobian=jacobian, **restarts)
            return result.theta, result.iterations, result.success_rate()

        return solve

    methods: list[tuple[str, Solver, int | None]] = [
        (VARIANTS[name], ours(name), None) for name in args.hand_ik_jacobian
    ]
    label = f"{ROUTE} {hand} {str(dtype).removeprefix('torch.')}"
    route = attempt(skipped, label, partial(PytorchKinematicsRoute, hand, tree, dtype, tree.device))
    if route is None:  # no pytorch-kinematics, or it cannot read the file
        return methods

    def baseline(targets: Tensor) -> tuple[Tensor, Tensor, float]:
        q, iterations = route.solve(targets, tolerance, args.hand_ik_pk_iterations)
        return q, iterations, float((_errors(tree64, q, targets.double()) <= args.hand_ik_tolerance).double().mean())

    return [*methods, (ROUTE, baseline, args.hand_ik_max_n_pk)]


def run(args: argparse.Namespace, devices: Sequence[str]) -> Suite:
    sizes = sorted(set(args.hand_ik_n))
    rows: list[Row] = []
    skipped: list[dict[str, str]] = []
    started = time.perf_counter()
    for device_name in devices:
        device = torch.device(device_name)
        for hand in args.hand_ik_hands:
            tree, tree64 = load_hand(hand).to(device), load_hand(hand).to(device)
            all_targets = targets_of(tree64, sizes[-1], args.seed)
            for dtype in (getattr(torch, name) for name in args.hand_ik_dtypes):
                for method, solve, cap in methods_for(hand, tree, tree64, dtype, args, skipped):
                    label = f"{method} {hand} {device_name} {str(dtype).removeprefix('torch.')}"
                    if attempt(skipped, f"{label} (first call)", partial(solve, all_targets[:10].to(dtype))) is None:
                        continue  # first-call costs, and a method that cannot run at all
                    for n in [size for size in sizes if cap is None or size <= cap] or [cap]:
                        call = partial(measure, hand, method, solve, tree64, all_targets[:n], dtype, args)
                        row = attempt(skipped, f"{label} N={n:,}", call)
                        if row is None:
                            continue
                        rows.append(row)
                        if not args.quiet:
                            print(
                                f"[hand_ik {time.perf_counter() - started:6.1f} s] {hand} {method} {row.dtype} "
                                f"N={n:,}: {rate(row.targets_per_s)} targets/s, success {row.success_rate:.2%}",
                                file=sys.stderr,
                                flush=True,
                            )
    for row in rows:
        key = (row.hand, row.device, row.dtype, row.n)
        same = [r for r in rows if r.method == ROUTE and (r.hand, r.device, r.dtype, r.n) == key]
        if row.method in VARIANTS.values() and same:
            row.speedup = row.targets_per_s / same[0].targets_per_s
    latency = latencies(args, torch.device(devices[0]), skipped)
    data = [{"kind": "batch", **asdict(row)} for row in rows] + [
        {"kind": "latency", **asdict(item)} for item in latency
    ]
    return Suite("hand_ik", data, verdicts(rows, latency, sizes[-1]), markdown(rows, latency, args), skipped)
