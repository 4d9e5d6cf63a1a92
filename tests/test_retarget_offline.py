"""Offline retargeting: the block-tridiagonal solve, the smoothed sequence's minimum and its implicit
gradient."""

from __future__ import annotations

import math

import pytest
import torch

import fingerik_torch as fk
from fingerik_torch.retarget import Retargeter, VectorObjective
from fingerik_torch.retarget import retargeter as retargeter_module
from fingerik_torch.retarget.banded import BlockTridiagonal
from fingerik_torch.solve.least_squares import problem_cost
from fingerik_torch.status import Status

HAND = "coupled_hand"
TIPS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
HUMAN_TIPS = [4, 8, 12, 16, 20]


@pytest.fixture(scope="module")
def hand():
    return fk.load_hand(HAND)


def _retargeter(hand, **options):
    return Retargeter(hand, VectorObjective(["palm"] * 5, TIPS, [[0] * 5, HUMAN_TIPS]), **options)


def _keypoints(hand, frames, sequences=(), seed=0, noise=0.004):
    """Keypoints ``(*sequences, F, 21, 3)`` of the robot's own tips on a smooth joint path, plus noise."""
    limits = hand.limits
    generator = torch.Generator().manual_seed(seed)
    phase = 2 * math.pi * torch.rand(*sequences, 1, hand.dof, generator=generator, dtype=torch.float64)
    time = torch.linspace(0.0, 1.0, frames, dtype=torch.float64)[:, None]
    theta = limits[:, 0] + (limits[:, 1] - limits[:, 0]) * (0.5 + 0.4 * torch.sin(2 * math.pi * time + phase))
    links = hand.with_tips(["palm", *TIPS])(theta)
    keypoints = links[..., :1, :].expand(*links.shape[:-2], 21, 3).clone()
    keypoints[..., HUMAN_TIPS, :] = links[..., 1:, :]
    return keypoints + noise * torch.randn(keypoints.shape, generator=generator, dtype=torch.float64)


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


def _sequence_cost(retargeter, keypoints, theta):
    count, frames = keypoints.shape[:2]
    valid = torch.ones(count * frames, dtype=torch.bool)
    flat = theta.flatten(0, 1)
    terms = retargeter.objective.terms(keypoints.flatten(0, 1), valid, None)
    data = problem_cost(terms, retargeter.model(flat), flat).view(count, frames).sum(-1)
    start = retargeter.default_initial(theta.dtype).expand(count, -1)
    path = torch.cat((start[:, None], theta), 1)
    return data + retargeter.regularization * path.diff(dim=1).square().sum((1, 2))


def test_smoothed_sequence_is_a_minimum_inside_the_limits(hand, monkeypatch):
    """Offline smoothing minimizes each sequence's cost: no joint moved alone (inside its limits) lowers it,
    and it is not above the causal answer's or the independent frames' (to the solver's own tolerance)."""
    monkeypatch.setattr(retargeter_module, "SMOOTHING_TOLERANCE", 0.0)
    keypoints = _keypoints(hand, 12, (2,), seed=1)
    retargeter = _retargeter(hand, regularization=4e-2)
    result = retargeter.retarget(keypoints, causal=False)
    assert bool((result.status == Status.SOLVED).all())
    limits = retargeter.limits
    assert bool(((result.theta >= limits[:, 0]) & (result.theta <= limits[:, 1])).all())
    best = _sequence_cost(retargeter, keypoints, result.theta)
    causal = _sequence_cost(retargeter, keypoints, retargeter.retarget(keypoints, causal=True).theta)
    independent = _retargeter(hand, regularization=0.0).retarget(keypoints, causal=False).theta
    assert bool((best <= causal + 1e-12).all())
    assert bool((best <= _sequence_cost(retargeter, keypoints, independent) + 1e-12).all())
    for frame, joint in [(0, 0), (5, 3), (11, hand.dof - 1)]:
        for step in (1e-4, -1e-4):
            moved = result.theta.clone()
            moved[:, frame, joint] = (moved[:, frame, joint] + step).clamp(limits[joint, 0], limits[joint, 1])
            assert bool((_sequence_cost(retargeter, keypoints, moved) >= best - 1e-13).all())


@pytest.mark.slow
def test_smoothed_gradcheck(hand, monkeypatch):
    """The implicit gradient through the smoothed sequence (the block-tridiagonal Hessian) against finite
    differences of the solver, float64."""
    monkeypatch.setattr(retargeter_module, "SMOOTHING_TOLERANCE", 0.0)
    keypoints = _keypoints(hand, 3, seed=11, noise=0.003)
    retargeter = _retargeter(
        hand, regularization=4e-2, cost_tolerance=0.0, step_tolerance=1e-15, gradient_tolerance=1e-15
    )
    used = keypoints[:, [8]].clone().requires_grad_(True)

    def function(points):
        full = keypoints.clone()
        full[:, [8]] = points
        return retargeter.retarget(full, causal=False).theta

    assert torch.autograd.gradcheck(function, (used,), eps=1e-4, atol=1e-4, rtol=1e-3)


def test_smoothing_tolerance_stays_near_the_minimum(hand, monkeypatch):
    """The default smoothing tolerance stops each sequence within about that fraction of its minimum."""
    keypoints = _keypoints(hand, 12, (2,), seed=4)
    retargeter = _retargeter(hand, regularization=4e-2)
    tolerance = retargeter_module.SMOOTHING_TOLERANCE
    stopped = _sequence_cost(retargeter, keypoints, retargeter.retarget(keypoints, causal=False).theta)
    monkeypatch.setattr(retargeter_module, "SMOOTHING_TOLERANCE", 0.0)
    best = _sequence_cost(retargeter, keypoints, retargeter.retarget(keypoints, causal=False).theta)
    assert bool((stopped >= best - 1e-12).all())
    assert bool((stopped <= best * (1 + 10 * tolerance)).all())
