"""paper_trajectory: the Table 2 curves of eq. 26, inside the reachable set, with checked inputs."""

import math

import pytest
import torch

from fingerik_torch import CoupledFinger, paper_trajectory
from fingerik_torch.kinematics import fingertip

# Table 2 of the paper, typed in from the text: (a2, a1, a0).
PAPER_TABLE2 = {"index": (-13.5273, 0.8612, 0.0622), "middle": (-9.7340, 0.5567, 0.0806)}
FINGERS = sorted(PAPER_TABLE2)


def exact_solution(finger: CoupledFinger, targets: torch.Tensor) -> torch.Tensor:
    """theta with theta2 in [0, theta2*] by bisection on abs(g(theta2)) = abs(p) (abs(g) falls on it), no reach test."""
    lengths, coupling = finger.geometry(targets)
    distance = targets.norm(dim=-1)
    lower = torch.zeros_like(distance)
    upper = torch.full_like(distance, float(finger.theta2_singular))

    def radius(theta2):  # abs(g(theta2)), decreasing on [0, theta2*]
        return fingertip(torch.stack((torch.zeros_like(theta2), theta2), -1), lengths, coupling).norm(dim=-1)

    for _ in range(80):
        middle = 0.5 * (lower + upper)
        too_far = radius(middle) > distance
        lower, upper = torch.where(too_far, middle, lower), torch.where(too_far, upper, middle)
    theta2 = 0.5 * (lower + upper)
    g = fingertip(torch.stack((torch.zeros_like(theta2), theta2), -1), lengths, coupling)
    theta1 = torch.atan2(targets[:, 1], targets[:, 0]) - torch.atan2(g[:, 1], g[:, 0])
    return torch.stack((theta1, theta2), -1)


@pytest.mark.parametrize("name", FINGERS)
@pytest.mark.parametrize(("num", "x_range"), [(20, None), (7, (-0.05, 0.1)), (1, (0.01, 0.02))], ids=str)
def test_points_on_eq26_and_reachable(name, num, x_range):
    targets = paper_trajectory(name, num=num, x_range=x_range)
    assert targets.shape == (num, 2) and targets.dtype == torch.float64
    a2, a1, a0 = PAPER_TABLE2[name]
    x, y = targets.unbind(-1)
    torch.testing.assert_close(y, a2 * x**2 + a1 * x + a0, rtol=0, atol=1e-15)  # eq. 26
    finger = CoupledFinger(name)
    assert finger.is_reachable(targets).all()
    theta = exact_solution(finger, targets)  # an exact solution exists for every target
    torch.testing.assert_close(finger(theta), targets, rtol=0, atol=1e-12)
    x_start, x_end = x_range or (x[0].item(), x[-1].item())
    expected_x = torch.linspace(x_start, x_end, num, dtype=torch.float64)
    torch.testing.assert_close(x, expected_x, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", FINGERS)
def test_default_range(name):
    """The default runs from x = -0.02 m (flexed) to x = 0.08 m (extended), across the curve's peak."""
    targets = paper_trajectory(name)
    assert targets.shape == (20, 2)
    assert targets[0, 0].item() == pytest.approx(-0.02) and targets[-1, 0].item() == pytest.approx(0.08)
    assert (targets[1:, 0] > targets[:-1, 0]).all()
    a2, a1, _ = PAPER_TABLE2[name]
    assert -0.02 < -a1 / (2 * a2) < 0.08  # the peak lies inside
    distance = targets.norm(dim=-1)
    r_min, r_max = (float(r) for r in CoupledFinger(name).reach)
    assert distance.max() < r_max - 0.01 and distance.min() > r_min + 0.01  # 10 mm margins
    assert distance[0] < distance[-1]  # the finger extends along the default direction


def test_dtype_device_and_names():
    targets = paper_trajectory("Index", num=4, dtype=torch.float32, device="cpu")
    assert targets.dtype == torch.float32 and targets.device.type == "cpu"
    torch.testing.assert_close(targets, paper_trajectory("index", num=4).float())
    assert not torch.equal(paper_trajectory("index", num=4), paper_trajectory("middle", num=4))


@pytest.mark.parametrize("name", ["ring", "little", "thumb", 3])
def test_unknown_finger(name):
    with pytest.raises(ValueError, match=r"known: \['index', 'middle'\]"):
        paper_trajectory(name)


@pytest.mark.parametrize(
    ("name", "x_range", "unreachable_x"),
    [("index", (0.0, 0.11), 0.1049), ("index", (-0.08, 0.0), -0.08), ("middle", (0.13, 0.0), 0.13)],
    ids=str,
)
def test_unreachable_range(name, x_range, unreachable_x):
    with pytest.raises(ValueError, match="unreachable") as info:
        paper_trajectory(name, num=2, x_range=x_range)
    x = float(str(info.value).split("x = ")[1].split(" m")[0])
    assert x == pytest.approx(unreachable_x, abs=2e-4)
    finger = CoupledFinger(name)
    a2, a1, a0 = PAPER_TABLE2[name]
    assert not finger.is_reachable(torch.tensor([x, a2 * x**2 + a1 * x + a0], dtype=torch.float64))


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"num": 0}, ValueError),
        ({"num": 2.5}, ValueError),
        ({"num": True}, ValueError),
        ({"x_range": (0.01,)}, ValueError),
        ({"x_range": (0.0, math.nan)}, ValueError),
        ({"x_range": "ab"}, ValueError),
        ({"dtype": torch.int64}, TypeError),
    ],
    ids=str,
)
def test_bad_arguments(kwargs, error):
    with pytest.raises(error):
        paper_trajectory("index", **kwargs)
