"""Pictures of a hand: ``draw_hand(model, q, path)`` draws its skeleton in 3-D, one panel per pose.

Each link is joined to its parent by a segment, the tips are larger dots; every panel has the same
equal-scale axes in metres, titled with the model's name. ``fingerik draw MODEL --out PNG`` draws a
bundled model or a URDF file at a few fractions of its joint ranges.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from torch import Tensor

from .finger import PlanarFingers
from .tree.protocol import KinematicModel, has_closed_forms

__all__ = ["draw_hand", "poses_between_limits"]

_PANEL_INCHES = 4.0
_LINK_COLOUR, _TIP_COLOUR = "tab:blue", "tab:red"
_MARGIN = 0.05  # of the largest extent, around the drawn points


def _tree_and_poses(model: Any, q: Tensor | Sequence[float]) -> tuple[Any, Tensor]:
    """The model as a tree with ``frames`` and ``link_parents`` (a ``KinematicTree`` or any object with them, such
    as a skeleton of keypoints), and q as ``(P, D)`` poses of that tree."""
    tree = model if hasattr(model, "frames") and hasattr(model, "link_parents") else None
    if tree is None and isinstance(model, PlanarFingers):  # the paper's CoupledFinger, PlanarHand
        tree = model.to_tree()
    if tree is None:
        raise TypeError(
            f"model: expected a KinematicTree (load_hand), a CoupledFinger, a PlanarHand or a tree with frames and "
            f"link_parents, got {type(model).__name__}"
        )
    q = torch.as_tensor(q, dtype=tree.limits.dtype, device=tree.device).detach()
    event = model.event_shape if has_closed_forms(model) else (tree.dof,)  # a PlanarHand's (F, 2), its tree's (2 F,)
    if q.shape[q.dim() - len(event) :] != event:
        raise ValueError(
            f"q: expected joint values of shape (P, {', '.join(map(str, event))}) or "
            f"({', '.join(map(str, event))}) for {tree.name!r}, got {tuple(q.shape)}"
        )
    if not q.isfinite().all():
        raise ValueError("q: expected finite joint values, got NaN or inf")
    return tree, q.reshape(-1, tree.dof)


def poses_between_limits(model: KinematicModel, fractions: Sequence[float]) -> Tensor:
    """``(len(fractions), D)`` poses at each fraction of the way from the lower to the upper limits of the
    independent joints (within +-pi/2 where a joint has none); ``(len(fractions), *event_shape)`` for the
    paper's fingers (``PlanarClosedForm``)."""
    lower, upper = model.limits.clamp(-torch.pi / 2, torch.pi / 2).unbind(-1)
    weights = torch.tensor(fractions, dtype=model.limits.dtype, device=model.limits.device)[:, None]
    poses = lower + weights * (upper - lower)
    return poses.reshape(-1, *model.event_shape) if has_closed_forms(model) else poses


def draw_hand(
    model: Any,
    q: Tensor | Sequence[float],
    path: str | os.PathLike[str] | None = None,
    *,
    titles: Sequence[str] | None = None,
    view: tuple[float, float] | None = None,
    dpi: int = 100,
) -> Figure:
    """Draw ``model`` at the poses ``q`` side by side; save a PNG to ``path`` if given.

    Args:
        model: a ``KinematicTree`` (``load_hand``), the paper's ``CoupledFinger`` or ``PlanarHand``, or a URDF
            finger (``load_urdf``).
        q: joint values in the model's own shape: ``(D,)`` or ``(P, D)`` for a tree, ``(2,)`` / ``(P, 2)``
            for a finger, ``(F, 2)`` / ``(P, F, 2)`` for a ``PlanarHand``; one panel per pose.
        path: where to write the PNG (atomically); None only returns the figure.
        titles: one per pose (default: the model's name, and the pose's number when there are several).
        view: the panels' (elevation, azimuth) in degrees (default: (20, -60), or from above, (90, -90),
            for a planar model whose points all have z = 0).
        dpi: resolution of the PNG.

    Returns:
        The matplotlib ``Figure`` (no pyplot state is touched).
    """
    tree, poses = _tree_and_poses(model, q)
    count = len(poses)
    if titles is None:
        titles = [tree.name] if count == 1 else [f"{tree.name}, pose {k + 1}" for k in range(count)]
    elif len(titles) != count:
        raise ValueError(f"titles: expected {count} titles, one per pose, got {len(titles)}")
    points = tree.frames(poses)[..., :3, 3].detach().cpu()  # (P, L, 3) in metres
    centre = (points.amax((0, 1)) + points.amin((0, 1))) / 2
    half = float((points.amax((0, 1)) - points.amin((0, 1))).max()) / 2 * (1 + 2 * _MARGIN) or 0.01
    index = {name: i for i, name in enumerate(tree.link_names)}
    pairs = zip(tree.link_names, tree.link_parents, strict=True)
    edges = [(index[parent], index[link]) for link, parent in pairs if parent is not None]
    tips = [index[name] for name in tree.tip_names]
    planar = float(points[..., 2].abs().max()) <= 1e-12
    if view is None:
        view = (90.0, -90.0) if planar else (20.0, -60.0)

    figure = Figure(figsize=(_PANEL_INCHES * count, _PANEL_INCHES + 0.3), layout="constrained")
    for panel, (positions, title) in enumerate(zip(points, titles, strict=True), start=1):
        axes = figure.add_subplot(1, count, panel, projection="3d")
        for parent, child in edges:
            axes.plot(*positions[[parent, child]].T.tolist(), color=_LINK_COLOUR, linewidth=1.5)
        axes.scatter(*positions[tips].T.tolist(), color=_TIP_COLOUR, s=16, depthshade=False)
        for axis, middle in zip("xyz", centre.tolist(), strict=True):
            getattr(axes, f"set_{axis}lim")(middle - half, middle + half)
            getattr(axes, f"set_{axis}label")(f"{axis} (m)", fontsize=8)
            getattr(axes, f"{axis}axis").set_major_locator(MaxNLocator(4))
        if planar:  # z = 0 everywhere: no z axis to read
            axes.set_zticks([])
            axes.set_zlabel("")
        axes.set_box_aspect((1, 1, 1), zoom=0.85)
        axes.view_init(elev=view[0], azim=view[1])
        axes.tick_params(labelsize=7)
        axes.set_title(title, fontsize=10)
    if path is not None:
        from .output import save_figure

        save_figure(figure, path, dpi=dpi)
    return figure
