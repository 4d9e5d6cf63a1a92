"""The command line never loses data: outputs all or nothing, never onto an input, a failed run says so.

Each case would have destroyed its input or left outputs that look valid before outputs were staged
beside their destinations and renamed only at the end of a successful run.
"""

import errno
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.cli import main, solve_job
from fingerik_torch.output import OutputError, output_files, write_text

pytestmark = pytest.mark.usefixtures("one_thread")

ROWS, BAD_ROW, CHUNK = 300, 251, 100
NPY_OUTPUTS = ("joints.npy", "errors.npy", "tip_errors.npy", "status.npy", "status.txt")


@pytest.fixture(scope="module")
def targets():
    """(300, 5, 3) reachable targets of coupled_hand."""
    hand = load_hand("coupled_hand")
    lower, upper = hand.limits.unbind(-1)
    uniform = torch.rand(ROWS, hand.dof, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    return hand(lower + (0.05 + 0.9 * uniform) * (upper - lower)).numpy()


def run(capsys, *argv):
    try:
        code = main([str(arg) for arg in argv])
    except SystemExit as exit_:
        code = exit_.code
    out, err = capsys.readouterr()
    return code, out, err


def write_csv(path, rows):
    np.savetxt(path, rows.reshape(len(rows), -1), delimiter=",")
    return path


def snapshot(folder):
    """Every file in ``folder`` (temporary ones included) and its bytes."""
    return {path.name: path.read_bytes() for path in Path(folder).iterdir()}


def assert_no_temporary_files(folder):
    assert not [path.name for path in Path(folder).iterdir() if path.name.endswith(".tmp")]


# an input under an output's name ------------------------------------------------------------------
@pytest.mark.parametrize("name", ["results.csv", "joints.npy", "errors.npy", "status.npy", "tip_errors.npy"])
@pytest.mark.parametrize("link", ["same", "symlink", "hardlink"])
def test_an_input_in_the_output_folder_under_an_outputs_name_is_refused(targets, tmp_path, capsys, name, link):
    folder = tmp_path / "ow"
    folder.mkdir()
    source = folder / name if link == "same" else tmp_path / f"targets{Path(name).suffix}"
    if name.endswith(".csv"):
        write_csv(source, targets)
    else:
        np.save(source, targets)
    if link == "symlink":
        (folder / name).symlink_to(source)
    elif link == "hardlink":
        os.link(source, folder / name)
    before = snapshot(folder)
    code, out, err = run(capsys, "solve", "coupled_hand", folder / name, "--out", folder, "--quiet")
    assert code == 2 and out == ""
    (line,) = err.splitlines()
    assert f"output {str(folder / name)!r} is the input" in line and "no output was written" in line
    assert snapshot(folder) == before  # the input intact, nothing else written, no temporary file left
    assert source.read_bytes() == before[name]


def test_an_input_elsewhere_in_the_output_folder_is_solved_and_kept(targets, tmp_path, capsys):
    folder = tmp_path / "ow"
    folder.mkdir()
    np.save(folder / "targets.npy", targets)
    kept = (folder / "targets.npy").read_bytes()
    code, _, _ = run(capsys, "solve", "coupled_hand", folder / "targets.npy", "--out", folder, "--quiet")
    assert code == 0 and (folder / "targets.npy").read_bytes() == kept
    assert np.load(folder / "joints.npy").shape == (ROWS, 6)


# a run that fails part-way -----------------------------------------------------------------------
@pytest.mark.parametrize("output_format", ["npy", "csv"])
@pytest.mark.parametrize("previous", [False, True])
def test_a_bad_line_part_way_leaves_no_outputs_that_look_valid(targets, tmp_path, capsys, output_format, previous):
    good = write_csv(tmp_path / "good.csv", targets)
    lines = good.read_text().splitlines(keepends=True)
    lines[BAD_ROW - 1] = "0.1,0.2\n"  # a short line in the third chunk, after two chunks were solved and written
    bad = tmp_path / "bad.csv"
    bad.write_text("".join(lines))
    out = tmp_path / "out"
    argv = ["--chunk", CHUNK, "--format", output_format, "--quiet"]
    if previous:  # an earlier run's outputs, from other targets
        assert run(capsys, "solve", "coupled_hand", good, "--out", out, *argv)[0] == 0
    before = snapshot(out) if previous else {}
    code, _, err = run(capsys, "solve", "coupled_hand", bad, "--out", out, *argv)
    assert code == 2
    (line,) = err.splitlines()
    assert f"line {BAD_ROW} has 2 values, expected 15" in line and "no output was written" in line
    if previous:
        assert "untouched" in line
    assert (snapshot(out) if out.exists() else {}) == before  # nothing new: no 300-row status.npy of zeros
    if out.exists():
        assert_no_temporary_files(out)


@pytest.mark.parametrize("output_format", ["npy", "csv"])
def test_a_write_failure_leaves_the_previous_outputs_untouched(targets, tmp_path, capsys, monkeypatch, output_format):
    out = tmp_path / "out"
    np.save(tmp_path / "first.npy", targets)
    np.save(tmp_path / "second.npy", targets[::-1].copy())
    argv = ["--out", out, "--chunk", CHUNK, "--format", output_format, "--quiet"]
    assert run(capsys, "solve", "coupled_hand", tmp_path / "first.npy", *argv)[0] == 0
    before = snapshot(out)
    outputs = solve_job._CsvOutputs if output_format == "csv" else solve_job._NpyOutputs
    write, calls = outputs.write, []

    def write_then_fill_the_disk(self, values):
        calls.append(len(values["status"]))
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(out / "results.csv"))
        write(self, values)

    monkeypatch.setattr(outputs, "write", write_then_fill_the_disk)
    code, _, err = run(capsys, "solve", "coupled_hand", tmp_path / "second.npy", *argv)
    assert code == 2 and calls == [CHUNK, CHUNK]
    (line,) = err.splitlines()
    assert os.strerror(errno.ENOSPC) in line and "no output was written" in line and "untouched" in line
    assert snapshot(out) == before


def test_a_finger_run_removes_an_earlier_hand_runs_tip_errors(targets, tmp_path, capsys):
    out = tmp_path / "out"
    np.save(tmp_path / "hand.npy", targets[:4])
    np.save(tmp_path / "finger.npy", np.array([[0.05, 0.05], [0.06, 0.02]]))
    assert run(capsys, "solve", "coupled_hand", tmp_path / "hand.npy", "--out", out, "--quiet")[0] == 0
    assert {path.name for path in out.iterdir()} == set(NPY_OUTPUTS)
    assert run(capsys, "solve", "index", tmp_path / "finger.npy", "--out", out, "--quiet")[0] == 0
    assert {path.name for path in out.iterdir()} == set(NPY_OUTPUTS) - {"tip_errors.npy"}  # one run's files


# every writing command goes through the same set of outputs --------------------------------------
def test_reproduce_that_fails_part_way_writes_none(tmp_path, capsys, monkeypatch):
    from fingerik_torch.reproduce import paper

    save, saved = paper.save_figure, []

    def save_then_fail(figure, path, **options):
        if saved:
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(path))
        saved.append(save(figure, path, **options))
        return saved[-1]

    monkeypatch.setattr(paper, "save_figure", save_then_fail)
    out = tmp_path / "out"
    code, _, err = run(capsys, "reproduce", "--out", out, "--fingers", "middle", "--targets", "1", "--quiet")
    assert code == 2 and "no output was written" in err and len(saved) == 1
    assert list(out.iterdir()) == []  # the figure drawn before the failure was not renamed into place


def test_output_files_commit_all_or_nothing(tmp_path):
    (tmp_path / "b.txt").write_text("earlier")
    with output_files():
        write_text(tmp_path / "a.txt", "new a")
        with output_files() as inner:  # joins the outer set
            write_text(tmp_path / "b.txt", "new b")
            assert inner.destinations == [tmp_path / "a.txt", tmp_path / "b.txt"]
        assert not (tmp_path / "a.txt").exists() and (tmp_path / "b.txt").read_text() == "earlier"
    assert (tmp_path / "a.txt").read_text() == "new a" and (tmp_path / "b.txt").read_text() == "new b"
    with pytest.raises(KeyError), output_files():
        write_text(tmp_path / "a.txt", "newer a")
        raise KeyError("fails")
    assert (tmp_path / "a.txt").read_text() == "new a"
    assert sorted(path.name for path in tmp_path.iterdir()) == ["a.txt", "b.txt"]
    with pytest.raises(OutputError, match="is the input"), output_files(inputs=[tmp_path / "a.txt"]):
        write_text(tmp_path / "a.txt", "over the input")
    assert (tmp_path / "a.txt").read_text() == "new a"
