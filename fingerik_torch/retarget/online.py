"""One online frame on NumPy arrays: ``Retargeter.step``'s keypoints in, its joints out, without torch ops.

An online retargeter solves one small problem per frame, where the cost of a frame in torch is per-op
overhead (the objective's quantities, the terms, the solver's set-up) around a NumPy iteration.
``FrameProblem.of`` builds a frame's problem once: the objective's terms and the temporal term as the arrays
of ``least_squares_floats`` (``float_terms``), the tree, the limits, the held joints and the units, exactly
as ``solve_least_squares`` would for one sample. ``solve`` then moves the objective's state (DexPilot's
hysteresis, ``Objective.advance`` on arrays), writes the frame's targets and weights (``Objective.targets``)
and the previous solution into those arrays and runs the same iteration (``solve_floats``) as
``solve_least_squares`` runs for a few samples: the same answers.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor

from ..solve.least_squares import LeastSquaresSettings, units_of
from ..solve.least_squares_floats import FloatTree, FloatUnits, float_terms, float_tree, solve_floats
from ..solve.least_squares_problem import group_units, tip_units
from .objective import Objective

__all__ = ["FrameProblem", "FrameSolution", "OnlineState", "as_array", "as_tensor"]


@dataclass
class OnlineState:
    """``Retargeter.step``'s state between frames of keypoints of ``dtype``: ``previous`` ``(D,)`` the last solution
    (the initial joints before the first frame), ``hysteresis`` ``(1, P)`` the objective's state (None where it
    keeps none), ``filtered`` ``(D,)`` the low-pass filter's last output (None before the first solved frame).
    Each is what the last solved frame's path left: a tensor on the tensor path (with its graph where the frame
    carried a gradient), a NumPy array on the array path; ``as_tensor`` and ``as_array`` read either."""

    dtype: torch.dtype
    previous: Tensor | np.ndarray
    hysteresis: Tensor | np.ndarray | None
    filtered: Tensor | np.ndarray | None

    def output(self) -> Tensor:
        """``(D,)`` what ``step`` returns on a frame it does not solve: its last output."""
        return as_tensor(self.previous if self.filtered is None else self.filtered)


def as_tensor(value: Tensor | np.ndarray) -> Tensor:
    """``value`` as a tensor (an array's memory shared)."""
    return torch.from_numpy(value) if isinstance(value, np.ndarray) else value


def as_array(value: Tensor | np.ndarray) -> np.ndarray:
    """``value`` as a NumPy array (a tensor detached, its memory shared)."""
    return value if isinstance(value, np.ndarray) else value.detach().numpy()


@dataclass
class FrameProblem:
    """A retargeter's frame as arrays (module docstring), for keypoints of one dtype.

    Attributes:
        objective: the retargeter's objective.
        tree: the retargeter's tree as arrays; where the objective's residuals are vectors between links (no
            more than the links), its outputs are those vectors (``FloatTree.of``), the link term's groups those
            in order.
        terms: the objective's ``LinkResidual`` then (with a temporal term) the ``JointResidual``, as arrays.
        lower, upper: ``(D,)`` the limits in the keypoints' dtype, as float64; held: ``(D,)`` bool.
        units: the problem's units.
        used: the keypoints the objective reads.
        settings: the retargeter's solver settings.
        dtype: the keypoints' NumPy dtype: answers are rounded to it, as the tensor path's are.
    """

    objective: Objective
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
        link, *rest = terms
        if link.origin is not None:
            # the tree's outputs are the vectors, the term's groups those in order: no index differences per
            # evaluation, where the vectors are no more than the tips or the generated Gauss-Newton function
            # serves them (the generated code grows with its outputs, NumPy's products with the vectors' rows)
            vectors = tuple(zip(link.task.tolist(), link.origin.tolist(), strict=True))
            between = cast(FloatTree, float_tree(model, vectors))
            if len(vectors) <= tree.tip_frame.shape[0] or between.generated:
                tree = between
                terms = [replace(link, task=torch.arange(len(vectors)), origin=None), *rest]
        limits = retargeter.limits.to(dtype).double().numpy()
        return cls(
            retargeter.objective,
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

    def solve(self, human: np.ndarray, state: np.ndarray | None, previous: np.ndarray) -> FrameSolution:
        """One frame: keypoints ``human`` ``(21, 3)`` (those the objective reads finite), the objective's ``state``
        ``(1, P)`` before it (None where it keeps none), started from ``previous`` ``(D,)`` and pulled toward it."""
        frame = human[None]
        if state is not None:
            state = self.objective.advance(frame, _ONE_VALID, state)
        target, weight = self.objective.targets(frame, state)  # (1, G, 3), (1, G)
        link, *temporal = self.terms
        link.target[...] = target
        link.weight[...] = weight
        for term in temporal:  # the JointResidual toward the previous solution
            term.target[...] = previous
        solution = solve_floats(
            self.tree,
            self.terms,
            previous.astype(np.float64),
            self.lower,
            self.upper,
            self.held,
            self.settings,
            self.units,
        )
        return FrameSolution(
            solution.theta.astype(self.dtype), solution.cost, solution.iterations, all(solution.converged), state
        )


@dataclass
class FrameSolution:
    """``FrameProblem.solve``'s answer: the joints ``theta`` ``(D,)`` in the keypoints' dtype, the cost, the solver's
    iterations, whether it converged, and the objective's ``state`` ``(1, P)`` after the frame (or None)."""

    theta: np.ndarray
    cost: float
    iterations: int
    converged: bool
    state: np.ndarray | None


_ONE_VALID = np.ones(1, dtype=bool)
"""The validity of the one frame that ``FrameProblem.solve`` solves."""
