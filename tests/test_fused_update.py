"""The fused update (eqs 15-25 and the rate rule without autograd) against the autograd reference."""

import pytest
import torch

from fingerik_torch import CoupledFinger, PaperMLP, PlanarHand, Status, paper_gradients, paper_trajectory, solve_online
from fingerik_torch.learn.adaptive_lr import AdaptiveLR
from fingerik_torch.learn.rate_rule import RateSettings, seed_keys
from fingerik_torch.learn.update import AutogradUpdate, FusedUpdate

UPDATES = 100


def relative_gap(actual: torch.Tensor, expected: torch.Tensor) -> float:
    """Largest difference relative to the largest entry of each network's weight."""
    scale = expected.abs().flatten(1).amax(1).reshape(-1, *(1,) * (expected.dim() - 1))
    return float(((actual - expected).abs() / scale).max())


def geometry(finger, size):
    lengths, coupling = finger.geometry(torch.zeros((), dtype=torch.float64))
    return lengths.expand(size, 3).clone(), coupling.expand(size).clone()


def twins(seeds, hidden=(5, 3), slope=1.0):
    return (PaperMLP.from_seeds(seeds, hidden, slope) for _ in range(2))


def run_both(options, seeds, masks, hidden=(5, 3), slope=1.0, finger=None, desired=None):
    """UPDATES steps of the fused update and of autograd + AdaptiveLR from the same start."""
    size = len(seeds)
    lengths, coupling = geometry(finger or CoupledFinger("index"), size)
    if desired is None:
        desired = paper_trajectory("index", 1).expand(size, 2).contiguous()
    fused_net, reference_net = twins(seeds, hidden, slope)
    settings = RateSettings(**{k: v for k, v in options.items() if k != "lr"})
    fused = FusedUpdate(fused_net, lengths, coupling, settings, options.get("lr"), seed_keys(seeds, size))
    optimizer = AdaptiveLR(reference_net.parameters(), num_networks=size, seed=seeds, **options)
    reference = AutogradUpdate(reference_net, lengths, coupling, optimizer)
    for mask in masks:
        for learner in (fused, reference):
            learner.forward(desired)
            learner.update(mask)
    fused.write_back()
    return fused, fused_net, reference, reference_net


SETTINGS = [
    pytest.param({}, id="documented"),
    pytest.param({"rule": "literal"}, id="literal"),
    pytest.param({"rule": "documented", "lr": 0.2, "P": 2, "Q": 4, "sigma": 0.8}, id="lr-given"),
]


@pytest.mark.parametrize("options", SETTINGS)
def test_fused_equals_autograd_after_100_updates(options):
    seeds = [0, 1, 2]
    generator = torch.Generator().manual_seed(5)
    masks = [torch.rand(3, generator=generator) < 0.8 for _ in range(UPDATES)]  # networks sit out some steps
    fused, fused_net, reference, reference_net = run_both(options, seeds, masks)
    for name, weight in fused_net.named_parameters():
        assert relative_gap(weight.detach(), dict(reference_net.named_parameters())[name].detach()) < 1e-12, name
    torch.testing.assert_close(fused.rate, reference.rate, rtol=1e-12, atol=0)
    assert torch.equal(fused.steps, reference.optimizer.state_dict()["state"][0]["step"])
    start = PaperMLP.from_seeds(seeds)
    assert relative_gap(start.w_output.detach(), fused_net.w_output.detach()) > 1e-3  # the weights did move
    if "lr" not in options and options.get("rule") != "literal":
        assert len(set(fused.rate.tolist())) == 3  # the rule moved each network's rate its own way


def test_fused_equals_autograd_with_slopes_other_sizes_and_a_hand():
    """Other hidden sizes and sigmoid slopes, and each network driving another finger of a hand."""
    hand = PlanarHand()
    seeds = [3, 4, 5, 6]
    lengths, coupling = hand.lengths.detach(), hand.coupling.detach()
    theta = torch.tensor([[0.3, 0.9], [0.1, 1.2], [0.5, 0.4], [0.2, 1.0]], dtype=torch.float64)
    desired = hand(theta)  # (4, 2): finger f's tip, reachable
    fused_net, reference_net = twins(seeds, (4, 6), (0.7, 1.8))
    fused = FusedUpdate(fused_net, lengths, coupling, RateSettings(), None, seed_keys(seeds, 4))
    optimizer = AdaptiveLR(reference_net.parameters(), num_networks=4, seed=seeds)
    reference = AutogradUpdate(reference_net, lengths, coupling, optimizer)
    mask = torch.ones(4, dtype=torch.bool)
    for _ in range(UPDATES):
        for learner in (fused, reference):
            learner.forward(desired)
            learner.update(mask)
    fused.write_back()
    for weight, expected in zip(fused_net.parameters(), reference_net.parameters(), strict=True):
        assert relative_gap(weight.detach(), expected.detach()) < 1e-12
    torch.testing.assert_close(fused.rate, reference.rate, rtol=1e-12, atol=0)


def test_one_fused_step_is_gradient_descent_on_the_paper_gradients():
    """With a fixed rate, one fused step moves each weight by -lr dJ/dw of eqs 15-22 (``paper_gradients``)."""
    finger = CoupledFinger("middle")
    seeds = [7, 8]
    net = PaperMLP.from_seeds(seeds, slope=(0.7, 1.8))
    before = {name: p.detach().clone() for name, p in net.named_parameters()}
    desired = torch.tensor([[0.03, 0.085], [0.05, 0.06]], dtype=torch.float64)
    gradients = paper_gradients(net, finger, desired)
    lengths, coupling = geometry(finger, 2)
    fused = FusedUpdate(net, lengths, coupling, RateSettings(rule="literal"), 0.3, seed_keys(seeds, 2))
    fused.forward(desired)
    fused.update(torch.ones(2, dtype=torch.bool))
    fused.write_back()
    for name, p in net.named_parameters():
        torch.testing.assert_close(p.detach(), before[name] - 0.3 * gradients[name], rtol=1e-14, atol=1e-16)


def test_a_single_network_and_the_forward_pass():
    finger = CoupledFinger("index")
    net = PaperMLP(generator=torch.Generator().manual_seed(2))
    lengths, coupling = geometry(finger, 1)
    fused = FusedUpdate(net, lengths, coupling, RateSettings(), None, seed_keys(2, None).reshape(1))
    desired = paper_trajectory("index", 1)  # (1, 2)
    theta, errors = fused.forward(desired)
    torch.testing.assert_close(theta, net(desired), rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(errors, desired - finger(net(desired)), rtol=0, atol=1e-15)
    fused.update(torch.zeros(1, dtype=torch.bool))  # masked: nothing moves
    assert float(fused.rate) == 0.0 and int(fused.steps) == 0


@pytest.mark.parametrize("name", ["index", "middle"])
def test_solve_online_fused_and_autograd_agree(name):
    finger = CoupledFinger(name)
    seeds = [0, 1]
    targets = paper_trajectory(name, num=4).unsqueeze(1).expand(-1, 2, -1)
    fused = solve_online(finger, targets, seed=seeds, max_iterations=3000)
    reference = solve_online(finger, targets, seed=seeds, max_iterations=3000, update="autograd")
    assert (fused.status == Status.SOLVED).all()
    assert torch.equal(fused.iterations, reference.iterations) and torch.equal(fused.status, reference.status)
    torch.testing.assert_close(fused.theta, reference.theta, rtol=0, atol=1e-10)
    torch.testing.assert_close(fused.trace_lr, reference.trace_lr, rtol=1e-9, atol=0)
    assert torch.equal(fused.trace_updated, reference.trace_updated)


def test_update_choice_is_checked():
    finger = CoupledFinger("index")
    targets = paper_trajectory("index", 1)
    with pytest.raises(ValueError, match="update must be one of"):
        solve_online(finger, targets, update="compiled")
    with pytest.raises(ValueError, match="needs update='autograd'"):
        solve_online(finger, targets, update="fused", optimizer=torch.optim.SGD)
