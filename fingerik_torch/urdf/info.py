"""``fingerik info``: what a URDF hand is made of, as text: its joints, couplings, limits, tips and target columns."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from ..spec import PRESETS
from ..tree.tree import KinematicTree
from .load import model_file
from .read import read_urdf

__all__ = ["hand_info", "target_columns"]


def target_columns(tip_names: Sequence[str]) -> list[str]:
    """The columns of one row of whole-hand targets: x, y and z of each tip in turn (``<tip>_x``, ...)."""
    return [f"{tip}_{axis}" for tip in tip_names for axis in "xyz"]


def _range(limits: tuple[float, float], unit: str) -> str:
    lower, upper = limits
    if math.isinf(lower) and math.isinf(upper):
        return "unbounded"
    return f"[{lower:.4g}, {upper:.4g}] {unit}"


def _affine(multiplier: float, leader: str, offset: float) -> str:
    sign = "-" if offset < 0 else "+"
    return f"{multiplier:.6g} * {leader} {sign} {abs(offset):.6g}"


def _count(number: int, noun: str) -> str:
    return f"{number} {noun}" + ("" if number == 1 else "s")


def hand_info(path_or_preset: str | Path, tips: Sequence[str] | None = None) -> str:
    """A description of the model ``load_hand(path_or_preset, tips)`` builds, as lines of text.

    It lists the independent joints (the columns of q, in order) with their limits as the solver uses
    them (narrowed by the limits of the joints that mimic them), the mimic joints with their couplings
    q = multiplier * q_leader + offset (the leader as the file names it, and the independent joint that
    drives it when that is another), the tips in order, and the CSV header of a ``fingerik solve`` input.
    """
    source = model_file(path_or_preset)
    robot = read_urdf(source)
    tree = KinematicTree(robot, tips)
    joints = robot.by_name
    unit = {"prismatic": "m"}
    lines = [
        f"{tree.name}: {_count(tree.dof, 'independent joint')}, "
        f"{_count(len(tree.full_joint_names) - tree.dof, 'mimic joint')}, {_count(len(tree.tip_names), 'tip')} "
        f"(from {source.name})",
        "",
        "independent joints (the columns of q, in order), limits as the solver uses them:",
    ]
    width = max(map(len, tree.full_joint_names), default=0)
    for column, (name, limits) in enumerate(zip(tree.joint_names, tree.limits.tolist(), strict=True)):
        kind = joints[name].kind
        lines.append(f"  {column:3d}  {name:<{width}}  {kind:<10}  {_range(tuple(limits), unit.get(kind, 'rad'))}")
    mimics = {name: mimic for name in tree.full_joint_names if (mimic := joints[name].mimic) is not None}
    lines += ["", "mimic joints, q = multiplier * q_leader + offset:" if mimics else "mimic joints: none"]
    for name, mimic in mimics.items():
        joint = joints[name]
        driver, multiplier, offset = robot.leader_of(joint)
        through = "" if driver == mimic.leader else f" (= {_affine(multiplier, driver, offset)})"
        lines.append(
            f"       {name:<{width}}  = {_affine(mimic.multiplier, mimic.leader, mimic.offset)}{through}, "
            f"own limits {_range(joint.limits, unit.get(joint.kind, 'rad'))}"
        )
    lines += ["", "tips (the T of targets N x T x 3, in order): " + ", ".join(tree.tip_names), ""]
    numbers = 3 * len(tree.tip_names)
    lines.append(f"CSV header of a `fingerik solve` input (one row per target, {numbers} numbers, metres):")
    lines.append(",".join(target_columns(tree.tip_names)))
    if isinstance(path_or_preset, str) and path_or_preset.lower() in PRESETS:
        lines.append(f"(the paper's planar {path_or_preset.lower()} finger also takes rows of 2 numbers: x,y)")
    return "\n".join(lines)
