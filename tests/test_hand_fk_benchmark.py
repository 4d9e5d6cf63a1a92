"""A tiny run of the benchmark's hand FK suite: its rows, the agreement of the two kernels, its bars."""

from __future__ import annotations

import json

import pytest

from fingerik_torch.benchmark import main
from fingerik_torch.benchmark.hand_fk import BASELINE, JACOBIAN, OURS


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    argv = ["--suites", "hand_fk", "--hand-fk-n", "8", "16", "--hand-fk-pk-chunk", "5"]
    argv += [
        "--min-seconds",
        "0",
        "--max-repeats",
        "1",
        "--devices",
        "cpu",
        "--quiet",
        "--no-memory",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    return json.loads((out / "benchmark.json").read_text())["suites"]["hand_fk"], (out / "benchmark.md").read_text()


def test_rows_for_every_hand_dtype_and_n(suite):
    data, text = suite
    keys = {(row["hand"], row["method"], row["dtype"], row["n"]) for row in data["rows"]}
    expected = {
        (hand, method, dtype, n)
        for hand in ("coupled_hand", "hand16")
        for method in (OURS, BASELINE, JACOBIAN)
        for dtype in ("float32", "float64")
        for n in (8, 16)
    }
    assert keys == expected and len(data["rows"]) == len(expected)
    for row in data["rows"]:
        assert row["poses_per_s"] > 0
        if row["method"] == OURS:
            assert row["speedup"] > 0
            assert row["max_tip_difference_m"] < 1e-6  # the same tips as pytorch-kinematics (chunked: 5 per call)
    assert sum(line.startswith("| coupled_hand |") or line.startswith("| hand16 |") for line in text.splitlines()) == 24


def test_bars(suite):
    data, _ = suite
    assert [bar["bar"].split(" ")[0] for bar in data["bars"]] == ["hand", "aim:"]
    assert all(bar["verdict"] in ("PASS", "FAIL") and "min" in bar["value"] for bar in data["bars"])


def test_bad_arguments_are_one_line_errors(capsys):
    with pytest.raises(SystemExit) as error:
        main(["--suites", "hand_fk", "--hand-fk-hands", "allegro"])
    assert error.value.code == 2
    message = capsys.readouterr().err
    assert "unknown ['allegro']" in message and message.count("\n") == 1
