"""The batched loop hands its last few samples to the float path from where they are (joints, damping, units
still iterating, iterations so far): the same joints, costs, held joints, convergence and iterations as the
batched loop run to the end, wherever the hand-over falls."""

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.solve.least_squares import (
    FLOAT_MAX_SAMPLES,
    LeastSquaresSettings,
    LinkResidual,
    solve_least_squares,
)
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("name", ["hand16", "shadow_like"])
def test_the_float_tail_finishes_as_the_batched_loop(name, monkeypatch):
    model = load_hand(name)
    lower, upper = model.limits.unbind(-1)
    samples = 24
    q = random_inside(lower, upper, (samples,), torch.Generator().manual_seed(5))
    q[::3, ::2] = upper[::2]  # joints on a limit
    targets = model(q)
    targets[1, 0] += 0.3  # a tip out of reach: its unit ends at a minimum, not within the tolerance
    tips = torch.arange(len(model.tip_names))
    weight = torch.ones(samples, tips.numel(), dtype=torch.float64)
    term = LinkResidual(tips, None, targets, weight, tolerance=1e-9)
    start = model.limits.mean(-1).expand(samples, -1)
    settings = LeastSquaresSettings(damping=1.0, second_order=False, damping_scale="joint", max_iterations=60)

    def solve(tail):
        monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", tail)
        return solve_least_squares(model, [term], start, lower, upper, settings=settings)

    batched = solve(0)
    assert 0 < int((batched.cost < 1e-16).sum()) < samples
    for tail in (3, samples):  # handed over mid-way, and before the first step
        finished = solve(tail)
        reached = batched.cost < 1e-16  # every tip on its target: a unique point; else a flat minimum
        torch.testing.assert_close(finished.theta[reached], batched.theta[reached], rtol=0, atol=1e-7)
        torch.testing.assert_close(finished.theta, batched.theta, rtol=0, atol=1e-5)
        torch.testing.assert_close(finished.cost, batched.cost, rtol=1e-8, atol=1e-18)
        assert torch.equal(finished.unit_converged, batched.unit_converged)
        assert torch.equal(finished.held[~reached], batched.held[~reached])  # (at a reached target: a zero gradient)
        assert finished.iterations[reached].tolist() == batched.iterations[reached].tolist()


def test_the_float_tail_keeps_the_race_of_restarts(monkeypatch):
    """Starts of one problem (``race``) handed to the float path one after the other: a finger met in the first
    does not iterate in the second, which keeps its start and is not converged; the first is the problem's own
    solution."""
    model = load_hand("hand16")
    lower, upper = model.limits.unbind(-1)
    problems = 5
    q = random_inside(lower, upper, (problems,), torch.Generator().manual_seed(7))
    targets = model(q).repeat_interleave(2, 0)  # two starts of each problem
    tips = torch.arange(len(model.tip_names))
    weight = torch.ones(2 * problems, tips.numel(), dtype=torch.float64)
    term = LinkResidual(tips, None, targets, weight, tolerance=1e-9)
    start = model.limits.mean(-1).expand(2 * problems, -1)
    settings = LeastSquaresSettings(damping=1.0, second_order=False, max_iterations=60)
    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 2 * problems)
    raced = solve_least_squares(model, [term], start, lower, upper, settings=settings, race=2)
    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 0)
    alone = solve_least_squares(model, [term], start, lower, upper, settings=settings)
    assert bool(alone.unit_converged.all()) and bool((alone.cost < 1e-16).all())
    torch.testing.assert_close(raced.theta[0::2], alone.theta[0::2], rtol=0, atol=1e-7)
    assert bool(raced.unit_converged[0::2].all()) and not bool(raced.unit_converged[1::2].any())
    assert raced.iterations[1::2].tolist() == [0] * problems
    assert torch.equal(raced.theta[1::2], start[1::2])


def test_a_few_samples_on_floats_keep_the_race_of_restarts():
    """At most ``FLOAT_MAX_SAMPLES`` samples go to the float path from the start, with their ``race``: a finger met
    in the first start of its problem does not iterate in the second (which keeps its start), and the first start
    is the problem's own solution, as without a race."""
    model = load_hand("hand16")
    lower, upper = model.limits.unbind(-1)
    problems = FLOAT_MAX_SAMPLES // 2
    q = random_inside(lower, upper, (problems,), torch.Generator().manual_seed(8))
    targets = model(q).repeat_interleave(2, 0)
    tips = torch.arange(len(model.tip_names))
    weight = torch.ones(2 * problems, tips.numel(), dtype=torch.float64)
    term = LinkResidual(tips, None, targets, weight, tolerance=1e-9)
    start = model.limits.mean(-1).expand(2 * problems, -1)
    settings = LeastSquaresSettings(damping=1.0, second_order=False, max_iterations=60)
    raced = solve_least_squares(model, [term], start, lower, upper, settings=settings, race=2)
    alone = solve_least_squares(model, [term], start, lower, upper, settings=settings)
    assert bool(alone.unit_converged.all()) and bool((alone.cost < 1e-16).all())
    assert torch.equal(raced.theta[0::2], alone.theta[0::2])
    assert raced.iterations[0::2].tolist() == alone.iterations[0::2].tolist()
    assert raced.iterations[1::2].tolist() == [0] * problems and not bool(raced.unit_converged[1::2].any())
    assert torch.equal(raced.theta[1::2], start[1::2])
