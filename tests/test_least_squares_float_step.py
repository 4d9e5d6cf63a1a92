"""The one-sample core's step of units of up to ``FLOAT_BLOCK_MAX`` joints on Python floats (``_step_floats``,
``_block_solver``) against NumPy's LAPACK: the solve, the positive definiteness test, and the step of each unit
(its damping shift, Gauss-Newton fallback, held joints and projection passes) against ``_step`` on that unit's
block alone."""

import numpy as np
import pytest

from fingerik_torch.solve import least_squares_floats as lsf


def _definite(generator: np.random.Generator, size: int) -> np.ndarray:
    rows = generator.standard_normal((size + 2, size))
    return rows.T @ rows


def _shifted(system: np.ndarray, joints: list[int], mu: float, joint_scale: bool) -> np.ndarray:
    """The block of ``system`` on ``joints`` with its damping shifts (``_damping_shifts``) on the diagonal."""
    block = system[np.ix_(joints, joints)]
    diagonal = np.diag(system)[joints]
    mean = float(diagonal.mean())
    return block + np.diag(lsf._damping_shifts(mu, mean, diagonal.tolist(), joint_scale))


@pytest.mark.parametrize("size", [1, 2, 3, 5, 7, 8])
@pytest.mark.parametrize("joint_scale", [False, True])
def test_block_solver_solves_definite_systems_as_lapack_and_refuses_the_others(size, joint_scale):
    generator = np.random.default_rng(size + 10 * joint_scale)
    joints = list(range(size))
    solver = lsf._block_solver(tuple(joints), joint_scale)
    for _ in range(20):
        system = _definite(generator, size)
        gradient = generator.standard_normal(size)
        for mu in (0.0, float(generator.uniform(1e-4, 1.0))):  # mu 0: the shift is eps (the floor)
            solved = solver(system.tolist(), gradient.tolist(), np.diag(system).tolist(), mu)
            assert solved is not None
            expected = np.linalg.solve(_shifted(system, joints, mu, joint_scale), -gradient)
            np.testing.assert_allclose(solved, expected, rtol=1e-9, atol=1e-12)
        shape = generator.standard_normal(size)
        indefinite = system - 3.0 * (shape @ system @ shape) / (shape @ shape) ** 2 * np.outer(shape, shape)
        with pytest.raises(np.linalg.LinAlgError):
            np.linalg.cholesky(_shifted(indefinite, joints, 0.0, joint_scale))
        assert solver(indefinite.tolist(), gradient.tolist(), np.diag(indefinite).tolist(), 0.0) is None
    assert lsf._block_solver((0,), joint_scale)([[float("nan")]], [1.0], [1.0], 0.0) is None
    spread = lsf._block_solver((2, 0), joint_scale)  # the block of joints 2 and 0 of a larger system, in that order
    system = _definite(generator, 3)
    gradient = generator.standard_normal(3)
    np.testing.assert_allclose(
        spread(system.tolist(), gradient.tolist(), np.diag(system).tolist(), 0.1),
        np.linalg.solve(_shifted(system, [2, 0], 0.1, joint_scale), -gradient[[2, 0]]),
    )
    assert lsf._block_solver((), joint_scale)(system.tolist(), gradient.tolist(), np.diag(system).tolist(), 0.1) == []


@pytest.mark.parametrize("sizes", [[1, 2, 3, 2], [4, 7, 1], [8, 5]])
@pytest.mark.parametrize("joint_scale", [False, True])
def test_step_of_units_on_floats_is_each_units_lapack_step(joint_scale, sizes):
    assert max(sizes) <= lsf.FLOAT_BLOCK_MAX
    generator = np.random.default_rng(7 + joint_scale + 10 * len(sizes) + sizes[0])
    labels = np.repeat(np.arange(len(sizes)), sizes)
    dof = labels.size
    unit_joints = [np.flatnonzero(labels == unit) for unit in range(len(sizes))]
    kinds = {"definite": 0, "indefinite": 0, "held": 0, "crossed": 0}
    for trial in range(60):
        normal = np.zeros((dof, dof))
        curvature = np.zeros((dof, dof))
        for joints in unit_joints:
            block = np.ix_(joints, joints)
            normal[block] = _definite(generator, joints.size)
            shape = generator.standard_normal((joints.size, joints.size))
            curvature[block] = -(0.05 if trial % 2 else 2.0) * shape @ shape.T
        gradient = generator.standard_normal(dof)
        theta = generator.uniform(-0.5, 0.5, dof)
        width = 0.05 if trial % 3 == 0 else 10.0  # narrow bounds: steps cross them (the projection passes)
        lower, upper = theta - generator.uniform(0, width, dof), theta + generator.uniform(0, width, dof)
        held = generator.random(dof) < 0.2
        damping = generator.uniform(1e-4, 1e-1, len(sizes)).tolist()
        active = [trial % 4 != 1 or unit != 1 for unit in range(len(sizes))]
        with_curvature = None if trial % 5 == 4 else curvature
        candidate = lsf._step_floats(
            normal, with_curvature, gradient.tolist(), theta.tolist(), lower.tolist(), upper.tolist(), damping,
            held.tolist(), 4, lsf._unit_steps(tuple(tuple(joints.tolist()) for joints in unit_joints), joint_scale),
            active,
        )  # fmt: skip
        for unit, joints in enumerate(unit_joints):
            if not active[unit]:
                np.testing.assert_array_equal(candidate[joints], theta[joints])
                continue
            block = np.ix_(joints, joints)
            with np.errstate(invalid="ignore"):
                expected = lsf._step(
                    normal[block], None if with_curvature is None else curvature[block], gradient[joints],
                    theta[joints], lower[joints], upper[joints], damping[unit], held[joints], 4, joint_scale,
                )  # fmt: skip
            np.testing.assert_allclose(candidate[joints], expected, rtol=0, atol=1e-12)
            free = ~held[joints]
            model = normal[block] + (0 if with_curvature is None else curvature[block])
            definite = np.all(np.linalg.eigvalsh(model[np.ix_(free, free)] + 1e-3 * np.eye(free.sum())) > 0)
            kinds["definite" if definite else "indefinite"] += 1
            kinds["held"] += bool(held[joints].any())
            kinds["crossed"] += bool(np.any((expected == lower[joints]) | (expected == upper[joints])) and free.any())
            np.testing.assert_array_equal(candidate[joints][~free], theta[joints][~free])
    assert min(kinds.values()) > 0, kinds  # every case met


def test_damping_shifts_scale_each_joint_by_its_own_diagonal_floored_at_a_share_of_the_mean():
    mu, mean = 0.01, 2.0
    least = lsf.JOINT_SCALE_MIN * mean
    entries = [least / 2, least, 3.0, float("nan")]
    scaled = lsf._damping_shifts(mu, mean, entries, True)
    eps = np.finfo(np.float64).eps
    expected = [mu * (max(entry, least) + eps * mean + eps) for entry in entries[:3]]
    assert scaled[:3] == expected and scaled[0] == scaled[1] < scaled[2]
    assert scaled[3] != scaled[3]  # a NaN diagonal entry stays NaN (the factorization then refuses the block)
    assert lsf._damping_shifts(mu, mean, entries, False) == [mu * mean + eps] * len(entries)
    assert lsf._damping_shifts(mu, mean, [], True) == []


@pytest.mark.parametrize("joint_scale", [False, True])
def test_the_units_first_passes_in_one_function_equal_the_unit_by_unit_step(joint_scale):
    """``_unit_steps``' straight-line first passes give the candidate joints bit for bit of the step made unit by unit
    from the start (every active unit left to ``_step_floats``' own passes): held joints, crossed bounds and blocks not
    positive definite (their first solves handed on), units not active among the trials."""
    generator = np.random.default_rng(3 + joint_scale)
    sizes = [1, 3, 2, 6]
    labels = np.repeat(np.arange(len(sizes)), sizes)
    dof = labels.size
    joints = tuple(tuple(np.flatnonzero(labels == unit).tolist()) for unit in range(len(sizes)))
    steps = lsf._unit_steps(joints, joint_scale)
    one_by_one = lsf._UnitSteps(
        joints, joint_scale, lambda *args: ([unit for unit, on in enumerate(args[7]) if on], {})
    )
    fast, crossed, indefinite = 0, 0, 0  # units stepped by the first passes, first solves handed on
    for trial in range(80):
        normal = np.zeros((dof, dof))
        for unit_joints in joints:
            block = np.ix_(unit_joints, unit_joints)
            shape = generator.standard_normal((len(unit_joints), len(unit_joints)))
            normal[block] = shape @ shape.T * (1.0 if trial % 7 else -1.0)
        curvature = None if trial % 3 else 0.3 * normal
        theta = generator.uniform(-0.5, 0.5, dof)
        width = 0.05 if trial % 4 == 0 else 10.0
        lower, upper = theta - generator.uniform(0, width, dof), theta + generator.uniform(0, width, dof)
        held = (generator.random(dof) < 0.1).tolist()
        active = [trial % 5 != 1 or unit != 2 for unit in range(len(sizes))]
        args = (generator.standard_normal(dof).tolist(), theta.tolist(), lower.tolist(), upper.tolist())
        damping = generator.uniform(1e-4, 1e-1, len(sizes)).tolist()
        got, expected = (
            lsf._step_floats(normal, curvature, *args, damping, held, 4, units, active) for units in (steps, one_by_one)
        )
        np.testing.assert_array_equal(got, expected)
        model = (normal if curvature is None else normal + curvature).tolist()
        left, tried = steps.first(
            model, args[0], np.diag(normal).tolist(), damping, *args[1:], active, held, list(theta)
        )
        fast += sum(active) - len(left)
        crossed += sum(solve is not None for solve in tried.values())
        indefinite += sum(solve is None for solve in tried.values())
    assert 0 < fast < 80 * len(sizes) and crossed > 0 and indefinite > 0
