"""The figures of Sec. 4 (Figs 4-11), the workspace of Sec. 7.2 and the study's box plot, drawn with matplotlib.

Every function returns a bare ``matplotlib.figure.Figure`` (no pyplot, no global backend: it renders
with Agg); ``io.save_figure`` writes it atomically.
Lengths are drawn in millimetres and angles in degrees; a circle marks each iteration at which a
target was accepted (the paper's "moment of each circle").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Annulus, Circle
from matplotlib.ticker import FuncFormatter, MaxNLocator

from ..kinematics import fingertip
from .record import FingerRun

__all__ = [
    "PAPER_FIGURES",
    "trajectory_figure",
    "error_figure",
    "joint_figure",
    "learning_rate_figure",
    "workspace_figure",
    "study_figure",
]

# The paper's figure numbers: (trajectories, errors, joints, learning rate) per finger.
PAPER_FIGURES = {"index": (4, 5, 6, 7), "middle": (8, 9, 10, 11)}
MM, DEG = 1e3, 180.0 / np.pi
_MARKER: dict[str, Any] = {
    "marker": "o", "facecolors": "none", "edgecolors": "k", "s": 28, "zorder": 3, "label": "accepted"
}  # fmt: skip
_SIZE = (7.0, 5.0)


def _figure_number(run: FingerRun, panel: int) -> str:
    numbers = PAPER_FIGURES.get(run.name)
    return f"Fig. {numbers[panel]}" if numbers else "Figs 4-11"


def _accepted(run: FingerRun) -> np.ndarray:
    return run.accepted_at[run.accepted_at >= 0]


def _iterations(run: FingerRun) -> np.ndarray:
    return np.arange(len(run.desired))


def _finish(figure: Figure, title: str, seed: int) -> Figure:
    figure.suptitle(f"{title} (seed {seed})", fontsize=11)
    figure.tight_layout()
    return figure


def trajectory_figure(run: FingerRun) -> Figure:
    """Figs 4 and 8: desired and actual x and y fingertip trajectories per iteration."""
    figure = Figure(figsize=_SIZE)
    steps, accepted = _iterations(run), _accepted(run)
    for axis_index, (axis, coordinate) in enumerate(zip(figure.subplots(2, 1, sharex=True), "xy", strict=True)):
        axis.plot(steps, run.desired[:, axis_index] * MM, "--", color="tab:blue", label=f"desired ${coordinate}_f^d$")
        axis.plot(steps, run.actual[:, axis_index] * MM, color="tab:red", lw=1.0, label=f"actual ${coordinate}_f^a$")
        axis.scatter(accepted, run.actual[accepted, axis_index] * MM, **_MARKER)
        axis.set_ylabel(f"{coordinate} (mm)")
        axis.legend(loc="best", fontsize=8)
        axis.grid(alpha=0.3)
    axis.set_xlabel("iteration")
    title = f"{_figure_number(run, 0)} equivalent: fingertip trajectories of the {run.name} finger"
    return _finish(figure, title, run.seed)


def error_figure(run: FingerRun, tolerance: float = 5e-4) -> Figure:
    """Figs 5 and 9: the errors e1 (x) and e2 (y) per iteration with the acceptance band."""
    figure = Figure(figsize=_SIZE)
    steps, accepted = _iterations(run), _accepted(run)
    linear = 2 * tolerance * MM  # the symlog axis is linear inside +-linear mm, logarithmic beyond
    band = f"accepted: max(|e1|, |e2|) < {tolerance * MM:g} mm"
    for axis_index, axis in enumerate(figure.subplots(2, 1, sharex=True)):
        axis.axhspan(-tolerance * MM, tolerance * MM, color="tab:green", alpha=0.25, label=band)
        axis.plot(steps, run.trace_errors[:, axis_index] * MM, color="tab:red", lw=1.0, label=f"$e_{axis_index + 1}$")
        axis.scatter(accepted, run.trace_errors[accepted, axis_index] * MM, **_MARKER)
        axis.set_yscale("symlog", linthresh=linear)
        axis.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
        axis.set_ylabel(f"$e_{axis_index + 1}$ (mm)\nsymlog, linear in ±{linear:g} mm", fontsize=9)
        axis.legend(loc="upper right", fontsize=8)
        axis.grid(alpha=0.3)
    axis.set_xlabel("iteration")
    return _finish(figure, f"{_figure_number(run, 1)} equivalent: fingertip errors of the {run.name} finger", run.seed)


def joint_figure(run: FingerRun) -> Figure:
    """Figs 6 and 10: theta1, theta2, theta3 per iteration; the circles mark the accepted solutions."""
    figure = Figure(figsize=_SIZE)
    axis = figure.subplots()
    steps, accepted = _iterations(run), _accepted(run)
    for joint, color in zip(range(3), ("tab:blue", "tab:orange", "tab:green"), strict=True):
        axis.plot(steps, run.trace_joints[:, joint] * DEG, color=color, lw=1.0, label=f"$\\theta_{joint + 1}$")
        axis.scatter(accepted, run.trace_joints[accepted, joint] * DEG, **{**_MARKER, "label": None})
    axis.scatter([], [], **_MARKER)
    axis.set_xlabel("iteration")
    axis.set_ylabel("joint angle (deg)")
    axis.legend(loc="best", fontsize=8)
    axis.grid(alpha=0.3)
    return _finish(figure, f"{_figure_number(run, 2)} equivalent: joint angles of the {run.name} finger", run.seed)


def learning_rate_figure(run: FingerRun) -> Figure:
    """Figs 7 and 11: the learning rate of each iteration's update."""
    figure = Figure(figsize=(_SIZE[0], 3.5))
    axis = figure.subplots()
    steps, accepted = _iterations(run), _accepted(run)
    axis.plot(steps, run.learning_rate, color="tab:purple", lw=1.0, label="$\\eta(t)$")
    axis.scatter(accepted, run.learning_rate[accepted], **_MARKER)
    if np.all(run.learning_rate > 0) and run.learning_rate.max() > 10 * run.learning_rate.min():
        axis.set_yscale("log")
    axis.set_xlabel("iteration")
    axis.set_ylabel("learning rate η")
    axis.legend(loc="best", fontsize=8)
    axis.grid(alpha=0.3)
    return _finish(figure, f"{_figure_number(run, 3)} equivalent: learning rate of the {run.name} finger", run.seed)


def _chain_points(run: FingerRun, theta: Sequence[float]) -> np.ndarray:
    """``(4, 2)`` MCP, PIP, DIP and tip positions at (theta1, theta2), from the FK kernel with links cut off."""
    lengths = torch.tensor(run.lengths, dtype=torch.float64)
    cuts = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 1]], dtype=torch.float64)  # links kept
    angles = torch.tensor(theta, dtype=torch.float64).expand(4, 2)
    return fingertip(angles, lengths * cuts, torch.tensor(run.coupling, dtype=torch.float64)).numpy()


def _draw_workspace(axis: Axes, run: FingerRun, inset: bool) -> None:
    r_min, r_max = (r * MM for r in run.reach)
    axis.add_patch(Annulus((0, 0), r_max, r_max - r_min, color="tab:blue", alpha=0.12, label="reachable annulus"))
    for radius in (r_min, r_max):
        axis.add_patch(Circle((0, 0), radius, fill=False, ls=":", color="tab:blue"))
    # (theta2, label, style): the folded ones drawn on top of each other, 1-2 deg apart
    postures: tuple[tuple[float, str, dict[str, Any]], ...] = (
        (0.0, "stretched, $\\theta_2 = 0$", {"color": "tab:gray", "lw": 2}),
        (run.theta2_max, f"$\\theta_{{2,max}}$ = {run.theta2_max * DEG:.2f}° (paper)", {"color": "orange", "lw": 4}),
        (run.theta2_singular, f"$\\theta_2^*$ = {run.theta2_singular * DEG:.2f}° (det J = 0)", {"color": "k", "lw": 1}),
    )
    for theta2, label, style in postures:
        points = _chain_points(run, (np.pi / 2 - 0.5 * theta2, theta2)) * MM
        axis.plot(points[:, 0], points[:, 1], "-o", ms=3, label=label, **style)
    if inset:
        return
    axis.plot(*(run.targets.T * MM), "x", color="tab:green", ms=5, label="targets (eq. 26)")
    axis.scatter(*((run.targets - run.errors).T * MM), **{**_MARKER, "label": "accepted tips"})


def workspace_figure(runs: Sequence[FingerRun]) -> Figure:
    """Sec. 7.2: the reachable annulus, the finger drawn at theta2,max and theta2*, the targets and accepted tips.

    An inset zooms on the MCP joint, where the folded postures end: the tip at theta2* lies on the inner
    circle r_min, the tip at the paper's theta2,max just off it.
    """
    figure = Figure(figsize=(5.2 * len(runs), 5.2))
    axes = np.atleast_1d(figure.subplots(1, len(runs)))
    for axis, run in zip(axes, runs, strict=True):
        r_min, r_max = (r * MM for r in run.reach)
        _draw_workspace(axis, run, inset=False)
        axis.set_aspect("equal")
        axis.set(xlim=(-1.1 * r_max, 1.1 * r_max), ylim=(-1.1 * r_max, 1.1 * r_max), xlabel="x (mm)", ylabel="y (mm)")
        axis.set_title(f"{run.name}: reach r in [{r_min:.2f}, {r_max:.1f}] mm", fontsize=10)
        axis.legend(loc="lower left", fontsize=7)
        axis.grid(alpha=0.3)
        zoom = axis.inset_axes((0.62, 0.02, 0.36, 0.36))
        _draw_workspace(zoom, run, inset=True)
        zoom.set_aspect("equal")
        zoom.set(xlim=(-2.5 * r_min, 2.5 * r_min), ylim=(-2.5 * r_min, 2.5 * r_min))
        zoom.tick_params(labelsize=6, direction="in", pad=-12)  # labels inside: no grid line of the axis crosses them
        for ticks in (zoom.xaxis, zoom.yaxis):
            ticks.set_major_locator(MaxNLocator(nbins=4, prune="lower"))  # no two labels in the corner
        zoom.set_zorder(3)
        axis.indicate_inset_zoom(zoom, edgecolor="0.4")
    figure.suptitle("Sec. 7.2 (Fig. 12) equivalent: workspace, $\\theta_{2,max}$ and $\\theta_2^*$", fontsize=11)
    figure.tight_layout()
    return figure


def study_figure(iterations: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], title: str, cap: int) -> Figure:
    """Box plots of iterations to converge, one panel per measure, one box per method.

    Args:
        iterations: ``{panel title: {method: (iterations spent over seeds, converged over seeds)}}``. A run
            that did not converge is drawn at the iterations it spent (a lower bound; the first target's
            are the cap, a dashed line) and counted in the method's label.
        cap: the iteration cap per target.
    """
    columns = min(3, len(iterations))
    rows = -(-len(iterations) // columns)
    figure = Figure(figsize=(4.2 * columns, 4.8 * rows))
    axes = np.atleast_1d(figure.subplots(rows, columns)).ravel()
    for axis, (panel, methods) in zip(axes, iterations.items(), strict=False):
        labels = [
            name if converged.all() else f"{name}\n({int(converged.sum())}/{converged.size} conv.)"
            for name, (_, converged) in methods.items()
        ]
        spent = [np.maximum(np.asarray(values, dtype=float), 1.0) for values, _ in methods.values()]  # log axis
        axis.boxplot(spent, tick_labels=labels, showfliers=True)
        axis.axhline(cap, ls="--", color="tab:red", lw=1, label=f"cap {cap} per target")
        axis.set_yscale("log")
        axis.set_title(panel, fontsize=10)
        axis.set_ylabel("iterations")
        axis.tick_params(axis="x", labelrotation=60, labelsize=7)
        axis.legend(loc="lower left", fontsize=7)
        axis.grid(alpha=0.3, axis="y")
    figure.suptitle(title, fontsize=11)
    figure.tight_layout()
    return figure
