"""The finger suite: the batch IK solvers of the paper's finger against pytorch-kinematics on the same targets.

Rows: ``solve_exact`` (float64, float32), ``solve_dls`` (the least-squares core on the planar fingers),
``AmortizedIK`` raw and refined by k DLS steps, the paper's online learner with B networks (``solve_online``),
and pytorch-kinematics ``PseudoInverseIK`` with the coupling applied (q_full = A q, J = J_full(A q) A) and
position-only settings; CUDA rows too when a GPU is present. Every method gets the same targets: the first N of
one seeded area-uniform sample of the reachable annulus.

Columns: targets/s (best of a few repeats, wall clock), the max and median fingertip distance
abs(fk(theta) - p) measured here in float64 for every method, the success rate (distance <= --success-tol,
0.5 mm by default), the method's own SOLVED rate at its own tolerance where it has one, and the peak
memory above the inputs and outputs per target (CPU: the allocations that torch's profiler records
during one extra run; CUDA: ``torch.cuda.max_memory_allocated``).
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any

import torch
from torch import Tensor

from ..finger import CoupledFinger
from ..kinematics import fingertip
from ..solve.amortized import AmortizedIK, sample_reachable
from ..spec import PRESETS
from ..status import Status
from .common import Suite, attempt, bar, peak_memory_above_outputs, rate, time_call

TITLE = "the paper's finger: batch IK solvers against pytorch-kinematics"
DEFAULT_SIZES = (100, 1_000, 10_000, 100_000, 1_000_000)
BYTES_PER_TARGET_BAR = 256
EXACT_RATE_BAR = 3e6
SPEEDUP_BAR = 100.0

# A method runs on (finger, targets) and returns (theta (N, 2), own SOLVED rate or None, outputs kept alive).
Runner = Callable[[CoupledFinger, Tensor], tuple[Tensor, float | None, Any]]


@dataclass
class Method:
    name: str
    dtype: torch.dtype
    run: Runner
    max_n: int | None = None  # slow methods are capped
    warmup_n: int = 100
    note: str = ""


@dataclass
class Row:
    method: str
    device: str
    dtype: str
    n: int
    targets_per_s: float
    seconds: float
    max_error_m: float
    median_error_m: float
    success_rate: float
    own_solved_rate: float | None
    peak_bytes_per_target: float | None
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


# pytorch-kinematics baseline ---------------------------------------------------------------------
def coupled_pseudo_inverse_ik(finger: CoupledFinger, dtype: torch.dtype, retries: int, tolerance: float, seed: int):
    """A pytorch-kinematics ``PseudoInverseIK`` on the finger's reduced joints q = (theta1, theta2).

    The URDF chain has three free joints (pytorch-kinematics ignores ``<mimic>``); the solver works
    on q with q_full = A q, A = [[1, 0], [0, 1], [0, lambda]], and the Jacobian J_full(A q) A, set in
    its Jacobian hook. Position only: orientation_weight=0, rot_tolerance=inf. Restart seeds are
    theta1 uniform in [-pi, pi), theta2 uniform in [0, theta2*], drawn once from ``seed``.
    """
    import pytorch_kinematics as pk

    from fingerik_torch.urdf import finger_urdf

    spec = finger.to_spec()
    device = finger.device
    chain = pk.build_serial_chain_from_urdf(finger_urdf(spec), f"{spec.name}_tip").to(dtype=dtype, device=device)
    coupling_matrix = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, spec.coupling]], dtype=dtype, device=device)
    theta2_singular = float(finger.theta2_singular)
    generator = torch.Generator().manual_seed(seed)

    def restart_seeds(count: int) -> Tensor:
        uniform = torch.rand(count, 2, generator=generator, dtype=torch.float64)
        seeds = torch.stack(((2 * uniform[:, 0] - 1) * math.pi, uniform[:, 1] * theta2_singular), -1)
        return seeds.to(dtype=dtype, device=device)

    class CoupledPseudoInverseIK(pk.PseudoInverseIK):
        _revolute_mask: Tensor
        _jacobian_fn: Callable[..., Any]

        def __init__(self) -> None:
            super().__init__(
                chain,
                num_retries=retries,
                config_sampling_method=restart_seeds,
                pos_tolerance=tolerance,
                rot_tolerance=math.inf,
                orientation_weight=0.0,
                early_stopping_any_converged=True,
                enforce_joint_limits=False,
            )
            self.dof = 2
            self._revolute_mask = self._revolute_mask[:2]
            full_jacobian = self._jacobian_fn

            def reduced_jacobian(q: Tensor, ret_eef_pose: bool = False):
                jacobian, pose = full_jacobian(q @ coupling_matrix.T, True)  # (B, 6, 3), (B, 4, 4)
                reduced = jacobian @ coupling_matrix  # (B, 6, 2)
                return (reduced, pose) if ret_eef_pose else reduced

            self._jacobian_fn = reduced_jacobian

    solver = CoupledPseudoInverseIK()

    def solve(targets: Tensor) -> tuple[Tensor, Tensor]:
        """(theta (N, 2) of the best restart, converged (N,))."""
        positions = torch.cat((targets, torch.zeros_like(targets[:, :1])), -1)  # (N, 3), z = 0
        solution = solver.solve(pk.Transform3d(pos=positions, dtype=dtype, device=device))
        best = solution.err_pos.argmin(dim=1)  # (N,)
        theta = solution.solutions[torch.arange(len(targets), device=device), best]
        return theta, solution.converged_any

    return solve


# methods -------------------------------------------------------------------------------------------
def make_methods(args: argparse.Namespace, finger_name: str) -> list[Method]:
    from ..learn.online import solve_online
    from ..solve.dls import solve_dls
    from ..solve.exact import solve_exact

    methods = [
        Method("solve_exact", torch.float64, lambda f, p: _from_result(solve_exact(f, p))),
        Method("solve_exact", torch.float32, lambda f, p: _from_result(solve_exact(f, p))),
    ]
    methods.append(Method("solve_dls", torch.float64, lambda f, p: _from_result(solve_dls(f, p))))
    amortized = AmortizedIK.load(finger_name)
    models: dict[str, AmortizedIK] = {}

    def model_on(device: torch.device) -> AmortizedIK:
        if str(device) not in models:
            models[str(device)] = copy.deepcopy(amortized).to(device)
        return models[str(device)]

    def raw(f: CoupledFinger, p: Tensor) -> tuple[Tensor, float | None, Any]:
        with torch.no_grad():
            theta = model_on(p.device)(p)
        return theta, None, theta

    methods.append(Method("amortized (raw)", torch.float32, raw))

    def refined(steps: int, f: CoupledFinger, p: Tensor) -> tuple[Tensor, float | None, Any]:
        return _from_result(model_on(p.device).solve(f, p, refine_steps=steps))

    for steps in args.refine_steps:
        methods.append(Method(f"amortized + {steps} DLS", torch.float64, partial(refined, steps)))
    networks = args.online_networks

    def online(f: CoupledFinger, p: Tensor) -> tuple[Tensor, float | None, Any]:
        width = min(networks, len(p))
        count = len(p) // width
        sequences = p[: count * width].reshape(count, width, 2)  # network b solves p[b::B] in turn
        result = solve_online(f, sequences, trace=False, max_iterations=args.online_max_iterations)
        theta = result.theta.reshape(-1, 2)
        solved = float((result.status == Status.SOLVED).double().mean())
        return theta, solved, result

    methods.append(
        Method(
            f"solve_online (B={networks})",
            torch.float64,
            online,
            max_n=args.max_n_online,
            warmup_n=networks,
            note=f"paper's learner, {networks} networks, <= {args.online_max_iterations} updates per target",
        )
    )
    for dtype in (torch.float32, torch.float64):
        methods.append(
            Method(
                "pytorch-kinematics PseudoInverseIK (coupled)",
                dtype,
                _pk_runner(args, dtype),
                max_n=args.max_n_slow,
                note=f"{args.pk_retries} restarts, position only, pos_tolerance {args.success_tol:g} m",
            )
        )
    return methods


def _from_result(result: Any) -> tuple[Tensor, float | None, Any]:
    return result.theta, result.success_rate(), result


def _pk_runner(args: argparse.Namespace, dtype: torch.dtype) -> Runner:
    solvers: dict[str, Callable[[Tensor], tuple[Tensor, Tensor]]] = {}

    def run(f: CoupledFinger, p: Tensor) -> tuple[Tensor, float | None, Any]:
        key = str(p.device)
        if key not in solvers:
            solvers[key] = coupled_pseudo_inverse_ik(f, dtype, args.pk_retries, args.success_tol, args.seed + 1)
        theta, converged = solvers[key](p)
        return theta, float(converged.double().mean()), (theta, converged)

    return run


# measurement ---------------------------------------------------------------------------------------
def fingertip_errors(finger: CoupledFinger, theta: Tensor, targets64: Tensor) -> Tensor:
    lengths, coupling = finger.geometry(targets64)
    tip = fingertip(theta.detach().to(targets64), lengths.detach(), coupling.detach())
    return torch.linalg.vector_norm(tip - targets64, dim=-1).nan_to_num(math.inf)


def measure(method: Method, finger: CoupledFinger, targets64: Tensor, args: argparse.Namespace) -> Row:
    targets = targets64.to(method.dtype)
    device = targets.device
    seconds, (theta, own_solved, _) = time_call(
        lambda: method.run(finger, targets), device, args.min_seconds, args.max_repeats
    )
    n = len(theta)  # the online learner drops the remainder of N / B
    errors = fingertip_errors(finger, theta, targets64[:n])
    memory = None if args.no_memory else peak_memory_above_outputs(lambda: method.run(finger, targets), device)
    return Row(
        method=method.name,
        device=str(targets.device),
        dtype=str(method.dtype).removeprefix("torch."),
        n=n,
        targets_per_s=n / seconds,
        seconds=seconds,
        max_error_m=float(errors.max()),
        median_error_m=float(errors.median()),
        success_rate=float((errors <= args.success_tol).double().mean()),
        own_solved_rate=own_solved,
        peak_bytes_per_target=None if memory is None else memory / n,
        note=method.note,
    )


def verdicts(rows: list[Row], largest: int) -> list[dict[str, str]]:
    """The finger suite's performance bars, each with its measured value and a verdict."""
    exact = [r for r in rows if (r.method, r.dtype, r.device, r.n) == ("solve_exact", "float64", "cpu", 1_000_000)]
    baseline = [r for r in rows if r.method.startswith("pytorch-kinematics") and r.device == "cpu"]
    rate_bar = f"solve_exact float64 N=1e6 >= {EXACT_RATE_BAR / 1e6:g} M targets/s"
    speedup_bar = f"solve_exact float64 >= {SPEEDUP_BAR:g}x coupled pytorch-kinematics"
    solved_bar = "solve_exact float64 N=1e6: 100% of reachable targets solved"
    memory_bar = f"solve_exact float64 N=1e6: peak memory above inputs/outputs <= {BYTES_PER_TARGET_BAR} B/target"
    if not exact:
        why = f"needs solve_exact float64 on CPU at N = 1e6 (largest N run: {largest})"
        return [bar(name, why, None) for name in (rate_bar, speedup_bar, solved_bar, memory_bar)]
    row = exact[0]
    bars = [bar(rate_bar, f"{row.targets_per_s / 1e6:.2f} M/s", row.targets_per_s >= EXACT_RATE_BAR)]
    if baseline:
        fastest = max(baseline, key=lambda r: r.targets_per_s)
        ratio = row.targets_per_s / fastest.targets_per_s
        value = f"{ratio:.0f}x (baseline {fastest.targets_per_s:.3g}/s, {fastest.dtype}, N={fastest.n})"
        bars.append(bar(speedup_bar, value, ratio >= SPEEDUP_BAR))
    else:
        bars.append(bar(speedup_bar, "no baseline row", None))
    solved = row.own_solved_rate if row.own_solved_rate is not None else row.success_rate
    value = f"{solved:.2%} SOLVED at 1e-9 m, max error {row.max_error_m:.2e} m"
    bars.append(bar(solved_bar, value, solved == 1.0))
    memory = row.peak_bytes_per_target
    if memory is None:
        bars.append(bar(memory_bar, "not measured", None))
    else:
        bars.append(bar(memory_bar, f"{memory:.1f} B/target", memory <= BYTES_PER_TARGET_BAR))
    return bars


def markdown(rows: list[Row], args: argparse.Namespace) -> str:
    lines = [
        f"Finger {args.finger}; success = fingertip distance abs(fk(theta) - p) <= {args.success_tol * 1e3:g} mm "
        "(own = the method's own SOLVED rate at its own tolerance).",
        "",
        "| method | device | dtype | N | targets/s | max error | median error | success | own | peak B/target |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        own = "-" if row.own_solved_rate is None else f"{row.own_solved_rate:.1%}"
        memory = "-" if row.peak_bytes_per_target is None else f"{row.peak_bytes_per_target:.0f}"
        errors = f"{row.max_error_m:.2e} m | {row.median_error_m:.2e} m"
        lines.append(
            f"| {row.method} | {row.device} | {row.dtype} | {row.n:,} | {rate(row.targets_per_s)} "
            f"| {errors} | {row.success_rate:.1%} | {own} | {memory} |"
        )
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("finger suite")
    group.add_argument("--finger", choices=sorted(PRESETS), default="index", help="preset finger")
    group.add_argument(
        "--n", type=int, nargs="+", default=list(DEFAULT_SIZES), help="batch sizes N (default: 1e2..1e6)"
    )
    group.add_argument("--max-n-slow", type=int, default=10_000, help="largest N for pytorch-kinematics")
    group.add_argument("--max-n-online", type=int, default=20, help="largest N for the online learner")
    group.add_argument(
        "--online-networks", type=int, default=10, help="B, networks of the online learner (default: 10)"
    )
    group.add_argument(
        "--online-max-iterations", type=int, default=2_000, help="online updates per target (default: 2000)"
    )
    group.add_argument("--pk-retries", type=int, default=4, help="pytorch-kinematics restarts per target")
    group.add_argument(
        "--refine-steps", type=int, nargs="+", default=[1, 2, 3], help="DLS steps after amortized (default: 1 2 3)"
    )
    group.add_argument(
        "--success-tol", type=float, default=5e-4, help="success: fingertip distance <= this, m (default: 5e-4)"
    )


def check_arguments(args: argparse.Namespace) -> str | None:
    """The problem with the finger suite's arguments, or None."""
    if min(args.n) < 1 or args.online_networks < 1 or args.pk_retries < 1 or min(args.refine_steps) < 0:
        return "--n, --online-networks and --pk-retries must be >= 1, --refine-steps >= 0"
    if not (math.isfinite(args.success_tol) and args.success_tol > 0):
        return f"--success-tol must be a finite number > 0, got {args.success_tol}"
    return None


def method_sizes(method: Method, sizes: Sequence[int]) -> list[int]:
    """The N a method runs at: those up to its cap, or the cap alone when every N is above it."""
    if method.max_n is None:
        return list(sizes)
    return [n for n in sizes if n <= method.max_n] or [method.max_n]


def run(args: argparse.Namespace, devices: Sequence[str]) -> Suite:
    methods = make_methods(args, args.finger)
    sizes = sorted(set(args.n))
    generator = torch.Generator().manual_seed(args.seed)
    all_targets = sample_reachable(CoupledFinger(args.finger), (sizes[-1],), generator)  # (N_max, 2) float64
    plan = [(d, m, n) for d in devices for m in methods for n in method_sizes(m, sizes)]
    rows: list[Row] = []
    skipped: list[dict[str, str]] = []
    started = time.perf_counter()
    for device_name in devices:
        device = torch.device(device_name)
        finger = CoupledFinger(args.finger).to(device)
        for method in methods:
            warmup = all_targets[: min(sizes[0], method.warmup_n)].to(device=device, dtype=method.dtype)
            label = f"{method.name} {device_name} {str(method.dtype).removeprefix('torch.')}"
            if attempt(skipped, label, partial(method.run, finger, warmup)) is None:
                continue  # first-call costs (caches, lazy imports, restart seeds), and a method that cannot run
            for n in method_sizes(method, sizes):
                row = attempt(
                    skipped, f"{label} N={n:,}", partial(measure, method, finger, all_targets[:n].to(device), args)
                )
                if row is None:
                    continue
                rows.append(row)
                if not args.quiet:
                    print(
                        f"[finger {len(rows)}/{len(plan)} {time.perf_counter() - started:6.1f} s] {row.method} "
                        f"{row.device} {row.dtype} N={n:,}: {rate(row.targets_per_s)} targets/s, "
                        f"max error {row.max_error_m:.2e} m, success {row.success_rate:.1%}",
                        file=sys.stderr,
                        flush=True,
                    )
    return Suite("finger", [asdict(row) for row in rows], verdicts(rows, sizes[-1]), markdown(rows, args), skipped)
