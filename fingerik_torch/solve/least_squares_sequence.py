"""Sequences of frames coupled by a temporal term, minimized by the loop of ``least_squares``.

S sequences of F frames of a bounded least-squares problem (its terms read frame s F + f as sample s F + f) and
a sequence's cost

    sum_f C_f(q_f) + regularization * sum_f |q_f - q_{f-1}|^2,    q_{-1} = the sequence's start.

Each sequence is one sample of ``least_squares``' loop, with F D joints (frame after frame): the same damping
per unit, acceptance on the true cost, stopping tests and active set at the limits as every other problem's,
only the structure of the system differs (``Frames``, the loop's ``system``). The frames' costs, gradients,
Gauss-Newton matrices and curvatures come from the loop's own evaluation (``_evaluate``, the frames as
samples), exact (``_Problem.exact``: the robust groups' exact Hessian, so that the steps are Newton's on the
sequence's cost; a sequence couples many frames whose Huber groups past their threshold would otherwise make
them linear). The temporal term adds 2 regularization ((q_f - q_{f-1}) - (q_{f+1} - q_f)) to the gradient and
is diagonal in the joints, so the frames' units stay uncoupled across frames: unit u of a sequence is unit u's
joints in all its frames, and its system is block tridiagonal over the frames, blocks of the unit's size (the
frames' blocks plus 4 regularization I, 2 regularization I at the last frame) and couplings -2 regularization I
between neighbours, solved by the block Cholesky recurrence or, where the blocks are small, by cyclic
reduction (``banded``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import cast

import torch
from torch import Tensor

from ..tree.protocol import KinematicModel
from .banded import BlockTridiagonal, cyclic_solve
from .least_squares import (
    BlockDiagonal,
    LeastSquaresSettings,
    LeastSquaresSolution,
    SelectableTerm,
    Term,
    Units,
    _evaluate,
    _Evaluation,
    _Problem,
    _run,
    make_problem,
    problem_units,
)

__all__ = ["CYCLIC_MAX_ENTRIES", "EVALUATION_FRAMES", "Frames", "Temporal", "solve_sequences", "temporal_band"]

EVALUATION_FRAMES = 2048
"""On the CPU the frames are evaluated in blocks of whole sequences of at most this many frames: the
intermediates (each frame's dense Jacobian and Gauss-Newton rows) then stay in the cache."""

CYCLIC_MAX_ENTRIES = 512
"""A block's bands are solved by cyclic reduction (``banded.cyclic_solve``: about log2(F) levels of ops batched
over the frames) where its systems' blocks hold at most this many entries in all (k S b^2), else by the block
Cholesky recurrence (``banded.BlockTridiagonal``: F steps): the recurrence's cost is its F steps' per-op overhead
where the blocks are small, the reduction's its larger products where they are not (120 frames, one thread:
4.5-4.8x faster for 16 systems of 1 joint or 8 of 2, 1.5-2.1x for 256-576 entries, even at 400 (16 of 5), 0.84x
at 1024 (64 of 4), 0.7x for 16 of 16)."""


def _cat(blocks: list[list[Tensor]]) -> list[Tensor]:
    """Each block of several evaluations' ``blocks`` (samples last) one after the other."""
    return [torch.cat(parts, -1) for parts in zip(*blocks, strict=True)]


def temporal_band(regularization: float, frames: int, like: Tensor) -> tuple[Tensor, float]:
    """The Hessian of regularization * sum_f |q_f - q_{f-1}|^2 over a sequence's ``frames`` frames, block tridiagonal
    and the same for every joint: its diagonal ``(F,)`` (dtype and device of ``like``), 4 regularization, 2 at the
    last frame (the terms that hold frame f: to f - 1, or the start, and to f + 1), and its coupling between
    neighbours, -2 regularization."""
    diagonal = like.new_full((frames,), 2.0 * regularization)
    diagonal[:-1] *= 2.0
    return diagonal, -2.0 * regularization


@dataclass(frozen=True)
class Temporal:
    """The temporal term regularization * sum_f |q_f - q_{f-1}|^2 of S sequences, q_{-1} = ``start`` ``(S, D)``."""

    start: Tensor
    regularization: float

    def select(self, index: Tensor) -> Temporal:
        """The term of the sequences ``index``."""
        return Temporal(self.start[index], self.regularization)

    def steps(self, theta: Tensor) -> Tensor:
        """``(S, F, D)`` q_f - q_{f-1} of joints ``(S, F, D)``."""
        return theta - torch.cat((self.start[:, None], theta[:, :-1]), 1)

    def cost(self, theta: Tensor) -> Tensor:
        """``(S, F)`` regularization * |q_f - q_{f-1}|^2 at joints ``(S, F, D)``."""
        return self.regularization * self.steps(theta).square().sum(-1)

    def gradient(self, theta: Tensor) -> Tensor:
        """``(S, F, D)`` the term's gradient at joints ``(S, F, D)``: 2 regularization ((q_f - q_{f-1}) -
        (q_{f+1} - q_f)), the second part 0 at the last frame."""
        step = self.steps(theta)
        ahead = torch.cat((step[:, 1:], torch.zeros_like(step[:, :1])), 1)
        return 2.0 * self.regularization * (step - ahead)


@dataclass(frozen=True)
class Frames(BlockDiagonal):
    """The structure of a sequence's system (module docstring): ``frames`` frames of the frames' ``problem``, the
    loop's terms being the frames' terms and a ``Temporal`` of weight ``regularization`` last. A block of k units
    ``(F, b, b, k, S)`` holds each frame's ``(b, b)`` blocks (samples last); its vectors are ``(F b, k, S)``, frame
    after frame."""

    frames: int
    problem: _Problem
    regularization: float
    compact_min = 1  # a sample is F frames: finished sequences leave the working set

    def evaluate(self, problem: _Problem, terms: Sequence[Term], theta: Tensor, shared: bool = False) -> _Evaluation:
        """The sequences' ``_Evaluation`` at joints ``(S, F D)``: each unit's cost over the frames with the temporal
        term's, the gradient, the frames' blocks plus the temporal term's diagonal, all frames' tolerance tests
        and the frames' squared distances one after the other; on the CPU in blocks of whole sequences of at most
        ``EVALUATION_FRAMES`` frames (at least one sequence)."""
        count = theta.shape[0]
        per = max(1, EVALUATION_FRAMES // self.frames)
        if theta.device.type != "cpu" or count <= per:
            return self._sequences(terms, theta)
        parts = [
            self._sequences(self.select(terms, index), theta[index])
            for index in torch.arange(count, device=theta.device).split(per)
        ]
        curvature = None if parts[0].curvature is None else _cat([cast(list[Tensor], p.curvature) for p in parts])
        return _Evaluation(
            torch.cat([part.cost for part in parts]),
            torch.cat([part.gradient for part in parts]),
            _cat([part.normal for part in parts]),
            curvature,
            torch.cat([part.met for part in parts]),
            torch.cat([part.squares for part in parts]),
        )

    def _sequences(self, terms: Sequence[Term], theta: Tensor) -> _Evaluation:
        """``evaluate`` in one pass."""
        *frame_terms, temporal = terms
        assert isinstance(temporal, Temporal)
        count, frames = theta.shape[0], self.frames
        units = self.problem.units
        joints = theta.view(count, frames, -1)
        at = _evaluate(self.problem, frame_terms, joints.reshape(count * frames, -1))
        cost = at.cost.reshape(count, frames, -1).sum(1) + units.reduce(
            temporal.regularization * temporal.steps(joints).square().sum(1), "sum"
        )
        gradient = (at.gradient.reshape(joints.shape) + temporal.gradient(joints)).reshape(count, -1)
        edges = temporal_band(temporal.regularization, frames, theta)[0]
        normal = []
        for block in at.normal:
            own = self._by_frames(block, count).clone()
            own.diagonal(dim1=1, dim2=2).add_(edges[:, None, None, None])
            normal.append(own)
        curvature = None if at.curvature is None else [self._by_frames(block, count) for block in at.curvature]
        met = at.met.reshape(count, frames, -1).all(1)
        return _Evaluation(cost, gradient, normal, curvature, met, at.squares.reshape(count, -1))

    def _by_frames(self, block: Tensor, count: int) -> Tensor:
        """``(F, b, b, k, S)`` of the frames' block ``(b, b, k, S F)``."""
        size, _, width = block.shape[:3]
        return block.view(size, size, width, count, self.frames).permute(4, 0, 1, 2, 3)

    def select(self, terms: Sequence[Term], index: Tensor) -> list[Term]:
        """The terms of the sequences ``index``: their frames' and the temporal term's."""
        *frame_terms, temporal = terms
        assert isinstance(temporal, Temporal)
        rows = (index[:, None] * self.frames + torch.arange(self.frames, device=index.device)).flatten()
        chosen: list[Term] = [cast(SelectableTerm, term).select(rows) for term in frame_terms]
        return [*chosen, cast(Term, temporal.select(index))]

    def diagonal(self, block: Tensor) -> Tensor:
        """``(F b, k, S)`` the diagonal of a block ``(F, b, b, k, S)``."""
        frames, size = block.shape[:2]
        return block.diagonal(dim1=1, dim2=2).permute(0, 3, 1, 2).reshape(frames * size, *block.shape[3:])

    def solve(
        self,
        matrix: Tensor,
        gradient: Tensor,
        moved: Tensor | None,
        free: Tensor,
        shift: Tensor,
        test: bool = False,
        systems: int | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """The free joints' step ``(F b, k, S)`` of a block of k units: the band of ``matrix`` ``(F, b, b, k, S)`` and
        the couplings restricted to the ``free`` joints plus the damping ``shift`` (1 on the held joints) against
        the gradient given the held joints' ``moved`` (or None), all ``(F b, k, S)``; 0 where the band is not
        positive definite, and with ``test`` ``(k, S)`` whether each is, else None (``systems``: unused, the
        recurrence rounds each system alike)."""
        frames, size, _, width, count = matrix.shape
        coupling = temporal_band(self.regularization, frames, matrix)[1]

        def by_frames(values: Tensor) -> Tensor:  # (F, b, k, S)
            return values.view(frames, size, width, count)

        own_gradient = by_frames(gradient)
        if moved is not None:  # the band times the held joints' move
            move = by_frames(moved)
            neighbours = torch.zeros_like(move)
            neighbours[1:] += move[:-1]
            neighbours[:-1] += move[1:]
            own_gradient = own_gradient + (matrix * move[:, None]).sum(2) + coupling * neighbours
        own_free = by_frames(free)
        system = matrix * (own_free[:, :, None] * own_free[:, None, :])
        system.diagonal(dim1=1, dim2=2).add_(by_frames(shift).permute(0, 2, 3, 1))
        band = coupling * own_free[:-1] * own_free[1:]  # (F - 1, b, k, S)
        blocks = system.permute(3, 4, 0, 1, 2).reshape(width * count, frames, size, size)
        couplings = band.permute(2, 3, 0, 1).reshape(width * count, frames - 1, size)
        rhs = (-own_gradient * own_free).permute(2, 3, 0, 1).reshape(width * count, frames, size)
        if width * count * size * size <= CYCLIC_MAX_ENTRIES:
            solution, definite = cyclic_solve(blocks, couplings, rhs)
        else:
            factored = BlockTridiagonal.factor(blocks, couplings)
            solution, definite = factored.solve(rhs), factored.definite
        step = solution.view(width, count, frames, size).permute(2, 3, 0, 1).reshape(gradient.shape)
        return step, definite.view(width, count) if test else None


def solve_sequences(
    model: KinematicModel,
    terms: Sequence[Term],
    initial: Tensor,
    start: Tensor,
    regularization: float,
    lower: Tensor,
    upper: Tensor,
    *,
    held: Tensor | None = None,
    settings: LeastSquaresSettings | None = None,
    units: Tensor | None = None,
) -> LeastSquaresSolution:
    """Minimize each sequence's cost (module docstring) inside ``lower`` <= q <= ``upper``, from ``initial``.

    Args:
        model, terms: as ``solve_least_squares``'s, the terms over the S F frames (frame f of sequence s at
            s F + f), selectable (``SelectableTerm``).
        initial: ``(S, F, D)`` the starting joints (projected onto the limits).
        start: ``(S, D)`` q_{-1}, the joints before each sequence's first frame.
        regularization: the temporal term's weight, > 0.
        lower, upper: ``(D,)`` the limits; held: ``(D,)`` bool, joints held at their initial value.
        settings: ``LeastSquaresSettings`` (each sequence's unit stops on its tests).
        units: ``(D,)`` the frames' unit labels (None: ``units_of``).

    Returns:
        ``LeastSquaresSolution`` of the S sequences: theta ``(S, F D)``, frame after frame, its cost, iterations,
        convergence and held joints per sequence, ``unit`` ``(F D,)`` each joint's unit.
    """
    settings = settings or LeastSquaresSettings()
    count, frames, dof = initial.shape
    if not regularization > 0.0:
        raise ValueError(f"regularization must be > 0 (0: the frames are independent), got {regularization!r}")
    if not all(hasattr(term, "select") for term in terms):
        raise ValueError("the frames' terms must be selectable (SelectableTerm: LinkResidual, JointResidual)")
    device = initial.device
    split, tip_unit, groups = problem_units(model, terms, dof, device, settings, units)
    with torch.no_grad():
        theta = torch.minimum(torch.maximum(initial.detach(), lower), upper)
        frame_problem = make_problem(model, terms, theta.reshape(-1, dof), settings, split, tip_unit, groups)
        frame_problem = replace(frame_problem, exact=True)  # the robust groups' exact Hessian: Newton's steps
        across = Units.of(split.joint_unit.repeat(frames).tolist(), device)  # unit u: its joints in every frame
        system = Frames(frames, frame_problem, regularization)
        problem = replace(
            frame_problem,
            units=across,
            judged_units=frame_problem.judged_units.repeat(frames),
            floats=None,
            system=system,
        )
        # the loop hands its terms to ``Frames`` only (``evaluate``, ``select``): the temporal term rides with them
        every = [*terms, cast(Term, Temporal(start.detach(), regularization))]
        sequence_held = None if held is None else held.repeat(frames)
        return _run(
            problem,
            every,
            theta.reshape(count, frames * dof),
            lower.repeat(frames),
            upper.repeat(frames),
            sequence_held,
            settings,
        )
