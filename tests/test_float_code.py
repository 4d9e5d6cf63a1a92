"""The generated kinematics (``float_code``) of a small random tree against a direct product of its joints'
transforms: its joint frames turned so that each axis is z (``_along_z``), tilted origins and axes, parallel and
antiparallel axes, a prismatic joint with a child and a coupled joint."""

import numpy as np
import pytest
import torch

from fingerik_torch.solve.float_code import JointCode, _along_z, _cost, compile_kinematics


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rot(axis, angle) (Rodrigues), ``axis`` of length 1."""
    skew = np.cross(np.eye(3), axis)
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * skew @ skew


def _random_rotation(generator: torch.Generator) -> np.ndarray:
    axis = torch.randn(3, generator=generator, dtype=torch.float64).numpy()
    return _rotation(axis / np.linalg.norm(axis), float(torch.rand(1, generator=generator)) * 6.0)


def _tree(generator: torch.Generator) -> tuple[list[JointCode], list[tuple[int, np.ndarray]], int]:
    """Seven joints: 0 tilted on the root; 1 below 0 parallel to it (coupled to joint 0's angle); 2 below 1
    antiparallel to it; 3 below 0 not parallel; 4 below 3 prismatic; 5 below 4 along x from no rotation; 6 along z
    on the root. Tips on 2, 3, 5, 6 and the root."""

    def unit() -> np.ndarray:
        vector = torch.randn(3, generator=generator, dtype=torch.float64).numpy()
        return vector / np.linalg.norm(vector)

    def offset() -> np.ndarray:
        return 0.05 * torch.randn(3, generator=generator, dtype=torch.float64).numpy()

    rotations = [_random_rotation(generator) for _ in range(4)]
    first = unit()
    parallel = rotations[1].T @ first  # R0 a = the parent's a
    antiparallel = -(rotations[2].T @ parallel)
    specs = [  # parent, R0, a, revolute
        (-1, rotations[0], first, True),
        (0, rotations[1], parallel, True),
        (1, rotations[2], antiparallel, True),
        (0, rotations[3], unit(), True),
        (3, _random_rotation(generator), unit(), False),
        (4, np.eye(3), np.array([1.0, 0.0, 0.0]), True),
        (-1, np.eye(3), np.array([0.0, 0.0, 1.0]), True),
    ]
    dof = 6
    couplings = [np.eye(dof)[0], 1.5 * np.eye(dof)[0], *np.eye(dof)[1:]]
    biases = [0.0, 0.1, 0.0, -0.2, 0.0, 0.3, 0.0]
    joints = [
        JointCode(parent, rotation, offset(), axis, revolute, coupling, bias)
        for (parent, rotation, axis, revolute), coupling, bias in zip(specs, couplings, biases, strict=True)
    ]
    tips = [(2, offset()), (3, offset()), (5, offset()), (6, offset()), (-1, offset())]
    return joints, tips, dof


def _direct_tips(joints: list[JointCode], tips: list[tuple[int, np.ndarray]], theta: np.ndarray) -> np.ndarray:
    """``(T, 3)`` the tips from the product of the joints' transforms in their own frames."""
    rotations, origins = [], []
    for joint in joints:
        above, start = (
            (np.eye(3), np.zeros(3)) if joint.parent < 0 else (rotations[joint.parent], origins[joint.parent])
        )
        q = joint.coupling @ theta + joint.bias
        if joint.revolute:
            rotations.append(above @ joint.rotation @ _rotation(joint.axis, q))
            origins.append(start + above @ joint.translation)
        else:
            rotations.append(above @ joint.rotation)
            origins.append(start + above @ (joint.translation + q * joint.rotation @ joint.axis))
    return np.array([offset if frame < 0 else origins[frame] + rotations[frame] @ offset for frame, offset in tips])


@pytest.mark.parametrize("seed", range(4))
def test_the_turned_frames_give_the_tree_s_tips_and_jacobian(seed):
    """The generated tips equal the direct product's, the Jacobian its central differences; each turned axis is z,
    a joint parallel to its parent turns by exactly the identity, one not parallel by at most 4 entries that are
    not 0 or +-1 (its parent's x along their common normal), one along the root's z by the identity."""
    generator = torch.Generator().manual_seed(seed)
    joints, tips, dof = _tree(generator)
    code = compile_kinematics(joints, tips, dof)
    turned, _ = _along_z(joints, tips)
    assert all(np.array_equal(joint.axis, [0.0, 0.0, 1.0]) for joint in turned)
    for joint in turned:
        np.testing.assert_allclose(joint.rotation.T @ joint.rotation, np.eye(3), rtol=0.0, atol=1e-15)
    assert np.array_equal(turned[1].rotation, np.eye(3)) and np.array_equal(turned[6].rotation, np.eye(3))
    assert _cost(turned[3].rotation)[0] <= 4
    for _ in range(3):
        theta = (2.0 * torch.rand(dof, generator=generator, dtype=torch.float64) - 1.0).numpy()
        got_tips, jacobian = code.tips_and_jacobian(theta.tolist())
        np.testing.assert_allclose(got_tips, _direct_tips(joints, tips, theta), rtol=0.0, atol=1e-15)
        np.testing.assert_array_equal(code.tips(theta.tolist())[0], got_tips)
        step = 1e-6
        for d in range(dof):
            shift = step * np.eye(dof)[d]
            difference = _direct_tips(joints, tips, theta + shift) - _direct_tips(joints, tips, theta - shift)
            np.testing.assert_allclose(jacobian[..., d], difference / (2.0 * step), rtol=0.0, atol=1e-9)
