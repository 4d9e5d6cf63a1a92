"""solve_dls: convergence from the default guess, agreement with the exact solution, limits, statuses."""

import math
from pathlib import Path

import pytest
import torch

import fingerik_torch
from fingerik_torch import INDEX, LITTLE, CoupledFinger, FingerSpec, PlanarHand, Status
from fingerik_torch.kinematics import fingertip, fingertip_jacobian, joint_angles
from fingerik_torch.solve.dls import DLSSettings, default_initial, solve_dls
from fingerik_torch.solve.planar_few import FEW_FINGERS_MAX
from fingerik_torch.tree import KinematicModel, PlanarClosedForm, has_closed_forms

from conftest import BATCH_SHAPES, cuda

MODELS = Path(__file__).resolve().parents[1] / "models"


pytestmark = pytest.mark.usefixtures("one_thread")


def geometry(spec):
    return torch.tensor(spec.lengths, dtype=torch.float64), torch.tensor(spec.coupling, dtype=torch.float64)


def tip_error(spec, theta, targets):
    tips = fingertip(theta.to(torch.float64), *geometry(spec))
    return torch.linalg.vector_norm(tips - targets.to(torch.float64), dim=-1)


def branch_theta(finger, generator, count):
    """Joints with theta2 uniform in [0, theta2*] and theta1 in [-pi, pi)."""
    theta1 = (torch.rand(count, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
    theta2 = torch.rand(count, generator=generator, dtype=torch.float64) * float(finger.theta2_singular)
    return torch.stack((theta1, theta2), dim=-1)


class PlainFinger:
    """A duck-typed finger: the members of ``PlanarClosedForm`` by name, FK and Jacobian from the kernels, no
    is_reachable, no nn.Module."""

    event_shape = (2,)
    dof = 2
    joint_names = ("mcp", "pip")
    full_joint_names = ("mcp", "pip", "dip")
    tip_names = ("tip",)
    link_names = ()
    device = torch.device("cpu")

    def __init__(self, spec):
        self.lengths, self.coupling = geometry(spec)
        self.limits = torch.full((2, 2), math.inf, dtype=torch.float64) * torch.tensor([-1.0, 1.0])

    def frames(self, theta):
        raise NotImplementedError

    def __call__(self, theta):
        return fingertip(theta, self.lengths.to(theta.dtype), self.coupling.to(theta.dtype))

    forward = __call__

    def jacobian(self, theta):
        return fingertip_jacobian(theta, self.lengths.to(theta.dtype), self.coupling.to(theta.dtype))

    def joints(self, theta):
        return joint_angles(theta, self.coupling.to(theta.dtype))

    def check_targets(self, targets):
        return targets


def test_public_name():
    assert fingerik_torch.solve_dls is solve_dls


def test_converges_from_default_guess_and_matches_exact(spec, generator):
    finger = CoupledFinger(spec)
    theta = branch_theta(finger, generator, 3000)
    targets = fingertip(theta, *geometry(spec))
    result = solve_dls(finger, targets)
    assert bool(result.solved.all()), result.counts()
    assert tip_error(spec, result.theta, targets).max() <= 1e-9
    assert (result.error - tip_error(spec, result.theta, targets)).abs().max() <= 1e-15
    # on the branch theta2 in [0, theta2*] the solution is unique (abs(g) decreases strictly there); compare where the
    # target pins theta down (theta2 away from the singular circles, where 1e-9 m means ~1e-4 rad)
    in_branch = (result.theta[:, 1] >= 0) & (result.theta[:, 1] <= float(finger.theta2_singular))
    assert float(in_branch.double().mean()) >= 0.9
    regular = in_branch & (theta[:, 1] > 0.1) & (theta[:, 1] < float(finger.theta2_singular) - 0.1)
    difference = torch.remainder(result.theta - theta + math.pi, 2 * math.pi) - math.pi
    assert difference[regular].abs().max() <= 1e-6


def test_hand_and_float32(generator):
    hand = PlanarHand()
    theta = torch.stack((torch.full((50, 4), 0.4), 0.3 + torch.rand(50, 4, generator=generator)), -1)
    targets = hand(theta.double())
    result = solve_dls(hand, targets)
    assert result.shape == (50, 4) and bool(result.solved.all())
    result32 = solve_dls(hand, targets.float())
    assert result32.theta.dtype == torch.float32 and bool(result32.solved.all())
    for index, spec in enumerate(hand.to_specs()):
        assert tip_error(spec, result32.theta[:, index], targets[:, index]).max() <= 1e-5


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_batch_shapes(shape):
    finger = CoupledFinger(INDEX)
    theta = torch.full((*shape, 2), 0.8, dtype=torch.float64)
    result = solve_dls(finger, finger(theta))
    assert result.theta.shape == (*shape, 2) and result.joints.shape == (*shape, 3)
    assert result.status.shape == shape and result.iterations.shape == shape and result.error.shape == shape
    assert bool(result.solved.all())


def test_respects_joint_limits(generator):
    limits = ((-0.5, 1.2), (0.1, 1.4))
    spec = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=limits)
    finger = CoupledFinger(spec)
    inside = torch.stack(
        (
            -0.4 + 1.5 * torch.rand(200, generator=generator, dtype=torch.float64),
            0.2 + 1.1 * torch.rand(200, generator=generator, dtype=torch.float64),
        ),
        dim=-1,
    )
    outside = torch.tensor([[2.5, 0.5], [0.0, 2.2], [-1.5, 0.05]], dtype=torch.float64)
    targets = finger(torch.cat((inside, outside)))
    start = torch.tensor([3.0, -1.0], dtype=torch.float64).expand_as(targets)  # outside the limits
    result = solve_dls(finger, targets, initial=start)
    lower, upper = finger.limits[:, 0], finger.limits[:, 1]
    assert bool(((result.theta >= lower) & (result.theta <= upper)).all())
    assert bool(result.solved[:200].all())
    # the targets outside the limited workspace end at a constrained minimum of the error: UNREACHABLE only
    # where the closed form proves it, LOCAL_MINIMUM otherwise
    assert not bool(result.solved[200:].any())
    proven = result.status == Status.UNREACHABLE
    assert not bool(finger.is_reachable(targets)[proven].any())
    assert bool((result.error[200:] > 1e-4).all())


def test_statuses_and_no_nan():
    finger = CoupledFinger(INDEX)
    targets = torch.tensor(
        [[0.05, 0.05], [0.3, 0.0], [0.0, 0.002], [math.nan, 0.0], [0.0, -math.inf]], dtype=torch.float64
    )
    result = solve_dls(finger, targets)
    assert result.status.tolist() == [Status.SOLVED, Status.UNREACHABLE, Status.UNREACHABLE] + [Status.INVALID] * 2
    for field in (result.theta, result.joints, result.error):
        assert not bool(field.isnan().any())
    assert bool((result.theta[3:] == 0).all()) and bool(result.error[3:].isinf().all())
    assert result.iterations[3:].tolist() == [0, 0]
    # the unreachable target ends at the nearest reachable point: stretched along +x
    assert abs(float(result.error[1]) - (0.3 - INDEX.reach_max)) <= 1e-9


def test_unreachable_without_is_reachable_stalls():
    finger = PlainFinger(INDEX)
    targets = torch.tensor([[0.3, 0.0], [0.04, 0.07]], dtype=torch.float64)
    result = solve_dls(finger, targets)
    assert result.status.tolist() == [Status.LOCAL_MINIMUM, Status.SOLVED]  # nothing proves it unreachable
    assert int(result.iterations[0]) <= 100 * (1 + DLSSettings().restart_patience)  # restarts stop early


def test_iteration_cap_and_frozen_targets(generator):
    finger = CoupledFinger(INDEX)
    targets = finger(branch_theta(finger, generator, 500))
    capped = solve_dls(finger, targets, max_iterations=2, restarts=1)
    assert int(capped.iterations.max()) == 2
    assert bool((capped.status[~capped.solved] == Status.NOT_CONVERGED).all()) and bool(capped.failed.any())
    short, long = solve_dls(finger, targets, max_iterations=60), solve_dls(finger, targets, max_iterations=200)
    done = short.solved
    assert torch.equal(short.theta[done], long.theta[done]) and torch.equal(short.iterations, long.iterations)
    assert len(set(short.iterations.tolist())) > 1  # each target stops on its own


def test_initial_guess(generator):
    finger = CoupledFinger(INDEX)
    theta = branch_theta(finger, generator, 20)
    targets = finger(theta)
    exact_start = solve_dls(finger, targets, initial=theta)
    assert bool(exact_start.solved.all()) and int(exact_start.iterations.max()) == 0
    batch = targets.repeat(10, 1)  # beyond the few-target path: the batched loop's start is default_initial itself
    assert torch.equal(solve_dls(finger, batch, max_iterations=0).theta, default_initial(finger, batch))
    start = solve_dls(finger, targets, max_iterations=0).theta  # on floats: libm's atan2, sin and cos, to an ulp
    torch.testing.assert_close(start, default_initial(finger, targets), rtol=0, atol=4 * math.ulp(math.pi))
    with pytest.raises(ValueError, match="initial"):
        solve_dls(finger, targets, initial=theta[:5])


def test_default_initial_points_at_the_target():
    finger = CoupledFinger(INDEX)
    targets = torch.tensor([[0.0, 0.08], [-0.05, -0.02]], dtype=torch.float64)
    guess = default_initial(finger, targets)
    assert torch.allclose(guess[:, 1], 0.5 * finger.theta2_singular.expand(2))
    tips = finger(guess)
    cosine = (tips * targets).sum(-1) / (tips.norm(dim=-1) * targets.norm(dim=-1))
    assert torch.allclose(cosine, torch.ones(2, dtype=torch.float64))


def test_settings_reject_unknown_and_bad_values():
    with pytest.raises(TypeError, match=r"unknown solve_dls option.*dampign.*valid options"):
        solve_dls(CoupledFinger(INDEX), torch.zeros(1, 2, dtype=torch.float64), dampign=1.0)
    with pytest.raises(ValueError, match="damping_increase"):
        DLSSettings(damping_increase=0.5)
    with pytest.raises(ValueError, match="max_iterations"):
        DLSSettings.of(max_iterations=-1)
    settings = DLSSettings.of(DLSSettings(damping=1e-2), max_iterations=7)
    assert settings.damping == 1e-2 and settings.max_iterations == 7


def test_settings_are_kept_per_options_and_still_checked():
    """``DLSSettings.of`` returns the settings it built for the same settings and options (a tracking loop's), tells
    options apart by type (True is no iteration count, though it equals 1) and checks unhashable values afresh."""
    first = DLSSettings.of(None, tolerance=5e-7, max_iterations=1)
    assert DLSSettings.of(None, tolerance=5e-7, max_iterations=1) is first
    assert first.max_iterations == 1 and first.tolerance == 5e-7
    for _ in range(2):
        with pytest.raises(ValueError, match="max_iterations"):
            DLSSettings.of(None, tolerance=5e-7, max_iterations=True)
        with pytest.raises(TypeError, match="unknown solve_dls option"):
            DLSSettings.of(None, tolerance=5e-7, steps=[1])
    assert DLSSettings.of(first) is first and DLSSettings.of() == DLSSettings()
    assert DLSSettings.of(DLSSettings(seed=3), seed=4).seed == 4


def test_strict_raises():
    finger = CoupledFinger(INDEX)
    targets = torch.tensor([[0.05, 0.05], [0.3, 0.0], [math.nan, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"2 of 3 targets.*first indices: 1, 2"):
        solve_dls(finger, targets, strict=True)


def test_any_finger_interface(generator):
    spec = INDEX
    plain = PlainFinger(spec)
    assert isinstance(plain, PlanarClosedForm) and isinstance(plain, KinematicModel) and has_closed_forms(plain)
    theta = branch_theta(CoupledFinger(spec), generator, 100)
    targets = plain(theta)
    result = solve_dls(plain, targets)
    assert bool(result.solved.all()) and tip_error(spec, result.theta, targets).max() <= 1e-9
    learnable = CoupledFinger(spec, learnable=True)
    assert bool(solve_dls(learnable, targets).solved.all())
    with pytest.raises(TypeError, match="jacobian"):
        solve_dls(object(), targets)


def test_the_planar_path_is_chosen_by_the_closed_form_protocol(generator):
    """A CoupledFinger and the same finger as a tree solve the same targets, each on its own path: the finger's
    targets (..., 2) on the planar one, the tree's (..., 1, 3) on the whole-hand one."""
    finger = CoupledFinger(INDEX)
    tree = finger.to_tree()
    assert isinstance(finger, PlanarClosedForm) and not isinstance(tree, PlanarClosedForm)
    assert has_closed_forms(finger) and not has_closed_forms(tree)
    theta = branch_theta(finger, generator, 40)
    planar = solve_dls(finger, finger(theta))
    whole = solve_dls(tree, tree(theta))
    assert planar.theta.shape == (40, 2) and whole.theta.shape == (40, 2)
    assert bool(planar.solved.all()) and bool(whole.solved.all())
    torch.testing.assert_close(finger(whole.theta), finger(theta), rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="weights apply to whole-hand models"):
        solve_dls(finger, finger(theta), weights=torch.ones(1, dtype=torch.float64))


@pytest.mark.skipif(not (MODELS / "index.urdf").exists(), reason="needs models/index.urdf")
def test_urdf_finger(generator):
    load_urdf = pytest.importorskip("fingerik_torch.urdf").load_urdf
    finger = load_urdf(MODELS / "index.urdf")
    theta = branch_theta(CoupledFinger(INDEX), generator, 50)
    targets = fingertip(theta, *geometry(INDEX))
    result = solve_dls(finger, targets)
    assert bool(result.solved.all())
    assert tip_error(INDEX, result.theta, targets).max() <= 1e-9


@cuda
@pytest.mark.cuda
def test_cuda(generator):
    finger = CoupledFinger(INDEX).to("cuda")
    theta = branch_theta(CoupledFinger(INDEX), generator, 1000)
    targets = fingertip(theta, *geometry(INDEX))
    result = solve_dls(finger, targets.to("cuda"))
    assert result.theta.device.type == "cuda" and bool(result.solved.all())
    assert tip_error(INDEX, result.theta.cpu(), targets).max() <= 1e-9


def test_few_targets_on_floats_match_the_batched_loop(generator):
    """A few targets run on floats (the latency path, float64 arithmetic); the same targets in a batch beyond
    ``FEW_FINGERS_MAX`` take the batched loop (in the targets' dtype): the same statuses, with limits, unreachable
    and bad rows, and the same joints to rounding; in float32 each path's fingertip lies within the tolerance of the
    target, so their joints agree to 2 tolerance / sigma_min(J), loose near a singular posture."""
    limited = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-0.5, 1.2), (0.1, 1.4)))
    for spec in (INDEX, limited):
        finger = CoupledFinger(spec)
        targets = torch.cat(
            (
                finger(branch_theta(CoupledFinger(INDEX), generator, 4)),
                torch.tensor([[0.3, 0.0], [0.0, 0.002], [math.nan, 0.0], [0.0, 0.09]], dtype=torch.float64),
            )
        )
        for dtype, atol in ((torch.float64, 1e-9), (torch.float32, 1e-5)):
            few = solve_dls(finger, targets.to(dtype))  # 8 targets
            batched = solve_dls(finger, targets.repeat(FEW_FINGERS_MAX // 8 + 1, 1).to(dtype))
            assert few.status.tolist() == batched.status[:8].tolist()
            solved = few.solved  # the nearest point of an unreachable target is singular: theta is loose there
            if dtype == torch.float32:
                tolerance = 1e-6  # result.default_tolerance of float32 at these lengths
                assert bool((few.error[solved] <= tolerance).all() and (batched.error[:8][solved] <= tolerance).all())
                sigma = torch.linalg.svdvals(finger.jacobian(few.theta[solved].double()))[..., -1]
                loose = atol + 2.0 * tolerance / sigma
                gap = (few.theta[solved] - batched.theta[:8][solved]).double().abs().amax(-1)
                assert bool((gap <= loose).all()), (gap, loose)
            else:
                torch.testing.assert_close(few.theta[solved], batched.theta[:8][solved], rtol=0, atol=atol)
            measured = torch.ones_like(solved)
            if dtype == torch.float32:  # the solved ones above; the others where both stopped at a minimum
                capped = torch.maximum(few.iterations, batched.iterations[:8]) >= DLSSettings().max_iterations
                measured = ~solved & ~capped
            torch.testing.assert_close(few.error[measured], batched.error[:8][measured], rtol=1e-4, atol=atol * 1e-2)
            if dtype == torch.float64:  # unreachable targets may stop an iteration apart
                assert few.iterations[few.solved].tolist() == batched.iterations[:8][few.solved].tolist()


def test_nan_initial_guess_gets_the_default_guess(generator):
    """Not the stretched, singular pose (0, 0): rows with a non-finite start use default_initial."""
    finger = CoupledFinger(INDEX)
    targets = finger(branch_theta(finger, generator, 200))
    nan = torch.full_like(targets, math.nan)
    result = solve_dls(finger, targets, initial=nan)
    assert bool(result.solved.all()), result
    assert torch.equal(result.theta, solve_dls(finger, targets).theta)
    mixed = branch_theta(finger, generator, 200)
    mixed[::2, 1] = math.nan
    start = solve_dls(finger, targets, initial=mixed, max_iterations=0).theta
    torch.testing.assert_close(start[::2], default_initial(finger, targets[::2]), rtol=0, atol=0)
    torch.testing.assert_close(start[1::2], mixed[1::2], rtol=0, atol=0)


def test_restarts_recover_targets_a_start_misses(generator):
    """From random starts on the solution branch some targets stall; new starts are drawn inside the limits."""
    finger = CoupledFinger(INDEX)
    targets = finger(branch_theta(finger, generator, 200))
    start = branch_theta(finger, generator, 200)
    single = solve_dls(finger, targets, initial=start, restarts=1)
    several = solve_dls(finger, targets, initial=start, restarts=4)
    assert single.counts()["SOLVED"] < several.counts()["SOLVED"] == 200
    assert torch.equal(several.theta[single.solved], single.theta[single.solved])
    assert bool((several.iterations[~single.solved] > single.iterations[~single.solved]).all())
    with pytest.raises(ValueError, match="restarts"):
        solve_dls(finger, targets, restarts=0)


def test_status_names_in_the_result():
    finger = CoupledFinger(INDEX)
    result = solve_dls(finger, torch.tensor([[0.05, 0.05], [0.3, 0.0], [math.nan, 0.0]], dtype=torch.float64))
    assert result.status_names().tolist() == ["SOLVED", "UNREACHABLE", "INVALID"]
    assert "status=[SOLVED, UNREACHABLE, INVALID]" in repr(result) and "UNREACHABLE=1" in repr(result)
    assert result.counts() == {"SOLVED": 1, "UNREACHABLE": 1, "INVALID": 1, "NOT_CONVERGED": 0, "LOCAL_MINIMUM": 0}
    assert f"{Status.UNREACHABLE}" == str(Status.UNREACHABLE) == "UNREACHABLE"
    assert "metres" in Status.UNREACHABLE.explanation


@pytest.mark.parametrize("count", [1, 200], ids=["floats", "batched"])
def test_a_joint_held_at_its_limit_lets_the_other_converge(count):
    """A target just beyond the reach left by theta2 >= 0.3: the nearest posture rests theta2 on its limit, and
    theta1 converges to the target's ray (the active set), well inside the iteration budget."""
    finger = CoupledFinger(FingerSpec("bounded", INDEX.lengths, INDEX.coupling, limits=((-3, 3), (0.3, 3.0))))
    tip = finger(torch.tensor([0.2, 0.3], dtype=torch.float64))
    targets = (tip * (1 + 1e-5 / tip.norm())).expand(count, 2)
    result = solve_dls(finger, targets, max_iterations=500)
    assert (result.status == Status.UNREACHABLE).all() and (result.iterations < 250).all()
    assert torch.allclose(result.theta, torch.tensor([0.2, 0.3], dtype=torch.float64), rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "spec", [INDEX, FingerSpec("limited", INDEX.lengths, INDEX.coupling, ((-0.5, 1.2), (0.1, 1.4)))], ids=str
)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_few_samples_solved_together_as_one_at_a_time(spec, dtype, generator):
    """The few-target path solves several samples' fingers as the units of one float problem: each sample gets the
    joints, iterations and status it gets alone (units share no residual), bad and unreachable rows included; the
    full joints are the finger's ``joints`` of theta, which lies on the targets' dtype's grid inside the limits."""
    for finger in (CoupledFinger(spec), PlanarHand((spec, LITTLE))):
        box = torch.tensor([[-0.4, 0.2]], dtype=torch.float64), torch.tensor([[1.5, 1.1]], dtype=torch.float64)
        theta = box[0] + torch.rand(6, *finger.event_shape, generator=generator, dtype=torch.float64) * box[1]
        with torch.no_grad():  # inside the limits of both specs
            targets = finger(theta)
        targets[0] *= 3.0  # out of reach
        targets[1] = math.nan
        targets = targets.to(dtype)
        together = solve_dls(finger, targets, restarts=1)
        alone = [solve_dls(finger, targets[row : row + 1], restarts=1) for row in range(6)]
        for name in ("theta", "joints", "iterations", "status", "error"):
            assert torch.equal(getattr(together, name), torch.cat([getattr(one, name) for one in alone])), name
        assert torch.equal(together.joints, finger.joints(together.theta))
        assert bool((together.status[2:] == Status.SOLVED).all()) and bool((together.status[1] == Status.INVALID).all())
        assert together.theta.dtype == dtype and bool(together.theta.isfinite().all())
        lower, upper = finger.limits.reshape(*finger.event_shape, 2).to(dtype).unbind(-1)
        assert bool(((together.theta >= lower) & (together.theta <= upper)).all())


def test_a_hands_fingers_report_their_own_iterations(generator):
    """Each finger of a hand is a unit of its own: on both paths (a few targets on floats, a batch beyond
    ``FEW_FINGERS_MAX`` on torch) it reports the iterations it stepped, which are those of its finger solved alone
    (same tolerance), not its sample's largest."""
    specs = (INDEX, LITTLE)
    hand = PlanarHand(specs)
    box = torch.tensor([-0.4, 0.2], dtype=torch.float64), torch.tensor([1.5, 1.1], dtype=torch.float64)
    theta = box[0] + torch.rand(8, 2, 2, generator=generator, dtype=torch.float64) * box[1]
    with torch.no_grad():
        targets = hand(theta)
    tolerance = 1e-9
    few = solve_dls(hand, targets, tolerance=tolerance, restarts=1)
    alone = torch.stack(
        [solve_dls(CoupledFinger(spec), targets[:, place], tolerance=tolerance, restarts=1).iterations
         for place, spec in enumerate(specs)],
        -1,
    )  # fmt: skip
    assert bool(few.solved.all())
    assert torch.equal(few.iterations, alone)
    assert bool((few.iterations[:, 0] != few.iterations[:, 1]).any())  # not one count per sample
    copies = FEW_FINGERS_MAX // 2 + 1
    batched = solve_dls(hand, targets.repeat(copies, 1, 1), tolerance=tolerance, restarts=1)
    assert batched.status.tolist() == few.status.repeat(copies, 1).tolist()
    assert batched.iterations.tolist() == few.iterations.repeat(copies, 1).tolist()


def test_reachability_follows_the_fingers_values():
    """``is_reachable`` (solve_dls's UNREACHABLE) keeps the workspace's reach per values of the geometry and limits:
    a change in place (limits narrowed, the lengths scaled) is seen at the next call, as by ``reach``."""
    finger = CoupledFinger(INDEX).double()
    r_max = float(finger.reach[1])
    target = torch.tensor([[0.97 * r_max, 0.0]], dtype=torch.float64)
    assert bool(finger.is_reachable(target).all())
    bent = torch.tensor([0.8, 1.2], dtype=torch.float64)  # theta2 bent: the stretched tip is out of reach
    finger.limits[1] = bent
    assert not bool(finger.is_reachable(target).any())
    assert solve_dls(finger, target, restarts=1).status.tolist() == [Status.UNREACHABLE]
    finger.limits[1] = torch.tensor([0.0, math.pi / 2], dtype=torch.float64)
    assert bool(finger.is_reachable(target).all())
    for lengths in finger.link_lengths.buffers():
        lengths.mul_(0.5)
    assert math.isclose(float(finger.reach[1]), 0.5 * r_max, rel_tol=1e-12)
    assert not bool(finger.is_reachable(target).any()) and bool(finger.is_reachable(0.5 * target).all())
