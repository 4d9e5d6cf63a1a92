"""solve_dls on whole-hand models: round trips, joint limits, weights, restarts, statuses, the finger as a tree."""

import math
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fingerik_torch import INDEX, MIDDLE, CoupledFinger, FingerSpec, PlanarHand, Status, load_hand, solve_dls
from fingerik_torch.solve.least_squares import Units
from fingerik_torch.solve.spd import solve_spd
from fingerik_torch.solve.structure import random_inside, structure_of

from conftest import BATCH_SHAPES, cuda

HANDS = Path(__file__).resolve().parent / "hands"
F64 = torch.float64
LIMITED = FingerSpec("limited", INDEX.lengths, INDEX.coupling, limits=((-0.5, 1.2), (0.1, 1.4)))
LIMITED_MIDDLE = FingerSpec("limited_middle", MIDDLE.lengths, MIDDLE.coupling, limits=((-0.3, 1.5), (0.05, 1.9)))
MODELS = {
    "coupled_hand": lambda: load_hand("coupled_hand"),
    "hand16": lambda: load_hand("hand16"),
    "svh_like": lambda: load_hand(HANDS / "svh_like.urdf"),
    "gripper": lambda: load_hand(HANDS / "gripper.urdf"),  # a prismatic joint, an unbounded roll: one unit
    "finger_tree": lambda: CoupledFinger(LIMITED).to_tree(),
    "hand_tree": lambda: PlanarHand((LIMITED, LIMITED_MIDDLE)).to_tree(),
}

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def models():
    return {name: build() for name, build in MODELS.items()}


def inside(model, count, seed, margin=0.05):
    """``(count, D)`` joints uniform inside the limits, ``margin`` of the range away from finite ones."""
    lower, upper = model.limits[:, 0], model.limits[:, 1]
    span = torch.where(lower.isfinite() & upper.isfinite(), upper - lower, 0.0)
    return random_inside(lower + margin * span, upper - margin * span, (count,), torch.Generator().manual_seed(seed))


def within_limits(model, theta):
    limits = model.limits.to(theta.dtype)
    return bool(((theta >= limits[:, 0]) & (theta <= limits[:, 1])).all())


def fk_distance(model, theta, targets):
    """Independent float64 check: per-tip distance of the returned joints' FK to the targets."""
    return torch.linalg.vector_norm(model(theta.detach().double()) - targets.double(), dim=-1)


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize(("dtype", "bound"), [(torch.float64, 1e-9), (torch.float32, 1e-5)], ids=["f64", "f32"])
def test_round_trip_from_joints_inside_the_limits(models, name, dtype, bound):
    model = models[name]
    targets = model(inside(model, 100, seed=1)).to(dtype)
    result = solve_dls(model, targets, restarts=4)
    assert result.counts()["SOLVED"] == 100, result
    assert result.theta.dtype == dtype and within_limits(model, result.theta)
    assert float(fk_distance(model, result.theta, targets).max()) <= bound
    assert float(result.error.max()) <= bound


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_result_shapes(models, shape):
    model = models["coupled_hand"]
    q = inside(model, math.prod(shape), seed=2).reshape(*shape, model.dof)
    result = solve_dls(model, model(q))
    tips, joints = len(model.tip_names), len(model.full_joint_names)
    assert result.shape == shape and result.theta.shape == (*shape, model.dof)
    assert result.joints.shape == (*shape, joints) and result.tip_error.shape == (*shape, tips)
    assert result.error.shape == shape and result.iterations.shape == shape
    assert bool(result.solved.all())
    torch.testing.assert_close(result.joints, model.joints(result.theta), rtol=0, atol=0)
    torch.testing.assert_close(result.error, result.tip_error.amax(-1), rtol=0, atol=0)


# random targets, reachable or not: the joints never leave their limits ------------------------------
points = st.floats(min_value=-0.4, max_value=0.4)


@settings(max_examples=25, deadline=None)
@given(
    name=st.sampled_from(["coupled_hand", "hand16", "gripper"]),
    seed=st.integers(0, 2**16),
    scale=st.sampled_from([1.0, 3.0, 100.0]),
    offset=st.tuples(points, points, points),
)
def test_joint_limits_are_never_violated(models, name, seed, scale, offset):
    model = models[name]
    generator = torch.Generator().manual_seed(seed)
    reachable = model(inside(model, 4, seed, margin=0.0))
    noise = torch.randn(4, len(model.tip_names), 3, generator=generator, dtype=F64)
    targets = torch.cat((reachable, scale * reachable + torch.tensor(offset, dtype=F64), 0.05 * noise))
    result = solve_dls(model, targets, max_iterations=30)
    assert within_limits(model, result.theta)
    assert bool(result.error.isfinite().all()) and not bool(result.theta.isnan().any())
    assert set(result.status.tolist()) <= {
        Status.SOLVED,
        Status.UNREACHABLE,
        Status.NOT_CONVERGED,
        Status.LOCAL_MINIMUM,
    }


def test_unreachable_target_gets_the_least_squares_best(models):
    """A one-joint finger cannot follow an arbitrary 3-D point: its best joint is that of a dense scan."""
    model = models["coupled_hand"]
    weights = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0], dtype=F64)  # the index finger alone
    targets = torch.tensor([[0.02, 0.03, 0.15]], dtype=F64).expand(1, 5, 3).clone()
    result = solve_dls(model, targets, weights=weights)
    assert result.status.tolist() == [Status.LOCAL_MINIMUM]  # within the chain's reach: not proven unreachable
    lower, upper = model.limits[0].tolist()
    scan = model.joints(torch.zeros(20001, model.dof, dtype=F64)).new_zeros(20001, model.dof)
    scan[:, 0] = torch.linspace(lower, upper, 20001, dtype=F64)
    scanned = fk_distance(model, scan, targets)[:, 0].min()
    assert float(result.error) <= float(scanned) + 1e-12
    assert float(result.error) >= float(scanned) - 1e-8


def test_statuses_for_bad_unreachable_and_empty_batches(models):
    model = models["coupled_hand"]
    good = model(inside(model, 2, seed=3))
    far = good[:1] + 1.0
    nan, inf = good[:1].clone(), good[:1].clone()
    nan[0, 2, 1] = math.nan
    inf[0, 4, 0] = -math.inf
    result = solve_dls(model, torch.cat((good, far, nan, inf)))
    expected = [Status.SOLVED, Status.SOLVED, Status.UNREACHABLE, Status.INVALID, Status.INVALID]
    assert result.status.tolist() == expected
    for field in (result.theta, result.joints, result.error, result.tip_error):
        assert not bool(field.isnan().any())
    zero = torch.minimum(torch.maximum(torch.zeros(model.dof, dtype=F64), model.limits[:, 0]), model.limits[:, 1])
    assert torch.equal(result.theta[3], zero) and torch.equal(result.theta[4], zero)  # 0 projected onto the limits
    assert bool(result.error[3:].isinf().all()) and result.iterations[3:].tolist() == [0, 0]
    assert math.isinf(result.tip_error[3, 2]) and math.isfinite(result.tip_error[3, 0])
    for shape in ((0,), (3, 0)):
        empty = solve_dls(model, torch.zeros(*shape, 5, 3, dtype=F64))
        assert empty.shape == shape and empty.theta.shape == (*shape, 6) and empty.tip_error.shape == (*shape, 5)
        assert empty.success_rate() == 1.0


def test_strict_error_names_the_statuses_and_hints_at_millimetres(models):
    model = models["coupled_hand"]
    targets = model(inside(model, 3, seed=4))
    with pytest.raises(ValueError, match=r"3 of 3 targets were not solved \(UNREACHABLE 3: .*metres.*millimetres"):
        solve_dls(model, targets * 1000.0, strict=True)
    assert bool(solve_dls(model, targets, strict=True).solved.all())


# weights ------------------------------------------------------------------------------------------
def test_zero_weight_ignores_a_tip(models):
    model = models["coupled_hand"]
    q = inside(model, 6, seed=5)
    targets = model(q)
    targets[:, 4] = math.nan  # the thumb's target is not given
    weights = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0], dtype=F64)
    result = solve_dls(model, targets, weights=weights)
    assert bool(result.solved.all()) and float(result.error.max()) <= 1e-9
    assert bool(result.tip_error[:, 4].isinf().all())
    middle = model.limits.mean(-1)
    torch.testing.assert_close(result.theta[:, 4:], middle[4:].expand(6, 2), rtol=0, atol=0)  # thumb untouched
    torch.testing.assert_close(result.theta[:, :4], q[:, :4], rtol=0, atol=1e-6)
    # per-target weights: the second half ignores the index finger, whose target is far away
    far = model(q)
    far[:, 0] += 1.0
    per_target = torch.ones(6, 5, dtype=F64)
    per_target[3:, 0] = 0.0
    mixed = solve_dls(model, far, weights=per_target)
    assert bool(mixed.solved[3:].all()) and mixed.status[:3].tolist() == [Status.UNREACHABLE] * 3
    nothing = solve_dls(model, far, weights=torch.zeros(5, dtype=F64))
    assert bool(nothing.solved.all()) and int(nothing.iterations.max()) == 0


def test_weights_do_not_move_a_reachable_solution(models):
    model = models["hand16"]
    targets = model(inside(model, 20, seed=6))
    plain = solve_dls(model, targets)
    weighted = solve_dls(model, targets, weights=torch.tensor([1.0, 5.0, 0.5, 2.0], dtype=F64))
    assert bool(plain.solved.all()) and bool(weighted.solved.all())
    assert float(fk_distance(model, weighted.theta, targets).max()) <= 1e-9


# restarts -----------------------------------------------------------------------------------------
def test_restarts_help_a_redundant_hand(models):
    """From the lower limits (hyperextended), single starts of the 16-joint hand stall in local minima."""
    model = models["hand16"]
    targets = model(inside(model, 40, seed=7))
    start = model.limits[:, 0].expand(40, -1).clone()
    single = solve_dls(model, targets, initial=start, restarts=1)
    several = solve_dls(model, targets, initial=start, restarts=4)
    assert single.counts()["SOLVED"] <= several.counts()["SOLVED"] == 40
    solved = single.solved
    assert torch.equal(several.theta[solved], single.theta[solved])  # a solved start is kept
    assert bool((several.iterations[~solved] > single.iterations[~solved]).all())  # restarted where unsolved
    again = solve_dls(model, targets, initial=start, restarts=4)
    assert torch.equal(again.theta, several.theta)  # seeded
    assert within_limits(model, several.theta)


@pytest.mark.parametrize("name", ["gripper", "paper_hand"])
def test_restarts_on_unbounded_joints(models, name):
    """Unbounded joints start at 0 (the paper's stretched, singular finger) and may stall in a local
    minimum of the distance (e.g. a fold beyond theta2*); new starts in [-pi, pi] find the target."""
    model = models[name] if name in models else PlanarHand().to_tree()
    targets = model(inside(model, 100, seed=8))
    single, several = solve_dls(model, targets, restarts=1), solve_dls(model, targets, restarts=4)
    assert single.counts()["SOLVED"] < several.counts()["SOLVED"]
    assert several.counts()["SOLVED"] >= 97


# initial guesses and bad arguments -----------------------------------------------------------------
def test_initial_guess(models):
    model = models["coupled_hand"]
    q = inside(model, 5, seed=9)
    targets = model(q)
    exact = solve_dls(model, targets, initial=q)
    assert bool(exact.solved.all()) and int(exact.iterations.max()) == 0
    nan = q.clone()
    nan[1:3, 2] = math.nan
    replaced = solve_dls(model, targets, initial=nan)
    default = solve_dls(model, targets)
    # the same start as the default's, evaluated in a batch of another size: equal up to rounding
    torch.testing.assert_close(replaced.theta[1:3], default.theta[1:3], rtol=0, atol=1e-12)
    assert bool(replaced.solved.all())
    assert torch.equal(solve_dls(model, targets, max_iterations=0).theta, model.limits.mean(-1).expand(5, -1))
    with pytest.raises(ValueError, match=r"initial must be a tensor of shape \(5, 6\)"):
        solve_dls(model, targets, initial=q[:, :4])


def test_bad_arguments(models):
    model = models["coupled_hand"]
    targets = model(inside(model, 2, seed=10))
    with pytest.raises(ValueError, match="weights must be finite and >= 0"):
        solve_dls(model, targets, weights=torch.tensor([1.0, -1.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="weights must be finite"):
        solve_dls(model, targets, weights=torch.tensor([1.0, math.nan, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match=r"weights must have shape \(5,\) or \(\.\.\., 5\)"):
        solve_dls(model, targets, weights=torch.ones(3))
    with pytest.raises(ValueError, match=r"targets must have shape \(\.\.\., 5, 3\)"):
        solve_dls(model, targets[:, :4])
    with pytest.raises(TypeError, match="float32 or float64"):
        solve_dls(model, targets.to(torch.int64))
    with pytest.raises(ValueError, match="restarts must be an int >= 1"):
        solve_dls(model, targets, restarts=0)
    with pytest.raises(ValueError, match="weights apply to whole-hand models"):
        solve_dls(CoupledFinger(INDEX), torch.zeros(3, 2, dtype=F64), weights=torch.ones(1))
    with pytest.raises(TypeError, match="load_hand"):
        solve_dls(object(), targets)


# the structure and the paper's finger --------------------------------------------------------------
def test_units_follow_the_fingers(models):
    """Fingers that share no joint are solved as units of their own; a wrist joins everything."""
    coupled, hand16, gripper = models["coupled_hand"], models["hand16"], models["gripper"]
    assert structure_of(coupled).joint_unit.tolist() == [0, 1, 2, 3, 4, 4]
    assert structure_of(hand16).joint_unit.tolist() == [0] * 4 + [1] * 4 + [2] * 4 + [3] * 4
    assert structure_of(gripper).units == 1


def test_the_paper_finger_as_a_tree_agrees_with_the_planar_solver():
    finger = CoupledFinger(LIMITED)
    tree = finger.to_tree()
    theta = inside(tree, 50, seed=11)
    planar = solve_dls(finger, finger(theta))
    whole = solve_dls(tree, tree(theta))
    assert bool(planar.solved.all()) and bool(whole.solved.all())
    torch.testing.assert_close(whole.theta, planar.theta, rtol=0, atol=1e-6)  # unique inside these limits


@pytest.mark.parametrize("name", ["coupled_hand", "hand16", "gripper"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_differenced_jacobian_solves_the_same_targets(models, name, dtype):
    """jacobian="differences": one evaluation per joint of the largest unit instead of model.jacobian."""
    model = models[name]
    targets = model(inside(model, 60, seed=12)).to(dtype)
    differenced = solve_dls(model, targets, restarts=4, jacobian="differences")
    assert differenced.counts()["SOLVED"] == 60 and within_limits(model, differenced.theta)
    bound = 1e-9 if dtype == torch.float64 else 1e-5
    assert float(fk_distance(model, differenced.theta, targets).max()) <= bound
    blocks = Units.of(structure_of(model).joint_unit.tolist(), model.limits.device).blocks  # joint i of each unit
    assert max(len(block) for block in blocks) == {"coupled_hand": 2, "hand16": 4, "gripper": 4}[name]
    assert sorted(torch.cat([block.flatten() for block in blocks]).tolist()) == list(range(model.dof))
    with pytest.raises(ValueError, match="jacobian must be 'model' or 'differences'"):
        solve_dls(model, targets, jacobian="autograd")


def test_chunks_stream_and_each_target_counts_its_own_iterations(models):
    """Finished targets make room for queued ones; a target's iterations stop at max_iterations of its own."""
    model = models["hand16"]
    targets = model(inside(model, 50, seed=13))
    whole = solve_dls(model, targets)
    streamed = solve_dls(model, targets, chunk_size=7)
    assert torch.equal(streamed.status, whole.status) and torch.equal(streamed.iterations, whole.iterations)
    torch.testing.assert_close(streamed.theta, whole.theta, rtol=0, atol=1e-7)  # rounding: LAPACK or unrolled
    capped = solve_dls(model, targets, max_iterations=3, chunk_size=7, restarts=1)
    assert int(capped.iterations.max()) == 3 and bool(capped.failed.any())
    assert bool((capped.status[capped.failed] == Status.NOT_CONVERGED).all())
    untouched = solve_dls(model, targets, max_iterations=0)
    assert int(untouched.iterations.max()) == 0 and torch.equal(untouched.theta, model.limits.mean(-1).expand(50, -1))


@cuda
def test_cuda_round_trip():
    model = load_hand("hand16").to("cuda")
    targets = model(inside(load_hand("hand16"), 200, seed=14).to("cuda"))
    for dtype, bound in ((torch.float64, 1e-9), (torch.float32, 1e-5)):
        result = solve_dls(model, targets.to(dtype), restarts=4)
        assert result.theta.device.type == "cuda" and result.counts()["SOLVED"] == 200
        assert float(fk_distance(model, result.theta, targets).max()) <= bound and within_limits(model, result.theta)


def test_readme_whole_hand_example_runs():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = text.split("## Whole-hand IK", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    namespace: dict = {}
    exec(compile(code, "README.md whole-hand IK", "exec"), namespace)
    assert namespace["result"].success_rate() >= 0.99 and namespace["targets"].grad is not None


def test_float32_solves_follow_a_changed_float64_geometry():
    # the float32 casts of a float64 tree's buffers are kept between calls: an in-place change of a buffer
    # (load_state_dict) and a move (.to()) must reach them, or a float32 solve would use the old hand
    tree = load_hand("coupled_hand")
    q = inside(tree, 64, seed=3)
    solve_dls(tree, tree(q).float())  # the casts exist now
    state = {name: value * 1.1 if name.endswith("offsets") else value for name, value in tree.state_dict().items()}
    tree.load_state_dict(state)
    targets = tree(q)
    result = solve_dls(tree, targets.float(), tolerance=1e-5)
    assert result.counts()["SOLVED"] == 64
    tips = tree(result.theta.double())
    assert float((tips - targets).norm(dim=-1).max()) < 1e-5
    torch.testing.assert_close(tree.float()(q.float()), targets.float(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("size", [1, 2, 3])
def test_small_spd_solves_agree_with_lapack(size):
    # the step's closed forms (2 x 2: Cramer's rule) and the unrolled Cholesky, samples last, against LAPACK;
    # a system that is not positive definite gets 0
    generator = torch.Generator().manual_seed(size)
    factor = torch.randn(100, size, size, generator=generator, dtype=F64)
    matrix = factor @ factor.mT + 0.1 * torch.eye(size, dtype=F64)
    rhs = torch.randn(100, size, generator=generator, dtype=F64)
    matrix[0] = -torch.eye(size, dtype=F64)
    expected = torch.linalg.solve(matrix, rhs)
    expected[0] = 0.0
    solved = solve_spd(matrix.permute(1, 2, 0), rhs.T).T
    torch.testing.assert_close(solved, expected, rtol=1e-9, atol=1e-12)
