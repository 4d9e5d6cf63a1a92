"""Batched solves of many small symmetric positive definite systems, the linear algebra of each LM step.

LAPACK solves a batch of small matrices one call per matrix (about 0.5 to 3 us each on a CPU core
for sizes 4 to 16), which dominates a Levenberg-Marquardt step of a hand. For blocks of up to
``UNROLLED_MAX`` unknowns the Cholesky factorization and both substitutions are instead unrolled
into elementwise ops over the batch, laid out batch-last so that every op runs over one contiguous
vector (about 60 ns per 4 x 4 system); a 2 x 2 block by Cramer's rule, fewer ops still. Larger blocks,
and tiny batches (where the unrolled ops' per-op overhead dominates), go to ``torch.linalg.cholesky_ex``.
"""

from __future__ import annotations

import functools
import operator

import torch
from torch import Tensor

from ..kinematics import solve_2x2

__all__ = ["UNROLLED_MAX", "solve_spd"]

UNROLLED_MAX = 8
_UNROLLED_MIN_BATCH = 64


def solve_spd(matrix: Tensor, rhs: Tensor, systems: int | None = None) -> Tensor:
    """``matrix^-1 rhs`` for symmetric positive definite systems laid out samples last: ``matrix``
    ``(b, b, *batch)``, ``rhs`` and the solution ``(b, *batch)``; ``systems``: the size of the batch that
    picks the method (default: this one's), so that some systems of a batch round as the whole batch would.

    A system that is not positive definite to working precision gets the solution 0 (in the LM
    step: the step is rejected and the damping grows), so the result is finite for finite inputs.
    """
    size, batch = matrix.shape[0], matrix.shape[2:]
    if size == 2:
        return _solve_2x2(matrix, rhs)
    if size <= UNROLLED_MAX and (rhs[0].numel() if systems is None else systems) >= _UNROLLED_MIN_BATCH:
        return _unrolled_cholesky_solve(matrix, rhs)
    stacked = matrix.reshape(size, size, -1).permute(2, 0, 1)  # (B, b, b)
    factor, info = torch.linalg.cholesky_ex(stacked)
    definite = info == 0
    if matrix.device.type != "cpu" or not bool(definite.all()):  # the identity in place of a failed factor
        factor = torch.where(definite[:, None, None], factor, torch.eye(size, dtype=matrix.dtype, device=matrix.device))
    solution = torch.cholesky_solve(rhs.reshape(size, -1).T[..., None], factor)[..., 0]  # (B, b)
    return torch.where(definite[:, None], solution, 0.0).T.reshape(size, *batch)


def _solve_2x2(matrix: Tensor, rhs: Tensor) -> Tensor:
    """``(2, *batch)`` solution of ``matrix`` ``(2, 2, *batch)`` and ``rhs`` ``(2, *batch)`` by Cramer's rule
    (``kinematics.solve_2x2``)."""
    (a, b), (_, c) = matrix
    first, second, determinant = solve_2x2(a, b, b, c, rhs[0], rhs[1])
    definite = (a > 0.0) & (determinant > 0.0)
    return torch.where(definite, torch.stack((first, second)), 0.0)


def _unrolled_cholesky_solve(matrix: Tensor, rhs: Tensor) -> Tensor:
    """``(b, *batch)`` solution of ``matrix`` ``(b, b, *batch)`` and ``rhs`` ``(b, *batch)`` (A = L L^T; each
    ``x - a b`` one ``addcmul``, and L's diagonal kept as its inverse only: the substitutions divide by it)."""
    size = matrix.shape[0]
    entries = [row.unbind(0) for row in matrix.unbind(0)]  # entries[i][j] = A_ij: views made once
    right = rhs.unbind(0)
    lower: list[list[Tensor]] = [[] for _ in range(size)]  # lower[i][k] = L_ik, k < i
    inverse_pivot: list[Tensor] = []  # 1 / L_jj
    positive: list[Tensor] = []  # L_jj^2 > 0
    for j in range(size):
        pivot = entries[j][j]
        for k in range(j):
            pivot = torch.addcmul(pivot, lower[j][k], lower[j][k], value=-1.0)
        positive.append(pivot > 0.0)
        inverse_pivot.append(torch.where(positive[j], pivot, 1.0).rsqrt())
        for i in range(j + 1, size):
            entry = entries[i][j]
            for k in range(j):
                entry = torch.addcmul(entry, lower[i][k], lower[j][k], value=-1.0)
            lower[i].append(entry * inverse_pivot[j])
    forward: list[Tensor] = []  # L y = rhs
    for j in range(size):
        value = right[j]
        for k in range(j):
            value = torch.addcmul(value, lower[j][k], forward[k], value=-1.0)
        forward.append(value * inverse_pivot[j])
    solution: list[Tensor] = [right[0]] * size  # L^T x = y
    for j in reversed(range(size)):
        value = forward[j]
        for k in range(j + 1, size):
            value = torch.addcmul(value, lower[k][j], solution[k], value=-1.0)
        solution[j] = value * inverse_pivot[j]
    return torch.where(functools.reduce(operator.and_, positive), torch.stack(solution), 0.0)
