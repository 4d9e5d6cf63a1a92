"""Benchmark the batch IK solvers against pytorch-kinematics on the same random reachable targets.

    python scripts/benchmark.py --out results/             # N = 1e2 .. 1e6, writes benchmark.json / .md
    python -m scripts.benchmark --n 100 1000 --max-n-slow 1000

Rows: ``solve_exact`` (float64, float32), ``solve_dls``, ``AmortizedIK`` raw and refined by k DLS steps,
the paper's online learner with B networks (``solve_online``), and pytorch-kinematics
``PseudoInverseIK`` with the coupling applied (q_full = A q, J = J_full(A q) A) and position-only
settings; CUDA rows too when a GPU is present. Every method gets the same targets: the first N of
one seeded area-uniform sample of the reachable annulus.

Columns: targets/s (best of a few repeats, wall clock), the max and median fingertip error
abs(fk(theta) - p) measured here in float64 for every method, the success rate (error <= --success-tol,
0.5 mm by default, the paper's tolerance), the method's own SOLVED rate at its own tolerance where it
has one, and the peak memory above the inputs and outputs per target (CPU: the allocations that
torch's profiler records during one extra run; CUDA: ``torch.cuda.max_memory_allocated``).
"""

from __future__ import annotations

import argparse
import copy
import importlib
import importlib.metadata
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

if __package__ in (None, ""):  # run as a file: python scripts/benchmark.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fingerik_torch import PRESETS, CoupledFinger, Status
from fingerik_torch.kinematics import fingertip
from fingerik_torch.reproduce.io import write_text
from fingerik_torch.solve.amortized import AmortizedIK, sample_reachable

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
def _optional(module: str, name: str) -> Any:
    """``module.name``, or None (with a note on stderr) while that solver does not exist yet."""
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as error:
        print(f"benchmark: skipping {name}: {error}", file=sys.stderr)
        return None


def make_methods(args: argparse.Namespace, finger_name: str) -> list[Method]:
    from fingerik_torch.solve.exact import solve_exact

    solve_dls = _optional("fingerik_torch.solve.dls", "solve_dls")
    solve_online = _optional("fingerik_torch.learn.online", "solve_online")
    methods = [
        Method("solve_exact", torch.float64, lambda f, p: _from_result(solve_exact(f, p))),
        Method("solve_exact", torch.float32, lambda f, p: _from_result(solve_exact(f, p))),
    ]
    if solve_dls is not None:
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
    for steps in args.refine_steps if solve_dls is not None else ():
        methods.append(
            Method(
                f"amortized + {steps} DLS",
                torch.float64,
                lambda f, p, k=steps: _from_result(model_on(p.device).solve(f, p, refine_steps=k)),
            )
        )
    if solve_online is not None:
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
def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_method(method: Method, finger: CoupledFinger, targets: Tensor, min_seconds: float, max_repeats: int):
    """(best seconds, last outputs) over repeats until ``min_seconds`` are spent or ``max_repeats`` runs."""
    best, spent, repeats, outputs = math.inf, 0.0, 0, None
    while repeats < max_repeats and (repeats == 0 or spent < min_seconds):
        outputs = None
        _synchronize(targets.device)
        start = time.perf_counter()
        outputs = method.run(finger, targets)
        _synchronize(targets.device)
        elapsed = time.perf_counter() - start
        best, spent, repeats = min(best, elapsed), spent + elapsed, repeats + 1
    return best, outputs


def peak_memory_above_outputs(method: Method, finger: CoupledFinger, targets: Tensor) -> float | None:
    """Bytes allocated at the peak of one run, less those still held by its outputs at the end."""
    if targets.device.type == "cuda":
        torch.cuda.synchronize(targets.device)
        torch.cuda.reset_peak_memory_stats(targets.device)
        base = torch.cuda.memory_allocated(targets.device)
        outputs = method.run(finger, targets)
        torch.cuda.synchronize(targets.device)
        peak = torch.cuda.max_memory_allocated(targets.device) - base
        held = torch.cuda.memory_allocated(targets.device) - base
        del outputs
        return float(peak - held)
    from torch.profiler import ProfilerActivity, profile

    # The profiler sees the calling thread only, and solve_exact hands chunks to worker threads when
    # torch has several: measure single-threaded (T threads hold T chunks, a constant, not per target).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as profiler:
            outputs = method.run(finger, targets)
    finally:
        torch.set_num_threads(threads)
    del outputs
    try:  # the raw allocation records: prof.events() drops those attributed to operators
        events = [e for e in profiler.profiler.kineto_results.events() if e.name() == "[memory]"]
    except AttributeError:
        return None
    events = [e for e in events if e.device_type() == torch.autograd.DeviceType.CPU]
    events.sort(key=lambda e: e.start_ns())
    current = peak = 0
    for event in events:
        current += event.nbytes()
        peak = max(peak, current)
    return float(peak - current)


def fingertip_errors(finger: CoupledFinger, theta: Tensor, targets64: Tensor) -> Tensor:
    lengths, coupling = finger.geometry(targets64)
    tip = fingertip(theta.detach().to(targets64), lengths.detach(), coupling.detach())
    return torch.linalg.vector_norm(tip - targets64, dim=-1).nan_to_num(math.inf)


def measure(method: Method, finger: CoupledFinger, targets64: Tensor, args: argparse.Namespace) -> Row:
    targets = targets64.to(method.dtype)
    seconds, (theta, own_solved, _) = time_method(method, finger, targets, args.min_seconds, args.max_repeats)
    n = len(theta)  # the online learner drops the remainder of N / B
    errors = fingertip_errors(finger, theta, targets64[:n])
    memory = None if args.no_memory else peak_memory_above_outputs(method, finger, targets)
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


# report --------------------------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0],
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "pytorch_kinematics": _version("pytorch-kinematics"),
        "platform": platform.platform(),
    }


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def verdicts(rows: list[Row], largest: int) -> list[dict[str, Any]]:
    """The performance bars of issue 4, each with its measured value and a pass/fail/not measured verdict."""

    def find(method: str, dtype: str, n: int | None = None) -> list[Row]:
        return [r for r in rows if r.method == method and r.dtype == dtype and r.device == "cpu" and n in (None, r.n)]

    exact = find("solve_exact", "float64", 1_000_000)
    baseline = [r for r in rows if r.method.startswith("pytorch-kinematics") and r.device == "cpu"]
    bars = []

    def bar(name: str, value: str, passed: bool | None) -> None:
        bars.append(
            {"bar": name, "value": value, "verdict": {True: "PASS", False: "FAIL", None: "NOT MEASURED"}[passed]}
        )

    if not exact:
        why = f"needs solve_exact float64 on CPU at N = 1e6 (largest N run: {largest})"
        for name in ("solve_exact >= 3 M targets/s", "solve_exact >= 100x pytorch-kinematics", "100% solved"):
            bar(name, why, None)
        bar(f"peak memory <= {BYTES_PER_TARGET_BAR} B/target", why, None)
        return bars
    row = exact[0]
    bar(
        "solve_exact float64 N=1e6 >= 3 M targets/s",
        f"{row.targets_per_s / 1e6:.2f} M/s",
        row.targets_per_s >= EXACT_RATE_BAR,
    )
    if baseline:
        fastest = max(baseline, key=lambda r: r.targets_per_s)
        ratio = row.targets_per_s / fastest.targets_per_s
        value = f"{ratio:.0f}x (baseline {fastest.targets_per_s:.3g}/s, {fastest.dtype}, N={fastest.n})"
        bar("solve_exact float64 >= 100x coupled pytorch-kinematics", value, ratio >= SPEEDUP_BAR)
    else:
        bar("solve_exact float64 >= 100x coupled pytorch-kinematics", "no baseline row", None)
    solved = row.own_solved_rate if row.own_solved_rate is not None else row.success_rate
    bar(
        "solve_exact float64 N=1e6: 100% of reachable targets solved",
        f"{solved:.2%} SOLVED at 1e-9 m, max error {row.max_error_m:.2e} m",
        solved == 1.0,
    )
    if row.peak_bytes_per_target is None:
        bar(f"peak memory <= {BYTES_PER_TARGET_BAR} B/target", "not measured", None)
    else:
        bytes_per_target = row.peak_bytes_per_target
        bar(
            f"solve_exact float64 N=1e6: peak memory above inputs/outputs <= {BYTES_PER_TARGET_BAR} B/target",
            f"{bytes_per_target:.1f} B/target",
            bytes_per_target <= BYTES_PER_TARGET_BAR,
        )
    return bars


def _rate(value: float) -> str:
    return f"{value / 1e6:.2f} M" if value >= 1e6 else f"{value / 1e3:.1f} k" if value >= 1e3 else f"{value:.0f}"


def markdown(report: dict[str, Any]) -> str:
    info, settings = report["machine"], report["settings"]
    lines = [
        f"Machine: {info['cpu']}, {info['cores']} cores ({info['torch_threads']} torch threads)"
        + (f", GPU {info['gpu']}" if info["gpu"] else ", no GPU")
        + f"; torch {info['torch']}, pytorch-kinematics {info['pytorch_kinematics']}; 1-min load average "
        f"{info['load_average_1min_at_start']:.1f} at the start, {info['load_average_1min']:.1f} at the end.",
        f"Finger {settings['finger']}; success = fingertip error <= {settings['success_tol'] * 1e3:g} mm "
        "(own = the method's own SOLVED rate at its own tolerance).",
        "",
        "| method | device | dtype | N | targets/s | max error | median error | success | own | peak B/target |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in report["rows"]:
        own = "-" if row["own_solved_rate"] is None else f"{row['own_solved_rate']:.1%}"
        memory = "-" if row["peak_bytes_per_target"] is None else f"{row['peak_bytes_per_target']:.0f}"
        errors = f"{row['max_error_m']:.2e} m | {row['median_error_m']:.2e} m"
        lines.append(
            f"| {row['method']} | {row['device']} | {row['dtype']} | {row['n']:,} | {_rate(row['targets_per_s'])} "
            f"| {errors} | {row['success_rate']:.1%} | {own} | {memory} |"
        )
    lines += [f"\nSkipped {item['method']}: {item['error']}" for item in report["skipped"]]
    lines += ["", "| bar | measured | verdict |", "|---|---|---|"]
    lines += [f"| {b['bar']} | {b['value']} | {b['verdict']} |" for b in report["bars"]]
    return "\n".join(lines) + "\n"


# command line --------------------------------------------------------------------------------------
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="benchmark", description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--finger", choices=sorted(PRESETS), default="index", help="preset finger")
    parser.add_argument("--n", type=int, nargs="+", default=list(DEFAULT_SIZES), help="batch sizes N")
    parser.add_argument("--max-n-slow", type=int, default=10_000, help="largest N for pytorch-kinematics")
    parser.add_argument("--max-n-online", type=int, default=20, help="largest N for the online learner")
    parser.add_argument("--online-networks", type=int, default=10, help="B, networks of the online learner")
    parser.add_argument("--online-max-iterations", type=int, default=2_000, help="online updates per target")
    parser.add_argument("--pk-retries", type=int, default=4, help="pytorch-kinematics restarts per target")
    parser.add_argument("--refine-steps", type=int, nargs="+", default=[1, 2, 3], help="DLS steps after amortized")
    parser.add_argument("--success-tol", type=float, default=5e-4, help="success: fingertip error <= this, m")
    parser.add_argument("--seed", type=int, default=0, help="seed of the targets and the restarts")
    parser.add_argument("--devices", nargs="+", default=None, help="devices (default: cpu, and cuda if present)")
    parser.add_argument("--min-seconds", type=float, default=0.5, help="repeat a timing until this much is spent")
    parser.add_argument("--max-repeats", type=int, default=5, help="at most this many timed repeats (best is kept)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory runs")
    parser.add_argument("--out", type=Path, default=None, help="folder for benchmark.json and benchmark.md")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    args = parser.parse_args(argv)
    if min(args.n) < 1 or args.online_networks < 1 or args.pk_retries < 1 or min(args.refine_steps) < 0:
        parser.error("N, --online-networks and --pk-retries must be >= 1, --refine-steps >= 0")
    return args


def method_sizes(method: Method, sizes: Sequence[int]) -> list[int]:
    """The N a method runs at: those up to its cap, or the cap alone when every N is above it."""
    if method.max_n is None:
        return list(sizes)
    return [n for n in sizes if n <= method.max_n] or [method.max_n]


def run_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    devices = args.devices or ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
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
            try:
                method.run(finger, warmup)  # first-call costs: caches, lazy imports, restart seeds
            except Exception as error:  # one broken solver must not sink the whole run
                label = f"{method.name} {device_name} {str(method.dtype).removeprefix('torch.')}"
                skipped.append({"method": label, "error": f"{type(error).__name__}: {error}"})
                print(f"benchmark: skipping {label}: {skipped[-1]['error']}", file=sys.stderr, flush=True)
                continue
            for n in method_sizes(method, sizes):
                row = measure(method, finger, all_targets[:n].to(device), args)
                rows.append(row)
                if not args.quiet:
                    print(
                        f"[{len(rows)}/{len(plan)} {time.perf_counter() - started:6.1f} s] {row.method} {row.device} "
                        f"{row.dtype} N={n:,}: {_rate(row.targets_per_s)} targets/s, "
                        f"max error {row.max_error_m:.2e} m, success {row.success_rate:.1%}",
                        file=sys.stderr,
                        flush=True,
                    )
    settings = {key: (str(value) if isinstance(value, Path) else value) for key, value in vars(args).items()}
    report = {
        "machine": {**machine(), "load_average_1min_at_start": load_before},
        "settings": settings,
        "rows": [asdict(row) for row in rows],
        "skipped": skipped,
    }
    report["bars"] = verdicts(rows, sizes[-1])
    return report


def _finite(value: Any) -> Any:
    """JSON-safe copy: non-finite floats become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(item) for item in value]
    return value


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    report = run_benchmark(args)
    table = markdown(report)
    print(table, end="")
    for bar in report["bars"]:
        print(f"{bar['verdict']}: {bar['bar']}: {bar['value']}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_text(args.out / "benchmark.json", json.dumps(_finite(report), indent=2, allow_nan=False) + "\n")
        write_text(args.out / "benchmark.md", table)  # atomic: an interrupted run leaves no half file
    return 0


if __name__ == "__main__":
    sys.exit(main())
