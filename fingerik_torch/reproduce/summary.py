"""The summary tables of ``fingerik reproduce``: per finger, as a JSON-ready dict and as markdown.

Numbers are rounded to 6 significant digits so that the JSON of a seed is the same from run to run
and readable; lengths in millimetres, angles in degrees. The errors are the paper's e1, e2 (eqs 13-14,
desired minus actual), and the tolerance applies to its acceptance measure max(|e1|, |e2|) (Sec. 4),
not to the fingertip distance: a tip up to sqrt(2) times the tolerance away can pass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .record import FingerRun

__all__ = ["significant", "finger_summary", "summary_markdown"]

MM, DEG = 1e3, 180.0 / math.pi


def significant(value: Any, digits: int = 6) -> Any:
    """``value`` (a number, array or nested list) as plain Python numbers rounded to ``digits`` significant digits."""
    if isinstance(value, np.ndarray):
        return significant(value.tolist(), digits)
    if isinstance(value, (list, tuple)):
        return [significant(item, digits) for item in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    value = float(value)
    if not math.isfinite(value):
        return None
    return float(f"{value:.{digits}g}")


def finger_summary(run: FingerRun, tolerance: float) -> dict[str, Any]:
    """The summary of one finger's run (module docstring for units)."""
    later = run.iterations[1:]
    rates = run.learning_rate[run.learning_rate > 0]
    return {
        "finger": run.name,
        "seed": run.seed,
        "targets": len(run.targets),
        "tolerance_mm": significant(tolerance * MM),
        "solved": int(run.solved.sum()),
        "first_target_iterations": int(run.iterations[0]),
        "later_target_iterations": significant(later),
        "later_iterations_median": significant(np.median(later)) if later.size else None,
        "later_iterations_max": int(later.max()) if later.size else None,
        "total_iterations": int(run.iterations.sum()),
        "status": run.status_names,
        "targets_mm": significant(run.targets * MM),
        "final_errors_mm": significant(run.errors * MM),
        "max_final_axis_error_mm": significant(np.abs(run.errors).max() * MM),  # max(|e1|, |e2|) over the targets
        "accepted_joints_deg": significant(run.joints * DEG),
        "eta0": significant(rates[0]) if rates.size else None,
        "eta_min": significant(rates.min()) if rates.size else None,
        "eta_max": significant(rates.max()) if rates.size else None,
        "eta_final": significant(rates[-1]) if rates.size else None,
        "theta2_max_deg": significant(run.theta2_max * DEG),
        "theta2_singular_deg": significant(run.theta2_singular * DEG),
        "reach_mm": significant(np.asarray(run.reach) * MM),
    }


def _number(value: Any, spec: str = "g") -> str:
    return "-" if value is None else format(value, spec)


def summary_markdown(summaries: Sequence[dict[str, Any]], settings: dict[str, Any]) -> str:
    """A markdown report: one overview table over the fingers, then a per-target table for each."""
    lines = [
        "# Section 4 reproduced: online network learning on the Table 2 trajectories",
        "",
        "Settings: " + ", ".join(f"{key} = {value}" for key, value in settings.items()),
        "",
        f"A target is accepted (SOLVED) when the paper's acceptance measure max(abs(e1), abs(e2)) is below the "
        f"tolerance, {settings['tolerance'] * MM:g} mm (Sec. 4); e = desired - actual (eqs 13-14).",
        "",
        "| finger | targets solved | iterations, first target (initial posturing) | later targets: median (max) "
        "| total iterations | largest final max(abs(e1), abs(e2)) (mm) | eta(0) | eta range | theta2,max (deg) "
        "| theta2* (deg) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        lines.append(
            f"| {s['finger']} | {s['solved']}/{s['targets']} | {s['first_target_iterations']} "
            f"| {_number(s['later_iterations_median'])} ({_number(s['later_iterations_max'])}) "
            f"| {s['total_iterations']} | {s['max_final_axis_error_mm']:.4f} | {_number(s['eta0'], '.4g')} "
            f"| {_number(s['eta_min'], '.3g')} .. {_number(s['eta_max'], '.3g')} "
            f"| {s['theta2_max_deg']:.2f} | {s['theta2_singular_deg']:.2f} |"
        )
    for s in summaries:
        lines += [
            "",
            f"## {s['finger']} finger (seed {s['seed']})",
            "",
            "| target | x_d (mm) | y_d (mm) | iterations | e1 (mm) | e2 (mm) | theta1, theta2, theta3 (deg) | status |",
            "|---|---|---|---|---|---|---|---|",
        ]
        rows = zip(s["targets_mm"], s["final_errors_mm"], s["accepted_joints_deg"], s["status"], strict=True)
        iterations = [s["first_target_iterations"], *s["later_target_iterations"]]
        for number, ((x, y), (e1, e2), joints, status) in enumerate(rows, start=1):
            angles = ", ".join(f"{angle:.2f}" for angle in joints)
            cells = [f"{x:.2f}", f"{y:.2f}", str(iterations[number - 1]), f"{e1:+.4f}", f"{e2:+.4f}", angles, status]
            lines.append(f"| {number} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
