"""Whole-hand IK of a few targets on the CPU (the few-target path: the tip-IK layer and the least-squares core on
NumPy) against the batched path: the same statuses, joints and implicit gradients for reachable targets, targets
with joints on their limits and unreachable ones, on hands with and without a shared wrist; with warm starts,
weights, far and non-finite targets; and through restarts."""

import math

import numpy as np
import pytest
import torch

from fingerik_torch import Status, load_hand, solve_dls
from fingerik_torch.solve.dls_settings import DLSSettings
from fingerik_torch.solve.least_squares import FLOAT_MAX_SAMPLES
from fingerik_torch.solve.lm import check_problem, reach_thresholds, solve_checked
from fingerik_torch.solve.structure import random_inside, reach_bounds

pytestmark = pytest.mark.usefixtures("one_thread")


def _targets(model, seed):
    """``(4, T, 3)``: reachable from joints inside the limits, reachable with half the joints on a limit, the
    first tip 1 m away (unreachable), and reachable again."""
    lower, upper = model.limits.unbind(-1)
    q = random_inside(lower, upper, (4,), torch.Generator().manual_seed(seed)).to(model.limits)
    q[1, ::2] = torch.where(torch.arange(model.dof)[::2] % 4 == 0, lower[::2], upper[::2])
    targets = model(q)
    targets[2, 0, 0] += 1.0
    return targets


@pytest.mark.parametrize("name", ["hand16", "coupled_hand", "svh_like", "shadow_like"])
def test_few_targets_agree_with_the_batched_path(name, monkeypatch):
    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 0)  # batched to the end
    model = load_hand(name)
    targets = _targets(model, seed=3)
    assert targets.shape[0] <= FLOAT_MAX_SAMPLES
    few_targets = targets.clone().requires_grad_()
    few = solve_dls(model, few_targets, restarts=1)
    # the same targets among more than FLOAT_MAX_SAMPLES: the batched path (each target solved on its own)
    padded = torch.cat((targets, targets)).requires_grad_()
    batched = solve_dls(model, padded, restarts=1)
    assert few.status.tolist() == batched.status[:4].tolist()
    assert Status.UNREACHABLE in few.status.tolist() and Status.SOLVED in few.status.tolist()
    torch.testing.assert_close(few.theta, batched.theta[:4], rtol=0, atol=1e-6)
    weights = torch.linspace(1.0, 2.0, model.dof, dtype=targets.dtype)
    (few.theta * weights).sum().backward()
    (batched.theta[:4] * weights).sum().backward()
    torch.testing.assert_close(few_targets.grad, padded.grad[:4], rtol=1e-5, atol=1e-6)
    assert bool((few_targets.grad[few.status == Status.SOLVED] != 0).any())  # the gradient is there


def _both_paths(model, targets, weights, initial, restarts, **options):
    """``solve_dls``' whole-hand result by the few-target path and by the batched layer (``lm.solve_checked``) on
    the same checked problem."""
    settings = DLSSettings.of(**options)
    few = solve_dls(model, targets, weights=weights, initial=initial, restarts=restarts, settings=settings)
    problem = check_problem(model, targets, weights, initial)
    batched = solve_checked(model, *problem, restarts, settings, settings.tolerance)
    return few, batched


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
@pytest.mark.parametrize("name", ["hand16", "inspire_like"])
def test_few_targets_with_weights_warm_starts_and_bad_targets_agree_with_the_batched_path(name, dtype):
    """A warm start (the caller's initial), uneven weights with an ignored NaN tip, a target a billion metres away
    (moved onto a sphere for the iteration, measured as given) and a non-finite one (INVALID): the few-target path
    gives the batched layer's statuses, joints, errors and (float64) iterations."""
    model = load_hand(name).to(dtype)
    targets = _targets(model, seed=5)
    lower, upper = model.limits.unbind(-1)
    initial = random_inside(lower, upper, (4,), torch.Generator().manual_seed(6)).to(targets)
    weights = torch.ones(4, targets.shape[1], dtype=dtype)
    weights[:, 0] = 0.0
    targets[0, 0] = torch.nan  # ignored: weight 0
    weights[1, -1] = 3.0
    targets[2, -1] = 1e9
    targets[3, 1, 2] = torch.inf
    few, batched = _both_paths(model, targets, weights, initial, 1, tolerance=1e-6 if dtype == torch.float32 else 1e-9)
    assert few.status.tolist() == batched.status.tolist()
    assert few.status[2] == Status.UNREACHABLE and few.status[3] == Status.INVALID
    atol = 1e-6 if dtype == torch.float64 else 1e-3
    torch.testing.assert_close(few.theta, batched.theta, rtol=0, atol=atol)
    torch.testing.assert_close(few.tip_error, batched.tip_error, rtol=1e-6, atol=atol * 1e-2)
    torch.testing.assert_close(few.joints, model.joints(few.theta), rtol=0, atol=0)
    if dtype == torch.float64:  # the float32 batched loop rounds differently
        assert few.iterations.tolist() == batched.iterations.tolist()


def test_few_targets_restart_as_the_batched_path():
    """Three iterations a start leave units unsolved: the restarts (the batched layer's, from the few-target
    path's first start) give the same statuses, joints and iterations as the batched layer's own."""
    model = load_hand("leap_like")
    lower, upper = model.limits.unbind(-1)
    q = random_inside(lower, upper, (3,), torch.Generator().manual_seed(7))
    few, batched = _both_paths(model, model(q), None, None, 32, max_iterations=3, tolerance=1e-9)
    assert int(few.iterations.max()) > 3  # restarted
    assert few.status.tolist() == batched.status.tolist()
    torch.testing.assert_close(few.theta, batched.theta, rtol=0, atol=1e-9)
    assert few.iterations.tolist() == batched.iterations.tolist()


@pytest.mark.parametrize("name", ["inspire_like", "shadow_like"])
def test_a_proven_unreachable_target_stops_at_its_least_squares_minimum(name):
    """Every tip 1.5 times as far from the root as a pose puts it (out of reach, proven): the iteration ends
    well before its cap at a stationary point of the weighted residual inside the limits (the gradient vanishes
    on the joints not held at a limit), on either path."""
    model = load_hand(name)
    lower, upper = model.limits.unbind(-1)
    q = random_inside(lower, upper, (5,), torch.Generator().manual_seed(8))
    targets = 1.5 * model(q)
    for result in (solve_dls(model, targets[:1], restarts=1), solve_dls(model, targets, restarts=1)):
        assert result.status[0] == Status.UNREACHABLE
        assert int(result.iterations[0]) < 50
        theta = result.theta[0]
        residual = model(theta) - targets[0]  # (T, 3)
        gradient = torch.einsum("tc,tcd->d", residual, model.jacobian(theta))
        pushed_out = ((theta <= lower) & (gradient > 0)) | ((theta >= upper) & (gradient < 0))
        scale = float(model.jacobian(theta).abs().amax() * residual.abs().amax())
        assert float(gradient[~pushed_out].abs().max()) <= 1e-7 * scale  # the rounding of the cost near its minimum


def _fields(result):
    return (result.theta, result.joints, result.error, result.iterations, result.status, result.tip_error)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
@pytest.mark.parametrize("name", ["shadow_like", "hand16"])
def test_few_targets_give_the_same_answer_whatever_form_the_unit_weights_take(name, dtype):
    """No weights, weights ``(T,)`` of ones and weights ``(N, T)`` of ones pose one problem: the few-target path
    returns the same bits for each (reachable, unreachable and far targets, one unit and several), in the batch
    shape and dtypes of the batched layer."""
    model = load_hand(name).to(dtype)
    targets = _targets(model, seed=0)
    targets[3, -1] = 1e9
    tips, tolerance = targets.shape[1], 1e-5 if dtype == torch.float32 else 1e-9
    few, batched = _both_paths(model, targets, None, None, 2, tolerance=tolerance)
    for weights in (torch.ones(tips, dtype=dtype), torch.ones(4, tips, dtype=dtype)):
        weighted = solve_dls(model, targets, weights=weights, restarts=2, tolerance=tolerance)
        for first, other in zip(_fields(few), _fields(weighted), strict=True):
            assert torch.equal(first, other) and first.dtype == other.dtype
    for first, other in zip(_fields(few), _fields(batched), strict=True):
        assert first.dtype == other.dtype and first.shape == other.shape
    assert few.status.tolist() == batched.status.tolist()
    assert few.status[2] == Status.UNREACHABLE and few.status[3] == Status.UNREACHABLE


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
def test_few_targets_with_finite_coordinates_whose_sum_overflows_are_valid(dtype):
    """Finite targets and starts near the dtype's largest number (their sums overflow) are no invalid input: the
    far targets are UNREACHABLE at a finite error or inf (their distance overflows), the others SOLVED, as on the
    batched layer; a start of huge finite joints is the caller's (projected onto the limits)."""
    model = load_hand("inspire_like").to(dtype)
    targets = _targets(model, seed=10)
    targets[2] = model(model.limits.mean(-1))  # reachable again
    huge = torch.finfo(dtype).max / 2
    targets[1, -1] = huge
    targets[3, 0] = torch.tensor([huge, -huge, huge], dtype=dtype)
    initial = torch.zeros(4, model.dof, dtype=dtype)
    initial[:, 0] = huge
    few, batched = _both_paths(model, targets, None, initial, 1, tolerance=1e-5 if dtype == torch.float32 else 1e-9)
    assert few.status.tolist() == batched.status.tolist()
    assert few.status[1] == Status.UNREACHABLE and few.status[3] == Status.UNREACHABLE
    assert not bool(few.theta.isnan().any()) and bool((few.error[[0, 2]] < 1e-3).all())
    torch.testing.assert_close(few.theta[[0, 2]], batched.theta[[0, 2]], rtol=0, atol=1e-3)


@pytest.mark.parametrize("name", ["inspire_like", "hand16"])
def test_targets_at_the_reach_limit_get_the_proof_of_the_batched_layer(name):
    """A tip's target a hair inside, on and a hair beyond its proof radius (``lm.reach_thresholds``) from its chain's
    center, the other tips reachable: the few-target path's quick test of a tracking target (squared distances)
    never decides otherwise than the batched layer's distances, one target at a time and together."""
    model = load_hand(name)
    centers, reach = reach_bounds(model)
    limit = reach_thresholds(centers.double(), reach.double())[0]
    lower, upper = model.limits.unbind(-1)
    base = model(random_inside(lower, upper, (1,), torch.Generator().manual_seed(11)))[0]
    direction = torch.nn.functional.normalize(base[0] - centers[0], dim=0)
    targets = base.repeat(4, 1, 1)
    for row, factor in enumerate((1.0 - 1e-12, 1.0, 1.0 + 1e-12, 1.0 + 1e-6)):
        targets[row, 0] = centers[0] + direction * (limit[0] * factor)
    few, batched = _both_paths(model, targets, None, None, 1, max_iterations=5, tolerance=1e-9)
    assert few.status.tolist() == batched.status.tolist()
    assert few.status[3] == Status.UNREACHABLE and few.status[0] != Status.UNREACHABLE
    for row in range(4):
        alone = solve_dls(model, targets[row : row + 1], restarts=1, max_iterations=5, tolerance=1e-9)
        assert alone.status.tolist() == batched.status[row : row + 1].tolist()


@pytest.mark.parametrize("name", ["svh_like", "shadow_like"])
def test_a_target_with_every_finger_out_of_reach_stops_when_its_cost_is_flat(name):
    """Every tip 1.5 times as far from the root as a pose puts it: no finger can meet the tolerance, so the
    few-target path iterates without it (a step that moves some tip by more than rounding while the cost stays flat
    to rounding ends the iteration): the batched layer's status and joints to 1e-6 rad, in no more iterations,
    at a cost no higher to rounding."""
    model = load_hand(name)
    lower, upper = model.limits.unbind(-1)
    q = random_inside(lower, upper, (3,), torch.Generator().manual_seed(12))
    targets = 1.5 * model(q)
    few, batched = _both_paths(model, targets, None, None, 1, tolerance=1e-9)
    assert few.status.tolist() == batched.status.tolist() == [Status.UNREACHABLE] * 3
    torch.testing.assert_close(few.theta, batched.theta, rtol=0, atol=1e-6)
    assert bool((few.iterations <= batched.iterations).all()) and bool((few.iterations < batched.iterations).any())
    cost = [(result.tip_error**2).sum(-1) for result in (few, batched)]
    assert bool((cost[0] <= cost[1] * (1 + 1e-9)).all())


@pytest.mark.parametrize("name", ["coupled_hand", "inspire_like"])
def test_targets_all_out_of_reach_get_the_statuses_and_joints_of_the_general_path(name):
    """Every tip of every target out of reach: the few-target path returns without the stall flags and the
    restarts' tests, with the batched layer's statuses, joints and errors, and the same fields as those targets
    get beside a reachable one (which takes the general path)."""
    model = load_hand(name)
    lower, upper = model.limits.unbind(-1)
    q = random_inside(lower, upper, (4,), torch.Generator().manual_seed(5))
    targets = 1.5 * model(q[:3])
    few, batched = _both_paths(model, targets, None, None, 32, tolerance=1e-9)
    assert few.status.tolist() == batched.status.tolist() == [Status.UNREACHABLE] * 3
    torch.testing.assert_close(few.theta, batched.theta, rtol=0, atol=1e-6)
    torch.testing.assert_close(few.error, batched.error, rtol=1e-9, atol=0)
    beside = solve_dls(model, torch.cat((targets, model(q[3:]))), tolerance=1e-9)
    assert beside.status.tolist() == [Status.UNREACHABLE] * 3 + [Status.SOLVED]
    for field in ("theta", "joints", "error", "iterations", "status", "tip_error"):
        assert torch.equal(getattr(beside, field)[:3], getattr(few, field)), field


def _same_result(first, second):
    for name in ("theta", "joints", "error", "iterations", "status", "tip_error"):
        a, b = getattr(first, name), getattr(second, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert torch.equal(a, b), name


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
def test_a_tracking_call_skips_no_check_that_could_fail(dtype, monkeypatch):
    """Once a model's constants are kept, a call that passes ``lm_few._tracking_constants``' one test gives the
    result of the full checks' path, and every call that fails it still gets the full checks' error."""
    from fingerik_torch.solve import lm_few

    model = load_hand("coupled_hand").to(dtype)
    targets = _targets(model, seed=5)[:1]
    first = solve_dls(model, targets)
    assert lm_few._tracking_constants(model, targets, None, first.theta, DLSSettings.of()) is not None
    warm = solve_dls(model, targets, initial=first.theta)
    monkeypatch.setattr(lm_few, "_tracking_constants", lambda *args: None)  # every call through the full checks
    _same_result(warm, solve_dls(model, targets, initial=first.theta))
    monkeypatch.undo()
    bad_targets = [targets.to(torch.float16), targets[..., :2], targets[0, 0], targets.tolist()]
    for bad in bad_targets:
        with pytest.raises((TypeError, ValueError)):
            solve_dls(model, bad, initial=first.theta)
    bad_initial = [first.theta[..., :-1], first.theta[0], first.theta.tolist(), torch.zeros(2, model.dof)]
    for bad in bad_initial:
        with pytest.raises(ValueError, match="initial must be"):
            solve_dls(model, targets, initial=bad)
    nan = targets.clone()
    nan[0, 1, 2] = float("nan")
    assert solve_dls(model, nan, initial=first.theta).status.tolist() == [Status.INVALID]
    far = targets.clone()
    far[0, 0, 0] += 1.0
    assert solve_dls(model, far, initial=first.theta).status.tolist() == [Status.UNREACHABLE]
    # an initial guess of the other dtype is cast as the checks cast it
    other = torch.float32 if dtype == torch.float64 else torch.float64
    _same_result(
        solve_dls(model, targets, initial=first.theta.to(other)),
        solve_dls(model, targets, initial=first.theta.to(other).to(dtype)),
    )
    # batch shapes other than (N,): the result's fields in that shape
    for batch in [(), (3, 0), (2, 2)]:
        shaped = solve_dls(model, targets.expand(*batch, *targets.shape[-2:]) if batch else targets[0])
        assert shaped.status.shape == batch and shaped.theta.shape == (*batch, model.dof)
        assert shaped.tip_error.shape == (*batch, targets.shape[-2]) and shaped.joints.shape[:-1] == batch
    # targets that require grad get the implicit gradient
    wanted = targets.clone().requires_grad_()
    solved = solve_dls(model, wanted, initial=first.theta)
    solved.theta.sum().backward()
    assert wanted.grad is not None and bool((wanted.grad != 0).any())


def test_the_few_target_distances_round_as_numpys_norm_of_a_row():
    """``lm_few._lengths`` (the few-target path's reach proof and errors, on Python floats) gives ``lm._distance``'s
    scaled norm as NumPy rounds it on arrays, to the last bit, and the batched layer's to a few eps, for tiny, huge,
    zero and non-finite differences."""
    from fingerik_torch.solve import lm, lm_few

    generator = torch.Generator().manual_seed(0)
    magnitude = 10.0 ** torch.randint(-300, 300, (400, 5, 3), generator=generator).double()
    differences = torch.randn(400, 5, 3, generator=generator, dtype=torch.float64) * magnitude
    differences[:50] = torch.randn(50, 5, 3, generator=generator, dtype=torch.float64)  # ordinary lengths
    differences[50:60, 0] = 0.0
    differences[60:70, 1, 0] = math.inf
    differences[70:80, 2, 1] = -math.inf
    differences[80:90, 3, 2] = math.nan
    few = torch.tensor(lm_few._lengths(differences.tolist()), dtype=torch.float64)  # (N, T)
    array = differences.numpy()
    scale = np.abs(array).max(-1, keepdims=True)
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0)
    numpy = torch.from_numpy(np.sqrt(np.square(array / scale).sum(-1)) * scale[..., 0])
    torch.testing.assert_close(few, numpy, rtol=0, atol=0, equal_nan=True)
    batched = lm._distance(differences.permute(1, 2, 0), torch.zeros(5, 3, 400, dtype=torch.float64)).T
    torch.testing.assert_close(few, batched, rtol=4e-16, atol=0, equal_nan=True)
    assert bool(few[60:70, 1].isinf().all()) and bool(few[70:80, 2].isinf().all()) and bool(few[80:90, 3].isnan().all())
    assert bool(few[:50].gt(0).all()) and bool(few[50:60, 0].eq(0).all())
