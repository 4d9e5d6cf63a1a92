"""load_hand and the URDF reader: what loads (encodings, meshes, presets, tips, roots, limits) and every
bad file raising ValueError that names the file and the problem."""

import math
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.models import model_path
from fingerik_torch.urdf import URDFWarning, preset_names, read_urdf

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
    "xacro": (SVH.replace('rpy="0 -0.26 1.5708"', 'rpy="0 0 ${pi/2}"'), "unprocessed xacro.*run xacro first"),
    "xacro_include": (SVH.replace('<link name="thumb_tip"/>', '<link name="thumb_tip"/><xacro:include filename="a"/>'),
                      r"unprocessed xacro file \(<xacro:include>\); run xacro first"),
    "xacro_macro_call": (SVH.replace('<link name="thumb_tip"/>', '<link name="thumb_tip"/><xacro:finger side="l"/>'),
                         r"\(<xacro:finger>\); run xacro first"),
    "xacro_prefix": (SVH.replace('<link name="thumb_tip"/>', '<link name="${prefix}thumb_tip"/>'),
                     r"\(<link name='\$\{prefix\}thumb_tip'>\); run xacro first"),
    "xacro_argument": (SVH.replace('name="svh_like"', 'name="$(arg name)"'), r"\$\(arg name\).*run xacro first"),
    "mimic_overflow_chained": (
        SVH.replace('"ring_proximal_joint" multiplier="1"', '"ring_proximal_joint" multiplier="1e20"').replace(
            '"pinky_proximal_joint" multiplier="1.3588"', '"pinky_proximal_joint" multiplier="-1e20"'),
        r"'pinky_distal_joint' follows 'ring_proximal_joint' with multiplier -1e\+40 and offset 0 \(composed along"),
    "mimic_overflow_float64": (SVH.replace('multiplier="1" offset', 'multiplier="1e200" offset'),
                               r"'pinky_proximal_joint' follows 'ring_proximal_joint' with multiplier 1e\+200"),
    "mimic_overflow_float32": (SVH.replace('multiplier="2"', 'multiplier="1e39"'),
                               r"'pinky_spread' follows 'ring_spread' with multiplier 1e\+39.*float32's range"),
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


# what URDF does not define is ignored, with one warning ----------------------------------------------
LENIENT = {  # what a published file holds that URDF does not define there: the edit, how the warning names it
    "link_origin": (('<link name="thumb_tip"/>', '<link name="thumb_tip"><origin xyz="0 0 1"/></link>'),
                    "link 'thumb_tip': <origin>"),
    "unknown_tag": (("</robot>", "<sensor name='imu'/></robot>"), "<robot>: <sensor>"),
    "unknown_joint_child": (('<axis xyz="0 0 -1"/>', '<axis xyz="0 0 -1"/><actuator name="a"/>'),
                            "joint 'thumb_opposition': <actuator>"),
    "extra_attribute": (('<axis xyz="0 0 -1"/>', '<axis xyz="0 0 -1" frame="world"/>'),
                        "joint 'thumb_opposition' <axis>: attribute 'frame'"),
    "second_origin": (('<axis xyz="0 0 -1"/>', '<axis xyz="0 0 -1"/><origin xyz="9 9 9"/>'),
                      "joint 'thumb_opposition': a second <origin> (the first is read)"),
}  # fmt: skip


@pytest.mark.parametrize("case", LENIENT)
def test_what_urdf_does_not_define_is_ignored_with_one_warning(tmp_path, case):
    (old, new), named = LENIENT[case]
    assert SVH.count(old) >= 1
    path = write(tmp_path, SVH.replace(old, new, 1), f"{case}.urdf")
    with pytest.warns(URDFWarning) as caught:
        tree = load_hand(path)
    assert len(caught) == 1, [str(w.message) for w in caught]
    message = str(caught[0].message)
    assert message.startswith(f"{path}: ignored what URDF does not define there: ") and named in message
    assert caught[0].filename == __file__  # it points at the caller's line
    q = torch.full((tree.dof,), 0.2, dtype=torch.float64)
    torch.testing.assert_close(tree(q), load_hand(HANDS / "svh_like.urdf")(q), rtol=0, atol=0)


def test_many_undefined_elements_make_one_warning_that_counts_the_rest(tmp_path):
    text = SVH.replace("<link name=", '<link extra="1" name=')
    with pytest.warns(URDFWarning) as caught:
        load_hand(write(tmp_path, text))
    assert len(caught) == 1 and re.search(r"attribute 'extra'.* and 1[0-9] more$", str(caught[0].message))


def test_known_elements_and_namespaces_warn_of_nothing(tmp_path):
    text = SVH.replace('<robot name="svh_like">', '<robot name="svh_like" xmlns:xacro="http://www.ros.org/wiki/xacro">')
    text = text.replace(
        '<limit lower="0" upper="0.99" effort="1" velocity="1"/>',
        '<limit lower="0" upper="0.99" effort="1" velocity="1"/><dynamics damping="0.1"/>'
        '<safety_controller k_velocity="1"/><calibration rising="0"/>',
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for source in (
            write(tmp_path, text),
            HANDS / "gripper.urdf",
            *(model_path(f"{n}.urdf") for n in preset_names()),
        ):
            load_hand(source)


def test_bad_tips_arguments():
    with pytest.raises(ValueError, match=r"hand16\.urdf: tips is empty; name one or more links"):
        load_hand("hand16", tips=[])
    for bad in (123, [1, 2], None.__class__):
        with pytest.raises(TypeError, match="tips must be a link name or a sequence of link names"):
            load_hand("hand16", tips=bad)


# size: loading is linear in the joints --------------------------------------------------------------
def _star(count: int) -> str:
    links = "".join(f'<link name="l{i}"/>' for i in range(count))
    joints = "".join(
        f'<joint name="j{i}" type="revolute"><parent link="base"/><child link="l{i}"/><origin xyz="0 0 {i * 1e-3}"/>'
        f'<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
        for i in range(count)
    )
    return f'<robot name="star"><link name="base"/>{links}{joints}</robot>'


def _chain(count: int, mimic: bool) -> str:
    links = "".join(f'<link name="l{i}"/>' for i in range(count + 1))
    joints = "".join(
        f'<joint name="j{i}" type="revolute"><parent link="l{i}"/><child link="l{i + 1}"/><origin xyz="0 0 0.001"/>'
        f'<axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>'
        + (f'<mimic joint="j{i - 1}" multiplier="1"/>' if mimic and i else "")
        + "</joint>"
        for i in range(count)
    )
    return f'<robot name="chain">{links}{joints}</robot>'


@pytest.mark.parametrize(
    ("text", "dof", "tips"),
    [(_star(3000), 3000, 3000), (_chain(3000, mimic=False), 3000, 1), (_chain(3000, mimic=True), 1, 1)],
    ids=["star", "chain", "chain_of_mimics"],
)
def test_thousands_of_joints_load(tmp_path, text, dof, tips):
    """Star, chain and a chain of 3000 mimics each following the one before (quadratic in the joints before:
    about 20 s each at this size, a second or two now)."""
    tree = load_hand(write(tmp_path, text))
    assert tree.dof == dof and len(tree.tip_names) == tips and len(tree.full_joint_names) == 3000
    if dof == 1:
        assert tree.joints(torch.tensor([0.25], dtype=torch.float64)).unique().tolist() == [0.25]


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
