"""PaperMLP (eqs 6-11) against an explicit loop over the paper's sums, seeding, batching and input checks."""

import math

import pytest
import torch

from fingerik_torch import PaperMLP

from conftest import BATCH_SHAPES, cuda


def loop_forward(net: PaperMLP, target: list[float], network: int | None = None) -> tuple[float, float]:
    """Eqs 6-11 for one target, written as the paper's sums with Python floats."""

    def weight(name):
        value = getattr(net, name)
        return (value if network is None else value[network]).tolist()

    w_ji, w_kj, w_lk = weight("w_hidden1"), weight("w_hidden2"), weight("w_output")
    s_j, s_k = net.slope_hidden1.tolist(), net.slope_hidden2.tolist()
    m, n = net.hidden_sizes
    z = [1.0, *target]  # eq. 6
    h_j = [1.0] + [1.0 / (1.0 + math.exp(-s_j[j] * sum(w_ji[j][i] * z[i] for i in range(3)))) for j in range(m)]
    h_k = [1.0 / (1.0 + math.exp(-s_k[k] * sum(w_kj[k][j] * h_j[j] for j in range(m + 1)))) for k in range(n)]
    u = [sum(w_lk[out][k] * h_k[k] for k in range(n)) for out in range(2)]  # u_l
    return u[0], u[1] ** 2  # eq. 11


def random_targets(shape, generator):
    return 0.1 * (2 * torch.rand(*shape, 2, generator=generator, dtype=torch.float64) - 1)


@pytest.mark.parametrize("hidden", [(5, 3), (4, 7), (1, 1)])
@pytest.mark.parametrize("slope", [1.0, (0.7, 1.8)])
def test_forward_matches_paper_sums(hidden, slope, generator):
    net = PaperMLP(hidden, slope, generator=generator)
    targets = random_targets((6,), generator) * 10  # large inputs reach the sigmoids' tails
    theta = net(targets)
    for target, row in zip(targets.tolist(), theta.tolist(), strict=True):
        assert row == pytest.approx(loop_forward(net, target), rel=1e-13, abs=1e-15)
    assert (theta[:, 1] >= 0).all()


def test_batched_networks_match_paper_sums(generator):
    net = PaperMLP((4, 3), (0.7, 1.8), num_networks=3, generator=generator)
    targets = random_targets((3, 5), generator)
    theta = net(targets)
    for b in range(3):
        for target, row in zip(targets[b].tolist(), theta[b].tolist(), strict=True):
            assert row == pytest.approx(loop_forward(net, target, network=b), rel=1e-13, abs=1e-15)


def test_parameters_and_buffers():
    net = PaperMLP((5, 3), (0.7, 1.8))
    shapes = {name: tuple(value.shape) for name, value in net.named_parameters()}
    assert shapes == {"w_hidden1": (5, 3), "w_hidden2": (3, 6), "w_output": (2, 3)}
    assert torch.equal(net.slope_hidden1, torch.full((5,), 0.7, dtype=torch.float64))
    assert torch.equal(net.slope_hidden2, torch.full((3,), 1.8, dtype=torch.float64))
    assert net.num_networks is None
    batched = PaperMLP((5, 3), num_networks=4)
    shapes = {name: tuple(value.shape) for name, value in batched.named_parameters()}
    assert shapes == {"w_hidden1": (4, 5, 3), "w_hidden2": (4, 3, 6), "w_output": (4, 2, 3)}
    assert batched.num_networks == 4
    assert {"slope_hidden1", "slope_hidden2"} <= set(batched.state_dict())


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_shapes(shape, generator):
    single = PaperMLP(generator=generator)
    targets = random_targets(shape, generator)
    h1, h2, u = single.hidden(targets)
    assert (h1.shape, h2.shape, u.shape) == ((*shape, 6), (*shape, 3), targets.shape)
    assert torch.equal(h1[..., 0], torch.ones(shape, dtype=torch.float64))  # bias unit h_0
    assert single(targets).shape == targets.shape
    batched = PaperMLP(num_networks=2, generator=generator)
    targets = random_targets((2, *shape), generator)
    assert batched(targets).shape == targets.shape
    for b in range(2):
        torch.testing.assert_close(batched(targets)[b], batched.network(b)(targets[b]), rtol=1e-15, atol=1e-15)


def test_weights_uniform_and_seeded():
    net = PaperMLP((50, 40), generator=torch.Generator().manual_seed(1))
    weights = torch.cat([w.flatten() for w in net.parameters()])
    assert weights.min() >= -1 and weights.max() <= 1
    assert weights.min() < -0.95 and weights.max() > 0.95 and abs(weights.mean()) < 0.05
    again = PaperMLP((50, 40), generator=torch.Generator().manual_seed(1))
    other = PaperMLP((50, 40), generator=torch.Generator().manual_seed(2))
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), again.parameters(), strict=True))
    assert not torch.equal(net.w_output, other.w_output)


def test_documented_draw_order():
    """One draw of P = 3M + N(M+1) + 2N uniforms, mapped to 2U - 1, split w_hidden1, w_hidden2, w_output."""
    m, n = 4, 3
    net = PaperMLP((m, n), generator=torch.Generator().manual_seed(3))
    flat = 2 * torch.rand(3 * m + n * (m + 1) + 2 * n, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    expected = torch.cat([w.flatten() for w in (net.w_hidden1, net.w_hidden2, net.w_output)])
    torch.testing.assert_close(expected, flat - 1, rtol=0, atol=0)


def test_from_seeds_equals_single_networks():
    seeds = [7, 0, 123456789]
    batched = PaperMLP.from_seeds(seeds, (4, 2), slope=(0.7, 1.8))
    assert batched.num_networks == 3
    for b, seed in enumerate(seeds):
        single = PaperMLP((4, 2), (0.7, 1.8), generator=torch.Generator().manual_seed(seed))
        for name, value in single.named_parameters():
            assert torch.equal(getattr(batched, name)[b], value), name
        copy = batched.network(b)
        copied = copy.state_dict()
        assert all(torch.equal(value, copied[name]) for name, value in single.state_dict().items())


def test_one_generator_equals_consecutive_single_draws():
    batched = PaperMLP(num_networks=3, generator=torch.Generator().manual_seed(9))
    generator = torch.Generator().manual_seed(9)
    singles = [PaperMLP(generator=generator) for _ in range(3)]
    for b, single in enumerate(singles):
        assert torch.equal(batched.w_hidden2[b], single.w_hidden2) and torch.equal(batched.w_output[b], single.w_output)


def test_reset_parameters_redraws():
    net = PaperMLP(num_networks=2, generator=torch.Generator().manual_seed(4))
    first = [w.clone() for w in net.parameters()]
    net.reset_parameters(torch.Generator().manual_seed(5))
    assert not torch.equal(first[0], net.w_hidden1)
    net.reset_parameters(torch.Generator().manual_seed(4))
    assert all(torch.equal(a, b) for a, b in zip(first, net.parameters(), strict=True))


def test_float32_and_to():
    net64 = PaperMLP(generator=torch.Generator().manual_seed(6))
    net32 = PaperMLP(generator=torch.Generator().manual_seed(6), dtype=torch.float32)
    assert net32.w_hidden1.dtype == torch.float32 and net32.slope_hidden1.dtype == torch.float32
    assert torch.equal(net32.w_hidden1, net64.w_hidden1.float())
    targets = torch.tensor([[0.03, 0.07], [0.08, 0.01]], dtype=torch.float32)
    torch.testing.assert_close(net32(targets), net64(targets.double()).float(), rtol=1e-5, atol=1e-6)
    assert net64(targets).dtype == torch.float64  # targets are cast to the weights' dtype
    moved = net64.to(torch.float32)
    assert moved.slope_hidden2.dtype == torch.float32


def test_gradcheck(generator):
    net = PaperMLP((3, 2), (0.7, 1.8), num_networks=2, generator=generator)
    targets = random_targets((2, 3), generator).requires_grad_()

    def fn(targets, w1, w2, w3):
        return torch.func.functional_call(net, {"w_hidden1": w1, "w_hidden2": w2, "w_output": w3}, (targets,))

    assert torch.autograd.gradcheck(fn, (targets, *(w.detach().requires_grad_() for w in net.parameters())))


@pytest.mark.parametrize(
    ("targets", "error", "match"),
    [
        ([0.03, 0.07], TypeError, r"torch.Tensor of shape \(\.\.\., 2\)"),
        (torch.zeros(4, 3, dtype=torch.float64), ValueError, r"\(\.\.\., 2\)"),
        (torch.zeros(4, 2, dtype=torch.int64), TypeError, "floating-point"),
    ],
)
def test_bad_targets(targets, error, match):
    with pytest.raises(error, match=match):
        PaperMLP()(targets)


@pytest.mark.parametrize("shape", [(2,), (2, 2), (4, 3, 2)], ids=str)
def test_batched_needs_network_dim(shape):
    with pytest.raises(ValueError, match=r"\(3, \.\.\., 2\)"):
        PaperMLP(num_networks=3)(torch.zeros(shape, dtype=torch.float64))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"hidden": (5,)},
        {"hidden": (0, 3)},
        {"hidden": (5, 2.5)},
        {"slope": 0.0},
        {"slope": (1.0, math.inf)},
        {"slope": (1.0, 1.0, 1.0)},
        {"num_networks": 0},
        {"num_networks": 2.0},
    ],
    ids=str,
)
def test_bad_settings(kwargs):
    with pytest.raises(ValueError):
        PaperMLP(**kwargs)


def test_network_of_single_raises():
    with pytest.raises(ValueError, match="batched"):
        PaperMLP().network(0)


@cuda
@pytest.mark.cuda
def test_cuda_same_weights_and_outputs():
    cpu = PaperMLP.from_seeds([1, 2])
    gpu = PaperMLP.from_seeds([1, 2], device="cuda")
    assert torch.equal(cpu.w_hidden2, gpu.w_hidden2.cpu())
    targets = torch.rand(2, 5, 2, dtype=torch.float64) * 0.1
    torch.testing.assert_close(gpu(targets.cuda()).cpu(), cpu(targets), rtol=1e-13, atol=1e-15)
    with pytest.raises(ValueError, match="device"):
        gpu(targets)


def test_seeded_construction_leaves_global_generator_alone():
    state = torch.random.get_rng_state()
    PaperMLP.from_seeds([1, 2])
    PaperMLP(generator=torch.Generator().manual_seed(3))
    assert torch.equal(torch.random.get_rng_state(), state)


@pytest.mark.parametrize("num_networks", [None, 2])
def test_empty_batch(num_networks):
    net = PaperMLP(num_networks=num_networks)
    lead = () if num_networks is None else (num_networks,)
    targets = torch.zeros(*lead, 0, 2, dtype=torch.float64)
    assert net(targets).shape == targets.shape
    assert net.hidden(targets)[0].shape == (*lead, 0, 6)
