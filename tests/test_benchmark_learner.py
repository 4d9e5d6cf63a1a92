"""The learner suite of the benchmark runs in its smallest configuration and reports its rows and bars."""

import json

import pytest

from fingerik_torch.benchmark import SUITES, main
from fingerik_torch.benchmark.learner import AUTOGRAD, EAGER, FUSED


def test_learner_suite_smallest_configuration(tmp_path):
    assert "learner" in SUITES
    argv = ["--suites", "learner", "--learner-networks", "1", "3", "--learner-updates", "4"]
    assert main([*argv, "--max-repeats", "1", "--min-seconds", "0", "--quiet", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "benchmark.json").read_text())
    rows = report["suites"]["learner"]["rows"]
    assert {(row["method"], row["networks"]) for row in rows} == {
        (m, b) for m in (EAGER, FUSED, AUTOGRAD) for b in (1, 3)
    }
    for row in rows:
        assert row["us_per_update"] > 0 and row["speedup"] > 0 and row["updates"] == 4
        if row["method"] == EAGER:
            assert row["speedup"] == 1.0
    bars = report["suites"]["learner"]["bars"]
    assert [item["verdict"] for item in bars] == ["NOT MEASURED"] * 2  # no row at B = 64
    assert "| solve_online (fused) | cpu | 3 |" in (tmp_path / "benchmark.md").read_text()


def test_learner_suite_checks_its_arguments(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--suites", "learner", "--learner-networks", "0"])
    assert exit_.value.code == 2
    assert "--learner-networks" in capsys.readouterr().err
