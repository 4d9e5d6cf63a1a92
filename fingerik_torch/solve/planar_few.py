"""The few-target path of ``solve_dls`` on the paper's planar fingers: at most ``FEW_FINGERS_MAX`` fingertips of a
``PlanarFingers`` (``CoupledFinger``, ``PlanarHand``, learnable or not) on the CPU, by the one-sample core on NumPy.

A controller or a simulator step calls IK one target at a time, where the batched loop's cost is per-op torch
overhead. Here the fingers of the samples are the units of one problem of the core's float path
(``least_squares_floats.solve_floats``): up to ``STACKED_FINGERS`` fingers at once, each a unit with its own
damping, acceptance and stopping (no joint moves two fingers), on the float kinematics of the finger's
``to_tree()`` repeated once per sample (``_stacked``: the fingertips (x, y, 0) and Jacobian of
``planar_model.PlanarTips``, as generated straight-line code), with the batched path's settings
(``planar_model.planar_core_settings``), its start (``planar_model.default_initial``'s ray-pointing posture, on
floats) and its statuses; a finger reports the iterations of its own unit, as the batched
core does. A call's last problem is padded to a power of two of samples with fingers of weight 0 (met at once,
never stepped), so that few trees are compiled; they are kept per geometry (``_trees``). What does not change per
geometry, limits and dtype (``_Constants``) is kept while the finger's tensors are unchanged. A call whose finger
already has its constants kept passes one cheap test instead of the checks (``plain_constants``: plain CPU tensors
of the expected shapes and dtype, no gradient to attach, no ``torch.func`` transform); any other call goes through
``solve_dls``'s checks, which name what is wrong.
tests/test_solve_dls.py compares the two paths.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from .._checks import nothing_traced
from ..finger import PlanarFingers
from ..result import default_tolerance
from ..status import Status
from ..workspace.constants import FingerConstants
from .dls_settings import DLSSettings
from .float_code import compile_kinematics
from .implicit import _traced
from .least_squares_floats import FloatTree, _Units, solve_floats, tip_term
from .least_squares_problem import LeastSquaresSettings, Units
from .lm import limits_in
from .planar_model import default_bend, finger_tree, planar_core_settings
from .scalar import tensor_of

__all__ = ["FEW_FINGERS_MAX", "STACKED_FINGERS", "PlanarFew", "constants_of", "plain_constants", "solve_planar_few"]

FEW_FINGERS_MAX = 128
"""The most fingertips (samples times fingers) ``solve_dls`` solves on floats; beyond, the batched loop. Measured
(one thread, random reachable targets of a finger or a 4-finger hand, this constant set to a million against 0):
the floats take 0.1-0.35x the batched loop's time at 16 to 64 fingertips, 0.6-0.7x at 128, 1.0-1.2x at 256."""
STACKED_FINGERS = 16
"""The most fingers of one float problem (whole samples of a hand, a power of two of them; at least one sample).
Measured (one thread, random reachable targets, this constant at 8, 16, 32 and 64): 16 takes 0.90-0.93x the
time of 8 at 16 to 256 fingertips of a finger or a 4-finger hand, 32 the time of 8, 64 up to 1.9x (a problem
iterates until its last unit stops, and compiling its kinematics grows faster than its fingers)."""
_SOLVED, _UNREACHABLE, _LOCAL_MINIMUM, _NOT_CONVERGED, _INVALID = (
    int(status)
    for status in (Status.SOLVED, Status.UNREACHABLE, Status.LOCAL_MINIMUM, Status.NOT_CONVERGED, Status.INVALID)
)
_KEPT = 16
"""The most ``_Constants`` kept (all are dropped when it is reached)."""


@dataclass(frozen=True)
class _Problem:
    """The float problem of ``copies`` samples: the tree of the finger repeated, its limits ``(copies D,)`` in the
    dtype (``lm.limits_in``), its joints held throughout (none), its units (one per finger) and each tip's unit
    (None for one finger)."""

    tree: FloatTree
    lower: np.ndarray
    upper: np.ndarray
    held: np.ndarray
    units: _Units
    group_unit: np.ndarray | None


@dataclass(frozen=True)
class _Constants:
    """A finger's numbers for the few-target path in one dtype of the targets (float64 numbers).

    Attributes:
        values: the finger's ``geometry_values`` when they were made (``_kept`` finds the constants while they
            are unchanged); parameters: its parameters (a gradient to attach where one requires grad).
        event: the finger's ``event_shape``; fingers: F; samples: the samples of one float problem.
        tolerance: ``result.default_tolerance`` of the dtype and the finger's farthest reach (r_max).
        lower, upper, zero: D floats, ``lm.limits_in`` of the dtype and 0 projected onto them (an invalid
            finger's joints); bend, bend_turn: F floats, ``default_initial``'s theta2 and the direction of the
            tip at (0, theta2); coupling: F floats, lambda in the dtype (theta3 = lambda theta2, eq. 4).
        rounding: the NumPy type of the dtype where it is not float64 (the joints are rounded to it), else None.
        shape: the geometry's values (``_trees``' key); problems: the ``_Problem`` of each number of samples (a power
            of two), made at first use.
    """

    values: list[object] | None
    parameters: tuple[Tensor, ...]
    event: tuple[int, ...]
    fingers: int
    samples: int
    tolerance: float
    lower: list[float]
    upper: list[float]
    zero: list[float]
    bend: list[float]
    bend_turn: list[float]
    coupling: list[float]
    rounding: np.dtype | None
    shape: tuple[float, ...]
    problems: dict[int, _Problem] = field(default_factory=dict, compare=False, repr=False)

    def problem(self, finger: PlanarFingers, copies: int) -> _Problem:
        """The ``_Problem`` of ``copies`` samples of ``finger`` (kept)."""
        found = self.problems.get(copies)
        if found is None:
            bounds = np.array(self.lower * copies), np.array(self.upper * copies)
            units = Units.of([joint // 2 for joint in range(2 * self.fingers * copies)], torch.device("cpu"))
            found = self.problems[copies] = _Problem(
                _tree(finger, self.shape, copies),
                *bounds,
                np.zeros(2 * self.fingers * copies, dtype=bool),
                _Units.of(units),
                None if self.fingers * copies == 1 else np.arange(self.fingers * copies),
            )
        return found


_trees: dict[tuple[tuple[float, ...], int], FloatTree] = {}
"""The float kinematics of ``copies`` > 1 samples of a geometry (its values; the tree does not depend on the
limits), kept across fingers of that geometry: compiling one costs milliseconds (``_KEPT`` at most, all dropped
when it is reached)."""


def _tree(finger: PlanarFingers, shape: tuple[float, ...], copies: int) -> FloatTree:
    """The float kinematics of ``copies`` samples of ``finger`` (its geometry's values ``shape``): the one sample's
    (``planar_model.finger_tree``), ``_stacked`` for more."""
    if copies == 1:
        return finger_tree(finger, shape)
    found = _trees.get((shape, copies))
    if found is None:
        found = _stacked(finger_tree(finger, shape), copies)
        if len(_trees) >= _KEPT:
            _trees.clear()
        _trees[shape, copies] = found
    return found


_cache: dict[tuple[int, torch.dtype], tuple[PlanarFingers, _Constants]] = {}


def _kept(finger: PlanarFingers, dtype: torch.dtype) -> _Constants | None:
    """The kept ``_Constants`` of ``finger`` in ``dtype`` while its tensors hold the values they were made from and
    it stays on the CPU (else None). By value: a gradient check perturbs a parameter through ``.data``, which no
    version counter sees."""
    found = _cache.get((id(finger), dtype))
    if found is None or found[0] is not finger:
        return None
    constants = found[1]
    values = finger.geometry_values()
    if values is None or values[0] != "cpu" or values != constants.values:
        return None
    return constants


def constants_of(finger: PlanarFingers, geometry: FingerConstants, dtype: torch.dtype) -> _Constants:
    """The ``_Constants`` of ``finger`` (its ``FingerConstants`` ``geometry``) in ``dtype``, kept while its tensors are
    unchanged."""
    found = _kept(finger, dtype)
    if found is not None:
        return found
    flat = limits_in(finger.limits, dtype).double().numpy()
    lower, upper = flat[:, 0].tolist(), flat[:, 1].tolist()
    with torch.no_grad():
        bend, tip = default_bend(finger, dtype)
    fingers = geometry.coupling.numel()
    constants = _Constants(
        values=finger.geometry_values(),
        parameters=tuple(finger.parameters()),
        event=tuple(finger.event_shape),
        fingers=fingers,
        samples=1 << (max(1, STACKED_FINGERS // fingers).bit_length() - 1),
        tolerance=default_tolerance(dtype, max(r_max for _, _, r_max in geometry.reach_floats)),
        lower=lower,
        upper=upper,
        zero=[min(max(0.0, low), high) for low, high in zip(lower, upper, strict=True)],
        bend=bend.double().reshape(fingers).tolist(),
        bend_turn=torch.atan2(tip[..., 1], tip[..., 0]).double().reshape(fingers).tolist(),
        coupling=geometry.coupling.to(dtype).double().reshape(fingers).tolist(),
        rounding=None if dtype == torch.float64 else torch.empty((), dtype=dtype).numpy().dtype,
        shape=(*geometry.lengths.reshape(-1).tolist(), *geometry.coupling.reshape(-1).tolist()),
    )
    if len(_cache) >= _KEPT:
        _cache.clear()
    _cache[id(finger), dtype] = (finger, constants)
    return constants


def _stacked(base: FloatTree, copies: int) -> FloatTree:
    """``base`` repeated ``copies`` times side by side: its joints, tips and independent joints once per copy, each
    copy its own (a block-diagonal coupling), compiled as one tree (``float_code.compile_kinematics``)."""
    joints, tips, dof, vectors = base.code.parts
    assert vectors is None
    moving = len(joints)
    stacked_joints = []
    for copy in range(copies):
        for joint in joints:
            coupling = np.zeros(copies * dof)
            coupling[copy * dof : (copy + 1) * dof] = joint.coupling
            parent = joint.parent + copy * moving if joint.parent >= 0 else -1
            stacked_joints.append(dataclasses.replace(joint, parent=parent, coupling=coupling))
    stacked_tips = [
        (frame + copy * moving if frame >= 0 else -1, offset) for copy in range(copies) for frame, offset in tips
    ]
    root = copies * moving  # a tip fixed to the root: frame n
    tip_frame = np.concatenate(
        [np.where(base.tip_frame == moving, root, base.tip_frame + copy * moving) for copy in range(copies)]
    )
    eye = np.eye(copies)
    return FloatTree(
        compile_kinematics(stacked_joints, stacked_tips, copies * dof),
        np.kron(eye, base.matrix),
        tip_frame,
        np.kron(eye, base.above),
        True,
    )


def serves_few(finger: object, targets: Tensor, initial: Tensor | None) -> bool:
    """Whether the few-target path serves: a ``PlanarFingers``, at most ``FEW_FINGERS_MAX`` fingertips on the CPU,
    no ``torch.func`` transform or forward-mode AD on the inputs."""
    if not (isinstance(finger, PlanarFingers) and targets.is_cpu):
        return False
    if targets.numel() > 2 * FEW_FINGERS_MAX:
        return False
    return nothing_traced() or not any(_traced(value) for value in (targets, initial) if value is not None)


def plain_constants(finger: PlanarFingers, targets: object, initial: object) -> _Constants | None:
    """The kept ``_Constants`` of ``finger`` in the targets' dtype where one cheap test shows that ``solve_dls``'s
    checks would pass the inputs unchanged, ``serves_few`` serve them and no gradient is to be attached: constants
    an earlier call kept (a CPU finger, its tensors unchanged), ``targets`` a plain CPU tensor ``(..., *event_shape)``
    of at most ``FEW_FINGERS_MAX`` fingertips that requires no grad, ``initial`` None or a plain CPU tensor of the
    targets' shape and dtype, no parameter of the finger requiring grad under grad mode, no ``torch.func``
    transform or forward-mode AD level. Else None."""
    if type(targets) is not Tensor:
        return None
    constants = _kept(finger, targets.dtype)
    if constants is None or not targets.is_cpu or targets.numel() > 2 * FEW_FINGERS_MAX:
        return None
    event = constants.event
    if targets.shape[targets.dim() - len(event) :] != event or targets.dim() < len(event):
        return None
    if initial is not None and not (
        type(initial) is Tensor and initial.dtype == targets.dtype and initial.is_cpu and initial.shape == targets.shape
    ):
        return None
    if torch.is_grad_enabled() and (
        targets.requires_grad
        or (initial is not None and initial.requires_grad)
        or any(parameter.requires_grad for parameter in constants.parameters)
    ):
        return None
    return constants if nothing_traced() else None


class PlanarFew:
    """What ``solve_planar_few`` returns: theta, the full joints (theta1, theta2, lambda theta2 per finger), the
    error, the iterations and the status as tensors of the targets' batch (``IKResult``'s), and whether a finger
    left unsolved is not proven unreachable (a restart may help)."""

    __slots__ = ("error", "iterations", "joints", "retry", "status", "theta")

    def __init__(
        self, theta: Tensor, joints: Tensor, error: Tensor, iterations: Tensor, status: Tensor, retry: bool
    ) -> None:
        self.theta, self.joints, self.error, self.iterations, self.status = theta, joints, error, iterations, status
        self.retry = retry


_kept_settings: dict[tuple[int, torch.dtype], tuple[DLSSettings, LeastSquaresSettings]] = {}


def _core_settings(settings: DLSSettings, dtype: torch.dtype) -> LeastSquaresSettings:
    """``planar_core_settings`` of the CPU's chunk, kept per ``settings`` object (``DLSSettings.of`` keeps those per
    options: a tracking loop's calls share one; hashing the settings costs more than this look-up)."""
    key = (id(settings), dtype)
    found = _kept_settings.get(key)
    if found is not None and found[0] is settings:
        return found[1]
    if len(_kept_settings) >= 64:
        _kept_settings.clear()
    core = planar_core_settings(settings, dtype)
    _kept_settings[key] = (settings, core)
    return core


def solve_planar_few(
    finger: PlanarFingers,
    constants: _Constants,
    targets: Tensor,
    initial: Tensor | None,
    settings: DLSSettings,
    tolerance: float,
) -> PlanarFew:
    """``solve_dls``'s answer for detached checked ``targets`` ``(..., *event_shape)`` (``serves_few``) from
    ``initial`` (or the default start; a row with a non-finite entry gets it), one start each: the batched path's
    statuses (UNREACHABLE by ``finger.is_reachable`` where a finger is left unsolved) in the targets' dtype."""
    dtype, device = targets.dtype, targets.device
    fingers, samples = constants.fingers, constants.samples
    points = targets.reshape(-1, 2).tolist()
    starts = None if initial is None else initial.reshape(-1, 2).tolist()
    count = len(points) // fingers
    core = _core_settings(settings, dtype)
    rounding, zero, bend, bend_turn = constants.rounding, constants.zero, constants.bend, constants.bend_turn
    thetas: list[float] = []
    errors: list[float] = []
    counts: list[int] = []
    statuses: list[int] = []
    unsolved = []  # the fingers left above the tolerance (their index)
    for first in range(0, count, samples):
        real = min(samples, count - first) * fingers  # the fingers of these samples, then padding
        copies = 1 << (real // fingers - 1).bit_length()  # a power of two: few problems to compile
        problem = constants.problem(finger, copies)
        goal, weight, start, finite = [], [], [], []
        for index in range(first * fingers, first * fingers + copies * fingers):
            own = index % fingers
            x, y = points[index] if index < len(points) else (math.nan, math.nan)
            valid = math.isfinite(x) and math.isfinite(y)
            finite.append(valid)
            goal.append((x, y, 0.0) if valid else (0.0, 0.0, 0.0))
            weight.append(1.0 if valid else 0.0)
            chosen = None if starts is None or index >= len(points) else starts[index]
            if not valid:  # an invalid finger (or padding) rests at 0 projected onto the limits (no residual moves it)
                start += zero[2 * own : 2 * own + 2]
            elif chosen is not None and math.isfinite(chosen[0]) and math.isfinite(chosen[1]):
                start += chosen  # projected by the core
            else:  # default_initial: theta1 turns the tip of (0, bend) onto the target's ray
                turn = math.atan2(y, x) - bend_turn[own]
                start += (math.atan2(math.sin(turn), math.cos(turn)), bend[own])
        term = tip_term(np.array(goal), np.array(weight), tolerance, problem.group_unit)
        solution = solve_floats(
            problem.tree, [term], np.array(start), problem.lower, problem.upper, problem.held, core, problem.units
        )
        theta, tips = solution.theta, solution.tips
        if rounding is not None:  # the joints returned in the targets' dtype (inside its limits): measured there
            theta = theta.astype(rounding).astype(np.float64)
            tips = problem.tree.tips(theta)
        thetas += theta.tolist()[: 2 * real]
        stepped = solution.unit_iterations
        for unit, ((tip_x, tip_y, _), (x, y, _), valid, converged) in enumerate(
            zip(tips.tolist()[:real], goal, finite, solution.converged, strict=False)
        ):
            if not valid:
                errors.append(math.inf)
                counts.append(0)
                statuses.append(_INVALID)
                continue
            error = math.sqrt((tip_x - x) * (tip_x - x) + (tip_y - y) * (tip_y - y))
            errors.append(error)
            counts.append(stepped[unit])  # the finger's own iterations
            if error <= tolerance:
                statuses.append(_SOLVED)
            else:
                statuses.append(_LOCAL_MINIMUM if converged else _NOT_CONVERGED)
                unsolved.append(first * fingers + unit)
    shape = targets.shape[:-1]
    if unsolved:  # proven outside the workspace inside the limits
        reachable = finger.is_reachable(targets).reshape(-1).tolist()
        for index in unsolved:
            if not reachable[index]:
                statuses[index] = _UNREACHABLE
    coupling = constants.coupling
    joints: list[float] = []  # theta1, theta2, lambda theta2 (eq. 4; two floats of the dtype: rounded once)
    for index in range(len(errors)):
        theta1, theta2 = thetas[2 * index], thetas[2 * index + 1]
        joints += (theta1, theta2, coupling[index % fingers] * theta2)
    return PlanarFew(
        tensor_of(thetas, dtype, targets.shape, device),
        tensor_of(joints, dtype, (*shape, 3), device),
        tensor_of(errors, dtype, shape, device),
        tensor_of(counts, torch.int32, shape, device),
        tensor_of(statuses, torch.int8, shape, device),
        any(statuses[index] != _UNREACHABLE for index in unsolved),
    )
