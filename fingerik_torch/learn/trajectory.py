"""The desired fingertip trajectories of Sec. 4: the second-order curves of eq. 26 with Table 2."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..finger import CoupledFinger

__all__ = ["TABLE2", "DEFAULT_TARGETS", "DEFAULT_X_RANGE", "paper_trajectory"]

# Table 2: (a2, a1, a0) of y_f = a2 x_f^2 + a1 x_f + a0, in metres.
TABLE2: dict[str, tuple[float, float, float]] = {
    "index": (-13.5273, 0.8612, 0.0622),
    "middle": (-9.7340, 0.5567, 0.0806),
}

# The paper gives no x range. This 0.1 m segment is centred near the curves' peak (x = 0.032 m for
# the index finger, 0.029 m for the middle one) and lies well inside both reachable intervals
# (index x in [-0.0737, 0.1049] m, middle [-0.0989, 0.1209] m); it runs from the more extended
# the flexed finger (tip 44 mm / 69 mm from the MCP joint) to the extended one (92 mm / 102 mm).
# Starting from flexion matters for the online learner: near the stretched pose theta2 = u2^2 has u2
# near 0, where its gradient vanishes, and from that end the first target can take thousands of
# updates (measured over 8 seeds: 0 of 320 targets unsolved from flexion, 44 from the extended end).
DEFAULT_X_RANGE = (-0.02, 0.08)
DEFAULT_TARGETS = 20  # the paper shows 20-odd circles per trajectory (Figs 6 and 10)

_CHECK_POINTS = 1001


def paper_trajectory(
    name: str,
    num: int = DEFAULT_TARGETS,
    x_range: tuple[float, float] | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """``num`` desired fingertips on the Table 2 curve of a finger, eq. 26.

    Args:
        name: ``"index"`` or ``"middle"`` (case-insensitive), the fingers of Table 2.
        num: number of targets, equally spaced in x.
        x_range: ``(x_start, x_end)`` in metres; the targets run from x_start to x_end, in either
            direction. Default ``DEFAULT_X_RANGE`` = (-0.02, 0.08): from flexion towards the extended side.
        dtype, device: of the result.

    Returns:
        ``(num, 2)`` targets (x_f^d, y_f^d) in metres, y = a2 x^2 + a1 x + a0.

    Raises:
        TypeError: a non-floating dtype.
        ValueError: an unknown finger, ``num`` < 1, or an x range with a point outside the finger's
            reachable annulus (every x of the range is checked, not only the sampled ones).
    """
    key = name.lower() if isinstance(name, str) else name
    if key not in TABLE2:
        raise ValueError(f"no Table 2 trajectory for finger {name!r}; known: {sorted(TABLE2)}")
    if not isinstance(num, int) or isinstance(num, bool) or num < 1:
        raise ValueError(f"num must be a positive int, got {num!r}")
    if not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating-point dtype, got {dtype}")
    x_start, x_end = _checked_range(DEFAULT_X_RANGE if x_range is None else x_range)
    x = torch.linspace(x_start, x_end, num, dtype=torch.float64)
    grid = torch.linspace(x_start, x_end, _CHECK_POINTS, dtype=torch.float64)  # the whole range, not only x
    _check_reachable(CoupledFinger(key), key, torch.cat((grid, x)))  # reports the first unreachable x on the way
    targets = _curve(key, x)
    return targets.to(dtype=dtype, device=device)


def _curve(name: str, x: Tensor) -> Tensor:
    a2, a1, a0 = TABLE2[name]
    return torch.stack((x, a2 * x**2 + a1 * x + a0), dim=-1)  # eq. 26


def _checked_range(x_range: tuple[float, float]) -> tuple[float, float]:
    try:
        x_start, x_end = (float(x) for x in x_range)
    except (TypeError, ValueError):
        raise ValueError(f"x_range must be a pair (x_start, x_end) of numbers in metres, got {x_range!r}") from None
    if not (math.isfinite(x_start) and math.isfinite(x_end)):
        raise ValueError(f"x_range must be finite, got {x_range!r}")
    return x_start, x_end


def _check_reachable(finger: CoupledFinger, name: str, x: Tensor) -> None:
    points = _curve(name, x)
    unreachable = ~finger.is_reachable(points)
    if unreachable.any():
        bad = points[unreachable.nonzero()[0, 0]]
        r_min, r_max = (float(r) for r in finger.reach)
        raise ValueError(
            f"x = {float(bad[0]):.5f} m is unreachable for the {name} finger: its point "
            f"({float(bad[0]):.5f}, {float(bad[1]):.5f}) m on eq. 26 is {float(bad.norm()):.5f} m from the MCP joint, "
            f"outside the reachable annulus [{r_min:.5f}, {r_max:.5f}] m; choose x_range inside it"
        )
