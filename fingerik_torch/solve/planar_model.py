"""The paper's planar fingers as a model of the least-squares core: F fingers, F units of two joints.

``PlanarTips(finger, dtype)`` is the ``KinematicModel`` and ``JacobianEntries`` view of a ``PlanarClosedForm``
(``CoupledFinger``, ``PlanarHand``, a learnable finger) that ``least_squares.solve_least_squares`` iterates:
D = 2 F joints (theta1, theta2 of each finger in turn, theta3 = lambda theta2), F tips (x, y, 0) in each
finger's own plane, and the four Jacobian entries of each tip that are not structurally zero, all from the one
planar formula (eqs 2-3: ``kinematics.tip_and_turned_jacobian`` for a ``PlanarFingers``, else the model's own
``finger(theta)`` and ``finger.jacobian(theta)``). No joint moves two fingers, so each finger is a unit of
the core with its own damping, acceptance and stopping.

``solve_planar_core`` runs the core on such a model from given starts with ``solve_dls``'s settings for the
paper's finger (``planar_core_settings``): the fingertip residual of each finger, damped on the mean diagonal of
its J^T J, stopped within the tolerance or at a least-squares minimum inside the limits. ``default_initial`` is
``solve_dls``'s start: theta2 mid-range (or theta2* / 2), theta1 pointing the fingertip along the target's ray.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import TYPE_CHECKING, cast

import torch
from torch import Tensor

from .. import kinematics
from ..finger import PlanarFingers
from ..tree.protocol import JacobianEntries, KinematicModel, PlanarClosedForm, implements
from ..workspace.constants import FingerConstants
from .least_squares import LinkResidual, solve_least_squares
from .least_squares_floats import FloatTree, float_tree
from .least_squares_problem import LeastSquaresSettings
from .lm import DEFAULT_CHUNK_SIZE, core_settings, limits_in

if TYPE_CHECKING:
    from .dls_settings import DLSSettings

__all__ = [
    "CHUNK_FINGERTIPS",
    "PlanarTips",
    "default_bend",
    "default_initial",
    "finger_tree",
    "planar_core_settings",
    "planar_limits",
    "planar_tips",
    "project",
    "solve_planar_core",
]


@implements(KinematicModel, JacobianEntries)
class PlanarTips:
    """A ``PlanarClosedForm``'s F fingers as one model of D = 2 F joints and F tips ``(x, y, 0)`` (module
    docstring); its geometry in ``dtype``. Joints, links and frames are the finger's, flattened over the fingers."""

    def __init__(self, finger: PlanarClosedForm, dtype: torch.dtype) -> None:
        self.finger = finger
        self.fingers = math.prod(finger.event_shape[:-1])
        self.dof = 2 * self.fingers
        self.joint_names = tuple(finger.joint_names)
        self.full_joint_names = tuple(finger.full_joint_names)
        self.tip_names = tuple(finger.tip_names)
        self.link_names = tuple(finger.link_names)
        self.limits = finger.limits.detach().to(dtype).reshape(self.dof, 2)
        # (finger, x/y, its theta1/theta2) in the flat (T, 3, D) Jacobian
        entries = [
            (3 * tip + row) * self.dof + 2 * tip + joint
            for tip in range(self.fingers)
            for row in (0, 1)
            for joint in (0, 1)
        ]
        self.jacobian_entries = torch.tensor(entries, dtype=torch.long, device=self.limits.device)
        self._rates_arms: tuple[Tensor, Tensor] | None = None
        self._shape: tuple[float, ...] | None = None  # a PlanarFingers' geometry values (its float kinematics' key)
        if isinstance(finger, PlanarFingers):
            constants = FingerConstants.of(finger.lengths, finger.coupling)
            self._rates_arms = constants.rates.to(dtype), constants.arms.to(dtype)
            self._shape = (*constants.lengths.reshape(-1).tolist(), *constants.coupling.reshape(-1).tolist())

    def _theta(self, q: Tensor) -> Tensor:
        return q.reshape(*q.shape[:-1], *self.finger.event_shape)

    def tips_and_entries(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Tips ``(..., F, 3)`` and the Jacobian's entries ``(..., 4 F)`` at ``jacobian_entries`` for joints
        ``(..., D)``."""
        theta = self._theta(q)
        if self._rates_arms is None:
            tips, jacobian = self.finger(theta), self.finger.jacobian(theta)
        else:  # J = R M, R the quarter turn: row x of J is -(row y of M), row y is row x of M
            tips, turned = kinematics.tip_and_turned_jacobian(theta, *self._rates_arms)
            jacobian = torch.stack((-turned[..., 1, :], turned[..., 0, :]), dim=-2)
        batch = q.shape[:-1]
        tips = tips.reshape(*batch, self.fingers, 2)
        return torch.cat((tips, tips.new_zeros(*batch, self.fingers, 1)), -1), jacobian.reshape(*batch, -1)

    def float_tree(self) -> FloatTree | None:
        """The float kinematics of one sample (``finger_tree``), on which the core finishes its last few samples;
        None where the finger is not a ``PlanarFingers`` on the CPU."""
        if self._shape is None or not self.limits.is_cpu:
            return None
        return finger_tree(cast(PlanarFingers, self.finger), self._shape)

    def __call__(self, q: Tensor) -> Tensor:
        """Tips ``(..., F, 3)`` for joints ``(..., D)``."""
        return self.tips_and_entries(q)[0]

    def jacobian(self, q: Tensor) -> Tensor:
        """``(..., F, 3, D)``: each tip's Jacobian, zero off its own finger's joints and in z."""
        _, entries = self.tips_and_entries(q)
        dense = entries.new_zeros(*q.shape[:-1], self.fingers * 3 * self.dof)
        dense.index_copy_(-1, self.jacobian_entries, entries)
        return dense.view(*q.shape[:-1], self.fingers, 3, self.dof)

    def joints(self, q: Tensor) -> Tensor:
        """``(..., 3 F)``: theta1, theta2 and theta3 = lambda theta2 of each finger in turn (eq. 4)."""
        return self.finger.joints(self._theta(q)).reshape(*q.shape[:-1], -1)

    def frames(self, q: Tensor) -> Tensor:
        """The finger's link poses ``(..., L, 4, 4)``."""
        return self.finger.frames(self._theta(q)).reshape(*q.shape[:-1], -1, 4, 4)


CHUNK_FINGERTIPS = 1 << 16
"""The fingertips of the core's working set on the CPU where ``chunk_size`` is None (samples: this over the
fingers; a sample is two joints a finger, so the working set holds more of them than a hand's). Measured (one
thread, random reachable targets, 1e4 to 1e5 of them, this constant at 2^13 to 2^18): against the 8192 samples of
``DEFAULT_CHUNK_SIZE``, 0.75-0.85x the time for a finger at 3e4 to 1e5 targets, 0.9-1.0x for a 4-finger hand;
2^15 to 2^17 within the noise of each other, 2^18 slower for a hand at 1e5."""
_KEPT_TREES = 16
"""The most geometries whose ``finger_tree`` is kept (all are dropped when it is reached)."""
_trees: dict[tuple[float, ...], FloatTree] = {}


def finger_tree(finger: PlanarFingers, shape: tuple[float, ...]) -> FloatTree:
    """The float kinematics of one sample of ``finger`` (of ``finger.to_tree()``; the tree does not depend on the
    limits), kept per its geometry's values ``shape`` across fingers of that geometry: compiling one costs
    milliseconds. The core finishes its last samples on it (``PlanarTips.float_tree``); ``planar_few`` stacks it."""
    found = _trees.get(shape)
    if found is None:
        found = float_tree(finger.to_tree().double())
        assert found is not None  # a fixed coupling: the tree of a snapshot of the geometry
        if len(_trees) >= _KEPT_TREES:
            _trees.clear()
        _trees[shape] = found
    return found


_KEPT_MODELS = 16
"""The most ``PlanarTips`` kept (``planar_tips``; all are dropped when it is reached)."""
_models: dict[tuple[int, torch.dtype], tuple[PlanarFingers, list[object], PlanarTips]] = {}


def planar_tips(finger: PlanarClosedForm, dtype: torch.dtype) -> PlanarTips:
    """``PlanarTips(finger, dtype)``, kept for a ``PlanarFingers`` while its limits and geometry hold the values it
    was made from (the core probes a model's structure once per model object: ``structure.structure_of``)."""
    if not isinstance(finger, PlanarFingers):
        return PlanarTips(finger, dtype)
    values = finger.geometry_values()
    if values is None:  # under a ``torch.func`` transform of the finger: not kept
        return PlanarTips(finger, dtype)
    key = (id(finger), dtype)
    found = _models.get(key)
    if found is not None and found[0] is finger and found[1] == values:
        return found[2]
    if len(_models) >= _KEPT_MODELS:
        _models.clear()
    model = PlanarTips(finger, dtype)
    _models[key] = (finger, values, model)
    return model


def planar_limits(finger: PlanarClosedForm, like: Tensor) -> tuple[Tensor, Tensor]:
    """The lower and upper limits ``(*fingers, 2)`` of (theta1, theta2) in ``like``'s dtype (``lm.limits_in``)."""
    limits = limits_in(finger.limits, like.dtype).reshape(*finger.event_shape, 2)  # (*fingers, 2, lo/hi), inwards
    return limits[..., 0], limits[..., 1]


def project(theta: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """``theta`` projected onto [lower, upper]."""
    return torch.minimum(torch.maximum(theta, lower), upper)


def default_bend(finger: PlanarClosedForm, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """``default_initial``'s theta2 ``(*fingers)`` in ``dtype`` and the fingertip at (0, theta2) ``(*fingers, 2)``."""
    lower, upper = (value[..., 1] for value in planar_limits(finger, torch.empty((), dtype=dtype)))
    if isinstance(finger, PlanarFingers):
        bend = 0.5 * FingerConstants.of(finger.lengths, finger.coupling).theta2_singular.to(dtype)
    elif hasattr(finger, "theta2_singular"):
        bend = 0.5 * finger.theta2_singular.to(dtype)
    else:
        bend = torch.full_like(lower, 0.25 * math.pi)
    theta2 = torch.where(lower.isfinite() & upper.isfinite(), 0.5 * (lower + upper), bend)
    return theta2, finger(torch.stack((torch.zeros_like(theta2), theta2), dim=-1))


def default_initial(finger: PlanarClosedForm, targets: Tensor) -> Tensor:
    """A posture ``(..., 2)`` that points the fingertip along each target's direction.

    theta2 is the middle of its limits where they are finite, else theta2* / 2 where the finger
    knows theta2*, else pi / 4; theta1 turns the tip of (0, theta2) onto the target's ray.
    """
    lower, upper = planar_limits(finger, targets)
    theta2, tip = default_bend(finger, targets.dtype)
    turn = torch.atan2(targets[..., 1], targets[..., 0]) - torch.atan2(tip[..., 1], tip[..., 0])
    theta1 = torch.atan2(torch.sin(turn), torch.cos(turn))  # wrapped to [-pi, pi]
    return project(torch.stack((theta1, theta2.expand(theta1.shape)), dim=-1), lower, upper)


@functools.lru_cache(maxsize=64)
def planar_core_settings(settings: DLSSettings, dtype: torch.dtype, chunk: int | None = None) -> LeastSquaresSettings:
    """The core's settings for ``solve_dls``'s on the paper's fingers: ``lm.core_settings`` of one tip per unit
    (Gauss-Newton steps damped on the mean diagonal of each finger's J^T J, a unit at a minimum when a step changes
    its cost by rounding or by at most ``step_tolerance``), from the finger's initial damping; ``chunk`` (None: the
    CPU's) samples at a time (kept per arguments: both settings are frozen)."""
    core = core_settings(settings, dtype, chunk or settings.chunk_size or DEFAULT_CHUNK_SIZE["cpu"], False)
    return replace(core, damping=settings.initial_damping(whole_hand=False))


def solve_planar_core(
    finger: PlanarClosedForm,
    goal: Tensor,
    start: Tensor,
    valid: Tensor,
    settings: DLSSettings,
    tolerance: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The fingertip least squares of each finger by the core from ``start`` inside the limits.

    Args:
        goal: ``(..., *event_shape)`` finite targets; start: joints of that shape; valid: ``(..., *fingers)``
            the fingers to solve (the others keep their start, 0 iterations).

    Returns:
        theta ``(..., *event_shape)``, the fingertip error and, per finger ``(..., *fingers)``, its iterations (its
        unit's) and whether it stopped at a minimum (by a test of the core, above the tolerance).
    """
    model = planar_tips(finger, goal.dtype)
    count = goal.numel() // model.dof
    flat_goal = goal.reshape(count, model.fingers, 2)
    target = torch.cat((flat_goal, flat_goal.new_zeros(count, model.fingers, 1)), -1)
    weight = valid.reshape(count, model.fingers).to(goal.dtype)
    term = LinkResidual(torch.arange(model.fingers, device=goal.device), None, target, weight, tolerance=tolerance)
    if settings.chunk_size is not None:
        chunk = settings.chunk_size
    elif goal.device.type == "cpu":
        chunk = max(1, CHUNK_FINGERTIPS // model.fingers)
    else:
        chunk = DEFAULT_CHUNK_SIZE.get(goal.device.type, DEFAULT_CHUNK_SIZE["cpu"])
    core = planar_core_settings(settings, goal.dtype, chunk)
    units = torch.arange(model.dof, device=goal.device) // 2
    lower, upper = model.limits.unbind(-1)
    solution = solve_least_squares(
        model, [term], start.reshape(count, model.dof), lower, upper, settings=core, units=units
    )
    theta = solution.theta
    error = torch.linalg.vector_norm(model(theta)[..., :2] - flat_goal, dim=-1)  # (N, F)
    stalled = solution.unit_converged & (error > tolerance)
    assert solution.unit_iterations is not None  # the batched loop finished every sample (no float tail)
    iterations = torch.where(weight > 0, solution.unit_iterations, 0)
    shape = valid.shape
    return (
        theta.reshape(goal.shape),
        error.reshape(shape),
        iterations.reshape(shape),
        stalled.reshape(shape),
    )
