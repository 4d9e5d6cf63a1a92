"""The operator frame: against dex-retargeting's SVD construction, invariance under rigid motions, bad input."""

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fingerik_torch.retarget.frame import check_hand_side, hand_side, to_operator_frame
from fingerik_torch.retarget.human import HumanHand

HAND = HumanHand()


def random_angles(generator: torch.Generator, count: int) -> torch.Tensor:
    lower, upper = HAND.limits.unbind(-1)
    return lower + torch.rand(count, HAND.dof, generator=generator, dtype=torch.float64) * (upper - lower)


def rotation(quaternion: torch.Tensor) -> torch.Tensor:
    w, x, y, z = (quaternion / quaternion.norm()).tolist()
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=torch.float64,
    )


def svd_operator_frame(points: np.ndarray, hand: str) -> np.ndarray:
    """The published construction, one frame (21, 3): SVD normal of landmarks 0, 5, 9, Gram-Schmidt, the sign
    test, then the operator-to-MANO rotation of the hand."""
    relative = points - points[0]
    palm = relative[[0, 5, 9]]
    x = palm[0] - palm[2]
    normal = np.linalg.svd(palm - palm.mean(0))[2][2]
    x = x - (x @ normal) * normal
    x /= np.linalg.norm(x)
    z = np.cross(x, normal)
    if z @ (palm[1] - palm[2]) < 0:
        normal, z = -normal, -z
    mano = {"right": [[0, 0, -1], [-1, 0, 0], [0, 1, 0]], "left": [[0, 0, -1], [1, 0, 0], [0, -1, 0]]}[hand]
    return relative @ np.stack([x, normal, z], 1) @ np.array(mano, dtype=float)


@pytest.mark.parametrize("hand", ["right", "left"])
def test_matches_the_svd_construction(hand, generator):
    world = HAND(random_angles(generator, 16)) @ rotation(torch.randn(4, generator=generator, dtype=torch.float64))
    world = world + torch.randn(16, 1, 3, generator=generator, dtype=torch.float64)
    ours = to_operator_frame(world, hand)
    for frame in range(16):
        expected = svd_operator_frame(world[frame].numpy(), hand)
        np.testing.assert_allclose(ours[frame].numpy(), expected, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    quaternion=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: sum(v * v for v in q) > 0.01),
    shift=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
    seed=st.integers(0, 2**16),
    hand=st.sampled_from(["right", "left"]),
)
def test_invariant_under_rigid_motion(quaternion, shift, seed, hand):
    landmarks = HAND(random_angles(torch.Generator().manual_seed(seed), 4))
    moved = landmarks @ rotation(torch.tensor(quaternion, dtype=torch.float64)).T + torch.tensor(shift)
    torch.testing.assert_close(to_operator_frame(moved, hand), to_operator_frame(landmarks, hand), atol=1e-12, rtol=0)


def test_the_human_hand_is_drawn_in_its_operator_frame(generator):
    angles = random_angles(generator, 8)
    for side in ("right", "left"):
        keypoints = HumanHand(side=side)(angles)
        torch.testing.assert_close(to_operator_frame(keypoints, side), keypoints, atol=1e-14, rtol=0)


def test_axes_of_a_right_hand(generator):
    """x palmar (a flexed fingertip moves to +x), y radial (index beside the thumb at +y), z distal."""
    open_hand = HAND.pose(0.0)
    fist = HAND.pose(0.8)
    tips = to_operator_frame(HAND(torch.stack((open_hand, fist))))[:, [8, 12, 16, 20]]
    assert bool((tips[1, :, 0] > tips[0, :, 0] + 0.02).all())  # flexion towards +x
    assert bool((tips[0, :, 2] > 0.1).all())  # the open fingers along +z
    keypoints = HAND(open_hand)
    assert keypoints[5, 1] > keypoints[9, 1] > keypoints[13, 1] > keypoints[17, 1]  # index at +y


def test_batch_shapes_dtypes_and_numpy(generator):
    landmarks = HAND(random_angles(generator, 6)).reshape(2, 3, 21, 3)
    result = to_operator_frame(landmarks)
    assert result.shape == (2, 3, 21, 3)
    single = to_operator_frame(landmarks.float())
    assert single.dtype == torch.float32
    torch.testing.assert_close(single.double(), result, atol=1e-5, rtol=0)
    array = to_operator_frame(landmarks.numpy())
    assert isinstance(array, np.ndarray) and array.dtype == np.float64
    np.testing.assert_allclose(array, result.numpy(), atol=1e-15)
    assert to_operator_frame(torch.zeros(0, 21, 3)).shape == (0, 21, 3)


def test_differentiable(generator):
    landmarks = HAND(random_angles(generator, 2)).requires_grad_(True)
    assert torch.autograd.gradcheck(to_operator_frame, (landmarks,))


def test_nan_frames(generator):
    landmarks = HAND(random_angles(generator, 4)).clone()
    clean = to_operator_frame(landmarks)
    landmarks[1, 9] = math.nan  # the middle MCP: the frame cannot be fitted
    landmarks[2, 12] = math.nan  # a fingertip: only that landmark
    landmarks[3, 5] = landmarks[3, 0] + 0.5 * (landmarks[3, 9] - landmarks[3, 0])  # 0, 5, 9 on a line
    result = to_operator_frame(landmarks)
    assert bool(result[1].isnan().all()) and bool(result[3].isnan().all())
    assert bool(result[2, 12].isnan().all())
    keep = torch.ones(21, dtype=torch.bool)
    keep[12] = False
    torch.testing.assert_close(result[2, keep], clean[2, keep])
    torch.testing.assert_close(result[0], clean[0])


def test_millimetres_warn(generator):
    landmarks = HAND(random_angles(generator, 3))
    with pytest.warns(UserWarning, match="millimetres"):
        to_operator_frame(landmarks * 1000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        to_operator_frame(landmarks)


@pytest.mark.parametrize(
    ("landmarks", "error", "match"),
    [
        (torch.zeros(21, 2), ValueError, r"shape \(\.\.\., 21, 3\).*got \(21, 2\)"),
        (torch.zeros(4, 20, 3), ValueError, r"got \(4, 20, 3\)"),
        (torch.zeros(3), ValueError, r"got \(3,\)"),
        (torch.zeros(21, 3, dtype=torch.int64), TypeError, "float32 or float64"),
        (np.zeros((21, 3), dtype=np.int32), TypeError, "floating-point"),
        (torch.zeros(21, 3, dtype=torch.float16), TypeError, "float32 or float64"),
        ([[0.0] * 3] * 21, TypeError, "torch.Tensor or numpy array"),
    ],
)
def test_bad_input(landmarks, error, match):
    with pytest.raises(error, match=match):
        to_operator_frame(landmarks)


def test_bad_hand():
    with pytest.raises(ValueError, match="hand must be 'right' or 'left', got 'middle'"):
        to_operator_frame(torch.zeros(21, 3), hand="middle")


def test_hand_side_and_its_check(generator):
    angles = random_angles(generator, 10)
    right, left = HumanHand(side="right")(angles), HumanHand(side="left")(angles)
    assert bool((hand_side(right) == 1).all()) and bool((hand_side(left) == -1).all())
    assert hand_side(torch.full((21, 3), math.nan)) == 0
    with pytest.warns(UserWarning, match="robot hand is a left hand but 100% of the frames look like a right"):
        check_hand_side(right, "left")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_hand_side(right, "right")
        check_hand_side(left, "left")
        check_hand_side(torch.full((3, 21, 3), math.nan), "left")
