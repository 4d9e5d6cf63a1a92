import math

import pytest
import torch

from fingerik_torch import INDEX, CoupledFinger, FingerSpec, PlanarHand, workspace
from fingerik_torch.kinematics import fingertip, jacobian_determinant, stretch_deficit

from conftest import SPECS

# Sec. 7.2 of Kim 2014, computed in float64: theta2,max (deg), theta2* (deg), r_min (mm), r_max (mm).
NOTES = {
    "index": (141.32, 139.34, 9.84, 105),
    "middle": (149.29, 148.59, 6.31, 121),
    "ring": (151.37, 150.63, 7.12, 112),
    "little": (150.95, 150.42, 4.77, 92),
}


def abs_g(finger, theta2):
    theta = torch.stack((torch.zeros_like(theta2), theta2), -1)
    return torch.linalg.vector_norm(finger(theta), dim=-1)


def test_values_of_the_notes(spec):
    finger = CoupledFinger(spec)
    theta2_max, theta2_singular, r_min_mm, r_max_mm = NOTES[spec.name]
    assert math.degrees(finger.theta2_max) == pytest.approx(theta2_max, abs=0.005)
    assert math.degrees(finger.theta2_singular) == pytest.approx(theta2_singular, abs=0.005)
    r_min, r_max = finger.reach
    assert 1e3 * float(r_min) == pytest.approx(r_min_mm, abs=0.005)
    assert 1e3 * float(r_max) == pytest.approx(r_max_mm, abs=1e-9)


def test_theta2_max_solves_the_auxiliary_equation(spec):
    t = CoupledFinger(spec).theta2_max
    _, l2, l3 = spec.lengths
    assert abs(l2 * math.sin(t) + l3 * math.sin((1 + spec.coupling) * t)) < 1e-14


def test_theta2_singular_is_where_det_j_vanishes_and_abs_g_turns(spec):
    finger = CoupledFinger(spec)
    t = finger.theta2_singular
    theta = torch.stack((torch.tensor(0.3, dtype=torch.float64), t))
    assert abs(torch.linalg.det(finger.jacobian(theta))) < 1e-15
    grid = torch.linspace(0, float(t), 2001, dtype=torch.float64)
    assert bool((abs_g(finger, grid).diff() < 0).all()), "abs(g) decreases strictly on [0, theta2*]"
    after = torch.linspace(float(t), float(t) + 0.05, 11, dtype=torch.float64)[1:]
    assert bool((abs_g(finger, after) > abs_g(finger, t)).all()), "theta2* is a local minimum"
    r_min, _ = finger.reach
    torch.testing.assert_close(r_min, abs_g(finger, t), rtol=1e-15, atol=0)


def test_first_local_minimum_not_the_global_one():
    """60/25/12 mm, lambda 1.4: abs(g) rises and falls again after theta2*."""
    finger = CoupledFinger(FingerSpec("odd", (0.060, 0.025, 0.012), 1.4))
    assert math.degrees(finger.theta2_singular) == pytest.approx(105.9, abs=0.05)
    at_pi = float(abs_g(finger, torch.tensor(math.pi, dtype=torch.float64)))
    assert at_pi < float(workspace.reach(finger.lengths, finger.coupling)[0])  # the solution branch's r_min
    assert float(finger.reach[0]) == pytest.approx(at_pi, rel=1e-15)  # theta2 spans [-pi, pi] without limits


def test_theta2_max_can_fall_before_theta2_singular():
    finger = CoupledFinger(FingerSpec("even", (0.025, 0.025, 0.025), 0.25))
    assert math.degrees(finger.theta2_max) == pytest.approx(160.0, abs=0.05)
    assert math.degrees(finger.theta2_singular) == pytest.approx(161.8, abs=0.05)


def test_stretch_deficit_matches_its_definition(spec, generator):
    finger = CoupledFinger(spec)
    theta2 = torch.rand(100, generator=generator, dtype=torch.float64) * math.pi
    deficit = stretch_deficit(theta2, finger.lengths, finger.coupling)
    r_max = sum(spec.lengths)
    torch.testing.assert_close(deficit**2, r_max**2 - abs_g(finger, theta2) ** 2, rtol=0, atol=1e-15)
    slope = torch.func.vmap(torch.func.grad(lambda t: stretch_deficit(t, finger.lengths, finger.coupling)))(theta2)
    torch.testing.assert_close(deficit * slope, jacobian_determinant(theta2, finger.lengths, finger.coupling))


def test_hand_workspace_is_batched_over_fingers():
    hand = PlanarHand()
    for index, spec in enumerate(SPECS):
        finger = CoupledFinger(spec)
        torch.testing.assert_close(hand.theta2_singular[index], finger.theta2_singular, rtol=1e-15, atol=0)
        torch.testing.assert_close(hand.theta2_max[index], finger.theta2_max, rtol=1e-15, atol=0)
        torch.testing.assert_close(hand.reach[0][index], finger.reach[0], rtol=1e-15, atol=0)


def test_r_min_is_differentiable_in_the_geometry():
    finger = CoupledFinger(INDEX, learnable=True)
    r_min = finger.reach[0]
    (grad_raw,) = torch.autograd.grad(r_min, finger.link_lengths.raw)
    step = 1e-6
    spec_up = FingerSpec("up", (INDEX.lengths[0] * (1 + step), *INDEX.lengths[1:]), INDEX.coupling)
    numeric = (float(CoupledFinger(spec_up).reach[0]) - r_min.item()) / step  # d r_min / d log l1
    assert float(grad_raw[0]) == pytest.approx(numeric, rel=1e-4)


def test_is_reachable(spec, generator):
    finger = CoupledFinger(spec)
    r_min, r_max = (float(r) for r in finger.reach)
    angle = torch.rand(6, generator=generator, dtype=torch.float64) * 2 * math.pi
    radii = torch.tensor([r_min - 1e-9, r_min, 0.5 * (r_min + r_max), r_max, r_max + 1e-9, 0.0], dtype=torch.float64)
    targets = radii[:, None] * torch.stack((angle.cos(), angle.sin()), -1)
    expected = torch.tensor([False, True, True, True, False, False])
    reachable = finger.is_reachable(
        targets * (1 + torch.tensor([0, 1e-15, 0, -1e-15, 0, 0], dtype=torch.float64))[:, None]
    )
    assert torch.equal(reachable, expected)
    nan_target = torch.tensor([[math.nan, 0.05], [math.inf, 0.0]], dtype=torch.float64)
    assert not finger.is_reachable(nan_target).any()
    assert finger.is_reachable(targets.reshape(2, 3, 2)).shape == (2, 3)


def test_reachable_tips_come_from_the_solution_branch(spec, generator):
    """Every FK of theta2 in [0, theta2*] lands in [r_min, r_max]."""
    finger = CoupledFinger(spec)
    theta = torch.rand(500, 2, generator=generator, dtype=torch.float64)
    theta = theta * torch.stack((torch.tensor(2 * math.pi, dtype=torch.float64), finger.theta2_singular))
    tips = fingertip(theta, finger.lengths, finger.coupling)
    assert bool(finger.is_reachable(tips, tolerance=1e-15).all())


@pytest.mark.parametrize("coupling", [5000.0, 1e5, 300.0, -0.999])
def test_theta2_singular_finds_a_dip_narrower_than_any_fixed_scan(coupling):
    """A high coupling makes det J fall through zero within about pi / (1 + lambda) of 0; the walk of
    ``first_sine_root`` never steps over a zero, however narrow the stretch before it."""
    spec = FingerSpec("coupled", INDEX.lengths, coupling)
    finger = CoupledFinger(spec)
    t = float(finger.theta2_singular)
    if coupling > 0:
        assert t < 2 * math.pi / (1 + coupling)
    grid = torch.linspace(0, t, 100_001, dtype=torch.float64)[1:-1]
    determinant = jacobian_determinant(grid, finger.lengths, finger.coupling)
    assert bool((determinant > 0).all()), "no earlier zero"
    if t < math.pi:
        at = jacobian_determinant(torch.tensor(t, dtype=torch.float64), finger.lengths, finger.coupling)
        assert abs(float(at)) <= 1e-13 * float(determinant.max())
        after = torch.tensor(min(t * (1 + 1e-6), math.pi), dtype=torch.float64)
        assert float(jacobian_determinant(after, finger.lengths, finger.coupling)) < 0


def test_theta2_singular_for_lambda_5000():
    finger = CoupledFinger(FingerSpec("stiff", INDEX.lengths, 5000.0))
    assert float(finger.theta2_singular) == pytest.approx(0.000628240, rel=1e-6)


def test_first_sine_root_of_a_plain_sine_and_no_root():
    amplitudes = torch.tensor([[1.0], [1.0]], dtype=torch.float64)
    frequencies = torch.tensor([[3.0], [0.25]], dtype=torch.float64)
    roots = workspace.first_sine_root(amplitudes, frequencies)  # sin(3 t): pi / 3; sin(t / 4): none in (0, pi]
    torch.testing.assert_close(roots, torch.tensor([math.pi / 3, math.pi], dtype=torch.float64), rtol=1e-15, atol=0)


def test_first_sine_root_that_needs_too_many_steps_raises(monkeypatch):
    monkeypatch.setattr(workspace, "MAX_SEARCH_STEPS", 2)
    with pytest.raises(ValueError, match=r"needs more than 2 certified steps.*not supported"):
        workspace.theta2_singular(torch.tensor(INDEX.lengths), torch.tensor(INDEX.coupling))


@pytest.mark.parametrize("coupling", [-0.5, 0.6175, 1.4, 2.0, 3.0])
def test_turning_points_are_the_sign_changes_of_det_j(coupling):
    """Against a dense scan of det J over (0, 2 pi]: every zero, in order, theta2* first."""
    lengths = torch.tensor([0.04, 0.03, 0.02], dtype=torch.float64)
    coupling = torch.tensor(coupling, dtype=torch.float64)
    upto = torch.tensor(2 * math.pi, dtype=torch.float64)
    points = workspace.turning_points(lengths, coupling, upto)
    points = points[points.isfinite()]
    grid = torch.linspace(1e-9, 2 * math.pi, 400_001, dtype=torch.float64)
    signs = jacobian_determinant(grid, lengths, coupling) >= 0
    changes = grid[1:][signs[1:] != signs[:-1]]
    singular = workspace.theta2_singular(lengths, coupling)
    if float(changes[0]) > math.pi:  # det J > 0 on (0, pi]: theta2* = pi, a bound of the pieces, not a zero
        changes = torch.cat((singular[None], changes))
    assert len(points) == len(changes) and bool((points > 0).all())
    torch.testing.assert_close(points, changes, rtol=0, atol=2e-5)
    assert float(points[0]) == float(singular)
    at = jacobian_determinant(points[changes != math.pi], lengths, coupling).abs()
    assert float(at.max()) <= 1e-15


def test_theta2_domain_stops_an_unbounded_side_at_pi():
    inf = math.inf
    limits = torch.tensor(
        [
            [[-inf, inf], [-inf, inf]],
            [[0.0, 1.0], [0.5, inf]],
            [[0.0, 1.0], [-inf, -4.0]],
            [[0.0, 1.0], [4.0, inf]],
            [[0.0, 1.0], [-0.2, 2.0]],
        ],
        dtype=torch.float64,
    )
    expected = [[-math.pi, math.pi], [0.5, math.pi], [-4.0, -4.0], [4.0, 4.0], [-0.2, 2.0]]
    assert workspace.theta2_domain(limits).tolist() == expected


def test_reach_with_limits_is_differentiable_in_the_geometry():
    spec = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-1.0, 1.0), (0.4, 1.2)))
    finger = CoupledFinger(spec, learnable=True)
    r_min, r_max = finger.reach
    (gradient,) = torch.autograd.grad(r_min + r_max, finger.link_lengths.raw)
    step = 1e-6
    up = FingerSpec("up", (spec.lengths[0] * (1 + step), *spec.lengths[1:]), spec.coupling, spec.limits)
    numeric = (sum(float(r) for r in CoupledFinger(up).reach) - float((r_min + r_max).detach())) / step
    assert float(gradient[0]) == pytest.approx(numeric, rel=1e-4)
