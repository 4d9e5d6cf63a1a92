"""``Retargeter.step`` on NumPy arrays: the same joints as the batched torch loop and as the tensor path that carries
gradients, the state shared between the two, dropped frames held, float32 kept."""

from __future__ import annotations

import math

import pytest
import torch

import fingerik_torch as fk
from fingerik_torch.retarget import DexPilotObjective, PositionObjective, Retargeter, VectorObjective
from fingerik_torch.retarget.retargeter import RETARGET_SETTINGS
from fingerik_torch.solve.least_squares import FLOAT_MAX_SAMPLES, LeastSquaresSettings

TIPS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
HUMAN_TIPS = [4, 8, 12, 16, 20]


@pytest.fixture(scope="module")
def hand():
    return fk.load_hand("coupled_hand")


def _keypoints(hand, frames, seed, pinch=False):
    """``(F, 21, 3)`` keypoints from the robot's own tips at smooth joints, 5 mm of noise; with ``pinch`` the index tip
    comes from 6 cm to 1 cm of the thumb's and goes back (DexPilot's hysteresis engages and releases)."""
    generator = torch.Generator().manual_seed(seed)
    limits = hand.limits
    time = torch.linspace(0.0, 1.0, frames, dtype=torch.float64)[:, None]
    phase = 2 * math.pi * torch.rand(1, hand.dof, generator=generator, dtype=torch.float64)
    theta = limits[:, 0] + (limits[:, 1] - limits[:, 0]) * (0.5 + 0.4 * torch.sin(2 * math.pi * time + phase))
    links = hand.with_tips(["palm", *TIPS])(theta)
    keypoints = links[:, :1].expand(frames, 21, 3).clone()
    keypoints[:, HUMAN_TIPS] = links[:, 1:]
    keypoints[:, 1:] += 0.005 * torch.randn(frames, 20, 3, generator=generator, dtype=torch.float64)
    if pinch:
        gap = 0.01 + 0.05 * (0.5 + 0.5 * torch.cos(2 * math.pi * time))  # 6 cm, 1 cm, 6 cm
        keypoints[:, 8] = keypoints[:, 4] + gap * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    return keypoints


def _retargeters(hand):
    return {
        "vector": Retargeter(hand, VectorObjective(["palm"] * 5, TIPS, [[0] * 5, HUMAN_TIPS]), low_pass_alpha=0.5),
        "dexpilot": Retargeter(hand, DexPilotObjective(TIPS, "palm")),
        "position": Retargeter(hand, PositionObjective(["palm", *TIPS], [0, *HUMAN_TIPS])),
    }


def _steps(retargeter, keypoints, gradient=lambda frame: False):
    """``(F, D)`` ``step`` over the frames from a reset state; frame f requires grad where ``gradient(f)``."""
    retargeter.reset()
    outputs = []
    for index, frame in enumerate(keypoints):
        outputs.append(retargeter.step(frame.clone().requires_grad_(gradient(index))).detach())
    return torch.stack(outputs)


@pytest.mark.parametrize("kind", ["vector", "dexpilot", "position"])
def test_step_equals_the_batched_loop(hand, kind):
    """Each frame of ``step`` (NumPy) equals causal retargeting of more sequences than the float path takes (the
    batched torch loop), the filter and the hysteresis included."""
    retargeter = _retargeters(hand)[kind]
    keypoints = _keypoints(hand, 24, seed=1, pinch=kind == "dexpilot")
    online = _steps(retargeter, keypoints)
    with torch.no_grad():
        batched = retargeter.retarget(keypoints.expand(FLOAT_MAX_SAMPLES + 1, -1, -1, -1)).theta
    # the same sequences to rounding (the batched loop's BLAS products round by a sample's place in the batch)
    torch.testing.assert_close(batched[-1], batched[0], atol=1e-12, rtol=0.0)
    torch.testing.assert_close(online, batched[0], atol=1e-6, rtol=0.0)
    if kind == "dexpilot":  # the thumb-index pinch engages and releases
        objective, valid = retargeter.objective, torch.ones(1, dtype=torch.bool)
        state, pinched = objective.state(1, keypoints.device), []
        for frame in keypoints:
            state = objective.advance(frame[None], valid, state)
            pinched.append(bool(state[0, 0]))
        assert any(pinched) and not all(pinched) and not pinched[-1]


@pytest.mark.parametrize("kind", ["vector", "dexpilot"])
def test_step_with_and_without_gradients_share_the_state(hand, kind):
    """Frames that require grad take the tensor path (the implicit gradient attached), the others the NumPy one:
    every mix gives the same joints, and a frame that requires grad gets a gradient."""
    retargeter = _retargeters(hand)[kind]
    keypoints = _keypoints(hand, 12, seed=2, pinch=kind == "dexpilot")
    plain = _steps(retargeter, keypoints)
    tracked = _steps(retargeter, keypoints, gradient=lambda frame: True)
    mixed = _steps(retargeter, keypoints, gradient=lambda frame: frame % 3 == 1)
    torch.testing.assert_close(tracked, plain, atol=1e-12, rtol=0.0)
    torch.testing.assert_close(mixed, plain, atol=1e-12, rtol=0.0)
    frame = keypoints[-1].clone().requires_grad_(True)
    retargeter.step(frame).sum().backward()
    assert frame.grad is not None and bool(frame.grad.abs().sum() > 0)


def test_dropped_frames_hold_the_output_and_the_hysteresis(hand):
    retargeter = _retargeters(hand)["dexpilot"]
    keypoints = _keypoints(hand, 12, seed=3, pinch=True)
    dropped = keypoints.clone()
    dropped[5, 8] = math.nan  # a keypoint the objective reads
    dropped[6, 1] = math.nan  # one it does not: the frame is solved
    with torch.no_grad():
        result = retargeter.retarget(dropped)
    retargeter.reset()
    outputs = []
    for index, frame in enumerate(dropped):
        before = None if retargeter._online is None else torch.as_tensor(retargeter._online.hysteresis).clone()
        outputs.append(retargeter.step(frame))
        if index == 5:
            assert torch.equal(torch.as_tensor(retargeter._online.hysteresis), before)
    online = torch.stack(outputs)
    assert bool(online.isfinite().all())
    assert torch.equal(online[5], online[4])
    assert not torch.equal(online[6], online[5])
    torch.testing.assert_close(online, result.theta, atol=1e-9, rtol=0.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "inf_everywhere"])
def test_a_frame_that_is_not_finite_is_held_whatever_its_kind(hand, bad):
    """NaN, +inf, -inf in a keypoint the objective reads, or one coordinate infinite at every keypoint (the span's
    inf - inf), hold the previous output on the array path as on the tensor path; a finite frame in millimetres
    raises."""
    retargeter = _retargeters(hand)["vector"]
    keypoints = _keypoints(hand, 3, seed=6)
    frame = keypoints[1].clone()
    if bad == "inf_everywhere":
        frame[:, 0] = math.inf
    else:
        frame[8, 2] = bad
    with torch.no_grad():
        retargeter.reset()
        first = retargeter.step(keypoints[0]).clone()
        assert torch.equal(retargeter.step(frame), first)
        retargeter.reset()
        retargeter.step(keypoints[0])
    tensors = retargeter.step(frame.clone().requires_grad_(True))  # the tensor path's own test
    assert torch.equal(tensors.detach(), first)
    with pytest.raises(ValueError, match="millimetres"):
        retargeter.step(keypoints[2] * 1000)


def test_float32_frames(hand):
    """float32 frames give float32 joints, near the float64 frames' (float32's rounding of the keypoints)."""
    retargeter = _retargeters(hand)["vector"]
    keypoints = _keypoints(hand, 8, seed=4)
    single = _steps(retargeter, keypoints.float())
    assert single.dtype == torch.float32
    torch.testing.assert_close(single.double(), _steps(retargeter, keypoints), atol=1e-4, rtol=0.0)
    with pytest.raises(ValueError, match="millimetres"):
        retargeter.step(keypoints[0].float() * 1000)


@pytest.mark.parametrize("kind", ["vector", "dexpilot"])
def test_causal_retargeting_of_a_few_sequences_on_arrays(hand, kind):
    """Causal ``retarget`` of up to ``FLOAT_MAX_SAMPLES`` sequences runs on arrays, of more (or with a gradient) on
    tensors: the same joints, costs, statuses and iterations, dropped frames included."""
    retargeter = _retargeters(hand)[kind]
    keypoints = torch.stack([_keypoints(hand, 10, seed=5 + k, pinch=kind == "dexpilot") for k in range(2)])
    keypoints[0, 3, 8] = math.nan
    keypoints[1, 0, 0] = math.inf
    with torch.no_grad():
        arrays = retargeter.retarget(keypoints)
    tracked = retargeter.retarget(keypoints.clone().requires_grad_(True))
    assert tracked.theta.requires_grad and not arrays.theta.requires_grad
    torch.testing.assert_close(arrays.theta, tracked.theta.detach(), atol=1e-12, rtol=0.0)
    torch.testing.assert_close(arrays.cost, tracked.cost, atol=1e-15, rtol=1e-9)
    assert torch.equal(arrays.status, tracked.status) and torch.equal(arrays.iterations, tracked.iterations)
    assert arrays.status[0, 3] == fk.Status.INVALID and arrays.status[1, 0] == fk.Status.INVALID
    for dtype in (torch.float32, torch.float64):
        with torch.no_grad():
            result = retargeter.retarget(keypoints.to(dtype))
        assert result.theta.dtype == result.cost.dtype == dtype
        assert result.status.dtype == torch.int8 and result.iterations.dtype == torch.int32


@pytest.mark.parametrize("kind", ["vector", "dexpilot", "position"])
def test_default_settings_stop_at_the_solver_defaults_minimum(hand, kind):
    """``RETARGET_SETTINGS`` (the retargeter's default) stop each causal frame in fewer solver steps than the solver's
    own defaults, at the same cost to 1e-5 of it and the same joints to 1e-4 rad."""
    keypoints = _keypoints(hand, 24, seed=6, pinch=kind == "dexpilot")
    retargeter = _retargeters(hand)[kind]
    tight = Retargeter(
        hand, retargeter.objective, low_pass_alpha=retargeter.low_pass_alpha, settings=LeastSquaresSettings()
    )
    assert retargeter.settings == RETARGET_SETTINGS
    with torch.no_grad():
        ours, reference = retargeter.retarget(keypoints), tight.retarget(keypoints)
    assert bool((ours.status == fk.Status.SOLVED).all())
    torch.testing.assert_close(ours.cost, reference.cost, atol=1e-12, rtol=1e-5)
    torch.testing.assert_close(ours.theta, reference.theta, atol=1e-4, rtol=0.0)
    assert int(ours.iterations.sum()) < int(reference.iterations.sum())
