"""solve_exact: joints recovered, fingertip error against independent forward kinematics, statuses."""

import math

import pytest
import torch
from hypothesis import given, settings

import fingerik_torch
from fingerik_torch import INDEX, CoupledFinger, FingerSpec, PlanarHand, Status, workspace
from fingerik_torch.kinematics import fingertip, jacobian_determinant
from fingerik_torch.result import IKResult, default_tolerance
from fingerik_torch.solve.exact import ExactSettings, solve_exact

from conftest import BATCH_SHAPES, SPECS, cuda
from strategies import finger_specs

pytestmark = pytest.mark.usefixtures("one_thread")


# det J has a deep minimum inside (0, theta2*) (and no zero before pi): abs(g) is nearly flat there
FLAT = FingerSpec("flat", (0.0532, 0.0540, 0.0206), 1.584)
# geometries where theta2* is not the global minimum of abs(g), or the paper's theta2,max falls
# before theta2*, one whose det J never vanishes before pi, and the flat one
ODD_SPECS = [
    FingerSpec("rise-again", (0.060, 0.025, 0.012), 1.4),
    FingerSpec("early-max", (0.025, 0.025, 0.025), 0.25),
    FingerSpec("uncoupled", (0.03, 0.03, 0.03), 0.0),
    FLAT,
]


def geometry(spec):
    return torch.tensor(spec.lengths, dtype=torch.float64), torch.tensor(spec.coupling, dtype=torch.float64)


def tip_error(spec, theta, targets):
    """Fingertip error of theta from the eq. 2-3 kernel in float64, independent of the solver."""
    tips = fingertip(theta.to(torch.float64), *geometry(spec))
    return torch.linalg.vector_norm(tips - targets.to(torch.float64), dim=-1)


def annulus_targets(finger, generator, count=4000):
    """Targets over the whole reachable annulus, with radii within 1e-16..1e-9 m of r_min and r_max."""
    r_min, r_max = (float(r) for r in finger.reach)
    offsets = torch.logspace(-16, -9, 100, dtype=torch.float64)
    radii = torch.cat(
        (
            torch.linspace(r_min, r_max, count, dtype=torch.float64),
            r_min + offsets,
            r_max - offsets,
            torch.tensor([r_min, r_max], dtype=torch.float64),
        )
    )
    angles = (torch.rand(radii.shape, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
    return torch.stack((radii * angles.cos(), radii * angles.sin()), dim=-1)


def wrapped(angle):
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def test_public_names():
    assert fingerik_torch.solve_exact is solve_exact
    assert fingerik_torch.IKResult is IKResult


def test_recovers_joints(spec, generator):
    finger = CoupledFinger(spec)
    theta2_singular = float(finger.theta2_singular)
    theta = torch.stack(
        (
            (torch.rand(2000, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi,
            0.02 + torch.rand(2000, generator=generator, dtype=torch.float64) * (theta2_singular - 0.04),
        ),
        dim=-1,
    )
    result = solve_exact(finger, fingertip(theta, *geometry(spec)))
    assert bool(result.solved.all())
    assert wrapped(result.theta[:, 0] - theta[:, 0]).abs().max() <= 1e-9
    assert (result.theta[:, 1] - theta[:, 1]).abs().max() <= 1e-9
    assert (result.joints[:, 2] - spec.coupling * theta[:, 1]).abs().max() <= 1e-9
    assert bool(((result.theta[:, 0] > -math.pi) & (result.theta[:, 0] <= math.pi)).all())


def test_hand_recovers_joints(generator):
    hand = PlanarHand()
    theta2_singular = hand.theta2_singular  # (4,)
    theta = torch.stack(
        (
            (torch.rand(300, 4, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi,
            0.02 + torch.rand(300, 4, generator=generator, dtype=torch.float64) * (theta2_singular - 0.04),
        ),
        dim=-1,
    )
    targets = fingertip(theta, hand.lengths, hand.coupling)
    result = solve_exact(hand, targets)
    assert result.shape == (300, 4)
    assert bool(result.solved.all())
    assert wrapped(result.theta - theta).abs().max() <= 1e-9
    for index, spec in enumerate(hand.to_specs()):  # each finger solved as on its own
        alone = solve_exact(CoupledFinger(spec), targets[:, index])
        assert torch.allclose(alone.theta, result.theta[:, index], rtol=0, atol=1e-15)


@pytest.mark.parametrize("spec", SPECS + ODD_SPECS, ids=lambda spec: spec.name)
def test_fingertip_error_float64_whole_annulus(spec, generator):
    finger = CoupledFinger(spec)
    targets = annulus_targets(finger, generator)
    result = solve_exact(finger, targets)
    error = tip_error(spec, result.theta, targets)
    assert error.max() <= 1e-9
    assert bool(result.solved.all())
    assert (result.error - error).abs().max() <= 1e-15  # the reported error is the true one
    theta2_singular = float(finger.theta2_singular)
    # the solution branch [0, theta2*] where it reaches; beyond theta2*, up to pi, where abs(g) falls lower
    on_branch = torch.linalg.vector_norm(targets, dim=-1) >= workspace.reach(finger.lengths, finger.coupling)[0]
    theta2 = result.theta[:, 1]
    assert bool(((theta2 >= 0) & (theta2 <= theta2_singular))[on_branch].all())
    assert bool(((theta2 > theta2_singular) & (theta2 <= math.pi))[~on_branch].all())
    assert bool(on_branch.all()) == (spec.name != "rise-again")


@settings(max_examples=30, deadline=None)
@given(spec=finger_specs())
def test_fingertip_error_random_geometry(spec):
    finger = CoupledFinger(spec)
    targets = annulus_targets(finger, torch.Generator().manual_seed(0), count=500)
    result = solve_exact(finger, targets)
    assert tip_error(spec, result.theta, targets).max() <= 1e-9
    assert bool(result.solved.all())


def test_fingertip_error_float32(spec, generator):
    finger = CoupledFinger(spec)
    targets = annulus_targets(finger, generator).to(torch.float32)
    result = solve_exact(finger, targets)
    assert result.theta.dtype == torch.float32 and result.error.dtype == torch.float32
    error = tip_error(spec, result.theta, targets)
    assert error.max() <= 1e-5
    assert bool(result.solved.all())
    assert (result.error.double() - error).abs().max() <= 1e-7


def test_max_iterations(generator):
    finger = CoupledFinger(INDEX)
    targets = annulus_targets(finger, generator)
    guess = solve_exact(finger, targets, max_iterations=0)  # the table alone
    one_step = solve_exact(finger, targets, max_iterations=1)
    assert tip_error(INDEX, guess.theta, targets).max() <= 1e-9 and int(guess.iterations.max()) == 0
    assert tip_error(INDEX, one_step.theta, targets).max() <= 1e-15  # one Newton step reaches rounding
    assert int(one_step.iterations.max()) == 1
    assert torch.equal(solve_exact(finger, targets).theta, one_step.theta)  # nothing left to settle


def sweep(finger, generator, count=2001):
    """FK targets of theta2 over the whole of [0, theta2*] (both ends included), theta1 random."""
    theta2 = torch.linspace(0.0, float(finger.theta2_singular), count, dtype=torch.float64)
    theta1 = (torch.rand(count, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
    return finger(torch.stack((theta1, theta2), dim=-1))


def test_flat_stretch_of_abs_g_is_solved_to_rounding(generator):
    finger = CoupledFinger(FLAT)
    d_abs_g = jacobian_determinant(torch.linspace(0.1, 3.0, 300, dtype=torch.float64), *geometry(FLAT))
    assert float(d_abs_g.min()) < 1e-3 * float(d_abs_g.max())  # the geometry is of the hard kind
    targets = sweep(finger, generator)
    result = solve_exact(finger, targets)
    assert result.counts()["SOLVED"] == len(targets)
    assert tip_error(FLAT, result.theta, targets).max() <= 2e-15 * FLAT.reach_max
    assert int(result.iterations.max()) > 1  # the safeguarded iteration did the work
    assert bool(((result.theta[:, 1] >= 0) & (result.theta[:, 1] <= finger.theta2_singular)).all())


def test_hand_with_a_flat_finger_settles_each_finger_with_its_own_geometry(generator):
    hand = PlanarHand([FLAT, INDEX, FLAT])
    targets = torch.stack([sweep(CoupledFinger(spec), generator) for spec in hand.to_specs()], dim=1)  # (2001, 3, 2)
    result = solve_exact(hand, targets)
    assert bool(result.solved.all()) and int(result.iterations[:, 0].max()) > 1
    tips = fingertip(result.theta, hand.lengths, hand.coupling)
    assert torch.linalg.vector_norm(tips - targets, dim=-1).max() <= 2e-15 * FLAT.reach_max
    index = solve_exact(CoupledFinger(INDEX), targets[:, 1])  # the regular finger: as on its own
    assert torch.equal(index.iterations, result.iterations[:, 1])
    assert torch.allclose(index.theta, result.theta[:, 1], rtol=0, atol=1e-15)


def test_too_few_iterations_are_not_converged_not_unreachable(generator):
    finger = CoupledFinger(FLAT)
    targets = torch.cat((sweep(finger, generator), torch.tensor([[1.0, 0.0]], dtype=torch.float64)))
    result = solve_exact(finger, targets, max_iterations=2)
    counts = result.counts()
    assert counts["NOT_CONVERGED"] > 0 and counts["UNREACHABLE"] == 1  # only the target 1 m away
    assert int(result.status[-1]) == Status.UNREACHABLE
    not_converged = result.status == Status.NOT_CONVERGED
    assert bool((result.error[not_converged] > default_tolerance(torch.float64)).all())
    assert not bool(result.theta.isnan().any())


def test_tolerance_below_rounding_is_not_converged():
    finger = CoupledFinger(INDEX)
    targets = torch.tensor([[0.05, 0.05], [0.3, 0.0]], dtype=torch.float64)
    assert solve_exact(finger, targets, tolerance=1e-30).status.tolist() == [Status.NOT_CONVERGED, Status.UNREACHABLE]


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_batch_shapes(shape, generator):
    finger = CoupledFinger(INDEX)
    theta = torch.stack(
        (torch.rand(shape, generator=generator, dtype=torch.float64), 0.2 + torch.rand(shape, dtype=torch.float64)), -1
    )
    result = solve_exact(finger, finger(theta))
    assert result.theta.shape == (*shape, 2) and result.joints.shape == (*shape, 3)
    assert result.error.shape == shape and result.iterations.shape == shape and result.status.shape == shape
    assert result.status.dtype == torch.int8 and result.iterations.dtype == torch.int32
    assert torch.allclose(result.theta, theta, rtol=0, atol=1e-9)


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_hand_batch_shapes(shape):
    hand = PlanarHand()
    theta = torch.full((*shape, 4, 2), 0.7, dtype=torch.float64)
    result = solve_exact(hand, hand(theta))
    assert result.theta.shape == (*shape, 4, 2) and result.status.shape == (*shape, 4)
    assert torch.allclose(result.theta, theta, rtol=0, atol=1e-9)


def test_unreachable_and_invalid_targets():
    finger = CoupledFinger(INDEX)
    r_min, r_max = (float(r) for r in finger.reach)
    nan, inf = math.nan, math.inf
    targets = torch.tensor(
        [
            [0.3, 0.4],  # beyond r_max
            [0.0, -0.5 * r_min],  # inside r_min
            [0.0, 0.0],  # the origin
            [r_max + 1e-6, 0.0],  # just outside
            [nan, 0.05],
            [0.05, inf],
            [-inf, -inf],
            [0.05, 0.05],  # reachable
        ],
        dtype=torch.float64,
    )
    result = solve_exact(finger, targets)
    expected = [Status.UNREACHABLE] * 4 + [Status.INVALID] * 3 + [Status.SOLVED]
    assert result.status.tolist() == [int(s) for s in expected]
    for field in (result.theta, result.joints, result.error):
        assert not bool(field.isnan().any())
    assert bool((result.theta[4:7] == 0).all()) and bool(result.error[4:7].isinf().all())
    assert int(result.iterations[4:7].abs().sum()) == 0
    # the nearest reachable point along the same direction, +x for the origin
    nearest = torch.tensor(
        [[0.3 * r_max / 0.5, 0.4 * r_max / 0.5], [0.0, -r_min], [r_min, 0.0], [r_max, 0.0]], dtype=torch.float64
    )
    tips = fingertip(result.theta[:4], *geometry(INDEX))
    assert (tips - nearest).abs().max() <= 1e-12
    assert (result.error[:4] - torch.linalg.vector_norm(nearest - targets[:4], dim=-1)).abs().max() <= 1e-12


def test_tolerance_decides_boundary_status():
    finger = CoupledFinger(INDEX)
    r_max = float(finger.reach[1])
    targets = torch.tensor([[r_max * (1 + 1e-14), 0.0], [r_max + 1e-8, 0.0]], dtype=torch.float64)
    assert solve_exact(finger, targets).status.tolist() == [Status.SOLVED, Status.UNREACHABLE]
    assert solve_exact(finger, targets, tolerance=1e-7).status.tolist() == [Status.SOLVED, Status.SOLVED]


def test_strict_raises_with_count_and_indices():
    finger = CoupledFinger(INDEX)
    targets = torch.full((4, 3, 2), 0.05, dtype=torch.float64)
    targets[1, 2] = 1.0
    targets[3, 0, 1] = math.nan
    targets[3, 1] = 0.0
    with pytest.raises(ValueError, match=r"3 of 12 targets.*UNREACHABLE 2.*INVALID 1.*\(1, 2\), \(3, 0\), \(3, 1\)"):
        solve_exact(finger, targets, strict=True)
    assert bool(solve_exact(finger, targets[:1], strict=True).solved.all())


@pytest.mark.parametrize("finger", [CoupledFinger(INDEX), PlanarHand()], ids=["finger", "hand"])
def test_chunks_give_the_same_answer(finger, generator):
    shape = (97, *finger.event_shape)
    targets = (torch.rand(shape, generator=generator, dtype=torch.float64) * 2 - 1) * 0.1
    targets[5] = math.nan
    whole = solve_exact(finger, targets)
    # equal up to rounding: vectorized and scalar tails of the elementwise kernels may differ by an ulp
    for chunk_size in (1, 7, 64):
        chunked = solve_exact(finger, targets, chunk_size=chunk_size)
        assert torch.equal(chunked.status, whole.status) and torch.equal(chunked.iterations, whole.iterations)
        assert torch.allclose(chunked.theta, whole.theta, rtol=0, atol=1e-14)
        assert torch.allclose(chunked.error, whole.error, rtol=0, atol=1e-15)
    pieces = [solve_exact(finger, targets[start : start + 10]).theta for start in range(0, 97, 10)]
    assert torch.allclose(torch.cat(pieces), whole.theta, rtol=0, atol=1e-14)


def test_chunk_workers_match_serial(generator):
    finger = PlanarHand()
    targets = (torch.rand(3000, 4, 2, generator=generator, dtype=torch.float64) * 2 - 1) * 0.1
    serial = solve_exact(finger, targets, chunk_size=1000)  # one thread (the module fixture)
    torch.set_num_threads(2)  # chunks go to two single-threaded workers
    try:
        parallel = solve_exact(finger, targets, chunk_size=1000)
        assert torch.get_num_threads() == 2  # the caller's setting is left alone
    finally:
        torch.set_num_threads(1)
    assert torch.equal(parallel.status, serial.status)
    assert torch.allclose(parallel.theta, serial.theta, rtol=0, atol=1e-14)


def test_joint_limits_are_enforced():
    spec = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-0.5, 1.0), (0.0, 1.5)))
    finger = CoupledFinger(spec)
    theta = torch.tensor([[0.2, 0.6], [1.5, 0.6], [0.2, 2.0]], dtype=torch.float64)
    result = solve_exact(finger, finger(theta))
    assert result.status.tolist() == [Status.SOLVED, Status.UNREACHABLE, Status.UNREACHABLE]
    assert torch.allclose(result.theta[0], theta[0], rtol=0, atol=1e-9)
    lower, upper = finger.limits[:, 0], finger.limits[:, 1]
    assert bool(((result.theta >= lower) & (result.theta <= upper)).all())


def test_empty_batch_and_result_helpers():
    finger = CoupledFinger(INDEX)
    empty = solve_exact(finger, torch.empty(0, 2, dtype=torch.float64))
    assert empty.theta.shape == (0, 2) and empty.success_rate() == 1.0
    result = solve_exact(finger, torch.tensor([[0.05, 0.05], [1.0, 0.0]], dtype=torch.float64))
    assert result.success_rate() == 0.5 and result.counts()["UNREACHABLE"] == 1
    arrays = result.to_numpy()
    assert set(arrays) == {"theta", "joints", "error", "iterations", "status"} and arrays["theta"].shape == (2, 2)
    assert "UNREACHABLE=1" in repr(result)


def test_bad_inputs_raise():
    finger = CoupledFinger(INDEX)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        solve_exact(finger, torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="floating"):
        solve_exact(finger, torch.zeros(3, 2, dtype=torch.int64))
    with pytest.raises(TypeError, match="solve_dls"):
        solve_exact(object(), torch.zeros(3, 2))
    with pytest.raises(TypeError, match="newton_steps"):
        solve_exact(finger, torch.zeros(3, 2), newton_steps=1)  # type: ignore[call-arg]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"tolerance": math.nan}, "tolerance must be a finite number > 0 metres"),
        ({"tolerance": math.inf}, "tolerance must be a finite number > 0 metres"),
        ({"tolerance": -1.0}, r"tolerance must be .* got -1\.0"),
        ({"tolerance": 0}, "tolerance must be"),
        ({"tolerance": "1e-9"}, "tolerance must be"),
        ({"chunk_size": 0}, r"chunk_size must be an int >= 1 \(or None for the default\), got 0"),
        ({"chunk_size": 1.5}, "chunk_size must be an int >= 1"),
        ({"chunk_size": -1}, "chunk_size must be an int >= 1"),
        ({"chunk_size": True}, "chunk_size must be an int >= 1"),
        ({"max_iterations": -1}, "max_iterations must be an int >= 0, got -1"),
        ({"max_iterations": 2.0}, "max_iterations must be an int >= 0"),
    ],
)
def test_bad_settings_raise(options, message):
    with pytest.raises(ValueError, match=message):
        solve_exact(CoupledFinger(INDEX), torch.zeros(3, 2, dtype=torch.float64), **options)
    with pytest.raises(ValueError, match=message):
        ExactSettings(**options)


def test_float32_finger_storage():
    finger = CoupledFinger(INDEX, dtype=torch.float32)
    targets = finger(torch.tensor([[0.3, 0.9]], dtype=torch.float32))
    result = solve_exact(finger, targets)
    assert tip_error(INDEX, result.theta, targets).max() <= 1e-5


@cuda
@pytest.mark.cuda
def test_cuda_matches_cpu(generator):
    finger = CoupledFinger(INDEX)
    targets = annulus_targets(finger, generator)
    cpu = solve_exact(finger, targets)
    gpu = solve_exact(finger.to("cuda"), targets.to("cuda"))
    assert gpu.theta.device.type == "cuda"
    assert tip_error(INDEX, gpu.theta.cpu(), targets).max() <= 1e-9
    assert torch.equal(gpu.status.cpu(), cpu.status)
    gpu32 = solve_exact(finger.to("cuda"), targets.to("cuda", torch.float32))
    assert tip_error(INDEX, gpu32.theta.cpu(), targets).max() <= 1e-5
