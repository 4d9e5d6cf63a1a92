"""Skeletons of kinematic models drawn in 3-D from ``model.frames(q)``: a segment from each link to its parent.

``python -m fingerik_torch.model.draw [PATH]`` writes the README's figure of the bundled test hands
(default ``docs/figures/real_hands.png``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D

from .tree import KinematicTree

__all__ = ["draw_skeleton", "poses_between_limits", "real_hands_figure"]

MM = 1e3
_COLOURS = ("tab:blue", "tab:orange", "tab:red")


def draw_skeleton(axes: Axes3D, model: KinematicTree, q: torch.Tensor, colour: str, label: str) -> None:
    """Draw one pose q ``(D,)``: links as points joined to their parents, tips as larger dots, in millimetres."""
    positions = model.frames(q.to(model.limits))[..., :3, 3].detach().cpu() * MM  # (L, 3)
    index = {name: i for i, name in enumerate(model.link_names)}
    for link, parent in zip(model.link_names, model.link_parents, strict=True):
        if parent is not None:
            segment = positions[[index[parent], index[link]]].T
            axes.plot(*segment.tolist(), color=colour, linewidth=1.5)
    tips = positions[[index[tip] for tip in model.tip_names]].T
    axes.scatter(*tips.tolist(), color=colour, s=14, depthshade=False, label=label)


def poses_between_limits(model: KinematicTree, fractions: Sequence[float]) -> torch.Tensor:
    """``(len(fractions), D)`` poses at each fraction of the way from the lower to the upper limits
    (within +-pi/2 where a joint has none)."""
    lower, upper = model.limits.clamp(-torch.pi / 2, torch.pi / 2).unbind(-1)
    fractions = torch.tensor(fractions, dtype=model.limits.dtype, device=model.device)[:, None]
    return lower + fractions * (upper - lower)


def real_hands_figure(hands: Sequence[str] = ("coupled_hand", "hand16"), fractions=(0.0, 0.45, 0.9)) -> Figure:
    """One 3-D panel per bundled hand, a few poses each (fractions of the joint ranges), from ``frames``."""
    from ..urdf import load_hand

    figure = Figure(figsize=(5.0 * len(hands), 5.0))
    for column, name in enumerate(hands, start=1):
        model = load_hand(name)
        axes = figure.add_subplot(1, len(hands), column, projection="3d")
        for colour, fraction, q in zip(_COLOURS, fractions, poses_between_limits(model, fractions), strict=False):
            draw_skeleton(axes, model, q, colour, f"{fraction:.0%} of each range")
        points = model.frames(poses_between_limits(model, fractions))[..., :3, 3].reshape(-1, 3) * MM
        centre, half = (points.amax(0) + points.amin(0)) / 2, float((points.amax(0) - points.amin(0)).max()) / 2
        for axis, middle in zip("xyz", centre.tolist(), strict=True):
            getattr(axes, f"set_{axis}lim")(middle - half, middle + half)
            getattr(axes, f"set_{axis}label")(f"{axis} (mm)")
        axes.set_box_aspect((1, 1, 1))
        axes.view_init(elev=20, azim=-60)
        coupled = len(model.full_joint_names) - model.dof
        axes.set_title(f"{name}: {model.dof} independent, {len(model.full_joint_names)} joints ({coupled} mimic)")
        axes.legend(loc="upper left", fontsize=8)
    return figure


def main(argv: Sequence[str] | None = None) -> int:
    from ..reproduce.io import save_figure

    args = sys.argv[1:] if argv is None else list(argv)
    path = Path(args[0] if args else "docs/figures/real_hands.png")
    save_figure(real_hands_figure(), path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
