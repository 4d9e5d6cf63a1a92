"""Symmetric block-tridiagonal systems over the frames of sequences: a sequence's Hessian (``least_squares_sequence``,
offline smoothing and its implicit gradient).

The temporal term regularization * sum_f |q_f - q_{f-1}|^2 couples each frame only to its neighbours,
and only joint by joint, so the Hessian of a sequence's cost is block tridiagonal,

    K = [[A_0, B_0, 0, ...], [B_0, A_1, B_1, ...], ..., [..., B_{F-2}, A_{F-1}]],

with ``(D, D)`` diagonal blocks A_f and diagonal off-diagonal blocks B_f = diag(b_f). The block Cholesky
recurrence (block Thomas) C_0 = A_0, C_f = A_f - B_{f-1} C_{f-1}^-1 B_{f-1} factors it in F steps, each one
batched over the sequences, and keeps each C_f^-1 (from its Cholesky factor), so that a solve is products
only; a sequence whose K is not positive definite (a pivot block C_f fails its Cholesky) is reported and
gets the solution 0.

``cyclic_solve`` solves one right-hand side without keeping a factorization, by block cyclic reduction: the odd
frames are eliminated (their pivots' Cholesky factors), which leaves a block-tridiagonal system over the even
frames with dense couplings, and so on, in about log2(F) levels of ops batched over the frames (the recurrence
takes F steps of small ops each); the same elimination in another order, so positive definite exactly where
the recurrence's pivots all are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["BlockTridiagonal", "UnitTridiagonal", "cyclic_solve"]


def cyclic_solve(diagonal: Tensor, coupling: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """``(S, F, D)`` K^-1 ``rhs`` ``(S, F, D)`` (0 for a system whose K is not positive definite) and ``(S,)``
    whether each is, from K's diagonal blocks ``(S, F, D, D)`` (symmetric) and the diagonals of its off-diagonal
    blocks ``coupling`` ``(S, F - 1, D)``, by block cyclic reduction (module docstring)."""
    upper = torch.diag_embed(coupling)  # K[f, f + 1], dense from the first level on
    solution, failed = _reduce(diagonal, upper, rhs)
    definite = failed == 0
    return torch.where(definite[:, None, None], solution, 0.0), definite


def _reduce(diagonal: Tensor, upper: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """One level of ``cyclic_solve`` on blocks A ``(S, n, D, D)``, U ``(S, n - 1, D, D)`` (K[f, f + 1]) and ``rhs``
    ``(S, n, D)``, the rest recursively: the solution and ``(S,)`` how many pivots failed their Cholesky (a failed
    one is replaced by the identity)."""
    frames, dof = rhs.shape[1:]
    identity = torch.eye(dof, dtype=rhs.dtype, device=rhs.device)
    if frames == 1:
        factor, info = torch.linalg.cholesky_ex(diagonal[:, 0])
        factor = torch.where((info == 0)[:, None, None], factor, identity)
        return torch.cholesky_solve(rhs[:, 0, :, None], factor)[:, None, :, 0], info
    odd, last = frames // 2, (frames - 1) // 2  # odd frames; those with an even frame after them
    left, right = upper[:, 0::2], upper[:, 1::2]  # K[2t, 2t + 1] (S, odd, D, D), K[2t + 1, 2t + 2] (S, last, D, D)
    factor, info = torch.linalg.cholesky_ex(diagonal[:, 1::2])  # the odd frames' pivots
    factor = torch.where((info == 0)[..., None, None], factor, identity)
    inverse = torch.cholesky_inverse(factor)
    toward_left = inverse @ left.mT  # A_odd^-1 K[odd, 2t]
    toward_right = inverse[:, :last] @ right  # A_odd^-1 K[odd, 2t + 2]
    own = (inverse @ rhs[:, 1::2, :, None])[..., 0]  # A_odd^-1 r_odd
    reduced = diagonal[:, 0::2].clone()  # the even frames' Schur complement
    reduced[:, :odd] -= left @ toward_left
    reduced[:, 1 : last + 1] -= right.mT @ toward_right
    even_rhs = rhs[:, 0::2].clone()
    even_rhs[:, :odd] -= (left @ own[..., None])[..., 0]
    even_rhs[:, 1 : last + 1] -= (right.mT @ own[:, :last, :, None])[..., 0]
    even, failed = _reduce(reduced, -(left[:, :last] @ toward_right), even_rhs)
    own = own - (toward_left @ even[:, :odd, :, None])[..., 0]
    own[:, :last] -= (toward_right @ even[:, 1 : last + 1, :, None])[..., 0]
    solution = torch.empty_like(rhs)
    solution[:, 0::2], solution[:, 1::2] = even, own
    return solution, failed + (info != 0).sum(1)


@dataclass(frozen=True)
class BlockTridiagonal:
    """The factorization of K (module docstring) of S sequences of F frames of D joints, frames first (each
    frame's blocks of all sequences contiguous: the recurrence's steps read them whole).

    Attributes:
        inverses: F ``(S, D, D)``, C_f^-1, the inverses of the pivot blocks (from their Cholesky factors).
        coupling: ``(F - 1, S, D)`` b_f, the diagonals of the off-diagonal blocks.
        definite: ``(S,)`` bool, whether each sequence's K is positive definite.
    """

    inverses: tuple[Tensor, ...]
    coupling: Tensor
    definite: Tensor

    @classmethod
    def factor(cls, diagonal: Tensor, coupling: Tensor) -> BlockTridiagonal:
        """Factor K from its diagonal blocks ``(S, F, D, D)`` (symmetric) and ``coupling`` ``(S, F - 1, D)``."""
        count, frames, dof = diagonal.shape[:3]
        identity = torch.eye(dof, dtype=diagonal.dtype, device=diagonal.device)
        side = coupling.transpose(0, 1).contiguous()  # (F - 1, S, D)
        outer = side[..., :, None] * side[..., None, :]  # B X B = X_ij b_i b_j for B = diag(b)
        inverses: list[Tensor] = []
        failed: list[Tensor] = []
        pivot = diagonal[:, 0]
        for frame in range(frames):
            if frame:  # C_f = A_f - B C_{f-1}^-1 B
                pivot = torch.addcmul(diagonal[:, frame], inverses[-1], outer[frame - 1], value=-1.0)
            factor, info = torch.linalg.cholesky_ex(pivot)
            failed.append(info)
            if bool(info.any()):  # a pivot that is not definite: the identity goes on in its place
                factor = torch.where((info == 0)[:, None, None], factor, identity)
            inverses.append(torch.cholesky_inverse(factor))
        definite = (
            (torch.stack(failed) == 0).all(0) if failed else torch.ones(count, dtype=torch.bool, device=side.device)
        )
        return cls(tuple(inverses), side, definite)

    def solve(self, rhs: Tensor) -> Tensor:
        """``(S, F, D)`` K^-1 ``rhs`` ``(S, F, D)``; 0 for a sequence whose K is not positive definite."""
        frames = rhs.shape[1]
        inverses, coupling = self.inverses, self.coupling
        forward: list[Tensor] = []  # y_f = rhs_f - B_{f-1} C_{f-1}^-1 y_{f-1}, and z_f = C_f^-1 y_f
        inverse_forward: list[Tensor] = []
        for frame in range(frames):
            value = rhs[:, frame]
            if frame:
                value = torch.addcmul(value, coupling[frame - 1], inverse_forward[-1], value=-1.0)
            forward.append(value)
            inverse_forward.append(torch.bmm(inverses[frame], value[..., None])[..., 0])
        solution = inverse_forward[-1:]  # x_f = C_f^-1 (y_f - B_f x_{f+1}), from the last frame
        for frame in reversed(range(frames - 1)):
            value = torch.addcmul(forward[frame], coupling[frame], solution[-1], value=-1.0)
            solution.append(torch.bmm(inverses[frame], value[..., None])[..., 0])
        return torch.where(self.definite[:, None, None], torch.stack(solution[::-1], 1), 0.0)


@dataclass(frozen=True)
class UnitTridiagonal:
    """K of sequences whose joints fall into units that K does not couple (each frame's block diagonal over the
    units, as the frames' Hessians of units that no residual couples; the temporal coupling joint by joint): one
    ``BlockTridiagonal`` over the S C systems of the C units, each padded to the largest unit's b joints with
    the identity, ``(F b, F b)`` bands in place of ``(F D, F D)``.

    Attributes:
        part: the factorization of the S C systems (sequence by sequence, unit by unit).
        units: ``(b, C)`` long, joint i of each unit, -1 past its own joints.
        definite: ``(S,)`` bool, whether each sequence's K is positive definite (each of its units' is).
    """

    part: BlockTridiagonal
    units: Tensor
    definite: Tensor

    @classmethod
    def factor(cls, diagonal: Tensor, coupling: Tensor, blocks: Sequence[Tensor]) -> UnitTridiagonal:
        """Factor K from its diagonal blocks ``(S, F, D, D)`` (symmetric, zero between units) and ``coupling``
        ``(S, F - 1, D)``, by the units' ``blocks`` (``Units.blocks``: ``(b, k)`` joint i of each of k units)."""
        count, frames = diagonal.shape[:2]
        size = max(joints.shape[0] for joints in blocks)
        units = torch.cat(
            [torch.nn.functional.pad(joints, (0, 0, 0, size - joints.shape[0]), value=-1) for joints in blocks], 1
        )
        real, at = units >= 0, units.clamp_min(0)  # (b, C)
        identity = torch.eye(size, dtype=diagonal.dtype, device=diagonal.device)[..., None]
        block = diagonal[:, :, at[:, None, :], at[None, :, :]]  # (S, F, b, b, C)
        block = torch.where(real[:, None, :] & real[None, :, :], block, identity)  # the padding: the identity
        block = block.permute(0, 4, 1, 2, 3).reshape(-1, frames, size, size)
        side = torch.where(real, coupling[:, :, at], 0.0).permute(0, 3, 1, 2).reshape(-1, frames - 1, size)
        part = BlockTridiagonal.factor(block, side)
        return cls(part, units, part.definite.view(count, -1).all(1))

    def solve(self, rhs: Tensor) -> Tensor:
        """``(S, F, D)`` K^-1 ``rhs`` ``(S, F, D)``; 0 for a sequence whose K is not positive definite."""
        count, frames, dof = rhs.shape
        units = self.units
        real = units >= 0
        size, width = units.shape
        value = torch.where(real, rhs[:, :, units.clamp_min(0)], 0.0).permute(0, 3, 1, 2).reshape(-1, frames, size)
        solution = rhs.new_zeros(count, frames, dof + 1)  # joint D: where the padding goes
        places = torch.where(real, units, dof)
        solution[:, :, places] = self.part.solve(value).view(count, width, frames, size).permute(0, 2, 3, 1)
        return torch.where(self.definite[:, None, None], solution[..., :dof], 0.0)
