"""The ``fingerik`` command line: demo output, bad input as one line and exit status 2, benchmark forwarding."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fingerik_torch import PRESETS, CoupledFinger
from fingerik_torch.cli import main

ROOT = Path(__file__).resolve().parents[1]


def run_main(argv, capsys):
    """``main(argv)`` as the console script runs it: (exit status, stdout, stderr)."""
    try:
        status = main(argv)
    except SystemExit as exit_:
        status = exit_.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def assert_usage_error(status, err, *words):
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("fingerik") and "error:" in lines[0]
    assert "Traceback" not in err
    for word in words:
        assert word in lines[0], lines[0]


def test_demo_prints_the_tip_of_every_preset_from_the_finger_module(capsys):
    status, out, _ = run_main(["demo", "--theta1", "10", "--theta2", "30"], capsys)
    assert status == 0
    theta = torch.tensor([0.17453292519943295, 0.5235987755982988], dtype=torch.float64)
    for name, spec in PRESETS.items():
        line = next(line for line in out.splitlines() if line.strip().startswith(f"{name}:"))
        tip = CoupledFinger(spec)(theta) * 1e3
        assert f"({float(tip[0]):8.3f}, {float(tip[1]):8.3f}) mm" in line
        assert line.endswith("] mm/rad")  # the Jacobian's unit


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["reproduce", "--out", "{tmp}", "--fingers", "thumb"], ("unknown finger", "thumb")),
        (["reproduce", "--out", "{tmp}", "--fingers", "ring"], ("ring", "Table 2")),
        (["reproduce", "--out", "{tmp}", "--targets", "-3"], ("--targets", "-3")),
        (["reproduce", "--out", "{tmp}", "--seed", "-1"], ("--seed",)),
        (["reproduce", "--out", "{tmp}", "--max-iterations", "0"], ("--max-iterations",)),
        (["study", "--out", "{tmp}", "--seeds", "-20"], ("--seeds",)),
        (["study", "--out", "{tmp}", "--adam-lr", "nan"], ("--adam-lr",)),
        (["reproduce"], ("--out",)),
        (["reproduce", "--out", "{tmp}", "--bogus"], ("--bogus",)),
        (["frobnicate"], ("frobnicate",)),
        ([], ("command",)),
    ],
)
def test_bad_arguments_give_one_line_and_status_2(argv, words, tmp_path, capsys):
    argv = [arg.replace("{tmp}", str(tmp_path / "out")) for arg in argv]
    status, _, err = run_main(argv, capsys)
    assert_usage_error(status, err, *words)
    assert not (tmp_path / "out").exists()  # nothing was run


def test_output_path_that_is_a_file(tmp_path, capsys):
    afile = tmp_path / "results.txt"
    afile.write_text("keep me")
    for out in (afile, afile / "figures"):
        status, _, err = run_main(["reproduce", "--out", str(out), "--targets", "1"], capsys)
        assert_usage_error(status, err, str(afile))
    assert afile.read_text() == "keep me"


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes into read-only folders")
def test_output_path_in_a_read_only_folder(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        status, _, err = run_main(["study", "--out", str(locked / "out"), "--seeds", "1"], capsys)
    finally:
        locked.chmod(0o700)
    assert_usage_error(status, err, "cannot write")


def test_console_entry_point_gives_no_traceback(tmp_path):
    """The same through a fresh interpreter: stderr is exactly one line, stdout empty."""
    command = [sys.executable, "-m", "fingerik_torch.cli", "reproduce", "--out", str(tmp_path), "--fingers", "pinky"]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2
    assert result.stdout == ""
    assert len(result.stderr.strip().splitlines()) == 1 and "unknown finger" in result.stderr


def test_benchmark_forwards_its_arguments_to_its_parser(capsys):
    status, out, _ = run_main(["benchmark", "--help"], capsys)
    assert status == 0
    assert out.startswith("usage: fingerik benchmark")
    assert "--max-n-online" in out  # the finger suite's own option, so the benchmark's parser answered
    text = " ".join(out.split())  # undo argparse's line wrapping
    assert text.count("(default: 0.5)") == 1 and "(default: None)" not in text
    assert "(default: cpu, and cuda if present) (default" not in text  # each default said once


def test_benchmark_bad_argument_is_one_line(capsys):
    status, _, err = run_main(["benchmark", "--n", "0"], capsys)
    assert_usage_error(status, err, "--n")


def test_top_level_help_is_plain_text(capsys):
    status, out, _ = run_main(["--help"], capsys)
    assert status == 0
    assert "``" not in out and "traceback" not in out.lower()
