"""Sequences through the least-squares loop: the frames' system (``Frames``) against a dense solve, a sequence of one
frame against the same frame with a joint term, a longer sequence's minimum checked by autograd, and the band's cyclic
reduction against its recurrence."""

from dataclasses import replace

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.solve.banded import BlockTridiagonal, cyclic_solve
from fingerik_torch.solve.least_squares import (
    JointResidual,
    LeastSquaresSettings,
    LinkResidual,
    _evaluate,
    make_problem,
    problem_cost,
    problem_units,
    solve_least_squares,
)
from fingerik_torch.solve.least_squares_sequence import Frames, Temporal, solve_sequences
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("frames", [1, 2, 3, 8, 13])
@pytest.mark.parametrize("dof", [1, 3])
def test_cyclic_reduction_equals_the_recurrence(frames, dof):
    """The band solved by cyclic reduction equals the block Cholesky recurrence's solve, float64, for frame counts
    odd and even; a system that is not positive definite is reported by both and gets 0."""
    generator = torch.Generator().manual_seed(frames * 10 + dof)
    count = 4
    blocks = torch.randn(count, frames, dof, dof, generator=generator, dtype=torch.float64)
    diagonal = blocks @ blocks.mT + 3.0 * torch.eye(dof, dtype=torch.float64)
    coupling = -torch.rand(count, frames - 1, dof, generator=generator, dtype=torch.float64)
    rhs = torch.randn(count, frames, dof, generator=generator, dtype=torch.float64)
    solution, definite = cyclic_solve(diagonal, coupling, rhs)
    recurrence = BlockTridiagonal.factor(diagonal, coupling)
    torch.testing.assert_close(solution, recurrence.solve(rhs), atol=1e-13, rtol=1e-12)
    assert bool(definite.all())
    diagonal[2, frames // 2] = -diagonal[2, frames // 2]
    solution, definite = cyclic_solve(diagonal, coupling, rhs)
    assert (
        definite.tolist() == BlockTridiagonal.factor(diagonal, coupling).definite.tolist() == [True, True, False, True]
    )
    assert bool((solution[2] == 0).all())


def test_frames_solve_equals_the_dense_band():
    """A block of k units over F frames, some joints held (their move given), solved by the band's recurrence,
    equals the dense solve of the same system, float64; a unit whose band is not definite gets 0."""
    generator = torch.Generator().manual_seed(7)
    frames, size, width, count, weight = 5, 3, 2, 4, 0.3
    shape = (frames, size, size, width, count)
    root = torch.randn(shape, generator=generator, dtype=torch.float64)
    matrix = torch.einsum("fiakn,fjakn->fijkn", root, root)  # each frame's block positive semidefinite
    matrix.diagonal(dim1=1, dim2=2).add_(4.0 * weight)  # and the temporal term's: the band is positive definite
    gradient = torch.randn(frames * size, width, count, generator=generator, dtype=torch.float64)
    free = (torch.rand(frames * size, width, count, generator=generator) > 0.25).to(torch.float64)
    moved = torch.randn(frames * size, width, count, generator=generator, dtype=torch.float64) * (1.0 - free)
    shift = 0.1 * free + (1.0 - free)
    system = Frames(frames, None, weight)  # the problem is read by ``evaluate`` only
    step, definite = system.solve(matrix, gradient, moved, free, shift, test=True)
    assert definite is not None and bool(definite.all())
    for unit in range(width):
        for sample in range(count):
            whole = torch.zeros(frames * size, frames * size, dtype=torch.float64)
            for frame in range(frames):
                rows = slice(frame * size, (frame + 1) * size)
                whole[rows, rows] = matrix[frame, :, :, unit, sample]
                if frame + 1 < frames:
                    after = slice((frame + 1) * size, (frame + 2) * size)
                    whole[rows, after] = whole[after, rows] = -2.0 * weight * torch.eye(size, dtype=torch.float64)
            own = free[:, unit, sample]
            rhs = -(gradient[:, unit, sample] + whole @ moved[:, unit, sample]) * own
            reduced = whole * own[:, None] * own[None, :] + torch.diag(shift[:, unit, sample])
            expected = torch.linalg.solve(reduced, rhs)
            torch.testing.assert_close(step[:, unit, sample], expected, atol=1e-12, rtol=1e-10)
    broken = matrix.clone()
    broken[2, 0, 0, 1, 3] = -50.0
    step, definite = system.solve(broken, gradient, None, torch.ones_like(free), torch.full_like(free, 1e-3), True)
    assert definite is not None and definite.tolist()[1][3] is False and int(definite.sum()) == width * count - 1
    assert bool((step[:, 1, 3] == 0).all())


def _tips_problem(model, count, frames, seed, huber=0.01):
    lower, upper = model.limits.unbind(-1)
    generator = torch.Generator().manual_seed(seed)
    q = random_inside(lower, upper, (count * frames,), generator)
    tips = torch.arange(len(model.tip_names))
    targets = model(q) + 0.01 * torch.randn(count * frames, tips.numel(), 3, generator=generator, dtype=q.dtype)
    term = LinkResidual(tips, None, targets, torch.ones(count * frames, tips.numel(), dtype=q.dtype), huber=huber)
    start = random_inside(lower, upper, (count,), generator)
    return term, start, lower, upper


@pytest.mark.parametrize("hand", ["hand16", "shadow_like"])  # four units; one
def test_one_frame_sequence_is_the_frame_with_a_joint_term(hand):
    """A sequence of one frame costs C(q) + w |q - start|^2: the loop on it reaches what the same loop reaches on
    the frame with a ``JointResidual`` toward the start (quadratic terms: the same steps, another linear algebra)."""
    model = load_hand(hand)
    count, weight = 20, 0.05
    term, start, lower, upper = _tips_problem(model, count, 1, seed=3, huber=None)
    settings = LeastSquaresSettings(cost_tolerance=0.0, gradient_tolerance=1e-12)
    initial = model.limits.mean(-1).expand(count, -1)
    sequence = solve_sequences(model, [term], initial[:, None], start, weight, lower, upper, settings=settings)
    frame = solve_least_squares(model, [term, JointResidual(start, weight)], initial, lower, upper, settings=settings)
    assert bool(sequence.converged.all()) and bool(frame.converged.all())
    torch.testing.assert_close(sequence.cost, frame.cost, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(sequence.theta, frame.theta, atol=1e-6, rtol=0.0)


@pytest.mark.parametrize("hand", ["hand16", "shadow_like"])  # the units' blocks; one unit's exact Hessian
def test_sequence_is_a_minimum_inside_the_limits(hand):
    """Sequences of several frames on robust terms: inside the limits, and the sequence's projected gradient
    (autograd of the frames' costs and the temporal term) vanishes: 0 on the free joints, outward on a bound."""
    model = load_hand(hand)
    count, frames, weight = 3, 6, 0.02
    term, start, lower, upper = _tips_problem(model, count, frames, seed=5)
    settings = LeastSquaresSettings(cost_tolerance=0.0, gradient_tolerance=1e-10)
    initial = model.limits.mean(-1).expand(count, frames, -1)
    solution = solve_sequences(model, [term], initial, start, weight, lower, upper, settings=settings)
    assert bool(solution.converged.all())
    theta = solution.theta.view(count, frames, -1)
    assert bool(((theta >= lower) & (theta <= upper)).all())
    joints = theta.detach().clone().requires_grad_(True)
    flat = joints.flatten(0, 1)
    total = problem_cost([term], model(flat), flat).sum() + Temporal(start, weight).cost(joints).sum()
    gradient = torch.autograd.grad(total, joints)[0]
    outward = ((theta <= lower) & (gradient > 0)) | ((theta >= upper) & (gradient < 0))
    assert float(torch.where(outward, 0.0, gradient).abs().max()) < 1e-8
    torch.testing.assert_close(solution.cost, _costs(model, term, theta, start, weight), atol=1e-13, rtol=1e-12)


def _costs(model, term, theta, start, weight):
    count, frames = theta.shape[:2]
    flat = theta.flatten(0, 1)
    data = problem_cost([term], model(flat), flat).view(count, frames).sum(-1)
    return data + Temporal(start, weight).cost(theta).sum(-1)


@pytest.mark.parametrize("hand", ["hand16", "allegro_like"])
@pytest.mark.parametrize("per_coordinate", [False, True])
def test_exact_blocks_equal_the_dense_exact_matrix(hand, per_coordinate):
    """The units' blocks of the robust groups' exact Gauss-Newton part (``exact``, on the structural nonzeros) equal
    the blocks of the dense one, and differ from the plain Gauss-Newton blocks where groups are past the threshold,
    with and without an origin link."""
    model = load_hand(hand)
    lower, upper = model.limits.unbind(-1)
    generator = torch.Generator().manual_seed(1)
    q = random_inside(lower, upper, (12,), generator)
    tips = torch.arange(len(model.tip_names))
    links = model(q)
    targets = links[:, 2:3] - links[:, 1:2] + 0.03 * torch.randn(12, 1, 3, generator=generator, dtype=q.dtype)
    weight = torch.rand(12, 1, generator=generator, dtype=q.dtype)
    vectors = LinkResidual(tips[2:3], tips[1:2], targets, weight, 0.02, per_coordinate)  # joins two fingers' units
    noisy = links + 0.03 * torch.randn(links.shape, generator=generator, dtype=q.dtype)
    reach = LinkResidual(tips, None, noisy, torch.ones(12, tips.numel(), dtype=q.dtype), 0.01, per_coordinate)
    terms = [vectors, reach]
    settings = LeastSquaresSettings()
    split, tip_unit, groups = problem_units(model, terms, model.dof, q.device, settings)
    problem = make_problem(model, terms, q, settings, split, tip_unit, groups)
    assert split.count > 1 and problem.block_rows is not None
    at = random_inside(lower, upper, (12,), generator)
    blocks = _evaluate(replace(problem, exact=True), terms, at).normal
    dense = _evaluate(replace(problem, exact=True, block_rows=None, entries=False), terms, at).normal
    plain = _evaluate(problem, terms, at).normal
    for block, reference in zip(blocks, dense, strict=True):
        torch.testing.assert_close(block, reference, atol=1e-14, rtol=1e-12)
    assert max(float((a - b).abs().max()) for a, b in zip(blocks, plain, strict=True)) > 1e-3
