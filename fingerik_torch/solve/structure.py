"""Which fingertips each independent joint moves: a hand's IK splits into independent units.

Two joints belong to the same unit when some tip depends on both; a tip belongs to the unit of its
joints. Without shared joints (a wrist) every finger is its own unit, and J^T W J is block diagonal
with one block per unit: the least-squares core (``least_squares``, ``least_squares_problem.units_of``)
then solves one small system per finger, and each finger keeps its own damping and its own convergence
test, exactly as if the fingers were solved one by one, in one batched loop. A hand whose joints all
interact is one unit. The reach bounds of the tips (``reach_bounds``) are here too.

The dependence is read from the sparsity of the Jacobian at two fixed joint vectors inside the
limits (a structural zero of ``model.jacobian`` is exactly 0.0; an accidental one at both points has
probability zero), once per model.
"""

from __future__ import annotations

import contextlib
import functools
import math
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor

from ..tree.protocol import KinematicModel

if TYPE_CHECKING:
    from ..tree.tree import KinematicTree

__all__ = ["Structure", "random_inside", "reach_bounds", "structure_of"]

_PROBES = 2
_cache: weakref.WeakKeyDictionary[Any, Structure] = weakref.WeakKeyDictionary()
_reach_cache: weakref.WeakKeyDictionary[Any, tuple[tuple, tuple[Tensor, Tensor]]] = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class Structure:
    """The units of a model with D joints and T tips of dimension d.

    Attributes:
        joint_unit: ``(D,)`` the unit of each joint.
        tip_unit: ``(T,)`` the unit of each tip.
        units: C, the number of units (the units of the joints first, then one per tip that no joint moves).
        dim: d, the dimension of each tip (3 for a ``KinematicTree``).
    """

    joint_unit: Tensor
    tip_unit: Tensor
    units: int
    dim: int = 3

    @functools.cached_property
    def moved_tip_unit(self) -> Tensor:
        """The units of the tips that some joint moves (a tip no joint moves is a unit of its own)."""
        joint_units = int(self.joint_unit.max()) + 1 if self.joint_unit.numel() else 0
        return self.tip_unit[self.tip_unit < joint_units]

    @property
    def moving(self) -> bool:
        """Whether some joint moves some tip."""
        return self.moved_tip_unit.numel() > 0

    @functools.cached_property
    def several_tips(self) -> bool:
        """Whether some unit of joints moves several tips."""
        return self.moving and bool((torch.bincount(self.moved_tip_unit) > 1).any())

    @functools.cached_property
    def redundant(self) -> tuple[bool, ...]:
        """Per unit with joints (numbered as ``joint_unit``): whether it has more joints than its tips have
        coordinates (a 4-joint finger for one 3-D tip; a 20-joint hand for 5), so that many joint vectors put
        its tips on their targets."""
        joint_units = int(self.joint_unit.max()) + 1 if self.joint_unit.numel() else 0
        joints = torch.bincount(self.joint_unit.cpu(), minlength=joint_units).tolist()
        tips = torch.bincount(self.moved_tip_unit.cpu(), minlength=joint_units).tolist()
        return tuple(count > self.dim * tip_count for count, tip_count in zip(joints, tips, strict=True))

    def to(self, device: torch.device) -> Structure:
        if self.joint_unit.device == device:
            return self
        return Structure(self.joint_unit.to(device), self.tip_unit.to(device), self.units, self.dim)


def random_inside(lower: Tensor, upper: Tensor, shape: tuple[int, ...], generator: torch.Generator) -> Tensor:
    """``(*shape, *lower.shape)`` float64 joints uniform inside (lower, upper); an infinite side is taken
    as 2 pi (radians) from the other side, [-pi, pi] where both are infinite."""
    uniform = torch.rand((*shape, *lower.shape), generator=generator, dtype=torch.float64)
    return _inside(lower, upper, uniform)


def _inside(lower: Tensor, upper: Tensor, uniform: Tensor) -> Tensor:
    """``random_inside`` at the given fractions ``uniform`` ``(..., *lower.shape)`` in [0, 1)."""
    lower, upper = lower.detach().double().cpu(), upper.detach().double().cpu()
    low = torch.where(lower.isfinite(), lower, torch.where(upper.isfinite(), upper - 2 * math.pi, -math.pi))
    high = torch.where(upper.isfinite(), upper, low + 2 * math.pi)
    return low + uniform * (high - low)


def reach_bounds(model: KinematicModel) -> tuple[Tensor, Tensor] | None:
    """A proven bound on where each tip can go: ``(centers (T, 3), reach (T,))`` float64 such that
    abs(tip_t(q) - centers_t) <= reach_t for every joint vector q, or None for a model that does not
    expose its chains (only a ``KinematicTree``'s buffers are read).

    The center is the origin of the tip's first moving joint from the root (fixed: the frames above it
    do not move, and a joint turns about, or slides from, its own origin); by the triangle inequality the
    tip is at most the sum of the distances between successive joint origins along the chain, plus the
    tip's offset from the last one, plus each prismatic joint's greatest travel (the interval of A q + b
    over the limits; an unbounded one gives an infinite reach). A tip that no joint moves has reach 0
    about its fixed position. Kept per model until one of the buffers it reads is replaced or changed in place.
    """
    names = ("steps", "step_translations", "tip_offsets", "prismatic", "file_order", "joints", "limits")
    if not all(hasattr(model, name) for name in names):
        return None
    sources = [getattr(model, name) for name in names if name != "joints"]
    sources += list(model.parameters()) if hasattr(model, "parameters") else []
    key = tuple((value.data_ptr(), value._version, value.device) for value in sources)
    try:
        found = _reach_cache.get(model)
    except TypeError:  # not weakly referenceable
        found = None
    if found is not None and found[0] == key:
        return found[1]
    bounds = _reach(cast("KinematicTree", model))  # it has the buffers ``names``
    with contextlib.suppress(TypeError):  # not weakly referenceable: recomputed each time
        _reach_cache[model] = (key, bounds)
    return bounds


def _reach(model: KinematicTree) -> tuple[Tensor, Tensor]:
    """``reach_bounds`` computed afresh."""
    steps = model.steps.cpu()  # (S, T): each tip's joints from the tip inward, padded by n
    padding = model.prismatic.numel() - 1
    translations = model.step_translations.detach().double().cpu()[..., 0]  # (S, T, 3): origins in the parent frame
    offsets = model.tip_offsets.detach().double().cpu()[..., 0]  # (T, 3)
    if steps.shape[0] == 0:  # no tip moves
        return offsets, offsets.new_zeros(offsets.shape[0])
    moving = steps != padding
    length = moving.sum(0)  # (T,)
    lengths = translations.norm(dim=-1) * moving  # (S, T)
    innermost = (length - 1).clamp_min(0)  # the step of the root-most joint
    columns = torch.arange(steps.shape[1])
    centers = torch.where(length[:, None] > 0, translations[innermost, columns], offsets)
    # every origin but the root-most joint's own, and the tip's offset
    reach = lengths.sum(0) - torch.where(length > 0, lengths[innermost, columns], 0.0) + offsets.norm(dim=-1)
    reach = torch.where(length > 0, reach, 0.0)
    prismatic = model.prismatic.detach().cpu()[:-1] > 0
    if bool(prismatic.any()):
        travel = _joint_travel(model)[model.file_order.cpu().argsort()]  # (n,) in the internal (depth) order
        travel = torch.cat((torch.where(prismatic, travel, 0.0), travel.new_zeros(1)))
        reach = reach + travel[steps].sum(0)
    return centers, reach


def _joint_travel(model: KinematicTree) -> Tensor:
    """``(n,)`` float64 the greatest abs(A q + b) of each full joint over the limits (inf where unbounded)."""
    limits = model.limits.detach().double().cpu()
    dof = limits.shape[0]
    with torch.no_grad():
        basis = torch.cat((torch.zeros(1, dof), torch.eye(dof))).to(model.limits)
        values = model.joints(basis).detach().double().cpu()  # (1 + D, n)
    bias, matrix = values[0], (values[1:] - values[0]).T  # (n,), (n, D)
    lower, upper = limits[:, 0], limits[:, 1]
    low_ends = torch.where(matrix == 0, 0.0, torch.where(matrix > 0, matrix * lower, matrix * upper))
    high_ends = torch.where(matrix == 0, 0.0, torch.where(matrix > 0, matrix * upper, matrix * lower))
    return torch.maximum((bias + low_ends.sum(-1)).abs(), (bias + high_ends.sum(-1)).abs())


def structure_of(model: KinematicModel) -> Structure:
    """The ``Structure`` of ``model`` (cached per model object where it can be weakly referenced)."""
    try:
        structure = _cache.get(model)
    except TypeError:  # not weakly referenceable: recompute each time
        return _probe(model)
    if structure is None:
        structure = _probe(model)
        _cache[model] = structure
    return structure


def _probe(model: KinematicModel) -> Structure:
    limits = model.limits.detach()
    # fixed irrational fractions, not random draws: the probe also runs inside torch.func transforms (vmap)
    count = limits.shape[0]
    fractions = [
        [math.fmod((probe + 1) * (joint + 1) * math.sqrt(2.0) + 0.5 * probe, 1.0) for joint in range(count)]
        for probe in range(_PROBES)
    ]
    q = _inside(limits[:, 0], limits[:, 1], torch.tensor(fractions, dtype=torch.float64).reshape(_PROBES, count))
    q = q.to(limits.dtype)
    with torch.no_grad():
        jacobian = model.jacobian(q.to(limits.device))  # (P, T, d, D)
    dim, joints = jacobian.shape[-2:]
    depends = (jacobian != 0).any(-2).any(0).cpu().tolist()  # (T, D)
    parent = list(range(joints))

    def root(joint: int) -> int:
        while parent[joint] != joint:
            parent[joint] = parent[parent[joint]]
            joint = parent[joint]
        return joint

    moved_by = [[joint for joint, flag in enumerate(row) if flag] for row in depends]
    for moved in moved_by:
        for joint in moved[1:]:
            parent[root(joint)] = root(moved[0])
    roots = [root(joint) for joint in range(joints)]
    numbering = {value: index for index, value in enumerate(dict.fromkeys(roots))}
    joint_unit = [numbering[value] for value in roots]
    tip_unit, units = [], len(numbering)
    for moved in moved_by:
        tip_unit.append(joint_unit[moved[0]] if moved else units)  # a tip no joint moves: a unit alone
        units += not moved
    structure = Structure(
        torch.tensor(joint_unit, dtype=torch.long), torch.tensor(tip_unit, dtype=torch.long), units, dim
    )
    return structure.to(limits.device)
