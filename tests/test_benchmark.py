"""A tiny run of the benchmark's finger suite: the JSON and markdown it writes, and the verdicts of the bars."""

from __future__ import annotations

import json
import math

import pytest

from fingerik_torch.benchmark import finger as finger_suite
from fingerik_torch.benchmark import main

SIZES = (8, 16)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    argv = ["--suites", "finger", *("--n", *map(str, SIZES)), "--max-n-slow", "8", "--max-n-online", "4"]
    argv += ["--online-networks", "2", "--online-max-iterations", "30", "--refine-steps", "1", "2"]
    argv += ["--min-seconds", "0", "--max-repeats", "1", "--devices", "cpu", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    data = json.loads((out / "benchmark.json").read_text())
    return data, data["suites"]["finger"], (out / "benchmark.md").read_text()


def expected_methods() -> set[tuple[str, str]]:
    methods = {
        ("solve_exact", "float64"),
        ("solve_exact", "float32"),
        ("solve_dls", "float64"),
        ("amortized (raw)", "float32"),
        ("amortized + 1 DLS", "float64"),
        ("amortized + 2 DLS", "float64"),
        ("pytorch-kinematics PseudoInverseIK (coupled)", "float32"),
        ("pytorch-kinematics PseudoInverseIK (coupled)", "float64"),
    }
    methods.add(("solve_online (B=2)", "float64"))
    return methods


def test_every_method_has_rows_with_sane_values(report) -> None:
    _, suite, _ = report
    assert suite["skipped"] == []
    rows = suite["rows"]
    assert {(row["method"], row["dtype"]) for row in rows} == expected_methods()
    for row in rows:
        assert row["device"] == "cpu" and row["n"] in (*SIZES, 4)  # 4: the online cap, below every N
        assert math.isfinite(row["targets_per_s"]) and row["targets_per_s"] > 0
        assert 0.0 <= row["median_error_m"] <= row["max_error_m"]
        assert 0.0 <= row["success_rate"] <= 1.0
        assert row["own_solved_rate"] is None or 0.0 <= row["own_solved_rate"] <= 1.0
        assert row["peak_bytes_per_target"] is None or row["peak_bytes_per_target"] >= 0.0
    caps = {"pytorch-kinematics": 8, "solve_online": 4}  # --max-n-slow, --max-n-online
    capped = [(row["n"], cap) for row in rows for prefix, cap in caps.items() if row["method"].startswith(prefix)]
    assert len(capped) == 3 and all(n <= cap for n, cap in capped)
    converging = ("solve_exact", "solve_dls")
    for row in rows:
        if row["method"] in converging or row["method"].startswith("amortized +"):
            assert row["success_rate"] == 1.0 and row["max_error_m"] < 1e-5


def test_json_records_the_machine_settings_and_bars(report) -> None:
    data, suite, _ = report
    assert data["machine"]["torch"] and data["machine"]["cores"] >= 1
    assert data["settings"]["n"] == list(SIZES)
    assert len(suite["bars"]) == 4
    assert all(bar["verdict"] == "NOT MEASURED" for bar in suite["bars"])  # N = 1e6 was not run


def test_markdown_has_one_table_line_per_row(report) -> None:
    _, suite, text = report
    table = [line for line in text.splitlines() if line.startswith("| ")]
    header = "| method | device | dtype | N | targets/s | max error | median error | success | own | peak B/target |"
    assert table[0] == header
    body = [line for line in table if line.split("|")[1].strip() in {row["method"] for row in suite["rows"]}]
    assert len(body) == len(suite["rows"])
    assert all(line.count("|") == header.count("|") for line in body)


def _row(method: str, dtype: str, n: int, rate: float, solved: float, memory: float):
    return finger_suite.Row(method, "cpu", dtype, n, rate, n / rate, 1e-12, 1e-13, solved, solved, memory)


def test_verdicts_follow_the_bars() -> None:
    baseline = _row("pytorch-kinematics PseudoInverseIK (coupled)", "float32", 10_000, 2e4, 1.0, 1e4)
    good = _row("solve_exact", "float64", 1_000_000, 4e6, 1.0, 100.0)
    assert [bar["verdict"] for bar in finger_suite.verdicts([good, baseline], 1_000_000)] == ["PASS"] * 4
    slow = _row("solve_exact", "float64", 1_000_000, 1e6, 0.999, 300.0)
    assert [bar["verdict"] for bar in finger_suite.verdicts([slow, baseline], 1_000_000)] == ["FAIL"] * 4
    no_baseline = [bar["verdict"] for bar in finger_suite.verdicts([good], 1_000_000)]
    assert no_baseline == ["PASS", "NOT MEASURED", "PASS", "PASS"]


def test_a_suite_that_fails_is_recorded_and_the_others_written(tmp_path, monkeypatch) -> None:
    from fingerik_torch.benchmark import hand_fk

    def broken(args, devices):
        raise MemoryError("no room for the batch")

    monkeypatch.setattr(hand_fk, "run", broken)
    argv = ["--suites", "hand_fk", "learner", "--learner-networks", "1", "--learner-updates", "2"]
    assert main([*argv, "--min-seconds", "0", "--max-repeats", "1", "--quiet", "--out", str(tmp_path)]) == 0
    suites = json.loads((tmp_path / "benchmark.json").read_text())["suites"]
    assert suites["hand_fk"]["rows"] == [] and suites["hand_fk"]["bars"] == []
    assert suites["hand_fk"]["skipped"] == [
        {"method": "the hand_fk suite", "error": "MemoryError: no room for the batch"}
    ]
    assert len(suites["learner"]["rows"]) == 3
    assert "Skipped the hand_fk suite: MemoryError: no room for the batch" in (tmp_path / "benchmark.md").read_text()
