"""The tree kernels' two ways of holding their intermediates: written into buffers made once per call where no
derivative is taken, fresh tensors where autograd records the inputs. Both must give the same values to the bit,
and the recorded way its derivatives."""

import math
from pathlib import Path

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.models import model_path

HANDS = Path(__file__).resolve().parent / "hands"
FILES = {
    "coupled_hand": model_path("coupled_hand.urdf"),
    "hand16": model_path("hand16.urdf"),
    "svh_like": HANDS / "svh_like.urdf",
    "gripper": HANDS / "gripper.urdf",  # prismatic joints: the kernels' slide terms
}


def _joints(tree, count, generator):
    lower, upper = tree.limits.clamp(-math.pi, math.pi).unbind(-1)
    return lower + torch.rand(count, tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)


def _passes(tree):
    return {
        "forward": tree,
        "tips_and_entries": tree.tips_and_entries,
        "joint_frames": tree.joint_frames,
    }


@pytest.mark.parametrize("hand", sorted(FILES))
@pytest.mark.parametrize("count", [1, 2, 37])
def test_buffered_and_recorded_passes_agree_to_the_bit(hand, count, generator):
    tree = load_hand(FILES[hand])
    q = _joints(tree, count, generator)
    for name, function in _passes(tree).items():
        with torch.no_grad():
            buffered = function(q)
        recorded = function(q.clone().requires_grad_(True))
        buffered = buffered if isinstance(buffered, tuple) else (buffered,)
        recorded = recorded if isinstance(recorded, tuple) else (recorded,)
        assert all(value.grad_fn is not None for value in recorded), name  # autograd recorded this pass
        for fast, slow in zip(buffered, recorded, strict=True):
            assert torch.equal(fast, slow.detach()), name


@pytest.mark.parametrize("hand", ["svh_like", "gripper"])
def test_gradcheck_joint_frames(hand, generator):
    tree = load_hand(FILES[hand])
    q = _joints(tree, 3, generator).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda joints: tree.joint_frames(joints), (q,))


def test_buffered_pass_leaves_the_tree_constants_alone(generator):
    tree = load_hand(FILES["hand16"])
    before = {name: value.clone() for name, value in tree.state_dict().items()}
    q = _joints(tree, 5, generator)
    with torch.no_grad():
        first = [tree(q), *tree.tips_and_entries(q), *tree.joint_frames(q)]
        again = [tree(q), *tree.tips_and_entries(q), *tree.joint_frames(q)]
        one = tree(q[:1])  # one sample: the first step's point is a fresh tensor, never the tips' offsets
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    assert torch.equal(one, first[0][:1])
    assert all(torch.equal(value, tree.state_dict()[name]) for name, value in before.items())


@pytest.mark.parametrize("hand", sorted(FILES))
def test_forward_mode_derivatives_of_the_kinematics(hand, generator):
    """Under forward-mode AD (``torch.autograd.forward_ad``, ``torch.func.jvp``) the kernels take the recorded
    way: the tips' tangent is J v, and the Jacobian's is its own forward difference."""
    import torch.autograd.forward_ad as forward_ad

    tree = load_hand(FILES[hand])
    q = _joints(tree, 37, generator)
    direction = torch.randn(q.shape, generator=generator, dtype=torch.float64)
    expected = torch.einsum("ntdk,nk->ntd", tree.jacobian(q), direction)
    with forward_ad.dual_level():
        dual = forward_ad.make_dual(q, direction)
        tips = forward_ad.unpack_dual(tree(dual)).tangent
        jacobian = forward_ad.unpack_dual(tree.jacobian(dual)).tangent
    torch.testing.assert_close(tips, expected, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(torch.func.jvp(tree, (q,), (direction,))[1], expected, rtol=0.0, atol=1e-12)
    step = 1e-6
    difference = (tree.jacobian(q + step * direction) - tree.jacobian(q - step * direction)) / (2 * step)
    torch.testing.assert_close(jacobian, difference, rtol=0.0, atol=1e-6)
