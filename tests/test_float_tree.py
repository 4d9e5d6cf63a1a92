"""The NumPy path's kinematics (``least_squares_floats.FloatTree``) against the tree's own, on every bundled hand,
a prismatic joint and a free base; its generated Gauss-Newton function against the Jacobian's products; its
positive definite solve, its step of several units at once and its units' maxima."""

from pathlib import Path

import numpy as np
import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.retarget.free_base import free_base_robot
from fingerik_torch.solve.least_squares_floats import FloatTree, _cholesky_solve, _step
from fingerik_torch.tree.tree import KinematicTree

TEST_HANDS = Path(__file__).resolve().parent / "hands"
TREES = {
    "coupled_hand": lambda: load_hand("coupled_hand"),
    "hand16": lambda: load_hand("hand16"),
    "inspire_like": lambda: load_hand("inspire_like"),
    "ability_like": lambda: load_hand("ability_like"),
    "svh_like": lambda: load_hand("svh_like"),
    "allegro_like": lambda: load_hand("allegro_like"),
    "leap_like": lambda: load_hand("leap_like"),
    "shadow_like": lambda: load_hand("shadow_like"),
    "shadow_like from the palm": lambda: load_hand("shadow_like", root="palm"),
    "index": lambda: load_hand("index"),
    "gripper": lambda: load_hand(TEST_HANDS / "gripper.urdf"),  # a prismatic joint
    "hand16 on a free base": lambda: KinematicTree(  # three prismatic joints, then three revolute ones
        free_base_robot(load_hand("hand16").robot), ("palm", "thumb_tip", "index_tip"), None, False, torch.float64
    ),
    "hand16 with its root as a tip": lambda: KinematicTree(  # a tip no joint moves: constants only
        load_hand("hand16").robot, ("palm", "index_tip"), None, False, torch.float64
    ),
}


@pytest.mark.parametrize("name", TREES)
def test_tips_and_jacobian_equal_the_tree_s(name, generator):
    tree = TREES[name]()
    floats = FloatTree.of(tree)
    lower, upper = tree.limits.clamp(-3.0, 3.0).unbind(-1)
    q = lower + torch.rand(4, tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)
    with torch.no_grad():
        tips, jacobian = tree(q), tree.jacobian(q)
    for sample in range(q.shape[0]):
        got_tips, got_jacobian = floats.tips_and_jacobian(q[sample].numpy())
        np.testing.assert_allclose(got_tips, tips[sample].numpy(), rtol=0.0, atol=1e-14)
        np.testing.assert_allclose(got_jacobian, jacobian[sample].numpy(), rtol=0.0, atol=1e-13)


def test_cholesky_solve_refuses_a_matrix_that_is_not_positive_definite(generator):
    rows = torch.randn(6, 6, generator=generator, dtype=torch.float64).numpy()
    definite, rhs = rows @ rows.T + np.eye(6), np.arange(6.0)
    np.testing.assert_allclose(definite @ _cholesky_solve(definite, rhs), rhs, rtol=0.0, atol=1e-12)
    indefinite = definite - 2.0 * np.abs(np.linalg.eigvalsh(definite)).max() * np.outer(rhs, rhs) / (rhs @ rhs)
    with np.errstate(invalid="ignore"):  # as solve_floats calls it
        assert _cholesky_solve(indefinite, rhs) is None
    assert _cholesky_solve(np.zeros((0, 0)), np.zeros(0)).shape == (0,)


def test_one_step_of_every_unit_equals_the_units_own_steps(generator):
    """Block-diagonal systems (units share no residual group): the step of all units at once (each its own
    damping and mean diagonal, some joints held, some carried past a bound) equals each unit's own step; with a
    block that is not positive definite even on Gauss-Newton's matrix it declines (the units then go one by one)."""
    labels = np.array([0, 1, 0, 2, 1, 1, 2])
    dof = labels.shape[0]
    random = torch.randn(3, dof, dof, generator=generator, dtype=torch.float64).numpy()
    same = labels[:, None] == labels[None, :]
    normal = (random[0] @ random[0].T + 0.1 * np.eye(dof)) * same
    curvature = 0.5 * (random[1] + random[1].T) * same
    gradient = 10.0 * random[2, 0]
    theta = np.zeros(dof)
    lower, upper = np.full(dof, -0.05), np.full(dof, 0.05)
    held = np.zeros(dof, dtype=bool)
    held[3] = True
    damping = np.array([1e-3, 1e-1, 1e-2])
    for joint_scale in (False, True):
        together = _step(
            normal,
            curvature * 1e-3,
            gradient,
            theta,
            lower,
            upper,
            damping.tolist(),
            held,
            4,
            joint_scale,
            labels.tolist(),
        )
        for unit in range(3):
            joints = np.flatnonzero(labels == unit)
            block = np.ix_(joints, joints)
            alone = _step(
                normal[block],
                curvature[block] * 1e-3,
                gradient[joints],
                theta[joints],
                lower[joints],
                upper[joints],
                float(damping[unit]),
                held[joints],
                4,
                joint_scale,
            )
            np.testing.assert_allclose(together[joints], alone, rtol=0.0, atol=1e-14)
    assert ((together == lower) | (together == upper)).any()  # a pass put some joint on a bound
    indefinite = normal - 2.0 * np.abs(np.linalg.eigvalsh(normal)).max() * np.eye(dof) * (labels == 1)
    with np.errstate(invalid="ignore"):  # as solve_floats calls it
        assert (
            _step(indefinite, None, gradient, theta, lower, upper, damping.tolist(), held, 4, False, labels.tolist())
            is None
        )


@pytest.mark.parametrize("name", ["hand16", "gripper", "hand16 on a free base"])
def test_the_three_generated_functions_agree(name, generator):
    tree = TREES[name]()
    floats = FloatTree.of(tree)
    lower, upper = tree.limits.clamp(-3.0, 3.0).unbind(-1)
    q = (lower + torch.rand(tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)).numpy()
    tips, jacobian = floats.tips_and_jacobian(q)
    all_tips, all_jacobian, columns, axes = floats.kinematics(q)
    np.testing.assert_array_equal(floats.tips(q), tips)
    np.testing.assert_array_equal(all_tips, tips)
    np.testing.assert_array_equal(all_jacobian, jacobian)
    np.testing.assert_allclose(
        columns.reshape(-1, floats.matrix.shape[0]) @ floats.matrix, jacobian.reshape(-1, tree.dof)
    )
    assert axes.shape == (floats.matrix.shape[0], 3)


def test_an_infinite_joint_gives_nan_below_it_only():
    """As on arrays: sin(inf) is NaN for the tips that the joint moves (``math.sin`` raises on it)."""
    tree = load_hand("hand16")
    floats = FloatTree.of(tree)
    q = tree.limits.mean(-1).double()
    joint = tree.joint_names.index(next(name for name in tree.joint_names if "index" in name))
    q[joint] = float("inf")
    tips, jacobian = floats.tips_and_jacobian(q.numpy())
    moved = torch.tensor(["index" in name for name in tree.tip_names])
    assert np.isnan(tips[moved.numpy()]).all()
    q[joint] = 0.0
    with torch.no_grad():
        expected = tree(q)
    np.testing.assert_allclose(tips[~moved.numpy()], expected[~moved].numpy(), rtol=0.0, atol=1e-14)
    assert np.isfinite(jacobian[~moved.numpy()]).all()


@pytest.mark.parametrize("name", ["hand16", "shadow_like", "inspire_like", "hand16 on a free base"])
def test_a_tree_of_vectors_equals_the_differences_of_its_tips(name, generator):
    """``FloatTree.of(tree, vectors)``: its outputs, Jacobian and columns are the tips' differences, and its
    curvature term with the vectors' forces is the tips' with those forces spread onto the tips (+ on the task
    tip, - on the origin)."""
    tree = TREES[name]()
    count = len(tree.tip_names)
    vectors = ((count - 1, 0), (1, None), *((task, task - 1) for task in range(2, count)))
    floats, between = FloatTree.of(tree), FloatTree.of(tree, vectors)
    lower, upper = tree.limits.clamp(-3.0, 3.0).unbind(-1)
    q = (lower + torch.rand(tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)).numpy()
    spread = np.zeros((count, len(vectors)))
    for group, (task, origin) in enumerate(vectors):
        spread[task, group] += 1.0
        if origin is not None:
            spread[origin, group] -= 1.0
    tips, jacobian, columns, axes = floats.kinematics(q)
    got = between.kinematics(q)
    for expected, value in zip((tips, jacobian, columns), got[:3], strict=True):
        np.testing.assert_allclose(value, np.einsum("tg,t...->g...", spread, expected), rtol=0.0, atol=1e-14)
    np.testing.assert_array_equal(got[3], axes)
    np.testing.assert_array_equal(between.tips(q), got[0])
    force = torch.randn(len(vectors), 3, generator=generator, dtype=torch.float64).numpy()
    np.testing.assert_allclose(
        between.curvature(got[2], got[3], force),
        floats.curvature(columns, axes, spread @ force),
        rtol=1e-12,
        atol=1e-14,
    )


def _vectors_of(name: str, count: int) -> tuple[tuple[int, int | None], ...] | None:
    """The vectors between a tree's ``count`` tips that a test case ``name`` names (None: the tips themselves):
    each tip from the one before, each from the first, or every pair (DexPilot's: the rows share fingertips)."""
    if name.endswith(" between its tips"):
        return tuple((task, task - 1) for task in range(1, count))
    if name.endswith(" from its first tip"):
        return tuple((task, None if task == 0 else 0) for task in range(count))
    if name.endswith(" between every pair of its tips"):
        return tuple((task, origin) for origin in range(count) for task in range(origin + 1, count))
    return None


def _base(name: str) -> str:
    for suffix in (" between its tips", " from its first tip", " between every pair of its tips"):
        name = name.removesuffix(suffix)
    return name


VECTOR_CASES = ["shadow_like between its tips", "svh_like from its first tip", "hand16 between every pair of its tips"]


@pytest.mark.parametrize("name", [*TREES, *VECTOR_CASES])
def test_the_generated_gauss_newton_function_equals_the_products_of_the_jacobian(name, generator):
    """``FloatCode.gauss_newton``: the tips, squared distances, J^T diag(rate) r and J^T diag(rate) J over the
    structural nonzeros equal the dense products of ``tips_and_jacobian``'s arrays, whether formed over the outputs'
    own Jacobian or over the tips' (vectors between tips, ``through_tips``); ``FloatTree.products``, counted over the
    structural nonzeros, is at least the count of its form over the entries not zero at random joints (a column
    can vanish there: a tip on a joint's axis) and at most the dense count; the tips' form where it takes fewer
    products (not where every row shares the joints of a palm that moves, shadow_like's wrist)."""
    tree = TREES[_base(name)]()
    vectors = _vectors_of(name, len(tree.tip_names))
    floats = FloatTree.of(tree, vectors)
    lower, upper = tree.limits.clamp(-3.0, 3.0).unbind(-1)
    q = (lower + torch.rand(tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)).numpy()
    tips, jacobian = floats.tips_and_jacobian(q)
    rows = tips.shape[0]
    goal = tips + 0.01 * torch.randn(rows, 3, generator=generator, dtype=torch.float64).numpy()
    weight = torch.rand(rows, generator=generator, dtype=torch.float64).numpy()
    got_tips, squares, losses, gradient, normal = floats.code.gauss_newton(
        q.tolist(), goal.reshape(-1).tolist(), weight.tolist()
    )
    residual, rate = tips - goal, 2.0 * weight
    np.testing.assert_allclose(losses, weight * (residual**2).sum(-1), rtol=1e-14, atol=0.0)
    flat, weights = jacobian.reshape(-1, tree.dof), np.repeat(rate, 3)
    np.testing.assert_array_equal(got_tips, tips)
    np.testing.assert_allclose(squares, (residual**2).sum(-1), rtol=1e-14, atol=0.0)
    np.testing.assert_allclose(gradient, flat.T @ (weights * residual.reshape(-1)), rtol=1e-12, atol=1e-17)
    scale = float(np.abs((flat * weights[:, None]).T @ np.abs(flat)).max())  # the sums' size: rows cancel over tips
    np.testing.assert_allclose(normal, (flat * weights[:, None]).T @ flat, rtol=0.0, atol=1e-14 * scale)
    np.testing.assert_array_equal(normal, normal.T)
    nonzero = (flat != 0.0).sum(-1)
    own = int((nonzero * (nonzero + 3) // 2).sum())
    if floats.code.through_tips:  # the tips' own products once, and those of two tips that share a row
        assert vectors is not None
        per_tip = (FloatTree.of(tree).tips_and_jacobian(q)[1] != 0.0).sum(-1)  # (T, 3)
        pairs = {(min(task, origin), max(task, origin)) for task, origin in vectors if origin is not None}
        named = {tip for row in vectors for tip in row if tip is not None}
        own = sum(int((per_tip[tip] * (per_tip[tip] + 3) // 2).sum()) for tip in named)
        own += sum(int((per_tip[a] * per_tip[b]).sum()) for a, b in pairs)
    assert own <= floats.products <= flat.shape[0] * tree.dof * (tree.dof + 3) // 2
    assert floats.code.through_tips == (vectors is not None and not name.startswith("shadow_like"))  # its palm moves


@pytest.mark.parametrize("huber", [False, True])
@pytest.mark.parametrize("name", [*TREES, *VECTOR_CASES])
def test_the_generated_curvature_equals_the_second_derivatives_of_the_tips(name, huber, generator):
    """The second-order generated Gauss-Newton function's curvature term sum_t f_t . d^2 p_t / dtheta^2 (f_t =
    rate_t r_t its own forces) equals autograd's Hessian of sum_t f_t . p_t with the forces held, ``FloatTree.
    curvature`` of the same forces and, on the tips, the batched ``TreeCurvature``'s, float64: couplings, prismatic
    joints (the gripper, a free base), a tip no joint moves, vectors between tips."""
    from fingerik_torch.solve.least_squares_curvature import tree_curvature

    tree = TREES[_base(name)]()
    vectors = _vectors_of(name, len(tree.tip_names))
    floats = FloatTree.of(tree, vectors)
    lower, upper = tree.limits.clamp(-3.0, 3.0).unbind(-1)
    theta = lower + torch.rand(tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)
    q = theta.numpy()
    tips, _, columns, axes = floats.kinematics(q)
    rows = tips.shape[0]
    goal = tips + 0.05 * torch.randn(rows, 3, generator=generator, dtype=torch.float64).numpy()
    weight = torch.rand(rows, generator=generator, dtype=torch.float64).numpy()
    delta = 0.02
    inputs = (goal.reshape(-1).tolist(), weight.tolist()) + ((delta,) if huber else ())
    curvature = floats.code.gauss_newton_of(huber, False, True)(q.tolist(), *inputs)[-1]
    residual = tips - goal
    rate = weight / np.maximum(np.sqrt((residual**2).sum(-1)), delta) if huber else 2.0 * weight
    force = rate[:, None] * residual
    pairs = [(task, origin) for task, origin in vectors] if vectors is not None else None

    def work(joints):  # sum_t f_t . p_t, the forces held
        points = tree(joints[None])[0]
        if pairs is not None:
            points = torch.stack([points[t] - (0.0 if o is None else points[o]) for t, o in pairs])
        return (torch.from_numpy(force) * points).sum()

    hessian = torch.func.hessian(work)(theta).numpy()
    scale = max(float(np.abs(hessian).max()), 1e-3)
    assert curvature.shape == (tree.dof, tree.dof)
    np.testing.assert_array_equal(curvature, curvature.T)
    np.testing.assert_allclose(curvature, hessian, rtol=0.0, atol=1e-12 * scale)
    np.testing.assert_allclose(curvature, floats.curvature(columns, axes, force), rtol=0.0, atol=1e-14 * scale)
    if vectors is None:  # the batched loop's, samples last
        geometry = tree_curvature(tree, theta[None])
        _, _, pair_columns, world_axes = geometry.kinematics(tree, theta[None])
        batched = geometry.curvature(pair_columns, world_axes, torch.from_numpy(force)[..., None])[..., 0]
        np.testing.assert_allclose(curvature, batched.numpy(), rtol=0.0, atol=1e-14 * scale)


def test_the_generated_and_the_array_gauss_newton_paths_solve_alike(generator, monkeypatch):
    """One tip term on a small hand, one unit and a unit per finger: ``solve_floats`` on the generated
    Gauss-Newton function and on NumPy's products (``GENERATED_PRODUCTS_MAX`` below the tree's) take the same
    iterations to the same joints, tips and statuses."""
    from fingerik_torch.solve import least_squares_floats as floats_path
    from fingerik_torch.solve.least_squares_problem import LeastSquaresSettings, LinkResidual, tip_units, units_of

    tree = load_hand("inspire_like")
    floats = FloatTree.of(tree)
    lower, upper = (limit.numpy() for limit in tree.limits.unbind(-1))
    start = lower + 0.5 * torch.rand(tree.dof, generator=generator, dtype=torch.float64).numpy() * (upper - lower)
    goal = floats.tips(lower + torch.rand(tree.dof, generator=generator, dtype=torch.float64).numpy() * (upper - lower))
    count = goal.shape[0]
    link = LinkResidual(torch.arange(count), None, torch.tensor(goal)[None], torch.ones(1, count))
    split = units_of(tree, [link], tree.dof, torch.device("cpu"))
    assert split.count > 1
    held = np.zeros(tree.dof, dtype=bool)
    limit = floats_path.GENERATED_PRODUCTS_MAX
    settings = LeastSquaresSettings(second_order=False)
    for units, unit in ((None, None), (floats_path.FloatUnits.of(split), tip_units(tree, split).numpy())):
        answers = []
        for most in (limit, -1):
            monkeypatch.setattr(floats_path, "GENERATED_PRODUCTS_MAX", most)
            term = floats_path.tip_term(goal, np.ones(count), 1e-9, unit)
            count_units = 1 if units is None else units.count
            assert (floats_path._Rows.of(floats, [term], False, count_units) is None) == (most < 0)
            answers.append(floats_path.solve_floats(floats, [term], start, lower, upper, held, settings, units))
        generated, arrays = answers
        assert generated.iterations == arrays.iterations > 1
        np.testing.assert_allclose(generated.theta, arrays.theta, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(generated.tips, arrays.tips, rtol=0.0, atol=1e-14)
        assert generated.converged == arrays.converged and generated.met == arrays.met
        np.testing.assert_array_equal(generated.bound, arrays.bound)
        assert abs(generated.cost - arrays.cost) <= 1e-22  # m^2: tips equal to rounding, 1e-10 m from their goals


def test_the_units_largest_values():
    """Each unit's largest (0 for a unit of no joint, NaN where one of its values is), one unit or several."""
    from fingerik_torch.solve.least_squares_floats import FloatUnits
    from fingerik_torch.solve.least_squares_problem import Units

    several = FloatUnits.of(Units.of([0, 1, 0, 2, 1], torch.device("cpu")))
    assert several.largest([1.0, 2.0, 3.0, 0.5, 0.0]) == [3.0, 2.0, 0.5]
    got = several.largest([1.0, float("nan"), 3.0, 0.5, 4.0])
    assert got[0] == 3.0 and got[1] != got[1] and got[2] == 0.5
    one = FloatUnits.of(Units.of([0, 0, 0], torch.device("cpu")))
    assert one.largest([0.0, 2.0, 1.0]) == [2.0]
    assert one.largest([]) == [0.0]
    assert one.largest([float("nan"), 1.0])[0] != one.largest([float("nan"), 1.0])[0]


@pytest.mark.parametrize("second_order", [False, True])
@pytest.mark.parametrize("huber", [None, 0.02])
@pytest.mark.parametrize("several", [False, True])
def test_the_generated_gauss_newton_function_equals_measure_on_vector_huber_and_joint_terms(
    second_order, huber, several, generator
):
    """The generated path (``_evaluate`` with ``_Rows``) of a term on vectors between tips (Huber loss or none) and
    a joint term equals NumPy's ``_measure``: each unit's cost, the gradient, the Gauss-Newton matrix, the tips
    and (second order) the curvature term, one unit and a unit per finger."""
    from fingerik_torch.solve import least_squares_floats as floats_path
    from fingerik_torch.solve.least_squares_problem import (
        JointResidual,
        LinkResidual,
        group_units,
        tip_units,
        units_of,
    )

    tree = load_hand("svh_like")  # coupled joints
    count = len(tree.tip_names)
    # one unit: each tip from the first (the first itself), which joins the fingers; several: the tips themselves
    vectors = tuple((task, None if several or not task else 0) for task in range(count))
    floats = FloatTree.of(tree, vectors)
    lower, upper = tree.limits.unbind(-1)
    q = (lower + torch.rand(tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)).numpy()
    goal = floats.tips(q) + 0.03 * torch.randn(count, 3, generator=generator, dtype=torch.float64).numpy()
    weight = torch.rand(1, count, generator=generator, dtype=torch.float64)
    task = torch.arange(count)
    origin = None if several else torch.tensor([task if origin is None else origin for task, origin in vectors])
    link = LinkResidual(task, origin, torch.tensor(goal)[None], weight, huber=huber)  # on the tree's tips
    joint = JointResidual(torch.tensor(q + 0.1)[None], 0.3)
    split = units_of(tree, [link, joint], tree.dof, torch.device("cpu"))
    assert (split.count > 1) == several
    groups = [group_units(term, split, tip_units(tree, split)) for term in (link, joint)] if several else None
    terms = [LinkResidual(task, None, link.target, weight, huber=huber), joint]  # on the vectors, in order
    arrays = floats_path.float_terms(terms, count, groups)
    units = split.count if several else 1
    rows = floats_path._Rows.of(floats, arrays, second_order, units)
    assert rows is not None and rows.joint is not None and rows.huber == huber
    generated = floats_path._evaluate(floats, arrays, q, second_order, units, rows)
    measured = floats_path._evaluate(floats, arrays, q, second_order, units, None)
    np.testing.assert_allclose(generated[0], measured[0], rtol=1e-13, atol=1e-18)
    for got, expected in zip(generated[1:3], measured[1:3], strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(generated[5], measured[5])
    assert generated[4][0] == measured[4][0]
    if second_order:
        got, expected = (floats_path._curvature(floats, result[3]) for result in (generated, measured))
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)
    else:
        assert generated[3] is None and measured[3] is None


def test_an_online_frame_on_the_generated_function_equals_it_on_numpy_s_products(monkeypatch):
    """A retargeter's frames (vectors between links, a Huber loss, the temporal joint term, second-order steps,
    a unit per finger) on the generated Gauss-Newton function and on ``_measure`` (the products limit below the
    tree's): the same iterations, statuses and joints to rounding."""
    from fingerik_torch.retarget.human import human_motion
    from fingerik_torch.retarget.online import FrameProblem
    from fingerik_torch.retarget.retargeter import Retargeter
    from fingerik_torch.solve import least_squares_floats as floats_path

    retargeter = Retargeter.from_dex_config("inspire_like_vector")
    problem = FrameProblem.of(retargeter, torch.float64)
    assert problem is not None and problem.settings.second_order and problem.units.count > 1
    assert floats_path._Rows.of(problem.tree, problem.terms, True, problem.units.count) is not None
    frames = human_motion("mixed", 12, noise=1e-3, seed=0).keypoints.double().numpy()
    limit = floats_path.GENERATED_PRODUCTS_MAX
    answers = []
    for most in (limit, -1):
        monkeypatch.setattr(floats_path, "GENERATED_PRODUCTS_MAX", most)
        state = retargeter.objective.state(1, torch.device("cpu"))
        state = None if state is None else state.numpy()
        previous, solutions = retargeter.default_initial(torch.float64).numpy(), []
        for frame in frames:
            solution = problem.solve(frame, state, previous)
            previous, state = solution.theta, solution.state
            solutions.append(solution)
        answers.append(solutions)
    assert sum(solution.iterations for solution in answers[0]) > len(frames)
    for generated, measured in zip(*answers, strict=True):
        assert generated.iterations == measured.iterations and generated.converged == measured.converged
        np.testing.assert_allclose(generated.theta, measured.theta, rtol=0.0, atol=1e-12)
        assert abs(generated.cost - measured.cost) <= 1e-12 * max(measured.cost, 1e-30)


def test_dexpilot_s_frames_on_its_vectors_generated_function_equal_them_on_the_tips_spread(monkeypatch):
    """DexPilot's vectors (every fingertip pair and the wrist to each tip: more vectors than links) run on a tree of
    those vectors where its generated Gauss-Newton function serves them, else on the links' tree with the vectors
    as index differences (``_measure``'s spread): the same iterations, statuses and joints to rounding, the pinch
    projection engaging on some frames."""
    from fingerik_torch.retarget.human import human_motion
    from fingerik_torch.retarget.online import FrameProblem
    from fingerik_torch.retarget.retargeter import Retargeter
    from fingerik_torch.solve import least_squares_floats as floats_path

    retargeter = Retargeter.from_dex_config("inspire_like_dexpilot")
    frames = human_motion("mixed", 40, noise=1e-3, seed=0).keypoints.double().numpy()
    answers, pinched = [], []
    for most in (floats_path.GENERATED_PRODUCTS_MAX, -1):
        monkeypatch.setattr(floats_path, "GENERATED_PRODUCTS_MAX", most)
        problem = FrameProblem.of(retargeter, torch.float64)
        assert problem is not None
        vectors = len(retargeter.objective.task_index)
        on_vectors = most >= 0
        assert (problem.tree.tip_frame.shape[0] == vectors) == on_vectors
        assert (floats_path._Rows.of(problem.tree, problem.terms, True, problem.units.count) is not None) == on_vectors
        state = retargeter.objective.state(1, torch.device("cpu")).numpy()
        previous, solutions = retargeter.default_initial(torch.float64).numpy(), []
        for frame in frames:
            solution = problem.solve(frame, state, previous)
            previous, state = solution.theta, solution.state
            solutions.append(solution)
            pinched.append(bool(state.any()))
        answers.append(solutions)
    assert any(pinched) and sum(solution.iterations for solution in answers[0]) > len(frames)
    for generated, measured in zip(*answers, strict=True):
        assert generated.iterations == measured.iterations and generated.converged == measured.converged
        np.testing.assert_allclose(generated.theta, measured.theta, rtol=0.0, atol=1e-12)
        assert abs(generated.cost - measured.cost) <= 1e-12 * max(measured.cost, 1e-30)


def test_the_generated_tally_equals_judge_and_met():
    """``_tally``'s costs, tolerance tests and counted squares equal ``_measure``'s sums and ``_judge``/``_met``: a
    group no joint moves (unit C), one of weight 0, a NaN distance, a unit without groups, a joint term."""
    import itertools

    from fingerik_torch.solve import least_squares_floats as floats_path

    labels, joint_labels, units = [0, 2, 1, 0, 3, 2], [0, 0, 1, 2, 2], 4
    weights = [1.0, 0.5, 0.0, 2.0, 1.0, 1.0]
    losses, joint_losses = [0.1, 0.2, 0.3, 0.4, 0.5, 0.7], [0.01, 0.02, 0.03, 0.04, 0.05]
    for squares, tolerance in itertools.product(([1e-20, 4e-18, 0.3, 1e-19, 2.0, 1e-18], [np.nan] * 6), (1e-9, None)):
        tally = floats_path._tally(
            tuple(labels), tuple(joint_labels), None if tolerance is None else tuple(labels),
            tuple(weight > 0 for weight in weights), units,
        )  # fmt: skip
        costs, met, counted = tally(losses, joint_losses, list(squares), tolerance)
        expected = [0.0] * (units + 1)
        for unit, loss in [*zip(labels, losses, strict=True), *zip(joint_labels, joint_losses, strict=True)]:
            expected[unit] += loss
        judged, unmet, kept = [False] * (units + 1), [False] * (units + 1), []
        if tolerance is not None:
            kept = floats_path._judge(list(squares), weights, labels, tolerance, judged, unmet)
        assert costs == expected[:units]
        assert met == floats_path._met(judged, unmet, units)
        np.testing.assert_array_equal(counted, kept)
    assert floats_path._tally((0, 0), None, (0, 0), (True, True), 1)([1.0, 2.0], None, [0.0, 1.0], 0.5) == (
        [3.0],
        [False],
        [0.0, 1.0],
    )
