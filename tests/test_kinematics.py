"""The planar formulas of ``fingerik_torch.kinematics``: the tensor forms, their float twin and autograd agree;
the 2 x 2 solve; the cached ``FingerConstants``."""

import math

import pytest
import torch

from fingerik_torch import CoupledFinger, PlanarHand, workspace
from fingerik_torch.kinematics import (
    QUARTER_TURN,
    FingerFloats,
    fingertip,
    fingertip_jacobian,
    link_arms,
    link_rates,
    proximal_frame_tip,
    solve_2x2,
    stretch_deficit,
    tip_and_turned_jacobian,
)
from fingerik_torch.workspace.constants import FingerConstants

from conftest import BATCH_SHAPES, SPECS

F64 = torch.float64


def _joints(generator, *shape, dtype=F64):
    return (2.0 * torch.rand(*shape, 2, generator=generator, dtype=F64) - 1.0).mul(math.pi).to(dtype)


def _geometry(spec, dtype=F64):
    return torch.tensor(spec.lengths, dtype=dtype), torch.tensor(spec.coupling, dtype=dtype)


def _hand_geometry(dtype=F64):
    return PlanarHand(dtype=dtype).geometry(torch.empty(0, dtype=dtype))


def _turned(matrix):
    """J = R M."""
    return torch.tensor(QUARTER_TURN, dtype=matrix.dtype) @ matrix


@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=str)
@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_the_two_tensor_forms_agree_for_every_preset_and_a_hand(spec, shape, dtype, generator):
    cases = [(_joints(generator, *shape, dtype=dtype), *_geometry(spec, dtype))]
    cases.append((_joints(generator, *shape, 4, dtype=dtype), *_hand_geometry(dtype)))
    tolerance = 1e-14 if dtype == F64 else 1e-6
    for theta, lengths, coupling in cases:
        tip, matrix = tip_and_turned_jacobian(theta, link_rates(coupling), link_arms(lengths, coupling))
        assert tip.shape == theta.shape and matrix.shape == (*theta.shape, 2) and tip.dtype == dtype
        close = {"atol": tolerance, "rtol": 0.0}
        torch.testing.assert_close(tip, fingertip(theta, lengths, coupling), **close)
        torch.testing.assert_close(_turned(matrix), fingertip_jacobian(theta, lengths, coupling), **close)
        g_x, g_y = proximal_frame_tip(theta[..., 1], lengths, coupling)
        at_zero = torch.stack((torch.zeros_like(theta[..., 1]), theta[..., 1]), -1)
        torch.testing.assert_close(torch.stack((g_x, g_y), -1), fingertip(at_zero, lengths, coupling), **close)


def test_the_float_twin_equals_the_tensor_forms(spec, generator):
    lengths, coupling = _geometry(spec)
    floats = FingerFloats(*spec.lengths, spec.coupling)
    theta = _joints(generator, 64)
    tip = fingertip(theta, lengths, coupling)
    jacobian = fingertip_jacobian(theta, lengths, coupling)
    g_x, g_y = proximal_frame_tip(theta[:, 1], lengths, coupling)
    for k, (theta1, theta2) in enumerate(theta.tolist()):
        x, y, flat = floats.tip_and_jacobian(theta1, theta2)
        assert (x, y) == tuple(tip[k].tolist())  # the same arithmetic
        assert flat == tuple(jacobian[k].reshape(-1).tolist())
        assert floats.proximal_frame_tip(theta2) == (float(g_x[k]), float(g_y[k]))


@pytest.mark.parametrize("finger", [*(spec.name for spec in SPECS), "hand"])
def test_the_jacobians_are_autograds(finger, generator):
    lengths, coupling = _hand_geometry() if finger == "hand" else _geometry(next(s for s in SPECS if s.name == finger))
    theta = _joints(generator, 5, *lengths.shape[:-1])
    autograd = torch.func.vmap(torch.func.jacrev(lambda t: fingertip(t, lengths, coupling)))(theta)
    if finger == "hand":  # (5, 4, 2, 4, 2): the fingers are independent
        autograd = torch.diagonal(autograd, dim1=1, dim2=3).movedim(-1, 1)
    torch.testing.assert_close(fingertip_jacobian(theta, lengths, coupling), autograd, atol=1e-15, rtol=0)
    _, matrix = tip_and_turned_jacobian(theta, link_rates(coupling), link_arms(lengths, coupling))
    torch.testing.assert_close(_turned(matrix), autograd, atol=1e-15, rtol=0)


@pytest.mark.parametrize("finger", ["index", "hand"])
def test_every_form_is_differentiable_in_the_angles_and_the_geometry(finger, generator):
    lengths, coupling = _hand_geometry() if finger == "hand" else _geometry(SPECS[0])
    theta = _joints(generator, 3, *lengths.shape[:-1]).requires_grad_()
    lengths, coupling = lengths.clone().requires_grad_(), coupling.clone().requires_grad_()
    inputs = (theta, lengths, coupling)
    assert torch.autograd.gradcheck(fingertip, inputs)
    assert torch.autograd.gradcheck(fingertip_jacobian, inputs)
    assert torch.autograd.gradcheck(lambda t, x, c: tip_and_turned_jacobian(t, link_rates(c), link_arms(x, c)), inputs)
    assert torch.autograd.gradcheck(lambda t, ls, c: proximal_frame_tip(t[..., 1], ls, c), inputs)


def test_solve_2x2_on_tensors_and_floats(generator):
    matrix = torch.randn(50, 2, 2, generator=generator, dtype=F64)
    rhs = torch.randn(50, 2, generator=generator, dtype=F64)
    x, y, determinant = solve_2x2(*matrix.reshape(-1, 4).unbind(-1), *rhs.unbind(-1))
    torch.testing.assert_close(torch.stack((x, y), -1), torch.linalg.solve(matrix, rhs), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(determinant, torch.linalg.det(matrix))
    for k, (a, b, c, d) in enumerate(matrix.reshape(-1, 4).tolist()):
        assert solve_2x2(a, b, c, d, *rhs[k].tolist()) == (float(x[k]), float(y[k]), float(determinant[k]))
    singular = solve_2x2(*torch.tensor([1.0, 2.0, 2.0, 4.0, 1.0, 0.0]).unbind())
    assert float(singular[2]) == 0.0 and not bool(torch.stack(singular[:2]).isfinite().any())


@pytest.mark.parametrize("finger", ["index", "hand"])
def test_finger_constants(finger):
    model = PlanarHand() if finger == "hand" else CoupledFinger("index")
    constants = FingerConstants.of(model.lengths, model.coupling)
    assert FingerConstants.of(model.lengths.float(), model.coupling.float()) is not constants  # other values
    assert FingerConstants.of(model.lengths.clone(), model.coupling.clone()) is constants  # cached by value
    lengths, coupling = model.lengths, model.coupling
    assert constants.lengths.dtype == F64 and constants.coupling.shape == coupling.shape
    singular = workspace.theta2_singular(lengths, coupling)
    torch.testing.assert_close(constants.theta2_singular, singular, atol=0, rtol=0)
    for mine, theirs in zip((constants.r_min, constants.r_max), workspace.reach(lengths, coupling), strict=True):
        torch.testing.assert_close(mine, theirs, atol=0, rtol=0)
    torch.testing.assert_close(constants.deficit_max**2, constants.r_max**2 - constants.r_min**2)
    torch.testing.assert_close(constants.deficit_max, stretch_deficit(singular, lengths, coupling))
    assert torch.equal(constants.rates, link_rates(coupling))
    assert torch.equal(constants.arms, link_arms(lengths, coupling))
    flat_lengths, flat_coupling = lengths.reshape(-1, 3).tolist(), coupling.reshape(-1).tolist()
    assert [(f.l1, f.l2, f.l3, f.coupling) for f in constants.fingers] == [
        (*row, value) for row, value in zip(flat_lengths, flat_coupling, strict=True)
    ]
    assert constants.reach_floats == tuple(
        zip(*(v.reshape(-1).tolist() for v in (singular, constants.r_min, constants.r_max)), strict=True)
    )
    l1, l2, l3 = lengths.unbind(-1)
    weights = torch.stack((l1 * l2, l1 * l3, l2 * l3, l1 * l3 * (1 + coupling), l2 * l3 * coupling), -1)
    torch.testing.assert_close(constants.stretch_weights, weights, atol=0, rtol=0)


def test_finger_constants_of_a_learnable_finger_are_plain_tensors():
    finger = CoupledFinger("little", learnable=True)
    constants = FingerConstants.of(finger.lengths, finger.coupling)
    assert not constants.lengths.requires_grad and not constants.arms.requires_grad
    fresh = (finger.lengths.detach() * 1.01, finger.coupling.detach())  # first made under the transform
    grad = torch.func.grad(lambda lengths: FingerConstants.of(lengths, fresh[1]).r_max.sum() * lengths.sum())
    assert torch.isfinite(grad(fresh[0])).all()
    kept = FingerConstants.of(*fresh)
    assert not any(torch._C._functorch.is_functorch_wrapped_tensor(value) for value in (kept.rates, kept.r_max))
