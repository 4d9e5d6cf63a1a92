"""The batched core's damped step where H + S is positive definite for some samples only: those step on H + S,
the others on H alone (solved again on their own), against a dense solve sample by sample."""

import pytest
import torch

from fingerik_torch.solve import least_squares
from fingerik_torch.solve.least_squares_problem import Units

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("dof", [5, 12])  # the unrolled Cholesky and LAPACK's
def test_step_on_the_curvature_where_definite_and_on_gauss_newton_elsewhere(dof):
    generator = torch.Generator().manual_seed(dof)
    samples = 96
    rows = torch.randn(samples, dof + 3, dof, generator=generator, dtype=torch.float64)
    normal = rows.mT @ rows  # H (N, D, D), positive definite
    scale = torch.where(torch.arange(samples) % 2 == 0, 0.1, 3.0).to(torch.float64)  # every other: indefinite
    shape = torch.randn(samples, dof, dof, generator=generator, dtype=torch.float64)
    curvature = -scale[:, None, None] * (shape @ shape.mT)  # S (N, D, D)
    gradient = torch.randn(samples, dof, generator=generator, dtype=torch.float64)
    damping = torch.full((samples, 1), 1e-3, dtype=torch.float64)
    theta = torch.zeros(samples, dof, dtype=torch.float64)
    infinite = torch.full((dof,), torch.inf, dtype=torch.float64)
    held = torch.zeros(samples, dof, dtype=torch.bool)
    units = Units.of([0] * dof, torch.device("cpu"))
    blocks = [normal.permute(1, 2, 0)[:, :, None]], [curvature.permute(1, 2, 0)[:, :, None].contiguous()]
    candidate, _ = least_squares._step(*blocks, gradient, theta, -infinite, infinite, damping, held, 4, units)

    shift = 1e-3 * normal.diagonal(dim1=1, dim2=2).mean(-1) + torch.finfo(torch.float64).eps
    identity = torch.eye(dof, dtype=torch.float64)
    newton = normal + curvature + shift[:, None, None] * identity
    definite = torch.linalg.cholesky_ex(newton)[1] == 0
    assert 0 < int(definite.sum()) < samples  # both kinds in the batch
    system = torch.where(definite[:, None, None], newton, normal + shift[:, None, None] * identity)
    expected = -torch.linalg.solve(system, gradient[..., None])[..., 0]
    torch.testing.assert_close(candidate, expected, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dof", [5, 12])
def test_projected_step_of_a_batch_is_each_samples_own(dof):
    """Bounds that the first solve crosses: the passes that solve again only the samples with a joint newly on a
    bound (on H + S, or H where that is not definite) give each sample the step it gets in a batch of its own
    kind (the even and the odd samples apart), within the bounds."""
    generator = torch.Generator().manual_seed(10 + dof)
    samples = 96
    rows = torch.randn(samples, dof + 3, dof, generator=generator, dtype=torch.float64)
    normal = rows.mT @ rows
    scale = torch.where(torch.arange(samples) % 2 == 0, 0.1, 3.0).to(torch.float64)
    shape = torch.randn(samples, dof, dof, generator=generator, dtype=torch.float64)
    curvature = -scale[:, None, None] * (shape @ shape.mT)
    gradient = 10.0 * torch.randn(samples, dof, generator=generator, dtype=torch.float64)
    damping = torch.full((samples, 1), 1e-3, dtype=torch.float64)
    theta = torch.zeros(samples, dof, dtype=torch.float64)
    bound = torch.full((dof,), 0.5, dtype=torch.float64)
    units = Units.of([0] * dof, torch.device("cpu"))

    def step(index):
        blocks = [normal[index].permute(1, 2, 0)[:, :, None]], [curvature[index].permute(1, 2, 0)[:, :, None]]
        held = torch.zeros(index.numel(), dof, dtype=torch.bool)
        values = gradient[index], theta[index], -bound, bound, damping[index], held
        return least_squares._step(*blocks, *values, 4, units)

    every = torch.arange(samples)
    candidate, held = step(every)
    assert bool(held.any()) and not bool(held.all())  # some joints put on a bound, not all
    assert bool((candidate.abs() <= bound).all())
    for part in (every[0::2], every[1::2]):
        own, own_held = step(part)
        torch.testing.assert_close(candidate[part], own, rtol=1e-12, atol=1e-14)
        assert torch.equal(held[part], own_held)
    # and the free joints' step solves their damped system given the held joints' (on H + S where that is definite)
    free = ~held
    diagonal = normal.diagonal(dim1=1, dim2=2)
    shift = 1e-3 * (diagonal * free).sum(-1) / free.sum(-1).clamp_min(1) + torch.finfo(torch.float64).eps
    identity = torch.eye(dof, dtype=torch.float64)
    newton = normal + curvature + shift[:, None, None] * identity
    definite = torch.linalg.cholesky_ex(newton)[1] == 0
    system = torch.where(definite[:, None, None], newton, normal + shift[:, None, None] * identity)
    inside = ((candidate.abs() < bound) | held).all(-1)  # the projection ended within its passes
    assert int(inside.sum()) > samples // 2
    balance = (system @ candidate[..., None])[..., 0] + gradient
    torch.testing.assert_close(
        torch.where(free, balance, 0.0)[inside], torch.zeros_like(balance[inside]), atol=1e-9, rtol=0
    )
