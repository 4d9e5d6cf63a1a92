"""The batched core's per-unit blocks of J^T W J and its gradient, read from the Jacobian entries that are not
structurally zero, against the dense normal matrix of the same terms (the one-unit path)."""

import pytest
import torch

from fingerik_torch import load_hand
from fingerik_torch.solve import least_squares
from fingerik_torch.solve.least_squares import (
    JointResidual,
    LeastSquaresSettings,
    LinkResidual,
    links_and_jacobian,
    solve_least_squares,
)
from fingerik_torch.solve.structure import random_inside

pytestmark = pytest.mark.usefixtures("one_thread")


def _terms(model, kind, samples, generator):
    """Tip targets (``tips``), or a vector between two fingers' tips beside the tips of the others, per coordinate
    and robust, with a term toward previous joints (``vectors``)."""
    lower, upper = model.limits.unbind(-1)
    tips = torch.arange(len(model.tip_names))
    reached = model(random_inside(lower, upper, (samples,), generator))
    weight = torch.rand(samples, tips.numel(), generator=generator, dtype=torch.float64) + 0.5
    if kind == "tips":
        return [LinkResidual(tips, None, reached, weight, tolerance=1e-9)]
    pinch = LinkResidual(tips[:1], tips[1:2], reached[:, :1] - reached[:, 1:2], weight[:, :1], huber=0.01)
    others = LinkResidual(tips[2:], None, reached[:, 2:], weight[:, 2:], per_coordinate=True, tolerance=1e-9)
    previous = JointResidual(random_inside(lower, upper, (samples,), generator), 0.1)
    return [pinch, others, previous]


def _captured_problems(monkeypatch):
    """The list that every problem the core runs (``least_squares._run``) is appended to."""
    problems = []
    run = least_squares._run

    def kept(problem, *args, **kwargs):
        problems.append(problem)
        return run(problem, *args, **kwargs)

    monkeypatch.setattr(least_squares, "_run", kept)
    return problems


@pytest.mark.parametrize("kind", ["tips", "vectors"])
@pytest.mark.parametrize("hand", ["hand16", "svh_like", "coupled_hand"])
def test_blocks_match_the_dense_normal_matrix(hand, kind, monkeypatch):
    """Dense blocks (every tip of a finger moved by all its joints: hand16's), sparse ones (svh_like's palm joint
    shared by fingers that each move few of the unit's joints), origins and a term on the joints: each block of the
    units and the gradient equal the dense J^T W J and gradient."""
    model = load_hand(hand)
    lower, upper = model.limits.unbind(-1)
    samples = 20
    generator = torch.Generator().manual_seed(4)
    terms = _terms(model, kind, samples, generator)
    theta = random_inside(lower, upper, (samples,), generator)
    problems = _captured_problems(monkeypatch)
    settings = LeastSquaresSettings(max_iterations=0, second_order=False)
    solve_least_squares(model, terms, theta, lower, upper, settings=settings)
    (problem,) = problems
    assert problem.block_rows is not None and problem.units.count > 1
    if hand == "svh_like":
        assert not all(rows.dense for rows in problem.block_rows)  # the shared unit skips its structural zeros
    if hand == "hand16" and kind == "tips":
        assert all(rows.dense for rows in problem.block_rows)

    links, jacobian = links_and_jacobian(model, theta)
    _, gradient, normal, _, _, _ = least_squares._measure(terms, links, jacobian, theta)
    expected = least_squares._blocks(normal, problem.units)
    evaluation = least_squares._evaluate(problem, terms, theta)
    torch.testing.assert_close(evaluation.gradient, gradient, rtol=1e-12, atol=1e-14)
    for block, dense in zip(evaluation.normal, expected, strict=True):
        torch.testing.assert_close(block, dense, rtol=1e-12, atol=1e-14)


def test_block_rows_are_kept_per_structure(monkeypatch):
    """The block rows built for one problem serve a later one of the same structure (other targets and weights),
    never one whose terms read other links or are laid out otherwise."""
    model = load_hand("svh_like")
    lower, upper = model.limits.unbind(-1)
    generator = torch.Generator().manual_seed(5)
    problems = _captured_problems(monkeypatch)
    monkeypatch.setattr(least_squares, "_kept", {})
    settings = LeastSquaresSettings(max_iterations=0, second_order=False)

    def rows(kind):
        terms, theta = _terms(model, kind, 20, generator), random_inside(lower, upper, (20,), generator)
        solve_least_squares(model, terms, theta, lower, upper, settings=settings)
        return problems[-1].block_rows

    vectors = rows("vectors")
    least_squares._kept.clear()
    tips = rows("tips")
    assert rows("tips") is tips  # kept: the same structure, other targets
    after = rows("vectors")
    assert after is not tips and len(after) == len(vectors)
    for built, fresh in zip(after, vectors, strict=True):
        for name in ("task", "origin", "row", "joint", "left", "right", "pair"):
            first, second = getattr(built, name), getattr(fresh, name)
            assert (first is None and second is None) or torch.equal(first, second)
        assert built.dense == fresh.dense
