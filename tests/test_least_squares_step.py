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
