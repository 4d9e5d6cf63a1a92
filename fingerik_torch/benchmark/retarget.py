"""The retarget suite: ``Retargeter`` against dex-retargeting on the same URDFs, configs and frames.

Human keypoints come from ``retarget.human.human_motion`` (the human hand model of this project, seeded,
1 mm of noise, no dropped frames: dex-retargeting has no answer for a lost detection), in the operator
frame. For each config (default: bundled vector and DexPilot configs of a 16-joint and a 6/12-joint
hand) the rows are:

* speed, frames per second on one sequence of ``--retarget-frames`` frames: ours online (``step``, one
  frame at a time, the config's filter) and dex-retargeting's ``SeqRetargeting.retarget`` (its
  Pinocchio + NLopt SLSQP, one frame at a time), each the best of ``--max-repeats`` passes over the same
  frames from its reset state, after one untimed pass (first-call set-up, on either side, is not a frame's
  cost); the passes alternate between the two, so that a busy spell of the machine slows both; ours offline
  (``retarget(causal=False)``, the ``--retarget-sequences`` sequences in one call) with the temporal term
  off (independent frames) and at the config's weight (smoothed); the same on CUDA where there is a GPU.
  Speedup = frames/s over dex-retargeting's on the same config.
* quality, on the same sequence, filters off: with the temporal term off in both (``regularization=0``,
  dex's ``normal_delta=0``) each frame's vector cost, evaluated for both answers by dex-retargeting's own
  objective function (so the measure is neither solver's report): the share of frames where ours is at
  most dex's (relative 1e-6), the same against dex's answer clamped into the URDF's limits
  (dex-retargeting widens each by 1e-3 rad, so its raw answer solves a looser problem), and the mean
  cost, for our causal answer and our offline one (against dex's, causal); with the configs' defaults the
  mean vector error |v_robot - s v_human| and the smoothness, mean |q_f+1 - 2 q_f + q_f-1|; for
  DexPilot configs, on a pinching sequence, the mean robot thumb-to-finger gap on the frames where the
  human holds a pinch (measured by this project's FK of either answer).

dex-retargeting is optional (the ``bench`` extra); without it only our rows are measured.
``--retarget-online-only`` measures the online rows alone (ours ``step`` and dex-retargeting's).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..retarget.config import config_names, read_dex_config
from ..retarget.human import human_motion
from ..retarget.objective import DexPilotObjective, VectorObjective
from .common import Suite, attempt, bar, rate, synchronize

__all__ = ["DexRetargeting", "add_arguments", "check_arguments", "run"]

TITLE = "retargeting: Retargeter against dex-retargeting"
DEFAULT_CONFIGS = ("hand16_vector", "inspire_like_vector", "hand16_dexpilot")
ONLINE_BAR, ONLINE_AIM = 10.0, 30.0
OFFLINE_BAR, OFFLINE_AIM = 1000.0, 10000.0
SHARE_BAR = 0.9
ERROR_BAR_M = 5e-4
GAP_BAR_M = 2e-3
NOISE_M = 1e-3
DEX = "dex-retargeting"


@dataclass
class Row:
    config: str
    method: str
    device: str
    frames: int
    frames_per_s: float
    speedup: float | None = None  # over dex-retargeting online, same config


@dataclass
class Quality:
    config: str
    measure: str
    ours: float
    dex: float | None


# dex-retargeting, side by side ---------------------------------------------------------------------
class DexRetargeting:
    """dex-retargeting's ``SeqRetargeting`` built from the same config file and URDF as ``Retargeter``."""

    def __init__(self, name: str, **overrides: Any) -> None:
        import yaml
        from dex_retargeting.retargeting_config import RetargetingConfig

        config = read_dex_config(name)
        with open(config.source, encoding="utf-8") as file:
            section = yaml.safe_load(file)["retargeting"]
        section.update(overrides, urdf_path=str(config.urdf_path))
        self.config = config
        self.retargeting = RetargetingConfig.from_dict(section).build()
        self.optimizer = self.retargeting.optimizer
        self.indices = np.asarray(self.optimizer.target_link_human_indices)

    def reference(self, frame: np.ndarray) -> np.ndarray:
        """dex-retargeting's input for one frame of keypoints ``(21, 3)``, as its examples build it."""
        if self.config.type == "position":
            return frame[self.indices]
        return frame[self.indices[1]] - frame[self.indices[0]]

    def run(self, keypoints: np.ndarray) -> np.ndarray:
        """``(F, n)`` its joints (its own joint order, ``joint_names``) for every frame, from its reset state."""
        self.retargeting.reset()
        if self.retargeting.filter is not None:
            self.retargeting.filter.reset()
        if hasattr(self.optimizer, "projected"):
            self.optimizer.projected[:] = False
        return np.stack([self.retargeting.retarget(self.reference(frame)) for frame in keypoints])

    @property
    def joint_names(self) -> list[str]:
        return list(self.retargeting.joint_names)

    def cost(self, frame: np.ndarray, qpos: np.ndarray) -> float:
        """dex-retargeting's objective (no temporal term) at ``qpos`` (its joint order) for one frame."""
        variables = qpos[self.optimizer.idx_pin2target]
        fixed = np.zeros(len(self.optimizer.idx_pin2fixed))
        objective = self.optimizer.get_objective_function(self.reference(frame), fixed, variables.astype(np.float32))
        return float(objective(variables.astype(np.float64), np.empty(0)))


def theta_from_dex(retargeter: Any, dex: DexRetargeting, qpos: np.ndarray) -> Tensor:
    """Our ``theta`` ``(F, D)`` from dex-retargeting's joints ``(F, n)`` (matched by name)."""
    index = [dex.joint_names.index(name) for name in retargeter.joint_names]
    return torch.as_tensor(qpos[:, index], dtype=torch.float64)


def dex_from_theta(retargeter: Any, dex: DexRetargeting, theta: Tensor) -> np.ndarray:
    """dex-retargeting's joint vector ``(F, n)`` from our ``theta`` (mimic joints by our coupling)."""
    joints = retargeter.model.joints(theta).detach().numpy()
    qpos = np.zeros((len(theta), len(dex.joint_names)))
    for column, name in enumerate(retargeter.full_joint_names):
        qpos[:, dex.joint_names.index(name)] = joints[:, column]
    return qpos


# measures -------------------------------------------------------------------------------------------
def vector_errors(retargeter: Any, keypoints: Tensor, theta: Tensor) -> Tensor:
    """``(F, V)`` |v_robot(theta) - s v_human| in metres of a vector or DexPilot objective."""
    objective = retargeter.objective
    links = retargeter.model(theta.to(retargeter.limits.dtype))  # (F, L, 3) over objective.links
    robot = links[:, objective.task_index] - links[:, objective.origin_index]
    human = objective.scaling.to(links.dtype) * objective.human_vectors(keypoints.to(links.dtype))
    return (robot - human).norm(dim=-1).detach()


def smoothness(theta: Tensor) -> float:
    """Mean |q_f+1 - 2 q_f + q_f-1| over the frames and joints."""
    return float((theta[2:] - 2 * theta[1:-1] + theta[:-2]).abs().mean())


def pinch_gaps(retargeter: Any, theta: Tensor, pinch_finger: Tensor) -> Tensor:
    """The robot's thumb-to-finger distance on the frames where the human pinches a finger the robot has."""
    objective = retargeter.objective
    tips = list(objective.links[1:])  # thumb first
    frames = (pinch_finger > 0) & (pinch_finger < len(tips))
    links = retargeter.model(theta[frames].to(retargeter.limits.dtype))
    finger = pinch_finger[frames]
    thumb = links[:, 1]
    other = links[torch.arange(len(finger)), 1 + finger]
    return (thumb - other).norm(dim=-1).detach()


def _seconds(run: Any, device: torch.device) -> tuple[float, Any]:
    synchronize(device)
    start = time.perf_counter()
    outputs = run()
    synchronize(device)
    return time.perf_counter() - start, outputs


def _best_passes(runs: Sequence[Any], passes: int) -> list[float]:
    """The fewest seconds of each of ``runs`` over ``passes`` rounds, after an untimed call of each: each round
    calls every one once, so that a busy spell of the machine slows them alike."""
    for run in runs:
        run()
    best = [math.inf] * len(runs)
    for _ in range(passes):
        for index, run in enumerate(runs):
            start = time.perf_counter()
            run()
            best[index] = min(best[index], time.perf_counter() - start)
    return best


def _say(args: argparse.Namespace, started: float, text: str) -> None:
    if not args.quiet:
        print(f"[retarget {time.perf_counter() - started:6.1f} s] {text}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace, devices: Sequence[str]) -> Suite:
    from ..retarget import Retargeter

    rows: list[Row] = []
    quality: list[Quality] = []
    skipped: list[dict[str, str]] = []
    started = time.perf_counter()
    frames, sequences = args.retarget_frames, args.retarget_sequences
    sequence = human_motion("mixed", frames, noise=NOISE_M, seed=args.seed)
    keypoints = sequence.keypoints
    batch = torch.stack(
        [human_motion("mixed", frames, noise=NOISE_M, seed=args.seed + k).keypoints for k in range(sequences)]
    )
    pinching = human_motion("pinch", frames, noise=NOISE_M, seed=args.seed)
    for name in args.retarget_configs:
        rt = Retargeter.from_dex_config(name)
        dex = attempt(skipped, f"{DEX} {name}", partial(DexRetargeting, name))

        def online(rt: Any = rt) -> Tensor:
            rt.reset()
            with torch.no_grad():
                return torch.stack([rt.step(frame) for frame in keypoints])

        runs = [online] if dex is None else [lambda dex=dex: dex.run(keypoints.numpy()), online]
        *dex_seconds, seconds = _best_passes(runs, args.max_repeats)
        dex_rate = frames / dex_seconds[0] if dex_seconds else None
        if dex_rate is not None:
            rows.append(Row(name, f"{DEX} online", "cpu", frames, dex_rate))
        rows.append(Row(name, "ours online (step)", "cpu", frames, frames / seconds))
        for device_name in () if args.retarget_online_only else devices:
            device = torch.device(device_name)
            on_device = batch.to(device)
            for weight, label in ((0.0, "independent frames"), (rt.regularization, "smoothed")):
                method = f"ours offline, {sequences} sequences ({label})"
                model = Retargeter.from_dex_config(name, regularization=weight).to(device)

                def offline(model: Any = model, on_device: Tensor = on_device) -> Tensor:
                    with torch.no_grad():
                        return model.retarget(on_device, causal=False).theta

                timed = attempt(skipped, f"{method} on {device_name}", partial(_seconds, offline, device))
                if timed is not None:
                    rows.append(Row(name, method, device_name, sequences * frames, sequences * frames / timed[0]))
        for row in rows:
            if row.config == name and dex_rate is not None and not row.method.startswith(DEX):
                row.speedup = row.frames_per_s / dex_rate
        if not args.retarget_online_only:
            quality += measure_quality(name, rt, dex, sequence, pinching)
        done = [f"{row.method} {rate(row.frames_per_s)}/s" for row in rows if row.config == name]
        _say(args, started, f"{name}: " + ", ".join(done))
    records = [asdict(row) for row in rows] + [asdict(q) for q in quality]
    return Suite("retarget", records, verdicts(rows, quality), markdown(rows, quality), skipped)


def measure_quality(name: str, rt: Any, dex: DexRetargeting | None, sequence: Any, pinching: Any) -> list[Quality]:
    """The quality rows of one config (module docstring)."""
    from ..retarget import Retargeter

    keypoints = sequence.keypoints
    results: list[Quality] = []
    free = Retargeter.from_dex_config(name, regularization=0.0, low_pass_alpha=1.0)
    default = Retargeter.from_dex_config(name, low_pass_alpha=1.0)
    with torch.no_grad():
        ours_free = free.retarget(keypoints).theta
        ours_default = default.retarget(keypoints).theta
    dex_free = dex_default = None
    if dex is not None:
        dex_free = DexRetargeting(name, normal_delta=0.0, low_pass_alpha=1.0)
        dex_default = DexRetargeting(name, low_pass_alpha=1.0)
    if isinstance(rt.objective, VectorObjective) and dex_free is not None:
        dex_qpos = dex_free.run(keypoints.numpy())
        frames = keypoints.numpy()
        theirs = np.array([dex_free.cost(frame, q) for frame, q in zip(frames, dex_qpos, strict=True)])
        # dex-retargeting widens every joint limit by 1e-3 rad: its answer clamped into the URDF's limits is the
        # one that solves the same bounded problem as ours
        lower, upper = free.limits.T
        clamped = dex_from_theta(free, dex_free, theta_from_dex(free, dex_free, dex_qpos).clamp(lower, upper))
        theirs_clamped = np.array([dex_free.cost(frame, q) for frame, q in zip(frames, clamped, strict=True)])
        with torch.no_grad():
            ours_offline = free.retarget(keypoints, causal=False).theta
        for mode, theta in (("", ours_free), ("offline, ", ours_offline)):
            our_qpos = dex_from_theta(free, dex_free, theta)
            ours = np.array([dex_free.cost(frame, q) for frame, q in zip(frames, our_qpos, strict=True)])
            share = float(np.mean(ours <= theirs * (1 + 1e-6) + 1e-12))
            share_clamped = float(np.mean(ours <= theirs_clamped * (1 + 1e-6) + 1e-12))
            results += [
                Quality(name, f"share of frames with cost <= dex's ({mode}regularization 0)", share, None),
                Quality(
                    name,
                    f"share of frames with cost <= dex's clamped into the limits ({mode}regularization 0)",
                    share_clamped,
                    None,
                ),
                Quality(name, f"mean vector cost ({mode}regularization 0)", float(ours.mean()), float(theirs.mean())),
            ]
    if isinstance(rt.objective, (VectorObjective, DexPilotObjective)):
        dex_theta = (
            None if dex_default is None else theta_from_dex(default, dex_default, dex_default.run(keypoints.numpy()))
        )
        error = float(vector_errors(default, keypoints, ours_default).mean())
        dex_error = None if dex_theta is None else float(vector_errors(default, keypoints, dex_theta).mean())
        dex_smoothness = None if dex_theta is None else smoothness(dex_theta)
        results += [
            Quality(name, "mean vector error, m (defaults, filter off)", error, dex_error),
            Quality(name, "smoothness, mean |second difference of q| (rad)", smoothness(ours_default), dex_smoothness),
        ]
    if isinstance(rt.objective, DexPilotObjective):
        with torch.no_grad():
            ours_pinch = default.retarget(pinching.keypoints).theta
        gap = float(pinch_gaps(default, ours_pinch, pinching.pinch_finger).mean())
        dex_gap = None
        if dex_default is not None:
            dex_pinch = theta_from_dex(default, dex_default, dex_default.run(pinching.keypoints.numpy()))
            dex_gap = float(pinch_gaps(default, dex_pinch, pinching.pinch_finger).mean())
        results.append(Quality(name, "DexPilot thumb-finger gap on pinch frames, m", gap, dex_gap))
    return results


def verdicts(rows: list[Row], quality: list[Quality]) -> list[dict[str, str]]:
    """The bars: speed (online and offline on the CPU against dex-retargeting) and quality."""
    bars = []

    def slowest(prefix: str) -> tuple[Row, float] | None:
        """The CPU row of ``prefix`` with the smallest speedup, and that speedup."""
        found = [
            (r, r.speedup) for r in rows if r.device == "cpu" and r.method.startswith(prefix) and r.speedup is not None
        ]
        return min(found, key=lambda pair: pair[1]) if found else None

    for prefix, need, aim in (("ours online", ONLINE_BAR, ONLINE_AIM), ("ours offline", OFFLINE_BAR, OFFLINE_AIM)):
        if not any(r.method.startswith(prefix) for r in rows):  # not measured (--retarget-online-only)
            continue
        found = slowest(prefix)
        names = [f"{prefix} >= {need:g}x {DEX}'s frames/s (CPU)", f"aim: {prefix} >= {aim:g}x"]
        if found is None:
            bars += [bar(label, f"no {DEX} rows", None) for label in names]
            continue
        row, speedup = found
        value = f"min {speedup:.1f}x ({row.config}, {row.method})"
        bars += [bar(names[0], value, speedup >= need), bar(names[1], value, speedup >= aim)]
    for q in quality:
        if q.measure.startswith("share"):
            what = q.measure.removeprefix("share of frames with ")
            bars.append(bar(f"{q.config}: {what} on >= 90% of frames", f"{q.ours:.0%}", q.ours >= SHARE_BAR))
        elif q.measure.startswith("mean vector cost") and q.dex is not None:
            what = q.measure.removeprefix("mean vector cost ")
            label = f"{q.config}: mean cost lower than dex's {what}"
            bars.append(bar(label, f"{q.ours:.4g} vs {q.dex:.4g}", q.ours < q.dex))
        elif q.measure.startswith("mean vector error") and q.dex is not None:
            value = f"{q.ours * 1e3:.2f} mm vs {q.dex * 1e3:.2f} mm"
            bars.append(
                bar(f"{q.config}: mean vector error within 0.5 mm of dex's", value, q.ours <= q.dex + ERROR_BAR_M)
            )
        elif q.measure.startswith("smoothness") and q.dex is not None:
            bars.append(
                bar(f"{q.config}: smoother than dex's (filter off)", f"{q.ours:.3g} vs {q.dex:.3g}", q.ours < q.dex)
            )
        elif q.measure.startswith("DexPilot") and q.dex is not None:
            value = f"{q.ours * 1e3:.2f} mm vs {q.dex * 1e3:.2f} mm"
            bars.append(bar(f"{q.config}: pinch gap within 2 mm of dex's", value, abs(q.ours - q.dex) <= GAP_BAR_M))
    return bars


def markdown(rows: list[Row], quality: list[Quality]) -> str:
    lines = [
        "Frames per second (wall clock, one run); speedup = over dex-retargeting online on the same config.",
        "",
        "| config | method | device | frames | frames/s | speedup |",
        "|---|---|---|---:|---:|---:|",
    ]
    for row in rows:
        speedup = "-" if row.speedup is None else f"{row.speedup:,.1f}x"
        cells = (row.config, row.method, row.device, f"{row.frames:,}", rate(row.frames_per_s), speedup)
        lines.append("| " + " | ".join(cells) + " |")
    if quality:
        lines += ["", "| config | measure | ours | dex-retargeting |", "|---|---|---:|---:|"]
    for q in quality:
        lines.append(f"| {q.config} | {q.measure} | {q.ours:.4g} | {'-' if q.dex is None else f'{q.dex:.4g}'} |")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("retarget suite")
    group.add_argument(
        "--retarget-configs", nargs="+", default=list(DEFAULT_CONFIGS), help="bundled configs (default: %(default)s)"
    )
    group.add_argument("--retarget-frames", type=int, default=120, help="frames per sequence (default 120)")
    group.add_argument(
        "--retarget-sequences", type=int, default=16, help="sequences of the offline rows, in one call (default 16)"
    )
    group.add_argument(
        "--retarget-online-only",
        action="store_true",
        help="only the online speed rows (ours step and dex-retargeting's), no offline or quality rows",
    )


def check_arguments(args: argparse.Namespace) -> str | None:
    """The problem with the retarget suite's arguments, or None."""
    if args.retarget_frames < 8 or args.retarget_sequences < 1:
        return "--retarget-frames must be >= 8 and --retarget-sequences >= 1"
    unknown = sorted(set(args.retarget_configs) - set(config_names()))
    if unknown:
        return f"--retarget-configs: unknown {unknown}; the bundled configs are {config_names()}"
    return None
