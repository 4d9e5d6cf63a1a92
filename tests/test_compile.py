"""torch.compile of the FK, the Jacobian and the exact solver's kernel against eager; torch.func through
``CoupledFinger`` and ``PaperMLP``.

Compiling costs about 20-30 s per graph on this 2-core CPU, so one compiled function holds the FK, the
Jacobian and ``solve_exact``'s per-chunk kernel (``_solve_chunk`` with ``max_iterations=1``: elementwise
work only), with ``fullgraph=True``. The public ``solve_exact`` itself runs eagerly under
``torch.compile`` (``torch.compiler.disable``: it looks its Hermite table up by value, sends chunks to a
thread pool and settles a data-dependent subset of targets), so compiling a function that calls it
takes about a second.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.func import functional_call, grad, jacrev, vmap

from fingerik_torch import INDEX, CoupledFinger, FingerSpec, solve_exact
from fingerik_torch.learn.gradients import paper_gradients
from fingerik_torch.learn.mlp import PaperMLP
from fingerik_torch.solve.amortized import sample_reachable
from fingerik_torch.solve.exact import _solve_chunk, stretch_table

F64 = torch.float64


def _fk_jacobian_and_inverse(finger: CoupledFinger, table, theta: torch.Tensor):
    """FK and Jacobian of ``theta`` ``(n, 2)``, then the exact solver's kernel on the fingertips."""
    tip = finger(theta)
    jacobian = finger.jacobian(theta)
    xy = tip.T.reshape(2, 1, -1).clone()  # (2, F=1, n), the kernel's layout; it writes into it
    solution = _solve_chunk(table, xy, 1)
    return tip, jacobian, torch.stack((solution.theta1[0], solution.theta2[0]), dim=-1)


DEVICES = [
    "cpu",
    pytest.param(
        "cuda",
        marks=(pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")),
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
def test_compiled_fk_jacobian_and_exact_kernel_match_eager(device):
    torch._dynamo.reset()
    finger = CoupledFinger(INDEX).to(device)
    table = stretch_table(finger)
    generator = torch.Generator().manual_seed(4)
    theta = torch.rand(257, 2, generator=generator, dtype=F64).to(device) * torch.tensor(
        [2.0, 1.0], dtype=F64, device=device
    )
    theta[:, 1] *= finger.theta2_singular * 0.99  # theta1 in [0, 2), theta2 on the solution branch
    compiled = torch.compile(_fk_jacobian_and_inverse, fullgraph=True)
    eager = _fk_jacobian_and_inverse(finger, table, theta)
    for compiled_value, eager_value in zip(compiled(finger, table, theta), eager, strict=True):
        torch.testing.assert_close(compiled_value, eager_value, rtol=0, atol=1e-13)
    torch.testing.assert_close(eager[2], theta, rtol=0, atol=1e-9)  # the kernel inverts the FK


def _table_tensors(table) -> list[torch.Tensor]:
    geometry = table.geometry
    values = [getattr(geometry, field.name) for field in dataclasses.fields(geometry) if field.name != "weights"]
    return [table.cells, *values, *geometry.weights]


def test_table_built_under_a_transform_is_plain_and_solve_exact_compiles():
    """A table first built while ``torch.func.grad`` runs holds plain tensors (a factory function under a
    transform returns a wrapped one, which would outlive it in the cache), and ``torch.compile`` of a
    function calling ``solve_exact`` then matches eager."""
    finger = CoupledFinger(FingerSpec("traced", (0.0511, 0.0307, 0.0249), 0.6))  # a geometry no other test caches

    def loss(q: torch.Tensor) -> torch.Tensor:
        stretch_table(finger)  # built here, inside the transform
        return (q * q).sum()

    grad(loss)(torch.ones(2, dtype=F64))
    assert not any(torch._C._functorch.is_functorch_wrapped_tensor(t) for t in _table_tensors(stretch_table(finger)))
    targets = sample_reachable(finger, (64,), torch.Generator().manual_seed(5))
    compiled = torch.compile(lambda q: solve_exact(finger, q).theta)
    torch.testing.assert_close(compiled(targets), solve_exact(finger, targets).theta, rtol=0, atol=0)


# torch.func ---------------------------------------------------------------------------------------
def _theta(*shape: int) -> torch.Tensor:
    return torch.rand(*shape, 2, generator=torch.Generator().manual_seed(9), dtype=F64) * 2.0


def test_vmap_through_the_finger():
    finger = CoupledFinger(INDEX)
    theta = _theta(6, 5)
    # to rounding: a batching rule may take another kernel, whose rounding depends on the CPU's vector width
    torch.testing.assert_close(vmap(vmap(finger))(theta), finger(theta), rtol=0, atol=1e-15)
    torch.testing.assert_close(vmap(finger.jacobian)(theta), finger.jacobian(theta), rtol=0, atol=1e-15)


def test_vmap_jacrev_through_the_finger_matches_the_analytic_jacobian():
    finger = CoupledFinger(INDEX)
    theta = _theta(11)
    torch.testing.assert_close(vmap(jacrev(finger))(theta), finger.jacobian(theta), rtol=0, atol=1e-15)


def test_jacrev_through_a_learnable_finger_geometry():
    """d tip / d lengths through ``functional_call``: the tip is linear in the lengths (eqs 2-3)."""
    finger = CoupledFinger(INDEX, learnable=True)
    theta = _theta(4)
    params = dict(finger.named_parameters())
    name = next(key for key in params if key.startswith("link_lengths"))
    jacobian = jacrev(lambda p: functional_call(finger, p, (theta,)), argnums=0)(params)[name]  # (4, 2, 3)
    theta1, theta2 = theta.unbind(-1)
    phases = torch.stack((theta1, theta1 + theta2, theta1 + (1.0 + finger.coupling.detach()) * theta2), -1)
    d_lengths = torch.stack((torch.cos(phases), torch.sin(phases)), dim=-2)  # (4, 2, 3) d tip / d l_i
    d_raw = finger.lengths.detach() - 0.0  # value = lower + exp(raw): d value / d raw = value - lower
    torch.testing.assert_close(jacobian, d_lengths * d_raw, rtol=1e-14, atol=1e-16)


def test_vmap_and_jacrev_through_the_paper_mlp():
    net = PaperMLP(generator=torch.Generator().manual_seed(2))
    targets = sample_reachable(CoupledFinger(INDEX), (7,), torch.Generator().manual_seed(3))
    torch.testing.assert_close(vmap(net)(targets), net(targets), rtol=0, atol=1e-15)
    expected = torch.stack([torch.autograd.functional.jacobian(net, target) for target in targets])
    torch.testing.assert_close(vmap(jacrev(net))(targets), expected, rtol=0, atol=1e-14)


def test_func_grad_through_mlp_and_finger_matches_paper_gradients():
    """torch.func.grad of J (eq. 12) over the weights, via functional_call, against eqs 15-22."""
    finger = CoupledFinger(INDEX)
    net = PaperMLP(generator=torch.Generator().manual_seed(2))
    targets = sample_reachable(finger, (5,), torch.Generator().manual_seed(3))
    params = {name: value.detach() for name, value in net.named_parameters()}

    def loss(p):
        return 0.5 * (targets - finger(functional_call(net, p, (targets,)))).square().sum()

    gradients = grad(loss)(params)
    for name, value in paper_gradients(net, finger, targets).items():
        torch.testing.assert_close(value, gradients[name], rtol=0, atol=1e-10 * float(gradients[name].abs().max()))
