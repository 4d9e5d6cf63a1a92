"""Symmetric block-tridiagonal systems over the frames of sequences: the Hessian of offline smoothing.

The temporal term regularization * sum_f |q_f - q_{f-1}|^2 couples each frame only to its neighbours,
and only joint by joint, so the Hessian of a sequence's cost is block tridiagonal,

    K = [[A_0, B_0, 0, ...], [B_0, A_1, B_1, ...], ..., [..., B_{F-2}, A_{F-1}]],

with ``(D, D)`` diagonal blocks A_f and diagonal off-diagonal blocks B_f = diag(b_f). The block Cholesky
recurrence (block Thomas) C_0 = A_0, C_f = A_f - B_{f-1} C_{f-1}^-1 B_{f-1} factors it in F steps, each one
batched over the sequences, and keeps each C_f^-1 (from its Cholesky factor), so that a solve is products
only; a sequence whose K is not positive definite (a pivot block C_f fails its Cholesky) is reported and
gets the solution 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["BlockTridiagonal"]


@dataclass(frozen=True)
class BlockTridiagonal:
    """The factorization of K (module docstring) of S sequences of F frames of D joints.

    Attributes:
        inverses: ``(S, F, D, D)`` C_f^-1, the inverses of the pivot blocks (from their Cholesky factors).
        coupling: ``(S, F - 1, D)`` b_f, the diagonals of the off-diagonal blocks.
        definite: ``(S,)`` bool, whether each sequence's K is positive definite.
    """

    inverses: Tensor
    coupling: Tensor
    definite: Tensor

    @classmethod
    def factor(cls, diagonal: Tensor, coupling: Tensor) -> BlockTridiagonal:
        """Factor K from its diagonal blocks ``(S, F, D, D)`` (symmetric) and ``coupling`` ``(S, F - 1, D)``."""
        count, frames, dof = diagonal.shape[:3]
        identity = torch.eye(dof, dtype=diagonal.dtype, device=diagonal.device)
        definite = torch.ones(count, dtype=torch.bool, device=diagonal.device)
        inverses: list[Tensor] = []
        pivot = diagonal[:, 0]
        for frame in range(frames):
            if frame:  # C_f = A_f - B C_{f-1}^-1 B, B = diag(b): (C^-1)_ij b_i b_j
                side = coupling[:, frame - 1]
                pivot = diagonal[:, frame] - inverses[-1] * side[:, :, None] * side[:, None, :]
            factor, info = torch.linalg.cholesky_ex(pivot)
            definite &= info == 0
            inverses.append(torch.cholesky_inverse(torch.where((info == 0)[:, None, None], factor, identity)))
        return cls(torch.stack(inverses, 1), coupling, definite)

    def solve(self, rhs: Tensor) -> Tensor:
        """``(S, F, D)`` K^-1 ``rhs`` ``(S, F, D)``; 0 for a sequence whose K is not positive definite."""
        frames = rhs.shape[1]
        inverses = self.inverses.unbind(1)

        def apply(frame: int, value: Tensor) -> Tensor:  # C_f^-1 value
            return (inverses[frame] * value[:, None, :]).sum(-1)

        forward: list[Tensor] = []  # y_f = rhs_f - B_{f-1} C_{f-1}^-1 y_{f-1}
        for frame in range(frames):
            value = rhs[:, frame]
            if frame:
                value = value - self.coupling[:, frame - 1] * apply(frame - 1, forward[-1])
            forward.append(value)
        solution: list[Tensor] = [rhs[:, 0]] * frames  # x_f = C_f^-1 (y_f - B_f x_{f+1})
        for frame in reversed(range(frames)):
            value = forward[frame]
            if frame < frames - 1:
                value = value - self.coupling[:, frame] * solution[frame + 1]
            solution[frame] = apply(frame, value)
        return torch.where(self.definite[:, None, None], torch.stack(solution, 1), 0.0)
