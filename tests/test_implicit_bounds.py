"""Implicit gradients at active joint limits: joints at a bound are held, the free joints' block is solved alone.

Checked against re-solving with ``solve_dls`` in float64: central differences where the joints at a bound stay
there both ways (locked joints) and at interior points, one-sided differences where a joint rests on its limit
(perturbations that keep it there; the other side follows the full system, as documented).
"""

import pytest
import torch
from torch import nn
from torch.func import functional_call

from fingerik_torch import (
    INDEX,
    CoupledFinger,
    FingerSpec,
    KinematicTree,
    PlanarHand,
    load_hand,
    solve_dls,
    solve_exact,
)
from fingerik_torch.solve.implicit import joints_at_bounds
from fingerik_torch.urdf import parse_urdf

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
LOCKED = 0.4


def _chain(limits, mimic: bool = False, learnable: bool = False) -> KinematicTree:
    """A spatial chain of three revolute joints (axes z, y, x) and a 3-D tip; ``mimic`` adds a joint that
    follows the second one, between the second and the third."""
    axes, origins = ["0 0 1", "0 1 0", "1 0 0"], ["0 0 0", "0.05 0 0", "0.04 0.01 0"]
    joints = []
    for index, ((lower, upper), axis, origin) in enumerate(zip(limits, axes, origins, strict=True)):
        joints.append((f"j{index}", axis, origin, f'<limit lower="{lower}" upper="{upper}" effort="1" velocity="1"/>'))
    if mimic:
        mimic_joint = ("follower", "0 1 0", "0.03 0 0.01", '<mimic joint="j1" multiplier="0.7" offset="0.1"/>')
        joints.insert(2, mimic_joint)
    text, parent = "", "l0"
    for index, (name, axis, origin, extra) in enumerate(joints):
        text += (
            f'<link name="l{index + 1}"/><joint name="{name}" type="revolute"><parent link="{parent}"/>'
            f'<child link="l{index + 1}"/><origin xyz="{origin}"/><axis xyz="{axis}"/>{extra}</joint>'
        )
        parent = f"l{index + 1}"
    text += f'<link name="tip"/><joint name="tip_joint" type="fixed"><parent link="{parent}"/><child link="tip"/>'
    text += '<origin xyz="0.03 0.005 0.002"/></joint>'
    return KinematicTree(parse_urdf(f'<robot name="chain"><link name="l0"/>{text}</robot>'), learnable=learnable)


def _solve(model, targets, initial=None):
    return solve_dls(model, targets, tolerance=1e-13, max_iterations=300, initial=initial)


def _theta(model, initial=None):
    return lambda targets: _solve(model, targets, initial).theta


def _central(solve, point, step=1e-6):
    """Central differences of ``solve`` at ``point``: ``(*out, *point)``."""
    columns = []
    for k in range(point.numel()):
        shift = torch.zeros_like(point).flatten()
        shift[k] = step
        shift = shift.reshape(point.shape)
        columns.append((solve(point + shift) - solve(point - shift)) / (2 * step))
    return torch.stack(columns, -1).reshape(*columns[0].shape, *point.shape)


def _central_along(solve, point, direction, step=1e-6):
    return (solve(point + step * direction) - solve(point - step * direction)) / (2 * step)


def _one_sided(solve, point, direction, step=1e-6):
    """The one-sided derivative of ``solve`` at ``point`` along ``direction`` (Richardson: O(step^2))."""
    base = solve(point)
    near, far = ((solve(point + h * direction) - base) / h for h in (step / 2, step))
    return 2 * near - far


def _along(jacobian, direction):
    """The autograd derivative ``(*out, *point)`` applied to ``direction``."""
    return (jacobian * direction).flatten(-direction.dim()).sum(-1)


# locked joints: held both ways, so central differences apply -----------------------------------------
def test_a_locked_joint_gets_zero_and_the_free_joints_their_least_squares_map():
    model = _chain([(-1, 1), (-1, 1.2), (LOCKED, LOCKED)])
    joints = torch.tensor([[0.3, 0.5, LOCKED], [-0.4, 0.9, LOCKED]], dtype=F64)
    targets = model(joints)
    result = _solve(model, targets)
    assert bool(result.solved.all()) and torch.allclose(result.theta, joints, atol=1e-10)
    jacobian = torch.func.jacrev(_theta(model))(targets)  # (2, 3, 2, 1, 3)
    assert bool((jacobian[:, 2] == 0).all())
    differences = _central(_theta(model), targets)  # the targets moved off the reachable surface: least squares
    assert torch.allclose(jacobian, differences, rtol=1e-6, atol=1e-6)
    for n in range(2):
        free = model.jacobian(joints[n])[0, :, :2]  # (3, 2)
        assert torch.allclose(jacobian[n, :2, n, 0], torch.linalg.pinv(free), rtol=1e-9, atol=1e-9)


def test_gradcheck_with_a_locked_joint():
    model = _chain([(-1, 1), (LOCKED, LOCKED), (-1, 1.2)])
    targets = model(torch.tensor([[0.3, LOCKED, 0.5]], dtype=F64)).requires_grad_()
    assert torch.autograd.gradcheck(_theta(model), (targets,))


class Solved(nn.Module):
    """theta of fixed targets as a function of the model's parameters (for functional_call)."""

    def __init__(self, model, solver=_solve):
        super().__init__()
        self.model, self.solver = model, solver

    def forward(self, targets):
        return self.solver(self.model, targets).theta


def test_gradcheck_learnable_coupling_with_a_locked_joint():
    """d theta / d phi = -(J_F^T J_F)^-1 J_F^T d fk / d phi for the free joints, 0 for the locked one."""
    model = _chain([(-1, 1), (-1, 1.2), (LOCKED, LOCKED)], mimic=True, learnable=True)
    module = Solved(model)
    targets = model(torch.tensor([[0.3, 0.5, LOCKED], [-0.2, 0.8, LOCKED]], dtype=F64)).detach()
    names = [name for name, _ in module.named_parameters()]
    assert names == ["model.coupling.multiplier", "model.coupling.offset"]
    values = tuple(parameter.detach().clone().requires_grad_() for parameter in module.parameters())

    def theta_of(*raw):
        return functional_call(module, dict(zip(names, raw, strict=True)), (targets,))

    (gradient,) = torch.autograd.grad(theta_of(*values)[:, 2].sum(), values[0])
    assert bool((gradient == 0).all())
    assert torch.autograd.gradcheck(theta_of, values)


# joints resting on a limit: one-sided ------------------------------------------------------------------
def _resting_hand():
    """coupled_hand (one joint per finger, two for the thumb) with the ring finger on its lower limit and the
    little finger on its upper one; the others inside."""
    model = load_hand("coupled_hand")
    lower, upper = model.limits.T
    joints = lower + 0.4 * (upper - lower)
    joints[2], joints[3] = lower[2], upper[3]
    return model, joints


def test_joints_resting_on_a_limit_are_held_one_sided():
    model, joints = _resting_hand()
    targets = model(joints)
    theta = _theta(model, initial=joints)  # warm-started at the solution
    jacobian = torch.func.jacrev(theta)(targets)  # (6, 5, 3)
    assert bool((jacobian[2:4] == 0).all()) and bool((jacobian[[0, 1, 4, 5]] != 0).any((-2, -1)).all())
    columns = model.jacobian(joints)  # (5, 3, 6)
    direction = torch.randn(targets.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    direction[2], direction[3] = -columns[2, :, 2], columns[3, :, 3]  # the full system would push both out
    expected = _one_sided(theta, targets, direction)
    assert torch.allclose(_along(jacobian, direction), expected, rtol=1e-6, atol=1e-7)
    # pushed back inside its range, a joint follows the full system: the other one-sided derivative
    inward = torch.zeros_like(targets)
    inward[2] = columns[2, :, 2]
    full = _one_sided(theta, targets, inward)
    assert abs(float(full[2]) - 1.0) < 1e-6 and float(_along(jacobian, inward)[2]) == 0.0


def test_a_held_joint_inside_a_redundant_finger():
    """hand16's index finger (4 joints, a 3-D tip) with its second joint on the lower limit: the other three
    joints' 3 x 3 block is solved alone; the other fingers keep the minimum-norm gradient."""
    model = load_hand("hand16")
    lower, upper = model.limits.T
    joints = lower + 0.4 * (upper - lower)
    joints[1] = lower[1]
    targets = model(joints)
    theta = _theta(model, initial=joints)  # warm-started: the re-solve follows the minimum-norm change
    jacobian = torch.func.jacrev(theta)(targets)  # (16, 4, 3)
    assert bool((jacobian[1] == 0).all())
    columns = model.jacobian(joints)[0, :, :4]  # (3, 4) the index finger
    free = columns[:, [0, 2, 3]]
    assert torch.allclose(jacobian[[0, 2, 3], 0], torch.linalg.inv(free), rtol=1e-9, atol=1e-9)
    direction = torch.zeros_like(targets)
    direction[0] = -columns[:, 1]  # out of the range
    assert torch.allclose(_along(jacobian, direction), _one_sided(theta, targets, direction), rtol=1e-6, atol=1e-6)


# the paper's planar finger -----------------------------------------------------------------------------
LIMITED = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-0.5, 1.2), (0.3, 1.4)))


@pytest.mark.parametrize("solver", [solve_exact, solve_dls], ids=["exact", "dls"])
def test_planar_finger_resting_on_a_limit(solver):
    """theta2 on its lower limit: theta1 alone follows the target, c^T / abs(c)^2 (c = d tip / d theta1), as
    the whole-hand path of the same finger (``to_tree``) does and re-solving it shows."""
    finger = CoupledFinger(LIMITED)
    theta = torch.tensor([0.2, 0.3], dtype=F64)
    targets = finger(theta)
    jacobian = torch.func.jacrev(lambda p: solver(finger, p).theta)(targets)  # (2, 2)
    column = finger.jacobian(theta)[:, 0]
    assert bool((jacobian[1] == 0).all())
    assert torch.allclose(jacobian[0], column / column.square().sum(), rtol=1e-9, atol=0)
    tree = finger.to_tree()
    solve_tree = _theta(tree, initial=theta)
    planar = torch.nn.functional.pad(targets, (0, 1))[None]  # (1 tip, 3)
    assert torch.allclose(torch.func.jacrev(solve_tree)(planar)[:, 0, :2], jacobian, rtol=1e-9, atol=1e-12)
    direction = torch.nn.functional.pad(-finger.jacobian(theta)[:, 1], (0, 1))[None]  # pushes theta2 out
    # a re-solve off the reachable surface rests where the rounding of its cost hides a better joint (here up to
    # about 1e-11 rad from the minimum): steps of 1e-5 keep that well inside the tolerance of the quotient
    expected = _one_sided(solve_tree, planar, direction, step=1e-5)
    assert torch.allclose(jacobian @ direction[0, :2], expected, rtol=1e-6, atol=1e-7)


def test_planar_finger_stretched_on_its_limit_keeps_the_regular_direction():
    """theta2 = 0 on its lower limit (the outer singular circle): theta1 turns the tip, theta2 is held."""
    spec = FingerSpec("stretched", INDEX.lengths, INDEX.coupling, limits=((-1.0, 1.0), (0.0, 1.4)))
    finger = CoupledFinger(spec)
    theta = torch.tensor([0.2, 0.0], dtype=F64)
    targets = finger(theta).requires_grad_()
    result = solve_dls(finger, targets, initial=theta)
    assert bool(result.solved.all())
    jacobian = torch.func.jacrev(_theta(finger, initial=theta))(targets.detach())
    tangent = finger.jacobian(theta)[:, 0]
    assert bool((jacobian[1] == 0).all())
    assert torch.allclose(jacobian[0], tangent / tangent.square().sum(), rtol=1e-9, atol=0)
    assert torch.allclose(finger.jacobian(theta) @ (jacobian @ tangent), tangent, rtol=1e-9, atol=1e-12)


class TurnedOnto(nn.Module):
    """The least-squares theta1 of a finger whose theta2 is locked at ``LOCKED``: the tip's circle turned onto
    each target's direction (the closed form, an independent computation of the held solution)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, targets):
        bent = torch.stack((torch.zeros_like(targets[..., 0]), torch.full_like(targets[..., 0], LOCKED)), -1)
        tip = self.model(bent)
        return torch.atan2(targets[..., 1], targets[..., 0]) - torch.atan2(tip[..., 1], tip[..., 0])


@pytest.mark.parametrize("fingers", [1, 2])
@pytest.mark.parametrize("solver", [solve_exact, solve_dls], ids=["exact", "dls"])
def test_planar_finger_with_theta2_locked(solver, fingers):
    """d theta / d p and d theta / d (lengths, lambda) of the planar path: theta2's rows 0, theta1's those of
    the closed form; re-solving a target moved off the tip's circle (``solve_dls`` of ``to_tree``) agrees."""
    locked = FingerSpec("locked", INDEX.lengths, INDEX.coupling, limits=((-1.0, 1.0), (LOCKED, LOCKED)))
    finger = CoupledFinger(locked, learnable=True) if fingers == 1 else PlanarHand((locked, locked), learnable=True)
    theta = torch.tensor([[0.3, LOCKED], [-0.4, LOCKED]], dtype=F64)
    theta = theta if fingers == 1 else torch.stack((theta, theta + torch.tensor([0.1, 0.0], dtype=F64)), -2)
    targets = finger(theta).detach()
    solved, closed = Solved(finger, solver), TurnedOnto(finger)
    params = {name: parameter.detach() for name, parameter in solved.named_parameters()}
    got = torch.func.jacrev(lambda *a: functional_call(solved, *a), argnums=(0, 1))(params, (targets,))
    expected = torch.func.jacrev(lambda *a: functional_call(closed, *a), argnums=(0, 1))(params, (targets,))
    for ours, theirs in zip((*got[0].values(), got[1][0]), (*expected[0].values(), expected[1][0]), strict=True):
        assert bool((ours.select(targets.dim() - 1, 1) == 0).all())
        assert torch.allclose(ours.select(targets.dim() - 1, 0), theirs, rtol=1e-9, atol=1e-12)
    if fingers == 1:
        tree = finger.to_tree()
        planar = torch.nn.functional.pad(targets, (0, 1))[:, None]  # (2, 1 tip, 3)
        differences = _central(_theta(tree, initial=theta), planar)[:, :, :, 0, :2]  # (2, 2, 2, 2)
        assert torch.allclose(got[1][0], differences, rtol=1e-6, atol=1e-6)


# interior points and the test itself --------------------------------------------------------------------
@pytest.mark.parametrize("distance", [1e-6, 0.05])
def test_interior_point_near_a_bound_keeps_the_full_gradient(distance):
    """A joint 1e-6 rad from its bound is inside (the margin is about 1e-8 here): the full system's J^-1;
    at 0.05 rad gradcheck's steps (the joint moves by about 4e-3 rad) stay inside too."""
    model = _chain([(-1, 1), (-1, 1.2), (0.4, 1.0)])
    joints = torch.tensor([[0.3, 0.5, 0.4 + distance]], dtype=F64)
    targets = model(joints).requires_grad_()
    jacobian = torch.func.jacrev(_theta(model))(targets.detach())[0, :, 0, 0]
    assert torch.allclose(jacobian, torch.linalg.inv(model.jacobian(joints)[0, 0]), rtol=1e-9, atol=1e-9)
    if distance > 1e-3:
        assert torch.autograd.gradcheck(_theta(model), (targets,))


def test_joints_at_bounds():
    limits = torch.tensor([[0.0, 1.0], [0.4, 0.4], [-torch.inf, torch.inf], [-torch.inf, 2.0], [-1.0, 1.0]])
    theta = torch.tensor([[0.0, 0.4, 0.0, 2.0, 0.5], [1.0 - 1e-9, 0.4, 1e30, 2.0 - 1e-3, -1.0 + 1e-3]], dtype=F64)
    expected = [[True, True, False, True, False], [True, True, False, False, False]]
    assert joints_at_bounds(theta, limits.to(F64)).tolist() == expected
    assert joints_at_bounds(theta.float(), limits).tolist() == [expected[0], [True, True, False, False, False]]
    assert joints_at_bounds(torch.tensor([-1.0 + 1e-5]), limits[4:]).tolist() == [True]  # within sqrt(eps) in float32
