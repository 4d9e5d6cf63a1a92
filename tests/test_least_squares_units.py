"""The least-squares core's units: joints that no residual group couples are solved as if one by one, each unit
with its own damping, acceptance and stop, in one batched loop."""

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.solve.least_squares import LeastSquaresSettings, LinkResidual, solve_least_squares, units_of
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")


def test_units_follow_the_fingers_and_the_links_a_group_joins():
    model = load_hand("hand16")
    tips = torch.arange(len(model.tip_names))
    target = torch.zeros(1, tips.numel(), 3, dtype=torch.float64)
    alone = units_of(model, [LinkResidual(tips, None, target, torch.ones(1, tips.numel()))], model.dof, target.device)
    assert alone.count == 4 and alone.joint_unit.tolist() == [0] * 4 + [1] * 4 + [2] * 4 + [3] * 4
    pinch = LinkResidual(tips[:1], tips[1:2], target[:, :1], torch.ones(1, 1))  # thumb to index: one unit
    joined = units_of(model, [pinch], model.dof, target.device)
    assert joined.count == 3 and joined.joint_unit.tolist()[:8] == [0] * 8


@pytest.mark.parametrize("samples", [3, 40], ids=["floats", "batched"])
def test_each_unit_converges_as_if_alone(samples, monkeypatch):
    """All fingers at once give each finger the joints and the iterations it gets when it is the only one
    counted (the others' weight 0: met at the start), on both paths (the batched one to the end)."""
    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 0)
    model = load_hand("hand16")
    lower, upper = model.limits.unbind(-1)
    q = random_inside(lower, upper, (samples,), torch.Generator().manual_seed(2))
    targets = model(q)
    tips = torch.arange(len(model.tip_names))
    start = model.limits.mean(-1).expand(samples, -1)
    settings = LeastSquaresSettings(damping=1.0, second_order=False, max_iterations=50)

    def solve(weight):
        term = LinkResidual(tips, None, targets, weight.expand(samples, -1), tolerance=1e-9)
        return solve_least_squares(model, [term], start, lower, upper, settings=settings)

    together = solve(torch.ones(tips.numel(), dtype=torch.float64))
    assert together.unit_converged.shape == (samples, 4) and bool(together.unit_converged.all())
    for finger in range(4):
        weight = torch.zeros(tips.numel(), dtype=torch.float64)
        weight[finger] = 1.0
        alone = solve(weight)
        joints = slice(4 * finger, 4 * finger + 4)
        torch.testing.assert_close(alone.theta[:, joints], together.theta[:, joints], rtol=0, atol=1e-12)
    assert bool((together.iterations > 0).all())
