"""The benchmark's latency suite (one hand target at a time): its trajectory and unreachable targets, the
Pinocchio loop against the tree's own kinematics, a tiny run, and a failing baseline recorded, not raised."""

from __future__ import annotations

import json

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.benchmark import latency, main
from fingerik_torch.benchmark.common import joints_within_limits
from fingerik_torch.benchmark.hand_ik import targets_of

TINY = ["--latency-frames", "3", "--latency-targets", "1", "--latency-route-calls", "1", "--latency-iterations", "20"]
TINY += ["--min-seconds", "0", "--max-repeats", "1", "--quiet"]


def test_trajectory_is_smooth_and_inside_the_limits() -> None:
    tree = load_hand("hand16")
    q = latency.smooth_trajectory(tree, 200, seed=3)
    lower, upper = tree.limits.unbind(-1)
    span = upper - lower
    assert q.shape == (200, tree.dof)
    assert bool(((q >= lower + 0.05 * span - 1e-12) & (q <= upper - 0.05 * span + 1e-12)).all())
    # one sine of at most 1.5 periods: a frame moves at most 2 pi 1.5 (0.45 span) / 199 of its range
    assert bool(((q.diff(dim=0).abs() / span) <= 2 * torch.pi * 1.5 * 0.45 / 199 + 1e-12).all())
    assert bool((q.amax(0) - q.amin(0) > 0.2 * span).all())  # it does move every joint


def test_unreachable_targets_lie_beyond_every_pose_seen() -> None:
    tree = load_hand("coupled_hand")
    reachable = targets_of(tree, 3, seed=1)
    far = latency.unreachable_of(tree, reachable, seed=2)
    seen = tree(joints_within_limits(tree, 20_000, seed=9)).norm(dim=-1).amax(0)  # (T,), other poses
    assert bool((far.norm(dim=-1) > seen).all())
    directions = torch.nn.functional.cosine_similarity(far, reachable, dim=-1)
    torch.testing.assert_close(directions, torch.ones_like(directions))


@pytest.mark.parametrize("hand", ["coupled_hand", "hand16"])
def test_pinocchio_loop_sees_the_tree_kinematics(hand: str) -> None:
    pytest.importorskip("pinocchio", reason="the Pinocchio baseline needs pin (pip install 'fingerik-torch[bench]')")
    tree = load_hand(hand)
    loop = latency.PinocchioDLS(hand, tree)
    for q in joints_within_limits(tree, 3, seed=4):
        tips, jacobian = loop.tips_and_jacobian(q.numpy())
        torch.testing.assert_close(torch.from_numpy(tips), tree(q), rtol=0, atol=1e-12)
        expected = tree.jacobian(q).reshape(-1, tree.dof)  # (T 3, D): mimic columns folded by A
        torch.testing.assert_close(torch.from_numpy(jacobian), expected, rtol=0, atol=1e-12)


def test_pinocchio_loop_solves_a_reachable_target() -> None:
    pytest.importorskip("pinocchio", reason="the Pinocchio baseline needs pin (pip install 'fingerik-torch[bench]')")
    tree = load_hand("coupled_hand")
    loop = latency.PinocchioDLS("coupled_hand", tree)
    target = targets_of(tree, 1, seed=5)[0]
    q, iterations = loop.solve(target.numpy(), (0.5 * tree.limits.sum(-1)).numpy(), 1e-9, 100)
    assert iterations < 100
    assert float((tree(torch.from_numpy(q)) - target).norm(dim=-1).max()) <= 1e-9


def test_cold_bar_is_linear_between_6_and_24_joints() -> None:
    assert latency.cold_bar_ms(6) == 0.5 and latency.cold_bar_ms(24) == 1.5
    assert latency.cold_bar_ms(2) == 0.5 and latency.cold_bar_ms(30) == 1.5
    assert latency.cold_bar_ms(15) == pytest.approx(1.0)


def test_tiny_run_has_every_method_and_case(tmp_path) -> None:
    pytest.importorskip("pinocchio", reason="the Pinocchio baseline needs pin (pip install 'fingerik-torch[bench]')")
    assert main(["--suites", "latency", "--latency-hands", "coupled_hand", *TINY, "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "benchmark.json").read_text())
    suite = report["suites"]["latency"]
    assert suite["skipped"] == []
    methods = (latency.OURS, latency.PINOCCHIO, latency.ROUTE)
    assert {(row["method"], row["case"]) for row in suite["rows"]} == {(m, c) for m in methods for c in latency.CASES}
    calls = {"tracking": 3, "cold reachable": 1, "cold unreachable": 1}  # --latency-frames, --latency-targets
    for row in suite["rows"]:
        assert row["ms_per_call"] > 0 and row["calls"] == (1 if row["method"] == latency.ROUTE else calls[row["case"]])
        if row["case"] != "cold unreachable":
            assert row["success_rate"] == 1.0 and row["max_error_m"] <= 1e-6
        else:
            assert row["success_rate"] == 0.0 and row["median_error_m"] > 1e-3
    assert [item["bar"].split(":")[0] for item in suite["bars"]] == [
        "solve_dls coupled_hand tracking",
        "solve_dls coupled_hand tracking",
        "solve_dls coupled_hand (6 joints) cold single target, reachable and unreachable",
    ]
    text = (tmp_path / "benchmark.md").read_text()
    assert report["machine"]["cpu"] in text and f"{report['machine']['torch_threads']} torch thread(s)" in text
    assert text.count("| coupled_hand | 6 |") == 3 and text.count("| coupled_hand | Pinocchio DLS loop |") == 1


def test_a_failing_baseline_is_recorded_and_the_rest_written(tmp_path, monkeypatch) -> None:
    def broken(*args, **kwargs):
        raise ImportError("No module named 'pinocchio'")

    monkeypatch.setattr(latency, "PinocchioDLS", broken)
    assert main(["--suites", "latency", "--latency-hands", "coupled_hand", *TINY, "--out", str(tmp_path)]) == 0
    suite = json.loads((tmp_path / "benchmark.json").read_text())["suites"]["latency"]
    assert suite["skipped"] == [
        {"method": f"{latency.PINOCCHIO} coupled_hand", "error": "ImportError: No module named 'pinocchio'"}
    ]
    assert {row["method"] for row in suite["rows"]} == {latency.OURS, latency.ROUTE}
    assert suite["bars"][0]["verdict"] == "NOT MEASURED"  # no Pinocchio row to compare with
    assert f"Skipped {latency.PINOCCHIO} coupled_hand: ImportError" in (tmp_path / "benchmark.md").read_text()


def test_bad_arguments_are_one_line_errors(capsys) -> None:
    with pytest.raises(SystemExit) as error:
        main(["--suites", "latency", "--latency-frames", "0"])
    assert error.value.code == 2 and "--latency-frames" in capsys.readouterr().err
