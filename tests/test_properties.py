"""Property-based tests over random finger geometries: lengths 5-80 mm and lambda in [0, 1.5] (``finger_specs``),
and for the exact solver also lengths 1 mm to 1 m and lambda in (-1, 3] (``wide_finger_specs``)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fingerik_torch import CoupledFinger, FingerSpec, solve_exact, workspace
from fingerik_torch.kinematics import jacobian_determinant
from fingerik_torch.learn.gradients import paper_gradients
from fingerik_torch.learn.mlp import PaperMLP
from fingerik_torch.solve.amortized import sample_reachable

from strategies import finger_specs, unit_floats

pytestmark = pytest.mark.usefixtures("one_thread")
PROPERTY_SETTINGS = settings(max_examples=40, deadline=None)


@PROPERTY_SETTINGS
@given(spec=finger_specs(), theta1=st.floats(-math.pi, math.pi), theta2=st.floats(-math.pi, math.pi))
def test_jacobian_matches_jacrev(spec, theta1, theta2):
    finger = CoupledFinger(spec)
    theta = torch.tensor([theta1, theta2], dtype=torch.float64)
    torch.testing.assert_close(finger.jacobian(theta), torch.func.jacrev(finger)(theta), rtol=0, atol=1e-15)


@PROPERTY_SETTINGS
@given(spec=finger_specs(), fraction=unit_floats)
def test_solution_branch_is_monotone(spec, fraction):
    """det J > 0 inside (0, theta2*), so abs(g) falls strictly from r_max to r_min there."""
    finger = CoupledFinger(spec)
    theta2_singular = float(finger.theta2_singular)
    theta2 = torch.tensor(theta2_singular * (0.001 + 0.998 * fraction), dtype=torch.float64)
    assert float(jacobian_determinant(theta2, finger.lengths, finger.coupling)) > 0.0
    r_min, r_max = (float(r) for r in finger.reach)
    tip = finger(torch.stack((torch.zeros_like(theta2), theta2)))
    assert r_min <= float(torch.linalg.vector_norm(tip)) <= r_max


# The exact solver, both ways round, and the hand-derived gradients -----------------------------
# Each example draws one geometry and a seed; the seed draws a small batch of joints or targets, so
# every example checks many points of that finger at the cost of one table build.
POINTS = 32
seeds = st.integers(min_value=0, max_value=2**31 - 1)
SOLVER_SETTINGS = settings(max_examples=30, deadline=None)


def _wrapped(angle: torch.Tensor) -> torch.Tensor:
    """The angle in (-pi, pi], so that theta1 = pi and theta1 = -pi compare equal."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


@SOLVER_SETTINGS
@given(spec=finger_specs(), seed=seeds)
def test_fk_then_solve_exact_recovers_the_joints(spec, seed):
    """Conditioning: abs(p) is stationary in theta2 at both ends of [0, theta2*] (det J = 0 there), so a
    rounding error of 1e-17 m in the fingertip moves the solution by about 1e-17 / abs(d abs(p) / d theta2),
    which grows without bound at theta2 = 0 and theta2 = theta2*. theta2 is therefore drawn from
    [1e-3, 1 - 1e-3] * theta2*, where that amplification stays far below 1e-9 rad for these geometries."""
    finger = CoupledFinger(spec)
    generator = torch.Generator().manual_seed(seed)
    theta2_singular = float(finger.theta2_singular)
    uniform = torch.rand(POINTS, 2, generator=generator, dtype=torch.float64)
    theta1 = (2.0 * uniform[:, 0] - 1.0) * math.pi
    theta2 = theta2_singular * (1e-3 + (1.0 - 2e-3) * uniform[:, 1])
    theta = torch.stack((theta1, theta2), dim=-1)
    result = solve_exact(finger, finger(theta))
    assert bool(result.solved.all())
    torch.testing.assert_close(_wrapped(result.theta[:, 0] - theta1), torch.zeros_like(theta1), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.theta[:, 1], theta2, rtol=0, atol=1e-9)


@SOLVER_SETTINGS
@given(spec=finger_specs(), seed=seeds)
def test_solve_exact_then_fk_reaches_the_target(spec, seed):
    finger = CoupledFinger(spec)
    targets = sample_reachable(finger, (POINTS,), torch.Generator().manual_seed(seed))
    result = solve_exact(finger, targets)
    assert bool(result.solved.all())
    theta2 = result.theta[:, 1]
    # the solution branch [0, theta2*], except below its r_min, where abs(g) falls lower after theta2*
    on_branch = torch.linalg.vector_norm(targets, dim=-1) >= workspace.reach(finger.lengths, finger.coupling)[0]
    assert bool((theta2 >= 0.0).all()) and bool((theta2 <= finger.theta2_singular)[on_branch].all())
    reached = torch.linalg.vector_norm(finger(result.theta) - targets, dim=-1)  # independent of result.error
    assert float(reached.max()) <= 1e-9


@settings(max_examples=25, deadline=None)
@given(spec=finger_specs(), seed=seeds)
def test_paper_gradients_match_autograd(spec, seed):
    finger = CoupledFinger(spec)
    generator = torch.Generator().manual_seed(seed)
    net = PaperMLP(generator=generator)
    targets = sample_reachable(finger, (8,), generator)
    expected = dict(net.named_parameters())
    loss = 0.5 * (targets - finger(net(targets))).square().sum()  # eq. 12, summed over the batch
    gradients = torch.autograd.grad(loss, list(expected.values()))
    derived = paper_gradients(net, finger, targets)
    assert derived.keys() == expected.keys()
    for (name, _), autograd_gradient in zip(expected.items(), gradients, strict=True):
        scale = float(autograd_gradient.abs().max())
        torch.testing.assert_close(derived[name], autograd_gradient, rtol=0, atol=1e-10 * scale, msg=name)


# Lengths 1 mm to 1 m (log-uniform) and lambda in (-1, 3]: this covers fingers where det J has a deep
# minimum inside (0, theta2*), so that abs(g) is nearly flat there and the table guess is poor.
log_lengths = st.floats(min_value=-3.0, max_value=0.0).map(lambda exponent: 10.0**exponent)
wide_couplings = st.floats(min_value=-1.0, max_value=3.0, exclude_min=True)
SWEEP_POINTS = 1001


@st.composite
def wide_finger_specs(draw) -> FingerSpec:
    return FingerSpec("wide", (draw(log_lengths), draw(log_lengths), draw(log_lengths)), draw(wide_couplings))


@settings(max_examples=60, deadline=None)
@given(spec=wide_finger_specs(), seed=seeds)
def test_solve_exact_is_exact_on_a_dense_sweep_of_theta2(spec, seed):
    """FK targets of theta2 over the whole of [0, theta2*], ends included (theta1 random): every one
    SOLVED, its fingertip to about 1e-15 of the finger's size, theta2 on the solution branch."""
    finger = CoupledFinger(spec)
    theta2_singular = float(finger.theta2_singular)
    theta2 = torch.linspace(0.0, theta2_singular, SWEEP_POINTS, dtype=torch.float64)
    theta1 = (
        2.0 * torch.rand(SWEEP_POINTS, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) - 1.0
    ) * math.pi
    targets = finger(torch.stack((theta1, theta2), dim=-1))
    result = solve_exact(finger, targets)
    assert result.counts()["SOLVED"] == SWEEP_POINTS, result.counts()
    reached = torch.linalg.vector_norm(finger(result.theta) - targets, dim=-1)
    assert float(reached.max()) <= 2e-15 * spec.reach_max
    solved_theta2 = result.theta[:, 1]
    assert bool((solved_theta2 >= 0.0).all()) and bool((solved_theta2 <= theta2_singular).all())


# Joint limits: any theta1 range (whole turns, beyond +-pi), theta2 of either sign up to pi ----------
theta1_ranges = st.tuples(st.floats(-8.0, 8.0), st.floats(0.0, 8.0)).map(lambda pair: (pair[0], pair[0] + pair[1]))
theta2_ranges = st.tuples(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi)).map(
    lambda pair: tuple(sorted(pair))
)
joint_limits = st.one_of(st.none(), st.tuples(theta1_ranges, theta2_ranges))
CORNERS = torch.tensor([[0, 0], [0, 1], [1, 0], [1, 1], [0.5, 0], [0.5, 1], [0, 0.5], [1, 0.5]], dtype=torch.float64)


@settings(max_examples=30, deadline=None)
@given(spec=wide_finger_specs(), limits=joint_limits, seed=seeds)
def test_fk_of_joints_inside_random_limits_is_solved(spec, limits, seed):
    """FK of random joints inside random limits (their corners and edges included): SOLVED both ways (the
    batched solver and the latency path), the fingertip to rounding of the finger's size, the joints
    inside the limits. Without limits theta2 spans [-pi, pi]."""
    finger = CoupledFinger(FingerSpec("limited", spec.lengths, spec.coupling, limits))
    (lower1, upper1), (lower2, upper2) = limits or ((-4.0, 4.0), (-math.pi, math.pi))
    lower, upper = (torch.tensor(bounds, dtype=torch.float64) for bounds in ((lower1, lower2), (upper1, upper2)))
    uniform = torch.rand(POINTS, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    theta = lower + torch.cat((uniform, CORNERS)) * (upper - lower)
    targets = finger(theta)
    for result in (solve_exact(finger, targets), solve_exact(finger, targets[:4])):
        assert bool(result.solved.all()), result
        inside = (result.theta >= finger.limits[:, 0]) & (result.theta <= finger.limits[:, 1])
        assert bool(inside.all())
        reached = torch.linalg.vector_norm(finger(result.theta) - targets[: len(result.theta)], dim=-1)
        # 1e-13: at a corner of the limits of a wide finger, theta1 is off by some 50 ulps where torch's
        # scalar sin/cos serve (1e-14 of the reach; 1e-16 with AVX2 kernels): the bound holds on any CPU
        assert float(reached.max()) <= 1e-13 * spec.reach_max
    assert bool(finger.is_reachable(targets).all())
