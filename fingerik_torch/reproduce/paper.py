"""``fingerik reproduce``: the online learner of Sec. 4 on the Table 2 trajectories, its figures and tables.

Each finger's network starts from ``PaperMLP(generator=torch.Generator().manual_seed(seed))`` and
its optimizer's xi stream from the same seed, so a finger's run does not depend on which other
fingers are run, and the same seed gives the same files.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ..finger import PlanarHand
from ..learn.online import solve_online
from ..learn.trajectory import DEFAULT_TARGETS, paper_trajectory
from ..output import Progress, output_files, save_figure, write_json, write_text
from . import figures
from .record import FingerRun, finger_run
from .summary import finger_summary, summary_markdown

__all__ = ["ReproduceSettings", "run_fingers", "run_reproduce"]

# Seed 0, with no selection: from the default start (flexion, ``DEFAULT_X_RANGE``) every seed the
# study ran converges on both trajectories; ``fingerik study`` has the whole distribution.
DEFAULT_SEED = 0

_FIGURES = (
    ("trajectories", figures.trajectory_figure),
    ("errors", figures.error_figure),
    ("joints", figures.joint_figure),
    ("learning_rate", figures.learning_rate_figure),
)


@dataclass(frozen=True)
class ReproduceSettings:
    """seed: of the initial weights and the xi stream. fingers: with a Table 2 trajectory.
    num_targets: targets along each trajectory (default ``paper_trajectory``'s, 20).
    max_iterations: per target. tolerance: of the paper's acceptance measure max(|e1|, |e2|), metres
    (Sec. 4: 0.5 mm). rule: of ``AdaptiveLR``."""

    seed: int = DEFAULT_SEED
    fingers: tuple[str, ...] = ("index", "middle")
    num_targets: int = DEFAULT_TARGETS
    max_iterations: int = 20000
    tolerance: float = 5e-4
    rule: str = "documented"


def run_fingers(settings: ReproduceSettings) -> list[FingerRun]:
    """The online learner on each finger's Table 2 trajectory, the fingers side by side as one ``PlanarHand``
    (one network per finger, all seeded with ``settings.seed``; module docstring)."""
    hand = PlanarHand(specs=settings.fingers)
    paths = [paper_trajectory(name, settings.num_targets) for name in settings.fingers]
    targets = torch.stack(paths, dim=1)  # (T, F, 2)
    result = solve_online(
        hand,
        targets,
        seed=[settings.seed] * len(settings.fingers),
        tolerance=settings.tolerance,
        max_iterations=settings.max_iterations,
        optimizer_options={"rule": settings.rule},
    )
    return [finger_run(result, hand.finger(f), settings.seed, (f,)) for f in range(len(settings.fingers))]


def run_reproduce(settings: ReproduceSettings, out: Path, progress: bool = True) -> list[Path]:
    """Run every finger, write its four figures, the workspace figure and ``summary.{md,json}`` into ``out``
    (all of them, renamed into place at the end, or none).

    Returns:
        The written paths, in the order written.
    """
    steps = 1 + len(settings.fingers) * len(_FIGURES) + 2
    written: list[Path] = []
    with Progress(steps, "fingerik reproduce", enabled=progress) as bar, output_files():  # every file or none
        bar.advance(0, f"learning the trajectories of {', '.join(settings.fingers)}")
        runs = run_fingers(settings)
        bar.advance(note=", ".join(f"{run.name}: {int(run.iterations.sum())} iterations" for run in runs))
        for run in runs:
            for (kind, draw), number in zip(_FIGURES, figures.PAPER_FIGURES[run.name], strict=True):
                written.append(save_figure(draw(run), out / f"fig{number:02d}_{run.name}_{kind}.png"))
                bar.advance(note=written[-1].name)
        written.append(save_figure(figures.workspace_figure(runs), out / "workspace.png"))
        bar.advance(note=written[-1].name)
        summaries = [finger_summary(run, settings.tolerance) for run in runs]
        document = {"settings": asdict(settings), "fingers": summaries}
        written.append(write_json(out / "summary.json", document))
        written.append(write_text(out / "summary.md", summary_markdown(summaries, asdict(settings))))
        bar.advance(note="summary")
    return written
