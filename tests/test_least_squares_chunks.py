"""The batched core's working set: samples stream through it, and a last remainder of at most half of it joins the
samples before it rather than iterating as a round of its own."""

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.solve import least_squares
from fingerik_torch.solve.least_squares import LeastSquaresSettings, LinkResidual, solve_least_squares
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize(("samples", "rounds"), [(90, [90]), (100, [64, 36]), (64, [64])])
def test_a_small_remainder_joins_the_working_set(samples, rounds, monkeypatch):
    """With a working set of 64: 90 samples start at once (a remainder of 26 <= 32), 100 in two rounds (36 > 32);
    the joints are those of one working set holding them all, to rounding."""
    model = load_hand("coupled_hand")
    lower, upper = model.limits.unbind(-1)
    targets = model(random_inside(lower, upper, (samples,), torch.Generator().manual_seed(5)))
    tips = torch.arange(len(model.tip_names))
    term = LinkResidual(tips, None, targets, torch.ones(samples, tips.numel(), dtype=torch.float64), tolerance=1e-9)
    start = model.limits.mean(-1).expand(samples, -1)
    sizes = []
    begin = least_squares._start

    def counted(problem, terms, theta, *args, **kwargs):
        sizes.append(theta.shape[0])
        return begin(problem, terms, theta, *args, **kwargs)

    monkeypatch.setattr(least_squares, "_start", counted)

    def solve(chunk):
        settings = LeastSquaresSettings(second_order=False, chunk_size=chunk)
        return solve_least_squares(model, [term], start, lower, upper, settings=settings)

    chunked = solve(64)
    assert sizes == rounds
    whole = solve(samples)
    assert torch.equal(chunked.converged, whole.converged) and torch.equal(chunked.iterations, whole.iterations)
    torch.testing.assert_close(chunked.theta, whole.theta, rtol=0, atol=1e-9)
