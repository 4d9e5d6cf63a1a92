"""The few-target path of ``solve_dls`` on the paper's planar fingers: at most ``FLOAT_MAX_SAMPLES`` samples of a
``PlanarFingers`` (``CoupledFinger``, ``PlanarHand``, learnable or not) on the CPU, by the one-sample core on NumPy.

A controller or a simulator step calls IK one target at a time, where the batched loop's cost is per-op torch
overhead. Here each sample's F fingers are one problem of the core's float path (``least_squares_floats.
solve_floats``) on the finger's ``to_tree()`` (its kinematics as generated straight-line code, ``float_tree``:
the same fingertips (x, y, 0) and Jacobian as ``planar_model.PlanarTips``), one unit per finger, with the batched
path's settings (``planar_model.planar_core_settings``), its start (``dls.default_initial``'s ray-pointing
posture, on floats) and its statuses. What does not change per geometry, limits and dtype (``_Constants``) is kept.
tests/test_solve_dls.py compares the two paths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..finger import PlanarFingers
from ..status import Status
from ..workspace.constants import FingerConstants
from .dls_settings import DLSSettings
from .implicit import _traced, nothing_traced
from .least_squares import FLOAT_MAX_SAMPLES
from .least_squares_floats import FloatTree, _Units, float_tree, solve_floats, tip_term
from .least_squares_problem import Units
from .lm import limits_in
from .planar_model import default_bend, planar_core_settings
from .scalar import tensor_of

__all__ = ["serves_few", "solve_planar_few"]

_SOLVED, _UNREACHABLE, _LOCAL_MINIMUM, _NOT_CONVERGED, _INVALID = (
    int(status)
    for status in (Status.SOLVED, Status.UNREACHABLE, Status.LOCAL_MINIMUM, Status.NOT_CONVERGED, Status.INVALID)
)
_KEPT = 16
"""The most ``_Constants`` kept (all are dropped when it is reached)."""


@dataclass(frozen=True)
class _Constants:
    """A finger's arrays for the few-target path in one dtype of the targets (float64 numbers).

    Attributes:
        geometry, limits, version: the ``FingerConstants`` and the limits tensor they were made from, and its
            version counter (``_constants`` rebuilds when one changes).
        fingers: F; tree: the float kinematics of ``finger.to_tree()`` (D = 2 F joints, F tips).
        lower, upper: ``(D,)`` ``lm.limits_in`` of the dtype; zero: D floats, 0 projected onto them (an invalid
            finger's joints); held: ``(D,)`` all False (no joint held throughout).
        bend, bend_turn: F floats, ``default_initial``'s theta2 and the direction of the tip at (0, theta2).
        units, group_unit: the core's units (one per finger) and each tip's unit (None for one finger).
        rounding: the NumPy type of the dtype where it is not float64 (the joints are rounded to it), else None.
    """

    geometry: FingerConstants
    limits: Tensor
    version: int
    fingers: int
    tree: FloatTree
    lower: np.ndarray
    upper: np.ndarray
    zero: list[float]
    held: np.ndarray
    bend: list[float]
    bend_turn: list[float]
    units: _Units
    group_unit: np.ndarray | None
    rounding: type | None


_cache: dict[tuple[int, torch.dtype], tuple[PlanarFingers, _Constants]] = {}


def _constants(finger: PlanarFingers, geometry: FingerConstants, dtype: torch.dtype) -> _Constants:
    """The ``_Constants`` of ``finger`` in ``dtype``, kept while its geometry and limits are unchanged."""
    key = (id(finger), dtype)
    found = _cache.get(key)
    limits = finger.limits
    if found is not None:
        kept_finger, constants = found
        if (
            kept_finger is finger
            and constants.geometry is geometry
            and constants.limits is limits
            and constants.version == limits._version
        ):
            return constants
    tree = float_tree(finger.to_tree().double())
    assert tree is not None  # a fixed coupling: the tree of a snapshot of the geometry
    flat = limits_in(limits, dtype).double().numpy()
    lower, upper = np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1])
    with torch.no_grad():
        bend, tip = default_bend(finger, dtype)
    fingers = geometry.coupling.numel()
    constants = _Constants(
        geometry=geometry,
        limits=limits,
        version=limits._version,
        fingers=fingers,
        tree=tree,
        lower=lower,
        upper=upper,
        zero=np.minimum(np.maximum(0.0, lower), upper).tolist(),
        held=np.zeros(2 * fingers, dtype=bool),
        bend=bend.double().reshape(fingers).tolist(),
        bend_turn=torch.atan2(tip[..., 1], tip[..., 0]).double().reshape(fingers).tolist(),
        units=_Units.of(Units.of([joint // 2 for joint in range(2 * fingers)], torch.device("cpu"))),
        group_unit=None if fingers == 1 else np.arange(fingers),
        rounding=None if dtype == torch.float64 else type(torch.empty((), dtype=dtype).numpy()),
    )
    if len(_cache) >= _KEPT:
        _cache.clear()
    _cache[key] = (finger, constants)
    return constants


def serves_few(finger: object, targets: Tensor, initial: Tensor | None) -> bool:
    """Whether the few-target path serves: a ``PlanarFingers``, at most ``FLOAT_MAX_SAMPLES`` samples on the CPU,
    no ``torch.func`` transform or forward-mode AD on the inputs."""
    if not (isinstance(finger, PlanarFingers) and targets.is_cpu):
        return False
    if targets.numel() > FLOAT_MAX_SAMPLES * math.prod(finger.event_shape):
        return False
    return nothing_traced() or not any(_traced(value) for value in (targets, initial) if value is not None)


def solve_planar_few(
    finger: PlanarFingers,
    geometry: FingerConstants,
    targets: Tensor,
    initial: Tensor | None,
    settings: DLSSettings,
    tolerance: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor, bool]:
    """theta, error, iterations and status of detached checked ``targets`` ``(..., *event_shape)`` (``serves_few``)
    from ``initial`` (or the default start; a row with a non-finite entry gets it), one start each: the batched
    path's (``dls._solve_batched`` with one start) on floats; and whether some finger is left LOCAL_MINIMUM or
    NOT_CONVERGED. ``geometry``: the finger's ``FingerConstants``. The layer around the core runs on Python floats
    (a few numbers: cheaper than NumPy's or torch's calls on them)."""
    dtype, device = targets.dtype, targets.device
    constants = _constants(finger, geometry, dtype)
    fingers = constants.fingers
    points = targets.reshape(-1, 2).tolist()
    starts = None if initial is None else initial.reshape(-1, 2).tolist()
    count = len(points) // fingers
    core = planar_core_settings(settings, dtype)
    tree, lower, upper = constants.tree, constants.lower, constants.upper
    rounding = constants.rounding
    thetas: list[float] = []
    errors: list[float] = []
    counts: list[int] = []
    statuses: list[int] = []
    unsolved = []  # the fingers left above the tolerance (their index)
    for row in range(count):
        goal, weight, start, finite = [], [], [], []
        for finger_index in range(fingers):
            index = row * fingers + finger_index
            x, y = points[index]
            valid = math.isfinite(x) and math.isfinite(y)
            finite.append(valid)
            goal.append((x, y, 0.0) if valid else (0.0, 0.0, 0.0))
            weight.append(1.0 if valid else 0.0)
            chosen = None if starts is None else starts[index]
            if not valid:  # an invalid finger rests at 0 projected onto the limits (no residual moves it)
                start += constants.zero[2 * finger_index : 2 * finger_index + 2]
            elif chosen is not None and math.isfinite(chosen[0]) and math.isfinite(chosen[1]):
                start += chosen  # projected by the core
            else:  # dls.default_initial: theta1 turns the tip of (0, bend) onto the target's ray
                turn = math.atan2(y, x) - constants.bend_turn[finger_index]
                start += (math.atan2(math.sin(turn), math.cos(turn)), constants.bend[finger_index])
        term = tip_term(np.array(goal), np.array(weight), tolerance, constants.group_unit)
        solution = solve_floats(tree, [term], np.array(start), lower, upper, constants.held, core, constants.units)
        theta, tips = solution.theta, solution.tips
        if rounding is not None:  # the joints returned in the targets' dtype (inside its limits): measured there
            theta = theta.astype(rounding).astype(np.float64)
            tips = tree.tips(theta)
        thetas += theta.tolist()
        for finger_index, ((tip_x, tip_y, _), (x, y, _), valid, converged) in enumerate(
            zip(tips.tolist(), goal, finite, solution.converged, strict=True)
        ):
            if not valid:
                errors.append(math.inf)
                counts.append(0)
                statuses.append(_INVALID)
                continue
            error = math.sqrt((tip_x - x) * (tip_x - x) + (tip_y - y) * (tip_y - y))
            errors.append(error)
            counts.append(solution.iterations)
            if error <= tolerance:
                statuses.append(_SOLVED)
            else:
                statuses.append(_LOCAL_MINIMUM if converged else _NOT_CONVERGED)
                unsolved.append(row * fingers + finger_index)
    shape = targets.shape[:-1]
    if unsolved:  # proven outside the workspace inside the limits
        reachable = finger.is_reachable(targets).reshape(-1).tolist()
        for index in unsolved:
            if not reachable[index]:
                statuses[index] = _UNREACHABLE
    retry = any(statuses[index] != _UNREACHABLE for index in unsolved)
    return (
        tensor_of(thetas, dtype, targets.shape, device),
        tensor_of(errors, dtype, shape, device),
        tensor_of(counts, torch.int32, shape, device),
        tensor_of(statuses, torch.int8, shape, device),
        retry,
    )
