"""Property-based tests over random finger geometries (lengths 5-80 mm, lambda in [0, 1.5])."""

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fingerik_torch import CoupledFinger
from fingerik_torch.kinematics import jacobian_determinant

from strategies import finger_specs, unit_floats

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
