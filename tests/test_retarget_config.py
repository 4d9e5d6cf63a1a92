"""dex-retargeting configs: the bundled ones load and build, overrides, and each bad config's clear error."""

import math
import shutil
import textwrap

import pytest

from fingerik_torch.models import model_path
from fingerik_torch.retarget import DexPilotObjective, PositionObjective, Retargeter, VectorObjective
from fingerik_torch.retarget.config import (
    CONFIG_DIR,
    build_model,
    config_names,
    read_dex_config,
    robot_side,
)
from fingerik_torch.tree.description import Joint, Robot
from fingerik_torch.urdf.read import read_urdf
from fingerik_torch.urdf.write import robot_urdf

VECTOR = """\
retargeting:
  type: vector
  urdf_path: hand16.urdf
  target_origin_link_names: ["palm", "palm", "palm", "palm"]
  target_task_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip"]
  target_link_human_indices: [[0, 0, 0, 0], [4, 8, 12, 16]]
  scaling_factor: 1.3
  low_pass_alpha: 0.2
"""


def write(tmp_path, text, name="config.yml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_every_bundled_config_builds():
    names = config_names()
    assert len(names) >= 21 and all((CONFIG_DIR / f"{name}.yml").is_file() for name in names)
    for name in names:
        rt = Retargeter.from_dex_config(name)
        kind = name.rsplit("_", 1)[1]
        expected = {"vector": VectorObjective, "position": PositionObjective, "dexpilot": DexPilotObjective}[kind]
        assert isinstance(rt.objective, expected), name
        assert rt.config.urdf_path == model_path(rt.config.urdf_path.name).resolve()
        assert set(rt.objective.links) <= set(rt.model.link_names), name
        if rt.config.add_dummy_free_joint:
            assert rt.joint_names[:3] == tuple(f"dummy_{axis}_translation_joint" for axis in "xyz")


def test_values_and_defaults(tmp_path):
    rt = Retargeter.from_dex_config(write(tmp_path, VECTOR))
    assert rt.regularization == pytest.approx(4e-3)  # dex-retargeting's normal_delta default
    assert rt.low_pass_alpha == pytest.approx(0.2)
    assert float(rt.objective.scaling) == pytest.approx(1.3) and rt.objective.huber_delta == pytest.approx(0.02)
    assert rt.joint_names == build_model(rt.config).joint_names and rt.hand == "right"
    assert rt.objective.links == ("palm", "thumb_tip", "index_tip", "middle_tip", "ring_tip")


def test_overrides(tmp_path):
    path = write(tmp_path, VECTOR)
    rt = Retargeter.from_dex_config(path, regularization=0.0, low_pass_alpha=1.0, scaling=1.1, huber_delta=0.01)
    assert rt.regularization == 0.0 and rt.low_pass_alpha == 1.0
    assert float(rt.objective.scaling) == pytest.approx(1.1) and rt.objective.huber_delta == pytest.approx(0.01)
    assert Retargeter.from_dex_config(path, normal_delta=0.02).regularization == pytest.approx(0.02)
    assert Retargeter.from_dex_config(path, low_pass_alpha=-1).low_pass_alpha == 1.0  # outside [0, 1]: no filter
    with pytest.raises(TypeError, match="unknown override 'regularisation'"):
        Retargeter.from_dex_config(path, regularisation=0.0)
    with pytest.raises(TypeError, match="same key"):
        Retargeter.from_dex_config(path, scaling=1.0, scaling_factor=1.2)


def test_dexpilot_huber_delta_is_dex_retargeting_s_unless_set(tmp_path):
    assert Retargeter.from_dex_config("hand16_dexpilot").objective.huber_delta == pytest.approx(0.03)
    assert Retargeter.from_dex_config("hand16_dexpilot", huber_delta=0.01).objective.huber_delta == 0.01
    rt = Retargeter.from_dex_config("hand16_dexpilot", project_dist=0.02, escape_dist=0.04)
    assert (rt.objective.project_dist, rt.objective.escape_dist) == (0.02, 0.04)


def test_joints_mimic_and_free_base(tmp_path):
    inspire = Retargeter.from_dex_config("inspire_like_vector")
    independent = Retargeter.from_dex_config("inspire_like_vector", ignore_mimic_joint=True)
    assert inspire.dof == 6 and independent.dof == len(independent.full_joint_names) == 12
    held = Retargeter.from_dex_config("hand16_vector", target_joint_names=["index_joint_1", "thumb_joint_0"])
    assert held.held.tolist() == [name not in ("index_joint_1", "thumb_joint_0") for name in held.joint_names]
    free = Retargeter.from_dex_config("hand16_position", target_joint_names=["index_joint_1"])
    assert free.joint_names[:6] == tuple(f"dummy_{a}_{k}_joint" for k in ("translation", "rotation") for a in "xyz")
    assert free.held.tolist()[:6] == [False] * 6
    with pytest.raises(ValueError, match=r"\['index_intermediate'\] follow others by <mimic>"):
        Retargeter.from_dex_config("inspire_like_vector", target_joint_names=["index_proximal", "index_intermediate"])


def test_urdf_dir_and_the_config_s_folder(tmp_path):
    shutil.copy(model_path("hand16.urdf"), tmp_path / "my_hand.urdf")
    text = VECTOR.replace("hand16.urdf", "my_hand.urdf")
    beside = Retargeter.from_dex_config(write(tmp_path, text))  # not bundled: beside the config
    assert beside.config.urdf_path == (tmp_path / "my_hand.urdf").resolve()
    elsewhere = tmp_path / "configs"
    elsewhere.mkdir()
    rt = Retargeter.from_dex_config(write(elsewhere, text), urdf_dir=tmp_path)
    assert rt.config.urdf_path == (tmp_path / "my_hand.urdf").resolve()
    with pytest.raises(ValueError, match=r"urdf_path 'my_hand.urdf' is not a file \(looked for .*\); pass urdf_dir="):
        Retargeter.from_dex_config(write(elsewhere, text), urdf_dir=elsewhere)
    with pytest.raises(ValueError, match=r"urdf_dir .* is not a folder"):
        Retargeter.from_dex_config(write(elsewhere, text), urdf_dir=tmp_path / "nowhere")


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (
            ("  scaling_factor: 1.3", "  scaling_factor: 1.3\n  scaling_facter: 1.0"),
            r"unknown keys \['scaling_facter'\]",
        ),
        (("retargeting:", "extra: 1\nretargeting:"), r"unknown top-level keys \['extra'\]"),
        (("retargeting:", "retarget:"), "expected a top-level key 'retargeting:'"),
        (('"ring_tip"]', '"ring_tipp"]'), r"links \['ring_tipp'\] are not links of hand16.urdf; its links are"),
        (("hand16.urdf", "no_such_hand.urdf"), "urdf_path 'no_such_hand.urdf' is not a file"),
        (("type: vector", "type: angles"), "type must be one of"),
        (("  type: vector\n", ""), "missing key 'type'"),
        (("[[0, 0, 0, 0], [4, 8, 12, 16]]", "[[0, 0, 0], [4, 8, 12]]"), "must be 2 lists of 4 keypoints"),
        (("[[0, 0, 0, 0], [4, 8, 12, 16]]", "[[0, 0, 0, 0], [4, 8, 12, 21]]"), "keypoint indices 0..20"),
        (('["palm", "palm", "palm", "palm"]', '["palm", "palm"]'), "expected one origin per task link"),
        (
            ("  target_link_human_indices", "  add_dummy_free_joint: true\n  target_link_human_indices"),
            "add_dummy_free_joint is supported for position retargeting only",
        ),
        (("low_pass_alpha: 0.2", "low_pass_alpha: 0"), "low_pass_alpha 0 holds the first frame forever"),
        (("low_pass_alpha: 0.2", "has_joint_limits: false"), "has_joint_limits: false is not supported"),
        (("scaling_factor: 1.3", "scaling_factor: -1"), "scaling_factor must be a number > 0"),
        (("scaling_factor: 1.3", "scaling_factor: .nan"), "scaling_factor must be a finite number"),
        (("scaling_factor: 1.3", "scaling_factor: [1]"), "scaling_factor must be a finite number"),
        (("low_pass_alpha: 0.2", "ignore_mimic_joint: yes please"), "ignore_mimic_joint must be true or false"),
        (('target_task_link_names: ["thumb_tip"', "target_task_link_names: [3"), "must be a list of names"),
        (("[[0, 0, 0, 0], [4, 8, 12, 16]]", "[[0, 0, 0, 0], [4, 8, 12, 16]"), "not valid YAML"),
    ],
)
def test_bad_config(tmp_path, change, match):
    text = VECTOR.replace(*change)
    assert text != VECTOR
    path = write(tmp_path, text)
    with pytest.raises(ValueError, match=match) as raised:
        Retargeter.from_dex_config(path)
    assert "no_such_hand" in match or "not valid" in match or str(path) in str(raised.value)


def test_missing_keys_of_each_type(tmp_path):
    for kind, needs in (("position", "target_link_names"), ("DexPilot", "finger_tip_link_names")):
        path = write(tmp_path, f"retargeting:\n  type: {kind}\n  urdf_path: hand16.urdf\n")
        with pytest.raises(ValueError, match=f"{kind} retargeting needs the keys .*{needs}"):
            read_dex_config(path)
    with pytest.raises(ValueError, match="cannot read the config"):
        read_dex_config(tmp_path / "absent.yml")
    with pytest.raises(ValueError, match="neither a config file nor a bundled config"):
        read_dex_config("no_such_config")


def test_position_indices_as_dex_retargeting_writes_them(tmp_path):
    text = """\
    retargeting:
      type: position
      urdf_path: hand16.urdf
      target_link_names: ["thumb_tip", "index_tip"]
      target_link_human_indices: [[4], [8]]
    """
    config = read_dex_config(write(tmp_path, text))  # dex-retargeting squeezes (2, 1) to (2,)
    assert config.target_link_human_indices == (4, 8)


def test_robot_side_of_a_hand_turned_over(tmp_path):
    """A hand whose thumb is at -y of its root (hand16 turned by 180 degrees about z) reads as a left hand."""
    robot = read_urdf(model_path("hand16.urdf"))
    turn = Joint("turn", "fixed", "turned_root", robot.root, rpy=(0.0, 0.0, math.pi))
    turned = Robot(robot.name, ("turned_root", *robot.links), (turn, *robot.joints))
    (tmp_path / "turned.urdf").write_text(robot_urdf(turned))
    rt = Retargeter.from_dex_config(write(tmp_path, VECTOR.replace("hand16.urdf", "turned.urdf")))
    assert rt.hand == "left" and robot_side(rt.config, build_model(rt.config)) == "left"
    assert Retargeter.from_dex_config("hand16_vector").hand == "right"


def test_a_root_frame_turned_away_from_the_operator_frame_warns(tmp_path):
    robot = read_urdf(model_path("hand16.urdf"))
    turn = Joint("turn", "fixed", "turned_root", robot.root, rpy=(0.0, 0.0, math.pi / 2))
    turned = Robot(robot.name, ("turned_root", *robot.links), (turn, *robot.joints))
    (tmp_path / "turned.urdf").write_text(robot_urdf(turned))
    with pytest.warns(UserWarning, match="does not look like the operator frame"):
        rt = Retargeter.from_dex_config(write(tmp_path, VECTOR.replace("hand16.urdf", "turned.urdf")))
    assert rt.hand is None
