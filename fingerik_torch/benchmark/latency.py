"""The latency suite: one hand target at a time, ``solve_dls`` against a plain Pinocchio loop and the route.

The use is teleoperation and online retargeting: one whole-hand target per call, each frame of a smooth
trajectory warm-started from the last frame's answer. For each hand (default: every bundled test and
robot-like hand), float64, three methods on the same targets, all stopping at half of
``--latency-tolerance`` (as the hand IK suite) within at most ``--latency-iterations`` iterations:

- ``solve_dls(tree, target[None], initial=previous[None])``, the library's defaults otherwise;
- a plain damped-least-squares loop around Pinocchio (``PinocchioDLS``, the loop a Pinocchio user writes;
  skipped with a message when ``pinocchio`` is not installed: ``pip install 'fingerik-torch[bench]'``);
- the pytorch-kinematics route of the hand IK suite (``hand_ik.PytorchKinematicsRoute``) at N = 1, on the
  first ``--latency-route-calls`` calls of each case (it takes tens of milliseconds a call).

Cases: ``tracking``: ``--latency-frames`` frames of a smooth joint trajectory inside the limits (each
joint a sine of its own frequency and phase, 5% of its range away from the limits), its tips as the
targets, the first frame from the middle of the limits and every later one from the last answer;
``cold reachable``: ``--latency-targets`` targets from seeded random joints, each from the middle of the
limits; ``cold unreachable``: those targets with every tip moved out along its direction from the root
to 1.25 times the farthest that tip reached in 4096 random poses. Columns: milliseconds per call
(wall clock of the whole case, best of a few repeats, over its calls), the share of calls whose every
tip ends within the tolerance (float64 FK of the returned joints), the worst error, mean iterations.
The table names the CPU and the thread count. A method that fails is listed as skipped with its error.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial

import numpy as np
import torch
from torch import Tensor

from ..solve.dls import solve_dls
from ..tree.tree import KinematicTree
from ..urdf import load_hand, model_file
from .common import HANDS, Suite, attempt, bar, check_hands, coupling_of, joints_within_limits, machine, time_call
from .hand_ik import PytorchKinematicsRoute, targets_of

TITLE = "one target at a time: solve_dls against a Pinocchio damped-least-squares loop and the pytorch-kinematics route"
DEFAULT_HANDS = HANDS
OURS, PINOCCHIO, ROUTE = "solve_dls", "Pinocchio DLS loop", "pytorch-kinematics route"
CASES = ("tracking", "cold reachable", "cold unreachable")
TRACKING_BAR = 0.998  # share of tracked frames within the tolerance
COLD_BAR_MS = ((6, 0.5), (24, 1.5))  # (independent joints, ms): the cold single-target bar, linear between
SPEEDUP_AIM = 2.0
STEP_TOLERANCE = 1e-12  # radians: the Pinocchio loop stops at a projected step this short (a least-squares minimum)
UNREACHABLE_REACH = 1.25  # an unreachable tip lies this many times the farthest its tip was seen from the root


@dataclass
class Row:
    hand: str
    dof: int
    method: str
    case: str
    calls: int
    ms_per_call: float
    success_rate: float
    max_error_m: float
    median_error_m: float
    mean_iterations: float


# A method solves targets (K, T, 3) float64 one call each, from the middle of the limits or (warm = True)
# each from the previous call's answer, and returns the joints (K, D) and the iterations (K,).
Method = Callable[[Tensor, bool], tuple[Tensor, Tensor]]


def smooth_trajectory(tree: KinematicTree, frames: int, seed: int, margin: float = 0.05) -> Tensor:
    """``(frames, D)`` float64 joints: each a sine through its own phase, 0.5 to 1.5 periods over the frames,
    between ``margin`` of its range from either limit (joints without limits within +-pi)."""
    lower, upper = tree.limits.detach().double().cpu().clamp(-math.pi, math.pi).unbind(-1)
    generator = torch.Generator().manual_seed(seed)
    periods = 0.5 + torch.rand(tree.dof, generator=generator, dtype=torch.float64)
    phase = 2.0 * math.pi * torch.rand(tree.dof, generator=generator, dtype=torch.float64)
    t = torch.linspace(0.0, 1.0, frames, dtype=torch.float64)[:, None]
    wave = 0.5 + (0.5 - margin) * torch.sin(2.0 * math.pi * periods * t + phase)
    return lower + wave * (upper - lower)


def unreachable_of(tree: KinematicTree, targets: Tensor, seed: int) -> Tensor:
    """``targets`` ``(K, T, 3)`` with every tip moved along its direction from the root to
    ``UNREACHABLE_REACH`` times the farthest that tip lies from the root in 4096 random poses."""
    with torch.no_grad():
        reach = tree(joints_within_limits(tree, 4096, seed).to(tree.device)).norm(dim=-1).amax(0)  # (T,)
    return targets / targets.norm(dim=-1, keepdim=True) * (UNREACHABLE_REACH * reach)[:, None]


class PinocchioDLS:
    """The damped-least-squares loop a Pinocchio user writes, one target at a time.

    Pinocchio builds a ``<mimic>`` joint as a free joint, so the loop works on the independent joints q:
    Pinocchio's configuration is q_full = A q + b (``common.coupling_of``) and the stacked positional
    Jacobian of the tips (``computeJointJacobians``, ``getFrameJacobian`` in ``LOCAL_WORLD_ALIGNED``) is
    multiplied by A. A step solves (J^T J + mu s I) step = -J^T r (s the mean diagonal of J^T J) and is
    clamped to the limits; it is kept where it lowers the squared residual (mu / 10), else mu x 10.
    The loop ends when every tip is within the tolerance, at a projected step shorter than
    ``STEP_TOLERANCE`` or at the iteration cap.
    """

    def __init__(self, hand: str, tree: KinematicTree) -> None:
        import pinocchio

        self.pin = pinocchio
        self.model = pinocchio.buildModelFromUrdf(str(model_file(hand)))
        self.data = self.model.createData()
        if self.model.nq != self.model.nv or self.model.nv != len(tree.full_joint_names):
            raise ValueError(
                f"{hand}: Pinocchio's model has nq = {self.model.nq}, nv = {self.model.nv}; this loop "
                f"needs one coordinate per joint of the tree ({len(tree.full_joint_names)})"
            )
        matrix, bias = (value.cpu().numpy() for value in coupling_of(tree))
        rows = [self.model.idx_qs[self.model.getJointId(name)] for name in tree.full_joint_names]
        self.matrix, self.bias = np.zeros((self.model.nq, tree.dof)), np.zeros(self.model.nq)
        self.matrix[rows], self.bias[rows] = matrix, bias
        self.frames = [self.model.getFrameId(name) for name in tree.tip_names]
        self.lower, self.upper = tree.limits.detach().cpu().double().numpy().T
        self.identity = np.eye(tree.dof)

    def tips_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T, 3)`` tips and the ``(3 T, D)`` positional Jacobian in the independent joints."""
        pin, model, data = self.pin, self.model, self.data
        pin.computeJointJacobians(model, data, self.matrix @ q + self.bias)
        pin.updateFramePlacements(model, data)
        tips = np.stack([data.oMf[frame].translation for frame in self.frames])
        rows = [pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)[:3] for frame in self.frames]
        return tips, np.vstack(rows) @ self.matrix

    def solve(
        self, target: np.ndarray, initial: np.ndarray, tolerance: float, iterations: int
    ) -> tuple[np.ndarray, int]:
        """(q ``(D,)``, iterations) for a target ``(T, 3)`` from ``initial`` ``(D,)``."""
        q = np.clip(initial, self.lower, self.upper)
        tips, jacobian = self.tips_and_jacobian(q)
        residual = (tips - target).ravel()
        cost, damping = residual @ residual, 1e-3
        for iteration in range(iterations):
            if np.linalg.norm(tips - target, axis=-1).max() <= tolerance:
                return q, iteration
            normal = jacobian.T @ jacobian
            scale = np.trace(normal) / len(q) + 1e-15
            try:
                step = np.linalg.solve(normal + damping * scale * self.identity, -jacobian.T @ residual)
            except np.linalg.LinAlgError:
                damping = min(damping * 10.0, 1e8)
                continue
            candidate = np.clip(q + step, self.lower, self.upper)
            if np.linalg.norm(candidate - q) < STEP_TOLERANCE:
                return q, iteration
            new_tips, new_jacobian = self.tips_and_jacobian(candidate)
            new_residual = (new_tips - target).ravel()
            if new_residual @ new_residual < cost:
                q, tips, jacobian, residual = candidate, new_tips, new_jacobian, new_residual
                cost, damping = residual @ residual, max(damping * 0.1, 1e-12)
            else:
                damping = min(damping * 10.0, 1e8)
        return q, iterations


def one_call_each(solve: Callable[[Tensor, Tensor | None], tuple[Tensor, Tensor]]) -> Method:
    """A ``Method`` of ``solve(target (1, T, 3), initial (1, D) or None) -> (q (1, D), iterations (1,))``."""

    def run(targets: Tensor, warm: bool) -> tuple[Tensor, Tensor]:
        joints, counts, previous = [], [], None
        for target in targets.split(1):
            q, count = solve(target, previous)
            joints.append(q)
            counts.append(count)
            previous = q if warm else None
        return torch.cat(joints), torch.cat(counts)

    return run


def ours(tree: KinematicTree, tolerance: float, iterations: int) -> Method:
    def solve(target: Tensor, initial: Tensor | None) -> tuple[Tensor, Tensor]:
        result = solve_dls(tree, target, initial=initial, tolerance=tolerance, max_iterations=iterations)
        return result.theta, result.iterations

    return one_call_each(solve)


def route(hand: str, tree: KinematicTree, tolerance: float, iterations: int) -> Method:
    solver = PytorchKinematicsRoute(hand, tree, torch.float64, tree.device)
    return one_call_each(lambda target, initial: solver.solve(target, tolerance, iterations, initial=initial))


def pinocchio(hand: str, tree: KinematicTree, tolerance: float, iterations: int) -> Method:
    """The Pinocchio loop on NumPy arrays from end to end (no tensor per call)."""
    loop = PinocchioDLS(hand, tree)
    middle = 0.5 * (loop.lower + loop.upper)

    def run(targets: Tensor, warm: bool) -> tuple[Tensor, Tensor]:
        joints, counts, q = np.empty((len(targets), tree.dof)), [], middle
        for index, target in enumerate(targets.cpu().numpy()):
            q, count = loop.solve(target, q if warm else middle, tolerance, iterations)
            joints[index] = q
            counts.append(count)
        return torch.from_numpy(joints), torch.tensor(counts)

    return run


def measure(
    hand: str, tree: KinematicTree, name: str, method: Method, case: str, targets: Tensor, args: argparse.Namespace
) -> Row:
    seconds, (joints, iterations) = time_call(
        lambda: method(targets, case == "tracking"), targets.device, args.min_seconds, args.max_repeats
    )
    with torch.no_grad():
        errors = (tree(joints.to(targets)) - targets).norm(dim=-1).amax(-1).nan_to_num(math.inf)
    return Row(
        hand=hand,
        dof=tree.dof,
        method=name,
        case=case,
        calls=len(targets),
        ms_per_call=1e3 * seconds / len(targets),
        success_rate=float((errors <= args.latency_tolerance).double().mean()),
        max_error_m=float(errors.max()),
        median_error_m=float(errors.median()),
        mean_iterations=float(iterations.double().mean()),
    )


def run(args: argparse.Namespace, devices: Sequence[str]) -> Suite:
    """CPU only: one target per call is the CPU's job, and Pinocchio runs there."""
    del devices
    rows: list[Row] = []
    skipped: list[dict[str, str]] = []
    started = time.perf_counter()
    tolerance, iterations = 0.5 * args.latency_tolerance, args.latency_iterations  # as the hand IK suite
    for hand in args.latency_hands:
        tree = load_hand(hand)
        reachable = targets_of(tree, args.latency_targets, args.seed + 1)
        with torch.no_grad():
            tracking = tree(smooth_trajectory(tree, args.latency_frames, args.seed))
        cases = {
            "tracking": tracking,
            "cold reachable": reachable,
            "cold unreachable": unreachable_of(tree, reachable, args.seed + 2),
        }
        makers = {
            OURS: partial(ours, tree),
            PINOCCHIO: partial(pinocchio, hand, tree),
            ROUTE: partial(route, hand, tree),
        }
        for name, make in makers.items():
            method = attempt(skipped, f"{name} {hand}", partial(make, tolerance, iterations))
            if (
                method is None
                or attempt(skipped, f"{name} {hand} (first calls)", partial(method, tracking[:2], True)) is None
            ):
                continue
            for case, targets in cases.items():
                targets = targets[: args.latency_route_calls] if name == ROUTE else targets
                row = attempt(
                    skipped, f"{name} {hand} {case}", partial(measure, hand, tree, name, method, case, targets, args)
                )
                if row is None:
                    continue
                rows.append(row)
                if not args.quiet:
                    print(
                        f"[latency {time.perf_counter() - started:6.1f} s] {hand} {name} {case}: "
                        f"{row.ms_per_call:.3f} ms per call, {row.success_rate:.1%} within tolerance",
                        file=sys.stderr,
                        flush=True,
                    )
    return Suite("latency", [asdict(row) for row in rows], verdicts(rows, args), markdown(rows, args), skipped)


def cold_bar_ms(dof: int) -> float:
    """The cold single-target bar of a hand of ``dof`` independent joints: 0.5 ms at 6, 1.5 ms at 24, linear
    between and held beyond."""
    (low_dof, low_ms), (high_dof, high_ms) = COLD_BAR_MS
    share = min(max((dof - low_dof) / (high_dof - low_dof), 0.0), 1.0)
    return low_ms + share * (high_ms - low_ms)


def _find(rows: list[Row], hand: str, method: str, case: str) -> Row | None:
    return next((row for row in rows if (row.hand, row.method, row.case) == (hand, method, case)), None)


def verdicts(rows: list[Row], args: argparse.Namespace) -> list[dict[str, str]]:
    """Per hand: solve_dls tracking per frame no slower than the Pinocchio loop (aim 2x faster); >= 99.8% of
    its frames within the tolerance; its cold single target (reachable and not) within ``cold_bar_ms``."""
    bars = []
    for hand in dict.fromkeys(row.hand for row in rows):
        mine, theirs = _find(rows, hand, OURS, "tracking"), _find(rows, hand, PINOCCHIO, "tracking")
        name = f"{OURS} {hand} tracking: per frame <= the Pinocchio loop's (aim {SPEEDUP_AIM:g}x faster)"
        if mine is None or theirs is None:
            bars.append(bar(name, "needs both tracking rows", None))
        else:
            ratio = theirs.ms_per_call / mine.ms_per_call
            value = f"{mine.ms_per_call:.3f} ms against {theirs.ms_per_call:.3f} ms ({ratio:.2f}x)"
            bars.append(bar(name, value, ratio >= 1.0))
        if mine is not None:
            name = f"{OURS} {hand} tracking: >= {TRACKING_BAR:.1%} of frames within {args.latency_tolerance:g} m"
            bars.append(bar(name, f"{mine.success_rate:.2%} of {mine.calls}", mine.success_rate >= TRACKING_BAR))
        cold = [row for case in CASES[1:] if (row := _find(rows, hand, OURS, case)) is not None]
        if cold and len(cold) == len(CASES) - 1:
            dof, limit = cold[0].dof, cold_bar_ms(cold[0].dof)
            name = f"{OURS} {hand} ({dof} joints) cold single target, reachable and unreachable: <= {limit:.2f} ms"
            value = " / ".join(f"{row.ms_per_call:.3f} ms" for row in cold)
            bars.append(bar(name, value, max(row.ms_per_call for row in cold) <= limit))
    return bars


def markdown(rows: list[Row], args: argparse.Namespace) -> str:
    info = machine()
    lines = [
        f"One whole-hand target per call, float64, on {info['cpu']} with {info['torch_threads']} torch thread(s); "
        f"milliseconds per call; within = every tip within {args.latency_tolerance:g} m; tracking: "
        f"{args.latency_frames} frames of a smooth trajectory, each from the last answer; cold: "
        f"{args.latency_targets} targets, each from the middle of the limits; the route: the first "
        f"{args.latency_route_calls} calls of each case; iterations: mean per call.",
        "",
        "| hand | joints | method | tracking, per frame | within | iterations | cold reachable | within "
        "| iterations | cold unreachable | iterations | median error |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for hand in dict.fromkeys(row.hand for row in rows):
        for method in (OURS, PINOCCHIO, ROUTE):
            track, reach, unreach = found = [_find(rows, hand, method, case) for case in CASES]
            if not any(found):
                continue
            dof = next(row.dof for row in found if row is not None)
            cells = [*_cells(track, True), *_cells(reach, True), *_cells(unreach, False)]
            cells.append("-" if unreach is None else f"{unreach.median_error_m:.1e} m")
            lines.append(f"| {hand} | {dof} | {method} | " + " | ".join(cells) + " |")
    lines += ["", "Ratios: the other method's time per call over solve_dls's (above 1: solve_dls is faster).", ""]
    lines += ["| hand | method | tracking | cold reachable | cold unreachable |", "|---|---|---:|---:|---:|"]
    for hand in dict.fromkeys(row.hand for row in rows):
        for method in (PINOCCHIO, ROUTE):
            ratios = []
            for case in CASES:
                mine, theirs = _find(rows, hand, OURS, case), _find(rows, hand, method, case)
                ratios.append(
                    "-" if mine is None or theirs is None else f"{theirs.ms_per_call / mine.ms_per_call:.2f}x"
                )
            if any(ratio != "-" for ratio in ratios):
                lines.append(f"| {hand} | {method} | " + " | ".join(ratios) + " |")
    return "\n".join(lines) + "\n"


def _cells(row: Row | None, within: bool) -> list[str]:
    """Milliseconds per call, (the share within the tolerance,) mean iterations; dashes for a missing row."""
    if row is None:
        return ["-"] * (3 if within else 2)
    share = [f"{row.success_rate:.1%}"] if within else []
    return [f"{row.ms_per_call:.3f} ms", *share, f"{row.mean_iterations:.1f}"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("latency suite (one target at a time)")
    group.add_argument("--latency-hands", nargs="+", default=list(DEFAULT_HANDS), help="bundled hands or URDF paths")
    group.add_argument("--latency-frames", type=int, default=50, help="frames of the tracked trajectory")
    group.add_argument("--latency-targets", type=int, default=3, help="cold single targets, reachable and not")
    group.add_argument(
        "--latency-route-calls", type=int, default=3, help="the route solves the first this many calls of each case"
    )
    group.add_argument("--latency-tolerance", type=float, default=1e-6, help="success: every tip within this, m")
    group.add_argument("--latency-iterations", type=int, default=100, help="iteration cap of every method")


def check_arguments(args: argparse.Namespace) -> str | None:
    """The problem with the latency suite's arguments, or None."""
    if min(args.latency_frames, args.latency_targets, args.latency_route_calls, args.latency_iterations) < 1:
        return "--latency-frames, --latency-targets, --latency-route-calls and --latency-iterations must be >= 1"
    if not (math.isfinite(args.latency_tolerance) and args.latency_tolerance > 0):
        return f"--latency-tolerance must be a finite number > 0, got {args.latency_tolerance}"
    return check_hands(args.latency_hands)
