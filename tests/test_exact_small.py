"""solve_exact's latency path (at most 8 targets, on Python floats) against its batched solver, side by side."""

import copy
import math

import pytest
import torch

from fingerik_torch import INDEX, LITTLE, CoupledFinger, FingerSpec, PlanarHand, Status
from fingerik_torch.kinematics import jacobian_determinant
from fingerik_torch.solve import exact
from fingerik_torch.solve.exact import ExactSettings, _solve_batch, solve_exact
from fingerik_torch.solve.scalar import SCALAR_MAX_TARGETS

from conftest import cuda

pytestmark = pytest.mark.usefixtures("one_thread")

FLAT = FingerSpec("flat", (0.0532, 0.0540, 0.0206), 1.584)  # abs(g) nearly flat inside: the safeguarded iteration
LIMITED = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-0.5, 1.0), (0.1, 1.4)))
UNCOUPLED = FingerSpec("uncoupled", (0.03, 0.03, 0.03), 0.0)  # det J does not vanish before theta2* = pi
FIELDS = ("theta", "joints", "error", "iterations", "status")


def mixed_targets(finger, generator, count=300):
    """Random points of a box around the annulus (reachable and unreachable), the singular circles exactly
    and a rounding error inside and outside them, the origin, and non-finite rows."""
    r_min, r_max = (float(r) for r in CoupledFinger(finger.to_spec()).reach)
    box = (torch.rand(count, 2, generator=generator, dtype=torch.float64) * 2 - 1) * 1.2 * r_max
    radii = torch.tensor([r_min, r_max, r_min * (1 - 1e-15), r_max * (1 + 1e-15), r_min + 1e-12, r_max - 1e-12])
    angles = torch.rand(radii.shape, generator=generator, dtype=torch.float64) * 2 * math.pi
    circles = torch.stack((radii * angles.cos(), radii * angles.sin()), dim=-1).to(torch.float64)
    inf, nan = math.inf, math.nan
    special = torch.tensor([[0.0, 0.0], [nan, 0.05], [0.05, inf], [-inf, nan], [r_max, 0.0], [0.0, -r_min]])
    return torch.cat((box, circles, special.to(torch.float64)))


def one_at_a_time(finger, targets, **options):
    """``solve_exact`` called once per target ``(2,)`` (the latency path), fields stacked."""
    results = [solve_exact(finger, target, **options) for target in targets]
    return {name: torch.stack([getattr(result, name) for result in results]) for name in FIELDS}


def well_conditioned(finger, targets, theta, status=None):
    """Finite targets 1e-3 inside the annulus whose solution has abs(det J) > 1e-2 L^2 (L = l1 + l2 + l3);
    with ``status``, not the UNREACHABLE targets of a finger with joint limits (their nearest point is a
    minimum of the distance, which pins theta only to about sqrt(eps))."""
    lengths, coupling = (value.detach() for value in (finger.lengths, finger.coupling))
    r_min, r_max = (value.detach() for value in finger.reach)
    radius = torch.linalg.vector_norm(targets.double(), dim=-1)
    inside = (radius > r_min * (1 + 1e-3)) & (radius < r_max * (1 - 1e-3))
    determinant = jacobian_determinant(theta[..., 1].double(), lengths, coupling)
    regular = inside & (determinant.abs() > 1e-2 * lengths.sum(-1) ** 2)
    if status is not None:
        limited = finger.limits.isfinite().flatten(-2).any(-1)
        regular &= ~(limited & (status == Status.UNREACHABLE))
    return regular


def assert_same(finger, targets, small, batched):
    """The same statuses, errors to rounding, and theta and joints to rounding where theta is well conditioned.

    The two paths differ by the rounding of sin and cos (the math library's against torch's). Where det J is
    small (the singular circles r_min and r_max, the flat stretch of abs(g)) a fingertip within rounding pins
    theta2 only to about sqrt(eps), and theta1 with it; and the test that settles a target after its first
    Newton step compares abs(g)^2 with abs(p)^2 at 8 ulps, so an ulp may send a target on for a few more
    iterations (either way its fingertip is within rounding).
    """
    dtype = targets.dtype
    tiny = 1e-13 if dtype == torch.float64 else 1e-6
    assert small["status"].tolist() == batched["status"].tolist()
    torch.testing.assert_close(small["error"], batched["error"], rtol=1e-6, atol=1e-15 if tiny < 1e-12 else 1e-7)
    regular = well_conditioned(finger, targets, batched["theta"], batched["status"])
    count = int(regular.sum())
    assert int((small["iterations"] != batched["iterations"])[regular].sum()) <= max(1, count // 100)
    for name in ("theta", "joints"):
        assert small[name].dtype == batched[name].dtype == small["error"].dtype == dtype
        torch.testing.assert_close(small[name][regular], batched[name][regular], rtol=0, atol=tiny)
        torch.testing.assert_close(small[name][~regular], batched[name][~regular], rtol=0, atol=max(tiny, 1e-7))


def fields_of(result):
    return {name: getattr(result, name) for name in FIELDS}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
@pytest.mark.parametrize("spec", [INDEX, LITTLE, FLAT, LIMITED, UNCOUPLED], ids=lambda spec: spec.name)
def test_one_target_equals_the_batched_solver(spec, dtype, generator):
    finger = CoupledFinger(spec)
    targets = mixed_targets(finger, generator).to(dtype)
    small = one_at_a_time(finger, targets)
    batched = fields_of(_solve_batch(finger, targets, ExactSettings()))
    assert_same(finger, targets, small, batched)
    assert int(well_conditioned(finger, targets, batched["theta"]).sum()) >= 0.25 * len(targets)
    counts = torch.bincount(small["status"].long(), minlength=len(Status))
    assert counts[Status.SOLVED] > 0 and counts[Status.UNREACHABLE] > 0 and counts[Status.INVALID] == 3
    if spec is FLAT:  # some targets need the safeguarded iteration
        assert int(small["iterations"].max()) > 1


@pytest.mark.parametrize("max_iterations", [0, 1, 2])
def test_few_iterations_give_the_batched_statuses(max_iterations, generator):
    """The table guess alone leaves targets of the flat finger NOT_CONVERGED, as in the batched solver."""
    finger = CoupledFinger(FLAT)
    targets = mixed_targets(finger, generator, count=100)
    small = one_at_a_time(finger, targets, max_iterations=max_iterations)
    batched = fields_of(_solve_batch(finger, targets, ExactSettings(max_iterations=max_iterations)))
    assert_same(finger, targets, small, batched)
    assert int(small["iterations"].max()) == min(max_iterations, 2)
    assert (int((small["status"] == Status.NOT_CONVERGED).sum()) > 0) == (max_iterations == 0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
def test_hand_poses_equal_the_batched_solver(dtype, generator):
    """Two poses of a hand of four fingers (8 targets), one with a limited finger: each finger its own geometry."""
    hand = PlanarHand((INDEX, FLAT, LIMITED, LITTLE))
    targets = torch.stack([mixed_targets(hand.finger(index), generator, 40) for index in range(4)], dim=1).to(dtype)
    pairs = targets.unflatten(0, (-1, 2))  # (23, 2, 4, 2): 8 targets per call
    small = [fields_of(solve_exact(hand, pair)) for pair in pairs]
    small = {name: torch.cat([result[name] for result in small]) for name in FIELDS}
    batched = fields_of(_solve_batch(hand, targets, ExactSettings()))
    assert_same(hand, targets, small, batched)


@pytest.mark.parametrize("shape", [(), (1,), (7,), (2, 4)], ids=str)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
def test_result_fields_as_the_batched_solver_gives_them(shape, dtype, generator):
    """Shapes, dtypes, devices and contiguity of every field; a float32 finger serves both dtypes."""
    for finger in (CoupledFinger(INDEX), CoupledFinger(INDEX, dtype=torch.float32)):
        targets = mixed_targets(finger, generator, count=8)[: math.prod(shape)].reshape(*shape, 2).to(dtype)
        small = solve_exact(finger, targets)
        batched = _solve_batch(finger, targets, ExactSettings())
        for name in FIELDS:
            value, reference = getattr(small, name), getattr(batched, name)
            assert (value.shape, value.dtype, value.device) == (reference.shape, reference.dtype, reference.device)
            assert value.is_contiguous() and not value.requires_grad
        assert_same(finger, targets, fields_of(small), fields_of(batched))
        assert small.tip_error is None


def test_at_most_eight_targets_take_the_latency_path(monkeypatch, generator):
    """Nine targets (or an empty batch) go to the batched solver; eight do not."""
    finger = CoupledFinger(INDEX)
    calls = []
    monkeypatch.setattr(exact, "_solve_batch", lambda *args: calls.append(args) or _solve_batch(*args))
    targets = mixed_targets(finger, generator, count=SCALAR_MAX_TARGETS)[:SCALAR_MAX_TARGETS]
    solve_exact(finger, targets)
    solve_exact(PlanarHand(), targets.view(2, 4, 2))
    assert not calls
    for batch in (torch.cat((targets, targets[:1])), targets[:0]):
        solve_exact(finger, batch)
    assert [args[1].shape for args in calls] == [(9, 2), (0, 2)]


@pytest.mark.parametrize("learnable", [False, True], ids=["fixed", "learnable"])
def test_gradient_equals_the_batched_solvers(learnable, generator):
    """The implicit gradient is attached as for a batch: same gradient of targets and geometry."""
    finger = CoupledFinger(INDEX, learnable=learnable)
    solvable = finger(torch.tensor([[0.3, 0.8], [-0.2, 1.1]], dtype=torch.float64)).detach()
    targets = torch.cat((solvable, mixed_targets(finger, generator, 5)))
    gradients = []
    for batch in (targets[:SCALAR_MAX_TARGETS], targets):  # 8 targets on floats, 11 batched
        points = batch.clone().requires_grad_()
        result = solve_exact(finger, points)
        assert result.theta.requires_grad and result.joints.requires_grad
        inputs = (points, *finger.parameters())
        theta, joints = result.theta[:SCALAR_MAX_TARGETS], result.joints[:SCALAR_MAX_TARGETS]
        loss = (theta * torch.tensor([1.0, -2.0], dtype=torch.float64)).sum() + joints[..., 2].sum()
        grad_points, *grad_geometry = torch.autograd.grad(loss, inputs)
        gradients.append([grad_points[:SCALAR_MAX_TARGETS], *grad_geometry])
    small, batched = gradients
    assert len(small) == (3 if learnable else 1)
    assert bool(small[0].abs().sum() > 0)
    for value, reference in zip(small, batched, strict=True):
        torch.testing.assert_close(value, reference, rtol=1e-6, atol=1e-9)


@cuda
def test_cuda_gives_the_cpu_result(generator):
    """On CUDA too (the table is built there, so theta may differ by rounding)."""
    targets = mixed_targets(CoupledFinger(INDEX), generator, count=8)[:SCALAR_MAX_TARGETS]
    for model, batch in ((CoupledFinger(INDEX), targets), (PlanarHand(), targets.view(2, 4, 2))):
        on_cpu = fields_of(solve_exact(model, batch))
        on_cuda = fields_of(solve_exact(copy.deepcopy(model).to("cuda"), batch.to("cuda")))
        assert {value.device.type for value in on_cuda.values()} == {"cuda"}
        assert_same(model, batch, {name: value.cpu() for name, value in on_cuda.items()}, on_cpu)
