"""A tiny run of scripts/benchmark.py: the JSON and markdown it writes, and the verdicts of the bars."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark.py"
SIZES = (8, 16)


@pytest.fixture(scope="module")
def benchmark():
    spec = importlib.util.spec_from_file_location("fingerik_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def report(benchmark, tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    argv = [*("--n", *map(str, SIZES)), "--max-n-slow", "8", "--max-n-online", "4", "--online-networks", "2"]
    argv += ["--online-max-iterations", "30", "--refine-steps", "1", "2", "--min-seconds", "0", "--max-repeats", "1"]
    argv += ["--devices", "cpu", "--quiet", "--out", str(out)]
    assert benchmark.main(argv) == 0
    return json.loads((out / "benchmark.json").read_text()), (out / "benchmark.md").read_text()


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
    if importlib.util.find_spec("fingerik_torch.learn.online") is not None:
        methods.add(("solve_online (B=2)", "float64"))
    return methods


def test_every_method_has_rows_with_sane_values(report) -> None:
    data, _ = report
    assert data["skipped"] == []
    rows = data["rows"]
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
    for row in rows:
        if row["method"] in ("solve_exact", "solve_dls") or row["method"].startswith("amortized +"):
            assert row["success_rate"] == 1.0 and row["max_error_m"] < 1e-5


def test_json_records_the_machine_settings_and_bars(report) -> None:
    data, _ = report
    assert data["machine"]["torch"] and data["machine"]["cores"] >= 1
    assert data["settings"]["n"] == list(SIZES)
    assert len(data["bars"]) == 4
    assert all(bar["verdict"] == "NOT MEASURED" for bar in data["bars"])  # N = 1e6 was not run


def test_markdown_has_one_table_line_per_row(report) -> None:
    data, text = report
    table = [line for line in text.splitlines() if line.startswith("| ")]
    header = "| method | device | dtype | N | targets/s | max error | median error | success | own | peak B/target |"
    assert table[0] == header
    body = [line for line in table if line.split("|")[1].strip() in {row["method"] for row in data["rows"]}]
    assert len(body) == len(data["rows"])
    assert all(line.count("|") == header.count("|") for line in body)


def _row(benchmark, method: str, dtype: str, n: int, rate: float, solved: float, memory: float):
    return benchmark.Row(method, "cpu", dtype, n, rate, n / rate, 1e-12, 1e-13, solved, solved, memory)


def test_verdicts_follow_the_bars(benchmark) -> None:
    baseline = _row(benchmark, "pytorch-kinematics PseudoInverseIK (coupled)", "float32", 10_000, 2e4, 1.0, 1e4)
    good = _row(benchmark, "solve_exact", "float64", 1_000_000, 4e6, 1.0, 100.0)
    assert [bar["verdict"] for bar in benchmark.verdicts([good, baseline], 1_000_000)] == ["PASS"] * 4
    slow = _row(benchmark, "solve_exact", "float64", 1_000_000, 1e6, 0.999, 300.0)
    assert [bar["verdict"] for bar in benchmark.verdicts([slow, baseline], 1_000_000)] == ["FAIL"] * 4
    no_baseline = [bar["verdict"] for bar in benchmark.verdicts([good], 1_000_000)]
    assert no_baseline == ["PASS", "NOT MEASURED", "PASS", "PASS"]
