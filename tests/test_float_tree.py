"""The NumPy path's kinematics (``least_squares_floats.FloatTree``) against the tree's own, on every bundled hand,
a prismatic joint and a free base; its positive definite solve."""

from pathlib import Path

import numpy as np
import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.model.tree import KinematicTree
from fingerik_torch.retarget.free_base import free_base_robot
from fingerik_torch.solve.least_squares_floats import FloatTree, _cholesky_solve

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
    assert _cholesky_solve(indefinite, rhs) is None
    assert _cholesky_solve(np.zeros((0, 0)), np.zeros(0)).shape == (0,)
