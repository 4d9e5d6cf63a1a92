"""Warm-started tracking of a smooth joint trajectory that rests on the limits: every frame SOLVED."""

import math

import pytest
import torch

from fingerik_torch import load_hand, solve_dls

pytestmark = pytest.mark.usefixtures("one_thread")


def trajectory(model, frames, seed):
    """``(frames, D)`` smooth joint motion that overshoots each range by 30% and is clamped: many frames sit
    on a limit."""
    lower, upper = model.limits.unbind(-1)
    generator = torch.Generator().manual_seed(seed)
    time = torch.linspace(0, 1, frames, dtype=torch.float64)[:, None]
    frequency = 1 + 2 * torch.rand(model.dof, generator=generator, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(model.dof, generator=generator, dtype=torch.float64)
    fraction = 0.5 + 0.65 * torch.sin(2 * math.pi * frequency * time + phase)
    return torch.minimum(torch.maximum(lower + fraction * (upper - lower), lower), upper)


@pytest.mark.parametrize("name", ["leap_like", "hand16"])
def test_tracking_frame_after_frame(name):
    model = load_hand(name)
    q = trajectory(model, 40, seed=1)
    lower, upper = model.limits.unbind(-1)
    assert float(((q == lower) | (q == upper)).double().mean()) > 0.3  # the limits are really visited
    targets = model(q)
    theta, solved = None, 0
    for frame in range(q.shape[0]):
        result = solve_dls(model, targets[frame : frame + 1], initial=theta)
        theta = result.theta
        distance = float((model(theta) - targets[frame]).norm(dim=-1).max())
        solved += bool(result.solved[0]) and distance <= 1e-6
    assert solved == q.shape[0]
