"""``fingerik solve``: targets files in, joints, errors and statuses out, in chunks; bad files: one line, status 2."""

import csv
import math
import re

import numpy as np
import pytest
import torch

from fingerik_torch import CoupledFinger, Status, load_hand
from fingerik_torch.cli import main

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def hand():
    return load_hand("coupled_hand")


def hand_targets(hand, count, seed=0):
    lower, upper = hand.limits[:, 0], hand.limits[:, 1]
    uniform = torch.rand(count, hand.dof, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return hand(lower + (0.05 + 0.9 * uniform) * (upper - lower)).numpy()  # (N, 5, 3)


def run(capsys, *argv):
    try:
        code = main([str(arg) for arg in argv])
    except SystemExit as exit_:
        code = exit_.code
    out, err = capsys.readouterr()
    return code, out, err


def summary(out):
    """The first stdout line, ``SOLVED 39, UNREACHABLE 0, ...``, as {name: count}: every Status, by name."""
    counts = dict(item.rsplit(" ", 1) for item in out.splitlines()[0].split(", "))
    assert list(counts) == [member.name for member in Status]
    return {name: int(count.replace(",", "")) for name, count in counts.items()}


def expected(**counts):
    return {member.name: counts.get(member.name, 0) for member in Status}


def test_hand_npy_in_chunks(hand, tmp_path, capsys):
    targets = hand_targets(hand, 40)
    targets[5, 2, 0] = math.nan
    np.save(tmp_path / "targets.npy", targets)
    code, out, err = run(
        capsys, "solve", "coupled_hand", tmp_path / "targets.npy", "--out", tmp_path / "a", "--chunk", 7
    )
    assert code == 0 and summary(out) == expected(SOLVED=39, INVALID=1)
    assert "1 of 40 targets were not solved (INVALID 1: " in err  # the summary of the failures, not strict
    assert "solve targets.npy [" in err and "40/40 targets" in err  # the progress bar
    joints, errors = np.load(tmp_path / "a" / "joints.npy"), np.load(tmp_path / "a" / "errors.npy")
    status, tip_errors = np.load(tmp_path / "a" / "status.npy"), np.load(tmp_path / "a" / "tip_errors.npy")
    assert joints.shape == (40, 6) and errors.shape == (40,) and tip_errors.shape == (40, 5) and status.dtype == np.int8
    assert status[5] == Status.INVALID and (np.delete(status, 5) == Status.SOLVED).all()
    tips = hand(torch.from_numpy(joints)).numpy()
    assert np.nanmax(np.linalg.norm(tips - targets, axis=-1)[status == Status.SOLVED]) <= 1e-9
    assert "INVALID" in (tmp_path / "a" / "status.txt").read_text()
    code, _, _ = run(capsys, "solve", "coupled_hand", tmp_path / "targets.npy", "--out", tmp_path / "b", "--quiet")
    assert code == 0 and np.allclose(np.load(tmp_path / "b" / "joints.npy"), joints, rtol=0, atol=1e-10)  # one chunk


def test_finger_csv_with_header_to_csv(tmp_path, capsys):
    finger = CoupledFinger("index")
    theta = torch.tensor([[0.2, 0.5], [0.7, 1.1], [-0.3, 0.9]], dtype=torch.float64)
    path = tmp_path / "finger.csv"
    path.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in finger(theta).tolist()) + "0.3,0.0\n")
    for solver in ("dls", "exact"):
        code, out, _ = run(capsys, "solve", "index", path, "--out", tmp_path / solver, "--solver", solver, "--quiet")
        assert code == 0 and summary(out) == expected(SOLVED=3, UNREACHABLE=1)
        with (tmp_path / solver / "results.csv").open() as file:
            rows = list(csv.DictReader(file))
        assert [row["status"] for row in rows] == ["SOLVED"] * 3 + ["UNREACHABLE"]
        solved = torch.tensor([[float(row["theta1"]), float(row["theta2"])] for row in rows[:3]], dtype=torch.float64)
        assert torch.allclose(solved, theta, atol=1e-9) and float(rows[3]["error"]) > 0.1


def test_hand_csv_rows_of_3t_with_weights(hand, tmp_path, capsys):
    targets = hand_targets(hand, 6).reshape(6, 15)
    targets[:, 12:] = np.nan  # the thumb is not given
    np.savetxt(tmp_path / "hand.csv", targets, delimiter=",")
    argv = ["solve", "coupled_hand", tmp_path / "hand.csv", "--out", tmp_path / "w", "--format", "npy", "--quiet"]
    code, out, _ = run(capsys, *argv, "--weights", "1,1,1,1,0")
    assert code == 0 and summary(out) == expected(SOLVED=6)
    assert np.isinf(np.load(tmp_path / "w" / "tip_errors.npy")[:, 4]).all()
    code, out, _ = run(capsys, "solve", "coupled_hand", tmp_path / "hand.csv", "--out", tmp_path / "v", "--quiet")
    assert code == 0 and summary(out) == expected(INVALID=6)


def write_bad(tmp_path, name, content):
    path = tmp_path / name
    if isinstance(content, np.ndarray):
        np.save(path, content)
    else:
        path.write_bytes(content)
    return path


BAD = [
    ("missing.npy", None, "index", r"missing\.npy: no such file"),
    ("targets.txt", b"0.05,0.05\n", "index", r"targets\.txt: targets must be a \.npy or \.csv file"),
    ("garbage.npy", b"\x93NUMPY garbage", "index", r"garbage\.npy: not a readable \.npy array"),
    ("strings.npy", np.array([["a", "b"]]), "index", r"strings\.npy: expected an array of numbers"),
    ("flat.npy", np.zeros(5), "index", r"flat\.npy: expected targets N x 2 .* got \(5,\)"),
    ("wide.npy", np.zeros((4, 5, 2)), "coupled_hand", r"wide\.npy: expected targets N x 2"),
    ("hand16.npy", np.zeros((4, 5, 3)), "hand16", r"hand16\.npy: rows of 15 numbers do not fit 'hand16'"),
    ("empty.csv", b"", "index", r"empty\.csv: no targets in the file"),
    ("ragged.csv", b"0.05,0.05\n0.1\n", "index", r"ragged\.csv: line 2 has 1 values, expected 2"),
    ("text.csv", b"0.05,0.05\n0.1,abc\n", "index", r"text\.csv: line 2 is not numbers"),
    ("latin.csv", b"x,y\n0.05,\xff\n", "index", r"latin\.csv: cannot read the file"),
    ("ok.csv", b"0.05,0.05\n", "no_such_model", r"cannot load the model 'no_such_model'"),
]


@pytest.mark.parametrize(("name", "content", "model", "message"), BAD, ids=[row[0] for row in BAD])
def test_bad_files_get_one_line_and_status_2(tmp_path, capsys, name, content, model, message):
    path = tmp_path / name if content is None else write_bad(tmp_path, name, content)
    with pytest.raises(SystemExit) as exit_info:
        main(["solve", model, str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and err.startswith("fingerik: error: ")
    assert re.search(message, err), err


def test_bad_options_get_one_line(hand, tmp_path, capsys):
    np.save(tmp_path / "t.npy", hand_targets(hand, 2))
    for extra, message in (
        (["--tips", "index_tip,nope"], "tip 'nope' is not a link"),
        (["--weights", "1,2"], "--weights: got 2 weights, expected 5"),
        (["--weights", "1,-1,1,1,1"], "weights must be finite and >= 0"),
        (["--solver", "exact"], "--solver exact serves the paper's planar fingers"),
        (["--chunk", "0"], "expected an integer >= 1"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(["solve", "coupled_hand", str(tmp_path / "t.npy"), "--out", str(tmp_path / "o"), "--quiet", *extra])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.count("\n") == 1 and message in err, err


# --strict, the summary of failures, the millimetre hint ------------------------------------------
def test_strict_exits_1_when_a_target_is_not_solved_and_writes_the_outputs(hand, tmp_path, capsys):
    targets = hand_targets(hand, 12)
    np.save(tmp_path / "good.npy", targets)
    code, out, err = run(capsys, "solve", "coupled_hand", tmp_path / "good.npy", "--out", tmp_path / "g", "--strict")
    assert code == 0 and summary(out) == expected(SOLVED=12) and "not solved" not in err
    targets[3, 0, 1] = math.inf
    np.save(tmp_path / "bad.npy", targets)
    argv = ["solve", "coupled_hand", tmp_path / "bad.npy", "--out", tmp_path / "b", "--quiet"]
    code, out, err = run(capsys, *argv, "--strict")
    assert code == 1 and summary(out) == expected(SOLVED=11, INVALID=1)
    (line,) = err.splitlines()
    assert line.startswith("fingerik: error: 1 of 12 targets were not solved (INVALID 1: ")
    assert Status.INVALID.explanation in line and "outputs were written" in line
    assert np.load(tmp_path / "b" / "status.npy")[3] == Status.INVALID  # written, to see which one failed
    code, out, err = run(capsys, *argv)
    assert code == 0 and err.startswith("fingerik: 1 of 12 targets were not solved") and "error" not in err


@pytest.mark.parametrize("model", ["index", "coupled_hand"])
def test_targets_in_millimetres_get_the_hint(hand, model, tmp_path, capsys):
    if model == "index":
        finger = CoupledFinger("index")
        targets = finger(torch.tensor([[0.2, 0.5], [0.7, 1.1]], dtype=torch.float64)).numpy()
    else:
        targets = hand_targets(hand, 3)
    np.save(tmp_path / "mm.npy", targets * 1e3)  # millimetres where metres are expected
    argv = ["solve", model, tmp_path / "mm.npy", "--out", tmp_path / "o", "--quiet"]
    for strict, status in ((False, 0), (True, 1)):
        code, out, err = run(capsys, *argv, *(["--strict"] if strict else []))
        assert code == status and summary(out)["SOLVED"] == 0
        assert "m from the workspace: were the targets given in millimetres?" in err, err
    np.save(tmp_path / "metres.npy", targets)
    code, _, err = run(capsys, "solve", model, tmp_path / "metres.npy", "--out", tmp_path / "m", "--quiet", "--strict")
    assert code == 0 and "millimetres" not in err


def test_tips_chooses_the_finger_of_a_hand_file_for_planar_targets(tmp_path, capsys):
    finger = CoupledFinger("middle")
    theta = torch.tensor([[0.2, 0.5], [0.4, 0.9]], dtype=torch.float64)
    path = tmp_path / "middle.csv"
    np.savetxt(path, finger(theta).numpy(), delimiter=",")
    code, _, err = run(capsys, "solve", "hand", path, "--out", tmp_path / "o", "--quiet")
    assert code == 2 and "--tips" in err and "tip_link" not in err  # the option the command has
    code, out, _ = run(capsys, "solve", "hand", path, "--out", tmp_path / "o", "--quiet", "--tips", "middle_tip")
    assert code == 0 and summary(out) == expected(SOLVED=2)
    with (tmp_path / "o" / "results.csv").open() as file:
        solved = [[float(row["theta1"]), float(row["theta2"])] for row in csv.DictReader(file)]
    assert np.allclose(solved, theta.numpy(), atol=1e-8)
    code, _, err = run(capsys, "solve", "hand", path, "--out", tmp_path / "o", "--tips", "index_tip,middle_tip")
    assert code == 2 and "--tips: N x 2 targets are for one planar finger" in err


@pytest.mark.parametrize("argv, restarts", [((), None), (("--restarts", 3), 3)])
def test_restarts_default_to_the_solvers(hand, tmp_path, capsys, monkeypatch, argv, restarts):
    from fingerik_torch.cli import solve_job

    seen = []
    real = solve_job.solve_dls

    def spy(*args, **kwargs):
        seen.append(kwargs["restarts"])
        return real(*args, **kwargs)

    monkeypatch.setattr(solve_job, "solve_dls", spy)
    np.save(tmp_path / "targets.npy", hand_targets(hand, 4))
    code, out, _ = run(capsys, "solve", "coupled_hand", tmp_path / "targets.npy", "--out", tmp_path / "o", *argv)
    assert code == 0 and summary(out) == expected(SOLVED=4) and seen == [restarts]
