"""Shared fixtures: the four presets, batch shapes that collide with the dimensions 2, 3 and 4, and the coupled
hand retargeted from its own fingertips."""

import math

import pytest
import torch

from fingerik_torch import PRESETS, load_hand
from fingerik_torch.retarget import Retargeter, VectorObjective

BATCH_SHAPES = [(), (7,), (3, 4), (2, 3, 4)]
SPECS = list(PRESETS.values())
COUPLED_HAND = "coupled_hand"
COUPLED_TIPS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
HUMAN_TIPS = [4, 8, 12, 16, 20]
"""The MediaPipe keypoints of the human fingertips, thumb first, matched to ``COUPLED_TIPS``."""


def cuda(test):
    """Mark a test as needing CUDA (selected by ``-m cuda``) and skip it without a GPU."""
    return pytest.mark.cuda(pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")(test))


@pytest.fixture(params=SPECS, ids=lambda spec: spec.name)
def spec(request):
    return request.param


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(20140101)


@pytest.fixture(scope="module")
def one_thread():
    """Run a module single-threaded: on a loaded 2-core machine, small parallel regions wait for a time slice."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def coupled_hand():
    return load_hand(COUPLED_HAND)


def tip_vectors(hand, **options):
    """A ``Retargeter`` of ``hand`` on the vectors from its palm to its five fingertips (``COUPLED_TIPS``)."""
    return Retargeter(hand, VectorObjective(["palm"] * 5, COUPLED_TIPS, [[0] * 5, HUMAN_TIPS]), **options)


def tip_motion(hand, frames, sequences=(), seed=0, spread=0.8, noise=0.0):
    """Joints ``(*sequences, F, D)`` moving smoothly inside the limits and the keypoints ``(..., F, 21, 3)`` they
    give: the tips at 4 8 12 16 20 relative to the palm at 0, the other keypoints near the palm, plus ``noise``
    (metres, normal) on every keypoint."""
    limits = hand.limits
    generator = torch.Generator().manual_seed(seed)
    phase = 2 * math.pi * torch.rand(*sequences, 1, hand.dof, generator=generator, dtype=torch.float64)
    time = torch.linspace(0.0, 1.0, frames, dtype=torch.float64)[:, None]
    wave = 0.5 + 0.5 * spread * torch.sin(2 * math.pi * time + phase)
    theta = limits[:, 0] + (limits[:, 1] - limits[:, 0]) * wave
    links = hand.with_tips(["palm", *COUPLED_TIPS])(theta)
    keypoints = links[..., :1, :].expand(*links.shape[:-2], 21, 3).clone()
    keypoints[..., HUMAN_TIPS, :] = links[..., 1:, :]
    keypoints = keypoints + 0.01 * torch.arange(21, dtype=torch.float64)[:, None] * (
        torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64) * (torch.arange(21) % 4 != 0)[:, None]
    )
    if noise:
        keypoints = keypoints + noise * torch.randn(keypoints.shape, generator=generator, dtype=torch.float64)
    return theta, keypoints
