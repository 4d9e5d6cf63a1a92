"""AmortizedIK: the shipped weights, the FK-only training, DLS refinement and the file checks."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from fingerik_torch import PRESETS, CoupledFinger
from fingerik_torch.solve.amortized import MODELS_DIR, AmortizedIK, sample_reachable, train_amortized

NAMES = sorted(PRESETS)


def reachable(name: str, count: int, seed: int = 7, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return sample_reachable(CoupledFinger(name), (count,), torch.Generator().manual_seed(seed), dtype=dtype)


def tip_error(finger: CoupledFinger, theta: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(finger(theta.to(targets.dtype)) - targets, dim=-1)


@pytest.mark.parametrize("name", NAMES)
def test_shipped_model_loads_and_lands_within_a_millimetre(name: str) -> None:
    model = AmortizedIK.load(name)
    finger = CoupledFinger(name)
    assert model.spec == PRESETS[name]
    assert (MODELS_DIR / f"amortized_{name}.pt").stat().st_size < 100_000
    targets = reachable(name, 4000)
    with torch.no_grad():
        theta = model(targets)
    error = tip_error(finger, theta, targets)
    assert float(error.max()) < 1e-3  # raw guess: the bar of the issue is "a few mm"
    assert float(error.median()) < 2e-4
    theta2 = theta[..., 1]
    assert bool((theta2 >= 0).all()) and bool((theta2 <= finger.theta2_singular).all())


@pytest.mark.parametrize("shape", [(), (7,), (3, 4), (2, 3, 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_any_batch_shape_and_dtype(shape: tuple[int, ...], dtype: torch.dtype) -> None:
    model = AmortizedIK.load("index")
    targets = reachable("index", math.prod(shape), dtype=dtype).reshape(*shape, 2)
    with torch.no_grad():
        theta = model(targets)
    assert theta.shape == (*shape, 2) and theta.dtype == dtype
    flat = model(targets.reshape(-1, 2)).detach()
    torch.testing.assert_close(theta.reshape(-1, 2), flat)


def test_bad_targets_give_finite_angles_or_a_clear_error() -> None:
    model = AmortizedIK.load("index")
    r_min, r_max = (float(r) for r in CoupledFinger("index").reach)
    targets = torch.tensor(
        [[math.nan, 0.0], [math.inf, 1.0], [0.0, 0.0], [2 * r_max, 0.0], [0.0, 0.5 * r_min]], dtype=torch.float64
    )
    with torch.no_grad():
        theta = model(targets)
    assert bool(theta.isfinite().all())
    assert theta[:2].abs().max() == 0  # non-finite targets: zeros
    tips = CoupledFinger("index")(theta[3:])  # outside the annulus: the nearest point on the ray
    nearest = torch.tensor([[r_max, 0.0], [0.0, r_min]], dtype=torch.float64)
    torch.testing.assert_close(tips, nearest, rtol=0, atol=1e-4)
    assert bool((theta[..., 0] >= -math.pi).all()) and bool((theta[..., 0] < math.pi).all())
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        model(torch.zeros(3, 3))
    with pytest.raises(TypeError, match="floating-point"):
        model(torch.zeros(3, 2, dtype=torch.int64))


def test_refinement_drives_the_error_down() -> None:
    pytest.importorskip("fingerik_torch.solve.dls")
    model = AmortizedIK.load("index")
    finger = CoupledFinger("index")
    targets = reachable("index", 2000, seed=11)
    with torch.no_grad():
        raw = tip_error(finger, model(targets), targets)
    errors = [raw]
    for steps in (1, 2, 3):
        result = model.solve(finger, targets, refine_steps=steps)
        errors.append(tip_error(finger, result.theta, targets))
        assert result.theta.shape == targets.shape
    maxima = [float(e.max()) for e in errors]
    medians = [float(e.median()) for e in errors]
    assert maxima[1] < 0.1 * maxima[0] and medians[1] < 0.1 * medians[0]
    assert maxima[3] <= maxima[2] + 1e-12 <= maxima[1] + 2e-12
    assert maxima[3] < 1e-8


def test_solve_rejects_another_finger() -> None:
    model = AmortizedIK.load("index")
    other = CoupledFinger(dataclasses.replace(PRESETS["index"], coupling=0.7))
    with pytest.raises(ValueError, match="trained for"):
        model.solve(other, torch.zeros(3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="CoupledFinger"):
        model.solve(object(), torch.zeros(3, 2, dtype=torch.float64))


def test_fk_only_training_reduces_the_loss_and_is_deterministic() -> None:
    runs = []
    for _ in range(2):
        model = AmortizedIK("little", hidden=(8,), seed=3)
        runs.append(train_amortized(model, steps=60, batch_size=256, learning_rate=2e-2, seed=5))
    assert runs[0] == runs[1]
    losses = torch.tensor(runs[0])
    assert float(losses[-10:].mean()) < 0.5 * float(losses[:5].mean())
    other = train_amortized(AmortizedIK("little", hidden=(8,), seed=3), steps=3, batch_size=256, seed=6)
    assert other[:3] != runs[0][:3]  # the seed matters


def test_save_load_round_trip(tmp_path) -> None:
    model = AmortizedIK("ring", hidden=(5, 4), seed=1)
    with torch.no_grad():
        model.net[-1].bias.fill_(0.3)  # away from the zero-initialized prior
    path = model.save(tmp_path / "ring.pt", training={"steps": 0})
    loaded = AmortizedIK.load(path)
    assert loaded.spec == model.spec and loaded.hidden == (5, 4) and loaded.training_info == {"steps": 0}
    targets = reachable("ring", 50)
    torch.testing.assert_close(loaded(targets), model(targets), rtol=0, atol=0)


def test_damaged_or_mismatched_files_raise_value_error(tmp_path) -> None:
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all" * 10)
    with pytest.raises(ValueError, match="not a readable"):
        AmortizedIK.load(garbage)

    good = AmortizedIK.load("index").save(tmp_path / "good.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError):
        AmortizedIK.load(truncated)

    payload = torch.load(good, weights_only=True)
    cases = {
        "format": {**payload, "format": "something-else"},
        "version": {**payload, "version": 99},
        "architecture": {**payload, "architecture": {**payload["architecture"], "hidden": [7, 7]}},
        "spec": {**payload, "spec": {**payload["spec"], "lengths": [0.05, -0.03, 0.025]}},
        "weights": {**payload, "state_dict": {key: value * math.nan for key, value in payload["state_dict"].items()}},
        "keys": {key: value for key, value in payload.items() if key != "state_dict"},
    }
    for label, broken in cases.items():
        path = tmp_path / f"{label}.pt"
        torch.save(broken, path)
        with pytest.raises(ValueError):
            AmortizedIK.load(path)

    with pytest.raises(FileNotFoundError):
        AmortizedIK.load(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="unknown finger"):
        AmortizedIK.load("thumb")
    with pytest.raises(ValueError, match="expected"):  # a spec named index but with other geometry
        AmortizedIK.load(dataclasses.replace(PRESETS["index"], lengths=(0.05, 0.03, 0.02)))
