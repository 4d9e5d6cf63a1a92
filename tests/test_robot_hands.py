"""The bundled robot hands with the structures of real ones: their joints and couplings, their default tips
(fixed leaves such as an IMU are no tips), and their kinematics against Pinocchio and pytorch-kinematics."""

import subprocess
import sys
import warnings

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.models import model_path
from fingerik_torch.tree.tree import KinematicTree
from fingerik_torch.urdf import URDFWarning, parse_urdf

FINGERS = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
HANDS = {  # name: (independent joints, all moving joints, fingertips)
    "leap_like": (16, 16, FINGERS[:4]),
    "allegro_like": (16, 16, FINGERS[:4]),
    "shadow_like": (20, 24, FINGERS),
    "inspire_like": (6, 12, FINGERS),
    "ability_like": (6, 10, FINGERS),
    "svh_like": (9, 20, FINGERS),
}


def random_q(tree, count, generator):
    lower, upper = tree.limits.unbind(-1)
    return lower + torch.rand(count, tree.dof, generator=generator, dtype=torch.float64) * (upper - lower)


@pytest.mark.parametrize("name", HANDS)
def test_structure_and_default_tips(name):
    dof, joints, tips = HANDS[name]
    hand = load_hand(name)
    assert (hand.dof, len(hand.full_joint_names), hand.tip_names) == (dof, joints, tips)


def test_fixed_leaves_on_the_palm_or_the_root_are_no_tips():
    shadow, allegro = load_hand("shadow_like"), load_hand("allegro_like")
    assert {"imu", "ee_link"} <= set(shadow.link_names) and "wrist" in allegro.link_names
    assert {"imu", "ee_link"}.isdisjoint(shadow.tip_names) and "wrist" not in allegro.tip_names
    assert load_hand("shadow_like", tips=["imu", "thumb_tip"]).tip_names == ("imu", "thumb_tip")  # tips= overrides
    rooted = load_hand("shadow_like", root="palm")  # the tips follow the loaded root: the IMU still rides the palm
    assert rooted.tip_names == FINGERS


def test_a_fixed_leaf_beside_a_fingertip_is_a_tip_too():
    """Two fixed leaves on the distal link end the same branch: both are tips (the palm carries joints, the
    distal link none)."""
    text = model_path("inspire_like.urdf").read_text()
    pad = '<link name="index_pad"/><joint name="pad" type="fixed"><parent link="index_intermediate"/>'
    text = text.replace("</robot>", pad + '<child link="index_pad"/></joint></robot>')
    tips = KinematicTree(parse_urdf(text)).tip_names
    assert tips == ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip", "index_pad")


def test_couplings_of_the_structures(generator):
    """Shadow's distal J1 follows J2; SVH's spread drives three fingers at two ratios and its ring flexion one
    actuator's three joints; Ability's q2 follows q1 with an offset."""
    shadow, svh, ability = (load_hand(name) for name in ("shadow_like", "svh_like", "ability_like"))
    full = dict(zip(shadow.full_joint_names, shadow.joints(random_q(shadow, 1, generator))[0].tolist(), strict=True))
    assert all(full[f"{finger}J1"] == full[f"{finger}J2"] for finger in ("FF", "MF", "RF", "LF"))
    full = dict(zip(svh.full_joint_names, svh.joints(random_q(svh, 1, generator))[0].tolist(), strict=True))
    assert full["index_spread"] == full["ring_spread"] == 0.5 * full["finger_spread"]
    assert full["ring_dip"] == pytest.approx(1.42093 * full["ring_mcp"], abs=1e-15)
    assert full["palm_arch"] == full["thumb_opposition"]
    q = random_q(ability, 1, generator)
    full = dict(zip(ability.full_joint_names, ability.joints(q)[0].tolist(), strict=True))
    assert full["index_q2"] == pytest.approx(1.0585 * full["index_q1"] + 0.7235, abs=1e-15)
    assert ability.limits[ability.joint_names.index("index_q1")].tolist() == pytest.approx(
        [0.0, (2.6586 - 0.7235) / 1.0585]
    )


@pytest.mark.parametrize("name", HANDS)
def test_fk_matches_pinocchio(name, generator):
    pin = pytest.importorskip("pinocchio", reason="pinocchio (pin) is an optional peer for the robot hands' FK")
    hand = load_hand(name)
    model = pin.buildModelFromUrdf(str(model_path(f"{name}.urdf")))
    data = model.createData()
    assert model.nq == len(hand.full_joint_names)  # the mimic joints load as joints of their own
    for q in random_q(hand, 5, generator):
        full = dict(zip(hand.full_joint_names, hand.joints(q).tolist(), strict=True))
        q_pin = pin.neutral(model)
        for joint in range(1, model.njoints):
            q_pin[model.joints[joint].idx_q] = full[model.names[joint]]
        pin.forwardKinematics(model, data, q_pin)
        pin.updateFramePlacements(model, data)
        expected = torch.tensor(
            [data.oMf[model.getFrameId(tip)].translation.tolist() for tip in hand.tip_names], dtype=torch.float64
        )
        torch.testing.assert_close(hand(q), expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", HANDS)
def test_fk_matches_pytorch_kinematics(name, generator):
    pk = pytest.importorskip("pytorch_kinematics", reason="pytorch-kinematics is an optional peer")
    chain = pk.build_chain_from_urdf(model_path(f"{name}.urdf").read_bytes()).to(dtype=torch.float64)
    hand = load_hand(name)
    q = random_q(hand, 8, generator)
    by_name = dict(zip(hand.full_joint_names, hand.joints(q).unbind(-1), strict=True))
    frames = chain.forward_kinematics(torch.stack([by_name[j] for j in chain.get_joint_parameter_names()], dim=-1))
    expected = torch.stack([frames[tip].get_matrix()[:, :3, 3] for tip in hand.tip_names], dim=1)
    torch.testing.assert_close(hand(q), expected, rtol=0, atol=1e-7)  # pk rounds the file's origins to float32


def test_the_hands_load_by_name_from_another_folder(tmp_path):
    code = f"from fingerik_torch import load_hand; print(*(load_hand(n).dof for n in {tuple(HANDS)!r}))"
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert result.stdout.split() == [str(dof) for dof, _, _ in HANDS.values()]


def test_a_copy_with_an_origin_under_a_link_loads_with_one_warning(tmp_path):
    """As Schunk's published SVH files have: an <origin> inside the base <link>; other readers ignore it."""
    text = model_path("svh_like.urdf").read_text()
    quirk = text.replace(
        '<link name="base_link" />', '<link name="base_link"><origin xyz="0 0 0.1" rpy="0 0 0"/></link>'
    )
    assert quirk != text
    path = tmp_path / "svh_quirk.urdf"
    path.write_text(quirk)
    with pytest.warns(URDFWarning) as caught:
        hand = load_hand(path)
    assert len(caught) == 1 and str(path) in str(caught[0].message)
    assert "link 'base_link': <origin>" in str(caught[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the bundled file itself warns of nothing
        bundled = load_hand("svh_like")
    q = torch.full((bundled.dof,), 0.3, dtype=torch.float64)
    torch.testing.assert_close(hand(q), bundled(q), rtol=0, atol=0)


@pytest.mark.parametrize("name", HANDS)
def test_the_root_frame_is_the_operator_frame(name):
    """x palmar, y towards the thumb, z along the fingers: the thumb lies on the +y side of the fingers, the
    stretched fingers point along +z, and flexing every joint by 0.3 rad moves the fingertips towards +x
    (palmar)."""
    hand = load_hand(name)
    lower, upper = hand.limits.unbind(-1)
    stretched = lower.clamp(min=0.0)
    stretched, flexed = hand(stretched), hand(torch.minimum(stretched + 0.3, upper))  # (T, 3): the thumb first
    assert bool((stretched[0, 1] > stretched[1:, 1]).all())
    assert bool((stretched[1:, 2] > 0.1).all()) and bool((flexed[1:, 0] > stretched[1:, 0]).all())
