"""The batched loop's bookkeeping for hands of one- and two-joint units: the squared distances summed in order,
a one-joint block solved by a division, and the whole loop against the float path from the first step."""

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.solve.least_squares import (
    LeastSquaresSettings,
    LinkResidual,
    _solve_block,
    solve_least_squares,
)
from fingerik_torch.solve.least_squares_problem import squared_norms
from fingerik_torch.solve.spd import solve_spd
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("width", [1, 3])
def test_squared_norms_are_the_reduction_bit_for_bit(width):
    values = torch.randn(50, 4, width, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    values[0, 0, 0], values[1, 1, -1], values[2, 2, 0] = float("inf"), float("nan"), 1e200
    expected = values.square().sum(-1)
    torch.testing.assert_close(squared_norms(values), expected, rtol=0, atol=0, equal_nan=True)


def test_a_one_joint_block_is_a_division():
    """As the Cholesky solve to rounding; 0 where the damped system is not positive (or the joint held)."""
    generator = torch.Generator().manual_seed(1)
    count = 200
    matrix = torch.rand(1, 1, 3, count, dtype=torch.float64, generator=generator)
    matrix[0, 0, 0, :10] = -matrix[0, 0, 0, :10]  # not positive definite once damped
    gradient = torch.randn(1, 3, count, dtype=torch.float64, generator=generator)
    free = torch.ones(1, 3, count, dtype=torch.float64)
    free[0, 1, :20] = 0.0  # held
    shift = torch.where(free > 0, 1e-3, 1.0)
    shift[0, 0, :10] = 0.0
    step, _ = _solve_block(matrix, gradient, None, free, shift)
    system = matrix * free[:, None] * free[None] + torch.diag_embed(shift.permute(1, 2, 0)).permute(2, 3, 0, 1)
    expected = solve_spd(system, -gradient * free)
    torch.testing.assert_close(step, expected, rtol=1e-15, atol=0)
    assert bool((step[0, 0, :10] == 0).all()) and bool((step[0, 1, :20] == 0).all())
    assert bool((step[0, 2] != 0).all())


@pytest.mark.parametrize("name", ["coupled_hand", "inspire_like"])
def test_small_units_batched_as_on_floats(name, monkeypatch):
    """Units of one and two joints: the batched loop run to the end gives the float path's joints, costs and
    convergence (joints on their limits and a tip out of reach included)."""
    model = load_hand(name)
    lower, upper = model.limits.unbind(-1)
    samples = 24
    q = random_inside(lower, upper, (samples,), torch.Generator().manual_seed(5))
    q[::3, ::2] = upper[::2]
    targets = model(q)
    targets[1, 0] += 0.3
    tips = torch.arange(len(model.tip_names))
    term = LinkResidual(tips, None, targets, torch.ones(samples, tips.numel(), dtype=torch.float64), tolerance=1e-9)
    start = model.limits.mean(-1).expand(samples, -1)
    settings = LeastSquaresSettings(damping=1.0, second_order=False, max_iterations=60)

    def solve(tail):
        monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", tail)
        return solve_least_squares(model, [term], start, lower, upper, settings=settings)

    batched, floats = solve(0), solve(samples)
    assert 0 < int((batched.cost < 1e-16).sum()) < samples
    reached = batched.cost < 1e-16
    torch.testing.assert_close(floats.theta[reached], batched.theta[reached], rtol=0, atol=1e-7)
    torch.testing.assert_close(floats.theta, batched.theta, rtol=0, atol=1e-5)
    assert torch.equal(floats.unit_converged, batched.unit_converged)
