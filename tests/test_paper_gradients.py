"""paper_gradients (eqs 15-22) against torch.autograd.grad of J (eq. 12) through PaperMLP and CoupledFinger."""

import pytest
import torch

from fingerik_torch import CoupledFinger, FingerSpec, PaperMLP, PlanarHand, paper_gradients

from conftest import SPECS

CUSTOM = FingerSpec("custom", (0.060, 0.025, 0.012), 1.4)


def autograd_gradients(net: PaperMLP, finger: CoupledFinger, targets: torch.Tensor) -> dict[str, torch.Tensor]:
    """dJ/dw by autograd, J = sum over targets (and networks) of (e1^2 + e2^2) / 2."""
    errors = targets - finger(net(targets))  # eqs 13-14
    loss = 0.5 * errors.square().sum()  # eq. 12, summed
    names, params = zip(*net.named_parameters(), strict=True)
    return dict(zip(names, torch.autograd.grad(loss, params), strict=True))


def assert_same_gradients(actual: dict, expected: dict, rtol: float = 1e-10) -> None:
    """Relative to the largest entry of each row (each neuron's incoming weights)."""
    assert list(actual) == list(expected)
    for name, reference in expected.items():
        assert actual[name].shape == reference.shape, name
        scale = reference.abs().amax(dim=-1, keepdim=True)
        error = (actual[name] - reference).abs()
        assert (error <= rtol * scale).all(), f"{name}: max relative error {(error / scale).max():.3g}"


def random_targets(shape, generator, radius=0.1):
    return radius * (2 * torch.rand(*shape, 2, generator=generator, dtype=torch.float64) - 1)


@pytest.mark.parametrize("spec", [*SPECS, CUSTOM], ids=lambda spec: spec.name)
@pytest.mark.parametrize("slope", [1.0, (0.7, 1.8)], ids=["s=1", "s=(0.7,1.8)"])
@pytest.mark.parametrize("shape", [(), (7,), (3, 4)], ids=str)
def test_single_network_matches_autograd(spec, slope, shape, generator):
    finger = CoupledFinger(spec)
    net = PaperMLP(slope=slope, generator=generator)
    targets = random_targets(shape, generator)
    assert_same_gradients(paper_gradients(net, finger, targets), autograd_gradients(net, finger, targets))


@pytest.mark.parametrize("spec", SPECS, ids=lambda spec: spec.name)
@pytest.mark.parametrize("shape", [(), (3, 4)], ids=str)
def test_batched_networks_match_autograd(spec, shape, generator):
    finger = CoupledFinger(spec)
    net = PaperMLP((4, 3), (0.7, 1.8), num_networks=3, generator=generator)
    targets = random_targets((3, *shape), generator)
    gradients = paper_gradients(net, finger, targets)
    assert_same_gradients(gradients, autograd_gradients(net, finger, targets))
    for b in range(3):  # each network gets the gradient of its own J
        single = net.network(b)
        assert_same_gradients({k: v[b] for k, v in gradients.items()}, autograd_gradients(single, finger, targets[b]))


@pytest.mark.parametrize("spec", SPECS, ids=lambda spec: spec.name)
@pytest.mark.parametrize("u2_scale", [1e-7, 0.0], ids=["u2 tiny", "u2 = 0"])
def test_near_stretched_finger(spec, u2_scale, generator):
    """theta2 = u2^2 near 0: the c and d terms (eqs 18-19) carry 2 u2 and must vanish with it."""
    finger = CoupledFinger(spec)
    net = PaperMLP(slope=(0.7, 1.8), num_networks=2, generator=generator)
    with torch.no_grad():
        net.w_output[:, 1] *= u2_scale
    targets = random_targets((2, 5), generator)
    assert (net(targets)[..., 1] <= 1e-12).all()
    gradients = paper_gradients(net, finger, targets)
    assert_same_gradients(gradients, autograd_gradients(net, finger, targets))
    if u2_scale == 0.0:
        assert torch.equal(gradients["w_output"][:, 1], torch.zeros_like(gradients["w_output"][:, 1]))


def test_saturated_sigmoids_and_learnable_finger(generator):
    finger = CoupledFinger(CUSTOM, learnable=True)
    net = PaperMLP((6, 4), (0.7, 1.8), generator=generator)
    targets = random_targets((9,), generator, radius=5.0)  # far outside the workspace: large errors, tails
    assert_same_gradients(paper_gradients(net, finger, targets), autograd_gradients(net, finger, targets))


def test_without_autograd(generator):
    finger = CoupledFinger("index")
    net = PaperMLP(generator=generator)
    targets = random_targets((4,), generator)
    expected = autograd_gradients(net, finger, targets)
    with torch.inference_mode():  # no graph can be recorded here
        gradients = paper_gradients(net, finger, targets)
    assert not any(value.requires_grad for value in gradients.values())
    assert_same_gradients(gradients, expected)


def test_descent_direction(generator):
    """Eqs 23-25 (w <- w + eta delta act = w - eta dJ/dw) lower J for a small rate."""
    finger = CoupledFinger("middle")
    net = PaperMLP(generator=generator)
    targets = torch.tensor([0.03, 0.085], dtype=torch.float64)

    def loss():
        return 0.5 * (targets - finger(net(targets))).square().sum()

    before = loss()
    gradients = paper_gradients(net, finger, targets)
    with torch.no_grad():
        for name, param in net.named_parameters():
            param -= 1e-3 * gradients[name]
    assert loss() < before


def test_float32(generator):
    finger = CoupledFinger("ring")
    net64 = PaperMLP(slope=(0.7, 1.8), generator=generator)
    net32 = PaperMLP(slope=(0.7, 1.8), dtype=torch.float32)
    net32.load_state_dict(net64.state_dict())
    targets = random_targets((5,), generator)
    gradients = paper_gradients(net32, finger, targets.float())
    assert all(value.dtype == torch.float32 for value in gradients.values())
    assert_same_gradients(gradients, autograd_gradients(net64, finger, targets), rtol=1e-3)


def test_bad_inputs():
    net, finger = PaperMLP(), CoupledFinger("index")
    with pytest.raises(TypeError, match="CoupledFinger"):
        paper_gradients(net, PlanarHand(), torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(TypeError, match="PaperMLP"):
        paper_gradients(torch.nn.Linear(2, 2), finger, torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        paper_gradients(net, finger, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(2, \.\.\., 2\)"):
        paper_gradients(PaperMLP(num_networks=2), finger, torch.zeros(3, 2, dtype=torch.float64))
