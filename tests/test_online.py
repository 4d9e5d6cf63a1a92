"""solve_online (Secs 3.1 and 4): the Table 2 trajectories, B networks against B single runs, the hand, statuses."""

import math

import pytest
import torch

from fingerik_torch import CoupledFinger, IKResult, PaperMLP, PlanarHand, Status, paper_trajectory, solve_online
from fingerik_torch.kinematics import fingertip
from fingerik_torch.urdf import load_hand, load_urdf

TOLERANCE = 5e-4
# From flexion towards extension. Started at the extended end (the default range), the paper's
# network (theta2 = u2^2, slow while u2 is near 0) needs thousands of updates for the first target
# with some seeds; the later targets behave alike in both directions.
FLEXION_FIRST = (-0.02, 0.08)


def fk_errors(finger, result):
    lengths, coupling = finger.geometry(result.theta)
    return result.targets - fingertip(result.theta, lengths, coupling)


@pytest.mark.parametrize("name", ["index", "middle"])
def test_table2_trajectories_converge_at_every_point(name):
    finger = CoupledFinger(name)
    seeds = [0, 1, 2]
    targets = paper_trajectory(name, num=20, x_range=FLEXION_FIRST).unsqueeze(1).expand(-1, len(seeds), -1)
    result = solve_online(finger, targets, seed=seeds, max_iterations=3000)
    assert (result.status == Status.SOLVED).all()
    errors = fk_errors(finger, result)  # independent FK of the accepted joints
    assert float(errors.abs().amax()) < TOLERANCE
    torch.testing.assert_close(result.axis_errors, errors, rtol=0, atol=1e-15)
    torch.testing.assert_close(result.max_axis_error, errors.abs().amax(-1), rtol=0, atol=0)
    torch.testing.assert_close(result.error, errors.norm(dim=-1), rtol=0, atol=1e-16)  # IKResult's distance
    assert torch.equal(result.joints[..., 2], finger.coupling * result.theta[..., 1])  # eq. 4
    torch.testing.assert_close(result.posture, result.joints.sum(-1), rtol=0, atol=1e-14)  # eq. 5
    # the traces: one row per forward pass, the accepting passes at accepted_at
    total = result.iterations.sum(0) + len(targets)
    assert result.trace_lr.shape[0] == int(total.max())
    assert torch.equal(result.trace_updated.sum(0), result.iterations.sum(0))
    for b in range(len(seeds)):
        rows = result.accepted_at[:, b]
        torch.testing.assert_close(result.trace_axis_errors[rows, b], result.axis_errors[:, b], rtol=0, atol=1e-15)
    lengths, coupling = finger.geometry(result.theta)
    torch.testing.assert_close(
        result.trace_actual, fingertip(result.trace_theta, lengths, coupling), rtol=0, atol=1e-15
    )
    assert (result.trace_lr > 0).all()


def test_b_networks_match_b_single_runs():
    finger = CoupledFinger("middle")
    seeds = [4, 7]
    trajectory = paper_trajectory("middle", num=4, x_range=FLEXION_FIRST)
    offsets = torch.tensor([[0.0, 0.0], [0.004, -0.003]], dtype=torch.float64)
    targets = trajectory[:, None, :] + offsets  # each network its own sequence
    batched = solve_online(finger, targets, seed=seeds, max_iterations=3000)
    assert (batched.status == Status.SOLVED).all()
    for b, seed in enumerate(seeds):
        single = solve_online(finger, targets[:, b], seed=seed, max_iterations=3000)
        assert torch.equal(single.iterations, batched.iterations[:, b])
        torch.testing.assert_close(single.theta, batched.theta[:, b], rtol=0, atol=1e-12)
        updated = batched.trace_updated[:, b]
        torch.testing.assert_close(
            single.trace_lr[single.trace_updated], batched.trace_lr[updated, b], rtol=1e-11, atol=0
        )


def test_a_passed_network_and_a_generator():
    finger = CoupledFinger("middle")
    targets = paper_trajectory("middle", num=2, x_range=FLEXION_FIRST)
    net = PaperMLP.from_seeds([3])
    result = solve_online(finger, targets[:, None], net, seed=3)
    assert (result.status == Status.SOLVED).all()
    theta = net(targets[-1:][None])[0, 0]  # the passed network was trained in place
    torch.testing.assert_close(theta, result.theta[-1, 0], rtol=0, atol=1e-12)
    from_generator = solve_online(finger, targets, generator=torch.Generator().manual_seed(3), seed=3)
    torch.testing.assert_close(from_generator.theta, result.theta[:, 0], rtol=0, atol=1e-12)


def test_hand_trains_one_network_per_finger():
    hand = PlanarHand()
    theta = torch.tensor([[0.3, 1.0], [0.35, 0.95]], dtype=torch.float64)  # (T, 2) for each finger
    targets = hand(theta[:, None, :].expand(-1, 4, -1))  # (T, F, 2), reachable by construction
    result = solve_online(hand, targets, seed=20, max_iterations=3000)  # fingers: seeds 20..23
    assert result.theta.shape == (2, 4, 2) and result.joints.shape == (2, 4, 3)
    assert (result.status == Status.SOLVED).all()
    assert float(fk_errors(hand, result).abs().amax()) < TOLERANCE
    for f in (1,):
        single = solve_online(hand.finger(f), targets[:, f], seed=20 + f, max_iterations=3000)
        assert torch.equal(single.iterations, result.iterations[:, f])
        torch.testing.assert_close(single.theta, result.theta[:, f], rtol=0, atol=1e-12)


def assert_finite(result):
    """Every floating field finite, but the errors of INVALID targets: +inf, as in IKResult."""
    invalid = result.status == Status.INVALID
    for name, value in result.to_dict().items():
        if name in ("error", "axis_errors", "max_axis_error"):
            mask = invalid if value.dim() == invalid.dim() else invalid[..., None].expand_as(value)
            assert value[mask].isinf().all() and value[~mask].isfinite().all(), name
        elif name != "targets" and value.is_floating_point():
            assert value.isfinite().all(), name


def test_unreachable_and_invalid_targets_get_their_status_without_training():
    finger = CoupledFinger("middle")
    targets = paper_trajectory("middle", num=4, x_range=FLEXION_FIRST).clone()
    targets[1] = torch.tensor([0.5, 0.5])  # far outside the 121 mm reach
    targets[2, 0] = math.nan
    result = solve_online(finger, targets, seed=0)
    assert result.status.tolist() == [Status.SOLVED, Status.UNREACHABLE, Status.INVALID, Status.SOLVED]
    assert result.iterations[1:3].tolist() == [0, 0] and result.accepted_at[1:3].tolist() == [-1, -1]
    assert_finite(result)
    assert result.trace_target.unique().tolist() == [0, 3]
    assert float(result.max_axis_error[[0, 3]].amax()) < TOLERANCE
    assert float(result.error[1]) == pytest.approx(
        math.dist((0.5, 0.5), finger(torch.zeros(2, dtype=torch.float64)).tolist())
    )


def test_networks_whose_targets_are_all_skipped():
    finger = CoupledFinger("middle")
    good = paper_trajectory("middle", num=2, x_range=FLEXION_FIRST)
    targets = torch.stack((good, torch.full_like(good, math.nan)), dim=1)  # network 1 has nothing to learn
    result = solve_online(finger, targets, seed=[0, 1])
    assert result.status[:, 0].tolist() == [Status.SOLVED] * 2 and result.status[:, 1].tolist() == [Status.INVALID] * 2
    assert_finite(result)
    assert not result.trace_updated[:, 1].any()


def test_iteration_cap_gives_not_converged_and_moves_on():
    finger = CoupledFinger("index")
    targets = paper_trajectory("index", num=3, x_range=FLEXION_FIRST)
    result = solve_online(finger, targets, seed=0, max_iterations=4)
    assert (result.status == Status.NOT_CONVERGED).all()
    assert result.iterations.tolist() == [4, 4, 4]
    torch.testing.assert_close(result.axis_errors, fk_errors(finger, result), rtol=0, atol=1e-15)
    assert (result.max_axis_error >= TOLERANCE).all()
    assert result.iterations.dtype == torch.int32 and result.status.dtype == torch.int8
    with pytest.raises(ValueError, match="3 of 3 targets were not solved"):
        solve_online(finger, targets, seed=0, max_iterations=4, strict=True)


def test_to_numpy_to_dict_and_no_trace():
    finger = CoupledFinger("middle")
    targets = paper_trajectory("middle", num=2, x_range=FLEXION_FIRST)
    result = solve_online(finger, targets, seed=0, trace=False, max_iterations=3)
    arrays = result.to_numpy()
    assert set(arrays) == set(result.to_dict()) and arrays["theta"].shape == (2, 2)
    assert isinstance(result, IKResult) and result.counts()["NOT_CONVERGED"] == 2
    assert arrays["status"].dtype.name == "int8" and arrays["trace_lr"].shape == (0,)


def test_optimizer_options_reach_the_optimizer():
    finger = CoupledFinger("middle")
    targets = paper_trajectory("middle", num=1, x_range=FLEXION_FIRST)
    result = solve_online(finger, targets, seed=0, max_iterations=50, optimizer_options={"rule": "literal", "lr": 0.7})
    assert torch.equal(result.trace_lr[result.trace_updated], torch.full((50,), 0.7, dtype=torch.float64))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"targets": torch.zeros(2, dtype=torch.float64)}, ValueError, r"\(T, \.\.\., 2\)"),
        ({"targets": torch.zeros(3, 3, dtype=torch.float64)}, ValueError, "shape"),
        ({"targets": torch.zeros(0, 2, dtype=torch.float64)}, ValueError, "T >= 1"),
        ({"targets": [[0.05, 0.05]]}, TypeError, "torch.Tensor"),
        ({"tolerance": 0.0}, ValueError, "tolerance"),
        ({"max_iterations": -1}, ValueError, "max_iterations"),
        ({"seed": [1, 2]}, ValueError, "one per network"),
        ({"seed": 1.5}, ValueError, r"seed must be an int in \[0, 2\*\*64\) .* got 1\.5"),
        ({"seed": [1.5]}, ValueError, r"one int per network \(1 here\), got \[1\.5\]"),
        ({"seed": "7"}, ValueError, "seed must be an int"),
        ({"seed": True}, ValueError, "seed must be an int"),
        ({"optimizer_options": {"beta": 2.0}}, ValueError, "Invalid beta value"),
        ({"optimizer_options": {"seed": 3}}, ValueError, "sets them"),
        ({"optimizer_options": {"gamma": 3}}, TypeError, "gamma"),
        ({"net": PaperMLP(num_networks=2)}, ValueError, "num_networks=None"),
        ({"net": PaperMLP(dtype=torch.float32)}, ValueError, "float32"),
    ],
)
def test_bad_inputs_raise(kwargs, error, match):
    arguments = {"targets": torch.tensor([[0.05, 0.05]], dtype=torch.float64), **kwargs}
    with pytest.raises(error, match=match):
        solve_online(CoupledFinger("index"), **arguments)


def test_a_tree_is_refused_naming_what_is_accepted():
    """The network learns the paper's closed-form finger; a tree is solve_dls's."""
    with pytest.raises(TypeError, match=r"a CoupledFinger or a PlanarHand .* got KinematicTree; .*solve_dls"):
        solve_online(load_hand("index"), torch.tensor([[0.05, 0.05]], dtype=torch.float64))


def test_a_urdf_finger_is_learned():
    """load_urdf gives the paper's CoupledFinger, so the learner takes it."""
    targets = torch.tensor([[0.05, 0.05]], dtype=torch.float64)
    assert solve_online(load_urdf("index"), targets, max_iterations=5).theta.shape == (1, 2)


def test_a_numpy_integer_seed_is_an_int():
    numpy = pytest.importorskip("numpy", reason="numpy integer seeds")
    targets = torch.tensor([[0.05, 0.05]], dtype=torch.float64)
    ours = solve_online(CoupledFinger("index"), targets, seed=numpy.int64(3), max_iterations=20)
    assert torch.equal(ours.theta, solve_online(CoupledFinger("index"), targets, seed=3, max_iterations=20).theta)


def test_results_are_ordinary_tensors_autograd_can_use():
    """The fused loop runs under inference mode; what it returns is not an inference tensor."""
    finger = CoupledFinger("middle")
    result = solve_online(finger, paper_trajectory("middle", num=2, x_range=FLEXION_FIRST), seed=0, max_iterations=50)
    assert not any(value.is_inference() for value in result.to_dict().values())
    weight = torch.ones(2, dtype=torch.float64, requires_grad=True)
    (result.theta * weight).sum().backward()
    assert torch.equal(weight.grad, result.theta.sum(0))


def test_the_device_schedule_gives_the_cpu_results(monkeypatch):
    """Off the CPU the loop asks whether any network trains only every few iterations and books
    acceptances branch-free on every iteration; forced on the CPU, both give the same result."""
    from fingerik_torch.learn import online, schedule

    finger = CoupledFinger("middle")
    targets = paper_trajectory("middle", num=3, x_range=FLEXION_FIRST).clone()
    targets = torch.stack((targets, targets.flip(0)), dim=1)  # two networks finishing at other iterations
    targets[1, 1] = math.nan
    expected = solve_online(finger, targets, seed=[0, 1], max_iterations=2000)
    monkeypatch.setattr(online, "_check_interval", lambda device: 7)
    original = schedule.TargetScheduler.__init__

    def booking_every_iteration(self, *args):
        original(self, *args)
        self.skip_idle = False

    monkeypatch.setattr(schedule.TargetScheduler, "__init__", booking_every_iteration)
    result = solve_online(finger, targets, seed=[0, 1], max_iterations=2000)
    for name, value in expected.to_dict().items():
        torch.testing.assert_close(getattr(result, name), value, rtol=0, atol=0, equal_nan=True, msg=name)
