"""The adaptive learning rate of Appendix 7.1 (eqs 27-33) as a ``torch.optim.Optimizer``.

The update itself is plain gradient descent, w <- w - eta * dJ/dw (eqs 23-25 with delta_ol =
-dJ/du_l, PAPER-NOTES.md); what the appendix adds is how eta starts (eq. 27) and how it moves
(eqs 28-33). As printed the rule can never fire (PAPER-NOTES.md), so this module implements two
readings that share every definition below and differ only in the sign convention of Delta_e:

``rule="documented"`` (default)
    eqs 30-33 use the magnitude |Delta_e|: the test is exp(-eta / |Delta_e|) < xi in both branches
    and alpha = sigma log10(1 + |Delta_e|) >= 0, so the increase branch (eq. 31) increases eta and
    the decrease branch (eq. 33) decreases it. In eq. 33 alpha is capped at ``max_decrease`` so that
    eta stays positive (uncapped, |Delta_e| >= 99 mm would give alpha >= 1 and a zero or negative
    rate). A step whose error vector reverses (e(r) . e(r-1) < 0, an overshoot) counts as raising the
    error whatever Delta_e says: S_e is blind to e -> -e, and without this a too large eta settles
    into a stable two-step oscillation across the valley (seen on the index trajectory: max |e| stuck
    near 2 mm for thousands of steps while the runs of eqs 30-33 alternate and eta drifts upwards).
``rule="literal"``
    eqs 30-33 exactly as printed with the signed Delta_e, no overshoot test, no cap. The increase
    branch runs only when Delta_e <= 0, where exp(-eta / Delta_e) >= 1 > xi (or alpha = 0 when
    Delta_e = 0); the decrease branch only when Delta_e >= 0, where exp(eta / Delta_e) >= 1 > xi.
    So eta stays eta(0): the literal reading is gradient descent with the fixed rate of eq. 27.

Definitions (per network; a "step" is one call of ``step`` in which the network is active):

- e_k are all the errors the closure returns for the network, divided by ``error_unit`` (default
  1e-3: millimetres inside the rule). S_e(r) = sum_k |e_k| (eq. 28) and Delta_e = S_e(r) - S_e(r-1)
  (eq. 29), from the errors at the current weights. S_e(0) = 0 (the previous errors start at zero),
  so the first Delta_e = S_e(1) > 0 always counts as an increase of the error.
- A step lowers the error when Delta_e <= 0 (documented: and no overshoot) and raises it when
  Delta_e >= 0 (documented: or an overshoot); Delta_e = 0 does both.
- "P times continuously": the last P steps since the last check all lowered the error (the increase
  branch, eqs 30-31) or all raised it (the decrease branch, eqs 32-33); the Delta_e of eqs 30-33 is
  that of the current step. If both hold (P exact zeros) the increase branch is taken.
- "Q times irregularly": Q steps since the last check without such a run, i.e. the error went up
  and down without a trend. This takes the decrease branch (eqs 32-33), with the Delta_e of the
  equations the total variation sum |Delta_e| over those Q steps: no sustained progress means the
  rate is too large for the valley (the literal reading then still never fires, as sum |Delta_e| >= 0).
- At a check one xi, uniform in (0, 1), is compared as above; whether or not the test passes, the
  runs and the window start again from zero. Between checks (Step 3) eta does not change.
- Order within a step: eta(0) is set on the network's first step (eq. 27), the rule moves eta from
  this step's Delta_e, and the weights move with the resulting eta. So ``learning_rates`` after a
  step is the rate that step used.

Units: eta(0) = -max_k |e_k(0)| log10(beta) (eq. 27) takes e in metres, because eta multiplies
gradients of J in m^2 (eqs 23-25): for e(0) of about 5 cm it gives eta(0) of about 0.14, while a
millimetre eta(0) of about 140 would diverge. Delta_e, S_e and alpha use ``error_unit``: in metres a
typical Delta_e is 1e-5..1e-3 and alpha about 1e-5 (no visible adaptation). The ratio eta / |Delta_e|
of the test thus mixes eta (m^-2 gradient units) with Delta_e in ``error_unit``; it is a
dimensionless heuristic of the paper's simulated-annealing flavour, and ``error_unit`` sets its scale.

Random numbers: xi for network b at its n-th step is a counter-based uniform draw
``counter_uniform(seed_b, n)`` (SplitMix64), not a draw from a shared ``torch.Generator``: network b's
stream then depends on its own seed and step count only, so B networks stepped side by side (with
masks) see exactly the xi that B separate optimizers with seeds s_b see, with no Python loop over
networks, and the whole stream state is the per-network step count, saved in ``state_dict``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor

__all__ = ["AdaptiveLR", "RateState", "adaptive_rate_update", "counter_uniform"]

RULES = ("documented", "literal")
_COUNTERS = ("run_down", "run_up", "window_steps")
_STATE_KEYS = ("step", "eta", "errors", "window_change", *_COUNTERS)
_MASK64 = (1 << 64) - 1


def _signed64(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


_GAMMA = _signed64(0x9E3779B97F4A7C15)  # SplitMix64 constants
_MIX1 = _signed64(0xBF58476D1CE4E5B9)
_MIX2 = _signed64(0x94D049BB133111EB)


def _shift_right(x: Tensor, bits: int) -> Tensor:
    """Logical right shift of int64 bit patterns (torch's >> is arithmetic)."""
    return (x >> bits) & ((1 << (64 - bits)) - 1)


def _mix64(z: Tensor) -> Tensor:
    z = (z ^ _shift_right(z, 30)) * _MIX1  # int64 products wrap modulo 2^64
    z = (z ^ _shift_right(z, 27)) * _MIX2
    return z ^ _shift_right(z, 31)


def counter_uniform(key: Tensor, counter: Tensor) -> Tensor:
    """float64 uniform in (0, 1): SplitMix64 of (key, counter), elementwise on int64 tensors.

    Output n of stream ``key`` is mix(mix(key) + (n + 1) * gamma), its top 53 bits mapped to
    (k + 0.5) / 2^53. The same (key, counter) gives the same number on every device.
    """
    z = _mix64(_mix64(key) + (counter + 1) * _GAMMA)
    return (_shift_right(z, 11).to(torch.float64) + 0.5) * 2.0**-53


class RateState(NamedTuple):
    """The per-network state of the rule; every field but ``errors`` has the network shape ``(...)``.

    eta: learning rate. errors ``(..., K)``: the previous step's errors in error units (zeros before
    the first step, so S_e(0) = 0). run_down / run_up: consecutive steps since the last check that
    lowered / raised the error. window_steps: steps since the last check. window_change: the sum of
    |Delta_e| since the last check.
    """

    eta: Tensor
    errors: Tensor
    run_down: Tensor
    run_up: Tensor
    window_steps: Tensor
    window_change: Tensor


def adaptive_rate_update(
    state: RateState,
    errors: Tensor,
    xi: Tensor,
    sigma: float = 0.5,
    P: int = 3,
    Q: int = 5,
    rule: str = "documented",
    max_decrease: float = 0.5,
) -> RateState:
    """One step of eqs 28-33 (module docstring), elementwise over networks; pure, no side effects.

    Args:
        state: the state before this step.
        errors: ``(..., K)`` this step's errors e_k in error units, all rows of a network flattened.
        xi: ``(...)`` uniform numbers in (0, 1), used where a check happens.
        sigma, P, Q, rule, max_decrease: as in ``AdaptiveLR``.

    Returns:
        The state after this step (eta for this step's update, this step's errors, counters).
    """
    delta = errors.abs().sum(-1) - state.errors.abs().sum(-1)  # eqs 28-29
    if rule == "documented":
        overshoot = (errors * state.errors).sum(-1) < 0  # the error vector reversed: a step too far
        down, up = (delta <= 0) & ~overshoot, (delta >= 0) | overshoot
    else:
        down, up = delta <= 0, delta >= 0
    run_down = torch.where(down, state.run_down + 1, 0)
    run_up = torch.where(up, state.run_up + 1, 0)
    window_steps = state.window_steps + 1
    window_change = state.window_change + delta.abs()
    increase = run_down >= P  # "Delta_e <= 0 occurs P times continuously": eqs 30-31
    decrease_run = (run_up >= P) & ~increase  # "Delta_e >= 0 occurs P times continuously": eqs 32-33
    irregular = (window_steps >= Q) & ~increase & ~decrease_run  # "Q times irregularly": eqs 32-33
    check = increase | decrease_run | irregular
    if rule == "documented":
        change = torch.where(irregular, window_change, delta.abs())  # |Delta_e| of eqs 30-33
        passed = torch.exp(-state.eta / change) < xi  # eqs 30 and 32 with |Delta_e|
        alpha = sigma * torch.log10(1.0 + change)
        factor = torch.where(increase, 1.0 + alpha, 1.0 - alpha.clamp(max=max_decrease))  # eqs 31, 33
    elif rule == "literal":
        change = torch.where(irregular, window_change, delta)  # Delta_e of eqs 30-33, signed
        passed = torch.where(increase, torch.exp(-state.eta / change), torch.exp(state.eta / change)) < xi  # eqs 30, 32
        alpha = sigma * torch.log10(1.0 + change)  # NaN for Delta_e <= -1 unit, never selected
        factor = torch.where(increase, 1.0 + alpha, 1.0 - alpha)  # eqs 31, 33
    else:
        raise ValueError(f"Invalid rule: {rule!r}, expected one of {RULES}")
    zero = torch.zeros_like(state.window_change)
    return RateState(
        eta=torch.where(check & passed, state.eta * factor, state.eta),
        errors=errors,
        run_down=torch.where(check, 0, run_down),
        run_up=torch.where(check, 0, run_up),
        window_steps=torch.where(check, 0, window_steps),
        window_change=torch.where(check, zero, window_change),
    )


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_seed(seed: object) -> None:
    seeds = seed if isinstance(seed, Sequence) else [seed]
    if not seeds or not all(_is_int(s) and 0 <= s < 1 << 63 for s in seeds):
        raise ValueError(f"Invalid seed value: {seed!r}, expected an int or a sequence of ints in [0, 2**63)")


class AdaptiveLR(torch.optim.Optimizer):
    """Gradient descent with the adaptive learning rate of Appendix 7.1 (module docstring).

    Args:
        params: parameters or parameter groups, as for any ``torch.optim.Optimizer``.
        beta: eq. 27, 0 < beta < 1 (Sec. 4: 0.0015).
        sigma: alpha = sigma log10(1 + |Delta_e|), sigma > 0 (Sec. 4: 0.5).
        P: length of a continuous run, int >= 1 (Sec. 4: 3).
        Q: steps of an irregular window, int >= 1 (Sec. 4: 5).
        rule: ``"documented"`` or ``"literal"`` (module docstring).
        error_unit: metres per unit of S_e and Delta_e inside the rule (1e-3: millimetres).
        max_decrease: cap of alpha in eq. 33, 0 < max_decrease < 1 (documented rule only).
        lr: initial rate; None computes it by eq. 27 from the first errors.
        num_networks: None when the group's parameters form one network; B when each parameter
            holds B networks along its first dim (as a batched ``PaperMLP``): each network then has
            its own rate, counters and xi stream.
        seed: the xi stream's key; with B networks an int s (keys s, s+1, ..., s+B-1) or B ints.

    ``step(closure, active=None)``: the closure zeroes the gradients, calls backward on the loss
    and returns ``(loss, errors)``, ``errors`` the fingertip errors (e1, e2) in metres at the current
    weights: ``(..., 2)`` for one network, ``(B, ..., 2)`` with B networks (S_e and max |e_k| are taken
    per network over all its rows). ``active`` (bool ``(B,)``) leaves the other networks untouched:
    no weight update, no change of their rate, counters or stream.

    Example:
        >>> model = torch.nn.Linear(2, 2, dtype=torch.float64)
        >>> optimizer = AdaptiveLR(model.parameters(), seed=0)
        >>> def closure():
        ...     optimizer.zero_grad()
        ...     errors = torch.tensor([0.01, -0.02], dtype=torch.float64) - model(torch.ones(2, dtype=torch.float64))
        ...     loss = 0.5 * errors.square().sum()
        ...     loss.backward()
        ...     return loss, errors
        >>> loss = optimizer.step(closure)
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        beta: float = 0.0015,
        sigma: float = 0.5,
        P: int = 3,
        Q: int = 5,
        rule: str = "documented",
        error_unit: float = 1e-3,
        max_decrease: float = 0.5,
        lr: float | None = None,
        num_networks: int | None = None,
        seed: int | Sequence[int] = 0,
    ) -> None:
        defaults = dict(
            beta=beta,
            sigma=sigma,
            P=P,
            Q=Q,
            rule=rule,
            error_unit=error_unit,
            max_decrease=max_decrease,
            lr=lr,
            num_networks=num_networks,
            seed=seed,
        )
        self._check_group(defaults)
        super().__init__(params, defaults)

    @staticmethod
    def _check_group(group: dict[str, Any]) -> None:
        finite = lambda name: isinstance(group[name], (int, float)) and math.isfinite(group[name])  # noqa: E731
        if not (finite("beta") and 0.0 < group["beta"] < 1.0):
            raise ValueError(f"Invalid beta value: {group['beta']!r}, expected 0 < beta < 1")
        if not (finite("sigma") and group["sigma"] > 0.0):
            raise ValueError(f"Invalid sigma value: {group['sigma']!r}, expected sigma > 0")
        for name in ("P", "Q"):
            if not (_is_int(group[name]) and group[name] >= 1):
                raise ValueError(f"Invalid {name} value: {group[name]!r}, expected an int >= 1")
        if group["rule"] not in RULES:
            raise ValueError(f"Invalid rule value: {group['rule']!r}, expected one of {RULES}")
        if not (finite("error_unit") and group["error_unit"] > 0.0):
            raise ValueError(f"Invalid error_unit value: {group['error_unit']!r}, expected metres > 0")
        if not (finite("max_decrease") and 0.0 < group["max_decrease"] < 1.0):
            raise ValueError(f"Invalid max_decrease value: {group['max_decrease']!r}, expected 0 < max_decrease < 1")
        if group["lr"] is not None and not (finite("lr") and group["lr"] > 0.0):
            raise ValueError(f"Invalid learning rate: {group['lr']!r}, expected None (eq. 27) or lr > 0")
        networks = group["num_networks"]
        if networks is not None and not (_is_int(networks) and networks >= 1):
            raise ValueError(f"Invalid num_networks value: {networks!r}, expected None or an int >= 1")
        _check_seed(group["seed"])
        if isinstance(group["seed"], Sequence) and len(group["seed"]) != (networks or 1):
            raise ValueError(f"Invalid seed value: {group['seed']!r}, expected {networks or 1} seeds, one per network")

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        super().add_param_group(param_group)
        self._check_group(self.param_groups[-1])

    # state ------------------------------------------------------------------------------------
    def _state(self, group: dict[str, Any]) -> dict[str, Tensor]:
        """The group's rule state, kept under its first parameter (as LBFGS does)."""
        return self.state[group["params"][0]]

    def _init_state(self, group: dict[str, Any], errors: Tensor) -> dict[str, Tensor]:
        first = group["params"][0]
        shape = () if group["num_networks"] is None else (group["num_networks"],)
        for p in group["params"]:
            if shape and (p.dim() == 0 or p.shape[0] != shape[0]):
                raise ValueError(
                    f"with num_networks={shape[0]} every parameter needs a leading dim {shape[0]}, got {tuple(p.shape)}"
                )
        if shape and (errors.dim() < 2 or errors.shape[0] != shape[0]):
            raise ValueError(
                f"with num_networks={shape[0]} errors must have shape ({shape[0]}, ..., 2), got {tuple(errors.shape)}"
            )
        floats = {"dtype": first.dtype, "device": first.device}
        state = self._state(group)
        state["step"] = torch.zeros(shape, dtype=torch.int64, device=first.device)  # per network; the xi counter
        state["eta"] = torch.zeros(shape, **floats)
        state["errors"] = torch.zeros(*shape, errors[0].numel() if shape else errors.numel(), **floats)  # S_e(0) = 0
        state["window_change"] = torch.zeros(shape, **floats)
        for name in _COUNTERS:
            state[name] = torch.zeros(shape, dtype=torch.int64, device=first.device)
        return state

    @staticmethod
    def _keys(group: dict[str, Any], shape: torch.Size, device: torch.device) -> Tensor:
        """The xi stream keys ``(B?)``: the group's seeds (an int s gives s, s+1, ..., s+B-1)."""
        seed = group["seed"]
        seeds = list(seed) if isinstance(seed, Sequence) else [seed + b for b in range(shape.numel())]
        return torch.tensor(seeds, dtype=torch.int64, device=device).reshape(shape)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """As torch's, after checking the loaded hyper-parameters and rule state (``ValueError`` naming
        what is wrong), then restores the int64 counters that torch casts to the parameters' dtype."""
        for group in state_dict["param_groups"]:
            missing = sorted(set(self.defaults) - set(group))
            if missing:
                raise ValueError(f"AdaptiveLR state_dict: a param group lacks {missing}")
            self._check_group(group)
        for index, state in state_dict["state"].items():
            wrong = sorted(key for key in _STATE_KEYS if not isinstance(state.get(key), Tensor))
            if state and (wrong or set(state) != set(_STATE_KEYS)):
                raise ValueError(
                    f"AdaptiveLR state_dict: the state of parameter {index} must be empty or hold the tensors "
                    f"{_STATE_KEYS}; got keys {sorted(state)}, not tensors or missing: {wrong}"
                )
        super().load_state_dict(state_dict)
        for state in self.state.values():
            for name in _COUNTERS:
                if name in state:
                    state[name] = state[name].to(torch.int64)

    @property
    def learning_rates(self) -> list[Tensor | None]:
        """Per group, the current rate ``()`` or ``(B,)`` (the one the last step used); None before a step."""
        return [self._state(g)["eta"].clone() if "eta" in self._state(g) else None for g in self.param_groups]

    # step -------------------------------------------------------------------------------------
    @torch.no_grad()
    def step(  # type: ignore[override]
        self, closure: Callable[[], tuple[Tensor, Tensor]], active: Tensor | None = None
    ) -> Tensor:
        """One gradient step with the adaptive rate; returns the closure's loss (class docstring)."""
        if closure is None:
            raise RuntimeError("AdaptiveLR.step needs a closure returning (loss, errors)")
        with torch.enable_grad():
            result = closure()
        if not (isinstance(result, tuple) and len(result) == 2 and isinstance(result[1], Tensor)):
            raise TypeError("the closure must return (loss, errors), errors a tensor (..., 2) of fingertip errors")
        loss, errors = result
        if errors.dim() == 0 or errors.shape[-1] != 2:
            raise ValueError(f"errors must have shape (..., 2) = (e1, e2) in metres, got {tuple(errors.shape)}")
        for group in self.param_groups:
            self._step_group(group, errors.detach(), active)
        return loss

    def _step_group(self, group: dict[str, Any], errors: Tensor, active: Tensor | None) -> None:
        state = self._state(group) if "step" in self._state(group) else self._init_state(group, errors)
        shape = state["eta"].shape
        flat = errors.to(state["eta"].dtype).reshape(*shape, -1)  # (B?, K): all e_k of each network
        if flat.shape != state["errors"].shape:
            raise ValueError(
                f"errors must keep the shape of the first step, {tuple(shape)} networks x "
                f"{state['errors'].shape[-1]} values, got {tuple(errors.shape)}"
            )
        mask = torch.ones(shape, dtype=torch.bool, device=state["eta"].device) if active is None else active
        if mask.shape != shape or mask.dtype != torch.bool:
            raise ValueError(
                f"active must be a bool tensor of shape {tuple(shape)}, got {mask.dtype} {tuple(mask.shape)}"
            )
        first = mask & (state["step"] == 0)
        eta0 = flat.abs().amax(-1) * -math.log10(group["beta"]) if group["lr"] is None else group["lr"]  # eq. 27
        eta = torch.where(first, eta0, state["eta"])
        old = RateState(eta, *(state[name] for name in RateState._fields[1:]))
        xi = counter_uniform(self._keys(group, shape, eta.device), state["step"]).to(eta.dtype)
        new = adaptive_rate_update(
            old,
            flat / group["error_unit"],  # e_k in error units
            xi,
            group["sigma"],
            group["P"],
            group["Q"],
            group["rule"],
            group["max_decrease"],
        )
        for name, before, after in zip(RateState._fields, old, new, strict=True):
            state[name] = torch.where(mask.reshape(tuple(shape) + (1,) * (after.dim() - len(shape))), after, before)
        state["step"] = state["step"] + mask.to(torch.int64)
        for p in group["params"]:
            if p.grad is None:
                continue
            lead = (-1,) + (1,) * (p.dim() - 1) if shape else ()
            keep = mask.reshape(lead)
            p.copy_(torch.where(keep, p - state["eta"].reshape(lead) * p.grad, p))  # eqs 23-25: w - eta dJ/dw
