"""The adaptive learning rate of Appendix 7.1 (eqs 27-33) as pure tensor kernels, elementwise over networks.

The update itself is plain gradient descent, w <- w - eta * dJ/dw: eqs 23-25 add eta delta act, and
delta_ol of eq. 20 is -dJ/du_l (its a-d terms are the fingertip Jacobian, eqs 16-19). What the
appendix adds is how eta starts (eq. 27) and how it moves (eqs 28-33). As printed the rule can never
fire (see ``rule="literal"``), so two readings are implemented; they share every definition below and
differ only in the sign convention of Delta_e:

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

Definitions (per network; a "step" is one step in which the network takes part):

- e_k are all the K errors handed over for the network (any K >= 1; the paper's K = 2 are the
  fingertip errors e1, e2 of eqs 13-14), divided by ``error_unit`` (default 1e-3: millimetres inside
  the rule). S_e(r) = sum_k |e_k| (eq. 28) and Delta_e = S_e(r) - S_e(r-1) (eq. 29), from the errors
  at the current weights. S_e(0) = 0 (the previous errors start at zero), so the first
  Delta_e = S_e(1) > 0 always counts as an increase of the error.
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
  this step's Delta_e, and the weights move with the resulting eta. So the rate after a step is the
  rate that step used.

Where the rule cannot start or would be poisoned (``rate_step``): eq. 27 gives eta(0) = 0 when the
first errors are all zero, and the rule is multiplicative, so eta would stay 0 for good; instead
eta(0) is deferred: a network whose rate is not set yet sits out every step with all-zero errors
(its gradient of J is zero too, so nothing is lost) and starts at its first nonzero error. A step
with a non-finite error (NaN or inf) is skipped for that network: no weight update, and its rate,
counters and xi stream stay as they were, so one bad evaluation does not make eta NaN for good.

Units: eta(0) = -max_k |e_k(0)| log10(beta) (eq. 27) takes e in metres, because eta multiplies
gradients of J in m^2 (eqs 23-25): for e(0) of about 5 cm it gives eta(0) of about 0.14, while a
millimetre eta(0) of about 140 would diverge. Delta_e, S_e and alpha use ``error_unit``: in metres a
typical Delta_e is 1e-5..1e-3 and alpha about 1e-5 (no visible adaptation). The ratio eta / |Delta_e|
of the test thus mixes eta (m^-2 gradient units) with Delta_e in ``error_unit``; it is a
dimensionless heuristic of the paper's simulated-annealing flavour, and ``error_unit`` sets its scale.

Random numbers: xi for network b at its n-th step is a counter-based uniform draw
``counter_uniform(key_b, n)`` (SplitMix64), not a draw from a shared ``torch.Generator``: network b's
stream then depends on its own key and step count only, so B networks stepped side by side (with
masks) see exactly the xi that B separate optimizers with keys k_b see, with no Python loop over
networks, and the whole stream state is the per-network step count. Keys are seeds in [0, 2^64)
(SplitMix64 works on unsigned 64-bit words), held as int64 bit patterns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, TypeGuard

import torch
from torch import Tensor

__all__ = [
    "RULES",
    "SEED_LIMIT",
    "RateSettings",
    "RateState",
    "XiBlocks",
    "adaptive_rate_update",
    "counter_uniform",
    "rate_step",
    "seed_keys",
]

RULES = ("documented", "literal")
SEED_LIMIT = 1 << 64  # seeds and xi keys are unsigned 64-bit words: 0 <= seed < 2**64


def _signed64(value: int) -> int:
    value %= SEED_LIMIT
    return value - SEED_LIMIT if value >= 1 << 63 else value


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


def _is_int(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def seed_keys(seed: object, count: int | None, device: torch.device | str | None = None) -> Tensor:
    """The xi keys of ``count`` networks (None: one network, a 0-d result) as int64 bit patterns.

    ``seed`` is an int s (keys s, s+1, ..., modulo 2^64) or one int per network, each in [0, 2^64).

    Raises:
        ValueError: a seed outside [0, 2^64), not an int, or the wrong number of seeds.
    """
    given = list(seed) if isinstance(seed, Sequence) and not isinstance(seed, str) else [seed]
    seeds = [s for s in given if _is_int(s) and 0 <= s < SEED_LIMIT]
    if not seeds or len(seeds) != len(given):
        raise ValueError(f"Invalid seed value: {seed!r}, expected an int or a sequence of ints in [0, 2**64)")
    wanted = count or 1
    if isinstance(seed, Sequence) and len(seeds) != wanted:
        raise ValueError(f"Invalid seed value: {seed!r}, expected {wanted} seeds, one per network")
    keys = seeds if len(seeds) == wanted else [seeds[0] + b for b in range(wanted)]
    keys_tensor = torch.tensor([_signed64(k) for k in keys], dtype=torch.int64, device=device)
    return keys_tensor.reshape(() if count is None else (count,))


class XiBlocks:
    """``counter_uniform(keys, counters)`` for a caller whose counters grow by at most one per call.

    Every ``size`` calls it draws the next ``size`` numbers of every stream at once and then reads
    them from that block, so that a hot loop pays a gather instead of the SplitMix64 rounds per call.
    """

    def __init__(self, keys: Tensor, size: int = 64) -> None:
        self.keys, self.size, self.calls = keys, size, 0
        self.offsets = torch.arange(size, dtype=torch.int64, device=keys.device)
        self.rows = torch.arange(keys.numel(), dtype=torch.int64, device=keys.device).reshape(keys.shape) * size
        self.block = self.shift = keys

    def __call__(self, counters: Tensor) -> Tensor:
        if self.calls % self.size == 0:
            self.block = counter_uniform(self.keys.unsqueeze(-1), counters.unsqueeze(-1) + self.offsets)  # (B, size)
            self.shift = self.rows - counters  # counter n of stream b sits at b * size + n - n_b(now)
        self.calls += 1
        return torch.take(self.block, counters + self.shift)


@dataclass(frozen=True)
class RateSettings:
    """The rule's settings (Sec. 4 values as defaults); each is checked (``ValueError`` naming it).

    beta: eq. 27, 0 < beta < 1. sigma: alpha = sigma log10(1 + |Delta_e|), sigma > 0. P: length of a
    continuous run, int >= 1. Q: steps of an irregular window, int >= 1. rule: ``"documented"`` or
    ``"literal"`` (module docstring). error_unit: metres per unit of S_e and Delta_e (1e-3: mm).
    max_decrease: cap of alpha in eq. 33, 0 < max_decrease < 1 (documented rule only).
    """

    beta: float = 0.0015
    sigma: float = 0.5
    P: int = 3
    Q: int = 5
    rule: str = "documented"
    error_unit: float = 1e-3
    max_decrease: float = 0.5

    def __post_init__(self) -> None:
        finite = lambda name: isinstance(getattr(self, name), (int, float)) and math.isfinite(getattr(self, name))  # noqa: E731
        if not (finite("beta") and 0.0 < self.beta < 1.0):
            raise ValueError(f"Invalid beta value: {self.beta!r}, expected 0 < beta < 1")
        if not (finite("sigma") and self.sigma > 0.0):
            raise ValueError(f"Invalid sigma value: {self.sigma!r}, expected sigma > 0")
        for name in ("P", "Q"):
            if not (_is_int(getattr(self, name)) and getattr(self, name) >= 1):
                raise ValueError(f"Invalid {name} value: {getattr(self, name)!r}, expected an int >= 1")
        if self.rule not in RULES:
            raise ValueError(f"Invalid rule value: {self.rule!r}, expected one of {RULES}")
        if not (finite("error_unit") and self.error_unit > 0.0):
            raise ValueError(f"Invalid error_unit value: {self.error_unit!r}, expected metres > 0")
        if not (finite("max_decrease") and 0.0 < self.max_decrease < 1.0):
            raise ValueError(f"Invalid max_decrease value: {self.max_decrease!r}, expected 0 < max_decrease < 1")

    @property
    def eta0_per_metre(self) -> float:
        """-log10(beta): eq. 27 gives eta(0) = max_k |e_k(0)| times this, e in metres."""
        return -math.log10(self.beta)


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

    @classmethod
    def zeros(cls, shape: tuple[int, ...], components: int, like: Tensor) -> RateState:
        """The state before a network's first step: eta 0 (not set yet), zero errors and counters."""
        counter = torch.zeros(shape, dtype=torch.int64, device=like.device)
        floats = torch.zeros(shape, dtype=like.dtype, device=like.device)
        errors = torch.zeros(*shape, components, dtype=like.dtype, device=like.device)
        return cls(floats, errors, counter, counter.clone(), counter.clone(), floats.clone())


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
        state: the state before this step, with the rate eta this step starts from.
        errors: ``(..., K)`` this step's errors e_k in error units, all rows of a network flattened.
        xi: ``(...)`` uniform numbers in (0, 1), used where a check happens.
        sigma, P, Q, rule, max_decrease: as in ``RateSettings``.

    Returns:
        The state after this step (eta for this step's update, this step's errors, counters).
    """
    if rule not in RULES:
        raise ValueError(f"Invalid rule: {rule!r}, expected one of {RULES}")
    documented = rule == "documented"
    total, previous = errors.abs().sum(-1), state.errors.abs().sum(-1)  # S_e(r), S_e(r-1): eq. 28
    delta = total - previous  # eq. 29
    size = delta.abs()
    rises, falls = total > previous, total < previous  # Delta_e > 0, Delta_e < 0 (exact: a - b > 0 iff a > b)
    if documented:
        overshoot = (errors * state.errors).sum(-1) < 0  # the error vector reversed: a step too far
        rises, falls = rises | overshoot, falls & ~overshoot
    run_down = (state.run_down + 1).masked_fill_(rises, 0)  # runs of steps that lowered / raised the error
    run_up = (state.run_up + 1).masked_fill_(falls, 0)
    window_steps = state.window_steps + 1
    window_change = state.window_change + size
    increase = run_down >= P  # "Delta_e <= 0 occurs P times continuously": eqs 30-31
    trend = increase | (run_up >= P)  # or "Delta_e >= 0 occurs P times continuously": eqs 32-33
    check = trend | (window_steps >= Q)  # or "Q times irregularly": eqs 32-33 with the total variation
    change = torch.where(trend, size if documented else delta, window_change)  # the Delta_e of eqs 30-33
    ratio = state.eta / change
    alpha = sigma * torch.log10(1.0 + change)  # literal: NaN for Delta_e <= -1 unit, never selected
    if documented:
        passed = torch.exp(-ratio) < xi  # eqs 30 and 32 with |Delta_e|
        factor = torch.where(increase, 1.0 + alpha, torch.rsub(alpha.clamp(max=max_decrease), 1.0))  # eqs 31, 33
    else:
        passed = torch.exp(torch.where(increase, -ratio, ratio)) < xi  # eqs 30, 32
        factor = torch.where(increase, 1.0 + alpha, torch.rsub(alpha, 1.0))  # eqs 31, 33: 1 + alpha, 1 - alpha
    return RateState(  # a check starts the runs and the window again
        eta=torch.where(check & passed, state.eta * factor, state.eta),
        errors=errors,
        run_down=run_down.masked_fill_(check, 0),
        run_up=run_up.masked_fill_(check, 0),
        window_steps=window_steps.masked_fill_(check, 0),
        window_change=window_change.masked_fill_(check, 0.0),
    )


def rate_step(
    state: RateState, steps: Tensor, errors: Tensor, xi: Tensor, settings: RateSettings, active: Tensor | None = None
) -> tuple[RateState, Tensor, Tensor]:
    """One step of the rule for the networks in ``active``, with eta(0) and the guards of the module docstring.

    Args:
        state: the rule state; ``state.eta`` 0 means the network's rate is not set: eq. 27 sets it
            from this step's errors.
        steps: ``(...)`` int64 steps each network has taken (the xi counter).
        errors: ``(..., K)`` this step's errors in metres.
        xi: ``(...)`` ``counter_uniform(key, steps)``.
        settings: the rule's settings.
        active: bool ``(...)``, the networks that step (None: all).

    Returns:
        ``(state, steps, moved)``: the new state and step counts, and bool ``(...)`` the networks that
        took the step; the others (inactive, non-finite errors, no rate: all-zero first errors) are
        left as they were.
    """
    largest = errors.abs().amax(-1)
    eta = torch.where(state.eta > 0, state.eta, largest * settings.eta0_per_metre)  # eq. 27 where no rate is set
    moved = (eta > 0) & (largest < math.inf)  # finite errors and a rate to step with
    if active is not None:
        moved &= active
    new = adaptive_rate_update(
        RateState(eta, *state[1:]),
        errors / settings.error_unit,  # e_k in error units
        xi,
        settings.sigma,
        settings.P,
        settings.Q,
        settings.rule,
        settings.max_decrease,
    )
    kept = RateState(
        torch.where(moved, new.eta, state.eta),
        torch.where(moved.unsqueeze(-1), new.errors, state.errors),
        torch.where(moved, new.run_down, state.run_down),
        torch.where(moved, new.run_up, state.run_up),
        torch.where(moved, new.window_steps, state.window_steps),
        torch.where(moved, new.window_change, state.window_change),
    )
    return kept, steps + moved, moved
