"""Offline retargeting: the block-tridiagonal solve, the smoothed sequence's minimum and its implicit
gradient."""

from __future__ import annotations

import pytest
import torch

from fingerik_torch.solve.banded import BlockTridiagonal, UnitTridiagonal
from fingerik_torch.solve.least_squares import Units, problem_cost
from fingerik_torch.status import Status

from conftest import COUPLED_TIPS, HUMAN_TIPS, tip_motion, tip_vectors


def test_block_tridiagonal_solve_equals_the_dense_solve():
    generator = torch.Generator().manual_seed(3)
    count, frames, dof = 3, 7, 4
    blocks = torch.randn(count, frames, dof, dof, generator=generator, dtype=torch.float64)
    diagonal = blocks @ blocks.mT + 3.0 * torch.eye(dof, dtype=torch.float64)
    coupling = -torch.rand(count, frames - 1, dof, generator=generator, dtype=torch.float64)
    rhs = torch.randn(count, frames, dof, generator=generator, dtype=torch.float64)
    dense = torch.zeros(count, frames * dof, frames * dof, dtype=torch.float64)
    for f in range(frames):
        dense[:, f * dof : (f + 1) * dof, f * dof : (f + 1) * dof] = diagonal[:, f]
        if f < frames - 1:
            band = torch.diag_embed(coupling[:, f])
            dense[:, f * dof : (f + 1) * dof, (f + 1) * dof : (f + 2) * dof] = band
            dense[:, (f + 1) * dof : (f + 2) * dof, f * dof : (f + 1) * dof] = band
    system = BlockTridiagonal.factor(diagonal, coupling)
    expected = torch.linalg.solve(dense, rhs.reshape(count, -1, 1))[..., 0].reshape(count, frames, dof)
    torch.testing.assert_close(system.solve(rhs), expected, atol=1e-12, rtol=1e-10)
    assert bool(system.definite.all())
    indefinite = diagonal.clone()
    indefinite[1, 3] = -indefinite[1, 3]
    broken = BlockTridiagonal.factor(indefinite, coupling)
    assert broken.definite.tolist() == [True, False, True]
    assert bool((broken.solve(rhs)[1] == 0).all())


def test_unit_tridiagonal_solve_equals_the_whole_solve():
    """Units that K does not couple (joints 0 and 3, 1 and 4, 2 alone: blocks of sizes 2 and 1) solved unit by unit
    equal the whole band's solve; a unit that is not definite makes its whole sequence so."""
    generator = torch.Generator().manual_seed(5)
    count, frames, dof = 3, 6, 5
    units = Units.of([0, 1, 2, 0, 1], torch.device("cpu"))
    same = torch.tensor([0, 1, 2, 0, 1])
    blocks = torch.randn(count, frames, dof, dof, generator=generator, dtype=torch.float64)
    mask = (same[:, None] == same[None, :]).to(torch.float64)
    diagonal = (blocks @ blocks.mT + 3.0 * torch.eye(dof, dtype=torch.float64)) * mask  # zero between units
    coupling = -torch.rand(count, frames - 1, dof, generator=generator, dtype=torch.float64)
    rhs = torch.randn(count, frames, dof, generator=generator, dtype=torch.float64)
    whole = BlockTridiagonal.factor(diagonal, coupling)
    split = UnitTridiagonal.factor(diagonal, coupling, units.blocks)
    torch.testing.assert_close(split.solve(rhs), whole.solve(rhs), atol=1e-13, rtol=1e-12)
    assert bool(split.definite.all())
    indefinite = diagonal.clone()
    indefinite[2, 4, 2, 2] = -5.0  # joint 2 (a unit of its own) of sequence 2
    broken = UnitTridiagonal.factor(indefinite, coupling, units.blocks)
    assert broken.definite.tolist() == [True, True, False]
    solution = broken.solve(rhs)
    assert bool((solution[2] == 0).all())
    torch.testing.assert_close(solution[:2], whole.solve(rhs)[:2], atol=1e-13, rtol=1e-12)


def _sequence_cost(retargeter, keypoints, theta):
    count, frames = keypoints.shape[:2]
    valid = torch.ones(count * frames, dtype=torch.bool)
    flat = theta.flatten(0, 1)
    terms = retargeter.objective.terms(keypoints.flatten(0, 1), valid, None)
    data = problem_cost(terms, retargeter.model(flat), flat).view(count, frames).sum(-1)
    start = retargeter.default_initial(theta.dtype).expand(count, -1)
    path = torch.cat((start[:, None], theta), 1)
    return data + retargeter.regularization * path.diff(dim=1).square().sum((1, 2))


def test_smoothed_sequence_is_a_minimum_inside_the_limits(coupled_hand):
    """Offline smoothing minimizes each sequence's cost: no joint moved alone (inside its limits) lowers it,
    and it is not above the causal answer's or the independent frames' (to the solver's own tolerance)."""
    keypoints = tip_motion(coupled_hand, 12, (2,), seed=1, noise=0.004)[1]
    retargeter = tip_vectors(coupled_hand, regularization=4e-2, cost_tolerance=0.0)
    result = retargeter.retarget(keypoints, causal=False)
    assert bool((result.status == Status.SOLVED).all())
    limits = retargeter.limits
    assert bool(((result.theta >= limits[:, 0]) & (result.theta <= limits[:, 1])).all())
    best = _sequence_cost(retargeter, keypoints, result.theta)
    causal = _sequence_cost(retargeter, keypoints, retargeter.retarget(keypoints, causal=True).theta)
    independent = tip_vectors(coupled_hand, regularization=0.0).retarget(keypoints, causal=False).theta
    assert bool((best <= causal + 1e-12).all())
    assert bool((best <= _sequence_cost(retargeter, keypoints, independent) + 1e-12).all())
    for frame, joint in [(0, 0), (5, 3), (11, coupled_hand.dof - 1)]:
        for step in (1e-4, -1e-4):
            moved = result.theta.clone()
            moved[:, frame, joint] = (moved[:, frame, joint] + step).clamp(limits[joint, 0], limits[joint, 1])
            assert bool((_sequence_cost(retargeter, keypoints, moved) >= best - 1e-13).all())


@pytest.mark.slow
def test_smoothed_gradcheck(coupled_hand):
    """The implicit gradient through the smoothed sequence (the block-tridiagonal Hessian) against finite
    differences of the solver, float64."""
    keypoints = tip_motion(coupled_hand, 3, seed=11, noise=0.003)[1]
    retargeter = tip_vectors(
        coupled_hand, regularization=4e-2, cost_tolerance=0.0, step_tolerance=1e-15, gradient_tolerance=1e-15
    )
    used = keypoints[:, [8]].clone().requires_grad_(True)

    def function(points):
        full = keypoints.clone()
        full[:, [8]] = points
        return retargeter.retarget(full, causal=False).theta

    assert torch.autograd.gradcheck(function, (used,), eps=1e-4, atol=1e-4, rtol=1e-3)


def test_smoothing_tolerance_stays_near_the_minimum(coupled_hand):
    """The retargeter's cost tolerance stops each sequence within about that fraction of its minimum."""
    keypoints = tip_motion(coupled_hand, 12, (2,), seed=4, noise=0.004)[1]
    retargeter = tip_vectors(coupled_hand, regularization=4e-2)
    tolerance = retargeter.settings.cost_tolerance
    stopped = _sequence_cost(retargeter, keypoints, retargeter.retarget(keypoints, causal=False).theta)
    exact = tip_vectors(coupled_hand, regularization=4e-2, cost_tolerance=0.0)
    best = _sequence_cost(retargeter, keypoints, exact.retarget(keypoints, causal=False).theta)
    assert bool((stopped >= best - 1e-12).all())
    assert bool((stopped <= best * (1 + 10 * tolerance)).all())


@pytest.mark.parametrize("objective", ["vector", "dexpilot", "position"])
def test_exact_derivatives_equal_autograd(coupled_hand, objective):
    """The smoothing steps' cost, gradient and Hessian without autograd (``exact_derivatives``: Gauss-Newton, the
    kinematics' curvature and the radial part of the Huber groups past their threshold) equal autograd's of the
    same cost, float64, on groups on both sides of the threshold, mimic couplings and a free base included."""
    from fingerik_torch.retarget import DexPilotObjective, PositionObjective, Retargeter
    from fingerik_torch.solve.least_squares import JointResidual, exact_derivatives
    from fingerik_torch.solve.least_squares_curvature import tree_curvature

    objectives = {
        "vector": tip_vectors(coupled_hand).objective,
        "dexpilot": DexPilotObjective(COUPLED_TIPS, "palm", scaling=1.1),
        "position": PositionObjective([*COUPLED_TIPS, "index_proximal"], [*HUMAN_TIPS, 5], free_base=True),
    }
    retargeter = Retargeter(coupled_hand, objectives[objective])
    count = 4
    joints, keypoints = tip_motion(coupled_hand, count, seed=3, noise=0.01)
    base = torch.zeros(count, retargeter.dof - coupled_hand.dof, dtype=torch.float64)  # the free base at rest
    theta = torch.cat((base, joints), 1) + 0.3 * torch.randn(
        count, retargeter.dof, generator=torch.Generator().manual_seed(2), dtype=torch.float64
    )
    valid = torch.ones(count, dtype=torch.bool)
    state = retargeter.objective.state(count, keypoints.device)
    if state is not None:
        state[:, :2] = True
    terms = retargeter.objective.terms(keypoints, valid, state)
    terms.append(JointResidual(theta.flip(0), 0.1))
    links = retargeter.model(theta)
    residual = terms[0].residual(links, None, theta)
    distance = residual.values.norm(dim=-1)
    assert bool((distance > residual.huber).any()) and bool((distance < residual.huber).any())
    cost, gradient, hessian = exact_derivatives(tree_curvature(retargeter.model, theta), retargeter.model, terms, theta)
    expected_cost = problem_cost(terms, links, theta)
    point = theta.clone().requires_grad_(True)
    expected_gradient = torch.autograd.grad(problem_cost(terms, retargeter.model(point), point).sum(), point)[0]
    rows = []
    for sample in range(count):
        index = torch.tensor([sample])
        picked = [term.select(index) for term in terms]
        rows.append(
            torch.autograd.functional.hessian(
                lambda q, picked=picked: problem_cost(picked, retargeter.model(q[None]), q[None]).sum(), theta[sample]
            )
        )
    torch.testing.assert_close(cost, expected_cost, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(gradient, expected_gradient, rtol=1e-10, atol=1e-13)
    torch.testing.assert_close(hessian, torch.stack(rows), rtol=1e-9, atol=1e-12)
