"""A tiny run of the benchmark's hand IK suite: its rows, the route's agreement with ours, its bars."""

from __future__ import annotations

import json

import pytest

from fingerik_torch.benchmark import hand_ik, main
from fingerik_torch.benchmark.hand_ik import ROUTE, VARIANTS


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    argv = ["--suites", "hand_ik", "--hand-ik-n", "8", "16", "--hand-ik-max-n-pk", "8", "--hand-ik-latency-calls", "3"]
    argv += ["--min-seconds", "0", "--max-repeats", "1", "--devices", "cpu", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    return json.loads((out / "benchmark.json").read_text())["suites"]["hand_ik"], (out / "benchmark.md").read_text()


def test_rows_for_every_hand_dtype_and_n(suite):
    data, text = suite
    batches = [row for row in data["rows"] if row["kind"] == "batch"]
    keys = {(row["hand"], row["method"], row["dtype"], row["n"]) for row in batches}
    expected = {
        (hand, method, dtype, n)
        for hand in ("coupled_hand", "hand16")
        for dtype in ("float32", "float64")
        for method, n in [(ours, size) for ours in VARIANTS.values() for size in (8, 16)] + [(ROUTE, 8)]
    }
    assert keys == expected and len(batches) == len(expected) and data["skipped"] == []
    for row in batches:
        assert row["targets_per_s"] > 0 and 0.0 <= row["success_rate"] <= 1.0
        if row["method"] in VARIANTS.values():
            assert row["success_rate"] == 1.0 and row["max_error_m"] <= 1e-6
            assert (row["speedup"] is None) == (row["n"] == 16)  # the route runs up to --hand-ik-max-n-pk
        else:
            assert row["success_rate"] >= 0.75  # the same targets, solved by the route too
    latencies = {(row["method"], row["model"]) for row in data["rows"] if row["kind"] == "latency"}
    assert latencies == {("solve_exact", "index finger"), ("solve_dls", "index finger")}
    assert "| one call, N = 1 |" in text


def test_bars_have_verdicts(suite):
    data, _ = suite
    names = [item["bar"] for item in data["bars"]]
    assert sum("solved to 1e-06 m" in name for name in names) == 8  # 2 variants x 2 hands x 2 dtypes
    assert sum("the pytorch-kinematics route" in name for name in names) == 8
    assert sum("latency" in name for name in names) == 2
    assert all(item["verdict"] in ("PASS", "FAIL") for item in data["bars"])


def test_a_failing_baseline_is_recorded_and_the_rest_written(tmp_path, monkeypatch):
    def singular(*args, **kwargs):
        raise RuntimeError("torch.linalg.solve: The solver failed because the input matrix is singular.")

    monkeypatch.setattr(hand_ik.PytorchKinematicsRoute, "solve", singular)
    argv = ["--suites", "hand_ik", "--hand-ik-hands", "coupled_hand", "--hand-ik-n", "4", "--hand-ik-jacobian", "model"]
    argv += [
        "--hand-ik-latency-calls",
        "1",
        "--min-seconds",
        "0",
        "--max-repeats",
        "1",
        "--quiet",
        "--out",
        str(tmp_path),
    ]
    assert main(argv) == 0
    data = json.loads((tmp_path / "benchmark.json").read_text())["suites"]["hand_ik"]
    methods = {(row["method"], row["dtype"]) for row in data["rows"] if row["kind"] == "batch"}
    assert methods == {(VARIANTS["model"], "float32"), (VARIANTS["model"], "float64")}
    assert all(row["speedup"] is None for row in data["rows"] if row["kind"] == "batch")
    assert len(data["skipped"]) == 2 and all(item["method"].startswith(ROUTE) for item in data["skipped"])
    assert all(
        "RuntimeError: torch.linalg.solve" in item["error"] and "singular" in item["error"] for item in data["skipped"]
    )
    text = (tmp_path / "benchmark.md").read_text()
    assert text.count(f"Skipped {ROUTE} coupled_hand") == 2 and f"| coupled_hand | {VARIANTS['model']} |" in text
