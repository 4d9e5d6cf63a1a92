"""Which fingertips each independent joint moves: a hand's IK splits into independent units.

Two joints belong to the same unit when some tip depends on both; a tip belongs to the unit of its
joints. Without shared joints (a wrist) every finger is its own unit, and J^T W J is block diagonal
with one block per unit: each Levenberg-Marquardt step then solves one small system per finger, and
each finger keeps its own damping and its own convergence test (``solve_dls``), exactly as if the
fingers were solved one by one, in one batched loop. A hand whose joints all interact is one unit.

The dependence is read from the sparsity of the Jacobian at two random joint vectors inside the
limits (a structural zero of ``model.jacobian`` is exactly 0.0; an accidental one at both points has
probability zero), once per model.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

__all__ = ["Structure", "random_inside", "structure_of"]

_PROBES = 2
_cache: weakref.WeakKeyDictionary[Any, Structure] = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class Structure:
    """The units of a model with D joints and T tips.

    Attributes:
        joint_unit: ``(D,)`` the unit of each joint.
        tip_unit: ``(T,)`` the unit of each tip.
        units: C, the number of units.
        blocks: per block size b, ``(k, b)`` the joints of the k units with b joints (units without
            joints have no block).
    """

    joint_unit: Tensor
    tip_unit: Tensor
    units: int
    blocks: tuple[Tensor, ...]

    def to(self, device: torch.device) -> Structure:
        if self.joint_unit.device == device:
            return self
        moved = (self.joint_unit.to(device), self.tip_unit.to(device), [block.to(device) for block in self.blocks])
        return Structure(moved[0], moved[1], self.units, tuple(moved[2]))


def random_inside(lower: Tensor, upper: Tensor, shape: tuple[int, ...], generator: torch.Generator) -> Tensor:
    """``(*shape, *lower.shape)`` float64 joints uniform inside (lower, upper); an infinite side is taken
    as 2 pi (radians) from the other side, [-pi, pi] where both are infinite."""
    lower, upper = lower.detach().double().cpu(), upper.detach().double().cpu()
    low = torch.where(lower.isfinite(), lower, torch.where(upper.isfinite(), upper - 2 * math.pi, -math.pi))
    high = torch.where(upper.isfinite(), upper, low + 2 * math.pi)
    uniform = torch.rand((*shape, *lower.shape), generator=generator, dtype=torch.float64)
    return low + uniform * (high - low)


def structure_of(model: Any) -> Structure:
    """The ``Structure`` of ``model`` (cached per model object where it can be weakly referenced)."""
    try:
        structure = _cache.get(model)
    except TypeError:  # not weakly referenceable: recompute each time
        return _probe(model)
    if structure is None:
        structure = _probe(model)
        _cache[model] = structure
    return structure


def _probe(model: Any) -> Structure:
    limits = model.limits.detach()
    generator = torch.Generator().manual_seed(0)
    q = random_inside(limits[:, 0], limits[:, 1], (_PROBES,), generator).to(limits.dtype)
    with torch.no_grad():
        jacobian = model.jacobian(q.to(limits.device))  # (P, T, d, D)
    depends = (jacobian != 0).any(-2).any(0).cpu()  # (T, D)
    joints = depends.shape[1]
    parent = list(range(joints))

    def root(joint: int) -> int:
        while parent[joint] != joint:
            parent[joint] = parent[parent[joint]]
            joint = parent[joint]
        return joint

    for row in depends.tolist():
        moved = [joint for joint, flag in enumerate(row) if flag]
        for joint in moved[1:]:
            parent[root(joint)] = root(moved[0])
    roots = [root(joint) for joint in range(joints)]
    numbering = {value: index for index, value in enumerate(dict.fromkeys(roots))}
    joint_unit = [numbering[value] for value in roots]
    tip_unit, units = [], len(numbering)
    for row in depends.tolist():
        moved = [joint for joint, flag in enumerate(row) if flag]
        tip_unit.append(joint_unit[moved[0]] if moved else units)  # a tip no joint moves: a unit alone
        units += not moved
    members: dict[int, list[int]] = {}
    for joint, unit in enumerate(joint_unit):
        members.setdefault(unit, []).append(joint)
    by_size: dict[int, list[list[int]]] = {}
    for indices in members.values():
        by_size.setdefault(len(indices), []).append(indices)
    blocks = tuple(torch.tensor(group, dtype=torch.long) for _, group in sorted(by_size.items()))
    return Structure(
        torch.tensor(joint_unit, dtype=torch.long), torch.tensor(tip_unit, dtype=torch.long), units, blocks
    ).to(limits.device)
