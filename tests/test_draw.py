"""``draw_hand`` and ``fingerik draw``: every link of every pose drawn, equal axes in metres, short titles."""

import runpy
import sys
import warnings

import matplotlib.image
import numpy as np
import pytest
import torch

from fingerik_torch import CoupledFinger, PlanarHand, draw_hand, load_hand
from fingerik_torch.cli import main
from fingerik_torch.draw import poses_between_limits
from fingerik_torch.urdf.load import model_file

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def segments(axes):
    """The drawn segments of one panel as (2, 3) arrays of their end points."""
    return [np.array(line.get_data_3d()).T for line in axes.lines]


@pytest.mark.parametrize("name", ["coupled_hand", "hand16"])
def test_each_pose_gets_a_panel_with_a_segment_per_link_at_the_models_frames(name):
    hand = load_hand(name)
    poses = poses_between_limits(hand, (0.0, 0.5, 1.0))
    figure = draw_hand(hand, poses)
    assert len(figure.axes) == 3
    frames = hand.frames(poses)[..., :3, 3].numpy()  # (3, L, 3)
    for axes, points in zip(figure.axes, frames, strict=True):
        drawn = segments(axes)
        assert len(drawn) == len(hand.link_names) - 1  # one per link but the root
        for segment in drawn:  # each end point is a link's position at this pose
            distance = np.linalg.norm(points[None, :, :] - segment[:, None, :], axis=-1).min(axis=1)
            assert distance.max() < 1e-12
        spans = [np.diff(getattr(axes, f"get_{axis}lim")())[0] for axis in "xyz"]
        assert np.allclose(spans, spans[0])  # equal scale on x, y and z
        assert [getattr(axes, f"get_{axis}label")() for axis in "xy"] == ["x (m)", "y (m)"]
        assert "/" not in axes.get_title() and axes.get_title().startswith(hand.name)


@pytest.mark.parametrize("kind", ["finger", "hand"])
def test_the_papers_finger_and_hand_are_drawn_through_their_trees(kind, tmp_path):
    model = CoupledFinger("index") if kind == "finger" else PlanarHand()
    theta = torch.tensor([0.3, 0.9], dtype=torch.float64)
    q = theta if kind == "finger" else theta.expand(4, 2)
    figure = draw_hand(model, q, tmp_path / "finger.png")
    (axes,) = figure.axes
    assert axes.get_title() == ("index" if kind == "finger" else "hand")
    tips = np.array(axes.collections[0]._offsets3d).T[:, :2]  # the tips' dots, (x, y)
    assert np.allclose(np.sort(tips, axis=0), np.sort(model(q).reshape(-1, 2).numpy(), axis=0), atol=1e-12)
    assert (tmp_path / "finger.png").read_bytes().startswith(PNG_SIGNATURE)


def test_bad_poses_and_titles_are_refused():
    hand = load_hand("coupled_hand")
    with pytest.raises(ValueError, match=r"q: expected joint values of shape \(P, 6\)"):
        draw_hand(hand, torch.zeros(2, 5))
    with pytest.raises(ValueError, match="q: expected finite"):
        draw_hand(hand, torch.full((6,), float("nan")))
    with pytest.raises(ValueError, match="titles: expected 2 titles"):
        draw_hand(hand, torch.zeros(2, 6), titles=["one"])
    with pytest.raises(TypeError, match="model: expected a KinematicTree"):
        draw_hand(object(), torch.zeros(6))


def test_fingerik_draw_writes_a_png_of_the_poses(tmp_path, capsys):
    out = tmp_path / "pictures" / "hand16.png"
    assert main(["draw", "hand16", "--out", str(out), "--poses", "0,0.5"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    image = matplotlib.image.imread(out)
    assert image.shape[1] > 1.5 * image.shape[0]  # two panels side by side


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["draw", "hand16", "--out", "{tmp}/x.txt"], "--out: expected a .png file"),
        (["draw", "no_such_hand", "--out", "{tmp}/x.png"], "cannot load the model 'no_such_hand'"),
        (["draw", "hand16", "--out", "{tmp}/x.png", "--poses", "0,2"], "fractions of the joint ranges in [0, 1]"),
        (["draw", "{tmp}/hand.png", "--out", "{tmp}/hand.png"], "is the input"),
    ],
)
def test_fingerik_draw_bad_input_is_one_line(argv, message, tmp_path, capsys):
    hand = model_file("hand16")
    (tmp_path / "hand.png").write_bytes(hand.read_bytes())  # a URDF named like the picture
    before = (tmp_path / "hand.png").read_bytes()
    with pytest.raises(SystemExit) as exit_info:
        main([arg.replace("{tmp}", str(tmp_path)) for arg in argv])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and message in err, err
    assert (tmp_path / "hand.png").read_bytes() == before


def test_the_module_writes_no_file_when_run(tmp_path, monkeypatch):
    """``python -m fingerik_torch.draw --help`` once wrote a PNG named ``--help``."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["draw.py", "--help"])
    with warnings.catch_warnings():  # the module is imported already: runpy says so
        warnings.simplefilter("ignore", RuntimeWarning)
        runpy.run_module("fingerik_torch.draw", run_name="__main__")
    assert list(tmp_path.iterdir()) == []
