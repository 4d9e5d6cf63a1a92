"""load_hand and the URDF reader: what loads (encodings, meshes, presets, tips, roots, limits) and every
bad file raising ValueError that names the file and the problem."""

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.models import model_path
from fingerik_torch.urdf import preset_names, read_urdf

HANDS = Path(__file__).resolve().parent / "hands"
SVH = (HANDS / "svh_like.urdf").read_text()
GRIPPER = (HANDS / "gripper.urdf").read_bytes().decode("latin-1")


def write(tmp_path, text, name="hand.urdf", encoding="utf-8"):
    path = tmp_path / name
    path.write_bytes(text.encode(encoding))
    return path


# what loads --------------------------------------------------------------------------------------
def test_structures_of_the_test_hands():
    coupled, hand16, svh, gripper = (
        load_hand(name) for name in ("coupled_hand", "hand16", HANDS / "svh_like.urdf", HANDS / "gripper.urdf")
    )
    assert (coupled.dof, len(coupled.full_joint_names), len(coupled.tip_names)) == (6, 12, 5)
    assert (hand16.dof, len(hand16.full_joint_names), len(hand16.tip_names)) == (16, 16, 4)
    assert (svh.dof, len(svh.full_joint_names), len(svh.tip_names)) == (6, 14, 5)
    assert gripper.joint_names == ("lift", "wrist_roll", "hook_joint", "finger_base_joint")
    assert gripper.name == "pince à doigts"  # the Latin-1 encoding declaration is honoured


def test_utf16_file_loads(tmp_path):
    text = SVH.replace('encoding="UTF-8"', 'encoding="UTF-16"')
    tree = load_hand(write(tmp_path, text, encoding="utf-16"))  # with a byte order mark
    assert tree.joint_names == load_hand(HANDS / "svh_like.urdf").joint_names


def test_visuals_collisions_inertials_and_meshes_are_ignored(tmp_path):
    stripped = re.sub(r"<(visual|collision|inertial)>.*?</\1>", "", SVH, flags=re.S)
    assert "<mesh" not in stripped.split("<joint", 1)[0]
    q = torch.linspace(0.1, 0.5, 6, dtype=torch.float64)
    torch.testing.assert_close(load_hand(write(tmp_path, stripped))(q), load_hand(HANDS / "svh_like.urdf")(q))


def test_mimic_limits_narrow_the_leader():
    svh = load_hand(HANDS / "svh_like.urdf")
    limits = dict(zip(svh.joint_names, svh.limits.tolist(), strict=True))
    assert limits["ring_proximal_joint"] == [0.0, 1.33 / 1.3588]  # ring_distal_joint = 1.3588 x, up to 1.33
    assert limits["ring_spread"] == [0.0, 0.28]  # pinky_spread = 2 x up to 0.56 and index_spread 0.5 x: no narrowing
    gripper = load_hand(HANDS / "gripper.urdf")
    lower, upper = gripper.limits[gripper.joint_names.index("finger_base_joint")].tolist()
    assert (lower, upper) == pytest.approx(((0 - 0.25) / 0.8, (1.2 - 0.25) / 0.8))  # offset 0.25, multiplier 0.8
    assert gripper.limits[gripper.joint_names.index("wrist_roll")].tolist() == [-math.inf, math.inf]  # continuous


def test_tips_and_root():
    hand = load_hand("coupled_hand", tips=["thumb_tip", "index_intermediate"])
    assert hand.tip_names == ("thumb_tip", "index_intermediate") and hand(torch.zeros(6)).shape == (2, 3)
    assert load_hand("coupled_hand", tips="palm").tip_names == ("palm",)
    full, palm = load_hand("coupled_hand"), load_hand("coupled_hand", root="palm")
    q = torch.full((6,), 0.3, dtype=torch.float64)
    offset = full.frames(q)[full.link_names.index("palm")]  # (4, 4) of the palm in base_link
    tips = palm(q)
    torch.testing.assert_close(full(q), tips @ offset[:3, :3].T + offset[:3, 3], rtol=0, atol=1e-15)
    assert "base_link" not in palm.link_names


def test_presets_by_name():
    assert {"index", "middle", "ring", "little", "hand", "coupled_hand", "hand16"} <= set(preset_names())
    assert load_hand("hand").tip_names == ("index_tip", "middle_tip", "ring_tip", "little_tip")


def test_presets_load_from_another_folder(tmp_path):
    code = "from fingerik_torch import load_hand; print(load_hand('coupled_hand').dof, load_hand('index').dof)"
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["6", "2"]


def test_read_urdf_gives_the_description():
    robot = read_urdf(model_path("coupled_hand.urdf"))
    joint = robot.by_name["index_intermediate_joint"]
    assert joint.mimic.leader == "index_proximal_joint" and joint.mimic.offset == -0.045
    assert math.isclose(math.hypot(*joint.axis), 1.0, abs_tol=1e-15)  # axes are normalized


# bad files ---------------------------------------------------------------------------------------
JOINT = SVH.split('<joint name="thumb_flexion"', 1)[0].rsplit("<joint", 1)[1]  # thumb_opposition's body
LAUGHS = '<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;&lol;&lol;">]>\n'
BAD = {
    "malformed": (SVH.replace("</robot>", ""), "malformed XML"),
    "not_a_robot": ('<?xml version="1.0"?>\n<sdf/>', "expected <robot>"),
    "entity_expansion": (LAUGHS + "<robot name='&lol2;'/>", "refused XML: a <!DOCTYPE>.*entity"),
    "external_entity": (
        '<?xml version="1.0"?>\n<!DOCTYPE r [<!ENTITY x SYSTEM "file:///etc/passwd">]><robot name="&x;"/>',
        "refused XML",
    ),
    "deep_nesting": ("<robot>" + "<a>" * 100_000 + "</a>" * 100_000 + "</robot>", "nested deeper than 64"),
    "unknown_encoding": (SVH.replace('encoding="UTF-8"', 'encoding="klingon"'), "cannot decode.*klingon"),
    "multiplier_inf": (SVH.replace('multiplier="2"', 'multiplier="inf"'), "multiplier='inf' is not 1 number"),
    "multiplier_overflow": (SVH.replace('multiplier="2"', 'multiplier="1e309"'), "'1e309' overflows float64"),
    "offset_inf": (SVH.replace('multiplier="2" offset="0"', 'multiplier="2" offset="-inf"'), "offset='-inf'"),
    "offset_nan": (SVH.replace('multiplier="2" offset="0"', 'multiplier="2" offset="nan"'), "offset='nan'"),
    "xyz_inf": (SVH.replace('xyz="-0.017 0.012 0.03"', 'xyz="inf 0 0"'), r"'thumb_opposition' <origin>: xyz='inf"),
    "rpy_nan": (SVH.replace('rpy="0 -0.26 1.5708"', 'rpy="0 nan 0"'), r"<origin>: rpy='0 nan 0'"),
    "axis_nan": (SVH.replace('<axis xyz="0 0 -1"/>', '<axis xyz="nan 0 1"/>'), r"<axis>: xyz='nan 0 1'"),
    "axis_zero": (SVH.replace('<axis xyz="0 0 -1"/>', '<axis xyz="0 0 0"/>'), "has norm 0; expected a direction"),
    "axis_tiny": (SVH.replace('<axis xyz="0 0 -1"/>', '<axis xyz="0 0 1e-30"/>'), "norm 1e-30; expected a direction"),
    "limit_inf": (SVH.replace('lower="0" upper="0.99"', 'lower="0" upper="inf"'), "upper='inf'"),
    "limit_overflow": (SVH.replace('lower="0" upper="0.99"', 'lower="-1e400" upper="1"'), "lower='-1e400' overflows"),
    "limits_reversed": (SVH.replace('lower="0" upper="0.99"', 'lower="1" upper="0.5"'), "lower limit 1.0 > upper"),
    "bad_number": (SVH.replace('xyz="-0.017 0.012 0.03"', 'xyz="-0.017 0.012"'), "is not 3 number"),
    "xacro": (SVH.replace('rpy="0 -0.26 1.5708"', 'rpy="0 0 ${pi/2}"'), "unprocessed xacro"),
    "floating": (SVH.replace('"thumb_opposition" type="revolute"', '"thumb_opposition" type="floating"'), "floating"),
    "missing_link": (SVH.replace('<link name="thumb_tip"/>', ""), "'thumb_tip', which is not defined"),
    "duplicate_link": (SVH.replace('<link name="thumb_tip"/>', '<link name="thumb_tip"/><link name="thumb_tip"/>'),
                       "two <link> elements share a name"),
    "duplicate_joint": (SVH.replace('"thumb_flexion" type', '"thumb_opposition" type'), "share the name"),
    "two_roots": (SVH.replace('<link name="thumb_tip"/>', '<link name="thumb_tip"/><link name="loose"/>'),
                  r"one root link.*loose"),
    "two_parents": (SVH.replace('<child link="thumb_tip"/>', '<child link="thumb_distal"/>'), "child of two joints"),
    "mimic_missing": (SVH.replace('mimic joint="ring_spread" multiplier="2"', 'mimic joint="spread" multiplier="2"'),
                      "'spread', which is missing"),
    "mimic_loop": (SVH.replace("</limit>", "").replace(
        '<limit lower="0" upper="0.28" effort="1" velocity="1"/>\n  </joint>\n  <joint name="ring_proximal_joint"',
        '<limit lower="0" upper="0.28" effort="1" velocity="1"/>\n    <mimic joint="pinky_spread"/>\n  </joint>\n'
        '  <joint name="ring_proximal_joint"'), r"forms a loop: .*ring_spread -> pinky_spread"),
    "mimic_of_fixed": (SVH.replace('mimic joint="ring_spread" multiplier="2"', 'mimic joint="ring_tip_joint"'),
                       "the fixed joint 'ring_tip_joint'"),
    "mimic_on_fixed": (SVH.replace('<origin xyz="0 0.03 0.002" rpy="0 0 0"/>',
                                   '<origin xyz="0 0.03 0.002" rpy="0 0 0"/><mimic joint="thumb_flexion"/>'),
                       "a fixed joint cannot mimic"),
    "mimic_limits_empty": (SVH.replace('lower="0" upper="1.33" effort="1" velocity="1"/>\n    <mimic joint="thumb',
                                       'lower="2" upper="3" effort="1" velocity="1"/>\n    <mimic joint="thumb'),
                           "'thumb_distal_joint' leave its leader 'thumb_flexion' no range"),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD)
def test_bad_file_raises_naming_the_file_and_the_problem(tmp_path, case):
    text, problem = BAD[case]
    assert text != SVH
    path = write(tmp_path, text, f"{case}.urdf")
    with pytest.raises(ValueError, match=re.escape(str(path))) as error:
        load_hand(path)
    assert re.search(problem, str(error.value)), str(error.value)


def test_invalid_bytes_name_the_file(tmp_path):
    path = tmp_path / "latin1_as_utf8.urdf"
    path.write_bytes(GRIPPER.replace("ISO-8859-1", "UTF-8").encode("latin-1"))
    with pytest.raises(ValueError, match=re.escape(str(path)) + ": malformed XML: not well-formed"):
        load_hand(path)


def test_missing_file_and_unknown_preset(tmp_path):
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "absent.urdf")) + ": cannot read the file"):
        load_hand(tmp_path / "absent.urdf")
    with pytest.raises(ValueError, match=re.escape(str(tmp_path)) + ": cannot read the file"):
        load_hand(tmp_path)
    with pytest.raises(ValueError, match=r"'allegro' is neither a file nor a bundled model; the models are \["):
        load_hand("allegro")


def test_bad_tips_and_root():
    with pytest.raises(ValueError, match=r"coupled_hand\.urdf: tip 'thumb' is not a link of the loaded tree"):
        load_hand("coupled_hand", tips=["thumb"])
    with pytest.raises(ValueError, match="tips must be distinct"):
        load_hand("coupled_hand", tips=["palm", "palm"])
    with pytest.raises(ValueError, match="root 'wrist' is not a link"):
        load_hand("coupled_hand", root="wrist")
    with pytest.raises(ValueError, match="'index_tip' is not a link of the loaded tree"):
        load_hand("coupled_hand", root="thumb_base", tips=["index_tip"])
    with pytest.raises(TypeError, match=r"float32 or torch\.float64"):
        load_hand("coupled_hand", dtype=torch.float16)


def test_mimic_leader_outside_the_loaded_subtree():
    problem = "'pinky_proximal_joint' refers to the joint 'ring_proximal_joint', outside the loaded tree"
    with pytest.raises(ValueError, match=problem):
        load_hand(HANDS / "svh_like.urdf", root="pinky_base")


# the README --------------------------------------------------------------------------------------
def test_readme_real_hands_example_runs():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = text.split("## Real hands", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    exec(compile(code, "README.md real hands", "exec"), {})
