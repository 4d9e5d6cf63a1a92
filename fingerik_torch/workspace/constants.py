"""``FingerConstants``: the float64 constants of a finger's (or a hand's) current geometry, made once and cached.

The solvers ask for them at every call: the fingertip kernel's rates and arms
(``kinematics.tip_and_turned_jacobian``), theta2* and the reach (Sec. 7.2), the exact solver's stretch
constants, and the same per finger as Python floats (``kinematics.FingerFloats``) for the latency paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .. import kinematics
from . import reach, theta2_singular

__all__ = ["FingerConstants"]

_CACHE_SIZE = 16
_cache: dict[tuple, FingerConstants] = {}


@dataclass(frozen=True)
class FingerConstants:
    """float64 constants of one geometry, detached, on its device, shaped like its fingers ``(*fingers)``
    (``()`` for one finger, ``(F,)`` for a hand).

    Attributes:
        lengths: ``(*fingers, 3)`` (l1, l2, l3); coupling: ``(*fingers)`` lambda.
        theta2_singular: theta2* (``workspace.theta2_singular``); r_min, r_max: the reach on [0, theta2*].
        rates: ``(*fingers, 3)`` ``kinematics.link_rates``; arms: ``(*fingers, 3, 2)`` ``kinematics.link_arms``.
        deficit_max: R = D(theta2*) = sqrt(r_max^2 - r_min^2) (``kinematics.stretch_deficit``).
        stretch_weights: ``(*fingers, 5)`` l1 l2, l1 l3, l2 l3, l1 l3 (1 + lambda), l2 l3 lambda: the weights
            of D^2 / 4 (the first three) and of det J (the first, the last two) in the half angles.
        fingers: per finger, flat: ``kinematics.FingerFloats``.
        reach_floats: per finger, flat: (theta2*, r_min, r_max) as Python floats.
    """

    lengths: Tensor
    coupling: Tensor
    theta2_singular: Tensor
    r_min: Tensor
    r_max: Tensor
    rates: Tensor
    arms: Tensor
    deficit_max: Tensor
    stretch_weights: Tensor
    fingers: tuple[kinematics.FingerFloats, ...]
    reach_floats: tuple[tuple[float, float, float], ...]

    @staticmethod
    def of(lengths: Tensor, coupling: Tensor) -> FingerConstants:
        """The constants of the geometry ``lengths`` ``(*fingers, 3)``, ``coupling`` ``(*fingers)`` (any float
        dtype, possibly requiring grad), cached by its values and device.

        The key holds the geometry as Python floats, and the constants are made from fresh float64 tensors
        of those values with ``torch.func`` transforms switched off (a tensor made under ``jacrev`` or
        ``grad`` is wrapped, and would outlive its transform in the cache), so the cache holds plain tensors.
        """
        values = tuple(lengths.detach().flatten().tolist()), tuple(coupling.detach().flatten().tolist())
        key = (*values, tuple(coupling.shape), str(lengths.device))
        found = _cache.get(key)
        if found is None:
            device = lengths.device
            with torch._C._DisableFuncTorch():
                found = FingerConstants._build(
                    torch.tensor(values[0], dtype=torch.float64, device=device).view(*coupling.shape, 3),
                    torch.tensor(values[1], dtype=torch.float64, device=device).view(coupling.shape),
                )
            if len(_cache) >= _CACHE_SIZE:
                _cache.pop(next(iter(_cache)))
            _cache[key] = found
        return found

    @staticmethod
    def _build(lengths: Tensor, coupling: Tensor) -> FingerConstants:
        singular = theta2_singular(lengths, coupling)
        r_min, r_max = reach(lengths, coupling, singular)
        l1, l2, l3 = lengths.unbind(-1)
        weights = torch.stack((l1 * l2, l1 * l3, l2 * l3, l1 * l3 * (1.0 + coupling), l2 * l3 * coupling), dim=-1)
        flat = (*lengths.reshape(-1, 3).T.tolist(), coupling.reshape(-1).tolist())
        fingers = tuple(kinematics.FingerFloats(*values) for values in zip(*flat, strict=True))
        reach_floats = tuple(zip(*(value.reshape(-1).tolist() for value in (singular, r_min, r_max)), strict=True))
        return FingerConstants(
            lengths,
            coupling,
            singular,
            r_min,
            r_max,
            kinematics.link_rates(coupling),
            kinematics.link_arms(lengths, coupling),
            kinematics.stretch_deficit(singular, lengths, coupling),
            weights,
            fingers,
            reach_floats,
        )
