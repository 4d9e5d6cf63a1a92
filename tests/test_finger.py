import cmath
import math

import numpy as np
import pytest
import torch

from fingerik_torch import INDEX, MIDDLE, CoupledFinger, FingerSpec, PlanarHand

from conftest import BATCH_SHAPES, SPECS, cuda


def closed_form_tip(spec: FingerSpec, theta1: float, theta2: float) -> complex:
    """x + i y = exp(i theta1) (l1 + l2 exp(i theta2) + l3 exp(i (1 + lambda) theta2)), in complex arithmetic."""
    l1, l2, l3 = spec.lengths
    g = l1 + l2 * cmath.exp(1j * theta2) + l3 * cmath.exp(1j * (1 + spec.coupling) * theta2)
    return cmath.exp(1j * theta1) * g


def random_theta(shape, generator, dtype=torch.float64):
    return (torch.rand(*shape, 2, generator=generator, dtype=dtype) * 2 - 1) * math.pi


def test_fk_matches_closed_form(spec, generator):
    finger = CoupledFinger(spec)
    theta = random_theta((200,), generator)
    tips = finger(theta)
    expected = np.array([closed_form_tip(spec, *row) for row in theta.tolist()])
    assert np.abs(tips[:, 0].numpy() - expected.real).max() <= 1e-12
    assert np.abs(tips[:, 1].numpy() - expected.imag).max() <= 1e-12


def test_joints_and_posture(spec, generator):
    finger = CoupledFinger(spec)
    theta = random_theta((5,), generator)
    joints = finger.joints(theta)
    assert torch.equal(joints[:, :2], theta)
    torch.testing.assert_close(joints[:, 2], spec.coupling * theta[:, 1], rtol=0, atol=1e-15)
    torch.testing.assert_close(finger.posture(theta), joints.sum(-1), rtol=0, atol=1e-14)  # eq. 5


def test_jacobian_matches_jacrev(spec, generator):
    finger = CoupledFinger(spec)
    theta = random_theta((50,), generator)
    autodiff = torch.func.vmap(torch.func.jacrev(finger))(theta)
    torch.testing.assert_close(finger.jacobian(theta), autodiff, rtol=0, atol=1e-15)


def test_fk_and_jacobian_pass_gradcheck(spec, generator):
    finger = CoupledFinger(spec)
    theta = random_theta((4,), generator).requires_grad_()
    assert torch.autograd.gradcheck(finger, (theta,))
    assert torch.autograd.gradcheck(finger.jacobian, (theta,))


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_any_batch_shape(shape, generator):
    finger = CoupledFinger(INDEX)
    theta = random_theta(shape, generator)
    assert finger(theta).shape == (*shape, 2)
    assert finger.jacobian(theta).shape == (*shape, 2, 2)
    assert finger.joints(theta).shape == (*shape, 3)
    assert finger.posture(theta).shape == shape
    flat = finger(theta.reshape(-1, 2)).reshape(*shape, 2)
    assert torch.equal(finger(theta), flat)


def test_follows_input_dtype(generator):
    finger = CoupledFinger(INDEX)
    theta = random_theta((9,), generator)
    tips32 = finger(theta.float())
    assert tips32.dtype == torch.float32 and finger.jacobian(theta.float()).dtype == torch.float32
    torch.testing.assert_close(tips32.double(), finger(theta), rtol=0, atol=1e-7)
    assert CoupledFinger(INDEX).to(torch.float32).lengths.dtype == torch.float32


@pytest.mark.parametrize(
    ("theta", "error", "message"),
    [
        (torch.zeros(5, 3), ValueError, r"shape \(\.\.\., 2\) = \(theta1, theta2\), got \(5, 3\)"),
        (torch.zeros(()), ValueError, r"got \(\)"),
        (torch.zeros(2, dtype=torch.int64), TypeError, "floating-point"),
        ([0.1, 0.2], TypeError, "torch.Tensor"),
    ],
)
def test_bad_theta_raises(theta, error, message):
    finger = CoupledFinger(INDEX)
    for method in (finger, finger.jacobian, finger.joints, finger.posture):
        with pytest.raises(error, match=message):
            method(theta)


def test_buffers_by_default_parameters_on_request():
    fixed, learnable = CoupledFinger(INDEX), CoupledFinger(INDEX, learnable=True)
    assert list(fixed.parameters()) == [] and not fixed.learnable
    assert len(list(learnable.parameters())) == 2 and learnable.learnable
    torch.testing.assert_close(learnable.lengths, fixed.lengths, rtol=1e-15, atol=0)
    torch.testing.assert_close(learnable.coupling, fixed.coupling, rtol=1e-15, atol=0)
    assert learnable.to_spec().lengths == pytest.approx(INDEX.lengths, rel=1e-14)


def test_state_dict_round_trip():
    source = CoupledFinger(INDEX, learnable=True)
    with torch.no_grad():
        source.link_lengths.raw.add_(0.1)
    target = CoupledFinger(INDEX, learnable=True)
    target.load_state_dict(source.state_dict())
    assert torch.equal(target.lengths, source.lengths)


def test_calibration_recovers_geometry(generator):
    """Fit lambda and the lengths of a finger to synthetic fingertip data by gradient descent."""
    truth = CoupledFinger(FingerSpec("true", (0.052, 0.028, 0.023), 0.55))
    theta = torch.rand(256, 2, generator=generator, dtype=torch.float64) * torch.tensor([1.0, 2.2], dtype=torch.float64)
    observed = truth(theta)
    model = CoupledFinger(FingerSpec("guess", (0.045, 0.035, 0.02), 0.8), learnable=True)
    optimizer = torch.optim.LBFGS(model.parameters(), max_iter=200, tolerance_grad=1e-14, tolerance_change=0)

    def closure():
        optimizer.zero_grad()
        loss = (model(theta) - observed).square().sum()
        loss.backward()
        return loss

    initial_loss = closure().item()
    for _ in range(5):
        optimizer.step(closure)
    assert closure().item() < 1e-12 * initial_loss
    torch.testing.assert_close(model.lengths, truth.lengths, rtol=1e-6, atol=0)
    torch.testing.assert_close(model.coupling, truth.coupling, rtol=1e-6, atol=0)


def test_to_device_moves_geometry():
    finger = CoupledFinger(INDEX, learnable=True).to(torch.float32)
    assert finger.lengths.dtype == torch.float32 and finger.limits.dtype == torch.float32


@cuda
def test_cuda_matches_cpu(generator):
    finger = CoupledFinger(INDEX)
    theta = random_theta((11,), generator)
    on_gpu = finger.to("cuda")
    torch.testing.assert_close(on_gpu(theta.cuda()).cpu(), CoupledFinger(INDEX)(theta), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match=r"move one with \.to\(\)"):
        on_gpu(theta)


@pytest.mark.parametrize("learnable", [False, True])
def test_hand_matches_its_fingers(learnable, generator):
    hand = PlanarHand(learnable=learnable)
    theta = random_theta((3, 4), generator)  # (batch 3, fingers 4)
    tips, jacobians = hand(theta), hand.jacobian(theta)
    assert tips.shape == (3, 4, 2) and jacobians.shape == (3, 4, 2, 2)
    for index, spec in enumerate(SPECS):
        finger = CoupledFinger(spec)
        torch.testing.assert_close(tips[:, index], finger(theta[:, index]), rtol=0, atol=1e-15)
        torch.testing.assert_close(jacobians[:, index], finger.jacobian(theta[:, index]), rtol=0, atol=1e-15)
        torch.testing.assert_close(hand.joints(theta)[:, index], finger.joints(theta[:, index]), rtol=0, atol=1e-15)
        torch.testing.assert_close(hand.posture(theta)[:, index], finger.posture(theta[:, index]), rtol=0, atol=1e-15)
    assert hand.names == tuple(spec.name for spec in SPECS)
    assert hand.to_specs()[2].lengths == pytest.approx(SPECS[2].lengths, rel=1e-14)


def test_hand_rejects_wrong_finger_count():
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 2\)"):
        PlanarHand()(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="at least one"):
        PlanarHand([])


# one model world: the paper's fingers are KinematicModels with closed forms ---------------------------------------
def test_finger_and_hand_implement_the_model_protocols():
    from fingerik_torch.tree import KinematicModel, PlanarClosedForm

    limited = FingerSpec("limited", INDEX.lengths, INDEX.coupling, ((-0.5, 1.2), (0.1, 1.4)))
    for model in (CoupledFinger(limited), PlanarHand([limited, MIDDLE])):
        assert isinstance(model, KinematicModel) and isinstance(model, PlanarClosedForm)
        tree = model.to_tree()
        assert model.dof == tree.dof == 2 * len(model.names)
        for names in ("joint_names", "full_joint_names", "tip_names", "link_names"):
            assert getattr(model, names) == getattr(tree, names), names
        assert model.limits.shape == (model.dof, 2)
        assert torch.equal(model.limits, tree.limits)
        theta = torch.rand(3, *model.event_shape, dtype=torch.float64)
        flat = theta.reshape(3, model.dof)
        torch.testing.assert_close(model.frames(theta), tree.frames(flat), rtol=0, atol=1e-15)
        torch.testing.assert_close(model(theta).reshape(3, -1, 2), tree(flat)[..., :2], rtol=0, atol=1e-15)
    hand = PlanarHand([limited, MIDDLE])
    assert hand.limits[:2].tolist() == [[-0.5, 1.2], [0.1, 1.4]] and bool(hand.limits[2:].isinf().all())
    assert torch.equal(hand.finger("limited").limits, CoupledFinger(limited).limits)
    assert hand.to_specs() == [limited, MIDDLE]


def test_every_solver_takes_a_coupled_finger():
    from fingerik_torch import solve_dls, solve_exact, solve_online

    finger = CoupledFinger(INDEX)
    theta = torch.tensor([[0.3, 0.8], [-0.2, 1.1]], dtype=torch.float64)
    targets, tree = finger(theta), finger.to_tree()
    for result in (solve_dls(finger, targets), solve_exact(finger, targets), solve_dls(tree, tree(theta))):
        assert bool(result.solved.all())
        torch.testing.assert_close(finger(result.theta), targets, rtol=0, atol=1e-9)
    assert solve_online(finger, targets, max_iterations=3).theta.shape == (2, 2)


def test_solve_exact_names_the_protocol_a_model_lacks():
    from fingerik_torch import load_hand, solve_exact

    tree = load_hand("hand16")
    with pytest.raises(TypeError, match=r"PlanarClosedForm.* got KinematicTree.* solve_dls"):
        solve_exact(tree, torch.zeros(tree.dof, dtype=torch.float64))
