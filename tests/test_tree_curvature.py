"""``TreeCurvature``'s samples-last kinematics against autograd of the tree's forward kinematics, and the
retargeter's blocked exact derivatives against one pass."""

from pathlib import Path

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.retarget import retargeter as retargeter_module
from fingerik_torch.solve.least_squares_curvature import tree_curvature

from conftest import tip_vectors

GRIPPER = Path(__file__).parent / "hands" / "gripper.urdf"


@pytest.mark.parametrize("tips", [None, ["palm", "finger_proximal", "finger_tip", "hook_tip"]])
def test_kinematics_equal_autograd(tips):
    """Tips, Jacobian entries (a zero row last), the pairs' columns dp_t/dq_j and the world axes of a tree with a
    prismatic joint, a mimic joint with an offset, fixed joints and intermediate links as tips, float64."""
    tree = load_hand(str(GRIPPER)) if tips is None else load_hand(str(GRIPPER)).with_tips(tips)
    lower, upper = tree.limits.clamp(-2.0, 2.0).unbind(-1)
    generator = torch.Generator().manual_seed(11)
    theta = lower + torch.rand(5, tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)
    geometry = tree_curvature(tree, theta)
    tips_out, entries, columns, axes = geometry.kinematics(tree, theta)
    count, links = theta.shape[0], len(tree.tip_names)
    torch.testing.assert_close(tips_out.permute(2, 0, 1), tree(theta), rtol=0.0, atol=1e-14)
    assert entries.shape == (len(geometry.entry_places) + 1, count) and bool((entries[-1] == 0).all())
    expected = torch.func.vmap(torch.func.jacrev(tree))(theta)  # (N, T, 3, D)
    torch.testing.assert_close(geometry.dense(entries, links), expected, rtol=0.0, atol=1e-13)
    zeros = torch.ones(links * 3 * tree.dof, dtype=torch.bool)
    zeros[geometry.entries] = False
    assert bool((expected.reshape(count, -1)[:, zeros] == 0).all())  # the entries left out are zero
    # the columns: the tips' derivatives in the moving joints (numbered as the joint frames), couplings bypassed
    by_frame = torch.argsort(tree.file_order)  # joint frame -> its full joint

    def tips_at(moving):  # (n,) -> (T, 3), through the tree's own kernel
        angle = torch.cat((moving, moving.new_zeros(1)))[:, None]  # the padding joint last
        return tree._tips_at(torch.sin(angle), 1.0 - torch.cos(angle), angle * tree.prismatic[:, None])[..., 0]

    moving = tree.joints(theta)[:, by_frame]
    full = torch.func.vmap(torch.func.jacrev(tips_at))(moving)  # (N, T, 3, n)
    pairs = full[:, geometry.pair_tip, :, geometry.pair_joint]  # (P, N, 3): the indexed dimensions first
    torch.testing.assert_close(columns.permute(0, 2, 1), pairs, rtol=0.0, atol=1e-13)
    # the axes: a revolute joint's column is its world axis across the lever, a prismatic joint's is its axis
    revolute = geometry.revolute[:, 0, 0] > 0
    assert bool((axes[~revolute] == 0).all())
    torch.testing.assert_close(axes[revolute].norm(dim=1), torch.ones_like(axes[revolute][:, 0]))


def _random_frames(tree, count, seed):
    """``count`` joint vectors uniform inside ``tree``'s limits ``(count, D)``, keypoints ``(count, 21, 3)`` of a
    few centimetres and the generator that drew them (float64)."""
    generator = torch.Generator().manual_seed(seed)
    lower, upper = tree.limits.unbind(-1)
    theta = lower + torch.rand(count, tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)
    keypoints = torch.randn(count, 21, 3, generator=generator, dtype=torch.float64) * 0.05
    return theta, keypoints, generator


def test_blocked_exact_derivatives_equal_one_pass(coupled_hand, monkeypatch):
    """The implicit gradient's cost gradient and exact Hessian in blocks of frames equal one pass over all frames."""
    retargeter = tip_vectors(coupled_hand)
    count = 7
    theta, keypoints, _ = _random_frames(coupled_hand, count, seed=4)
    valid = torch.ones(count, dtype=torch.bool)
    terms = retargeter.objective.terms(keypoints, valid, retargeter.objective.state(count, keypoints.device))
    whole = [value.detach() for value in retargeter._cost_derivatives(terms, theta)]
    monkeypatch.setattr(retargeter_module, "DERIVATIVE_BLOCK", 3)
    blocked = [value.detach() for value in retargeter._cost_derivatives(terms, theta)]
    for one, other in zip(whole, blocked, strict=True):
        torch.testing.assert_close(other, one, rtol=1e-12, atol=1e-15)


def test_curvature_blocks_equal_the_dense_curvature(coupled_hand):
    """The curvature folded into the units' blocks equals the blocks of the dense ``(D, D, N)`` one, which is zero
    between units."""
    from fingerik_torch.solve.least_squares import units_of

    retargeter = tip_vectors(coupled_hand)
    count = 6
    theta, keypoints, generator = _random_frames(coupled_hand, count, seed=8)
    terms = retargeter.objective.terms(keypoints, torch.ones(count, dtype=torch.bool), None)
    tree = retargeter.model
    units = units_of(tree, terms, tree.dof, theta.device)
    assert units.count > 1
    geometry = tree_curvature(tree, theta)
    _, _, columns, axes = geometry.kinematics(tree, theta)
    force = torch.randn(len(tree.tip_names), 3, count, generator=generator, dtype=torch.float64)
    dense = geometry.curvature(columns, axes, force)
    same = units.joint_unit[:, None] == units.joint_unit[None, :]
    assert bool((dense[~same] == 0).all()) and float(dense[same].abs().max()) > 0
    blocks = geometry.curvature_blocks(columns, axes, force, units)
    for block, joints in zip(blocks, units.blocks, strict=True):
        torch.testing.assert_close(block, dense[joints[:, None, :], joints[None, :, :]], rtol=1e-14, atol=0.0)
