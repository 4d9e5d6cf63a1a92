"""The learner suite: the per-update cost of the paper's online learner against a plain eager PyTorch loop.

One update of B paper networks (2-5-3-2, float64) is a forward pass, the fingertip errors, the
acceptance test max(|e1|, |e2|) < tolerance, the gradient of J and a weight step. Rows, for each
device and B (default 1, 64 and 1024), all in one run and single-threaded (``--learner-threads``):

- ``solve_online (fused)``: ``solve_online`` itself, its default update (the hand-derived gradients of
  eqs 15-22 and the adaptive rate of eqs 27-33 in batched ops, no autograd), timed over a whole call
  on one target per network that it cannot accept (tolerance 1e-12 m), so every iteration updates;
  the call's set-up is included.
- ``solve_online (autograd)``: the same call with ``update="autograd"`` (``loss.backward()`` and
  ``AdaptiveLR.step``), the reference path.
- ``plain eager (autograd + SGD)``: the loop a user would write, here in the benchmark: the same B
  networks as one batched ``PaperMLP``, the FK kernel, the acceptance test, ``loss.backward()`` and a
  per-network SGD step ``p -= lr_b * p.grad``, nothing clever.

Columns: microseconds per update of all B networks (best of a few repeats, wall clock) and the
speedup of each row over the plain eager loop at the same B and device.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial

import torch

from ..finger import CoupledFinger
from ..kinematics import fingertip
from ..learn.mlp import PaperMLP
from ..learn.online import solve_online
from ..learn.trajectory import paper_trajectory
from .common import Suite, attempt, bar, time_call

TITLE = "the paper's learner: one update of B networks, solve_online against a plain eager loop"
DEFAULT_NETWORKS = (1, 64, 1024)
FUSED, AUTOGRAD, EAGER = "solve_online (fused)", "solve_online (autograd)", "plain eager (autograd + SGD)"
BAR_NETWORKS = 64
SPEEDUP_BAR, SPEEDUP_AIM = 1.0, 3.0
UNREACHED = 1e-12  # metres: a tolerance no network meets in a few hundred updates, so each iteration updates
TOLERANCE = 5e-4  # the plain loop's acceptance test, the paper's 0.5 mm


@dataclass
class Row:
    method: str
    device: str
    networks: int
    updates: int
    us_per_update: float
    us_per_network_update: float
    speedup: float | None = None  # the plain eager loop's time over this row's, same B and device


def online_run(networks: int, updates: int, update: str, device: torch.device) -> Callable[[], object]:
    """One ``solve_online`` call of ``updates`` updates on every network (one target each)."""
    finger = CoupledFinger("index").to(device)
    targets = paper_trajectory("index", 1, device=device)[:, None].expand(1, networks, 2).contiguous()
    net = PaperMLP.from_seeds(range(networks), device=device)

    def run() -> object:
        return solve_online(
            finger, targets, net, tolerance=UNREACHED, max_iterations=updates, trace=False, update=update
        )

    return run


def eager_run(networks: int, updates: int, device: torch.device) -> Callable[[], object]:
    """The plain loop: autograd through the batched network and the FK kernel, a per-network SGD step."""
    finger = CoupledFinger("index").to(device)
    desired = paper_trajectory("index", 1, device=device).expand(networks, 2)
    net = PaperMLP.from_seeds(range(networks), device=device)
    params = list(net.parameters())
    lr = torch.full((networks, 1, 1), 0.3, dtype=torch.float64, device=device)  # one rate per network

    def run() -> object:
        for _ in range(updates):
            errors = desired - fingertip(net(desired), finger.lengths, finger.coupling)
            done = errors.abs().amax(-1) < TOLERANCE  # the acceptance test, kept on the device
            loss = 0.5 * errors.square().sum()
            gradients = torch.autograd.grad(loss, params)
            with torch.no_grad():
                for p, gradient in zip(params, gradients, strict=True):
                    p.sub_(lr * gradient)
        return done

    return run


def run(args: argparse.Namespace, devices: Sequence[str]) -> Suite:
    threads = torch.get_num_threads()
    torch.set_num_threads(args.learner_threads)
    rows: list[Row] = []
    skipped: list[dict[str, str]] = []
    started = time.perf_counter()
    try:
        for device_name in devices:
            device = torch.device(device_name)
            for networks in sorted(set(args.learner_networks)):
                updates = args.learner_updates
                methods = (
                    (EAGER, eager_run(networks, updates, device), updates),
                    (FUSED, online_run(networks, updates, "fused", device), updates + 1),  # + the accepting pass
                    (AUTOGRAD, online_run(networks, updates, "autograd", device), updates + 1),
                )
                measured = []
                for name, method, passes in methods:
                    timed = attempt(skipped, f"{name} {device_name} B={networks}", partial(_time, method, device, args))
                    if timed is not None:
                        per_update = 1e6 * timed / passes
                        measured.append(Row(name, device_name, networks, updates, per_update, per_update / networks))
                eager = [row for row in measured if row.method == EAGER]
                for row in measured:
                    row.speedup = eager[0].us_per_update / row.us_per_update if eager else None
                rows += measured
                if not args.quiet:
                    print(
                        f"[learner {time.perf_counter() - started:6.1f} s] {device_name} B={networks}: "
                        + ", ".join(f"{row.method} {row.us_per_update:.0f} us" for row in measured),
                        file=sys.stderr,
                        flush=True,
                    )
    finally:
        torch.set_num_threads(threads)
    table = markdown(rows, args.learner_threads)
    return Suite("learner", [asdict(row) for row in rows], verdicts(rows), table, skipped)


def _time(method: Callable[[], object], device: torch.device, args: argparse.Namespace) -> float:
    """Best seconds of ``method()`` after one untimed call (first-call costs)."""
    method()
    return time_call(method, device, args.min_seconds, args.max_repeats)[0]


def verdicts(rows: list[Row]) -> list[dict[str, str]]:
    """The bars at B = 64 on the CPU: the fused update no slower than the plain loop (required), 3x (aim)."""
    names = [
        f"fused update <= plain eager loop at B = {BAR_NETWORKS} (CPU)",
        f"aim: fused update >= {SPEEDUP_AIM:g}x the plain eager loop at B = {BAR_NETWORKS} (CPU)",
    ]
    found = [row for row in rows if row.method == FUSED and row.device == "cpu" and row.networks == BAR_NETWORKS]
    if not found or found[0].speedup is None:
        return [bar(name, f"no CPU rows of both at B = {BAR_NETWORKS}", None) for name in names]
    speedup = found[0].speedup
    value = f"{speedup:.2f}x ({found[0].us_per_update:.0f} us per update)"
    return [bar(names[0], value, speedup >= SPEEDUP_BAR), bar(names[1], value, speedup >= SPEEDUP_AIM)]


def markdown(rows: list[Row], threads: int) -> str:
    lines = [
        f"float64, {threads} thread(s); one update of all B networks (forward, errors, acceptance test, gradient, "
        "step); speedup = the plain eager loop's time over the row's, same B and device.",
        "",
        "| method | device | B | microseconds per update | per network | speedup over plain eager |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row.method} | {row.device} | {row.networks:,} | {row.us_per_update:.0f} "
            f"| {row.us_per_network_update:.2f} | {'-' if row.speedup is None else f'{row.speedup:.2f}x'} |"
        )
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("learner suite")
    group.add_argument(
        "--learner-networks", type=int, nargs="+", default=list(DEFAULT_NETWORKS), help="B (default: 1 64 1024)"
    )
    group.add_argument("--learner-updates", type=int, default=300, help="updates per timed run (default: 300)")
    group.add_argument("--learner-threads", type=int, default=1, help="torch CPU threads while measuring (default: 1)")


def check_arguments(args: argparse.Namespace) -> str | None:
    """The problem with the learner suite's arguments, or None."""
    if min(args.learner_networks) < 1 or args.learner_updates < 1 or args.learner_threads < 1:
        return "--learner-networks, --learner-updates and --learner-threads must be >= 1"
    return None
