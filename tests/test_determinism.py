"""Same seed, same bits: solve_online, train_amortized and the benchmark's targets, in float64 on the CPU;
and every solver still runs under ``torch.use_deterministic_algorithms(True)``."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fingerik_torch import INDEX, CoupledFinger, PlanarHand, solve_dls, solve_exact
from fingerik_torch.learn.gradients import paper_gradients
from fingerik_torch.learn.mlp import PaperMLP
from fingerik_torch.learn.online import solve_online
from fingerik_torch.learn.trajectory import paper_trajectory
from fingerik_torch.solve.amortized import AmortizedIK, sample_reachable, train_amortized

TESTS = Path(__file__).resolve().parent
BENCHMARK_TARGETS = 1000
DETERMINISTIC_AT_IMPORT = torch.are_deterministic_algorithms_enabled()


def _digest(*tensors: torch.Tensor) -> str:
    """sha256 of the exact bytes (and dtypes and shapes) of the tensors."""
    hasher = hashlib.sha256()
    for tensor in tensors:
        tensor = tensor.detach().cpu().contiguous().reshape(-1)
        hasher.update(f"{tensor.dtype}{tuple(tensor.shape)}".encode())
        hasher.update(tensor.view(torch.uint8).numpy().tobytes())
    return hasher.hexdigest()


def online_digest() -> str:
    """solve_online on 3 targets of the paper's index trajectory, seed 3, with the traces."""
    targets = paper_trajectory("index", num=3)
    result = solve_online(CoupledFinger(INDEX), targets, seed=3, max_iterations=150)
    return _digest(*result.to_dict().values())


def amortized_digest() -> str:
    """A few steps of train_amortized from seed 5: the losses and the trained weights."""
    model = AmortizedIK(INDEX, hidden=(8, 8), seed=5)
    losses = train_amortized(model, steps=4, batch_size=64, seed=5)
    return _digest(torch.tensor(losses, dtype=torch.float64), *model.state_dict().values())


def benchmark_targets_digest() -> str:
    """The targets of scripts/benchmark.py (``run_benchmark``): the first N of one seeded area-uniform sample."""
    generator = torch.Generator().manual_seed(0)  # --seed 0, the default
    return _digest(sample_reachable(CoupledFinger("index"), (BENCHMARK_TARGETS,), generator))


DIGESTS = {
    "solve_online": online_digest,
    "train_amortized": amortized_digest,
    "benchmark_targets": benchmark_targets_digest,
}


def fingerprints() -> dict[str, str]:
    return {name: digest() for name, digest in DIGESTS.items()}


@pytest.fixture(scope="module")
def first_run() -> dict[str, str]:
    return fingerprints()


@pytest.mark.parametrize("name", sorted(DIGESTS))
def test_same_seed_same_bits_in_one_process(name, first_run):
    """A second run, after the global RNG has moved on, gives the same bits: no hidden global state."""
    torch.manual_seed(12345)
    torch.rand(17)
    assert DIGESTS[name]() == first_run[name]


@pytest.mark.slow
def test_same_seed_same_bits_in_a_fresh_process(first_run):
    """A fresh interpreter (another hash seed, another global torch seed) gives the same bits."""
    code = (
        f"import sys, json, torch; sys.path.insert(0, {str(TESTS)!r}); torch.manual_seed(999);"
        "from test_determinism import fingerprints; print(json.dumps(fingerprints()))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert json.loads(output.stdout.strip().splitlines()[-1]) == first_run


def test_different_seeds_differ():
    """The digests see the seed (so the tests above can fail)."""
    assert _digest(sample_reachable(CoupledFinger("index"), (10,), torch.Generator().manual_seed(1))) != _digest(
        sample_reachable(CoupledFinger("index"), (10,), torch.Generator().manual_seed(2))
    )


# deterministic algorithms -----------------------------------------------------------------------
@pytest.fixture
def deterministic():
    """``torch.use_deterministic_algorithms(True)`` for one test, then the previous setting back."""
    previous = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(previous, warn_only=warn_only)


DEVICES = [
    "cpu",
    pytest.param(
        "cuda",
        marks=(pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")),
    ),
]


def _run_everything(device: str) -> dict[str, torch.Tensor]:
    finger, hand = CoupledFinger(INDEX).to(device), PlanarHand().to(device)
    generator = torch.Generator().manual_seed(8)
    targets = sample_reachable(finger, (64,), generator).to(device)
    theta = torch.rand(64, 2, generator=generator, dtype=torch.float64).to(device)
    hand_targets = hand(torch.rand(16, 4, 2, generator=generator, dtype=torch.float64).to(device))
    learnable = CoupledFinger(INDEX, learnable=True).to(device)
    grad_targets = targets[:8].clone().requires_grad_(True)
    implicit = solve_exact(learnable, grad_targets).theta.sum()  # the implicit-gradient path
    implicit.backward()
    online = solve_online(finger, paper_trajectory("index", num=2).to(device), seed=0, max_iterations=100)
    amortized = AmortizedIK.load("index", map_location=device)
    net = PaperMLP(generator=torch.Generator().manual_seed(1), device=device)
    return {
        "fk": finger(theta),
        "jacobian": finger.jacobian(theta),
        "exact": solve_exact(finger, targets).theta,
        "exact_hand": solve_exact(hand, hand_targets).theta,
        "dls": solve_dls(finger, targets).theta,
        "implicit_grad": grad_targets.grad,
        "online": online.theta,
        "amortized": amortized.solve(finger, targets).theta,
        "paper_gradients": torch.cat([g.flatten() for g in paper_gradients(net, finger, targets).values()]),
    }


@pytest.mark.parametrize("device", DEVICES)
def test_deterministic_algorithms_do_not_break_anything(device, deterministic):
    outputs = _run_everything(device)
    assert torch.are_deterministic_algorithms_enabled()
    for name, value in outputs.items():
        assert value.device.type == device and bool(value.isfinite().all()), name


def test_deterministic_algorithms_change_no_cpu_result(deterministic):
    deterministic_outputs = _run_everything("cpu")
    torch.use_deterministic_algorithms(False)
    for name, value in _run_everything("cpu").items():
        assert torch.equal(value, deterministic_outputs[name]), name


def test_setting_is_restored_afterwards():
    """Runs after the tests above (file order): the fixture put the setting back each time."""
    assert torch.are_deterministic_algorithms_enabled() == DETERMINISTIC_AT_IMPORT
