"""``fingerik retarget``: the outputs of a short recording, equal to ``Retargeter.step``; bad input in one line."""

import json

import numpy as np
import pytest
import torch

from fingerik_torch.cli import main
from fingerik_torch.retarget import Retargeter
from fingerik_torch.retarget.human import human_motion

CONFIG = "hand16_vector"
FRAMES = 6


@pytest.fixture(scope="module")
def motion():
    return human_motion("mixed", 24, noise=0.001, seed=5)


@pytest.fixture(scope="module")
def recording(tmp_path_factory, motion):
    """Six frames with a dropped one, in the operator frame and as world landmarks."""
    folder = tmp_path_factory.mktemp("recording")
    keypoints = motion.keypoints[::4][:FRAMES].clone()
    keypoints[2] = float("nan")
    world = motion.world[::4][:FRAMES].clone()
    world[2] = float("nan")
    np.save(folder / "keypoints.npy", keypoints.numpy())
    np.save(folder / "world.npy", world.numpy())
    np.save(folder / "flat.npy", keypoints.reshape(FRAMES, 63).numpy())
    return folder, keypoints


@pytest.fixture(scope="module")
def online(tmp_path_factory, recording):
    folder, _ = recording
    out = tmp_path_factory.mktemp("online")
    assert main(["retarget", CONFIG, str(folder / "keypoints.npy"), "--out", str(out), "--quiet"]) == 0
    return out


def test_outputs(online):
    rt = Retargeter.from_dex_config(CONFIG)
    theta = np.load(online / "joints.npy")
    assert theta.shape == (FRAMES, rt.dof) and np.isfinite(theta).all()
    lines = (online / "joints.csv").read_text().splitlines()
    assert lines[0].split(",") == list(rt.joint_names) and len(lines) == FRAMES + 1
    np.testing.assert_allclose(np.loadtxt(online / "joints.csv", delimiter=",", skiprows=1), theta, rtol=1e-8)
    full = np.load(online / "full_joints.npy")
    assert full.shape == (FRAMES, len(rt.full_joint_names))
    assert (online / "full_joints.csv").read_text().splitlines()[0].split(",") == list(rt.full_joint_names)
    assert np.load(online / "valid.npy").tolist() == [True, True, False, True, True, True]
    np.testing.assert_array_equal(theta[2], theta[1])  # a dropped frame holds the joints
    for figure in ("trajectories.png", "frames.png"):
        assert (online / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((online / "summary.json").read_text())
    assert summary["frames"] == FRAMES and summary["dropped_frames"] == 1 and summary["mode"] == "online"
    assert not list(online.glob(".*.tmp"))


def test_equal_to_step_by_step(online, recording):
    _, keypoints = recording
    rt = Retargeter.from_dex_config(CONFIG)
    with torch.no_grad():
        expected = torch.stack([rt.step(frame) for frame in keypoints.double()])
    np.testing.assert_allclose(np.load(online / "joints.npy"), expected.numpy(), atol=1e-12)


@pytest.mark.slow
def test_landmarks_and_flat_rows_give_the_same_joints(online, recording, tmp_path):
    folder, _ = recording
    for source, extra in (("world.npy", ["--landmarks", "--hand", "right"]), ("flat.npy", [])):
        out = tmp_path / source
        assert main(["retarget", CONFIG, str(folder / source), "--out", str(out), "--quiet", *extra]) == 0
        np.testing.assert_allclose(np.load(out / "joints.npy"), np.load(online / "joints.npy"), atol=1e-7)


@pytest.mark.slow
def test_offline(recording, tmp_path):
    folder, _ = recording
    arguments = ["retarget", CONFIG, str(folder / "keypoints.npy"), "--out", str(tmp_path), "--quiet"]
    assert main([*arguments, "--offline", "--regularization", "0"]) == 0
    assert np.isfinite(np.load(tmp_path / "joints.npy")).all()
    assert json.loads((tmp_path / "summary.json").read_text())["mode"] == "offline"


def bad(tmp_path, capsys, arguments):
    with pytest.raises(SystemExit) as raised:
        main(["retarget", *map(str, arguments), "--out", str(tmp_path / "out"), "--quiet"])
    assert raised.value.code == 2
    message = capsys.readouterr().err
    assert message.count("\n") == 1 and message.startswith("fingerik") and ": error: " in message
    assert not (tmp_path / "out" / "joints.npy").exists()
    return message


def test_bad_keypoints(tmp_path, capsys, recording):
    _, keypoints = recording
    np.save(tmp_path / "shape.npy", np.zeros((4, 20, 3)))
    assert "expected keypoints of shape (F, 21, 3) or (F, 63)" in bad(
        tmp_path, capsys, [CONFIG, tmp_path / "shape.npy"]
    )
    (tmp_path / "keypoints.csv").write_text("1,2,3\n")
    assert "must be a .npy file" in bad(tmp_path, capsys, [CONFIG, tmp_path / "keypoints.csv"])
    (tmp_path / "garbage.npy").write_bytes(b"not an array")
    assert "not a readable .npy array" in bad(tmp_path, capsys, [CONFIG, tmp_path / "garbage.npy"])
    assert "no such file" in bad(tmp_path, capsys, [CONFIG, tmp_path / "absent.npy"])
    np.save(tmp_path / "mm.npy", keypoints.numpy() * 1000)
    assert "millimetres" in bad(tmp_path, capsys, [CONFIG, tmp_path / "mm.npy"])


def test_bad_config_and_options(tmp_path, capsys, recording):
    folder, _ = recording
    keypoints = folder / "keypoints.npy"
    assert "neither a config file nor a bundled config" in bad(tmp_path, capsys, ["no_such_config", keypoints])
    (tmp_path / "bad.yml").write_text("retargeting:\n  type: vector\n  urdf_path: hand16.urdf\n  scale: 2\n")
    assert "unknown keys ['scale']" in bad(tmp_path, capsys, [tmp_path / "bad.yml", keypoints])
    assert "expected a number in (0, 1]" in bad(tmp_path, capsys, [CONFIG, keypoints, "--low-pass-alpha", "0"])
