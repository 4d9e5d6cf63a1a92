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

__all__ = ["serves_few", "solve_planar_few"]

_KEPT = 16
"""The most ``_Constants`` kept (all are dropped when it is reached)."""


@dataclass(frozen=True)
class _Constants:
    """A finger's arrays for the few-target path in one dtype of the targets (float64 numbers).

    Attributes:
        geometry, limits, version: the ``FingerConstants`` and the limits tensor they were made from, and its
            version counter (``_constants`` rebuilds when one changes).
        tree: the float kinematics of ``finger.to_tree()`` (D = 2 F joints, F tips).
        lower, upper: ``(D,)`` ``lm.limits_in`` of the dtype; zero: ``(D,)`` 0 projected onto them (an invalid
            finger's joints).
        bend, bend_turn: ``(F,)`` ``dls.default_initial``'s theta2 and the direction of the tip at (0, theta2).
        units, group_unit: the core's units (one per finger) and each tip's unit (None for one finger).
    """

    geometry: FingerConstants
    limits: Tensor
    version: int
    tree: FloatTree
    lower: np.ndarray
    upper: np.ndarray
    zero: np.ndarray
    bend: np.ndarray
    bend_turn: np.ndarray
    units: _Units
    group_unit: np.ndarray | None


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
        tree=tree,
        lower=lower,
        upper=upper,
        zero=np.minimum(np.maximum(0.0, lower), upper),
        bend=bend.double().reshape(fingers).numpy(),
        bend_turn=torch.atan2(tip[..., 1], tip[..., 0]).double().reshape(fingers).numpy(),
        units=_Units.of(Units.of([joint // 2 for joint in range(2 * fingers)], torch.device("cpu"))),
        group_unit=None if fingers == 1 else np.arange(fingers),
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
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """theta, error, iterations and status of detached checked ``targets`` ``(..., *event_shape)`` (``serves_few``)
    from ``initial`` (or the default start; a row with a non-finite entry gets it), one start each: the batched
    path's (``dls._solve_batched`` with one start) on floats. ``geometry``: the finger's ``FingerConstants``."""
    dtype = targets.dtype
    constants = _constants(finger, geometry, dtype)
    fingers, dof = constants.bend.shape[0], constants.lower.shape[0]
    batch = targets.shape[: targets.dim() - len(finger.event_shape)]
    count = math.prod(batch)
    given = targets.numpy().astype(np.float64, copy=False).reshape(count, fingers, 2)
    finite = np.isfinite(given).all(-1)  # (N, F)
    every_finite = bool(finite.all())
    goal = np.zeros((count, fingers, 3))
    goal[..., :2] = given if every_finite else np.where(finite[..., None], given, 0.0)
    # the start: the caller's where finite (projected by the core), else the ray-pointing default
    theta1 = np.arctan2(goal[..., 1], goal[..., 0]) - constants.bend_turn
    default = np.stack((np.arctan2(np.sin(theta1), np.cos(theta1)), np.broadcast_to(constants.bend, theta1.shape)), -1)
    start = np.minimum(np.maximum(default.reshape(count, dof), constants.lower), constants.upper)
    if initial is not None:
        chosen = initial.numpy().astype(np.float64, copy=False).reshape(count, fingers, 2)
        start = np.where(np.isfinite(chosen).all(-1, keepdims=True), chosen, start.reshape(count, fingers, 2))
        start = start.reshape(count, dof)
    if not every_finite:  # an invalid finger rests at 0 projected onto the limits (no residual moves it)
        start = np.where(np.repeat(finite, 2, -1), start, constants.zero)
    weight = finite.astype(np.float64)
    core = planar_core_settings(settings, dtype)
    tree, held = constants.tree, np.zeros(dof, dtype=bool)
    theta = np.empty((count, dof))
    iterations = np.zeros((count, fingers), dtype=np.int32)
    converged = np.zeros((count, fingers), dtype=bool)
    tips = np.zeros((count, fingers, 3))
    for row in range(count):
        term = tip_term(goal[row], weight[row], tolerance, constants.group_unit)
        solution = solve_floats(tree, [term], start[row], constants.lower, constants.upper, held, core, constants.units)
        theta[row], iterations[row], converged[row], tips[row] = (
            solution.theta,
            solution.iterations,
            solution.converged,
            solution.tips,
        )
    if dtype != torch.float64:  # the joints returned in the targets' dtype (inside its limits): measured there
        theta = theta.astype(torch.empty((), dtype=dtype).numpy().dtype).astype(np.float64)
        tips = np.stack([tree.tips(row) for row in theta]) if count else tips
    difference = tips[..., :2] - given
    error = np.sqrt(np.square(difference).sum(-1))  # (N, F)
    solved = error <= tolerance
    status = np.where(solved, int(Status.SOLVED), int(Status.NOT_CONVERGED)).astype(np.int8)
    status[~solved & converged] = int(Status.LOCAL_MINIMUM)
    error = np.where(finite, error, math.inf)
    iterations = np.where(finite, iterations, 0).astype(np.int32)
    status[~finite] = int(Status.INVALID)
    shape = batch + finger.event_shape[:-1]
    status_tensor = torch.from_numpy(status.reshape(shape))
    unsolved = finite & ~solved
    if unsolved.any():  # proven outside the workspace inside the limits
        reachable = finger.is_reachable(targets).reshape(count, fingers).numpy()
        status_tensor.view(count, fingers)[torch.from_numpy(unsolved & ~reachable)] = Status.UNREACHABLE
    return (
        torch.from_numpy(theta.reshape(*shape, 2)).to(dtype),
        torch.from_numpy(error.reshape(shape)).to(dtype),
        torch.from_numpy(iterations.reshape(shape)),
        status_tensor,
    )
