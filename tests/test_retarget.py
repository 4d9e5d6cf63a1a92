"""``Retargeter``: bounds, causal and offline modes, held frames, shapes and dtypes, implicit gradients."""

from __future__ import annotations

import math

import pytest
import torch

import fingerik_torch as fk
from fingerik_torch.retarget import DexPilotObjective, PositionObjective, Retargeter, VectorObjective
from fingerik_torch.status import Status

from conftest import COUPLED_HAND, COUPLED_TIPS, HUMAN_TIPS, tip_motion, tip_vectors


def test_reaches_reachable_keypoints(coupled_hand):
    """Keypoints made by the robot's own kinematics are matched (cost below 1e-14), inside the limits."""
    theta, keypoints = tip_motion(coupled_hand, 6)
    result = tip_vectors(coupled_hand, regularization=0.0).retarget(keypoints)
    assert result.theta.shape == (6, coupled_hand.dof) and result.joints.shape == (
        6,
        len(coupled_hand.full_joint_names),
    )
    assert float(result.cost.max()) < 1e-14
    assert bool((result.status == Status.SOLVED).all())
    torch.testing.assert_close(result.theta, theta, atol=1e-6, rtol=0.0)
    limits = coupled_hand.limits
    assert bool(((result.theta >= limits[:, 0]) & (result.theta <= limits[:, 1])).all())
    torch.testing.assert_close(result.joints, coupled_hand.joints(result.theta))


def test_bound_holds_a_joint_and_the_others_still_fit(coupled_hand):
    """A target that needs the index finger past its upper limit: the index joint sits on the limit and
    the other fingers are matched as if it were not there."""
    limits = coupled_hand.limits
    theta = 0.5 * (limits[:, 0] + limits[:, 1]).expand(1, -1).clone()
    tree = coupled_hand.with_tips(["palm", *COUPLED_TIPS])
    beyond = theta.clone()
    index = coupled_hand.joint_names.index("index_proximal_joint")
    beyond[0, index] = limits[index, 1] + 0.3
    links = tree(beyond)  # forward kinematics does not clip to the limits
    keypoints = torch.zeros(1, 21, 3, dtype=torch.float64)
    keypoints[:, 0] = links[:, 0]
    keypoints[:, HUMAN_TIPS] = links[:, 1:]
    result = tip_vectors(coupled_hand, regularization=0.0).retarget(keypoints)
    assert float(result.theta[0, index]) == pytest.approx(float(limits[index, 1]), abs=1e-12)
    others = [j for j in range(coupled_hand.dof) if j != index]
    torch.testing.assert_close(result.theta[0, others], theta[0, others], atol=1e-6, rtol=0.0)


def test_causal_and_offline_agree_without_regularization(coupled_hand):
    _, keypoints = tip_motion(coupled_hand, 5, (2,), seed=4)
    keypoints = keypoints + 0.003 * torch.randn(
        keypoints.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    retargeter = tip_vectors(coupled_hand, regularization=0.0, cost_tolerance=1e-14)
    causal = retargeter.retarget(keypoints, causal=True)
    offline = retargeter.retarget(keypoints, causal=False)
    torch.testing.assert_close(causal.theta, offline.theta, atol=2e-5, rtol=0.0)
    torch.testing.assert_close(causal.cost, offline.cost, atol=1e-10, rtol=1e-4)


@pytest.mark.slow
def test_regularization_smooths_and_offline_is_at_least_as_good(coupled_hand):
    """With the temporal term the causal output moves less per frame on noisy keypoints; the offline
    smoothing's sequence cost (data + regularization * sum |q_f - q_f-1|^2) is not above the causal one's."""
    _, keypoints = tip_motion(coupled_hand, 8, seed=5)
    keypoints = keypoints + 0.004 * torch.randn(
        keypoints.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64
    )
    rough = tip_vectors(coupled_hand, regularization=0.0).retarget(keypoints).theta
    smooth = tip_vectors(coupled_hand, regularization=4e-2).retarget(keypoints).theta
    assert float(smooth.diff(dim=0).abs().mean()) < float(rough.diff(dim=0).abs().mean())
    retargeter = tip_vectors(coupled_hand, regularization=4e-2)
    initial = retargeter.default_initial(torch.float64)

    def sequence_cost(theta):
        path = torch.cat((initial[None], theta))
        return float(_data_cost(retargeter, keypoints, theta).sum() + 4e-2 * path.diff(dim=0).square().sum())

    offline = retargeter.retarget(keypoints, causal=False).theta
    causal = retargeter.retarget(keypoints, causal=True).theta
    assert sequence_cost(offline) <= sequence_cost(causal) + 1e-12


def _data_cost(retargeter, keypoints, theta):
    from fingerik_torch.solve.least_squares import problem_cost

    valid = torch.ones(keypoints.shape[0], dtype=torch.bool)
    terms = retargeter.objective.terms(keypoints, valid, None)
    return problem_cost(terms, retargeter.model(theta), theta)


def test_nan_frames_hold_the_previous_solution(coupled_hand):
    _, keypoints = tip_motion(coupled_hand, 8, seed=2)
    keypoints[3, 8] = math.nan  # a dropped detection
    keypoints[0, 0, 1] = math.inf  # the first frame too: it holds the initial joints
    keypoints[5, 2] = math.nan  # a keypoint the objective does not read: the frame is kept
    retargeter = tip_vectors(coupled_hand)
    for causal in (True, False):
        result = retargeter.retarget(keypoints, causal=causal)
        assert bool(result.theta.isfinite().all())
        assert result.status[[0, 3]].tolist() == [Status.INVALID, Status.INVALID]
        assert result.valid.tolist() == [False, True, True, False, True, True, True, True]
        torch.testing.assert_close(result.theta[0], retargeter.default_initial(torch.float64))
        torch.testing.assert_close(result.theta[3], result.theta[2])
    retargeter.reset()
    outputs = [retargeter.step(frame) for frame in keypoints]
    torch.testing.assert_close(outputs[3], outputs[2])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(5,), (3, 5), (2, 1, 5)])
def test_shapes_and_dtypes(coupled_hand, dtype, shape):
    """``(F, 21, 3)`` and ``(S, F, 21, 3)`` (a sequence count equal to D, F equal to the vector count),
    float32 and float64: every output in the input's dtype and shape, and equal to one sequence at a time."""
    *sequences, frames = shape
    _, keypoints = tip_motion(coupled_hand, frames, tuple(sequences), seed=7)
    keypoints = keypoints.to(dtype)
    retargeter = tip_vectors(coupled_hand)
    result = retargeter.retarget(keypoints)
    assert result.theta.shape == (*shape, coupled_hand.dof) and result.theta.dtype == dtype
    assert result.cost.shape == shape and result.status.shape == shape and result.iterations.shape == shape
    assert result.joints.shape == (*shape, len(coupled_hand.full_joint_names))
    tolerance = 1e-3 if dtype == torch.float32 else 1e-6
    first = keypoints.reshape(-1, frames, 21, 3)[0]
    alone = retargeter.retarget(first).theta
    torch.testing.assert_close(result.theta.reshape(-1, frames, coupled_hand.dof)[0], alone, atol=tolerance, rtol=0.0)
    assert bool(result.theta.isfinite().all()) and bool((result.status == Status.SOLVED).all())


def test_step_equals_causal_retargeting_with_the_filter(coupled_hand):
    _, keypoints = tip_motion(coupled_hand, 6, seed=3)
    retargeter = tip_vectors(coupled_hand, low_pass_alpha=0.3)
    batch = retargeter.retarget(keypoints).theta
    retargeter.reset()
    online = torch.stack([retargeter.step(frame) for frame in keypoints])
    torch.testing.assert_close(online, batch, atol=1e-9, rtol=0.0)
    assert float((online.diff(dim=0)).abs().sum()) > 0.0
    retargeter.reset()
    torch.testing.assert_close(retargeter.step(keypoints[0]), batch[0], atol=1e-9, rtol=0.0)


def test_dexpilot_pinches(coupled_hand):
    """A human pinch (thumb and index tips 1 cm apart) closes the robot's thumb-index gap well below
    what plain vectors give."""
    _, keypoints = tip_motion(coupled_hand, 4, seed=6)
    keypoints[:, 8] = keypoints[:, 4] + torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64)
    dexpilot = Retargeter(coupled_hand, DexPilotObjective(COUPLED_TIPS, "palm")).retarget(keypoints)
    vector = tip_vectors(coupled_hand).retarget(keypoints)
    tips = coupled_hand.with_tips(list(COUPLED_TIPS))

    def gap(result):
        links = tips(result.theta)
        return (links[:, 0] - links[:, 1]).norm(dim=-1)

    assert bool((gap(dexpilot) < gap(vector)).all())


def test_position_objective_with_a_free_base(coupled_hand):
    """A coupled_hand moved rigidly in the keypoints' frame: the free base recovers its pose and the fingers."""
    theta, keypoints = tip_motion(coupled_hand, 3, seed=8)
    angle = 0.4
    rotation = torch.tensor(
        [[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    shift = torch.tensor([0.1, -0.05, 0.2], dtype=torch.float64)
    tree = coupled_hand.with_tips(["palm", *COUPLED_TIPS])
    links = tree(theta) @ rotation.T + shift
    keypoints = torch.zeros(3, 21, 3, dtype=torch.float64)
    keypoints[:, [0, *HUMAN_TIPS]] = links
    objective = PositionObjective(["palm", *COUPLED_TIPS], [0, *HUMAN_TIPS], free_base=True)
    retargeter = Retargeter(coupled_hand, objective, regularization=0.0, max_iterations=200)
    assert retargeter.joint_names[:6] == fk.retarget.retargeter.FREE_BASE_JOINTS
    initial = retargeter.default_initial(torch.float64).clone()
    initial[:3] = shift  # start near the coupled_hand, as dex-retargeting's warm start does
    result = retargeter.retarget(keypoints, initial=initial)
    assert float(result.cost.max()) < 1e-12
    torch.testing.assert_close(result.theta[:, 6:], theta, atol=1e-5, rtol=0.0)


def test_joints_subset_holds_the_others(coupled_hand):
    _, keypoints = tip_motion(coupled_hand, 3, seed=9)
    names = [name for name in coupled_hand.joint_names if name != "ring_proximal_joint"]
    retargeter = tip_vectors(coupled_hand, joints=names)
    initial = retargeter.default_initial(torch.float64)
    result = retargeter.retarget(keypoints, initial=initial)
    ring = coupled_hand.joint_names.index("ring_proximal_joint")
    assert bool((result.theta[:, ring] == initial[ring]).all())
    with pytest.raises(ValueError, match="not independent joints"):
        tip_vectors(coupled_hand, joints=["nope"])


def test_model_with_other_tips_and_missing_links(coupled_hand):
    assert tip_vectors(fk.load_hand(COUPLED_HAND, tips=["thumb_tip"])).model.tip_names == ("palm", *COUPLED_TIPS)
    with pytest.raises(ValueError, match=r"links \['nowhere'\] are not links"):
        Retargeter(coupled_hand, VectorObjective(["palm"], ["nowhere"], [[0], [4]]))
    with pytest.raises(TypeError, match="KinematicTree"):
        Retargeter(object(), VectorObjective(["palm"], ["thumb_tip"], [[0], [4]]))


@pytest.mark.parametrize(
    ("keypoints", "error", "match"),
    [
        (torch.zeros(4, 20, 3, dtype=torch.float64), ValueError, r"\(\.\.\., F, 21, 3\)"),
        (torch.zeros(21, 3, dtype=torch.float64), ValueError, r"\(\.\.\., F, 21, 3\)"),
        (torch.zeros(2, 21, 3, dtype=torch.int64), TypeError, "float32 or float64"),
        ([[0.0] * 3] * 21, TypeError, "torch.Tensor"),
    ],
)
def test_bad_keypoints(coupled_hand, keypoints, error, match):
    with pytest.raises(error, match=match):
        tip_vectors(coupled_hand).retarget(keypoints)


def test_millimetres_are_refused(coupled_hand):
    _, keypoints = tip_motion(coupled_hand, 3)
    with pytest.raises(ValueError, match="millimetres"):
        tip_vectors(coupled_hand).retarget(keypoints * 1000)
    with pytest.raises(ValueError, match="millimetres"):
        tip_vectors(coupled_hand).step(keypoints[0] * 1000)


def test_bad_settings(coupled_hand):
    with pytest.raises(TypeError, match="unknown least-squares option"):
        tip_vectors(coupled_hand, tolerance=1e-3)
    with pytest.raises(ValueError, match="regularization"):
        tip_vectors(coupled_hand, regularization=-1.0)
    with pytest.raises(ValueError, match="low_pass_alpha"):
        tip_vectors(coupled_hand, low_pass_alpha=0.0)
    with pytest.raises(ValueError, match="initial"):
        tip_vectors(coupled_hand).retarget(tip_motion(coupled_hand, 2)[1], initial=torch.zeros(3))


# implicit gradients -----------------------------------------------------------------------------------
def _gradcheck_keypoints(coupled_hand, causal, regularization, objective=None):
    _, keypoints = tip_motion(coupled_hand, 2, seed=11, spread=0.5)
    keypoints = keypoints + 0.004 * torch.randn(
        keypoints.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64
    )
    objective = objective or VectorObjective(["palm"] * 5, COUPLED_TIPS, [[0] * 5, HUMAN_TIPS])
    retargeter = Retargeter(
        coupled_hand,
        objective,
        regularization=regularization,
        cost_tolerance=0.0,
        step_tolerance=1e-15,
        gradient_tolerance=1e-15,
        max_iterations=100,
    )
    used = keypoints[:, [8]].clone().requires_grad_(True)

    def function(points):
        full = keypoints.clone()
        full[:, [8]] = points
        return retargeter.retarget(full, causal=causal).theta

    assert torch.autograd.gradcheck(function, (used,), eps=1e-4, atol=1e-4, rtol=1e-3)


@pytest.mark.parametrize(("causal", "regularization"), [(True, 4e-3), (False, 0.0)])
def test_gradcheck_keypoints(coupled_hand, causal, regularization):
    """The implicit gradient (exact Hessian of the robust cost on the free joints; through the previous
    frame's solution in causal mode) against finite differences of the solver, float64."""
    _gradcheck_keypoints(coupled_hand, causal, regularization)


def test_gradcheck_dexpilot(coupled_hand):
    _gradcheck_keypoints(coupled_hand, True, 4e-3, DexPilotObjective(COUPLED_TIPS, "palm", scaling=1.1))


def test_learnable_scaling_and_coupling_get_gradients(coupled_hand):
    learnable = fk.load_hand(COUPLED_HAND, learnable=True)
    scaling = torch.nn.Parameter(torch.tensor(1.1, dtype=torch.float64))
    objective = VectorObjective(["palm"] * 5, COUPLED_TIPS, [[0] * 5, HUMAN_TIPS], scaling=scaling)
    retargeter = Retargeter(learnable, objective, regularization=4e-3, cost_tolerance=0.0, max_iterations=200)
    assert any(parameter is scaling for parameter in retargeter.parameters())
    _, keypoints = tip_motion(coupled_hand, 2, seed=12, spread=0.5)

    def loss():
        return retargeter.retarget(keypoints).theta.square().sum()

    loss().backward()
    multiplier = retargeter.model.coupling.multiplier
    assert scaling.grad is not None and multiplier.grad is not None
    step = 1e-4  # central differences: O(step^2) off, and the solves' rounding (CPU-dependent) over 2 step stays small
    for parameter in (scaling, multiplier):
        with torch.no_grad():
            index = (0,) * parameter.dim()
            original = parameter[index].item()
            parameter[index] = original + step
            up = loss().item()
            parameter[index] = original - step
            down = loss().item()
            parameter[index] = original
        assert parameter.grad[index].item() == pytest.approx((up - down) / (2 * step), rel=1e-3, abs=1e-6)


def test_forward_mode_is_refused(coupled_hand):
    _, keypoints = tip_motion(coupled_hand, 2)
    retargeter = tip_vectors(coupled_hand)
    with pytest.raises(NotImplementedError, match="forward-mode"):
        torch.func.jvp(lambda points: retargeter.retarget(points).theta, (keypoints,), (torch.ones_like(keypoints),))
    with torch.autograd.forward_ad.dual_level(), pytest.raises(NotImplementedError, match="forward-mode"):
        dual = torch.autograd.forward_ad.make_dual(keypoints, torch.ones_like(keypoints))
        retargeter.retarget(dual)


def test_float_path_equals_the_batched_path(coupled_hand, monkeypatch):
    """A few samples on the CPU go through the NumPy iteration, more through the batched torch loop: the
    same joints, costs, held joints and convergence on the same problems (bounds active, DexPilot weights,
    a temporal term); the batched loop gives the same whether finished samples leave its working set."""
    from fingerik_torch.solve.least_squares import FLOAT_MAX_SAMPLES, JointResidual, solve_least_squares

    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 0)  # batched to the end
    count = FLOAT_MAX_SAMPLES + 3
    _, keypoints = tip_motion(coupled_hand, count, seed=13, spread=1.1)  # past the limits: some joints end on a bound
    keypoints = keypoints + 0.01 * torch.randn(
        keypoints.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64
    )
    objective = DexPilotObjective(COUPLED_TIPS, "palm")
    retargeter = Retargeter(coupled_hand, objective)
    valid = torch.ones(count, dtype=torch.bool)
    state = objective.advance(keypoints, valid, objective.state(count, keypoints.device))
    start = retargeter.default_initial(torch.float64).expand(count, -1)
    terms = [*objective.terms(keypoints, valid, state), JointResidual(start, 4e-3)]
    limits = coupled_hand.limits
    batched = solve_least_squares(retargeter.model, terms, start, limits[:, 0], limits[:, 1])
    assert bool(batched.held.any())
    monkeypatch.setattr("fingerik_torch.solve.least_squares.COMPACT_MIN_SAMPLES", 1)  # finished samples leave
    compacted = solve_least_squares(retargeter.model, terms, start, limits[:, 0], limits[:, 1])
    torch.testing.assert_close(compacted.theta, batched.theta, atol=1e-10, rtol=0.0)
    torch.testing.assert_close(compacted.cost, batched.cost, atol=1e-14, rtol=1e-10)
    assert torch.equal(compacted.converged, batched.converged) and torch.equal(compacted.held, batched.held)
    for sample in range(count):
        alone_terms = [*objective.terms(keypoints[sample : sample + 1], valid[:1], state[sample : sample + 1])]
        alone_terms.append(JointResidual(start[:1], 4e-3))
        alone = solve_least_squares(retargeter.model, alone_terms, start[:1], limits[:, 0], limits[:, 1])
        torch.testing.assert_close(alone.theta[0], batched.theta[sample], atol=1e-5, rtol=0.0)
        torch.testing.assert_close(alone.cost[0], batched.cost[sample], atol=1e-12, rtol=1e-6)
        assert alone.converged[0] == batched.converged[sample]
        assert alone.held[0].tolist() == batched.held[sample].tolist()


@pytest.mark.parametrize("causal", [True, False])
def test_second_order_steps_reach_gauss_newton_s_minimum_in_fewer_iterations(causal):
    """Where the robot cannot match the human vectors (a bundled config on human-proportioned motion), the
    second-order step (the kinematics' curvature added) ends every frame at a cost no higher than plain
    Gauss-Newton's (to 1e-7 relative) in fewer iterations in all; one frame at a time (NumPy path) and
    all frames at once (batched path)."""
    from fingerik_torch.retarget.human import human_motion
    from fingerik_torch.solve.least_squares import LeastSquaresSettings

    keypoints = human_motion("mixed", 8, noise=0.001, seed=4).keypoints
    results = {}
    for second_order in (True, False):
        settings = LeastSquaresSettings(second_order=second_order)
        rt = Retargeter.from_dex_config("inspire_like_vector", regularization=0.0, settings=settings)
        with torch.no_grad():
            results[second_order] = rt.retarget(keypoints, causal=causal)
    newton, gauss = results[True], results[False]
    assert bool((newton.status == Status.SOLVED).all())
    assert bool((newton.cost <= gauss.cost * (1 + 1e-7)).all())
    assert int(newton.iterations.sum()) < int(gauss.iterations.sum())
