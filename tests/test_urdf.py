"""URDF files from the specs, and load_urdf: the paper's finger of a file as a CoupledFinger of its lengths, lambda
and limits."""

import cmath
import math
import re
import runpy
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import torch

from fingerik_torch import INDEX, PRESETS, CoupledFinger, FingerSpec, load_hand, load_urdf
from fingerik_torch.urdf import finger_urdf, hand_urdf

from conftest import BATCH_SHAPES, cuda

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"


def random_theta(shape, generator, dtype=torch.float64):
    return ((torch.rand(*shape, 2, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi).to(dtype)


def write(tmp_path, text, name="finger.urdf"):
    path = tmp_path / name
    path.write_text(text)
    return path


# the files in models/ ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", [*PRESETS, "hand"])
def test_models_match_the_generator(name):
    expected = hand_urdf(tuple(PRESETS.values())) if name == "hand" else finger_urdf(PRESETS[name])
    assert (MODELS / f"{name}.urdf").read_text() == expected, "stale: run python scripts/make_urdf.py"


def test_test_hands_match_the_generator():
    files = runpy.run_path(str(ROOT / "scripts" / "make_urdf.py"))["model_files"]()
    for name in ("coupled_hand.urdf", "hand16.urdf"):
        assert (MODELS / name).read_text() == files[name], "stale: run python scripts/make_urdf.py"


def test_make_urdf_script_writes_and_checks(tmp_path, capsys):
    main = runpy.run_path(str(ROOT / "scripts" / "make_urdf.py"))["main"]
    assert main(["--check", "--out", str(MODELS)]) == 0
    assert main(["--out", str(tmp_path)]) == 0
    assert sorted(path.name for path in tmp_path.iterdir()) == sorted(path.name for path in MODELS.glob("*.urdf"))
    (tmp_path / "ring.urdf").write_text(finger_urdf(PRESETS["index"]))
    assert main(["--check", "--out", str(tmp_path)]) == 1
    assert "ring.urdf" in capsys.readouterr().err


def test_dip_joint_mimics_the_pip_joint_in_the_file(spec):
    robot = ET.fromstring(finger_urdf(spec))
    joints = {joint.get("name"): joint for joint in robot.findall("joint")}
    mimic = joints[f"{spec.name}_dip"].find("mimic")
    assert mimic.get("joint") == f"{spec.name}_pip"
    assert float(mimic.get("multiplier")) == spec.coupling
    assert float(mimic.get("offset")) == 0.0


def test_limits_are_written_and_read_back(tmp_path):
    spec = FingerSpec("test", (0.04, 0.03, 0.02), -0.5, limits=((-0.3, 1.2), (0.0, 1.9)))
    robot = ET.fromstring(finger_urdf(spec))
    dip_limit = robot.find("joint[@name='test_dip']/limit")
    assert sorted((float(dip_limit.get("lower")), float(dip_limit.get("upper")))) == [-0.95, 0.0]  # lambda < 0
    finger = load_urdf(write(tmp_path, finger_urdf(spec)))
    assert finger.limits.tolist() == [[-0.3, 1.2], [0.0, 1.9]]
    assert torch.equal(finger.limits, CoupledFinger(spec).limits)
    assert finger.to_spec() == spec


def test_load_urdf_gives_the_preset(spec):
    """The paper's finger file loads as a CoupledFinger equal to the preset it was written from."""
    finger = load_urdf(MODELS / f"{spec.name}.urdf")
    assert type(finger) is CoupledFinger
    assert finger.to_spec() == spec  # name, lengths, lambda and limits, exactly
    reference = CoupledFinger(spec)
    for name in ("lengths", "coupling", "limits"):
        assert torch.equal(getattr(finger, name), getattr(reference, name)), name


def test_load_urdf_options(generator):
    finger = load_urdf("index", learnable=True, dtype=torch.float32)
    assert finger.learnable and finger.limits.dtype == finger.lengths.dtype == torch.float32
    theta = random_theta((5,), generator)
    torch.testing.assert_close(finger(theta).double(), CoupledFinger(INDEX)(theta), rtol=0, atol=1e-6)


def test_planar_finger_is_a_deprecated_alias():
    import fingerik_torch.urdf

    with pytest.warns(DeprecationWarning, match="load_urdf returns a CoupledFinger"):
        assert fingerik_torch.urdf.PlanarFinger is CoupledFinger


# agreement with CoupledFinger --------------------------------------------------------------------
@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_finger_file_agrees_with_coupled_finger(spec, shape, generator):
    finger, reference = load_urdf(MODELS / f"{spec.name}.urdf"), CoupledFinger(spec)
    theta = random_theta(shape, generator)
    tips, jacobian = finger(theta), finger.jacobian(theta)
    assert tips.shape == (*shape, 2) and jacobian.shape == (*shape, 2, 2)
    torch.testing.assert_close(tips, reference(theta), rtol=0, atol=1e-12)
    torch.testing.assert_close(jacobian, reference.jacobian(theta), rtol=0, atol=1e-12)
    torch.testing.assert_close(finger.joints(theta), reference.joints(theta), rtol=0, atol=1e-15)


def test_geometry_read_from_the_file(spec):
    finger = load_urdf(MODELS / f"{spec.name}.urdf")
    assert finger.names == (spec.name,)
    assert finger.joint_names == (f"{spec.name}_mcp", f"{spec.name}_pip")
    assert finger.full_joint_names == (*finger.joint_names, f"{spec.name}_dip")
    assert finger.tip_names == (f"{spec.name}_tip",)
    torch.testing.assert_close(finger.lengths, torch.tensor(spec.lengths, dtype=torch.float64), rtol=0, atol=1e-15)
    assert float(finger.coupling) == spec.coupling
    assert torch.equal(finger.limits, CoupledFinger(spec).limits)  # +-inf: the presets have no limits


@pytest.mark.parametrize("shape", [(), (3, 4)], ids=str)
def test_hand_file_agrees_for_each_tip_link(spec, shape, generator):
    finger = load_urdf(MODELS / "hand.urdf", tip_link=f"{spec.name}_tip")
    assert finger.to_spec() == FingerSpec(f"{spec.name}_tip", spec.lengths, spec.coupling, spec.limits)
    reference = CoupledFinger(spec)
    theta = random_theta(shape, generator)
    torch.testing.assert_close(finger(theta), reference(theta), rtol=0, atol=1e-12)
    torch.testing.assert_close(finger.jacobian(theta), reference.jacobian(theta), rtol=0, atol=1e-12)


def test_mimic_offset_is_refused_and_load_hand_applies_it(tmp_path, generator):
    text = finger_urdf(INDEX).replace('multiplier="0.6175" offset="0"', 'multiplier="0.6175" offset="0.3"')
    path = write(tmp_path, text)
    with pytest.raises(ValueError, match=r"offset 0 and multiplier lambda > -1 .*load_hand"):
        load_urdf(path)
    tree = load_hand(path)
    theta = random_theta((50,), generator)
    l1, l2, l3 = INDEX.lengths
    expected = [
        cmath.exp(1j * t1) * (l1 + l2 * cmath.exp(1j * t2) + l3 * cmath.exp(1j * ((1 + INDEX.coupling) * t2 + 0.3)))
        for t1, t2 in theta.tolist()
    ]
    expected = torch.tensor([[p.real, p.imag] for p in expected], dtype=torch.float64)
    torch.testing.assert_close(tree(theta)[:, 0, :2], expected, rtol=0, atol=1e-12)


def test_side_branch_and_tip_choice(tmp_path, generator):
    sensor = (
        '<link name="sensor" />\n<joint name="sensor_mount" type="fixed"><parent link="index_proximal" />'
        '<child link="sensor" /><origin xyz="0.01 0.005 0.002" rpy="0.3 -0.2 1.1" /></joint>\n</robot>'
    )
    path = write(tmp_path, finger_urdf(INDEX).replace("</robot>", sensor))
    with pytest.raises(ValueError, match="2 tip links"):
        load_urdf(path)
    finger = load_urdf(path, tip_link="index_tip")
    theta = random_theta((5,), generator)
    torch.testing.assert_close(finger(theta), CoupledFinger(INDEX)(theta), rtol=0, atol=1e-12)
    assert finger.names == ("index_tip",)  # several tips: the finger is named by its tip


def test_origin_matrix_follows_the_urdf_rpy_convention():
    from pytorch_kinematics.transforms import Transform3d, quaternion_from_euler

    from fingerik_torch.tree.layout import origin_matrix

    rpy, xyz = (0.3, -0.2, 1.1), (0.01, -0.02, 0.03)
    rotation = quaternion_from_euler(torch.tensor(rpy, dtype=torch.float64), "sxyz")
    expected = Transform3d(rot=rotation, pos=torch.tensor(xyz, dtype=torch.float64), dtype=torch.float64)
    torch.testing.assert_close(origin_matrix(xyz, rpy), expected.get_matrix()[0], rtol=0, atol=1e-15)


# differentiation ---------------------------------------------------------------------------------
def test_jacobian_matches_autodiff_of_forward(generator):
    finger = load_urdf(MODELS / "index.urdf")
    theta = random_theta((6,), generator)
    batched = torch.func.jacrev(finger)(theta)  # (6, 2, 6, 2): points are independent
    torch.testing.assert_close(finger.jacobian(theta), torch.einsum("pipj->pij", batched), rtol=0, atol=1e-14)
    off_diagonal = ~torch.eye(6, dtype=torch.bool)
    assert not batched.permute(0, 2, 1, 3)[off_diagonal].any()
    autograd = torch.autograd.functional.jacobian(finger, theta[0])
    torch.testing.assert_close(finger.jacobian(theta[0]), autograd, rtol=0, atol=1e-14)


def test_gradcheck_forward_and_jacobian(generator):
    finger = load_urdf(MODELS / "middle.urdf")
    theta = random_theta((3,), generator).requires_grad_()
    assert torch.autograd.gradcheck(finger, (theta,))
    assert torch.autograd.gradcheck(finger.jacobian, (theta,))


# dtypes and devices ------------------------------------------------------------------------------
def test_float32_inputs(generator):
    finger = load_urdf(MODELS / "ring.urdf")
    theta = random_theta((2, 3), generator)
    tips, jacobian = finger(theta.float()), finger.jacobian(theta.float())
    assert tips.dtype == jacobian.dtype == torch.float32
    torch.testing.assert_close(tips.double(), finger(theta), rtol=0, atol=1e-6)
    torch.testing.assert_close(jacobian.double(), finger.jacobian(theta), rtol=0, atol=1e-6)


def test_to_moves_the_finger(generator):
    finger = load_urdf(MODELS / "little.urdf")
    theta = random_theta((4,), generator)
    expected = finger(theta)
    assert finger.to(torch.float32) is finger
    assert finger.limits.dtype == finger.lengths.dtype == finger.to_tree().step_matrices.dtype == torch.float32
    torch.testing.assert_close(finger(theta.float()).double(), expected, rtol=0, atol=1e-6)
    finger.to(torch.float64)
    assert finger.to_tree().step_matrices.dtype == torch.float64


@cuda
@pytest.mark.cuda
def test_cuda(generator):
    finger = load_urdf(MODELS / "index.urdf")
    theta = random_theta((3, 4), generator)
    expected, expected_jacobian = finger(theta), finger.jacobian(theta)
    finger.cuda()
    assert finger.to_tree().step_matrices.device == finger.device == theta.cuda().device
    torch.testing.assert_close(finger(theta.cuda()).cpu(), expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(finger.jacobian(theta.cuda()).cpu(), expected_jacobian, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="finger is on"):
        finger(theta)


# why not the stock chain: pytorch-kinematics ignores <mimic> ------------------------------------
def test_stock_chain_ignores_the_coupling(generator):
    import pytorch_kinematics as pk

    text = (MODELS / "index.urdf").read_text()
    stock = pk.build_serial_chain_from_urdf(text, "index_tip").to(dtype=torch.float64)
    assert len(stock.get_joint_parameter_names()) == 3  # the mimic joint is a free joint
    theta = random_theta((20,), generator)
    theta[:, 1] = theta[:, 1].abs() + 0.5  # flexed, so the DIP angle matters
    finger = load_urdf(MODELS / "index.urdf")

    def stock_tip(q):
        return stock.forward_kinematics(q).get_matrix()[:, :2, 3]

    coupled = torch.cat((theta, INDEX.coupling * theta[:, 1:]), dim=-1)
    uncoupled = torch.cat((theta, torch.zeros_like(theta[:, 1:])), dim=-1)
    torch.testing.assert_close(stock_tip(coupled), finger(theta), rtol=0, atol=1e-8)  # its float32 <origin>s
    assert (stock_tip(uncoupled) - finger(theta)).norm(dim=-1).min() > 1e-3


# bad inputs --------------------------------------------------------------------------------------
INDEX_URDF = finger_urdf(INDEX)
MIMIC = '<mimic joint="index_pip" multiplier="0.6175" offset="0" />'
BAD_URDFS = {
    "malformed": (INDEX_URDF.replace("</robot>", ""), "malformed XML"),
    "not_a_robot": ('<?xml version="1.0"?>\n<sdf/>', "expected <robot>"),
    "no_mimic": (INDEX_URDF.replace(MIMIC, ""), "has no <mimic>"),
    "missing_mimic_joint": (INDEX_URDF.replace(MIMIC, MIMIC.replace("index_pip", "index_knuckle")), "missing"),
    "mimic_of_mcp": (INDEX_URDF.replace(MIMIC, MIMIC.replace("index_pip", "index_mcp")), "mimic the PIP"),
    "prismatic": (INDEX_URDF.replace('"index_mcp" type="continuous"', '"index_mcp" type="prismatic"'), "prismatic"),
    "two_joints": (
        INDEX_URDF.replace('"index_mcp" type="continuous"', '"index_mcp" type="fixed"'),
        "got 1 independent",
    ),
    "missing_link": (INDEX_URDF.replace('<link name="index_distal" />', ""), "not defined"),
    "out_of_plane": (INDEX_URDF.replace('<axis xyz="0 0 1" />', '<axis xyz="0 1 0" />', 1), "x-y plane"),
    "axis_minus_z": (INDEX_URDF.replace('<axis xyz="0 0 1" />', '<axis xyz="0 0 -1" />', 1), r"each joint about \+z"),
    "link_along_y": (INDEX_URDF.replace('xyz="0.05 0 0"', 'xyz="0 0.05 0"'), r"x-y plane is \(0.0, 0.05\)"),
    "yaw": (INDEX_URDF.replace('xyz="0.05 0 0" rpy="0 0 0"', 'xyz="0.05 0 0" rpy="0 0 0.2"'), "turns its frame"),
    "mcp_off_origin": (
        INDEX_URDF.replace('<origin xyz="0 0 0" rpy="0 0 0" />', '<origin xyz="0.01 0 0" rpy="0 0 0" />', 1),
        "at the base link's origin",
    ),
    "bad_number": (INDEX_URDF.replace('xyz="0.05 0 0"', 'xyz="0.05 zero 0"'), "not 3 number"),
    "limits_reversed": (
        finger_urdf(FingerSpec("index", INDEX.lengths, INDEX.coupling, ((0.0, 1.0), (0.0, 2.0)))).replace(
            'lower="0" upper="1"', 'lower="1" upper="0"'
        ),
        "lower limit",
    ),
}


@pytest.mark.parametrize("case", BAD_URDFS)
def test_bad_urdf_raises_naming_the_file(tmp_path, case):
    text, problem = BAD_URDFS[case]
    path = write(tmp_path, text, f"{case}.urdf")
    with pytest.raises(ValueError, match=re.escape(str(path))) as error:
        load_urdf(path)
    assert re.search(problem, str(error.value)), str(error.value)


def test_other_moving_joints_on_the_base_are_refused(tmp_path):
    extra = (
        '<link name="extra" /><joint name="extra_joint" type="continuous"><parent link="index_base" />'
        '<child link="extra" /><axis xyz="0 0 1" /></joint></robot>'
    )
    path = write(tmp_path, INDEX_URDF.replace("</robot>", extra))
    with pytest.raises(ValueError, match=r"base link 'index_base' carries other moving joints"):
        load_urdf(path, tip_link="index_tip")


def test_missing_file_raises_naming_it(tmp_path):
    path = tmp_path / "absent.urdf"
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*cannot read"):
        load_urdf(path)


def test_hand_needs_a_tip_link():
    with pytest.raises(ValueError, match=r"hand\.urdf: has 4 tip links .*index_tip.*little_tip"):
        load_urdf(MODELS / "hand.urdf")
    with pytest.raises(ValueError, match=r"thumb_tip.*is not a child link"):
        load_urdf(MODELS / "hand.urdf", tip_link="thumb_tip")


def test_bad_theta():
    finger = load_urdf(MODELS / "index.urdf")
    with pytest.raises(ValueError, match=re.escape("(..., 2)")):
        finger(torch.zeros(3, dtype=torch.float64))
    with pytest.raises(TypeError, match="floating"):
        finger.jacobian(torch.zeros(3, 2, dtype=torch.int64))


def test_hand_urdf_rejects_duplicate_names():
    with pytest.raises(ValueError, match="distinct names"):
        hand_urdf((INDEX, INDEX))
