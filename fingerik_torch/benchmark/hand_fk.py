"""The hand FK suite: whole-hand forward kinematics of ``KinematicTree`` against pytorch-kinematics.

Rows, for each hand (default: the bundled 6-independent/12-joint ``coupled_hand`` and the 16-joint
``hand16``), dtype (float32, float64) and N: ``KinematicTree`` tips (``model(q)``: all fingertips from the
independent joints, coupling included); pytorch-kinematics' FK of the same URDF (its chain parsed once)
for the same joint values, q_full = A q + b applied by hand (it ignores ``<mimic>``), asked for the tip
frames only (``frame_indices``), in chunks of ``--hand-fk-pk-chunk`` poses (one call at N = 1e6 needs
about 14 GB); and, for information, ``KinematicTree`` Jacobian (``(N, T, 3, D)``, up to
``--hand-fk-max-n-jacobian``; pytorch-kinematics has no whole-tree Jacobian). The same seeded joint
values (uniform within the limits) serve every row.

Columns: poses/s (best of a few repeats, wall clock), the speedup over pytorch-kinematics at the same
hand, dtype, device and N, and the largest distance between the two tips in metres (a check that both
compute the same thing; pytorch-kinematics rounds the file's origins to float32).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial

import torch
from torch import Tensor

from ..models import model_path
from ..tree.tree import KinematicTree
from ..urdf import load_hand, preset_names
from .common import Suite, attempt, bar, coupling_of, joints_within_limits, rate, time_call

TITLE = "whole-hand forward kinematics: KinematicTree against pytorch-kinematics"
DEFAULT_SIZES = (1_000, 10_000, 100_000, 1_000_000)
DEFAULT_HANDS = ("coupled_hand", "hand16")
SPEEDUP_BAR = 10.0
SPEEDUP_AIM = 30.0
OURS, BASELINE, JACOBIAN = "KinematicTree tips", "pytorch-kinematics FK (coupled)", "KinematicTree jacobian"


@dataclass
class Row:
    hand: str
    method: str
    device: str
    dtype: str
    n: int
    poses_per_s: float
    seconds: float
    speedup: float | None = None  # ours over the baseline, same hand, dtype, device and N
    max_tip_difference_m: float | None = None


def pytorch_kinematics_tips(hand: str, tree: KinematicTree, dtype: torch.dtype, device: torch.device, chunk: int):
    """A function q ``(N, D)`` -> tips ``(N, T, 3)`` by pytorch-kinematics' FK, the coupling applied by hand."""
    import pytorch_kinematics as pk

    chain = pk.build_chain_from_urdf(model_path(f"{hand}.urdf").read_bytes()).to(dtype=dtype, device=device)
    order = [tree.full_joint_names.index(name) for name in chain.get_joint_parameter_names()]
    tips = chain.get_frame_indices(*tree.tip_names)
    file_rows = [value[order].to(dtype) for value in coupling_of(tree)]  # q_full = A q + b in the chain's order

    def run(q: Tensor) -> Tensor:
        parts = []
        for block in q.split(chunk):
            frames = chain.forward_kinematics(block @ file_rows[0].T + file_rows[1], frame_indices=tips)
            parts.append(torch.stack([frames[name].get_matrix()[:, :3, 3] for name in tree.tip_names], dim=1))
        return torch.cat(parts)

    return run


def measure(
    hand: str, method: str, run: Callable[[Tensor], Tensor], q: Tensor, args: argparse.Namespace
) -> tuple[Row, Tensor]:
    seconds, outputs = time_call(lambda: run(q), q.device, args.min_seconds, args.max_repeats)
    dtype = str(q.dtype).removeprefix("torch.")
    return Row(hand, method, str(q.device), dtype, len(q), len(q) / seconds, seconds), outputs


def run(args: argparse.Namespace, devices: Sequence[str]) -> Suite:
    sizes = sorted(set(args.hand_fk_n))
    rows: list[Row] = []
    skipped: list[dict[str, str]] = []
    started = time.perf_counter()
    for device_name in devices:
        device = torch.device(device_name)
        for hand in args.hand_fk_hands:
            tree = load_hand(hand).to(device)
            all_q = joints_within_limits(tree, sizes[-1], args.seed).to(device)
            for dtype in (torch.float32, torch.float64):
                label = f"{hand} {device_name} {str(dtype).removeprefix('torch.')}"
                baseline = partial(pytorch_kinematics_tips, hand, tree, dtype, device, args.hand_fk_pk_chunk)
                candidates = {OURS: tree, BASELINE: attempt(skipped, f"{BASELINE} {label}", baseline)}
                candidates[JACOBIAN] = tree.jacobian
                methods = {  # first-call costs paid, and a method that cannot run at all left out
                    name: method
                    for name, method in candidates.items()
                    if method is not None
                    and attempt(skipped, f"{name} {label}", partial(method, all_q[:2].to(dtype))) is not None
                }
                for n in sizes:
                    measured = _measure_all(hand, label, methods, all_q[:n].to(dtype), args, skipped)
                    rows += measured
                    if not args.quiet:
                        print(
                            f"[hand-fk {time.perf_counter() - started:6.1f} s] {label} N={n:,}: "
                            + ", ".join(f"{row.method} {rate(row.poses_per_s)} poses/s" for row in measured),
                            file=sys.stderr,
                            flush=True,
                        )
    return Suite("hand_fk", [asdict(row) for row in rows], verdicts(rows), markdown(rows), skipped)


def _measure_all(
    hand: str,
    label: str,
    methods: dict[str, Callable[[Tensor], Tensor]],
    q: Tensor,
    args: argparse.Namespace,
    skipped: list[dict[str, str]],
) -> list[Row]:
    """The rows of every method at one N (a failing one skipped), ours with its speedup and tip difference."""
    measured = {}
    for name, method in methods.items():
        if name != JACOBIAN or len(q) <= args.hand_fk_max_n_jacobian:
            found = attempt(skipped, f"{name} {label} N={len(q):,}", partial(measure, hand, name, method, q, args))
            if found is not None:
                measured[name] = found
    if OURS in measured and BASELINE in measured:
        (ours, tips), (theirs, their_tips) = measured[OURS], measured[BASELINE]
        ours.speedup = ours.poses_per_s / theirs.poses_per_s
        ours.max_tip_difference_m = float(torch.linalg.vector_norm(tips.double() - their_tips.double(), dim=-1).max())
    return [row for row, _ in measured.values()]


def verdicts(rows: list[Row]) -> list[dict[str, str]]:
    """The bars: the smallest speedup over pytorch-kinematics on the CPU, against 10x (required) and 30x (aim)."""
    speedups = [(row.speedup, row) for row in rows if row.speedup is not None and row.device == "cpu"]
    names = [f"hand FK >= {SPEEDUP_BAR:g}x pytorch-kinematics (every hand, dtype, N)", f"aim: >= {SPEEDUP_AIM:g}x"]
    if not speedups:
        return [bar(name, "no CPU rows", None) for name in names]
    speedup, slowest = min(speedups, key=lambda pair: pair[0])
    value = f"min {speedup:.1f}x ({slowest.hand} {slowest.dtype} N={slowest.n:,})"
    return [bar(names[0], value, speedup >= SPEEDUP_BAR), bar(names[1], value, speedup >= SPEEDUP_AIM)]


def markdown(rows: list[Row]) -> str:
    lines = [
        "Tips of every finger from the independent joints, the coupling included; speedup = KinematicTree "
        "tips over pytorch-kinematics FK at the same hand, dtype, device and N.",
        "",
        "| hand | method | device | dtype | N | poses/s | speedup | max tip difference |",
        "|---|---|---|---|---:|---:|---:|---:|",
    ]
    for row in rows:
        speedup = "-" if row.speedup is None else f"{row.speedup:.1f}x"
        difference = "-" if row.max_tip_difference_m is None else f"{row.max_tip_difference_m:.1e} m"
        lines.append(
            f"| {row.hand} | {row.method} | {row.device} | {row.dtype} | {row.n:,} | {rate(row.poses_per_s)} "
            f"| {speedup} | {difference} |"
        )
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("hand FK suite")
    group.add_argument(
        "--hand-fk-n", type=int, nargs="+", default=list(DEFAULT_SIZES), help="batch sizes N (default: 1e3..1e6)"
    )
    group.add_argument(
        "--hand-fk-hands", nargs="+", default=list(DEFAULT_HANDS), help="bundled hands (default: coupled_hand hand16)"
    )
    group.add_argument(
        "--hand-fk-pk-chunk", type=int, default=100_000, help="poses per pytorch-kinematics call (memory)"
    )
    group.add_argument(
        "--hand-fk-max-n-jacobian", type=int, default=100_000, help="largest N of the Jacobian rows (memory)"
    )


def check_arguments(args: argparse.Namespace) -> str | None:
    """The problem with the hand FK suite's arguments, or None."""
    if min(args.hand_fk_n) < 1 or args.hand_fk_pk_chunk < 1:
        return "--hand-fk-n and --hand-fk-pk-chunk must be >= 1"
    unknown = sorted(set(args.hand_fk_hands) - set(preset_names()))
    if unknown:
        return f"--hand-fk-hands: unknown {unknown}; the bundled models are {preset_names()}"
    return None
