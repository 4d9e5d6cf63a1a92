"""Whole-hand IK of a few targets on the CPU (the least-squares core's NumPy path) against the batched path: the
same statuses, joints and implicit gradients for reachable targets, targets with joints on their limits and
unreachable ones, on hands with and without a shared wrist."""

import pytest
import torch

from fingerik_torch import Status, load_hand, solve_dls
from fingerik_torch.solve.least_squares import FLOAT_MAX_SAMPLES
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")


def _targets(model, seed):
    """``(4, T, 3)``: reachable from joints inside the limits, reachable with half the joints on a limit, the
    first tip 1 m away (unreachable), and reachable again."""
    lower, upper = model.limits.unbind(-1)
    q = random_inside(lower, upper, (4,), torch.Generator().manual_seed(seed)).to(model.limits)
    q[1, ::2] = torch.where(torch.arange(model.dof)[::2] % 4 == 0, lower[::2], upper[::2])
    targets = model(q)
    targets[2, 0, 0] += 1.0
    return targets


@pytest.mark.parametrize("name", ["hand16", "coupled_hand", "svh_like", "shadow_like"])
def test_few_targets_agree_with_the_batched_path(name, monkeypatch):
    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 0)  # batched to the end
    model = load_hand(name)
    targets = _targets(model, seed=3)
    assert targets.shape[0] <= FLOAT_MAX_SAMPLES
    few_targets = targets.clone().requires_grad_()
    few = solve_dls(model, few_targets, restarts=1)
    # the same targets among more than FLOAT_MAX_SAMPLES: the batched path (each target solved on its own)
    padded = torch.cat((targets, targets)).requires_grad_()
    batched = solve_dls(model, padded, restarts=1)
    assert few.status.tolist() == batched.status[:4].tolist()
    assert Status.UNREACHABLE in few.status.tolist() and Status.SOLVED in few.status.tolist()
    torch.testing.assert_close(few.theta, batched.theta[:4], rtol=0, atol=1e-6)
    weights = torch.linspace(1.0, 2.0, model.dof, dtype=targets.dtype)
    (few.theta * weights).sum().backward()
    (batched.theta[:4] * weights).sum().backward()
    torch.testing.assert_close(few_targets.grad, padded.grad[:4], rtol=1e-5, atol=1e-6)
    assert bool((few_targets.grad[few.status == Status.SOLVED] != 0).any())  # the gradient is there
