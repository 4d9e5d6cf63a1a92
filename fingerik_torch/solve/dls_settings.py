"""The settings of ``solve_dls``, read by its loops: the paper's finger's (``dls``), whole hands' (``lm``, which maps
them onto the least-squares core's ``LeastSquaresSettings``) and the loop on Python floats for a few targets
(``scalar``)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from .._checks import check_count, check_tolerance

__all__ = ["DLSSettings"]

_DEFAULT_DAMPING = {"whole_hand": 1.0, "determined": 1e-3, "warm": 1e-3, "finger": 1e-3}
"""``DLSSettings.damping``'s defaults: a whole-hand model's units from a default or random start, a determined unit
from the middle of its limits, a warm start, the paper's finger."""


@dataclass(frozen=True)
class DLSSettings:
    """Settings of ``solve_dls``; ``DLSSettings.of(**options)`` rejects unknown keys.

    Attributes:
        damping: initial mu of every unit (finger), relative to the mean diagonal of J^T J. None: for a whole-hand
            model from its default start or a random restart, which lie far from the target, 1 (nearly full
            Gauss-Newton steps run into the limits and stall there: from the middle of the limits 1e-3 left 39% of
            a 16-joint LEAP-like hand's targets unsolved by the first start, 1 four percent), but 1e-3 from the
            default start for a determined unit (no more joints than its tips' coordinates, every joint with finite
            limits, starting from their middle: fingers of 1-2 joints for one tip, or 7 joints for 4 tips, which 1
            brings to the same targets in about one iteration more; a joint without limits starts at 0, the paper's
            finger stretched, a singular pose that 1e-3 leaves unsolved twice as often); 1e-3 from the caller's
            ``initial`` (finite throughout), a warm start such as the last frame's answer, which lies near the
            target (tracking an Inspire-like hand: 5.1 iterations per frame at 1, 3.1 at 1e-2, 2.8 at 1e-3); 1e-3
            for the paper's finger, whose default start points at the target.
        damping_increase: factor on mu after a rejected step (> 1).
        damping_decrease: factor on mu after an accepted step (in (0, 1]).
        damping_min, damping_max: bounds of mu.
        max_iterations: iteration cap per start (0 returns the projected initial guess).
        tolerance: fingertip error in metres below which a target is SOLVED; for a whole-hand model, the
            worst tip of non-zero weight. None: ``result.default_tolerance`` of the targets' dtype and the
            model's size, max(1e-9 m, 32 eps extent) in float64 and max(1e-6 m, 32 eps extent) in float32,
            extent the farthest a fingertip reaches from the root (eps = 2.2e-16, 1.2e-7).
        step_tolerance: a projected step shorter than this (radians) ends a target's iteration.
        seed: seeds the random starts of ``restarts`` (the same seed, the same starts).
        restarts: starts per target at most (>= 1; the ``restarts`` argument overrides it): the targets
            (whole-hand: the fingers) left unsolved by a start get new starts drawn inside the limits, in
            rounds of 8, 16, ... starts at once. The default 32 costs little where few targets fail.
        restart_iterations: whole-hand models: the iteration cap of each restart (at most
            ``max_iterations``): one of several fresh starts that has not converged by then is rarely the
            one that solves the finger, and the round's slowest start sets its time.
        restart_patience: a target (whole-hand: a finger) stops restarting after this many starts in a
            row that did not lower its best residual (an unreachable target that no bound proves so); one
            proven unreachable is never restarted. The default 32 lets every default start run: a hand whose
            wrist joins its fingers into one 20-joint problem can fall into one local minimum from most starts.
        chunk_size: whole-hand targets iterated at a time (None: 2^13 on CPU, 2^20 on CUDA); finished
            targets make room for the next ones (``fingerik_torch.solve.lm``).
        jacobian: whole-hand models: ``"model"`` (``model.jacobian``) or ``"differences"`` (grouped
            forward differences of ``model(q)``, one evaluation per joint of the largest finger: faster
            where the analytic Jacobian costs more than that many evaluations; ``fingerik_torch.solve.lm``).
    """

    damping: float | None = None
    damping_increase: float = 10.0
    damping_decrease: float = 0.1
    damping_min: float = 1e-12
    damping_max: float = 1e8
    max_iterations: int = 100
    tolerance: float | None = None
    step_tolerance: float = 1e-13
    seed: int = 0
    restarts: int = 32
    restart_iterations: int = 30
    restart_patience: int = 32
    chunk_size: int | None = None
    jacobian: str = "model"

    def __post_init__(self) -> None:
        values = _DEFAULT_DAMPING.values() if self.damping is None else (self.damping,)
        if not all(0.0 < self.damping_min <= value <= self.damping_max for value in values):
            raise ValueError(
                f"DLSSettings needs 0 < damping_min <= damping <= damping_max, got "
                f"{self.damping_min}, {self.damping}, {self.damping_max}"
            )
        if not self.damping_increase > 1.0:
            raise ValueError(f"DLSSettings.damping_increase must be > 1, got {self.damping_increase}")
        if not 0.0 < self.damping_decrease <= 1.0:
            raise ValueError(f"DLSSettings.damping_decrease must be in (0, 1], got {self.damping_decrease}")
        check_count("DLSSettings.max_iterations", self.max_iterations, minimum=0)
        check_tolerance("DLSSettings.tolerance", self.tolerance)
        if not self.step_tolerance >= 0.0:
            raise ValueError(f"DLSSettings.step_tolerance must be >= 0, got {self.step_tolerance}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**63):
            raise ValueError(f"DLSSettings.seed must be an int in [0, 2^63), got {self.seed!r}")
        check_count("DLSSettings.chunk_size", self.chunk_size, minimum=1, optional=True)
        check_count("DLSSettings.restarts", self.restarts, minimum=1)
        check_count("DLSSettings.restart_patience", self.restart_patience, minimum=1)
        check_count("DLSSettings.restart_iterations", self.restart_iterations, minimum=1)
        if self.jacobian not in ("model", "differences"):
            raise ValueError(f"DLSSettings.jacobian must be 'model' or 'differences', got {self.jacobian!r}")

    def initial_damping(self, whole_hand: bool, warm: bool = False, determined: bool = False) -> float:
        """``damping``, or its default for a unit of a whole-hand model (from the caller's initial guess where ``warm``;
        from the default start: a ``determined`` unit's or another's; from a random restart: not ``determined``) or
        for the paper's finger."""
        if self.damping is not None:
            return self.damping
        if not whole_hand:
            return _DEFAULT_DAMPING["finger"]
        return _DEFAULT_DAMPING["warm" if warm else "determined" if determined else "whole_hand"]

    @classmethod
    def of(cls, settings: DLSSettings | None = None, **options: Any) -> DLSSettings:
        """``settings`` (default: the defaults) with ``options`` replaced; unknown keys raise ``TypeError``. Kept per
        ``settings`` and options (their names, types and values; both are frozen), so that a call with the same ones
        (a tracking loop's) checks and builds nothing."""
        try:
            key = (cls, settings, *options.items(), *map(type, options.values()))  # the types tell 1 from 1.0 and True
            return _resolved[key]
        except KeyError:
            pass
        except TypeError:  # an unhashable value: not kept
            key = None
        names = [field.name for field in fields(cls)]
        unknown = sorted(set(options) - set(names))
        if unknown:
            raise TypeError(f"unknown solve_dls option(s) {unknown}; valid options: {names}")
        resolved = replace(settings or cls(), **options) if options else settings or cls()
        if key is not None:
            if len(_resolved) >= _KEPT:
                _resolved.clear()
            _resolved[key] = resolved
        return resolved


_KEPT = 64
"""The most ``DLSSettings.of`` results kept (all are dropped when it is reached)."""
_resolved: dict[tuple[Any, ...], DLSSettings] = {}
