"""Pure tensor kernels of tree kinematics: tips by nested products, frames and the Jacobian by depth.

The moving joints are numbered 0..n-1 by depth (a joint's parent frame comes first) and joint n is a
padding joint that never moves; fixed joints are folded into the constants beforehand, so joint j has
one constant transform (R0_j, p0_j) from its parent frame to its joint frame. With Rodrigues' formula
for the unit axis a (K = [a]x), R(theta) = I + sin(theta) K + (1 - cos(theta)) K^2, so

    R0 R(theta) = M0 + sin(theta) M1 + (1 - cos(theta)) M2,    (M0, M1, M2) = (R0, R0 K, R0 K^2),

three constant matrices per joint, and a prismatic joint moves its frame by d R0 a. Every op below
runs over all samples and all joints (or tips) of one step at once: the Python loops run over the
depth of the tree, not over joints or samples.

Angles come as ``(n + 1, N)`` (the N samples last), so that each step is a few large ops.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["Level", "frames_by_depth", "jacobian_columns", "tips_inward"]

Level = tuple[int, int, Tensor, Tensor]
"""Joints ``start:end`` of one depth, each one's parent index within the previous depth ``(k,)`` (unused at
depth 1), and their constants ``(k, 3, 11)``: [M0 | M1 | M2 | p0 | R0 a] as columns."""


def tips_inward(
    sin: Tensor,
    versine: Tensor,
    slide: Tensor | None,
    steps: Tensor,
    matrices: Tensor,
    translations: Tensor,
    slides: Tensor,
    offsets: Tensor,
) -> Tensor:
    """Tip positions ``(T, 3, N)`` by nesting from each tip towards the root: v <- R0 R(theta) v + p0 (+ d R0 a).

    Only matrix-vector products: each step applies, for every tip at once, the next joint on its path.

    Args:
        sin, versine: ``(n + 1, N)`` sin(theta) and 1 - cos(theta) of every joint (0 for the padding joint).
        slide: ``(n + 1, N)`` displacement d of the prismatic joints (0 elsewhere), or None if there are none.
        steps: ``(S, T)`` the joint applied at step s for tip t, from the tip inward (padding joint n after
            the root is reached).
        matrices: ``(S, T, 9, 3)`` [M0; M1; M2] of those joints stacked by rows.
        translations, slides: ``(S, T, 3, 1)`` p0 and R0 a of those joints.
        offsets: ``(T, 3, 1)`` each tip in its last moving frame.
    """
    v = offsets
    for s in range(steps.shape[0]):
        u = torch.matmul(matrices[s], v)  # (T, 9, N) or (T, 9, 1) at the first step
        joint = steps[s]
        v = torch.addcmul(u[:, :3], sin[joint][:, None], u[:, 3:6])
        v = torch.addcmul(v, versine[joint][:, None], u[:, 6:]) + translations[s]
        if slide is not None:
            v = torch.addcmul(v, slide[joint][:, None], slides[s])
    return v.expand(-1, -1, sin.shape[-1])


def frames_by_depth(
    sin: Tensor, versine: Tensor, slide: Tensor | None, levels: Sequence[Level]
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """World rotation, position, joint origin and axis of each joint frame, composed depth by depth.

    At each depth, the parents' rotations times the constants [M0 | M1 | M2 | p0 | R0 a] are one batched
    matrix product ``(k, 3 N, 3) @ (k, 3, 11)``.

    Returns:
        rotations ``(n, N, 3, 3)``, positions ``(n, N, 3)``, origins ``(n, N, 3)`` (the joint frame's origin
        before a prismatic displacement) and axes ``(n, N, 3)`` (the unit joint axes), in the root frame.
    """
    samples = sin.shape[-1]
    rotations, positions, origins, axes = (
        [sin.new_zeros(0, samples, 3, 3)],
        *([sin.new_zeros(0, samples, 3)] for _ in range(3)),
    )
    for start, end, parent, constants in levels:
        s, c = sin[start:end, :, None, None], versine[start:end, :, None, None]  # (k, N, 1, 1)
        if start == 0:  # depth 1: the parent is the root
            u = constants[:, None].expand(-1, samples, -1, -1)  # (k, N, 3, 11)
            parent_position = None
        else:
            parent_rotation = rotations[-1][parent]  # (k, N, 3, 3)
            u = torch.matmul(parent_rotation.reshape(len(parent), -1, 3), constants)
            u = u.reshape(len(parent), samples, 3, 11)
            parent_position = positions[-1][parent]
        rotation = torch.addcmul(torch.addcmul(u[..., 0:3], s, u[..., 3:6]), c, u[..., 6:9])
        origin = u[..., 9] if parent_position is None else u[..., 9] + parent_position
        axis = u[..., 10]
        position = origin if slide is None else torch.addcmul(origin, slide[start:end, :, None], axis)
        rotations.append(rotation)
        positions.append(position)
        origins.append(origin)
        axes.append(axis)
    return tuple(torch.cat(values, dim=0) for values in (rotations, positions, origins, axes))


def jacobian_columns(tips: Tensor, origins: Tensor, axes: Tensor, pairs: Tensor, prismatic: Tensor) -> Tensor:
    """``(P, N, 3)`` d tip_t / d theta_j for the P (tip, joint) pairs where joint j moves tip t:
    a x (tip - o) for a revolute joint, a for a prismatic one.

    Args:
        tips: ``(T, N, 3)``; origins, axes: ``(n, N, 3)`` from ``frames_by_depth``.
        pairs: ``(2, P)`` tip and joint index of each pair.
        prismatic: ``(P, 1, 1)`` True where the pair's joint is prismatic.
    """
    tip, joint = pairs
    axis = axes[joint]  # (P, N, 3)
    return torch.where(prismatic, axis, torch.linalg.cross(axis, tips[tip] - origins[joint]))
