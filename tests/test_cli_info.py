"""``fingerik info``: a model's joints, couplings, limits, tips and target columns, read against the file itself."""

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from fingerik_torch import Status, load_hand
from fingerik_torch.cli import main
from fingerik_torch.urdf.load import model_file

pytestmark = pytest.mark.usefixtures("one_thread")


def info(capsys, *argv):
    assert main(["info", *map(str, argv)]) == 0
    return capsys.readouterr().out


def mimics_in_file(name):
    """{joint: (leader, multiplier, offset)} straight from the URDF's <mimic> elements."""
    root = ET.parse(model_file(name)).getroot()
    found = {}
    for joint in root.iter("joint"):
        mimic = joint.find("mimic")
        if mimic is not None:
            found[joint.get("name")] = (
                mimic.get("joint"),
                float(mimic.get("multiplier", 1.0)),
                float(mimic.get("offset", 0.0)),
            )
    return found


@pytest.mark.parametrize("name", ["coupled_hand", "hand16"])
def test_info_lists_joints_in_order_with_limits_and_every_mimic_with_its_coupling(name, capsys):
    text = info(capsys, name)
    hand = load_hand(name)
    rows = re.findall(r"^\s+(\d+)\s+(\S+)\s+\S+\s+\[(\S+), (\S+)\] rad$", text, flags=re.MULTILINE)
    assert [row[1] for row in rows] == list(hand.joint_names)  # the columns of q, in order
    assert [int(row[0]) for row in rows] == list(range(hand.dof))
    limits = np.array([[float(row[2]), float(row[3])] for row in rows])
    assert np.allclose(limits, hand.limits.numpy(), rtol=1e-3, atol=1e-4)  # printed to 4 digits
    mimics = mimics_in_file(name)
    assert len(mimics) == len(hand.full_joint_names) - hand.dof
    for joint, (leader, multiplier, offset) in mimics.items():
        (line,) = [line for line in text.splitlines() if line.split() and line.split()[0] == joint]
        coupling = re.search(r"= (\S+) \* (\S+) ([+-]) ([^\s,]+)", line)
        assert coupling.group(2) == leader
        assert float(coupling.group(1)) == pytest.approx(multiplier, rel=1e-6)
        assert float(coupling.group(3) + coupling.group(4)) == pytest.approx(offset, rel=1e-6, abs=1e-12)
    assert f"tips (the T of targets N x T x 3, in order): {', '.join(hand.tip_names)}" in text


def test_the_csv_header_it_prints_heads_a_file_that_fingerik_solve_reads(tmp_path, capsys):
    tips = ("thumb_tip", "index_tip")
    header = info(capsys, "coupled_hand", "--tips", ",".join(tips)).strip().splitlines()
    columns = header[header.index(next(line for line in header if line.startswith("CSV header"))) + 1]
    assert columns == "thumb_tip_x,thumb_tip_y,thumb_tip_z,index_tip_x,index_tip_y,index_tip_z"
    hand = load_hand("coupled_hand", tips=tips)
    q = hand.limits.mean(-1) + torch.tensor([0.1, 0.0, 0.0, 0.0, 0.1, 0.05], dtype=torch.float64)
    rows = hand(torch.stack([q, hand.limits.mean(-1)])).reshape(2, 6).numpy()
    np.savetxt(tmp_path / "t.csv", rows, delimiter=",", header=columns, comments="")
    argv = ["solve", "coupled_hand", tmp_path / "t.csv", "--tips", ",".join(tips), "--out", tmp_path / "o", "--quiet"]
    assert main([str(arg) for arg in argv]) == 0
    assert capsys.readouterr().out.startswith(f"{Status.SOLVED.name} 2,")


def test_info_of_the_papers_finger_says_it_takes_planar_rows_too(capsys):
    text = info(capsys, "index")
    assert re.search(r"index_dip\s+= 0.6175 \* index_pip \+ 0,", text)
    assert "x,y" in text and "unbounded" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["info", "no_such_hand"], "cannot load the model 'no_such_hand'"), (["info", "hand16", "--tips", "x"], "'x'")],
)
def test_info_bad_model_is_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and message in err, err
