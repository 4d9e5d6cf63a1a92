"""Joint coupling q_full = A q + b from ``<mimic>`` tags, fixed or learnable.

A mimic joint follows its leader, q_j = m_j q_leader + o_j, and a leader may itself be a mimic
(C follows B follows A). Every chain ends at one independent joint, so each row of A has one non-zero:
A is held as that column per row (``column``) and its value (``scale``), O(n) however many joints. The
scales and b come from the per-joint (m_j, o_j) by resolving the chains: scale_j = m_j scale_leader and
b_j = m_j b_leader + o_j, repeated as many times as the longest chain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .description import Joint, Robot

__all__ = ["Coupling", "coupled_limits", "resolve"]

_ROUNDING = 1e-12
"""Relative change below which a mimic joint's limits are taken as its leader's (the file's rounding)."""


def resolve(unit: Tensor, leader: Tensor, multiplier: Tensor, offset: Tensor, depth: int) -> tuple[Tensor, Tensor]:
    """The scales ``(n,)`` of A's non-zeros (the entry of each row at its ``column``) and b ``(n,)``.

    Args:
        unit: ``(n,)`` 1 where joint j is independent, else 0.
        leader: ``(n,)`` index of each joint's direct leader (any index for an independent joint).
        multiplier, offset: ``(n,)`` m_j and o_j of each mimic joint, 0 for an independent joint.
        depth: the length of the longest mimic chain.
    """
    scale, bias = unit, torch.zeros_like(offset)
    for _ in range(depth):
        scale = unit + multiplier * scale[leader]
        bias = offset + multiplier * bias[leader]
    return scale, bias


class Coupling(nn.Module):
    """q_full = A q + b: the moving joints ``full`` (rows of A) from the independent ones (its columns).

    The independent joints are those of ``full`` without ``<mimic>``, in the order of ``independent``;
    ``padding`` zero rows follow those of ``full`` (joints that never move). Row j of A holds ``scale[j]``
    at ``column[j]`` (the independent joint that drives joint j), zeros elsewhere.
    With ``learnable`` the mimic multipliers and offsets are ``nn.Parameter``s (``multiplier``, ``offset``,
    one per joint of ``mimic_names``) and the scales and b are composed from them at each call (``resolve``);
    otherwise they are buffers computed once.
    """

    unit: Tensor  # (n + padding,) 1 for an independent joint
    leader: Tensor  # (n + padding,) long: each joint's direct leader (itself where independent)
    column: Tensor  # (n + padding,) long: the independent joint that drives each joint
    mimic_index: Tensor  # (M,) long: the rows of the mimic joints
    multiplier: Tensor  # (M,) each mimic's own multiplier and offset (parameters when learnable)
    offset: Tensor
    scale: Tensor  # (n + padding,) composed, when not learnable
    bias: Tensor

    def __init__(
        self,
        robot: Robot,
        full: Sequence[str],
        independent: Sequence[str],
        learnable: bool,
        dtype: torch.dtype,
        padding: int = 0,
    ) -> None:
        super().__init__()
        joints = robot.by_name
        index = {name: i for i, name in enumerate(full)}
        columns = {name: i for i, name in enumerate(independent)}
        self.independent_names = tuple(independent)
        mimics = {name: mimic for name in full if (mimic := joints[name].mimic) is not None}
        self.mimic_names = tuple(mimics)
        for name, mimic in mimics.items():
            if mimic.leader not in index:
                robot.fail(
                    f"the <mimic> of joint {name!r} refers to the joint {mimic.leader!r}, outside the loaded tree"
                )
        unit = torch.zeros(len(full) + padding, dtype=dtype)
        unit[[index[name] for name in self.independent_names]] = 1.0
        leader = list(range(len(full) + padding))
        for name, mimic in mimics.items():
            leader[index[name]] = index[mimic.leader]
        column = [columns[robot.leader_of(joints[name])[0]] for name in full] + [0] * padding
        self.depth = max((robot.chain_length(name) for name in self.mimic_names), default=0)
        self.register_buffer("unit", unit)
        self.register_buffer("leader", torch.tensor(leader, dtype=torch.long))
        self.register_buffer("column", torch.tensor(column, dtype=torch.long))
        self.register_buffer("mimic_index", torch.tensor([index[name] for name in self.mimic_names], dtype=torch.long))
        multiplier = torch.tensor([mimic.multiplier for mimic in mimics.values()], dtype=dtype)
        offset = torch.tensor([mimic.offset for mimic in mimics.values()], dtype=dtype)
        self.learnable = learnable
        if learnable:
            self.multiplier = nn.Parameter(multiplier)
            self.offset = nn.Parameter(offset)
        else:  # the chains composed once, in float64 (``Robot.leader_of``), without a loop of small tensor ops
            self.register_buffer("multiplier", multiplier)
            self.register_buffer("offset", offset)
            composed = [robot.leader_of(joints[name])[1:] for name in full] + [(0.0, 0.0)] * padding
            self.register_buffer("scale", torch.tensor([value for value, _ in composed], dtype=dtype))
            self.register_buffer("bias", torch.tensor([value for _, value in composed], dtype=dtype))

    def _compose(self) -> tuple[Tensor, Tensor]:
        zeros = torch.zeros(self.unit.shape[0], dtype=self.multiplier.dtype, device=self.unit.device)
        multiplier = zeros.index_copy(0, self.mimic_index, self.multiplier)
        offset = zeros.index_copy(0, self.mimic_index, self.offset)
        return resolve(self.unit.to(multiplier.dtype), self.leader, multiplier, offset, self.depth)

    def forward(self) -> tuple[Tensor, Tensor]:
        """``(scale, bias)``: ``(n,)`` each, A's non-zero per row (at ``column``) and b."""
        return self._compose() if self.learnable else (self.scale, self.bias)


def coupled_limits(robot: Robot, moving: Sequence[Joint], independent: Sequence[str]) -> Tensor:
    """``(D, 2)`` float64: each independent joint's limits, narrowed by the limits of the joints that mimic it
    (through the composed multiplier and offset of their chains); a narrowing within rounding is ignored."""
    joints = robot.by_name
    limits = {name: list(joints[name].limits) for name in independent}
    for joint in moving:
        if joint.mimic is None or joint.limits == (-math.inf, math.inf):
            continue
        leader, multiplier, offset = robot.leader_of(joint)
        lower, upper = joint.limits
        if multiplier == 0.0:
            if not lower <= offset <= upper:
                robot.fail(f"joint {joint.name!r} is held at {offset} by its <mimic>, outside its limits")
            continue
        bounds = sorted(((lower - offset) / multiplier, (upper - offset) / multiplier))
        current = limits[leader]
        if bounds[0] > current[0] + _ROUNDING * max(1.0, abs(current[0])):  # narrower by more than rounding
            current[0] = bounds[0]
        if bounds[1] < current[1] - _ROUNDING * max(1.0, abs(current[1])):
            current[1] = bounds[1]
        if limits[leader][0] > limits[leader][1]:
            robot.fail(f"the limits of joint {joint.name!r} leave its leader {leader!r} no range")
    return torch.tensor([limits[name] for name in independent], dtype=torch.float64).reshape(-1, 2)
