"""Implicit differentiation through solve_exact and solve_dls: gradcheck, the identity fk o solve, zeros."""

import math

import pytest
import torch
from torch import nn
from torch.func import functional_call

from fingerik_torch import INDEX, LITTLE, CoupledFinger, FingerSpec, PlanarHand, load_hand
from fingerik_torch.kinematics import fingertip_jacobian
from fingerik_torch.solve.dls import solve_dls
from fingerik_torch.solve.exact import solve_exact
from fingerik_torch.solve.implicit import attach_implicit_gradient, solve_2x2
from fingerik_torch.workspace import constants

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
    hand = PlanarHand()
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
    finger = CoupledFinger(INDEX, learnable=True) if fingers == 1 else PlanarHand((INDEX, LITTLE), learnable=True)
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


# whole-hand models ---------------------------------------------------------------------------------
def _inside(model, count, seed):
    lower, upper = model.limits[:, 0], model.limits[:, 1]
    span = upper - lower
    fraction = torch.rand(count, model.dof, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return lower + (0.1 + 0.8 * fraction) * span


def _solve_tree(model, targets, **options):
    return solve_dls(model, targets, tolerance=1e-13, max_iterations=200, **options).theta


@pytest.mark.parametrize("name", ["coupled_hand", "finger_tree"])
def test_gradcheck_whole_hand_targets(name):
    """Over-determined units (a one-joint finger and a 3-D tip; the planar finger's z row): (J^T W J)^-1 J^T W."""
    spec = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-0.5, 1.2), (0.1, 1.4)))
    model = load_hand(name) if name == "coupled_hand" else CoupledFinger(spec).to_tree()
    targets = model(_inside(model, 2, seed=1)).requires_grad_()
    weights = torch.linspace(0.5, 2.0, len(model.tip_names), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p: _solve_tree(model, p, weights=weights), (targets,))


def test_gradcheck_whole_hand_learnable_coupling():
    model = load_hand("coupled_hand", learnable=True)
    module = Solved(model, lambda hand, p: solve_dls(hand, p, tolerance=1e-13, max_iterations=200))
    targets = model(_inside(model, 2, seed=2)).detach()
    names = [name for name, _ in module.named_parameters()]
    assert names == ["finger.coupling.multiplier", "finger.coupling.offset"]
    values = tuple(parameter.detach().clone().requires_grad_() for parameter in module.parameters())

    def theta_of(*raw):
        return functional_call(module, dict(zip(names, raw, strict=True)), (targets,))

    assert torch.autograd.gradcheck(theta_of, values)


def test_redundant_hand_gets_the_minimum_norm_gradient():
    """A 4-joint finger and a 3-D tip: d theta / d p is the pseudo-inverse of the finger's Jacobian block."""
    model = load_hand("hand16")
    targets = model(_inside(model, 3, seed=3))
    theta = _solve_tree(model, targets)
    jacobian = torch.func.jacrev(lambda p: _solve_tree(model, p))(targets)  # (3, 16, 3, 4, 3)
    tips = torch.func.jacrev(lambda p: model(_solve_tree(model, p)))(targets)  # fk o solve = identity
    assert torch.allclose(tips.reshape(36, 36), torch.eye(36, dtype=torch.float64), rtol=0, atol=1e-10)
    block = model.jacobian(theta)[0, 0, :, :4]  # the index finger: 3 x 4
    expected = torch.linalg.pinv(block)
    assert torch.allclose(jacobian[0, :4, 0, 0, :], expected, rtol=1e-8, atol=1e-10)
    assert bool((jacobian[0, 4:, 0, 0, :] == 0).all())  # the other fingers do not move


def test_whole_hand_failed_and_ignored_tips_get_zero_gradient():
    model = load_hand("coupled_hand")
    targets = model(_inside(model, 3, seed=4))
    targets[1] += 1.0  # unreachable
    targets[2, 3, 0] = math.nan  # invalid
    targets.requires_grad_()
    weights = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    result = solve_dls(model, targets, weights=weights)
    assert result.status.tolist() == [0, 1, 2]
    result.theta.sum().backward()
    assert bool(targets.grad.isfinite().all())
    assert bool((targets.grad[0, :4] != 0).any(-1).all()) and bool((targets.grad[0, 4] == 0).all())
    assert bool((targets.grad[1:] == 0).all())


def test_whole_hand_singular_pose_has_a_finite_gradient():
    """The stretched finger (theta2 = 0, on the outer singular circle): the regular direction only, no NaN
    (the planar path gives zero there, ``test_singular_circles_get_zero_gradient``)."""
    tree = CoupledFinger(INDEX).to_tree()
    targets = torch.tensor([[[INDEX.reach_max, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    result = solve_dls(tree, targets, initial=torch.tensor([[0.0, 0.0]], dtype=torch.float64))
    assert bool(result.solved.all())
    (gradient,) = torch.autograd.grad(result.theta.sum(), targets)
    # both columns of J point along y (rank 1): the minimum-norm change moves theta1 and theta2 together
    reach, arm = INDEX.reach_max, INDEX.lengths[1] + (1.0 + INDEX.coupling) * INDEX.lengths[2]
    assert bool(gradient.isfinite().all()) and bool((gradient[0, 0, ::2] == 0).all())
    assert abs(float(gradient[0, 0, 1]) - (reach + arm) / (reach**2 + arm**2)) < 1e-9


# derivatives that are refused ----------------------------------------------------------------------
def _refusal_cases():
    finger = CoupledFinger(INDEX)
    tree = load_hand("coupled_hand")
    point = finger(torch.tensor([0.3, 0.8], dtype=torch.float64))
    return {
        "exact": (lambda p: solve_exact(finger, p).theta, point),
        "dls": (lambda p: solve_dls(finger, p).theta, point),
        "dls-hand": (lambda p: solve_dls(finger, p[None].expand(12, 2)).theta, point),  # the batched loop
        "dls-tree": (lambda p: solve_dls(tree, p).theta, tree(_inside(tree, 1, seed=5))[0]),
    }


@pytest.mark.parametrize("transform", ["hessian", "jacfwd"])
def test_a_refused_solve_leaves_nothing_behind_for_the_next(transform):
    """A finger's constants first computed inside a transform are not kept: a later solve of the same geometry
    (another finger object) differentiates normally."""
    spec = FingerSpec("fresh", (0.0471, 0.0263, 0.0187), 0.71 + 0.01 * ["hessian", "jacfwd"].index(transform))
    finger = CoupledFinger(spec)
    point = finger(torch.tensor([0.3, 0.8], dtype=torch.float64))
    solve = lambda p: solve_dls(finger, p).theta  # noqa: E731
    refused = {"hessian": torch.func.hessian(lambda p: solve(p).sum()), "jacfwd": torch.func.jacfwd(solve)}
    with pytest.raises(NotImplementedError):
        refused[transform](point)
    other = CoupledFinger(FingerSpec("locked", spec.lengths, spec.coupling, limits=((-1, 1), (0.8, 0.8))))
    jacobian = torch.func.jacrev(lambda p: solve_dls(other, p).theta)(point)
    constants._cache.clear()
    expected = torch.func.jacrev(lambda p: solve_dls(other, p).theta)(point)  # constants computed afresh
    assert jacobian[1].eq(0).all() and jacobian[0].ne(0).any() and torch.equal(jacobian, expected)


@pytest.mark.parametrize("case", ["exact", "dls", "dls-hand", "dls-tree"])
def test_forward_mode_and_second_order_are_refused(case):
    solve, point = _refusal_cases()[case]
    first = torch.func.jacrev(solve)(point)
    assert bool(first.isfinite().all()) and bool((first != 0).any())
    with pytest.raises(NotImplementedError, match="forward-mode"):
        torch.func.jacfwd(solve)(point)
    with pytest.raises(NotImplementedError, match="forward-mode"), torch.autograd.forward_ad.dual_level():
        solve(torch.autograd.forward_ad.make_dual(point, torch.ones_like(point)))
    with pytest.raises(NotImplementedError, match="second derivatives"):
        torch.func.jacrev(torch.func.jacrev(solve))(point)
    with pytest.raises(NotImplementedError, match="second derivatives"):  # forward over reverse mode
        torch.func.hessian(lambda p: solve(p).sum())(point)
    targets = point.clone().requires_grad_()
    (gradient,) = torch.autograd.grad(solve(targets).sum(), targets, create_graph=True)  # first order: fine
    assert torch.allclose(gradient, first.flatten(0, first.dim() - point.dim() - 1).sum(0))
    with pytest.raises(NotImplementedError, match="second derivatives"):
        gradient.sum().backward()


def test_second_derivative_in_the_geometry_is_refused():
    finger = CoupledFinger(INDEX, learnable=True)
    targets = finger(torch.tensor([[0.3, 0.8]], dtype=torch.float64)).detach()
    theta = solve_exact(finger, targets).theta
    (gradient,) = torch.autograd.grad(theta.sum(), finger.joint_coupling.raw, create_graph=True)
    with pytest.raises(NotImplementedError, match="second derivatives"):
        gradient.backward()
