"""Pure tensor kernels of tree kinematics: batched joint motions, composition by depth, tips, Jacobian.

Frames are numbered 0 (the root) and 1..n (the child frames of the n moving joints, ordered by depth:
every frame's parent frame comes before it). Fixed joints are folded into the constants beforehand,
so every moving joint j has one constant transform (R0_j, p0_j) from its parent frame to its joint frame.
Batch dimensions are flattened to N by the caller.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["Level", "compose", "jacobian", "joint_motion", "points"]

Level = tuple[int, int, Tensor]
"""Frames ``start:end`` (1-based) of one depth, and the index of each one's parent within the previous depth."""


def joint_motion(
    q: Tensor,
    rotation: Tensor,
    rotation_sin: Tensor,
    rotation_versine: Tensor,
    translation: Tensor,
    slide: Tensor,
    revolute: Tensor,
    prismatic: Tensor,
) -> tuple[Tensor, Tensor]:
    """Transforms from each parent frame to each moving joint's child frame, all joints in one op.

    Rodrigues: R(theta) = I + sin(theta) K + (1 - cos(theta)) K^2 for the unit axis a (K = [a]x), so
    R0 R(theta) = R0 + sin(theta) R0 K + (1 - cos(theta)) R0 K^2 with the three constants precomputed;
    a prismatic joint moves by d R0 a.

    Args:
        q: ``(N, n)`` joint coordinates (radians or metres) in frame order.
        rotation, rotation_sin, rotation_versine: ``(n, 3, 3)`` R0, R0 K and R0 K^2.
        translation, slide: ``(n, 3)`` p0 and R0 a.
        revolute, prismatic: ``(n,)`` 1.0 where the joint is of that kind, else 0.0.

    Returns:
        ``(N, n, 3, 3)`` rotations and ``(N, n, 3)`` translations.
    """
    angle = q * revolute
    sin, versine = torch.sin(angle), 2.0 * torch.sin(0.5 * angle) ** 2  # 1 - cos, without cancellation
    rotations = rotation + sin[..., None, None] * rotation_sin + versine[..., None, None] * rotation_versine
    translations = translation + (q * prismatic)[..., None] * slide
    return rotations, translations


def compose(rotations: Tensor, translations: Tensor, levels: Sequence[Level]) -> tuple[Tensor, Tensor]:
    """World poses of the root and the n joint frames from the local motions, one batched product per depth.

    Returns:
        ``(N, 1 + n, 3, 3)`` rotations and ``(N, 1 + n, 3)`` translations; frame 0 is the root (identity).
    """
    batch = rotations.shape[0]
    world_r = [torch.eye(3, dtype=rotations.dtype, device=rotations.device).expand(batch, 1, 3, 3)]
    world_p = [translations.new_zeros(batch, 1, 3)]
    for start, end, parent in levels:
        local_r, local_p = rotations[:, start - 1 : end - 1], translations[:, start - 1 : end - 1]
        parent_r, parent_p = world_r[-1][:, parent], world_p[-1][:, parent]  # (N, k, 3, 3), (N, k, 3)
        world_r.append(parent_r @ local_r)
        world_p.append((parent_r @ local_p[..., None])[..., 0] + parent_p)
    return torch.cat(world_r, dim=1), torch.cat(world_p, dim=1)


def points(world_r: Tensor, world_p: Tensor, frame: Tensor, offset: Tensor) -> Tensor:
    """``(N, P, 3)`` positions of P points, each fixed at ``offset`` ``(P, 3)`` in frame ``frame`` ``(P,)``."""
    return (world_r[:, frame] @ offset[..., None])[..., 0] + world_p[:, frame]


def jacobian(
    world_r: Tensor,
    world_p: Tensor,
    tips: Tensor,
    axis: Tensor,
    revolute: Tensor,
    prismatic: Tensor,
    ancestor: Tensor,
) -> Tensor:
    """``(N, T, 3, n)`` d tip / d q_full from the joint axes: a x (tip - o) for a revolute joint, a for a
    prismatic one, zero where the joint is not on the tip's path.

    Args:
        world_r, world_p: ``(N, 1 + n, ...)`` world poses from ``compose``.
        tips: ``(N, T, 3)`` tip positions.
        axis: ``(n, 3)`` unit axis of each joint in its own frame.
        revolute, prismatic: ``(n,)`` 1.0 where the joint is of that kind.
        ancestor: ``(T, n)`` 1.0 where joint j moves tip t.
    """
    axes = (world_r[:, 1:] @ axis[..., None])[..., 0]  # (N, n, 3) in the root frame
    lever = tips[:, :, None, :] - world_p[:, None, 1:, :]  # (N, T, n, 3)
    columns = (
        revolute[:, None] * torch.linalg.cross(axes[:, None].expand_as(lever), lever)
        + (prismatic[:, None] * axes)[:, None]
    )  # (N, T, n, 3)
    return (ancestor[..., None] * columns).transpose(-1, -2)
