"""The retargeting objectives and the least-squares core's terms: costs against independent formulas,
gradients against autograd and finite differences, the Huber switch, DexPilot's hysteresis."""

from __future__ import annotations

import pytest
import torch

import fingerik_torch as fk
from fingerik_torch.retarget import DexPilotObjective, PositionObjective, VectorObjective
from fingerik_torch.solve.least_squares import (
    JointResidual,
    LeastSquaresSettings,
    LinkResidual,
    Residual,
    _measure,
    links_and_jacobian,
    problem_cost,
)

TIPS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
HAND = "coupled_hand"


def _joints(tree, count, seed=0):
    limits = tree.limits
    draw = torch.rand(count, tree.dof, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return limits[:, 0] + (limits[:, 1] - limits[:, 0]) * (0.1 + 0.8 * draw)


def _keypoints(count, seed=1):
    """Human-like keypoints: the wrist at the origin, the others 5-18 cm away."""
    generator = torch.Generator().manual_seed(seed)
    points = 0.05 + 0.13 * torch.rand(count, 21, 3, generator=generator, dtype=torch.float64)
    points[:, 0] = 0.0
    return points


def _objectives():
    return {
        "vector": VectorObjective(["palm"] * 5, TIPS, [[0] * 5, [4, 8, 12, 16, 20]], scaling=1.2),
        "position": PositionObjective([*TIPS, "index_proximal"], [4, 8, 12, 16, 20, 5], huber_delta=0.01),
        "dexpilot": DexPilotObjective(TIPS, "palm", scaling=1.1),
    }


@pytest.fixture(scope="module")
def hand():
    return fk.load_hand(HAND)


@pytest.mark.parametrize("name", ["vector", "position", "dexpilot"])
def test_gradient_is_the_cost_gradient(hand, name):
    """The core's gradient J^T W r equals autograd's of the cost and finite differences, the temporal
    term included (dex-retargeting leaves its regulariser out of the cost)."""
    objective = _objectives()[name]
    tree = hand.with_tips(objective.links)
    theta = _joints(tree, 4)
    human = _keypoints(4)
    valid = torch.ones(4, dtype=torch.bool)
    state = objective.state(4, theta.device)
    if state is not None:
        state[:, :2] = True  # two pairs projected: the high weights and the short vectors in play
    terms = [*objective.terms(human, valid, state), JointResidual(_joints(tree, 4, seed=3), 4e-3)]
    links, jacobian = links_and_jacobian(tree, theta)
    cost, gradient = _measure(terms, links, jacobian, theta)[:2]
    leaf = theta.clone().requires_grad_(True)
    reference = problem_cost(terms, tree(leaf), leaf)
    (autograd,) = torch.autograd.grad(reference.sum(), leaf)
    torch.testing.assert_close(cost, reference.detach(), rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(gradient, autograd, rtol=1e-9, atol=1e-12)
    step = 1e-6
    for joint in range(tree.dof):
        shift = torch.zeros_like(theta)
        shift[:, joint] = step
        up = problem_cost(terms, tree(theta + shift), theta + shift)
        down = problem_cost(terms, tree(theta - shift), theta - shift)
        torch.testing.assert_close((up - down) / (2 * step), gradient[:, joint], rtol=1e-5, atol=1e-9)


def test_vector_cost_is_smooth_l1_of_the_distances(hand):
    objective = _objectives()["vector"]
    tree = hand.with_tips(objective.links)
    theta, human = _joints(tree, 3), _keypoints(3)
    cost = problem_cost(objective.terms(human, torch.ones(3, dtype=torch.bool), None), tree(theta), theta)
    links = tree(theta)
    robot = links[:, 1:] - links[:, :1]
    target = 1.2 * (human[:, [4, 8, 12, 16, 20]] - human[:, :1])
    distance = (robot - target).norm(dim=-1)
    loss = torch.nn.SmoothL1Loss(beta=0.02)
    expected = torch.stack([loss(row, torch.zeros_like(row)) for row in distance])
    torch.testing.assert_close(cost, expected)


def test_position_cost_is_smooth_l1_of_the_coordinates(hand):
    objective = _objectives()["position"]
    tree = hand.with_tips(objective.links)
    theta, human = _joints(tree, 3), _keypoints(3)
    cost = problem_cost(objective.terms(human, torch.ones(3, dtype=torch.bool), None), tree(theta), theta)
    loss = torch.nn.SmoothL1Loss(beta=0.01)
    target = human[:, [4, 8, 12, 16, 20, 5]]
    expected = torch.stack([loss(a, b) for a, b in zip(tree(theta), target, strict=True)])
    torch.testing.assert_close(cost, expected)


def test_huber_switches_at_delta():
    """Below delta the cost is d^2 / (2 delta), above d - delta / 2: equal value and slope at delta, and
    the Gauss-Newton weight is the slope over the distance on both sides."""
    delta = 0.02
    distance = torch.tensor([0.5 * delta, delta * (1 - 1e-9), delta * (1 + 1e-9), 3 * delta], dtype=torch.float64)
    values = torch.stack((distance, torch.zeros_like(distance), torch.zeros_like(distance)), -1)[:, None]
    residual = Residual(values.clone().requires_grad_(True), None, torch.ones(4, 1, dtype=torch.float64), delta)
    cost = residual.cost()
    expected = torch.where(distance < delta, 0.5 * distance**2 / delta, distance - 0.5 * delta)
    torch.testing.assert_close(cost.detach(), expected)
    torch.testing.assert_close(cost[1].detach(), cost[2].detach(), rtol=1e-7, atol=0.0)
    (slope,) = torch.autograd.grad(cost.sum(), residual.values)
    torch.testing.assert_close(slope[:, 0, 0], torch.clamp(distance / delta, max=1.0))
    torch.testing.assert_close(residual.reweighted()[:, 0] * distance, slope[:, 0, 0].detach())


def test_zero_residual_has_a_finite_gradient():
    values = torch.zeros(1, 2, 3, dtype=torch.float64, requires_grad=True)
    cost = Residual(values, None, torch.ones(1, 2, dtype=torch.float64), 0.02).cost()
    (gradient,) = torch.autograd.grad(cost.sum(), values)
    assert bool(gradient.isfinite().all()) and float(gradient.abs().max()) == 0.0


def test_link_residual_per_coordinate_weights():
    links = torch.arange(12, dtype=torch.float64).reshape(1, 4, 3) / 100
    term = LinkResidual(
        torch.tensor([1, 3]), None, torch.zeros(1, 2, 3, dtype=torch.float64), torch.ones(1, 2), 1.0, True
    )
    residual = term.residual(links, None, torch.zeros(1, 1))
    assert residual.values.shape == (1, 6, 1) and residual.weight.shape == (1, 6)


def test_dexpilot_vectors_and_hysteresis():
    """Pairs first (fingertip j to fingertip i, thumb pairs first), then the wrist to each tip; a thumb
    pair closer than project_dist is projected until it opens past escape_dist."""
    objective = DexPilotObjective(TIPS[:4], "palm")
    assert objective.origin_index.tolist() == [2, 3, 4, 3, 4, 4, 0, 0, 0, 0]
    assert objective.task_index.tolist() == [1, 1, 1, 2, 2, 3, 1, 2, 3, 4]
    assert objective.human_origin.tolist() == [8, 12, 16, 12, 16, 16, 0, 0, 0, 0]
    human = _keypoints(1)
    valid = torch.ones(1, dtype=torch.bool)

    def pinch(gap):  # the index tip (8) `gap` from the thumb tip (4), the middle tip (12) too
        frame = human.clone()
        frame[:, 8] = frame[:, 4] + torch.tensor([gap, 0.0, 0.0], dtype=torch.float64)
        frame[:, 12] = frame[:, 4] + torch.tensor([0.0, gap, 0.0], dtype=torch.float64)
        return frame

    state = objective.state(1, human.device)
    history = []
    for gap in (0.08, 0.02, 0.04, 0.06, 0.04):
        state = objective.advance(pinch(gap), valid, state)
        history.append(state[0].tolist())
    assert [flags[0] for flags in history] == [False, True, True, False, False]  # thumb-index: hysteresis
    assert history[1][3] is True  # index-middle: both pinched by the thumb and within 3 cm
    assert history[2][3] is False  # both pinched, but 5.7 cm apart
    frozen = objective.advance(pinch(0.08), torch.zeros(1, dtype=torch.bool), state)
    assert frozen.tolist() == state.tolist()  # an invalid frame leaves the hysteresis
    pinched = objective.advance(pinch(0.02), valid, objective.state(1, human.device))
    (term,) = objective.terms(pinch(0.02), valid, pinched)
    vectors = pinch(0.02)[:, [4, 4, 4, 8, 8, 12, 4, 8, 12, 16]] - pinch(0.02)[:, [8, 12, 16, 12, 16, 16, 0, 0, 0, 0]]
    assert torch.allclose(term.target[0, 0].norm(), torch.tensor(1e-4, dtype=torch.float64))
    assert torch.allclose(term.target[0, 6:], vectors[0, 6:])  # wrist vectors scaled by 1
    weights = term.weight[0] * 10
    assert weights.tolist() == pytest.approx([200, 200, 1, 400, 1, 1, 10, 10, 10, 10])


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: VectorObjective(["a"], ["b", "c"], [[0], [4]]), "same length"),
        (lambda: VectorObjective(["a"], ["b"], [[0, 1], [4, 8]]), r"shape \(2, 1\)"),
        (lambda: VectorObjective(["a"], ["b"], [[0], [21]]), "0..20"),
        (lambda: PositionObjective(["a", "b"], [4], huber_delta=0.01), r"shape \(2,\)"),
        (lambda: VectorObjective(["a"], ["b"], [[0], [4]], huber_delta=-1.0), "huber_delta"),
        (lambda: DexPilotObjective(["a"], "w"), "2 to 5"),
        (lambda: DexPilotObjective(["a", "b"], "w", project_dist=0.06), "escape_dist"),
        (lambda: LeastSquaresSettings.of(max_iteration=3), "unknown least-squares option"),
    ],
)
def test_bad_objective_arguments(build, match):
    with pytest.raises((ValueError, TypeError), match=match):
        build()


@pytest.mark.parametrize("name", ["vector", "position", "dexpilot"])
def test_curvature_completes_the_hessian(hand, name):
    """With quadratic terms (no Huber switch) the Gauss-Newton matrix plus the kinematics' curvature term is
    the cost's exact Hessian (autograd's, second derivatives of the forward kinematics included), on the
    batched path and on the NumPy path, mimic couplings and a prismatic free base included."""
    from dataclasses import replace

    import numpy as np

    from fingerik_torch.retarget.retargeter import _link_tree
    from fingerik_torch.solve.least_squares_curvature import tree_curvature
    from fingerik_torch.solve.least_squares_floats import _evaluate as evaluate_floats
    from fingerik_torch.solve.least_squares_floats import _terms, float_tree

    objective = _objectives()[name]
    if name == "position":
        objective.free_base = True
    tree = _link_tree(hand, objective)
    theta = _joints(tree, 3, seed=5)
    human = _keypoints(3, seed=6)
    state = objective.state(3, theta.device)
    if state is not None:
        state[:, :2] = True
    valid = torch.ones(3, dtype=torch.bool)
    terms = [replace(term, huber=None) for term in objective.terms(human, valid, state)]
    terms.append(JointResidual(_joints(tree, 3, seed=7), 4e-3))
    rows = []
    for sample in range(3):
        index = torch.tensor([sample])

        def cost(q, index=index):
            picked = [term.select(index) for term in terms]
            return problem_cost(picked, tree(q[None]), q[None]).sum()

        rows.append(torch.autograd.functional.hessian(cost, theta[sample]))
    reference = torch.stack(rows)
    geometry = tree_curvature(tree, theta)
    tips, entries, columns, axes = geometry.kinematics(tree, theta)
    links, jacobian = tips.permute(2, 0, 1), geometry.dense(entries, tips.shape[0])
    normal, force = _measure(terms, links, jacobian, theta, forces=True)[2:4]
    curvature = geometry.curvature(columns, axes, force.permute(1, 2, 0)).permute(2, 0, 1)
    assert float((reference - normal).abs().max()) > 1e-3 * float(reference.abs().max())  # the term matters
    torch.testing.assert_close(normal + curvature, reference, rtol=1e-9, atol=1e-12)
    floats = float_tree(tree)
    for sample in range(3):
        arrays = _terms(terms, sample, floats.tip_frame.shape[0])
        normal, pending = evaluate_floats(floats, arrays, theta[sample].numpy(), True)[2:4]
        curvature = floats.curvature(*pending)
        np.testing.assert_allclose(normal + curvature, reference[sample].numpy(), rtol=1e-9, atol=1e-12)
