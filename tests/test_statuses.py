"""Whole-hand statuses say what is proven: UNREACHABLE beyond a chain's reach, LOCAL_MINIMUM for a trapped target,
SOLVED by default for reachable ones, the same statuses under any weight scale."""

import itertools
import math

import numpy as np
import pytest
import torch

from fingerik_torch import Status, load_hand, solve_dls
from fingerik_torch.solve.lm import status_codes
from fingerik_torch.solve.structure import random_inside, reach_bounds
from fingerik_torch.tree import KinematicTree
from fingerik_torch.urdf import parse_urdf

F64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")

# a planar 3-joint finger folding in one plane, whose limits trap Levenberg-Marquardt: the first joint can only
# turn one way, so a target behind the finger's start is reached only by curling the others the long way round
TRAPPING = """<robot name="trapping">
  <link name="palm"/><link name="a"/><link name="b"/><link name="c"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="palm"/><child link="a"/><axis xyz="0 0 1"/>
    <limit lower="0.0" upper="1.0" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/><origin xyz="0.05 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.6" upper="2.6" effort="1" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="b"/><child link="c"/><origin xyz="0.04 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.6" upper="2.6" effort="1" velocity="1"/></joint>
  <joint name="t" type="fixed"><parent link="c"/><child link="tip"/><origin xyz="0.03 0 0"/></joint>
</robot>"""


@pytest.fixture(scope="module")
def trapping(tmp_path_factory):
    path = tmp_path_factory.mktemp("hands") / "trapping.urdf"
    path.write_text(TRAPPING)
    return load_hand(path)


def inside(model, count, seed):
    lower, upper = model.limits.unbind(-1)
    return random_inside(lower, upper, (count,), torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", ["hand16", "coupled_hand", "leap_like", "shadow_like", "inspire_like"])
def test_reach_bound_holds_and_beyond_it_is_unreachable(name):
    model = load_hand(name)
    centers, reach = reach_bounds(model)
    q = inside(model, 2000, seed=0)
    distance = (model(q) - centers).norm(dim=-1)
    assert bool((distance <= reach * (1 + 1e-12)).all())  # the bound is proven: no sample exceeds it
    assert float((distance.amax(0) / reach).min()) > 0.7  # and not loose
    targets = model(q[:8]).clone()
    direction = torch.randn(8, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    targets[:, 0] = centers[0] + (reach[0] + 1e-3) * direction  # 1 mm beyond the first tip's reach
    result = solve_dls(model, targets)
    assert result.status.tolist() == [Status.UNREACHABLE] * 8
    assert bool((result.tip_error[:, 0] >= 1e-3 - 1e-12).all())


def test_a_trapped_reachable_target_is_never_unreachable(trapping):
    """From the lower limits the trapping finger stalls on targets it can reach: LOCAL_MINIMUM, and restarts
    inside the limits solve them."""
    targets = trapping(inside(trapping, 200, seed=2))
    start = trapping.limits[:, 0].expand(200, -1).clone()
    single = solve_dls(trapping, targets, initial=start, restarts=1)
    assert int((single.status == Status.UNREACHABLE).sum()) == 0
    assert int((single.status == Status.LOCAL_MINIMUM).sum()) > 0  # the trap is real
    assert solve_dls(trapping, targets, initial=start).counts()["SOLVED"] == 200  # the default restarts
    assert "not proven unreachable" in Status.LOCAL_MINIMUM.explanation
    assert "proven" in Status.UNREACHABLE.explanation
    with pytest.raises(ValueError, match=r"LOCAL_MINIMUM .*: the solver stopped at a least-squares minimum"):
        solve_dls(trapping, targets, initial=start, restarts=1, strict=True)


def test_cold_starts_are_solved_by_default():
    """FK of random joints inside the limits of a 16-joint LEAP-like hand: every one SOLVED with the defaults."""
    model = load_hand("leap_like")
    q = inside(model, 200, seed=3)
    result = solve_dls(model, model(q))
    assert result.counts()["SOLVED"] == 200, result
    assert float((model(result.theta) - model(q)).norm(dim=-1).max()) <= 1e-6


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_weights_scale_the_residuals_only(dtype):
    """The same statuses under a uniform weight of any scale, and with one tip weighted up to the documented
    range (float64 1e-12..1e12, float32 1e-6..1e6) on a hand whose ring_spread drives three fingers."""
    model = load_hand("svh_like")
    targets = model(inside(model, 30, seed=4)).to(dtype)
    tips = len(model.tip_names)
    plain = solve_dls(model, targets)
    assert bool(plain.solved.all())
    widest = 1e12 if dtype == torch.float64 else 1e6
    for scale in (1e-30, 1e-12, 1e12, 1e30) if dtype == torch.float64 else (1e-30, 1e-10, 1e10, 1e30):
        uniform = solve_dls(model, targets, weights=torch.full((tips,), scale, dtype=dtype))
        assert torch.equal(uniform.status, plain.status) and torch.equal(uniform.theta, plain.theta)
    for weight in (1 / widest, widest):
        one = torch.ones(tips, dtype=dtype)
        one[-1] = weight
        assert bool(solve_dls(model, targets, weights=one).solved.all())


def test_restarts_stop_early_on_unreachable_targets():
    model = load_hand("hand16")
    far = model(inside(model, 2, seed=5)) + 1.0
    result = solve_dls(model, far, restarts=200)
    assert result.status.tolist() == [Status.UNREACHABLE] * 2
    assert int(result.iterations.max()) <= 100  # proven unreachable: never restarted


def test_a_model_without_moving_joints_is_solved_trivially(tmp_path):
    path = tmp_path / "fixed.urdf"
    path.write_text(
        '<robot name="fixed"><link name="base"/><link name="tip"/><joint name="j" type="fixed">'
        '<parent link="base"/><child link="tip"/><origin xyz="0.1 0 0"/></joint></robot>'
    )
    model = load_hand(path)
    at = model(torch.zeros(3, 0, dtype=F64))
    result = solve_dls(model, torch.cat((at, at + 0.01)))
    assert result.status.tolist() == [Status.SOLVED] * 3 + [Status.UNREACHABLE] * 3
    assert result.theta.shape == (6, 0)
    torch.testing.assert_close(result.error[3:], torch.full((3,), 0.01 * math.sqrt(3), dtype=F64))


def test_float32_results_stay_inside_the_float64_limits():
    model = load_hand("leap_like")
    q = inside(model, 100, seed=6)
    lower, upper = model.limits.unbind(-1)
    q = torch.where(torch.arange(100)[:, None] % 2 == 0, lower, upper)  # every joint at a limit
    result = solve_dls(model, model(q).float())
    theta = result.theta.double()
    assert bool(((theta >= lower) & (theta <= upper)).all())


def test_float32_targets_on_a_large_finger_are_solved():
    """The default tolerance follows the model's size: a 10 m finger in float32 rounds to micrometres."""
    robot = parse_urdf(
        TRAPPING.replace('xyz="0.05 0 0"', 'xyz="5 0 0"')
        .replace('xyz="0.04 0 0"', 'xyz="4 0 0"')
        .replace('xyz="0.03 0 0"', 'xyz="3 0 0"')
    )
    model = KinematicTree(robot)
    q = torch.tensor([[0.5, 0.3, -0.4], [0.2, 1.0, 0.8]], dtype=F64)
    result = solve_dls(model, model(q).float(), initial=q.float())
    assert bool(result.solved.all()), result


def test_huge_targets_get_an_answer():
    model = load_hand("hand16")
    targets = torch.full((2, 4, 3), 1e150, dtype=F64)
    targets[1] = -1e200
    result = solve_dls(model, targets)
    assert result.status.tolist() == [Status.UNREACHABLE] * 2
    assert bool(result.error.isfinite().all()) and float(result.error.min()) > 1e149
    assert not bool(result.theta.isnan().any())


class _Recording:
    """A whole-hand model that records torch's thread count whenever it is evaluated."""

    def __init__(self, model):
        self.model, self.seen = model, set()
        self.dof, self.tip_names, self.joint_names = model.dof, model.tip_names, model.joint_names

    @property
    def limits(self):
        return self.model.limits

    def __call__(self, q):
        self.seen.add(torch.get_num_threads())
        return self.model(q)

    def jacobian(self, q):
        return self.model.jacobian(q)

    def joints(self, q):
        return self.model.joints(q)


def test_a_call_runs_on_one_thread_and_restores_the_callers_setting():
    recording = _Recording(load_hand("hand16"))
    targets = recording.model(inside(recording.model, 4, seed=7))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert bool(solve_dls(recording, targets).solved.all())
        assert recording.seen == {1} and torch.get_num_threads() == 2
        with pytest.raises(TypeError, match=r"targets must be a torch\.Tensor"):
            solve_dls(recording, targets.tolist())
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(
    "lengths, coupling",
    [((0.05, 0.03, 0.02), 2.0), ((0.02, 0.05, 0.04), 0.3), ((0.03, 0.03, 0.06), 1.5), ((0.04, 0.01, 0.05), 0.0)],
)
@pytest.mark.parametrize("count", [3, 400], ids=["floats", "batched"])
def test_planar_fk_inside_random_limits_is_never_unreachable(lengths, coupling, count):
    """UNREACHABLE of the paper's fingers is the workspace inside the joint limits: a fingertip the finger reaches
    inside its limits (odd geometries, theta2 up to 3 on lambda = 2) is never called unreachable."""
    from fingerik_torch import CoupledFinger, FingerSpec

    generator = torch.Generator().manual_seed(int(100 * coupling) + count)
    for _ in range(3):
        ends = torch.sort(torch.rand(2, 2, generator=generator, dtype=F64), dim=-1).values
        limits = ((-2.0 + 3.0 * ends[0, 0], -2.0 + 3.0 * ends[0, 1]), (3.1 * ends[1, 0], 3.1 * ends[1, 1]))
        finger = CoupledFinger(FingerSpec("odd", lengths, coupling, limits=limits))
        lower, upper = finger.limits[..., 0].to(F64), finger.limits[..., 1].to(F64)
        theta = lower + torch.rand(count, 2, generator=generator, dtype=F64) * (upper - lower)
        if count > 3:
            theta[0] = upper  # a corner: theta2 at its upper limit
        status = solve_dls(finger, finger(theta)).status
        assert not (status == Status.UNREACHABLE).any(), (limits, theta[status == Status.UNREACHABLE])
    finger = CoupledFinger(FingerSpec("lambda2", lengths, coupling))
    assert solve_dls(finger, finger(torch.tensor([[0.0, 3.0]] * count, dtype=F64))).status.ne(Status.UNREACHABLE).all()


def test_no_restart_is_spent_beside_a_target_just_off_the_workspace():
    """A target moved a micrometre off the reachable surface stalls at its least-squares minimum: LOCAL_MINIMUM
    from the first start, which no restart can lower, so the default restarts leave it as one start does."""
    hand = load_hand("coupled_hand")
    lower, upper = hand.limits.T
    uniform = torch.rand(4, hand.dof, generator=torch.Generator().manual_seed(1), dtype=F64)
    targets = hand(lower + (0.1 + 0.8 * uniform) * (upper - lower)) + 1e-6
    options = {"tolerance": 1e-13, "max_iterations": 200}
    once, default = solve_dls(hand, targets, restarts=1, **options), solve_dls(hand, targets, **options)
    assert (once.status == Status.LOCAL_MINIMUM).all() and (default.status == Status.LOCAL_MINIMUM).all()
    assert torch.equal(default.iterations, once.iterations) and torch.equal(default.theta, once.theta)
    assert (once.error < 1e-5).all()


def test_status_codes_on_arrays_are_those_on_tensors():
    """``lm.status_codes`` on NumPy flags (the few-target path) and on tensors (the batched layer): one precedence,
    every combination of the four flags, INVALID over SOLVED over UNREACHABLE over LOCAL_MINIMUM."""
    flags = np.array(list(itertools.product([False, True], repeat=4))).T  # (4, 16)
    arrays = status_codes(*flags)
    tensors = status_codes(*torch.from_numpy(flags))
    assert arrays.dtype == np.int8 and tensors.dtype == torch.int8
    assert arrays.tolist() == tensors.tolist()
    stalled, unreachable, solved, valid = flags
    assert (arrays[~valid] == Status.INVALID).all() and (arrays[valid & solved] == Status.SOLVED).all()
    assert (arrays[valid & ~solved & unreachable] == Status.UNREACHABLE).all()
    assert (arrays[valid & ~solved & ~unreachable & stalled] == Status.LOCAL_MINIMUM).all()
    assert (arrays[valid & ~solved & ~unreachable & ~stalled] == Status.NOT_CONVERGED).all()
