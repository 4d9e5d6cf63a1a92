"""Measurement and reporting shared by the benchmark suites: timing, peak memory, the machine, verdicts."""

from __future__ import annotations

import importlib.metadata
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import torch

from ..tree.protocol import KinematicModel
from ..tree.tree import KinematicTree
from ..urdf import model_file

Result = TypeVar("Result")

HANDS = (
    "coupled_hand",
    "hand16",
    "inspire_like",
    "ability_like",
    "svh_like",
    "allegro_like",
    "leap_like",
    "shadow_like",
)
"""Every bundled hand: the two test hands and the six of the structures of published robot hands."""

__all__ = [
    "HANDS",
    "Suite",
    "attempt",
    "bar",
    "check_hands",
    "coupling_of",
    "finite",
    "joints_within_limits",
    "machine",
    "peak_memory_above_outputs",
    "rate",
    "synchronize",
    "time_call",
]


@dataclass
class Suite:
    """What one suite measured: JSON-ready rows, its pass/fail bars, the methods it skipped, a markdown table."""

    name: str
    rows: list[dict[str, Any]]
    bars: list[dict[str, str]]
    table: str
    skipped: list[dict[str, str]] = field(default_factory=list)


def bar(name: str, value: str, passed: bool | None) -> dict[str, str]:
    """One performance bar with its measured value and a PASS / FAIL / NOT MEASURED verdict."""
    return {"bar": name, "value": value, "verdict": {True: "PASS", False: "FAIL", None: "NOT MEASURED"}[passed]}


def attempt(skipped: list[dict[str, str]], label: str, call: Callable[[], Result]) -> Result | None:
    """``call()``, or None with ``label`` and the error appended to ``skipped`` (and said on stderr): a
    method that fails on one row (a baseline's singular step, a missing package) must not sink the run."""
    try:
        return call()
    except Exception as error:
        skipped.append({"method": label, "error": f"{type(error).__name__}: {error}"})
        print(f"benchmark: skipping {label}: {skipped[-1]['error']}", file=sys.stderr, flush=True)
        return None


def check_hands(hands: list[str]) -> str | None:
    """The problem with the first of ``hands`` (bundled names or URDF paths) that is not a model file, or None."""
    for hand in hands:
        try:
            model_file(hand)
        except ValueError as error:
            return str(error)
    return None


def coupling_of(model: KinematicTree) -> tuple[torch.Tensor, torch.Tensor]:
    """(A ``(n, D)``, b ``(n,)``) float64 of q_full = A q + b, the rows in the order of ``model.full_joint_names``
    (read from ``model.joints``, which is affine): how a tool that ignores ``<mimic>`` sets every joint."""
    with torch.no_grad():
        eye = torch.eye(model.dof, dtype=torch.float64, device=model.device)
        bias = model.joints(torch.zeros(model.dof, dtype=torch.float64, device=model.device))
        return (model.joints(eye) - bias).T, bias


def joints_within_limits(model: KinematicModel, n: int, seed: int, margin: float = 0.0) -> torch.Tensor:
    """``(n, D)`` float64 CPU joint values uniform inside the model's limits, ``margin`` of each range away
    from them (joints without limits within +-pi), from a generator seeded with ``seed``."""
    lower, upper = model.limits.detach().double().cpu().clamp(-math.pi, math.pi).unbind(-1)
    uniform = torch.rand(n, model.dof, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return lower + (margin + (1.0 - 2.0 * margin) * uniform) * (upper - lower)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(run: Callable[[], Any], device: torch.device, min_seconds: float, max_repeats: int) -> tuple[float, Any]:
    """(best seconds, last outputs) of ``run()``, repeated until ``min_seconds`` are spent or ``max_repeats`` runs."""
    best, spent, repeats, outputs = math.inf, 0.0, 0, None
    while repeats < max_repeats and (repeats == 0 or spent < min_seconds):
        outputs = None
        synchronize(device)
        start = time.perf_counter()
        outputs = run()
        synchronize(device)
        elapsed = time.perf_counter() - start
        best, spent, repeats = min(best, elapsed), spent + elapsed, repeats + 1
    return best, outputs


def peak_memory_above_outputs(run: Callable[[], Any], device: torch.device) -> float | None:
    """Bytes allocated at the peak of one ``run()``, less those still held by its outputs at the end."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        outputs = run()
        torch.cuda.synchronize(device)
        peak = torch.cuda.max_memory_allocated(device) - base
        held = torch.cuda.memory_allocated(device) - base
        del outputs
        return float(peak - held)
    from torch.profiler import ProfilerActivity, profile

    # The profiler sees the calling thread only, and solve_exact hands chunks to worker threads when
    # torch has several: measure single-threaded (T threads hold T chunks, a constant, not per target).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as profiler:
            outputs = run()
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


def machine() -> dict[str, Any]:
    """The CPU, GPU, thread count, load and package versions of this run."""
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


def rate(value: float) -> str:
    """``7.57 M``, ``14.9 k`` or ``850``: a rate for the tables."""
    return f"{value / 1e6:.2f} M" if value >= 1e6 else f"{value / 1e3:.1f} k" if value >= 1e3 else f"{value:.0f}"


def finite(value: Any) -> Any:
    """JSON-safe copy: non-finite floats become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [finite(item) for item in value]
    return value
