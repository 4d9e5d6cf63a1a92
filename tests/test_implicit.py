"""Implicit differentiation through solve_exact and solve_dls: gradcheck, the identity fk o solve, zeros."""

import math

import pytest
import torch
from torch import nn
from torch.func import functional_call

from fingerik_torch import INDEX, LITTLE, CoupledFinger, Hand
from fingerik_torch.kinematics import fingertip_jacobian
from fingerik_torch.solve.dls import solve_dls
from fingerik_torch.solve.exact import solve_exact
from fingerik_torch.solve.implicit import attach_implicit_gradient, solve_2x2

from conftest import SPECS

# DLS run to rounding, so that finite differences see the true solution map


pytestmark = pytest.mark.usefixtures("one_thread")


SOLVERS = {
    "exact": solve_exact,
    "dls": lambda finger, targets: solve_dls(finger, targets, tolerance=1e-13, max_iterations=200),
}


def inner_targets(finger, generator, count):
    """Targets well inside the annulus (det J far from 0), as FK of theta2 in [0.3, theta2* - 0.3]."""
    theta2_singular = finger.theta2_singular.detach()
    theta1 = (torch.rand(count, *theta2_singular.shape, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
    fraction = torch.rand(theta1.shape, generator=generator, dtype=torch.float64)
    theta2 = 0.3 + fraction * (theta2_singular - 0.6)
    with torch.no_grad():
        return finger(torch.stack((theta1, theta2), dim=-1))


@pytest.mark.parametrize(
    ("solver", "spec"), [("exact", spec) for spec in SPECS] + [("dls", INDEX)], ids=lambda v: getattr(v, "name", v)
)
def test_gradcheck_targets(solver, spec, generator):
    finger = CoupledFinger(spec)
    targets = inner_targets(finger, generator, 3).requires_grad_()
    solve = SOLVERS[solver]
    assert torch.autograd.gradcheck(lambda p: solve(finger, p).theta, (targets,))


@pytest.mark.parametrize("solver", SOLVERS, ids=str)
def test_gradcheck_targets_hand(solver, generator):
    hand = Hand()
    targets = inner_targets(hand, generator, 1).requires_grad_()
    solve = SOLVERS[solver]
    assert torch.autograd.gradcheck(lambda p: solve(hand, p).theta, (targets,))


class Solved(nn.Module):
    """theta of the solved targets as a function of the finger's parameters (for functional_call)."""

    def __init__(self, finger, solve):
        super().__init__()
        self.finger, self.solve = finger, solve

    def forward(self, targets):
        return self.solve(self.finger, targets).theta


@pytest.mark.parametrize(("solver", "fingers"), [("exact", 1), ("dls", 1), ("exact", 2)], ids=str)
def test_gradcheck_learnable_parameters(solver, fingers, generator):
    finger = CoupledFinger(INDEX, learnable=True) if fingers == 1 else Hand((INDEX, LITTLE), learnable=True)
    module = Solved(finger, SOLVERS[solver])
    targets = inner_targets(finger, generator, 2)
    names = [name for name, _ in module.named_parameters()]
    assert names == ["finger.link_lengths.raw", "finger.joint_coupling.raw"]
    values = tuple(parameter.detach().clone().requires_grad_() for parameter in module.parameters())

    def theta_of(*raw):
        return functional_call(module, dict(zip(names, raw, strict=True)), (targets,))

    assert torch.autograd.gradcheck(theta_of, values)


def test_gradients_reach_learnable_parameters_and_targets(generator):
    finger = CoupledFinger(INDEX, learnable=True)
    targets = inner_targets(finger, generator, 5).requires_grad_()
    solve_exact(finger, targets).theta.sum().backward()
    assert targets.grad is not None and bool(targets.grad.isfinite().all()) and bool((targets.grad != 0).any())
    for parameter in finger.parameters():
        assert parameter.grad is not None and bool((parameter.grad != 0).any())


def test_fk_of_solution_has_identity_jacobian(generator):
    finger = CoupledFinger(INDEX)
    targets = inner_targets(finger, generator, 4)
    jacobian = torch.autograd.functional.jacobian(lambda p: finger(solve_exact(finger, p).theta), targets)  # (4,2,4,2)
    identity = torch.eye(8, dtype=torch.float64).reshape(4, 2, 4, 2)
    assert torch.allclose(jacobian, identity, rtol=0, atol=1e-10)


def test_gradient_is_inverse_jacobian(generator):
    finger = CoupledFinger(INDEX)
    targets = inner_targets(finger, generator, 3)
    theta = solve_exact(finger, targets).theta
    jacobian = torch.autograd.functional.jacobian(lambda p: solve_exact(finger, p).theta, targets)  # (3,2,3,2)
    blocks = torch.stack([jacobian[i, :, i, :] for i in range(3)])
    expected = torch.linalg.inv(fingertip_jacobian(theta, finger.lengths, finger.coupling))
    assert torch.allclose(blocks, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("solver", SOLVERS, ids=str)
def test_failed_targets_get_zero_gradient(solver):
    finger = CoupledFinger(INDEX, learnable=True)
    targets = torch.tensor([[0.05, 0.05], [0.3, 0.0], [0.0, 0.0], [math.nan, 0.0]], dtype=torch.float64)
    targets.requires_grad_()
    result = SOLVERS[solver](finger, targets)
    assert result.status.tolist() == [0, 1, 1, 2]
    result.theta.sum().backward()
    assert bool((targets.grad[0] != 0).all())
    assert bool((targets.grad[1:] == 0).all())
    for parameter in finger.parameters():
        assert bool(parameter.grad.isfinite().all()) and bool((parameter.grad != 0).any())


def test_singular_circles_get_zero_gradient():
    finger = CoupledFinger(INDEX)
    r_min, r_max = (float(r) for r in finger.reach)
    targets = torch.tensor([[r_max, 0.0], [0.0, r_min], [0.05, 0.05]], dtype=torch.float64, requires_grad=True)
    result = solve_exact(finger, targets)
    assert bool(result.solved.all())
    result.theta.sum().backward()
    assert bool((targets.grad[:2] == 0).all()) and bool((targets.grad[2] != 0).all())


def test_value_unchanged_by_attached_gradient(generator):
    finger = CoupledFinger(INDEX)
    targets = inner_targets(finger, generator, 50)
    plain = solve_exact(finger, targets)
    attached = solve_exact(finger, targets.clone().requires_grad_())
    assert attached.theta.requires_grad and not plain.theta.requires_grad
    assert torch.equal(attached.theta.detach(), plain.theta)
    with torch.no_grad():
        assert not solve_exact(finger, targets.clone().requires_grad_()).theta.requires_grad


def test_attach_works_on_any_finger_with_fk_and_jacobian(generator):
    finger = CoupledFinger(INDEX)
    targets = inner_targets(finger, generator, 3).requires_grad_()
    theta = solve_exact(finger, targets.detach()).theta
    status = torch.zeros(3, dtype=torch.int8)
    attached = attach_implicit_gradient(finger, theta, targets, status)
    (gradient,) = torch.autograd.grad(attached[:, 1].sum(), targets)
    inverse = torch.linalg.inv(finger.jacobian(theta))
    assert torch.allclose(gradient, inverse[:, 1, :], rtol=1e-12, atol=1e-12)


def test_solve_2x2_matches_linalg(generator):
    matrix = torch.randn(10, 2, 2, generator=generator, dtype=torch.float64)
    rhs = torch.randn(10, 2, generator=generator, dtype=torch.float64)
    solution, determinant = solve_2x2(matrix, rhs)
    assert torch.allclose(solution, torch.linalg.solve(matrix, rhs), rtol=1e-10, atol=1e-12)
    assert torch.allclose(determinant, torch.linalg.det(matrix), rtol=1e-12, atol=1e-14)
