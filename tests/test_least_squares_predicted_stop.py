"""``LeastSquaresSettings.predicted_tolerance``: Newton's iteration on targets out of reach ends at the step whose
first-order change in cost is within that tolerance, without evaluating it: for most units one step fewer than
the flat-cost test alone, never more, at the same stationary point to 1e-7 rad; the batched loop and the float
path take the same decisions (to a step where their rounding puts a test at its threshold)."""

from dataclasses import replace

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.solve.least_squares import (
    FLOAT_MAX_SAMPLES,
    LeastSquaresSettings,
    LinkResidual,
    solve_least_squares,
)
from fingerik_torch.solve.least_squares_sequence import solve_sequences
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")

NEWTON = LeastSquaresSettings(cost_tolerance=16 * torch.finfo(torch.float64).eps, gradient_tolerance=0.0)


def _far(name, samples, seed):
    """Each tip 1.5 times as far from the root as a pose puts it (out of reach), from the middle of the limits."""
    model = load_hand(name)
    lower, upper = model.limits.unbind(-1)
    targets = 1.5 * model(random_inside(lower, upper, (samples,), torch.Generator().manual_seed(seed)))
    tips = torch.arange(len(model.tip_names))
    term = LinkResidual(tips, None, targets, torch.ones(samples, tips.numel(), dtype=torch.float64))
    return model, term, model.limits.mean(-1).expand(samples, -1), lower, upper


@pytest.mark.parametrize("name", ["coupled_hand", "svh_like", "shadow_like"])
def test_the_predicted_stop_saves_the_confirming_step_on_either_path(name, monkeypatch):
    samples = FLOAT_MAX_SAMPLES + 4  # the batched loop; each sample alone: the float path
    model, term, start, lower, upper = _far(name, samples, seed=4)
    predicted = replace(NEWTON, predicted_tolerance=torch.finfo(torch.float64).eps / 8)
    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 0)  # batched to the end
    plain = solve_least_squares(model, [term], start, lower, upper, settings=NEWTON)
    batched = solve_least_squares(model, [term], start, lower, upper, settings=predicted)
    assert bool(plain.unit_converged.all()) and bool(batched.unit_converged.all())
    assert bool((batched.unit_iterations <= plain.unit_iterations).all())
    assert float((batched.unit_iterations < plain.unit_iterations).double().mean()) >= 0.5  # no confirming step
    torch.testing.assert_close(batched.theta, plain.theta, rtol=0, atol=1e-7)
    torch.testing.assert_close(batched.cost, plain.cost, rtol=1e-12, atol=0)
    for k in range(samples):  # each alone: the float path, its decisions the batched loop's
        own = [term.select(torch.tensor([k]))]
        few, few_plain = (
            solve_least_squares(model, own, start[:1], lower, upper, settings=s) for s in (predicted, NEWTON)
        )
        apart = (few.unit_iterations[0] - batched.unit_iterations[k]).abs()  # rounding: a test at its threshold
        assert int(apart.max()) <= 1
        assert few.unit_converged[0].tolist() == batched.unit_converged[k].tolist()
        torch.testing.assert_close(few.cost[0], batched.cost[k], rtol=1e-12, atol=0)
        torch.testing.assert_close(few.theta, few_plain.theta, rtol=0, atol=1e-7)  # (a flat valley: not the batched's)


def test_the_predicted_stop_refuses_a_sequence():
    model, term, start, lower, upper = _far("coupled_hand", 2, seed=4)  # one sequence of two frames
    settings = replace(NEWTON, predicted_tolerance=torch.finfo(torch.float64).eps / 8)
    with pytest.raises(ValueError, match="predicted_tolerance"):
        solve_sequences(model, [term], start[None], start[:1], 1.0, lower, upper, settings=settings)
