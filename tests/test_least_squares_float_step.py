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


@pytest.mark.parametrize("size", [1, 2, 3, 5, 7, 8])
def test_block_solver_solves_definite_systems_as_lapack_and_refuses_the_others(size):
    generator = np.random.default_rng(size)
    for _ in range(20):
        system = _definite(generator, size)
        rhs = generator.standard_normal(size)
        solver = lsf._block_solver(tuple(range(size)))
        solved = solver(system.tolist(), rhs.tolist(), [0.0] * size)
        assert solved is not None
        np.testing.assert_allclose(solved, np.linalg.solve(system, rhs), rtol=1e-9, atol=1e-12)
        shape = generator.standard_normal(size)
        indefinite = system - 3.0 * (shape @ system @ shape) / (shape @ shape) ** 2 * np.outer(shape, shape)
        with pytest.raises(np.linalg.LinAlgError):
            np.linalg.cholesky(indefinite)
        assert solver(indefinite.tolist(), rhs.tolist(), [0.0] * size) is None
        shift = generator.uniform(0.0, 1.0, size)  # on the diagonal, as the damping's
        np.testing.assert_allclose(
            solver(system.tolist(), rhs.tolist(), shift.tolist()),
            np.linalg.solve(system + np.diag(shift), rhs),
            rtol=1e-9,
            atol=1e-12,
        )
    assert lsf._block_solver((0,))([[float("nan")]], [1.0], [0.0]) is None
    spread = lsf._block_solver((2, 0))  # the block of joints 2 and 0 of a larger system, in that order
    system = _definite(generator, 3)
    np.testing.assert_allclose(
        spread(system.tolist(), [1.0, 2.0], [0.0, 0.0]), np.linalg.solve(system[np.ix_([2, 0], [2, 0])], [1.0, 2.0])
    )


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
            held.tolist(), 4, joint_scale, [joints.tolist() for joints in unit_joints], active,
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
