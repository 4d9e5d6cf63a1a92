"""One online frame on NumPy arrays: ``Retargeter.step``'s keypoints in, its joints out, without torch ops.

An online retargeter solves one small problem per frame, where the cost of a frame in torch is per-op
overhead (the objective's quantities, the terms, the solver's set-up) around a NumPy iteration.
``FrameProblem.of`` builds a frame's problem once: the objective's terms and the temporal term as the arrays
of ``least_squares_floats`` (``float_terms``), the tree, the limits, the held joints and the units, exactly
as ``solve_least_squares`` would for one sample. ``solve`` then writes a frame's targets and weights
(``Objective.targets`` on arrays) and the previous solution into those arrays and runs the same iteration
(``solve_floats``); the answers equal the batched path's to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..solve.least_squares import LeastSquaresSettings, units_of
from ..solve.least_squares_floats import FloatTree, FloatUnits, float_terms, float_tree, solve_floats
from ..solve.least_squares_problem import group_units, tip_units

__all__ = ["FrameProblem", "OnlineState"]


@dataclass
class OnlineState:
    """``Retargeter.step``'s state between frames, tensors (with their graph where the last frame carried a
    gradient): ``previous`` ``(1, D)`` the last solution (the initial joints before the first frame),
    ``hysteresis`` ``(1, P)`` the objective's state (None where it keeps none), ``filtered`` ``(1, D)`` the
    low-pass filter's last output (None before the first solved frame)."""

    previous: Tensor
    hysteresis: Tensor | None
    filtered: Tensor | None

    def output(self) -> Tensor:
        """``(D,)`` what ``step`` returns on a frame it does not solve: its last output."""
        return (self.previous if self.filtered is None else self.filtered)[0]


@dataclass
class FrameProblem:
    """A retargeter's frame as arrays (module docstring), for keypoints of one dtype.

    Attributes:
        tree: the retargeter's tree as arrays.
        terms: the objective's ``LinkResidual`` then (with a temporal term) the ``JointResidual``, as arrays.
        lower, upper: ``(D,)`` the limits in the keypoints' dtype, as float64; held: ``(D,)`` bool.
        units: the problem's units.
        used: the keypoints the objective reads.
        settings: the retargeter's solver settings.
        dtype: the keypoints' NumPy dtype: answers are rounded to it, as the tensor path's are.
    """

    tree: FloatTree
    terms: list[Any]
    lower: np.ndarray
    upper: np.ndarray
    held: np.ndarray
    units: FloatUnits
    used: np.ndarray
    settings: LeastSquaresSettings
    dtype: np.dtype

    @classmethod
    def of(cls, retargeter: Any, dtype: torch.dtype) -> FrameProblem | None:
        """The frame problem of ``retargeter`` (a ``Retargeter``) for keypoints of ``dtype``, or None where the
        float path does not serve it (a learnable or non-CPU model, Jacobians by differences)."""
        model, settings = retargeter.model, retargeter.settings
        tree = float_tree(model)
        if tree is None or retargeter.limits.device.type != "cpu" or settings.jacobian != "model":
            return None
        device = retargeter.limits.device
        valid = torch.ones(1, dtype=torch.bool)
        with torch.no_grad():
            human = torch.zeros(1, 21, 3, dtype=dtype)
            state = retargeter.objective.state(1, device)
            toward = retargeter.default_initial(dtype)[None]
            terms = retargeter._frame_terms(human, valid, state, toward)
        split = units_of(model, terms, retargeter.dof, device)  # as ``solve_least_squares`` finds them
        tip_unit = None if split.count == 1 else tip_units(model, split)
        groups = [None if split.count == 1 else group_units(term, split, tip_unit) for term in terms]
        limits = retargeter.limits.to(dtype).double().numpy()
        return cls(
            tree,
            float_terms(terms, tree.tip_frame.shape[0], groups),
            limits[:, 0].copy(),
            limits[:, 1].copy(),
            retargeter.held.numpy().copy(),
            FloatUnits.of(split),
            np.array(retargeter.objective.keypoints, dtype=np.int64),
            settings,
            np.dtype(str(dtype).removeprefix("torch.")),
        )

    def solve(self, target: np.ndarray, weight: np.ndarray, previous: np.ndarray) -> tuple[np.ndarray, bool]:
        """The joints ``(D,)`` (in ``dtype``) of a frame with the objective's ``target`` ``(G, 3)`` and ``weight``
        ``(G,)``, started from ``previous`` ``(D,)`` and pulled toward it, and whether the solver converged."""
        link, *temporal = self.terms
        link.target[...] = target
        link.weight[...] = weight
        for term in temporal:  # the JointResidual toward the previous solution
            term.target[...] = previous
        start = previous.astype(np.float64)
        theta, _, _, converged, _, _ = solve_floats(
            self.tree, self.terms, start, self.lower, self.upper, self.held, self.settings, self.units
        )
        return theta.astype(self.dtype), all(converged)
