"""The adaptive learning rate of Appendix 7.1 (eqs 27-33) as a drop-in ``torch.optim.Optimizer``.

The update is plain gradient descent, w <- w - eta dJ/dw (eqs 23-25); eta starts by eq. 27 and moves
by eqs 28-33, in the two readings, with the definitions and guards of ``fingerik_torch.learn.rate_rule``.
The rule reads the errors themselves, not only the loss, so each step hands them over:

    optimizer = AdaptiveLR(net.parameters())
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.99)  # optional
    for target in targets:
        optimizer.zero_grad()
        errors = target - finger(net(target))  # e = desired - actual (eqs 13-14), metres
        (0.5 * errors.square().sum()).backward()  # J of eq. 12
        optimizer.step(errors=errors)
        scheduler.step()

``step(errors=...)`` is the one way in (a closure may instead return ``(loss, errors)``); ``step()``
without errors raises a ``TypeError`` that says so. Any number K >= 1 of error components per network.

``param_groups[i]["lr"]`` is the live rate: None before eq. 27 set it (with ``lr=None``), then a tensor,
``()`` for one network and ``(B,)`` with ``num_networks=B`` (0 for a network whose rate is not set
yet). Loggers read it there, and ``torch.optim.lr_scheduler`` schedulers write it there: each step
starts from the group's rate, so the rule continues from whatever a scheduler set. Schedulers that
start from the base rates (``LambdaLR``, ``OneCycleLR``, ...) need a rate: create them after the
first step or pass ``lr``; those that read the rate as one float (``ReduceLROnPlateau``) need a single
network. ``learning_rates`` gives each group's rates as plain tensors.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import torch
from torch import Tensor

from .rate_rule import RateSettings, RateState, counter_uniform, rate_step, seed_keys

__all__ = ["AdaptiveLR", "NetworkRates"]

_RULE_SETTINGS = ("beta", "sigma", "P", "Q", "rule", "error_unit", "max_decrease")
_COUNTERS = ("run_down", "run_up", "window_steps")
_STATE_KEYS = ("step", "eta", "errors", "window_change", *_COUNTERS)
_ERRORS_HELP = (
    "AdaptiveLR.step needs this step's errors (the rule of eqs 28-33 reads them, not only the loss): call "
    "optimizer.step(errors=errors) after loss.backward(), errors the (..., K) errors in metres at the current "
    "weights ((B, ..., K) with num_networks=B), or pass a closure that returns (loss, errors)"
)


class NetworkRates(Tensor):
    """The per-network rates ``(B,)`` held in ``param_groups[i]["lr"]``.

    A plain tensor, except that ``fill_`` also takes a tensor of its own shape: torch's LR schedulers
    write a tensor rate with ``fill_``, which for a plain tensor takes one number only.
    """

    def fill_(self, value: Any) -> Tensor:
        if isinstance(value, Tensor) and value.dim() > 0:
            return self.copy_(value)
        return super().fill_(value)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _plain(rate: Any) -> Any:
    return rate.as_subclass(Tensor) if isinstance(rate, NetworkRates) else rate


class AdaptiveLR(torch.optim.Optimizer):
    """Gradient descent with the adaptive learning rate of Appendix 7.1 (module docstring).

    Args:
        params: parameters or parameter groups, as for any ``torch.optim.Optimizer``.
        beta: eq. 27, 0 < beta < 1 (Sec. 4: 0.0015).
        sigma: alpha = sigma log10(1 + |Delta_e|), sigma > 0 (Sec. 4: 0.5).
        P: length of a continuous run, int >= 1 (Sec. 4: 3).
        Q: steps of an irregular window, int >= 1 (Sec. 4: 5).
        rule: ``"documented"`` or ``"literal"`` (``rate_rule``).
        error_unit: metres per unit of S_e and Delta_e inside the rule (1e-3: millimetres).
        max_decrease: cap of alpha in eq. 33, 0 < max_decrease < 1 (documented rule only).
        lr: initial rate; None computes it by eq. 27 from each network's first nonzero errors.
        num_networks: None when the group's parameters form one network; B when each parameter
            holds B networks along its first dim (as a batched ``PaperMLP``): each network then has
            its own rate, counters and xi stream.
        seed: the xi stream's key in [0, 2**64); with B networks an int s (keys s, s+1, ...,
            modulo 2**64) or B ints.

    ``step(closure=None, active=None, *, errors=None)``: ``errors`` are this step's errors at the current
    weights, after ``loss.backward()``: ``(..., K)`` for one network, ``(B, ..., K)`` with B networks
    (S_e and max |e_k| are taken per network over all its entries); or a closure that zeroes the
    gradients, calls backward and returns ``(loss, errors)``. ``active`` (bool ``(B,)``) leaves the
    other networks untouched: no weight update, no change of their rate, counters or stream. A network
    whose errors are not finite skips the step the same way; one whose first errors are all zero
    waits for nonzero ones before eq. 27 sets its rate. Returns the closure's loss (or None).

    Example:
        >>> model = torch.nn.Linear(2, 2, dtype=torch.float64)
        >>> optimizer = AdaptiveLR(model.parameters(), seed=0)
        >>> optimizer.zero_grad()
        >>> errors = torch.tensor([0.01, -0.02], dtype=torch.float64) - model(torch.ones(2, dtype=torch.float64))
        >>> (0.5 * errors.square().sum()).backward()
        >>> optimizer.step(errors=errors)
        >>> optimizer.param_groups[0]["lr"].shape
        torch.Size([])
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
        RateSettings(**{name: group[name] for name in _RULE_SETTINGS})
        networks = group["num_networks"]
        if networks is not None and not (_is_int(networks) and networks >= 1):
            raise ValueError(f"Invalid num_networks value: {networks!r}, expected None or an int >= 1")
        rate = _plain(group["lr"])
        if isinstance(rate, Tensor):
            shape = () if networks is None else (networks,)
            if rate.shape not in (torch.Size(()), torch.Size(shape)) or not bool((rate.isfinite() & (rate >= 0)).all()):
                raise ValueError(f"Invalid learning rate: a tensor must be finite, >= 0 and of shape () or {shape}")
        elif rate is not None and not (isinstance(rate, (int, float)) and 0.0 < rate < float("inf")):
            raise ValueError(f"Invalid learning rate: {rate!r}, expected None (eq. 27) or lr > 0")
        seed_keys(group["seed"], networks)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """As torch's, after checking the group's settings (with the defaults it does not set): a group
        that is refused is not added."""
        if isinstance(param_group, dict):
            self._check_group({**self.defaults, **param_group})
        super().add_param_group(param_group)

    # state ------------------------------------------------------------------------------------
    def _state(self, group: dict[str, Any]) -> dict[str, Tensor]:
        """The group's rule state, kept under its first parameter (as LBFGS does); empty before its first
        step (reading it adds no entry to ``state``)."""
        return self.state.get(group["params"][0], {})

    @staticmethod
    def _network_shape(group: dict[str, Any]) -> tuple[int, ...]:
        return () if group["num_networks"] is None else (group["num_networks"],)

    def _check_parameters(self, group: dict[str, Any]) -> None:
        shape = self._network_shape(group)
        for p in group["params"]:
            if shape and (p.dim() == 0 or p.shape[0] != shape[0]):
                raise ValueError(
                    f"with num_networks={shape[0]} every parameter needs a leading dim {shape[0]}, got {tuple(p.shape)}"
                )

    def _initial_state(self, group: dict[str, Any], errors: Tensor) -> dict[str, Tensor]:
        """The rule state before the group's first step (S_e(0) = 0), for ``errors`` of its first step."""
        first = group["params"][0]
        shape = self._network_shape(group)
        if shape and (errors.dim() < 2 or errors.shape[0] != shape[0]):
            raise ValueError(
                f"with num_networks={shape[0]} errors must have shape ({shape[0]}, ..., K), got {tuple(errors.shape)}"
            )
        components = errors[0].numel() if shape else errors.numel()
        state = RateState.zeros(shape, components, first)._asdict()
        state["step"] = torch.zeros(shape, dtype=torch.int64, device=first.device)  # per network; the xi counter
        return state

    def state_dict(self) -> dict[str, Any]:
        """As torch's, with the per-network rates as plain tensors (``torch.load(weights_only=True)`` reads them)."""
        state_dict = super().state_dict()
        for group in state_dict["param_groups"]:
            group["lr"] = _plain(group["lr"])
        return state_dict

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """As torch's, after checking the loaded hyper-parameters and rule state (``ValueError`` naming
        what is wrong: a missing setting, a state that is not the rule's tensors of the group's network
        shape), then restores the int64 counters that torch casts to the parameters' dtype."""
        groups = state_dict["param_groups"]
        for group in groups:
            missing = sorted(set(self.defaults) - set(group))
            if missing:
                raise ValueError(f"AdaptiveLR state_dict: a param group lacks {missing}")
            self._check_group(group)
        owners = {index: group for group in groups for index in group["params"]}
        for index, state in state_dict["state"].items():
            wrong = sorted(key for key in _STATE_KEYS if not isinstance(state.get(key), Tensor))
            if state and (wrong or set(state) != set(_STATE_KEYS)):
                raise ValueError(
                    f"AdaptiveLR state_dict: the state of parameter {index} must be empty or hold the tensors "
                    f"{_STATE_KEYS}; got keys {sorted(state)}, not tensors or missing: {wrong}"
                )
            if state and index in owners:
                self._check_state(index, state, self._network_shape(owners[index]))
        super().load_state_dict(state_dict)
        for group in self.param_groups:
            state = self._state(group)
            for name in ("step", *_COUNTERS):
                if name in state:
                    state[name] = state[name].to(torch.int64)
            if "step" in state:  # torch leaves "step" where it was saved
                state["step"] = state["step"].to(group["params"][0].device)
            group["lr"] = self._live(group["lr"])

    @staticmethod
    def _check_state(index: object, state: dict[str, Tensor], shape: tuple[int, ...]) -> None:
        """The rule state of a group of network shape ``shape``: floats and counters of that shape, errors
        ``(*shape, K)``; ``ValueError`` naming the entry and what was expected."""

        def fail(name: str, expected: str) -> None:
            value = state[name]
            raise ValueError(
                f"AdaptiveLR state_dict: {name!r} of parameter {index} must be {expected}, got {value.dtype} "
                f"of shape {tuple(value.shape)}"
            )

        for name in ("eta", "window_change", "errors"):
            value = state[name]
            if not value.is_floating_point():
                fail(name, "a floating-point tensor")
            if not bool(value.isfinite().all()) or (name != "errors" and not bool((value >= 0).all())):
                fail(name, "finite" + ("" if name == "errors" else " and >= 0"))
        for name in ("step", *_COUNTERS):
            value = state[name]
            if value.is_complex() or value.dtype == torch.bool or not bool((value >= 0).all()):
                fail(name, "a tensor of integer counts >= 0")
            if value.is_floating_point() and not bool((value == value.round()).all()):
                fail(name, "a tensor of integer counts >= 0")
        for name in ("eta", "window_change", "step", *_COUNTERS):
            if state[name].shape != shape:
                fail(name, f"of the group's network shape {shape}")
        errors = state["errors"]
        if errors.dim() != len(shape) + 1 or errors.shape[:-1] != shape or errors.shape[-1] == 0:
            fail("errors", f"of shape (*{shape}, K) with K >= 1 error components")

    @staticmethod
    def _live(rate: Any) -> Any:
        """A rate as kept in ``param_groups``: (B,) tensors as ``NetworkRates``, anything else as it is."""
        rate = _plain(rate)
        return rate.clone().as_subclass(NetworkRates) if isinstance(rate, Tensor) and rate.dim() else rate

    @property
    def learning_rates(self) -> list[Tensor | None]:
        """Per group, the current rate ``()`` or ``(B,)`` (the one the last step used); None before a step."""
        return [self._state(g)["eta"].clone() if "eta" in self._state(g) else None for g in self.param_groups]

    # step -------------------------------------------------------------------------------------
    @torch.no_grad()
    def step(  # type: ignore[override]
        self,
        closure: Callable[[], Any] | None = None,
        active: Tensor | None = None,
        *,
        errors: Tensor | None = None,
    ) -> Tensor | None:
        """One gradient step with the adaptive rate (class docstring)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
            if isinstance(loss, tuple) and len(loss) == 2 and isinstance(loss[1], Tensor):
                if errors is not None:
                    raise TypeError("give the errors once: as step(errors=...) or returned by the closure, not both")
                loss, errors = loss
        if errors is None:
            raise TypeError(_ERRORS_HELP)
        if not isinstance(errors, Tensor) or errors.dim() == 0 or errors.numel() == 0:
            got = tuple(errors.shape) if isinstance(errors, Tensor) else type(errors).__name__
            raise ValueError(f"errors must be a tensor (..., K) with K >= 1 errors in metres, got {got}")
        # every group is checked and its step computed before any group changes: a step is whole or not at all
        steps = [self._group_step(group, errors.detach(), active) for group in self.param_groups]
        for group, (state, moved) in zip(self.param_groups, steps, strict=True):
            self._apply(group, state, moved)
        return loss

    def _group_step(
        self, group: dict[str, Any], errors: Tensor, active: Tensor | None
    ) -> tuple[dict[str, Tensor], Tensor]:
        """The group's rule state after this step and the networks that move, checked and computed without
        changing the optimizer or the parameters."""
        self._check_parameters(group)
        state = self._state(group)
        if "step" not in state:
            state = self._initial_state(group, errors)
        shape = state["eta"].shape
        flat = errors.to(state["eta"].dtype).reshape(*shape, -1)  # (B?, K): all e_k of each network
        if flat.shape != state["errors"].shape:
            raise ValueError(
                f"errors must keep the shape of the first step, {tuple(shape)} networks x "
                f"{state['errors'].shape[-1]} values, got {tuple(errors.shape)}"
            )
        if active is not None and (active.shape != shape or active.dtype != torch.bool):
            raise ValueError(
                f"active must be a bool tensor of shape {tuple(shape)}, got {active.dtype} {tuple(active.shape)}"
            )
        rate = _plain(group["lr"])  # the live rate: what the last step left, or what a scheduler set since
        eta = (
            state["eta"] if rate is None else torch.as_tensor(rate, dtype=flat.dtype, device=flat.device).expand(shape)
        )
        old = RateState(eta, *(state[name] for name in RateState._fields[1:]))
        keys = seed_keys(group["seed"], group["num_networks"], flat.device)
        xi = counter_uniform(keys, state["step"]).to(flat.dtype)
        settings = RateSettings(**{name: group[name] for name in _RULE_SETTINGS})
        new, steps, moved = rate_step(old, state["step"], flat, xi, settings, active)
        return {**new._asdict(), "step": steps}, moved

    def _apply(self, group: dict[str, Any], state: dict[str, Tensor], moved: Tensor) -> None:
        """Write a step of ``_group_step``: the rule state, the live rate and the weights (eqs 23-25)."""
        self.state[group["params"][0]].update(state)
        group["lr"] = self._live(state["eta"])
        for p in group["params"]:
            if p.grad is not None:
                lead = (-1,) + (1,) * (p.dim() - 1) if moved.dim() else ()
                p.copy_(torch.where(moved.reshape(lead), p - state["eta"].reshape(lead) * p.grad, p))
