"""The human hand model and its motions: anthropometric segment lengths, FK, determinism, pinches, bad input."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fingerik_torch.retarget.frame import to_operator_frame
from fingerik_torch.retarget.human import FINGERS, KEYPOINT_NAMES, SEGMENT_RATIOS, HumanHand, human_motion

HAND = HumanHand()
CHAINS = {
    "thumb": [1, 2, 3, 4],
    **{finger: [5 + 4 * k, 6 + 4 * k, 7 + 4 * k, 8 + 4 * k] for k, finger in enumerate(FINGERS[1:])},
}


def test_keypoint_names_are_mediapipe_order():
    assert len(KEYPOINT_NAMES) == 21
    assert KEYPOINT_NAMES[0] == "wrist" and KEYPOINT_NAMES[4] == "thumb_tip" and KEYPOINT_NAMES[20] == "little_tip"
    assert HAND.dof == 20 and HAND.limits.shape == (20, 2)


@settings(max_examples=10, deadline=None)
@given(fractions=st.lists(st.floats(0.0, 1.0), min_size=20, max_size=20), length=st.floats(0.12, 0.24))
def test_segments_have_the_anthropometric_lengths(fractions, length):
    """Whatever the joints, each bone keeps its length: Buchholz et al.'s ratio times the hand length."""
    hand = HumanHand(hand_length=length)
    lower, upper = hand.limits.unbind(-1)
    keypoints = hand(lower + torch.tensor(fractions, dtype=torch.float64) * (upper - lower))
    for finger, chain in CHAINS.items():
        bones = (keypoints[chain[1:]] - keypoints[chain[:-1]]).norm(dim=-1)
        expected = torch.tensor(SEGMENT_RATIOS[finger][-3:], dtype=torch.float64) * length
        torch.testing.assert_close(bones, expected, atol=1e-12, rtol=0)


def test_hand_length_is_wrist_to_middle_tip_when_straight():
    straight = HAND(torch.zeros(20, dtype=torch.float64))
    assert float(straight[12].norm()) == pytest.approx(HAND.hand_length, abs=1e-12)


def test_left_is_the_mirror_image(generator):
    angles = HAND.pose(0.4, 0.1, thumb=(0.2, 0.5, 0.3, 0.4))
    right, left = HAND(angles), HumanHand(side="left")(angles)
    torch.testing.assert_close(left, right * torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))


def test_batched_float32_and_gradients():
    angles = torch.stack([HAND.pose(f) for f in (0.0, 0.3, 0.6)]).reshape(3, 1, 20)
    assert HAND(angles).shape == (3, 1, 21, 3)
    torch.testing.assert_close(HAND(angles.float()).double(), HAND(angles), atol=1e-6, rtol=0)
    assert torch.autograd.gradcheck(HAND, (angles[:1, 0].clone().requires_grad_(True),))


@pytest.mark.parametrize("finger", FINGERS[1:])
def test_pinch_pose_closes_thumb_and_finger(finger):
    keypoints = HAND(HAND.pinch_pose(finger))
    gap = float((keypoints[4] - keypoints[KEYPOINT_NAMES.index(f"{finger}_tip")]).norm())
    assert gap < 0.005  # the little finger's tip is at the edge of the thumb's reach
    others = [f for f in FINGERS[1:] if f != finger]
    for other in others:
        assert float((keypoints[4] - keypoints[KEYPOINT_NAMES.index(f"{other}_tip")]).norm()) > 0.01


@pytest.mark.parametrize("kind", ["open_close", "pinch", "fast", "mixed"])
def test_motions_are_deterministic_and_consistent(kind):
    first = human_motion(kind, 64, noise=0.002, dropped=0.1, seed=3)
    again = human_motion(kind, 64, noise=0.002, dropped=0.1, seed=3)
    other = human_motion(kind, 64, noise=0.002, dropped=0.1, seed=4)
    assert first.keypoints.shape == first.world.shape == (64, 21, 3) and first.angles.shape == (64, 20)
    assert torch.equal(first.keypoints.nan_to_num(7.0), again.keypoints.nan_to_num(7.0))
    assert not torch.equal(first.keypoints.nan_to_num(7.0), other.keypoints.nan_to_num(7.0))
    assert int(first.dropped.sum()) == round(0.1 * 64)
    assert bool(first.keypoints[first.dropped].isnan().all()) and bool(first.keypoints[~first.dropped].isfinite().all())
    torch.testing.assert_close(to_operator_frame(first.world), first.keypoints, equal_nan=True)
    lower, upper = HAND.limits.unbind(-1)
    assert bool(((first.angles >= lower - 1e-12) & (first.angles <= upper + 1e-12)).all())
    pip, dip = first.angles[:, 6::4], first.angles[:, 7::4]
    if kind != "pinch":
        torch.testing.assert_close(dip, 2.0 / 3.0 * pip)


def test_noise_has_its_standard_deviation():
    clean = human_motion("open_close", 400, moving_wrist=False, seed=1)
    noisy = human_motion("open_close", 400, noise=0.003, moving_wrist=False, seed=1)
    assert float((noisy.world - clean.world).std()) == pytest.approx(0.003, rel=0.05)


def test_pinch_frames_hold_a_pinch():
    motion = human_motion("pinch", 80)
    held = motion.pinch_finger > 0
    assert set(motion.pinch_finger[held].tolist()) == {1, 2, 3, 4}
    tips = motion.keypoints[:, [8, 12, 16, 20]]
    gap = (motion.keypoints[:, 4:5] - tips).norm(dim=-1)  # (F, 4)
    pinched = gap[held].gather(1, (motion.pinch_finger[held] - 1)[:, None])
    assert float(pinched.max()) < 0.005 and float(gap[~held].min(1).values.max()) > 0.005


def test_fast_motion_is_faster_than_open_close():
    def top_speed(kind):
        return float(human_motion(kind, 120, seed=2).angles.diff(dim=0).abs().max())

    assert top_speed("fast") > 3 * top_speed("open_close")


@pytest.mark.parametrize(
    ("arguments", "match"),
    [
        ({"kind": "wave"}, "kind must be one of"),
        ({"frames": 4}, "frames must be an int >= 8"),
        ({"noise": -0.1}, "noise must be >= 0"),
        ({"dropped": 1.0}, "dropped in"),
        ({"noise": math.nan}, "noise must be >= 0"),
    ],
)
def test_bad_arguments(arguments, match):
    with pytest.raises(ValueError, match=match):
        human_motion(**arguments)


def test_bad_hand_arguments():
    with pytest.raises(ValueError, match="hand_length must be a number of metres"):
        HumanHand(hand_length=180.0)
    with pytest.raises(ValueError, match="side must be 'right' or 'left'"):
        HumanHand(side="both")
    with pytest.raises(ValueError, match="finger must be one of"):
        HAND.pinch_pose("thumb")
