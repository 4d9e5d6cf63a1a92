"""The adaptive-rate study: does the learning rate of Appendix 7.1 speed up the online learner?

For N seeds and each Table 2 finger, every method trains network b from
``PaperMLP(generator=torch.Generator().manual_seed(first_seed + b))`` along the same trajectory with the
protocol of ``solve_online`` (accept when the paper's measure max(|e1|, |e2|) is below 0.5 mm, then the
next target from the same weights and optimizer state), all N x F networks batched in one run per
method. The adaptive and fixed rates run ``solve_online``'s fused update (the hand-derived gradients
of eqs 15-22 and the rate rule, no autograd); Adam runs through autograd. Methods:

- ``adaptive (documented)`` / ``adaptive (literal)``: ``AdaptiveLR`` with its two readings of eqs 28-33.
- ``fixed k eta(0)``: the same optimizer with the rule switched off (P = Q = 2^62, so no check ever
  happens: Step 3 of the appendix at every iteration) and beta = 0.0015^k, so that eq. 27 gives
  k times the paper's eta(0) = -max|e_k(0)| log10(beta), per network from its own first errors.
- ``Adam (lr=...)``: ``torch.optim.Adam`` on J, each network's weights and moments frozen while it
  does not update (it accepted a target this iteration or has finished); one step count serves all
  networks, so the bias correction of a network that skipped s updates is that of step t, not t - s.

Measures per network: iterations (weight updates) on the first target (the initial posturing), on
the later targets together, and along the whole trajectory. A target that hits the iteration cap
is censored: the measures that include it did not converge; the tables count the iterations spent
(a lower bound) and flag each quantile that such runs hold down ("≥").
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..finger import PlanarHand
from ..learn.online import solve_online
from ..learn.trajectory import DEFAULT_TARGETS, paper_trajectory
from ..output import Progress, output_files, save_figure, write_json, write_text
from ..spec import get_spec
from ..status import Status
from .figures import study_figure
from .summary import significant

__all__ = [
    "StudySettings",
    "Method",
    "MaskedAdam",
    "study_methods",
    "run_method",
    "adam_online",
    "run_study",
    "study_markdown",
]

NEVER = 1 << 62  # P and Q that are never reached: the rule of eqs 28-33 never checks
PAPER_BETA = 0.0015
MEASURES = ("first target", "later targets", "whole trajectory")


@dataclass(frozen=True)
class StudySettings:
    """num_seeds networks per finger, seeds first_seed, first_seed + 1, ...; targets per trajectory
    (default ``paper_trajectory``'s, 20); max_iterations per target; fixed-rate multiples of eta(0);
    adam_lr: the learning rate of ``torch.optim.Adam`` (its other settings are torch's defaults)."""

    num_seeds: int = 20
    first_seed: int = 0
    fingers: tuple[str, ...] = ("index", "middle")
    num_targets: int = DEFAULT_TARGETS
    max_iterations: int = 5000
    tolerance: float = 5e-4  # of the paper's acceptance measure max(|e1|, |e2|), metres
    multiples: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0)
    adam_lr: float = 0.01


@dataclass(frozen=True)
class Method:
    """name; options of ``AdaptiveLR`` (through ``solve_online``), or adam_lr for ``torch.optim.Adam``."""

    name: str
    options: dict[str, Any] = field(default_factory=dict)
    adam_lr: float | None = None


def study_methods(settings: StudySettings) -> list[Method]:
    """The compared methods (module docstring), the paper's first."""
    fixed = [Method(f"fixed {k:g} eta(0)", {"P": NEVER, "Q": NEVER, "beta": PAPER_BETA**k}) for k in settings.multiples]
    adaptive = [
        Method("adaptive (documented)", {"rule": "documented"}),
        Method("adaptive (literal)", {"rule": "literal"}),
    ]
    return [*adaptive, *fixed, Method(f"Adam (lr={settings.adam_lr:g})", adam_lr=settings.adam_lr)]


def study_targets(settings: StudySettings) -> tuple[PlanarHand, Tensor, list[int]]:
    """The hand of the fingers, targets ``(T, N, F, 2)`` (network (b, f) runs finger f's trajectory)
    and the seed of each network, in (b, f) order."""
    hand = PlanarHand(specs=tuple(get_spec(name) for name in settings.fingers))
    paths = torch.stack([paper_trajectory(name, settings.num_targets) for name in settings.fingers], dim=1)  # (T, F, 2)
    targets = paths[:, None].expand(-1, settings.num_seeds, -1, -1).contiguous()  # (T, N, F, 2)
    seeds = [settings.first_seed + b for b in range(settings.num_seeds) for _ in settings.fingers]
    return hand, targets, seeds


class MaskedAdam(torch.optim.Adam):
    """``torch.optim.Adam`` with the step interface ``solve_online`` drives: ``step(closure, active)``
    updates only the networks in ``active``; the others keep their weights and moments (module docstring)."""

    def __init__(self, params: Any, num_networks: int | None = None, seed: Any = None, lr: float = 0.01) -> None:
        super().__init__(params, lr=lr)

    def step(self, closure: Any, active: Tensor | None = None) -> Tensor:  # type: ignore[override]
        with torch.enable_grad():
            loss, _ = closure()
        params = [p for group in self.param_groups for p in group["params"]]
        frozen = [(p, p.detach().clone(), {k: v.clone() for k, v in self.state[p].items()}) for p in params]
        super().step()
        if active is None:
            return loss
        with torch.no_grad():
            keep = (~active).reshape(-1, 1, 1)  # (B, 1, 1) against weights (B, out, in)
            for p, before, state in frozen:
                p.copy_(torch.where(keep, before, p))
                for key in ("exp_avg", "exp_avg_sq"):
                    if key in state:
                        self.state[p][key].copy_(torch.where(keep, state[key], self.state[p][key]))
                    else:  # first step: the moments were zero before it
                        self.state[p][key].masked_fill_(keep.expand_as(p), 0.0)
        return loss


def adam_online(
    hand: PlanarHand, targets: Tensor, seeds: Sequence[int], lr: float, tolerance: float, max_iterations: int
) -> tuple[Tensor, Tensor]:
    """``solve_online`` with ``MaskedAdam`` for targets ``(T, *n, F, 2)``: iterations and status ``(T, *n, F)``."""
    result = solve_online(
        hand,
        targets,
        seed=list(seeds),
        tolerance=tolerance,
        max_iterations=max_iterations,
        trace=False,
        optimizer=functools.partial(MaskedAdam, lr=lr),
    )
    return result.iterations, result.status


def run_method(method: Method, settings: StudySettings) -> tuple[np.ndarray, np.ndarray]:
    """One method on all networks: iterations and status ``(T, N, F)`` as numpy arrays."""
    hand, targets, seeds = study_targets(settings)
    if method.adam_lr is not None:
        iterations, status = adam_online(
            hand, targets, seeds, method.adam_lr, settings.tolerance, settings.max_iterations
        )
    else:
        result = solve_online(
            hand,
            targets,
            seed=seeds,
            tolerance=settings.tolerance,
            max_iterations=settings.max_iterations,
            trace=False,
            optimizer_options=method.options,
        )
        iterations, status = result.iterations, result.status
    return iterations.cpu().numpy(), status.cpu().numpy()


def measures(iterations: np.ndarray, status: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per network ``(N, F)``: (iterations spent, converged) on the first target, the later ones and all.

    Where a measure did not converge (a target in it hit the cap) the iterations spent are a lower
    bound on the iterations it would need.
    """
    solved = status == int(Status.SOLVED)
    first, later = iterations[0], iterations[1:].sum(0)
    return {
        "first target": (first, solved[0]),
        "later targets": (later, solved[1:].all(0)),
        "whole trajectory": (first + later, solved.all(0)),
    }


def _statistics(values: np.ndarray, converged: np.ndarray) -> dict[str, Any]:
    """Min, quartiles, median, max of the iterations ``values`` over the seeds, the converged count.

    Quantiles interpolate linearly (as the box plot does) over the iterations spent; a quantile that
    would grow if the runs that did not converge needed more is a lower bound, named in ``lower_bounds``.
    """
    names, levels = ("min", "q1", "median", "q3", "max"), [0.0, 0.25, 0.5, 0.75, 1.0]
    spent = np.quantile(values, levels)
    beyond = np.quantile(np.where(converged, values, 1e3 * (values + 1)), levels)
    return {
        "converged": int(converged.sum()),
        "seeds": int(values.size),
        **{name: significant(q) for name, q in zip(names, spent, strict=True)},
        "lower_bounds": [name for name, low, high in zip(names, spent, beyond, strict=True) if high > low],
    }


def _cell(entry: dict[str, Any]) -> str:
    def show(name: str) -> str:
        return ("≥ " if name in entry["lower_bounds"] else "") + f"{entry[name]:.0f}"

    converged = "" if entry["converged"] == entry["seeds"] else f", {entry['converged']}/{entry['seeds']} conv."
    return f"{show('median')} [{show('q1')}, {show('q3')}]{converged}"


def study_markdown(document: dict[str, Any]) -> str:
    """One table per finger: median [quartiles] iterations of each method for each measure."""
    settings = document["settings"]
    cap = settings["max_iterations"]
    shown = MEASURES if document["targets"] > 1 else MEASURES[:1]  # one target: no later targets
    lines = [
        "# The adaptive learning rate against fixed rates and Adam",
        "",
        f"{settings['num_seeds']} seeds from {settings['first_seed']}, "
        f"{document['targets']} targets per trajectory, a target accepted when max(abs(e1), abs(e2)) < "
        f"{settings['tolerance'] * 1e3:g} mm (the paper's measure), "
        f"at most {cap} iterations per target. Cells: median [lower quartile, upper quartile] of the iterations "
        "(weight updates) to converge over the seeds; a run that hit the cap on a target counts the iterations it "
        "spent, and ≥ marks a quantile that such runs hold down (a lower bound).",
    ]
    for finger in settings["fingers"]:
        lines += ["", f"## {finger} finger", "", "| method | " + " | ".join(shown) + " | run time (s) |"]
        lines.append("|---|" + "---|" * (len(shown) + 1))
        for method in document["methods"]:
            cells = [_cell(method["fingers"][finger][measure]) for measure in shown]
            lines.append(f"| {method['name']} | " + " | ".join(cells) + f" | {method['seconds']:.0f} |")
    lines += ["", f"Total run time: {document['seconds']:.0f} s (wall clock; it varies with the machine's load)."]
    return "\n".join(lines) + "\n"


def run_study(settings: StudySettings, out: Path, progress: bool = True) -> list[Path]:
    """Run every method, write ``study.json``, ``study.md`` and ``study_boxplot.png`` into ``out``."""
    methods = study_methods(settings)
    started = time.perf_counter()
    targets = study_targets(settings)[1].shape[0]
    shown = MEASURES if targets > 1 else MEASURES[:1]  # one target: no later targets
    entries: list[dict[str, Any]] = []
    boxes: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {
        f"{finger}: {measure}": {} for finger in settings.fingers for measure in shown
    }
    with Progress(len(methods) + 1, f"fingerik study ({settings.num_seeds} seeds)", enabled=progress) as bar:
        for method in methods:
            bar.advance(0, method.name)
            begun = time.perf_counter()
            iterations, status = run_method(method, settings)
            per_finger = {}
            for f, finger in enumerate(settings.fingers):
                values = measures(iterations[:, :, f], status[:, :, f])
                per_finger[finger] = {m: _statistics(*v) for m, v in values.items()}
                per_finger[finger]["iterations"] = significant(iterations[:, :, f].T)  # (N, T): seed b's targets
                per_finger[finger]["solved"] = significant((status[:, :, f] == int(Status.SOLVED)).T)
                for measure in shown:
                    boxes[f"{finger}: {measure}"][method.name] = values[measure]
            options = {k: (v if v != NEVER else "never") for k, v in method.options.items()}
            entries.append({"name": method.name, "options": options, "adam_lr": method.adam_lr, "fingers": per_finger})
            entries[-1]["seconds"] = time.perf_counter() - begun
            bar.advance(note=f"{method.name}: {entries[-1]['seconds']:.0f} s")
        document = {"settings": asdict(settings), "targets": targets, "methods": entries}
        document["seconds"] = time.perf_counter() - started
        title = (
            f"Iterations to converge over {settings.num_seeds} seeds "
            f"(max(|e1|, |e2|) < {settings.tolerance * 1e3:g} mm, cap {settings.max_iterations})"
        )
        figure = study_figure(boxes, title, settings.max_iterations)
        with output_files():  # the three files or none
            written = [save_figure(figure, out / "study_boxplot.png")]
            written.append(write_text(out / "study.md", study_markdown(document)))
            written.append(write_json(out / "study.json", _json_safe(document)))
        bar.advance(note="tables")
    return written


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    if isinstance(value, float):
        return significant(value) if math.isfinite(value) else None
    return value
