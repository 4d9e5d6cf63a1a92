"""KinematicTree: FK against a numpy reference and pytorch-kinematics, the Jacobian against jacrev and central
differences, the paper's finger and hand as trees, dtypes, batch shapes, torch.func, learnable coupling."""

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.linalg import expm

from fingerik_torch import INDEX, CoupledFinger, FingerSpec, KinematicModel, KinematicTree, PlanarHand, load_hand
from fingerik_torch.models import model_path
from fingerik_torch.urdf import parse_urdf

from conftest import cuda

HANDS = Path(__file__).resolve().parent / "hands"
FILES = {
    "coupled_hand": model_path("coupled_hand.urdf"),
    "hand16": model_path("hand16.urdf"),
    "svh_like": HANDS / "svh_like.urdf",
    "gripper": HANDS / "gripper.urdf",
    "index": model_path("index.urdf"),
}
SHAPES = [(), (7,), (3, 4)]


def random_q(tree, shape, generator, dtype=torch.float64):
    """Joint values inside the limits (within +-pi where there are none)."""
    lower, upper = tree.limits.clamp(-math.pi, math.pi).unbind(-1)
    unit = torch.rand(*shape, tree.dof, generator=generator, dtype=torch.float64)
    return (lower + unit * (upper - lower)).to(dtype)


# an independent reference: numpy products of the origin and axis-angle matrices ------------------
def _numbers(element, key, default):
    return np.array([float(v) for v in (default if element is None else element.get(key, default)).split()])


def _rotation(axis, angle):
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return expm(angle * skew)  # the matrix exponential, not Rodrigues' formula


def _origin(element):
    roll, pitch, yaw = _numbers(element, "rpy", "0 0 0")
    matrix = np.eye(4)
    matrix[:3, :3] = _rotation([0, 0, 1], yaw) @ _rotation([0, 1, 0], pitch) @ _rotation([1, 0, 0], roll)
    matrix[:3, 3] = _numbers(element, "xyz", "0 0 0")
    return matrix


def reference_tips(path, q_independent, independent, tips):
    """Tip positions (T, 3) by walking the file's joints with numpy; the mimic tags resolved recursively."""
    robot = ET.parse(path).getroot()
    joints = {joint.get("name"): joint for joint in robot.findall("joint")}
    values = dict(zip(independent, q_independent, strict=True))

    def value(name):
        mimic = joints[name].find("mimic")
        if mimic is None:
            return values[name]
        return float(mimic.get("multiplier", "1")) * value(mimic.get("joint")) + float(mimic.get("offset", "0"))

    by_child = {joint.find("child").get("link"): joint for joint in joints.values()}
    result = []
    for tip in tips:
        pose, link = np.eye(4), tip
        while link in by_child:
            joint = by_child[link]
            local = _origin(joint.find("origin"))
            kind = joint.get("type")
            if kind != "fixed":
                axis = _numbers(joint.find("axis"), "xyz", "1 0 0")
                axis = axis / np.linalg.norm(axis)
                motion = np.eye(4)
                if kind == "prismatic":
                    motion[:3, 3] = axis * value(joint.get("name"))
                else:
                    motion[:3, :3] = _rotation(axis, value(joint.get("name")))
                local = local @ motion
            pose = local @ pose
            link = joint.find("parent").get("link")
        result.append(pose[:3, 3])
    return np.array(result)


@pytest.mark.parametrize("name", FILES)
def test_fk_matches_the_numpy_reference(name, generator):
    tree = load_hand(FILES[name])
    q = random_q(tree, (5,), generator)
    tips = tree(q)
    for row in range(5):
        expected = reference_tips(FILES[name], q[row].tolist(), tree.joint_names, tree.tip_names)
        np.testing.assert_allclose(tips[row].numpy(), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", ["coupled_hand", "hand16", "svh_like"])
def test_fk_matches_pytorch_kinematics_with_the_coupling_applied_by_hand(name, generator):
    import pytorch_kinematics as pk

    text = re.sub(r"<transmission.*</transmission>", "", FILES[name].read_text(), flags=re.S)  # pk cannot read it
    chain = pk.build_chain_from_urdf(text.encode()).to(dtype=torch.float64)
    tree = load_hand(FILES[name])
    q = random_q(tree, (20,), generator)
    by_name = dict(zip(tree.full_joint_names, tree.joints(q).unbind(-1), strict=True))
    q_pk = torch.stack([by_name[joint] for joint in chain.get_joint_parameter_names()], dim=-1)
    frames = chain.forward_kinematics(q_pk)
    expected = torch.stack([frames[tip].get_matrix()[:, :3, 3] for tip in tree.tip_names], dim=1)
    torch.testing.assert_close(tree(q), expected, rtol=0, atol=1e-7)  # pk rounds the file's origins to float32


def test_the_coupling_is_honoured(generator):
    """The mimic joints follow their leaders: tips differ from those with the mimic joints held at 0."""
    tree = load_hand(FILES["svh_like"])
    q = random_q(tree, (), generator)
    full = dict(zip(tree.full_joint_names, tree.joints(q).tolist(), strict=True))
    assert full["pinky_spread"] == 2 * full["ring_spread"]  # one actuator drives three fingers
    assert full["index_spread"] == 0.5 * full["ring_spread"]
    assert full["pinky_distal_joint"] == 1.3588 * full["ring_proximal_joint"]  # a chain across two fingers
    hand = load_hand(FILES["coupled_hand"])
    full = dict(zip(hand.full_joint_names, hand.joints(random_q(hand, (), generator)).tolist(), strict=True))
    assert full["index_intermediate_joint"] == pytest.approx(1.06 * full["index_proximal_joint"] - 0.045, abs=1e-15)
    expected = 0.5 * (1.33 * full["thumb_pitch_joint"]) + 0.02
    assert full["thumb_distal_joint"] == pytest.approx(expected, abs=1e-15)


# the Jacobian ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", FILES)
def test_jacobian_matches_jacrev_and_central_differences(name, generator):
    tree = load_hand(FILES[name])
    q = random_q(tree, (4,), generator)
    jacobian = tree.jacobian(q)
    assert jacobian.shape == (4, len(tree.tip_names), 3, tree.dof)
    torch.testing.assert_close(jacobian, torch.vmap(torch.func.jacrev(tree))(q), rtol=0, atol=1e-14)
    step = 1e-6
    eye = torch.eye(tree.dof, dtype=torch.float64)
    differences = torch.stack([(tree(q + step * e) - tree(q - step * e)) / (2 * step) for e in eye], dim=-1)
    torch.testing.assert_close(jacobian, differences, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", sorted(FILES))
def test_tips_and_entries_are_the_tips_and_the_jacobian(name, generator):
    """The one-pass tips and Jacobian entries equal ``tree(q)`` and ``tree.jacobian(q)``; the other entries are 0."""
    tree = load_hand(FILES[name])
    q = random_q(tree, (3, 4), generator)
    tips, entries = tree.tips_and_entries(q)
    jacobian = tree.jacobian(q).flatten(-3)  # (3, 4, T 3 D)
    assert entries.shape == (3, 4, tree.jacobian_entries.numel())
    torch.testing.assert_close(tips, tree(q), rtol=0, atol=1e-12)
    torch.testing.assert_close(entries, jacobian[..., tree.jacobian_entries], rtol=0, atol=1e-12)
    others = torch.ones(jacobian.shape[-1], dtype=torch.bool).index_fill(0, tree.jacobian_entries, False)
    assert not jacobian[..., others].any()


def test_gradcheck_tips_and_entries_with_a_learnable_coupling(generator):
    """Differentiable in q, and in the mimic multipliers as the derivative of ``tree``'s own Jacobian is."""
    tree = load_hand(FILES["svh_like"], learnable=True)
    q = random_q(tree, (2,), generator).requires_grad_()
    assert torch.autograd.gradcheck(tree.tips_and_entries, (q,))
    multiplier = tree.coupling.multiplier
    ours = torch.autograd.grad(tree.tips_and_entries(q)[1].square().sum(), multiplier)[0]
    reference = torch.vmap(torch.func.jacrev(tree))(q).flatten(-3)[..., tree.jacobian_entries]
    expected = torch.autograd.grad(reference.square().sum(), multiplier)[0]
    assert expected.abs().sum() > 0
    torch.testing.assert_close(ours, expected, rtol=0, atol=1e-10)


def test_gradcheck_forward_jacobian_and_frames(generator):
    tree = load_hand(FILES["gripper"])
    q = random_q(tree, (2,), generator).requires_grad_()
    assert torch.autograd.gradcheck(tree, (q,))
    assert torch.autograd.gradcheck(tree.jacobian, (q,))
    assert torch.autograd.gradcheck(tree.frames, (q,))


# shapes, dtypes, devices -------------------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_batch_shapes(shape, generator):
    tree = load_hand(FILES["coupled_hand"])
    q = random_q(tree, shape, generator)
    tips, jacobian, joints, frames = tree(q), tree.jacobian(q), tree.joints(q), tree.frames(q)
    assert tips.shape == (*shape, 5, 3) and jacobian.shape == (*shape, 5, 3, 6)
    assert joints.shape == (*shape, 12) and frames.shape == (*shape, len(tree.link_names), 4, 4)
    flat = q.reshape(-1, 6)
    torch.testing.assert_close(tips.reshape(-1, 5, 3), tree(flat), rtol=0, atol=0)
    torch.testing.assert_close(jacobian.reshape(-1, 5, 3, 6), tree.jacobian(flat), rtol=0, atol=0)


def test_large_batches_in_blocks_give_the_same_answer(generator):
    """On the CPU, N above a block (2^14 float64 samples for the tips, 4096 for the rest) runs block by block."""
    tree = load_hand(FILES["gripper"])
    q = random_q(tree, (20_000,), generator)
    parts = (q[:7], q[7:16_390], q[16_390:])
    for function in (tree, tree.jacobian, tree.frames):
        expected = torch.cat([function(part) for part in parts])
        torch.testing.assert_close(function(q), expected, rtol=0, atol=1e-15)


def test_empty_batch():
    tree = load_hand(FILES["hand16"])
    assert tree(torch.zeros(0, 16, dtype=torch.float64)).shape == (0, 4, 3)
    assert tree.jacobian(torch.zeros(3, 0, 16, dtype=torch.float64)).shape == (3, 0, 4, 3, 16)


def test_frames_hold_the_tips_and_rotations(generator):
    tree = load_hand(FILES["gripper"])
    q = random_q(tree, (6,), generator)
    frames = tree.frames(q)
    tips = [tree.link_names.index(tip) for tip in tree.tip_names]
    torch.testing.assert_close(frames[:, tips, :3, 3], tree(q), rtol=0, atol=1e-15)
    rotation = frames[..., :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(rotation)
    torch.testing.assert_close(rotation @ rotation.transpose(-1, -2), eye, rtol=0, atol=1e-14)
    assert torch.all(frames[..., 3, :] == torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))
    root = tree.link_names.index("world")
    assert torch.equal(frames[:, root], torch.eye(4, dtype=torch.float64).expand(6, 4, 4))


@pytest.mark.parametrize("storage", [torch.float64, torch.float32], ids=str)
def test_float32_and_float64(storage, generator):
    reference = load_hand(FILES["coupled_hand"])
    tree = load_hand(FILES["coupled_hand"], dtype=storage)
    q = random_q(tree, (3, 4), generator)
    for dtype in (torch.float32, torch.float64):
        tips, jacobian = tree(q.to(dtype)), tree.jacobian(q.to(dtype))
        assert tips.dtype == jacobian.dtype == dtype
        atol = 1e-15 if dtype == storage == torch.float64 else 1e-6
        torch.testing.assert_close(tips.double(), reference(q), rtol=0, atol=atol)
        torch.testing.assert_close(jacobian.double(), reference.jacobian(q), rtol=0, atol=atol)


def test_origins_keep_float64_digits():
    """The file's numbers are not rounded to float32 on the way (pytorch-kinematics' parser rounds them)."""
    text = model_path("index.urdf").read_text().replace('xyz="0.05 0 0"', 'xyz="0.0500000001 0 0"')
    tip = KinematicTree(parse_urdf(text))(torch.zeros(2, dtype=torch.float64))[0, 0]
    assert abs(tip.item() - (0.0500000001 + 0.03 + 0.025)) < 1e-16  # float32 rounding would leave 1e-9


def test_vmap_jacrev_and_grad_compose(generator):
    tree = load_hand(FILES["hand16"])
    q = random_q(tree, (3,), generator)
    # one sample at a time, the batched products round differently (a few 1e-17, by the CPU's kernels)
    torch.testing.assert_close(torch.vmap(tree)(q), tree(q), rtol=0, atol=1e-15)
    torch.testing.assert_close(torch.vmap(tree.jacobian)(q), tree.jacobian(q), rtol=0, atol=1e-15)
    hessian = torch.func.jacrev(torch.func.jacrev(lambda x: tree(x)[0, 0]))(q[0])  # second order through FK
    assert hessian.shape == (16, 16) and torch.allclose(hessian, hessian.T, atol=1e-14)


def test_bad_q():
    tree = load_hand(FILES["coupled_hand"])
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 6\)"):
        tree(torch.zeros(3, 12, dtype=torch.float64))
    with pytest.raises(TypeError, match="floating"):
        tree.jacobian(torch.zeros(6, dtype=torch.int64))
    with pytest.raises(TypeError, match="float32 or float64"):
        tree(torch.zeros(6, dtype=torch.float16))


def test_protocol_and_to():
    tree = load_hand(FILES["coupled_hand"])
    assert isinstance(tree, KinematicModel)
    assert tree.to(torch.float32) is tree and tree.limits.dtype == tree.step_matrices.dtype == torch.float32
    assert tree(torch.zeros(6)).dtype == torch.float32


@cuda
def test_cuda(generator):
    tree = load_hand(FILES["coupled_hand"])
    q = random_q(tree, (3, 4), generator)
    expected, expected_jacobian = tree(q), tree.jacobian(q)
    tree.cuda()
    torch.testing.assert_close(tree(q.cuda()).cpu(), expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(tree.jacobian(q.cuda()).cpu(), expected_jacobian, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="is on cpu but"):
        tree(q)


# the paper's finger and hand as trees ------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_coupled_finger_tree_equals_the_closed_form(spec, shape, generator):
    finger = CoupledFinger(spec)
    tree = finger.to_tree()
    assert tree.joint_names == finger.joint_names and tree.tip_names == finger.tip_names
    theta = random_q(tree, shape, generator)
    tips, jacobian = tree(theta), tree.jacobian(theta)
    assert tips.shape == (*shape, 1, 3)
    torch.testing.assert_close(tips[..., 0, :2], finger(theta), rtol=0, atol=1e-12)
    assert not tips[..., 0, 2].any()  # motion in the z = 0 plane
    torch.testing.assert_close(jacobian[..., 0, :2, :], finger.jacobian(theta), rtol=0, atol=1e-12)
    assert not jacobian[..., 0, 2, :].any()
    torch.testing.assert_close(tree.joints(theta), finger.joints(theta), rtol=0, atol=1e-15)


@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_hand_tree_equals_the_closed_form(shape, generator):
    hand = PlanarHand()
    tree = hand.to_tree()
    assert tree.joint_names == hand.joint_names and tree.tip_names == hand.tip_names
    theta = torch.rand(*shape, 4, 2, generator=generator, dtype=torch.float64) * 2 - 1
    tips, jacobian = tree(theta.flatten(-2)), tree.jacobian(theta.flatten(-2))  # (..., 4, 3), (..., 4, 3, 8)
    torch.testing.assert_close(tips[..., :2], hand(theta), rtol=0, atol=1e-12)
    blocks = jacobian[..., :2, :].unflatten(-1, (4, 2))  # (..., tip, 2, finger, 2)
    own = torch.stack([blocks[..., f, :, f, :] for f in range(4)], dim=-3)
    torch.testing.assert_close(own, hand.jacobian(theta), rtol=0, atol=1e-12)
    others = blocks.clone()
    for f in range(4):
        others[..., f, :, f, :] = 0.0
    assert not others.any()  # a finger's tip does not move with another finger's joints


def test_limits_of_the_finger_tree():
    spec = FingerSpec("test", (0.04, 0.03, 0.02), 0.6175, limits=((-0.3, 1.2), (0.1, 1.9)))
    finger = CoupledFinger(spec)
    assert torch.equal(finger.to_tree().limits, finger.limits)  # the DIP's limits, lambda times, do not narrow


# learnable coupling ------------------------------------------------------------------------------
def test_learnable_coupling_recovers_a_multiplier_and_an_offset(generator):
    truth = load_hand(FILES["coupled_hand"])
    model = load_hand(FILES["coupled_hand"], learnable=True)
    names = model.coupling.mimic_names
    index = names.index("index_intermediate_joint")
    assert [p.shape for p in model.parameters()] == [(len(names),), (len(names),)]
    with torch.no_grad():
        model.coupling.multiplier[index] = 0.8  # truth: 1.06
        model.coupling.offset[index] = 0.1  # truth: -0.045
    q = random_q(truth, (64,), generator)
    observed = truth(q)
    optimizer = torch.optim.LBFGS(
        model.parameters(),
        lr=1,
        max_iter=200,
        tolerance_grad=1e-14,
        tolerance_change=0.0,
        line_search_fn="strong_wolfe",
    )

    def closure():
        optimizer.zero_grad()
        loss = (model(q) - observed).square().sum()
        loss.backward()
        return loss

    first = closure().item()
    optimizer.step(closure)
    assert closure().item() < 1e-12 * first
    assert model.coupling.multiplier[index].item() == pytest.approx(1.06, abs=1e-6)
    assert model.coupling.offset[index].item() == pytest.approx(-0.045, abs=1e-6)


def test_learnable_chain_composes_the_parameters(generator):
    """The thumb's distal joint mimics a mimic: its gradient reaches both links of the chain."""
    model = load_hand(FILES["coupled_hand"], learnable=True)
    q = random_q(model, (), generator)
    model.joints(q)[model.full_joint_names.index("thumb_distal_joint")].backward()
    names = model.coupling.mimic_names
    grad = dict(zip(names, model.coupling.multiplier.grad.tolist(), strict=True))
    pitch = q[model.joint_names.index("thumb_pitch_joint")].item()
    assert grad["thumb_intermediate_joint"] == pytest.approx(0.5 * pitch, abs=1e-15)  # d/dm1 of m2 (m1 p) + o2
    assert grad["thumb_distal_joint"] == pytest.approx(1.33 * pitch, abs=1e-15)
    assert grad["index_intermediate_joint"] == 0.0


def test_index_preset_is_the_paper_finger(generator):
    tree, finger = load_hand("index"), CoupledFinger(INDEX)
    theta = random_q(tree, (9,), generator)
    torch.testing.assert_close(tree(theta)[:, 0, :2], finger(theta), rtol=0, atol=1e-12)


def test_learned_coupling_round_trips_through_the_state_dict(generator):
    model = load_hand(FILES["svh_like"], learnable=True)
    with torch.no_grad():
        model.coupling.multiplier.mul_(1.1)
        model.coupling.offset.add_(0.01)
    fresh = load_hand(FILES["svh_like"], learnable=True)
    q = random_q(model, (3,), generator)
    assert not torch.equal(fresh(q), model(q))
    fresh.load_state_dict(model.state_dict())
    assert torch.equal(fresh(q), model(q)) and torch.equal(fresh.jacobian(q), model.jacobian(q))


def test_a_tree_without_moving_joints():
    robot = parse_urdf(
        '<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="fixed"><parent link="a"/>'
        '<child link="b"/><origin xyz="1 2 3"/></joint></robot>'
    )
    tree = KinematicTree(robot)
    q = torch.zeros(5, 0, dtype=torch.float64)
    assert tree(q).tolist() == [[[1.0, 2.0, 3.0]]] * 5
    assert tree.jacobian(q).shape == (5, 1, 3, 0) and tree.joints(q).shape == (5, 0)
    assert tree.frames(q).shape == (5, 2, 4, 4) and tree.limits.shape == (0, 2)


@pytest.mark.parametrize("convert", ["half", "bfloat16", "float16_by_to"])
def test_half_precision_conversions_are_refused_before_anything_changes(convert):
    tree = load_hand(FILES["svh_like"])
    q = torch.full((tree.dof,), 0.3, dtype=torch.float64)
    before = tree(q)
    apply = {
        "half": lambda m: m.half(),
        "bfloat16": lambda m: m.bfloat16(),
        "float16_by_to": lambda m: m.to(torch.half),
    }
    with pytest.raises(
        TypeError, match=r"KinematicTree cannot be converted to torch\.(b?float16).*\.float\(\) or \.double"
    ):
        apply[convert](tree)
    assert all(buffer.dtype != torch.float16 and buffer.dtype != torch.bfloat16 for buffer in tree.buffers())
    assert torch.equal(tree(q), before)
    assert tree.float().limits.dtype == torch.float32 and tree.double().limits.dtype == torch.float64
