"""Pure tensor kernels of tree kinematics: tips by nested products (with their Jacobian by forward mode
along them), frames by depth.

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

from .._checks import nothing_traced

__all__ = ["Level", "frames_by_depth", "points", "tips_and_derivatives", "tips_inward"]

Level = tuple[int, int, Tensor, Tensor]
"""Joints ``start:end`` of one depth, each one's parent index within the previous depth ``(k,)``, and their
constants C = [M0 | M1 | M2 | p0 | R0 a] ``(k, 3, 11)`` at depth 1, or C^T repeated for each row of the
parent's rotation ``(3 k, 11, 3)`` deeper."""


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
    step_sin, step_versine = sin[steps][:, :, None], versine[steps][:, :, None]  # (S, T, 1, N)
    step_slide = None if slide is None else slide[steps][:, :, None]
    tips, samples = offsets.shape[0], sin.shape[-1]
    # where no derivative is taken, the steps after the first write into two buffers made once
    reuse = _plain((sin, versine, slide, matrices, translations, slides, offsets))
    products = sin.new_empty(tips, 9, samples) if reuse else None
    for s in range(steps.shape[0]):
        full = products is not None and s > 0 and v.shape[-1] == samples  # ``v``: the first step's, not ``offsets``
        u = torch.bmm(matrices[s], v, out=products if full else None) if v.shape[-1] > 1 else matrices[s] @ v
        out = v if full else None  # (T, 3, N): the last step's point, read by the products above only
        v = torch.addcmul(u[:, :3], step_sin[s], u[:, 3:6], out=out)
        v = torch.add(torch.addcmul(v, step_versine[s], u[:, 6:], out=out), translations[s], out=out)
        if step_slide is not None:
            v = torch.addcmul(v, step_slide[s], slides[s], out=out)
    return v.expand(-1, -1, sin.shape[-1])


def tips_and_derivatives(
    sin: Tensor,
    versine: Tensor,
    slide: Tensor | None,
    steps: Tensor,
    matrices: Tensor,
    translations: Tensor,
    slides: Tensor,
    offsets: Tensor,
    coefficients: Tensor,
) -> tuple[Tensor, Tensor]:
    """Tip positions ``(T, 3, N)`` and their derivatives in the B independent joints that move each tip
    ``(T, 3, B, N)``, by forward mode along the nesting of ``tips_inward``.

    With v the tip in the frame of the step's joint, the step maps v <- R0 R(theta) v + p0 + d R0 a and
    each derivative w <- R0 R(theta) w + A_ji (R0 R'(theta) v + R0 a [prismatic]), where
    R0 R'(theta) = cos(theta) M1 + sin(theta) M2 and A_ji is the coupling from independent joint i to the
    step's joint j: the point and its B derivatives share one rotation product per step, and no frame
    of the root is formed.

    Args:
        sin, versine, slide, steps, matrices, translations, offsets: as in ``tips_inward``.
        slides: ``(S, T, 3, 1)`` R0 a of the steps' prismatic joints, 0 for the others.
        coefficients: ``(S, T, B)`` A_ji of each step's joint j and each tip's independent joints i.
    """
    tips, width, samples = offsets.shape[0], coefficients.shape[-1], sin.shape[-1]
    # every step's constants and angles as views made once (one op each, not a few per step)
    point_sin, point_versine = sin[steps][:, :, None], versine[steps][:, :, None]  # (S, T, 1, N)
    step_sin, step_versine = point_sin[:, :, None].unbind(0), point_versine[:, :, None].unbind(0)  # (T, 1, 1, N)
    step_cos = (1.0 - point_versine).unbind(0)  # (T, 1, N)
    steps_slide = None if slide is None else (slide[steps][:, :, None] * slides).unbind(0)  # d R0 a (T, 3, N)
    turn_slides = slides.unbind(0)
    step_coefficients = coefficients[:, :, None, :, None].unbind(0)  # (T, 1, B, 1)
    state = offsets.new_zeros(tips, 3, 1 + width, 1)  # the point, then its derivatives: constant until a joint
    state[:, :, 0] = offsets
    # once the state spans the samples, each step writes into the same buffers (a fresh one's first touch costs
    # more than the op on the CPU): the products, the state and the turn; not where autograd or a torch.func
    # transform follows the inputs (``out=`` has no derivative)
    inputs = (sin, versine, slide, matrices, translations, slides, offsets, coefficients)
    reuse = _plain(inputs)
    products: Tensor | None = None
    turn: Tensor | None = None
    moved: Tensor | None = None
    for s, (matrix, translation) in enumerate(zip(matrices.unbind(0), translations.unbind(0), strict=True)):
        flat = state.view(tips, 3, -1)
        full = reuse and flat.shape[-1] == (1 + width) * samples
        if full and products is None:
            products = flat.new_empty(tips, 9, flat.shape[-1])
            turn, moved = flat.new_empty(tips, 3, samples), flat.new_empty(tips, 3, width, samples)
        u = torch.bmm(matrix, flat, out=products if full else None).view(tips, 9, 1 + width, -1)
        fixed, sine, versed = u.split(3, 1)  # M0, M1, M2 times the state (T, 3, 1 + B, N)
        state = torch.addcmul(fixed, step_sin[s], sine, out=state if full else None)
        state = torch.addcmul(state, step_versine[s], versed, out=state if full else None)
        sine_turn = torch.mul(versed[:, :, 0], point_sin[s], out=turn if full else None)
        step_turn = torch.addcmul(sine_turn, step_cos[s], sine[:, :, 0], out=turn if full else None)  # R0 R'(theta) v
        point = state.select(2, 0)
        point += translation
        if steps_slide is not None:
            point += steps_slide[s]
            step_turn = step_turn + turn_slides[s]
        state.narrow(2, 1, width).add_(torch.mul(step_coefficients[s], step_turn[:, :, None], out=moved))
    state = state.expand(-1, -1, -1, samples)
    return state[:, :, 0], state[:, :, 1:]


def _plain(tensors: Sequence[Tensor | None]) -> bool:
    """Whether no derivative is taken through ``tensors``: no autograd graph records them, and no ``torch.func``
    transform runs and no forward-mode AD level is open (``nothing_traced``: ``out=`` has no derivative of either
    kind)."""
    if not nothing_traced():
        return False
    return not (torch.is_grad_enabled() and any(tensor is not None and tensor.requires_grad for tensor in tensors))


def frames_by_depth(
    sin: Tensor, versine: Tensor, slide: Tensor | None, levels: Sequence[Level]
) -> tuple[Tensor, Tensor]:
    """World rotation and position of each joint frame, composed depth by depth.

    At each depth below the first, the parents' rotations R_p times C = [M0 | M1 | M2 | p0 | R0 a] are one
    batched product: row i of R_p C is C^T (11, 3) @ R_p[i] (3, N).

    Returns:
        rotations ``(n + 1, 3, 3, N)`` and positions ``(n + 1, 3, N)`` of the joint frames and the root (last),
        in the root frame.
    """
    samples = sin.shape[-1]
    joints = levels[-1][1] if levels else 0
    # where no derivative is taken, each depth writes into the outputs and one buffer of the products (no
    # concatenation, no fresh buffer per depth)
    reuse = _plain((sin, versine, slide, *(level[3] for level in levels)))
    rotations_out = sin.new_empty(joints + 1, 3, 3, samples) if reuse else None
    positions_out = sin.new_empty(joints + 1, 3, samples) if reuse else None
    widest = max((level[3].shape[0] for level in levels[1:]), default=0)
    products = sin.new_empty(widest, 11, samples) if reuse else None
    rotations: list[Tensor] = []
    positions: list[Tensor] = []
    for start, end, parent, constants in levels:
        s, c = sin[start:end, None, None], versine[start:end, None, None]  # (k, 1, 1, N)
        rotation_out = None if rotations_out is None else rotations_out[start:end]
        position_out = None if positions_out is None else positions_out[start:end]
        if start == 0:  # depth 1: the parent is the root, R_p C = C
            u = constants[..., None].expand(-1, -1, -1, samples)  # (k, 3, 11, N)
        else:
            parent_rotation = rotations[-1][parent].reshape(3 * (end - start), 3, samples)
            out = None if products is None else products[: 3 * (end - start)]
            u = torch.bmm(constants, parent_rotation, out=out).reshape(end - start, 3, 11, samples)  # R_p C
        rotation = torch.addcmul(u[:, :, 0:3], s, u[:, :, 3:6], out=rotation_out)
        rotations.append(torch.addcmul(rotation, c, u[:, :, 6:9], out=rotation_out))
        if start == 0:
            origin = u[:, :, 9] if position_out is None else position_out.copy_(u[:, :, 9])
        else:
            origin = torch.add(u[:, :, 9], positions[-1][parent], out=position_out)
        if slide is not None:
            origin = torch.addcmul(origin, slide[start:end, None], u[:, :, 10], out=position_out)
        positions.append(origin)
    root_rotation = torch.eye(3, dtype=sin.dtype, device=sin.device)[None, ..., None].expand(1, 3, 3, samples)
    if rotations_out is None or positions_out is None:
        return torch.cat([*rotations, root_rotation]), torch.cat([*positions, sin.new_zeros(1, 3, samples)])
    rotations_out[joints:].copy_(root_rotation)
    positions_out[joints:].zero_()
    return rotations_out, positions_out


def points(rotations: Tensor, positions: Tensor, frame: Tensor, offsets: Tensor) -> Tensor:
    """``(P, 3, N)`` positions of points fixed at ``offsets`` ``(P, 3, 1)`` in the frames ``frame`` ``(P,)``."""
    return (rotations[frame] * offsets[:, None, :, 0, None]).sum(2) + positions[frame]
