"""solve_exact, is_reachable and reach over the joint limits a FingerSpec gives: any theta1 range (whole
turns included), negative theta2, theta2 up to pi, lambda in (-1, 3]; both the batched solver and the
latency path (at most 8 targets, on Python floats)."""

import math

import pytest
import torch

from fingerik_torch import INDEX, CoupledFinger, FingerSpec, PlanarHand, Status, solve_dls, solve_exact, workspace
from fingerik_torch.solve.exact import ExactSettings, _solve_batch

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
PI = math.pi
SMALL = (0.04, 0.03, 0.02)  # abs(g) falls below r_min after theta2* for lambda = 2 and 3: abs(g(pi)) = 0.01 m
LIMITED = {
    "theta1-past-pi": FingerSpec("past", INDEX.lengths, INDEX.coupling, limits=((2.5, 4.0), (0.0, 2.0))),
    "theta1-below-minus-pi": FingerSpec("below", INDEX.lengths, INDEX.coupling, limits=((-5.0, -3.0), (0.0, 2.0))),
    "negative-theta2": FingerSpec("negative", INDEX.lengths, INDEX.coupling, limits=((-1.0, 1.0), (-2.0, -0.1))),
    "both-signs": FingerSpec("both", INDEX.lengths, INDEX.coupling, limits=((0.2, 0.9), (-1.5, 2.8))),
    "whole-turns": FingerSpec("turns", INDEX.lengths, INDEX.coupling, limits=((-10.0, 10.0), (-PI, PI))),
    "lambda-2-wide": FingerSpec("lambda2", SMALL, 2.0, limits=((-PI, PI), (-PI, PI))),
    "lambda-3-wide": FingerSpec("lambda3", SMALL, 3.0, limits=((-PI, PI), (0.0, PI))),
    "lambda-3-narrow-theta1": FingerSpec("lambda3n", SMALL, 3.0, limits=((0.3, 1.0), (-PI, PI))),
    "lambda-minus-half": FingerSpec("lambda-half", SMALL, -0.5, limits=((-PI, PI), (0.0, PI))),
    "lambda-2-unlimited": FingerSpec("lambda2u", SMALL, 2.0),
    "one-sided": FingerSpec("one-sided", INDEX.lengths, INDEX.coupling, limits=((-math.inf, -2.0), (0.5, math.inf))),
    "locked": FingerSpec("locked", INDEX.lengths, INDEX.coupling, limits=((0.7, 0.7), (1.1, 1.1))),
}


def box_of(finger: CoupledFinger) -> tuple[torch.Tensor, torch.Tensor]:
    """The joint limits ``(2,)`` each, an unbounded side replaced by -pi or pi (theta2) or a turn (theta1)."""
    lower, upper = finger.limits.unbind(-1)
    lower = torch.where(lower.isfinite(), lower, torch.minimum(upper - 2 * PI, torch.tensor(-PI, dtype=F64)))
    upper = torch.where(upper.isfinite(), upper, torch.maximum(lower + 2 * PI, torch.tensor(PI, dtype=F64)))
    return lower, upper


def joints_inside(finger: CoupledFinger, count: int, generator: torch.Generator) -> torch.Tensor:
    """``(count, 2)`` joints inside the limits: random ones, the box's corners and the middle of its edges."""
    lower, upper = box_of(finger)
    uniform = torch.rand(count, 2, generator=generator, dtype=F64)
    edges = torch.tensor([[0, 0], [0, 1], [1, 0], [1, 1], [0.5, 0], [0.5, 1], [0, 0.5], [1, 0.5]], dtype=F64)
    return lower + torch.cat((uniform, edges)) * (upper - lower)


def assert_inside_limits(finger: CoupledFinger, theta: torch.Tensor) -> None:
    lower, upper = finger.limits.unbind(-1)
    assert bool(((theta >= lower) & (theta <= upper)).all()), theta[~((theta >= lower) & (theta <= upper)).all(-1)]


def solve_both_ways(finger, targets, **options):
    """The batched solver on all targets and the latency path one target at a time."""
    batched = _solve_batch(finger, targets, ExactSettings(**options))
    one = [solve_exact(finger, target, **options) for target in targets]
    return batched, {name: torch.stack([getattr(r, name) for r in one]) for name in ("theta", "error", "status")}


# item: solve_exact called the finger's own FK outputs UNREACHABLE ----------------------------------
@pytest.mark.parametrize(
    "spec, theta",
    [
        (LIMITED["theta1-past-pi"], (3.5, 0.8)),
        (LIMITED["theta1-below-minus-pi"], (-4.0, 1.0)),
        (LIMITED["negative-theta2"], (0.3, -1.0)),
        (LIMITED["lambda-2-wide"], (0.4, 3.0)),
        (LIMITED["lambda-3-wide"], (-0.4, 3.1)),
        (LIMITED["lambda-minus-half"], (1.0, 3.1)),
        (LIMITED["lambda-2-unlimited"], (0.4, -3.0)),
    ],
    ids=lambda value: value.name if isinstance(value, FingerSpec) else str(value),
)
def test_fk_of_joints_inside_the_limits_is_solved(spec, theta):
    finger = CoupledFinger(spec)
    theta = torch.tensor(theta, dtype=F64)
    target = finger(theta)
    assert bool(finger.is_reachable(target))
    for result in (solve_exact(finger, target), _solve_batch(finger, target[None], ExactSettings())):
        assert result.status.flatten().tolist() == [Status.SOLVED]
        assert_inside_limits(finger, result.theta.reshape(-1, 2))
        reached = torch.linalg.vector_norm(finger(result.theta.reshape(-1, 2)) - target, dim=-1)
        assert float(reached.max()) <= 1e-15


def test_the_reported_target_as_solve_dls_finds_it():
    finger = CoupledFinger(LIMITED["theta1-past-pi"])
    target = finger(torch.tensor([3.5, 0.8], dtype=F64))
    peer = solve_dls(finger, target)
    assert peer.status == Status.SOLVED
    result = solve_exact(finger, target)
    assert result.status == Status.SOLVED
    torch.testing.assert_close(result.theta, peer.theta, rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", sorted(LIMITED))
def test_every_fk_output_inside_the_limits_is_solved_both_ways(name, generator):
    finger = CoupledFinger(LIMITED[name])
    theta = joints_inside(finger, 200, generator)
    targets = finger(theta)
    batched, one = solve_both_ways(finger, targets)
    for result in (batched.theta, one["theta"]):
        assert_inside_limits(finger, result)
        reached = torch.linalg.vector_norm(finger(result) - targets, dim=-1)
        assert float(reached.max()) <= 1e-15 * LIMITED[name].reach_max * 10
    assert batched.status.tolist() == one["status"].tolist() == [Status.SOLVED] * len(targets)
    assert bool(finger.is_reachable(targets).all())


@pytest.mark.parametrize("name", sorted(LIMITED))
def test_targets_outside_get_the_nearest_point_of_the_limited_workspace(name, generator):
    """Against a dense scan of the joint box: UNREACHABLE with the nearest point's joints (its distance is
    the scan's minimum to within the scan's resolution), inside the limits, the same both ways round."""
    spec = LIMITED[name]
    finger = CoupledFinger(spec)
    targets = (torch.rand(40, 2, generator=generator, dtype=F64) * 2 - 1) * 1.3 * spec.reach_max
    batched, one = solve_both_ways(finger, targets)
    assert batched.status.tolist() == one["status"].tolist()
    torch.testing.assert_close(one["error"], batched.error, rtol=0, atol=1e-15)
    lower, upper = box_of(finger)
    steps = torch.linspace(0, 1, 401, dtype=F64)
    grid = torch.stack(
        torch.meshgrid(
            lower[0] + steps * (upper[0] - lower[0]), lower[1] + steps * (upper[1] - lower[1]), indexing="ij"
        ),
        -1,
    )
    tips = finger(grid.reshape(-1, 2))  # (401^2, 2)
    scan = torch.cdist(targets, tips).amin(-1)
    spacing = (
        float((upper - lower).max()) / 400 * spec.reach_max * 2.5 + 1e-15
    )  # the most a tip moves between neighbours
    assert_inside_limits(finger, batched.theta)
    reached = torch.linalg.vector_norm(finger(batched.theta) - targets, dim=-1)
    torch.testing.assert_close(reached, batched.error, rtol=0, atol=1e-15)
    assert bool((batched.error <= scan + 1e-12).all()), "never farther than a point of the scan"
    assert bool((batched.error >= scan - spacing).all())
    unreachable = batched.status == Status.UNREACHABLE
    assert bool((scan[unreachable] > 1e-9).all()) and bool((scan[~unreachable] <= spacing).all())
    assert torch.equal(finger.is_reachable(targets, tolerance=1e-9), ~unreachable)


def test_the_presets_keep_the_solution_branch(generator):
    """Without limits theta2 spans [-pi, pi], but a target of the annulus keeps its solution in [0, theta2*]
    and theta1 in (-pi, pi], and the reach is the annulus of Table 1's fingers."""
    hand = PlanarHand()
    theta = torch.rand(500, 4, 2, generator=generator, dtype=F64) * torch.tensor([2 * PI, 1.0]) - torch.tensor([PI, 0])
    theta[..., 1] *= hand.theta2_singular
    result = solve_exact(hand, hand(theta))
    assert bool(result.solved.all())
    torch.testing.assert_close(result.theta[..., 1], theta[..., 1], rtol=0, atol=1e-7)
    r_min, r_max = hand.reach
    branch = workspace.reach(hand.lengths, hand.coupling)
    torch.testing.assert_close(r_min, branch[0], rtol=0, atol=0)
    torch.testing.assert_close(r_max, branch[1], rtol=0, atol=0)


def test_reach_is_the_range_over_the_limits():
    unlimited = CoupledFinger(FingerSpec("odd", SMALL, 2.0))
    assert float(unlimited.reach[0]) == pytest.approx(0.01, abs=1e-15)  # abs(g(pi)) = l1 - l2 - l3 in magnitude
    assert float(workspace.reach(unlimited.lengths, unlimited.coupling)[0]) > 0.03  # the branch's r_min
    bent = CoupledFinger(FingerSpec("bent", INDEX.lengths, INDEX.coupling, limits=((-1.0, 1.0), (0.5, 1.0))))
    tips = bent(torch.tensor([[0.0, 1.0], [0.0, 0.5]], dtype=F64))
    torch.testing.assert_close(torch.stack(bent.reach), torch.linalg.vector_norm(tips, dim=-1), rtol=1e-15, atol=0)
    mirrored = CoupledFinger(FingerSpec("mirrored", INDEX.lengths, INDEX.coupling, limits=((-1.0, 1.0), (-1.0, -0.5))))
    torch.testing.assert_close(torch.stack(mirrored.reach), torch.stack(bent.reach), rtol=1e-15, atol=0)


def test_hand_of_limited_and_free_fingers_equals_its_fingers(generator):
    specs = [LIMITED["theta1-past-pi"], INDEX, LIMITED["negative-theta2"], LIMITED["lambda-3-narrow-theta1"]]
    hand = PlanarHand(specs)
    targets = torch.stack([(torch.rand(100, 2, generator=generator, dtype=F64) * 2 - 1) * 0.11 for _ in specs], 1)
    together = solve_exact(hand, targets)
    for index, spec in enumerate(specs):
        alone = solve_exact(CoupledFinger(spec), targets[:, index])
        assert together.status[:, index].tolist() == alone.status.tolist()
        torch.testing.assert_close(together.theta[:, index], alone.theta, rtol=0, atol=1e-12)


def test_float32_targets_inside_the_limits(generator):
    finger = CoupledFinger(LIMITED["theta1-past-pi"])
    targets = finger(joints_inside(finger, 100, generator)).float()
    result = solve_exact(finger, targets)
    assert bool(result.solved.all()) and result.theta.dtype == torch.float32
