"""Immutable finger descriptions and the four presets of Table 1."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["FingerSpec", "INDEX", "MIDDLE", "RING", "LITTLE", "PRESETS", "get_spec"]

JointLimits = tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class FingerSpec:
    """A planar three-joint finger whose DIP joint follows its PIP joint.

    Attributes:
        name: a label, e.g. ``"index"``.
        lengths: ``(l1, l2, l3)``, the proximal, middle and distal phalanges, in metres.
        coupling: lambda in ``theta3 = lambda * theta2`` (eq. 1), > -1.
        limits: optional ``((theta1_lo, theta1_hi), (theta2_lo, theta2_hi))`` in radians.
    """

    name: str
    lengths: tuple[float, float, float]
    coupling: float
    limits: JointLimits | None = None

    def __post_init__(self) -> None:
        lengths = tuple(float(v) for v in self.lengths)
        if len(lengths) != 3:
            raise ValueError(f"FingerSpec.lengths must hold 3 values (l1, l2, l3), got {self.lengths!r}")
        for field, value in zip(("l1", "l2", "l3"), lengths, strict=True):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"FingerSpec.lengths: {field} must be finite and > 0 m, got {value!r}")
        coupling = float(self.coupling)
        if not (math.isfinite(coupling) and coupling > -1.0):
            raise ValueError(f"FingerSpec.coupling (lambda) must be finite and > -1, got {self.coupling!r}")
        object.__setattr__(self, "lengths", lengths)
        object.__setattr__(self, "coupling", coupling)
        if self.limits is not None:
            object.__setattr__(self, "limits", _checked_limits(self.limits))

    @property
    def reach_max(self) -> float:
        """Length of the stretched finger, l1 + l2 + l3, in metres."""
        return sum(self.lengths)


def _checked_limits(limits: JointLimits) -> JointLimits:
    try:
        pairs = tuple((float(lo), float(hi)) for lo, hi in limits)
    except (TypeError, ValueError):
        raise ValueError(
            f"FingerSpec.limits must be ((theta1_lo, theta1_hi), (theta2_lo, theta2_hi)), got {limits!r}"
        ) from None
    if len(pairs) != 2:
        raise ValueError(f"FingerSpec.limits must hold 2 (lo, hi) pairs, for theta1 and theta2, got {limits!r}")
    for joint, (lo, hi) in zip(("theta1", "theta2"), pairs, strict=True):
        if math.isnan(lo) or math.isnan(hi) or lo > hi:
            raise ValueError(f"FingerSpec.limits: {joint} needs lower <= upper, got ({lo!r}, {hi!r})")
    return pairs


# Table 1 (metres).
INDEX = FingerSpec("index", (0.050, 0.030, 0.025), 0.6175)
MIDDLE = FingerSpec("middle", (0.058, 0.035, 0.028), 0.4715)
RING = FingerSpec("ring", (0.055, 0.032, 0.025), 0.4390)
LITTLE = FingerSpec("little", (0.045, 0.025, 0.022), 0.4143)

PRESETS: dict[str, FingerSpec] = {spec.name: spec for spec in (INDEX, MIDDLE, RING, LITTLE)}


def get_spec(name: str | FingerSpec) -> FingerSpec:
    """The preset called ``name`` (case-insensitive); a ``FingerSpec`` is returned as it is."""
    if isinstance(name, FingerSpec):
        return name
    try:
        return PRESETS[name.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown finger {name!r}; expected one of {sorted(PRESETS)}") from None
