"""AdaptiveLR (Appendix 7.1, eqs 27-33): each branch of the rule, the xi stream, and the optimizer API."""

import copy
import math

import pytest
import torch

from fingerik_torch import AdaptiveLR
from fingerik_torch.learn.rate_rule import RateState, adaptive_rate_update, counter_uniform

SIGMA, P, Q = 0.5, 3, 5
MASK = (1 << 64) - 1


def splitmix_reference(key: int, counter: int) -> float:
    """SplitMix64 with Python ints (the published algorithm), mapped as counter_uniform documents."""

    def mix(z):
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        return z ^ (z >> 31)

    z = mix((mix(key & MASK) + (counter + 1) * 0x9E3779B97F4A7C15) & MASK)
    return ((z >> 11) + 0.5) / 2.0**53


def test_counter_uniform_matches_splitmix64_and_is_uniform():
    keys = torch.tensor([0, 1, 12345, 2**62 + 7], dtype=torch.int64)
    counters = torch.tensor([0, 5, 99, 2**40], dtype=torch.int64)
    got = counter_uniform(keys, counters).tolist()
    assert got == [splitmix_reference(k, c) for k, c in zip(keys.tolist(), counters.tolist(), strict=True)]
    draws = counter_uniform(torch.tensor(7), torch.arange(40000))
    assert draws.dtype == torch.float64 and bool(((draws > 0) & (draws < 1)).all())
    assert abs(float(draws.mean()) - 0.5) < 0.01 and abs(float(draws.var()) - 1 / 12) < 0.003
    assert float(torch.corrcoef(torch.stack((draws[:-1], draws[1:])))[0, 1]) == pytest.approx(0.0, abs=0.02)


def state(eta=0.5, errors=(3.0, 2.0), run_down=0, run_up=0, window_steps=0, window_change=0.0) -> RateState:
    long = lambda v: torch.tensor(v, dtype=torch.int64)  # noqa: E731
    return RateState(
        torch.tensor(eta, dtype=torch.float64),
        torch.tensor(errors, dtype=torch.float64),
        long(run_down),
        long(run_up),
        long(window_steps),
        torch.tensor(window_change, dtype=torch.float64),
    )


def update(old, errors, xi=1.0 - 1e-12, rule="documented", **kwargs):
    kwargs = {"sigma": SIGMA, "P": P, "Q": Q, "rule": rule, **kwargs}
    return adaptive_rate_update(old, torch.tensor(errors, dtype=torch.float64), torch.tensor(xi), **kwargs)


def counters(new):
    return tuple(int(v) for v in (new.run_down, new.run_up, new.window_steps))


def test_increase_after_p_non_increasing_steps():
    old = state(run_down=P - 1, window_steps=P - 1)
    new = update(old, (2.5, 1.9))  # S_e 5 -> 4.4, same signs: the P-th non-increasing step
    delta = 0.6
    assert float(new.eta) == pytest.approx(0.5 * (1 + SIGMA * math.log10(1 + delta)), rel=1e-14)  # eq. 31
    assert counters(new) == (0, 0, 0) and float(new.window_change) == 0.0
    before_p = update(state(run_down=P - 2, window_steps=P - 2), (2.5, 1.9))
    assert float(before_p.eta) == 0.5 and counters(before_p) == (P - 1, 0, P - 1)


def test_decrease_after_p_non_decreasing_steps():
    new = update(state(run_up=P - 1, window_steps=P - 1), (3.5, 2.5))  # S_e 5 -> 6
    assert float(new.eta) == pytest.approx(0.5 * (1 - SIGMA * math.log10(2.0)), rel=1e-14)  # eq. 33
    assert counters(new) == (0, 0, 0)


def test_overshoot_counts_as_an_increase_in_the_documented_reading():
    reversed_errors = (-2.9, -1.9)  # S_e falls, but the error vector flipped sign
    documented = update(state(run_up=P - 1, window_steps=P - 1), reversed_errors)
    assert float(documented.eta) == pytest.approx(0.5 * (1 - SIGMA * math.log10(1.2)), rel=1e-14)
    literal = update(state(run_down=P - 1, window_steps=P - 1), reversed_errors, rule="literal")
    assert float(literal.eta) == 0.5 and counters(literal) == (0, 0, 0)  # a check that cannot pass


def test_q_irregular_steps_decrease_by_the_total_variation():
    old = state(run_down=1, run_up=0, window_steps=Q - 1, window_change=0.7)
    new = update(old, (3.2, 2.0))  # up after a down: no run, the Q-th step of the window
    variation = 0.7 + 0.2
    assert float(new.eta) == pytest.approx(0.5 * (1 - SIGMA * math.log10(1 + variation)), rel=1e-13)
    assert counters(new) == (0, 0, 0) and float(new.window_change) == 0.0
    early = update(state(run_down=1, window_steps=Q - 2, window_change=0.7), (3.2, 2.0))
    assert float(early.eta) == 0.5 and counters(early) == (0, 1, Q - 1)
    assert float(early.window_change) == pytest.approx(0.9, rel=1e-14)


def test_no_change_when_the_random_test_fails_or_between_checks():
    old = state(run_down=P - 1, window_steps=P - 1, eta=0.5)
    failed = update(old, (2.5, 1.9), xi=math.exp(-0.5 / 0.6) * 0.999)  # eq. 30 needs exp(-eta/|D|) < xi
    assert float(failed.eta) == 0.5 and counters(failed) == (0, 0, 0)
    passed = update(old, (2.5, 1.9), xi=math.exp(-0.5 / 0.6) * 1.001)
    assert float(passed.eta) > 0.5
    between = update(state(run_down=0, run_up=0, window_steps=1), (2.9, 2.0))
    assert float(between.eta) == 0.5 and counters(between) == (1, 0, 2)


def test_decrease_is_capped_so_the_rate_stays_positive():
    new = update(state(run_up=P - 1, window_steps=P - 1, eta=1e6), (300.0, 200.0), max_decrease=0.5)
    assert float(new.eta) == pytest.approx(0.5e6, rel=1e-14)


def test_first_step_counts_as_an_increase_because_s_e_0_is_zero():
    new = update(state(errors=(0.0, 0.0)), (3.0, -2.0))
    assert counters(new) == (0, 1, 1) and torch.equal(new.errors, torch.tensor([3.0, -2.0], dtype=torch.float64))


@pytest.mark.parametrize("rule", ["literal", "documented"])
def test_literal_reading_never_changes_eta(rule):
    generator = torch.Generator().manual_seed(3)
    zeros = [0] * 64
    old = state([0.3] * 64, [[0.0, 0.0]] * 64, zeros, zeros, zeros, [0.0] * 64)
    for step in range(200):
        scale = 1.0 + 5.0 * torch.rand(64, 1, generator=generator, dtype=torch.float64)
        errors = scale * torch.randn(64, 2, generator=generator, dtype=torch.float64) / (1 + step)
        if step % 7 == 3:
            errors = old.errors.clone()  # exact zeros of Delta_e too
        xi = counter_uniform(torch.arange(64), torch.tensor(step))
        old = adaptive_rate_update(old, errors, xi, SIGMA, P, Q, rule)
    unchanged = bool((old.eta == 0.3).all())
    assert unchanged == (rule == "literal")


def linear_problem(dtype=torch.float64):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2, dtype=dtype)
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(0.01)  # start near the 5 cm targets, as a network starts near the fingertip
    inputs = torch.randn(5, 3, dtype=dtype)
    desired = 0.05 * torch.randn(5, 2, dtype=dtype)
    return model, inputs, desired


def closure_for(model, optimizer, inputs, desired):
    def closure():
        optimizer.zero_grad()
        errors = desired - model(inputs)
        loss = 0.5 * errors.square().sum()
        loss.backward()
        return loss, errors

    return closure


def test_first_step_is_gradient_descent_with_eq27_rate():
    model, inputs, desired = linear_problem()
    optimizer = AdaptiveLR(model.parameters(), beta=0.0015)
    assert optimizer.learning_rates == [None]
    errors = desired - model(inputs)
    (0.5 * errors.square().sum()).backward()
    eta0 = -errors.abs().max().item() * math.log10(0.0015)  # eq. 27
    expected = {name: p.detach() - eta0 * p.grad for name, p in model.named_parameters()}
    optimizer.step(closure_for(model, optimizer, inputs, desired))
    for name, p in model.named_parameters():
        torch.testing.assert_close(p.detach(), expected[name], rtol=1e-15, atol=1e-17)
    assert float(optimizer.learning_rates[0]) == pytest.approx(eta0, rel=1e-15)


def test_training_a_linear_model_reduces_the_error():
    model, inputs, desired = linear_problem()
    optimizer = AdaptiveLR(model.parameters(), lr=0.05)
    closure = closure_for(model, optimizer, inputs, desired)
    first = optimizer.step(closure).item()
    for _ in range(300):
        loss = optimizer.step(closure).item()
    assert loss < 0.5 * first


def run(optimizer, model, closure, steps):
    for _ in range(steps):
        optimizer.step(closure)
    return [p.detach().clone() for p in model.parameters()], optimizer.learning_rates[0]


def test_state_dict_round_trip_resumes_bit_identically():
    model, inputs, desired = linear_problem()
    twin = copy.deepcopy(model)
    options = {"seed": 11, "lr": 0.3, "P": 2, "Q": 3}
    optimizer = AdaptiveLR(model.parameters(), **options)
    straight, straight_lr = run(optimizer, model, closure_for(model, optimizer, inputs, desired), 60)

    first = AdaptiveLR(twin.parameters(), **options)
    run(first, twin, closure_for(twin, first, inputs, desired), 30)
    saved_model, saved_optimizer = copy.deepcopy(twin.state_dict()), copy.deepcopy(first.state_dict())
    resumed_model = copy.deepcopy(twin)
    resumed_model.load_state_dict(saved_model)
    resumed = AdaptiveLR(resumed_model.parameters(), **options)
    resumed.load_state_dict(saved_optimizer)
    assert resumed.state_dict()["state"][0]["run_down"].dtype == torch.int64
    resumed_weights, resumed_lr = run(resumed, resumed_model, closure_for(resumed_model, resumed, inputs, desired), 30)
    assert all(torch.equal(a, b) for a, b in zip(straight, resumed_weights, strict=True))
    assert torch.equal(straight_lr, resumed_lr) and float(straight_lr) != 0.3  # the rule did move eta


def toy_closure(weight, optimizer, desired):
    """Errors (..., 2) of independent per-network toy models: desired - tanh(3 w)."""

    def closure():
        optimizer.zero_grad()
        errors = desired - torch.tanh(3.0 * weight)
        loss = 0.5 * errors.square().sum()
        loss.backward()
        return loss, errors

    return closure


def test_b_networks_equal_b_single_optimizers_with_masks():
    seeds, steps = [5, 9, 2], 80
    start = torch.tensor([[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2]], dtype=torch.float64)
    desired = torch.tensor([[0.05, -0.03], [-0.02, 0.06], [0.01, 0.01]], dtype=torch.float64)
    masks = [torch.tensor([step % 2 == 0, True, step % 3 != 1]) for step in range(steps)]

    batched = torch.nn.Parameter(start.clone())
    optimizer = AdaptiveLR([batched], num_networks=3, seed=seeds)
    closure = toy_closure(batched, optimizer, desired)
    for mask in masks:
        optimizer.step(closure, mask)

    for b, seed in enumerate(seeds):
        single = torch.nn.Parameter(start[b].clone())
        alone = AdaptiveLR([single], seed=seed)
        closure = toy_closure(single, alone, desired[b])
        for mask in masks:
            if mask[b]:
                alone.step(closure)
        assert torch.equal(single.detach(), batched.detach()[b])
        assert torch.equal(alone.learning_rates[0], optimizer.learning_rates[0][b])
    assert len(set(optimizer.learning_rates[0].tolist())) == 3


def test_inactive_networks_are_untouched():
    weight = torch.nn.Parameter(torch.tensor([[0.3, -0.2], [0.1, 0.4]], dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=2, seed=0)
    closure = toy_closure(weight, optimizer, torch.full((2, 2), 0.05, dtype=torch.float64))
    optimizer.step(closure, torch.tensor([True, False]))
    assert torch.equal(weight.detach()[1], torch.tensor([0.1, 0.4], dtype=torch.float64))
    assert optimizer.learning_rates[0][1] == 0 and optimizer.learning_rates[0][0] > 0
    assert optimizer.state_dict()["state"][0]["step"].tolist() == [1, 0]


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("beta", 0.0, "Invalid beta value"),
        ("beta", 1.5, "Invalid beta value"),
        ("beta", math.nan, "Invalid beta value"),
        ("sigma", -1.0, "Invalid sigma value"),
        ("P", 0, "Invalid P value"),
        ("Q", 2.5, "Invalid Q value"),
        ("rule", "printed", "Invalid rule value"),
        ("error_unit", 0.0, "Invalid error_unit value"),
        ("max_decrease", 1.0, "Invalid max_decrease value"),
        ("lr", -0.1, "Invalid learning rate"),
        ("num_networks", 0, "Invalid num_networks value"),
        ("seed", -1, "Invalid seed value"),
        ("seed", [1, 2], "Invalid seed value"),
    ],
)
def test_invalid_hyper_parameters_raise(option, value, message):
    with pytest.raises(ValueError, match=message):
        AdaptiveLR([torch.nn.Parameter(torch.zeros(2))], **{option: value})


def test_bad_closures_and_shapes_raise():
    weight = torch.nn.Parameter(torch.zeros(3, 2, dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=3)
    with pytest.raises(TypeError, match=r"step\(errors=errors\) after loss.backward\(\)"):
        optimizer.step()
    with pytest.raises(TypeError, match=r"closure that returns \(loss, errors\)"):
        optimizer.step(lambda: torch.tensor(1.0))  # a plain closure gives only the loss
    with pytest.raises(TypeError, match="not both"):
        optimizer.step(lambda: (torch.tensor(1.0), torch.zeros(3, 2)), errors=torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"K >= 1"):
        optimizer.step(errors=torch.tensor(1.0))
    with pytest.raises(ValueError, match=r"K >= 1"):
        optimizer.step(errors=[0.1, 0.2])
    with pytest.raises(ValueError, match="num_networks=3"):
        optimizer.step(errors=torch.zeros(4, 2))
    with pytest.raises(ValueError, match="active"):
        optimizer.step(active=torch.ones(2, dtype=torch.bool), errors=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="leading dim 4"):
        AdaptiveLR([weight], num_networks=4).step(errors=torch.zeros(4, 2))
    optimizer.step(errors=torch.full((3, 2), 0.01))
    with pytest.raises(ValueError, match="keep the shape of the first step"):
        optimizer.step(errors=torch.zeros(3, 3))


# the standard loop ----------------------------------------------------------------------------
def test_standard_loop_equals_the_closure_form():
    """zero_grad(); backward(); step(errors=...) takes the same steps as step(closure)."""
    model, inputs, desired = linear_problem()
    twin = copy.deepcopy(model)
    by_closure = AdaptiveLR(model.parameters(), seed=4)
    closure = closure_for(model, by_closure, inputs, desired)
    standard = AdaptiveLR(twin.parameters(), seed=4)
    for _ in range(40):
        by_closure.step(closure)
        standard.zero_grad()
        errors = desired - twin(inputs)
        (0.5 * errors.square().sum()).backward()
        assert standard.step(errors=errors) is None
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), twin.parameters(), strict=True))
    assert torch.equal(standard.param_groups[0]["lr"], by_closure.learning_rates[0])


def test_live_rate_in_param_groups_per_network():
    weight = torch.nn.Parameter(torch.tensor([[0.3, -0.2], [0.1, 0.4]], dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=2, seed=0)
    assert optimizer.param_groups[0]["lr"] is None  # eq. 27 needs the first errors
    closure = toy_closure(weight, optimizer, torch.full((2, 2), 0.05, dtype=torch.float64))
    for _ in range(30):
        optimizer.step(closure)
        rate = optimizer.param_groups[0]["lr"]
        assert rate.shape == (2,) and torch.equal(rate, optimizer.learning_rates[0])
    assert float(rate[0]) != float(rate[1])  # each network its own rate, moved by the rule


@pytest.mark.parametrize("num_networks", [None, 3])
def test_a_scheduler_drives_the_rate_in_a_standard_training_loop(num_networks):
    """ExponentialLR scales the live rate; the next step starts from it (literal rule: eta stays put)."""
    torch.manual_seed(0)
    lead = () if num_networks is None else (num_networks,)
    weight = torch.nn.Parameter(0.1 * torch.randn(*lead, 2, dtype=torch.float64))
    desired = torch.full((*lead, 2), 0.05, dtype=torch.float64)
    optimizer = AdaptiveLR([weight], rule="literal", lr=0.2, num_networks=num_networks)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.5)
    losses = []
    for epoch in range(4):
        for _ in range(5):
            optimizer.zero_grad()
            errors = desired - torch.tanh(3.0 * weight)
            loss = 0.5 * errors.square().sum()
            loss.backward()
            before, grad = weight.detach().clone(), weight.grad.clone()
            optimizer.step(errors=errors)
            rate = 0.2 * 0.5**epoch
            torch.testing.assert_close(weight.detach(), before - rate * grad, rtol=1e-15, atol=0)
            losses.append(float(loss.detach()))
        scheduler.step()
        assert torch.allclose(optimizer.param_groups[0]["lr"], torch.tensor(0.2 * 0.5 ** (epoch + 1)).double())
    assert scheduler.get_last_lr()[0].shape == lead and losses[-1] < 0.5 * losses[0]


def test_any_number_of_error_components():
    """K = 3 errors per network: eq. 27 takes the largest, S_e sums all three."""
    weight = torch.nn.Parameter(torch.zeros(2, 3, dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=2, beta=0.01)
    desired = torch.tensor([[0.01, -0.03, 0.02], [0.0, 0.0, 0.004]], dtype=torch.float64)
    closure = toy_closure(weight, optimizer, desired)
    optimizer.step(closure)
    torch.testing.assert_close(optimizer.learning_rates[0], torch.tensor([0.06, 0.008], dtype=torch.float64))
    assert torch.equal(optimizer.state_dict()["state"][0]["errors"], desired / 1e-3)  # e_k in millimetres
    for _ in range(100):
        loss = optimizer.step(closure)
    assert float(loss.detach()) < 1e-3 * 0.5 * float(desired.square().sum())


# a rule that cannot start or would be poisoned ---------------------------------------------------
def test_zero_first_errors_defer_eta0_until_a_nonzero_error():
    weight = torch.nn.Parameter(torch.zeros(2, 2, dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=2)
    desired = torch.zeros(2, 2, dtype=torch.float64)
    closure = toy_closure(weight, optimizer, desired)
    for _ in range(3):
        optimizer.step(closure)  # all errors zero: no rate, no step, nothing counted
    assert optimizer.learning_rates[0].tolist() == [0.0, 0.0]
    assert optimizer.state_dict()["state"][0]["step"].tolist() == [0, 0]
    desired[0] = torch.tensor([0.02, -0.01], dtype=torch.float64)  # network 0 gets an error, network 1 still none
    optimizer.step(closure)
    eta0 = -0.02 * math.log10(0.0015)  # eq. 27 from the first nonzero errors
    assert optimizer.learning_rates[0].tolist() == pytest.approx([eta0, 0.0], rel=1e-15)
    assert optimizer.state_dict()["state"][0]["step"].tolist() == [1, 0]
    for _ in range(50):
        optimizer.step(closure)
    assert float(desired[0].sub(torch.tanh(3.0 * weight.detach()[0])).abs().max()) < 1e-3  # it learns


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_error_skips_the_step_without_poisoning_the_rate(bad):
    weight = torch.nn.Parameter(torch.tensor([[0.3, -0.2], [0.1, 0.4]], dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=2, seed=1)
    desired = torch.full((2, 2), 0.05, dtype=torch.float64)
    closure = toy_closure(weight, optimizer, desired)
    for _ in range(5):
        optimizer.step(closure)
    before = copy.deepcopy(optimizer.state_dict()["state"][0]), weight.detach().clone()
    desired[1, 0] = bad  # network 1's closure is poisoned for one step (its gradient too)
    optimizer.step(closure)
    after = optimizer.state_dict()["state"][0]
    assert torch.equal(weight.detach()[1], before[1][1]) and not torch.equal(weight.detach()[0], before[1][0])
    for name, value in after.items():
        assert torch.equal(value[1], before[0][name][1]), name  # network 1 as it was
    desired[1, 0] = 0.05
    for _ in range(20):
        optimizer.step(closure)
    assert bool(optimizer.learning_rates[0].isfinite().all()) and bool(weight.isfinite().all())


# seeds -------------------------------------------------------------------------------------------
def test_seeds_up_to_2_to_the_64():
    """Keys are 64-bit words: s + b wraps modulo 2^64, as SplitMix64's arithmetic does."""
    weight = torch.nn.Parameter(torch.zeros(2, 2, dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=2, seed=2**63 - 1)
    optimizer.step(errors=torch.full((2, 2), 0.01, dtype=torch.float64))
    top = AdaptiveLR([torch.nn.Parameter(torch.zeros(2, 2))], num_networks=2, seed=[2**64 - 1, 0])
    top.step(errors=torch.full((2, 2), 0.01))
    with pytest.raises(ValueError, match=r"in \[0, 2\*\*64\)"):
        AdaptiveLR([weight], seed=2**64)


def test_state_dict_survives_torch_save_and_a_weights_only_load(tmp_path):
    weight = torch.nn.Parameter(torch.tensor([[0.3, -0.2], [0.1, 0.4]], dtype=torch.float64))
    optimizer = AdaptiveLR([weight], num_networks=2, seed=3)
    closure = toy_closure(weight, optimizer, torch.full((2, 2), 0.05, dtype=torch.float64))
    for _ in range(7):
        optimizer.step(closure)
    torch.save(optimizer.state_dict(), tmp_path / "adaptive.pt")
    twin = torch.nn.Parameter(weight.detach().clone())
    loaded = AdaptiveLR([twin], num_networks=2, seed=3)
    loaded.load_state_dict(torch.load(tmp_path / "adaptive.pt", weights_only=True))
    assert torch.equal(loaded.param_groups[0]["lr"], optimizer.param_groups[0]["lr"])
    twin_closure = toy_closure(twin, loaded, torch.full((2, 2), 0.05, dtype=torch.float64))
    for _ in range(20):
        optimizer.step(closure)
        loaded.step(twin_closure)
    assert torch.equal(twin.detach(), weight.detach()) and torch.equal(
        loaded.learning_rates[0], optimizer.learning_rates[0]
    )


# refused groups and state, whole steps --------------------------------------------------------
def two_groups():
    """One single-network group and one of three networks, each with a gradient to step on."""
    single = torch.nn.Parameter(torch.tensor([0.3, -0.2], dtype=torch.float64))
    batched = torch.nn.Parameter(torch.zeros(3, 2, dtype=torch.float64))
    optimizer = AdaptiveLR([single])
    optimizer.add_param_group({"params": [batched], "num_networks": 3, "seed": [4, 5, 6]})
    single.grad, batched.grad = torch.ones_like(single), torch.ones_like(batched)
    return optimizer, single, batched


def snapshot(optimizer, *parameters):
    return copy.deepcopy(optimizer.state_dict()), [p.detach().clone() for p in parameters]


def test_a_refused_param_group_is_not_added():
    optimizer, single, batched = two_groups()
    extra = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    for bad in ({"beta": 7.0}, {"num_networks": 0}, {"lr": -1.0}, {"seed": -3}):
        with pytest.raises(ValueError, match="Invalid"):
            optimizer.add_param_group({"params": [extra], **bad})
    assert len(optimizer.param_groups) == 2
    optimizer.step(errors=torch.full((3, 2), 0.01, dtype=torch.float64))  # later steps work
    assert all(torch.equal(p.grad, torch.ones_like(p)) for p in (single, batched))
    assert all(rate is not None for rate in optimizer.learning_rates)


@pytest.mark.parametrize("fault", ["errors of the wrong shape", "a setting edited to a bad value", "active"])
def test_a_step_that_is_refused_changes_no_group(fault):
    """A step checks every group before it changes any: a refused step leaves the weights, rates and rule
    state of all groups as they were, and the next good step goes on."""
    optimizer, single, batched = two_groups()
    good = torch.full((3, 2), 0.01, dtype=torch.float64)
    optimizer.step(errors=good)
    before = snapshot(optimizer, single, batched)
    errors, active = good, None
    if fault == "errors of the wrong shape":  # fine for the groups that have stepped, not for a new one of 3
        optimizer.add_param_group({"params": [torch.nn.Parameter(torch.zeros(3, 1))], "num_networks": 3})
        errors = torch.full((6,), 0.01, dtype=torch.float64)
    elif fault == "a setting edited to a bad value":
        optimizer.param_groups[1]["beta"] = 7.0
    else:
        active = torch.ones(3, dtype=torch.bool)  # fine for three networks, not for the single one
    with pytest.raises(ValueError):
        optimizer.step(active=active, errors=errors)
    after = snapshot(optimizer, single, batched)
    optimizer.param_groups[1]["beta"] = 0.0015
    assert all(torch.equal(a, b) for a, b in zip(before[1], after[1], strict=True))
    for state, again in zip(before[0]["state"].values(), after[0]["state"].values(), strict=True):
        assert all(torch.equal(state[key], again[key]) for key in state)
    optimizer.step(errors=good)
    assert not torch.equal(single.detach(), before[1][0]) and not torch.equal(batched.detach(), before[1][1])


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("eta", torch.zeros(2, dtype=torch.float64), r"'eta' of parameter 0 must be of the group's network shape"),
        ("eta", torch.tensor(-1.0, dtype=torch.float64), r"'eta' .* must be finite and >= 0"),
        ("eta", torch.tensor(math.nan, dtype=torch.float64), r"'eta' .* must be finite and >= 0"),
        ("eta", torch.tensor(True), r"'eta' .* must be a floating-point tensor"),
        ("errors", torch.zeros(2, 2, dtype=torch.float64), r"'errors' .* of shape \(\*\(\), K\)"),
        ("errors", torch.zeros(0, dtype=torch.float64), r"'errors' .* K >= 1"),
        ("run_down", torch.tensor(1.5), r"'run_down' .* integer counts >= 0"),
        ("step", torch.tensor(-1), r"'step' .* integer counts >= 0"),
        ("window_steps", torch.zeros(3, dtype=torch.int64), r"'window_steps' .* network shape"),
    ],
)
def test_a_bad_rule_state_is_refused_at_load(key, value, message):
    model, inputs, desired = linear_problem()
    optimizer = AdaptiveLR(model.parameters())
    run(optimizer, model, closure_for(model, optimizer, inputs, desired), 3)
    state_dict = copy.deepcopy(optimizer.state_dict())
    state_dict["state"][0][key] = value
    fresh = AdaptiveLR(model.parameters())
    with pytest.raises(ValueError, match=message):
        fresh.load_state_dict(state_dict)
    assert not fresh.state  # nothing was loaded


def test_a_loaded_state_with_float_counters_resumes():
    """torch casts every state tensor but "step" to the parameters' dtype: integral float counters load."""
    model, inputs, desired = linear_problem()
    optimizer = AdaptiveLR(model.parameters())
    run(optimizer, model, closure_for(model, optimizer, inputs, desired), 3)
    state_dict = copy.deepcopy(optimizer.state_dict())
    state_dict["state"][0]["step"] = state_dict["state"][0]["step"].double()
    loaded = AdaptiveLR(copy.deepcopy(model).parameters())
    loaded.load_state_dict(state_dict)
    assert all(loaded.state_dict()["state"][0][key].dtype == torch.int64 for key in ("step", "run_up"))
