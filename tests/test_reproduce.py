"""``fingerik reproduce`` and its parts: atomic writes, the progress bar, the figures and the summary tables."""

import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from fingerik_torch import CoupledFinger, Status, paper_trajectory, solve_online
from fingerik_torch import output as atomic
from fingerik_torch.cli import main
from fingerik_torch.kinematics import fingertip
from fingerik_torch.output import Progress

PNG = b"\x89PNG\r\n\x1a\n"
SMALL = ["--targets", "2", "--max-iterations", "30", "--quiet"]


# atomic writes ---------------------------------------------------------------------------------
def test_write_text_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "table.md"
    atomic.write_text(path, "old")
    atomic.write_text(path, "new ü")
    assert path.read_text(encoding="utf-8") == "new ü"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.md"]


def test_an_interrupted_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "summary.json"
    atomic.write_json(path, {"a": 1})

    def half_then_fail(file):
        file.write(b'{"a": ')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic.write_atomic(path, half_then_fail)
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_write_json_is_byte_identical_for_equal_values(tmp_path):
    atomic.write_json(tmp_path / "a.json", {"b": [1.5, 2], "a": {"y": None, "x": "s"}})
    atomic.write_json(tmp_path / "b.json", {"a": {"x": "s", "y": None}, "b": (1.5, 2)})
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


def test_prepare_output_dir(tmp_path):
    nested = tmp_path / "a" / "b"
    assert atomic.prepare_output_dir(nested) == nested and nested.is_dir()
    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(atomic.OutputError, match="is a file"):
        atomic.prepare_output_dir(afile)
    with pytest.raises(atomic.OutputError, match="cannot write"):
        atomic.prepare_output_dir(afile / "below")


def test_an_unwritable_folder_is_a_usage_error(tmp_path, monkeypatch, capsys):
    """A read-only folder, simulated so that the test also holds when run as root."""

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(atomic.tempfile, "TemporaryFile", denied)
    with pytest.raises(atomic.OutputError, match="Permission denied"):
        atomic.prepare_output_dir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(["reproduce", "--out", str(tmp_path), *SMALL])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Permission denied" in err


# progress bar ----------------------------------------------------------------------------------
def test_progress_on_a_pipe_writes_a_few_full_lines():
    stream = io.StringIO()
    with Progress(8, "work", stream=stream) as bar:
        for step in range(8):
            bar.advance(note=f"step {step}")
    lines = stream.getvalue().splitlines()
    assert 1 <= len(lines) <= 4 and "\r" not in stream.getvalue()
    assert lines[-1].startswith("work [" + "#" * 30 + "] 8/8 100%") and lines[-1].endswith("step 7")


def test_progress_on_a_terminal_redraws_one_line():
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    stream = Terminal()
    with Progress(4, "work", stream=stream) as bar:
        bar.advance(2)
    text = stream.getvalue()
    assert text.count("\r") >= 2 and text.endswith("\n") and text.rsplit("\r", 1)[-1].startswith("\x1b[Kwork [")
    assert "2/4  50%" in text


def test_progress_disabled_writes_nothing():
    stream = io.StringIO()
    with Progress(3, "work", stream=stream, enabled=False) as bar:
        bar.advance(3)
    assert stream.getvalue() == ""


# the whole command -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """Two runs of the same seed, and one of another, all with small settings."""
    outs = [tmp_path_factory.mktemp(name) for name in ("first", "second", "other")]
    for out, seed, fingers in zip(outs, ("3", "3", "4"), ("index,middle", "index,middle", "middle"), strict=True):
        assert main(["reproduce", "--out", str(out), "--seed", seed, "--fingers", fingers, *SMALL]) == 0
    return outs


def test_two_runs_of_a_seed_give_identical_json_and_another_seed_does_not(reproduced):
    first, _, other = (json.loads((out / "summary.json").read_bytes()) for out in reproduced)
    assert (reproduced[0] / "summary.json").read_bytes() == (reproduced[1] / "summary.json").read_bytes()
    assert first["fingers"][1]["finger"] == other["fingers"][0]["finger"] == "middle"
    assert first["fingers"][1]["final_errors_mm"] != other["fingers"][0]["final_errors_mm"]


def test_figures_are_pngs_named_after_the_paper(reproduced):
    names = sorted(path.name for path in reproduced[0].iterdir())
    kinds = ("trajectories", "errors", "joints", "learning_rate")
    numbers = {"index": (4, 5, 6, 7), "middle": (8, 9, 10, 11)}
    expected = [f"fig{n:02d}_{f}_{kind}.png" for f in numbers for n, kind in zip(numbers[f], kinds, strict=True)]
    assert names == sorted([*expected, "workspace.png", "summary.json", "summary.md"])
    for name in [*expected, "workspace.png"]:
        assert (reproduced[0] / name).read_bytes()[:8] == PNG


def test_summary_agrees_with_the_finger_model(reproduced):
    summary = json.loads((reproduced[0] / "summary.json").read_text())
    assert summary["settings"]["seed"] == 3
    for entry in summary["fingers"]:
        finger = CoupledFinger(entry["finger"])
        targets = paper_trajectory(entry["finger"], 2)
        np.testing.assert_allclose(entry["targets_mm"], targets.numpy() * 1e3, rtol=1e-5)
        theta = torch.tensor(entry["accepted_joints_deg"], dtype=torch.float64)[:, :2].deg2rad()
        errors = (targets - fingertip(theta, finger.lengths, finger.coupling)) * 1e3  # independent FK
        np.testing.assert_allclose(entry["final_errors_mm"], errors.numpy(), atol=1e-3)
        joints = np.asarray(entry["accepted_joints_deg"])
        np.testing.assert_allclose(
            joints[:, 2], float(finger.coupling) * joints[:, 1], rtol=1e-4
        )  # theta3 = lambda theta2
        for status, error in zip(entry["status"], entry["final_errors_mm"], strict=True):
            assert status in Status.__members__
            if status == "SOLVED":
                assert max(abs(e) for e in error) < 0.5
        assert entry["solved"] == entry["status"].count("SOLVED")
        iterations = [entry["first_target_iterations"], *entry["later_target_iterations"]]
        assert all(0 <= n <= 30 for n in iterations) and entry["total_iterations"] == sum(iterations)
        assert math.isclose(entry["theta2_max_deg"], math.degrees(finger.theta2_max), rel_tol=1e-5)
        assert math.isclose(entry["theta2_singular_deg"], math.degrees(finger.theta2_singular), rel_tol=1e-5)
        folded = torch.stack([torch.zeros((), dtype=torch.float64), finger.theta2_singular])
        r_min = float(torch.linalg.vector_norm(fingertip(folded, finger.lengths, finger.coupling)))
        assert math.isclose(entry["reach_mm"][0], 1e3 * r_min, rel_tol=1e-5)
        assert math.isclose(entry["reach_mm"][1], 1e3 * float(finger.lengths.sum()), rel_tol=1e-5)
        assert entry["eta0"] > 0 and entry["eta_min"] <= entry["eta0"] <= entry["eta_max"]


def test_markdown_table_has_a_row_per_finger_and_per_target(reproduced):
    text = (reproduced[0] / "summary.md").read_text()
    summary = json.loads((reproduced[0] / "summary.json").read_text())
    for entry in summary["fingers"]:
        assert f"| {entry['finger']} | {entry['solved']}/2 | {entry['first_target_iterations']} |" in text
        assert f"## {entry['finger']} finger (seed 3)" in text
    assert text.count("| SOLVED |") + text.count("| NOT_CONVERGED |") == 4


def test_leaves_no_temporary_files(reproduced):
    for out in reproduced:
        assert not [path for path in Path(out).iterdir() if path.name.startswith(".")]
        assert all(os.stat(path).st_size > 0 for path in Path(out).iterdir())


# the adaptive-rate study -------------------------------------------------------------------------
def test_study_writes_its_table_and_box_plot(tmp_path):
    argv = ["study", "--out", str(tmp_path), "--seeds", "2", "--targets", "2", "--max-iterations", "40"]
    assert main([*argv, "--fingers", "middle", "--quiet"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.json", "study.md", "study_boxplot.png"]
    assert (tmp_path / "study_boxplot.png").read_bytes()[:8] == PNG
    document = json.loads((tmp_path / "study.json").read_text())
    by_name = {method["name"]: method["fingers"]["middle"] for method in document["methods"]}
    assert list(by_name) == [
        "adaptive (documented)",
        "adaptive (literal)",
        *(f"fixed {k} eta(0)" for k in (1, 2, 5, 10)),
        "Adam (lr=0.01)",
    ]
    # As printed, eqs 30-33 never fire (rate_rule's literal reading): it is the fixed rate eta(0).
    assert by_name["adaptive (literal)"]["iterations"] == by_name["fixed 1 eta(0)"]["iterations"]
    for entry in by_name.values():
        iterations, solved = np.asarray(entry["iterations"]), np.asarray(entry["solved"])  # (seeds, targets)
        assert iterations.shape == (2, 2) and (iterations <= 40).all()
        whole = iterations.sum(1)
        assert entry["first target"]["converged"] == solved[:, 0].sum()
        assert entry["whole trajectory"]["converged"] == solved.all(1).sum()
        assert entry["whole trajectory"]["min"] == whole.min() and entry["whole trajectory"]["max"] == whole.max()
        assert entry["later targets"]["median"] == pytest.approx(np.median(iterations[:, 1]), rel=1e-5)
        assert ("max" in entry["whole trajectory"]["lower_bounds"]) == (not solved.all())
    text = (tmp_path / "study.md").read_text()
    assert all(f"| {name} |" in text for name in by_name)


@pytest.mark.slow
def test_the_studys_rates_converge_as_solve_onlines_autograd_update():
    """Each learning rate of the study (the fused update of the hand-derived gradients) takes the iterations
    and ends with the statuses of ``solve_online``'s reference update (autograd and ``AdaptiveLR.step``)."""
    from fingerik_torch.reproduce.study import StudySettings, run_method, study_methods, study_targets

    settings = StudySettings(num_seeds=2, num_targets=1, max_iterations=250)
    hand, targets, seeds = study_targets(settings)
    methods = {method.name: method for method in study_methods(settings)}
    solved = []
    for method in (methods["adaptive (documented)"], methods["fixed 5 eta(0)"]):
        iterations, status = run_method(method, settings)
        reference = solve_online(
            hand,
            targets,
            seed=seeds,
            tolerance=settings.tolerance,
            max_iterations=settings.max_iterations,
            trace=False,
            optimizer_options=method.options,
            update="autograd",
        )
        np.testing.assert_array_equal(iterations, reference.iterations.numpy(), err_msg=method.name)
        np.testing.assert_array_equal(status, reference.status.numpy(), err_msg=method.name)
        solved.append(int((status == Status.SOLVED).sum()))
    assert 0 < sum(solved) < 2 * status.size  # in 250 iterations some networks converge, some do not


def test_adam_online_batch_equals_single_networks_and_a_plain_adam_loop():
    """Networks batched side by side converge in the same iterations as each alone, and alone as a
    textbook torch.optim.Adam loop on one network (first target: no network sits out an update)."""
    from fingerik_torch import PlanarHand
    from fingerik_torch.learn.mlp import PaperMLP
    from fingerik_torch.reproduce.study import adam_online

    hand = PlanarHand(specs=("middle",))
    target = paper_trajectory("middle", 1)  # (1, 2)
    seeds = [5, 6, 7]
    batched, status = adam_online(hand, target[:, None, None].expand(1, 3, 1, 2), seeds, 0.02, 5e-4, 400)
    finger = CoupledFinger("middle")
    for b, seed in enumerate(seeds):
        alone, _ = adam_online(hand, target[:, None, None], [seed], 0.02, 5e-4, 400)
        assert int(alone[0, 0, 0]) == int(batched[0, b, 0])
        net = PaperMLP(generator=torch.Generator().manual_seed(seed))
        optimizer = torch.optim.Adam(net.parameters(), lr=0.02)
        for step in range(401):
            errors = target[0] - finger(net(target[0]))
            if errors.abs().max() < 5e-4 or step == 400:
                break
            optimizer.zero_grad()
            (0.5 * errors.square().sum()).backward()
            optimizer.step()
        assert step == int(batched[0, b, 0])
        assert (status[0, b, 0] == Status.SOLVED) == bool(errors.abs().max() < 5e-4)
