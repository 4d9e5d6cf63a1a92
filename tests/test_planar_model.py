"""The paper's planar fingers as a model of the least-squares core (``solve.planar_model``): its tips and Jacobian
against the planar formula and autograd, its units, and solve_dls on it against a peer: the same core on the
finger's ``to_tree()`` through the whole-hand layer (``lm``)."""

import math

import pytest
import torch

from fingerik_torch import INDEX, CoupledFinger, FingerSpec, PlanarHand, Status
from fingerik_torch.kinematics import fingertip
from fingerik_torch.solve.dls import DLSSettings, default_initial, solve_dls
from fingerik_torch.solve.planar_model import PlanarTips, solve_planar_core
from fingerik_torch.solve.structure import structure_of

pytestmark = pytest.mark.usefixtures("one_thread")

LIMITED = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-0.5, 1.2), (0.1, 1.4)))


def fingers():
    return [
        CoupledFinger(INDEX).double(),
        CoupledFinger(LIMITED).double(),
        PlanarHand().double(),
        CoupledFinger(INDEX, learnable=True).double(),
    ]


@pytest.mark.parametrize("finger", fingers(), ids=["index", "limited", "hand", "learnable"])
def test_tips_and_jacobian_are_the_planar_formula(finger, generator):
    model = PlanarTips(finger, torch.float64)
    q = torch.rand(5, model.dof, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    tips = model(q)
    theta = q.reshape(5, *finger.event_shape)
    expected = fingertip(theta, finger.lengths.detach(), finger.coupling.detach()).reshape(5, -1, 2)
    torch.testing.assert_close(tips[..., :2], expected, rtol=0, atol=1e-15)
    assert bool((tips[..., 2] == 0).all())  # each finger in its own plane
    dense = model.jacobian(q)  # (N, F, 3, D)
    by_autograd = torch.autograd.functional.jacobian(lambda joints: model(joints[None])[0], q[0])
    torch.testing.assert_close(dense[0], by_autograd, rtol=0, atol=1e-14)
    _, entries = model.tips_and_entries(q)
    torch.testing.assert_close(entries, dense.reshape(5, -1)[:, model.jacobian_entries], rtol=0, atol=0)
    assert model.joints(q).shape == (5, len(model.full_joint_names))
    torch.testing.assert_close(model.joints(q), finger.joints(theta).reshape(5, -1), rtol=0, atol=0)
    frames = model.frames(q)
    assert frames.shape == (5, len(model.link_names), 4, 4)


def test_each_finger_is_a_unit_of_the_core():
    hand = PlanarHand().double()
    structure = structure_of(PlanarTips(hand, torch.float64))
    assert structure.joint_unit.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    assert structure.tip_unit.tolist() == [0, 1, 2, 3] and not structure.several_tips


@pytest.mark.parametrize("finger", fingers(), ids=["index", "limited", "hand", "learnable"])
def test_the_core_on_the_planar_model_matches_the_finger_tree(finger, generator):
    """From solve_dls's default start and one damping, solve_dls on the planar model and on ``finger.to_tree()``
    (the generic tree kinematics and the whole-hand layer around the same core) solve the same targets to the same
    joints; ``solve_planar_core`` returns solve_dls's one-start answer, its stalled targets the LOCAL_MINIMUM ones,
    on reachable, unreachable and singular targets."""
    batch = 160  # beyond the few-target path: the batched core on the planar model
    theta = (torch.rand(batch, *finger.event_shape, generator=generator, dtype=torch.float64) - 0.3) * 2.0
    with torch.no_grad():
        targets = finger(theta)
    targets[:4] *= torch.tensor([3.0, 0.02, 1.0, 0.0], dtype=torch.float64).reshape(4, *[1] * (targets.dim() - 1))
    with torch.no_grad():
        start = default_initial(finger, targets)
    settings = DLSSettings(damping=1e-3)
    reference = solve_dls(finger, targets, initial=start, restarts=1, settings=settings)
    tolerance = 1e-9  # the default tolerance of a float64 finger of these lengths (result.default_tolerance)
    assert math.isclose(float(reference.error[reference.solved].max()), 0.0, abs_tol=tolerance)
    flat = targets.reshape(batch, -1, 2)
    peer = solve_dls(
        finger.to_tree(),
        torch.cat((flat, torch.zeros_like(flat[..., :1])), -1),
        initial=start.reshape(batch, -1),
        restarts=1,
        settings=settings,
    )
    solved = reference.solved.reshape(batch, -1)
    assert torch.equal(solved, peer.tip_error <= tolerance)
    gap = (reference.theta.detach().reshape(batch, -1, 2) - peer.theta.detach().reshape(batch, -1, 2)).abs()
    assert float(gap[solved].max()) <= 1e-12
    valid = targets.isfinite().all(-1)
    theta, error, iterations, stalled = solve_planar_core(finger, targets, start, valid, settings, tolerance)
    assert torch.equal(error <= tolerance, reference.solved)
    torch.testing.assert_close(theta, reference.theta.detach(), rtol=0, atol=0)
    proven = reference.status == Status.UNREACHABLE  # by the workspace's closed form, stalled or not
    assert torch.equal(stalled[~proven], (reference.status == Status.LOCAL_MINIMUM)[~proven])
    assert bool(proven[:2].all()) and bool(proven.any())
    lower, upper = finger.limits.reshape(*finger.event_shape, 2).unbind(-1)
    assert bool(((theta >= lower) & (theta <= upper)).all())
    assert int(iterations.max()) <= settings.max_iterations
    assert torch.equal(iterations, reference.iterations)  # each finger's own (its unit's)


def test_the_core_counts_each_units_iterations(generator):
    """The batched core counts the steps of each unit (a finger): a unit that met its target early stops counting,
    and the counts are those of the same samples solved on floats from the start (the batch's last samples
    finish on floats too)."""
    hand = PlanarHand().double()
    model = PlanarTips(hand, torch.float64)
    theta = torch.rand(300, 4, 2, generator=generator, dtype=torch.float64) * 1.2
    with torch.no_grad():
        goal = hand(theta)
    start = default_initial(hand, goal)
    valid = goal.isfinite().all(-1)
    _, error, iterations, _ = solve_planar_core(hand, goal, start, valid, DLSSettings(), 1e-9)
    assert bool((error <= 1e-9).all()) and model.float_tree() is not None
    assert bool((iterations.amin(-1) < iterations.amax(-1)).any())  # a sample's fingers stop apart
    rows = slice(0, 3)  # on floats from the start (a few samples)
    alone = solve_planar_core(hand, goal[rows], start[rows], valid[rows], DLSSettings(), 1e-9)
    assert torch.equal(iterations[rows], alone[2])
