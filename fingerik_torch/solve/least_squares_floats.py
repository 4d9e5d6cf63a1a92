"""The latency path of ``solve_least_squares``: one sample on NumPy float64 arrays.

An online retargeter solves one frame at a time, where the batched loop's cost is per-op torch
overhead (a few hundred small tensor ops per iteration). ``FloatTree.of(tree)`` turns a
``KinematicTree`` once into straight-line Python of its kinematics on floats (``float_code``: the tips,
their Jacobian, the moving joints' columns and axes, the tree's constants folded in); ``solve_floats`` then
runs the same iteration as ``solve_least_squares`` (the same reweighting, projected damped step with its
active set, acceptance on the true cost, damping and stopping rules, on the same ``LinkResidual`` and
``JointResidual`` terms, their tensors read as arrays) for one sample on NumPy. Its results equal the batched
loop's to rounding (tests/test_retarget.py checks them side by side).

On arrays of a few entries every NumPy call costs about a microsecond, whatever it computes: the per-joint and
per-unit bookkeeping (the active set's bounds, the projected gradient, the units' maxima and tolerance tests,
the damping's shift of each joint) runs on Python floats, and so does the step of units of at most
``FLOAT_BLOCK_MAX`` joints (``_step_floats``: each unit's block factored by generated straight-line code). A
problem of one link term on the tree's outputs in order (a tracking target; an online retargeter's vectors
on a tree of those vectors), with or without a Huber loss, and at most one joint term takes its tips,
squared distances, losses, gradient and Gauss-Newton matrix (with second-order steps also the curvature
term) from one generated function (``FloatCode.gauss_newton_of``: the sums over the Jacobian's structural
nonzeros only) on trees small enough for straight-line Python to win (``FloatTree.generated``).
``_measure``'s NumPy forms of those terms serve larger trees and the other problems (several link terms,
groups not the tree's outputs in order, a distance per coordinate).
"""

from __future__ import annotations

import functools
import itertools
import math
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple, cast

import numpy as np
import torch
from numpy.linalg import _umath_linalg
from torch import Tensor

from ..tree.layout import Layout
from ..tree.protocol import KinematicModel
from ..tree.tree import KinematicTree
from .float_code import Compiled, FloatCode, JointCode, compile_kinematics
from .least_squares_problem import (
    JOINT_SCALE_MIN,
    PREDICTED_AFTER,
    JointResidual,
    LeastSquaresSettings,
    LeastSquaresSolution,
    LinkResidual,
    Units,
)

__all__ = [
    "FloatSolution",
    "FloatTree",
    "FloatUnits",
    "float_terms",
    "float_tree",
    "solve_few",
    "solve_floats",
    "tip_term",
]

_cache: weakref.WeakKeyDictionary[KinematicTree, dict[tuple[tuple[int, int | None], ...] | None, FloatTree]] = (
    weakref.WeakKeyDictionary()
)


def _cross_matrices() -> np.ndarray:
    matrices = np.zeros((3, 3, 3))
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # [v]x_ab = -eps_abc v_c
        matrices[c, a, b], matrices[c, b, a] = -1.0, 1.0
    return matrices.reshape(3, 9)


_CROSS = _cross_matrices()
"""``(3, 9)``: v @ _CROSS is [v]x ``(3, 3)`` flattened (the Levi-Civita symbol, [v]x_ab = -eps_abc v_c)."""
_EPS = float(np.finfo(np.float64).eps)
_ROUNDED_ZERO = 1e-15
"""Entries of an origin's rotation this small are the rounding of a right angle (cos(pi / 2)): taken as zero."""


@dataclass(frozen=True)
class FloatTree:
    """A ``KinematicTree`` for one sample on floats: its kinematics as generated straight-line code
    (``float_code``), its n moving joints by depth (``Layout``).

    Each joint's transform from its parent is linear in w_j = (sin q_j, cos q_j, q_j, 1): for a revolute
    joint R0 (I + sin q K + (1 - cos q) K^2) (K = [a]x) with the constant offset t0, for a prismatic one R0
    with t0 + q R0 a (q = A theta + b); the frames then compose from the root.

    Attributes:
        code: the compiled functions of the tips, their Jacobian and the moving joints' columns and axes.
        matrix: ``(n, D)`` A of q = A theta + b by depth.
        tip_frame: ``(T,)`` each tip's frame (n: the root).
        above: ``(n, n)`` 1 where joint i is above joint j, 1/2 where i = j, 0 elsewhere (the pairs where
            d^2 p / dq_i dq_j = a_i x dp/dq_j for a revolute i).
        coupled: whether A is not the identity (every moving joint independent, by depth: the products by A
            skipped).
        last: the joints of the last evaluation and its arrays (``_arrays``).
    """

    code: FloatCode
    matrix: np.ndarray
    tip_frame: np.ndarray
    above: np.ndarray
    coupled: bool
    last: list[tuple[list[float], tuple[np.ndarray, ...]] | None] = field(
        default_factory=lambda: [None], compare=False, repr=False
    )

    @classmethod
    def of(cls, tree: KinematicTree, vectors: Sequence[tuple[int, int | None]] | None = None) -> FloatTree:
        """The ``FloatTree`` of ``tree``; with ``vectors`` (task, origin) indices of its tips (origin None: the
        task tip), one whose tips are those vectors p(task) - p(origin) (``compile_kinematics``), each of
        ``tip_frame`` its task tip's."""
        layout = Layout.of(tree.robot, tree.root_name)
        order, index = layout.order, layout.index
        count = len(order)
        transforms = np.array([layout.origin[joint.name][1].numpy() for joint in order]).reshape(count, 4, 4)
        rotation, translation = transforms[:, :3, :3].copy(), transforms[:, :3, 3]
        rotation[np.abs(rotation) < _ROUNDED_ZERO] = 0.0
        axis = np.array([joint.axis for joint in order], dtype=np.float64).reshape(count, 3)
        revolute = np.array([joint.kind != "prismatic" for joint in order], dtype=bool)
        parents = [index[layout.origin[joint.name][0]] for joint in order]
        with torch.no_grad():  # A and b through the public map q -> A q + b, rows by depth
            basis = torch.cat((torch.zeros(1, tree.dof), torch.eye(tree.dof))).to(tree.limits)
            full = tree.joints(basis).double().cpu().numpy()  # (1 + D, n) in full_joint_names order
        rows = [tree.full_joint_names.index(joint.name) for joint in order]
        bias, matrix = full[0, rows], (full[1:, rows] - full[0, rows]).T
        joints = [
            JointCode(
                -1 if parents[j] == count else parents[j],
                rotation[j],
                translation[j],
                axis[j],
                bool(revolute[j]),
                matrix[j],
                float(bias[j]),
            )
            for j in range(count)
        ]
        frames = np.array([index[layout.placement[tip][0]] for tip in tree.tip_names], dtype=np.int64)
        offsets = [layout.placement[tip][1][:3, 3].numpy() for tip in tree.tip_names]
        tips = [(-1 if frame == count else int(frame), offset) for frame, offset in zip(frames, offsets, strict=True)]
        above = np.zeros((count, count))
        for joint in range(count):
            above[layout.path(joint), joint] = 1.0
        above[np.diag_indices(count)] = 0.5
        coupled = matrix.shape != (tree.dof, tree.dof) or bool((matrix != np.eye(tree.dof)).any())
        if vectors is not None:
            frames = frames[[task for task, _ in vectors]]
        return cls(compile_kinematics(joints, tips, tree.dof, vectors), matrix, frames, above, coupled)

    @property
    def products(self) -> int:
        """The products of the Gauss-Newton function's J^T f and J^T W J (``FloatCode.products``)."""
        return self.code.products

    @property
    def generated(self) -> bool:
        """Whether its Gauss-Newton function is generated: ``products`` at most ``GENERATED_PRODUCTS_MAX``."""
        return self.products <= GENERATED_PRODUCTS_MAX

    def tips(self, theta: np.ndarray) -> np.ndarray:
        """The tip positions ``(T, 3)`` at the independent joints ``(D,)``."""
        return self._arrays(theta, self.code.tips, 1)[0]

    def tips_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip positions ``(T, 3)`` and their Jacobian ``(T, 3, D)`` at the independent joints ``(D,)``."""
        tips, jacobian = self._arrays(theta, self.code.tips_and_jacobian, 2)
        return tips, jacobian

    def kinematics(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """At the independent joints ``(D,)``: the tip positions ``(T, 3)``, their Jacobian ``(T, 3, D)``, their
        derivatives by the n moving joints ``(T, 3, n)`` (zero where a joint does not move a tip) and the
        revolute joints' axes ``(n, 3)`` in the root frame (zero for a prismatic joint)."""
        tips, jacobian, columns, axes = self._arrays(theta, self.code.kinematics, 4)
        return tips, jacobian, columns, axes

    def _arrays(self, theta: np.ndarray, function: Compiled, size: int) -> tuple[np.ndarray, ...]:
        """The first ``size`` of the tips, Jacobian, columns and axes at ``theta`` (``function``'s outputs). The
        last evaluation's joints and arrays are kept (``last``; not a tips-only one): a solve warm-started from
        the previous one's answer begins where that one last evaluated (the arrays are read only)."""
        joints = theta.tolist()
        last = self.last[0]
        if last is not None and len(last[1]) >= size and last[0] == joints:
            return last[1]
        arrays = tuple(function(joints))
        if size > 1:
            self.last[0] = (joints, arrays)
        return arrays

    def curvature(self, columns: np.ndarray, axes: np.ndarray, force: np.ndarray) -> np.ndarray:
        """``(D, D)`` sum_t force_t . d^2 p_t / dtheta^2: the second derivatives of the tips weighted by
        ``force`` ``(T, 3)``, from ``kinematics``' ``columns`` and ``axes``. For revolute i equal to or above
        j, d^2 p / dq_i dq_j = a_i x dp/dq_j, so force . (a_i x c_j) = a_i . (c_j x force); q = A theta + b."""
        skew = force.dot(_CROSS).reshape(-1, 3)  # (T 3, 3): [force_t]x; c x f = c^T [f]x as a row
        return self.moment_curvature(skew.T.dot(columns.reshape(-1, columns.shape[2])), axes)

    def moment_curvature(self, moment: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """``curvature`` from the moments ``(3, n)`` m_j = sum_t c_tj x force_t and the axes ``(n, 3)``."""
        upper = axes.dot(moment) * self.above  # (n, n): a_i . m_j, i above j, half of it on the diagonal
        symmetric = upper + upper.T
        return self.matrix.T.dot(symmetric).dot(self.matrix) if self.coupled else symmetric


@dataclass
class _Term:
    """A term's arrays: ``task``, ``origin`` (or None) indices, ``target`` ``(G, 3)`` or ``(D,)``, ``weight``,
    ``spread`` ``(T, G)`` (+1 at each group's task tip, -1 at its origin: the weighted residuals to tip forces;
    None where the groups are the tips in order), ``unit`` ``(G,)`` each group's unit (None for one unit) and the
    term's ``tolerance``."""

    task: np.ndarray | None
    origin: np.ndarray | None
    target: np.ndarray
    weight: np.ndarray
    huber: float | None
    per_coordinate: bool
    spread: np.ndarray | None = None
    unit: np.ndarray | None = None
    tolerance: float | None = None


def _floats(value: Tensor) -> np.ndarray:
    """``value`` as a float64 array (no copy where it is one already)."""
    return value.numpy(force=True).astype(np.float64, copy=False)


@dataclass(frozen=True)
class _Units:
    """``Units`` as NumPy: C, each unit's joints (``slice(None)`` for one unit)."""

    count: int
    joints: tuple[np.ndarray | slice, ...]
    labels: np.ndarray | None = None  # (D,) each joint's unit (None for one unit)
    members: np.ndarray | None = None  # (C, D) bool, unit c holds joint j (None for one unit)
    label_list: list[int] | None = None  # each joint's unit as ints (None for one unit)
    joint_lists: list[list[int]] | None = None  # each unit's joints as ints (None for one unit)

    @staticmethod
    def of(units: Units) -> _Units:
        """``units`` as NumPy, kept per ``Units`` object (``Units.of`` keeps those per labels)."""
        found = _units_cache.get(id(units))
        if found is not None and found[0] is units:
            return found[1]
        if len(_units_cache) >= 256:
            _units_cache.clear()
        _units_cache[id(units)] = (units, _Units._of(units))
        return _units_cache[id(units)][1]

    @staticmethod
    def _of(units: Units) -> _Units:
        if units.count == 1:
            return _Units(1, (slice(None),))
        labels = units.joint_unit.cpu().numpy()
        members = labels == np.arange(units.count)[:, None]
        joints = tuple(np.flatnonzero(row) for row in members)
        return _Units(units.count, joints, labels, members, labels.tolist(), [row.tolist() for row in joints])

    def largest(self, values: list[float]) -> list[float]:
        """Each unit's largest of ``values`` ``(D,)`` >= 0 (0 for none; NaN where one of its values is, as
        NumPy's maximum). On floats: a few comparisons cost less than the NumPy calls of a maximum by unit."""
        if self.label_list is None:  # NaN where their sum is (the values are >= 0)
            total = sum(values)
            return [max(values, default=0.0) if total == total else math.nan]
        top = [0.0] * self.count
        for unit, value in zip(self.label_list, values, strict=True):
            if value > top[unit] or value != value:  # NaN: kept (no later value is greater)
                top[unit] = value
        return top

    def sums(self, values: list[float]) -> list[float]:
        """Each unit's sum of ``values`` ``(D,)``, in the joints' order."""
        if self.label_list is None:
            return [sum(values)]
        totals = [0.0] * self.count
        for unit, value in zip(self.label_list, values, strict=True):
            totals[unit] += value
        return totals


_units_cache: dict[int, tuple[Units, _Units]] = {}


def _terms(
    terms: Sequence[object], sample: int, tips: int, group_units: Sequence[Tensor | None] | None = None
) -> list[_Term]:
    out = []
    for index, term in enumerate(terms):
        if isinstance(term, LinkResidual):
            task = term.task.numpy(force=True)
            origin = None if term.origin is None else term.origin.numpy(force=True)
            target, weight = _floats(term.target)[sample], _floats(term.weight)[sample]
            spread = None  # the tips themselves, in order
            if origin is not None or task.shape[0] != tips or (task != np.arange(tips)).any():
                identity = np.eye(tips)  # one task and at most one origin per group
                spread = (identity[task] if origin is None else identity[task] - identity[origin]).T
            out.append(_Term(task, origin, target, weight, term.huber, term.per_coordinate, spread))
        elif isinstance(term, JointResidual):
            weight = term.weight
            if isinstance(weight, Tensor):
                weight = _floats(weight).reshape(-1)
                weight = weight[sample if weight.shape[0] > 1 else 0]
            target = _floats(term.target)[sample]
            out.append(_Term(None, None, target, np.full(target.shape, float(weight)), None, False))
        else:
            raise TypeError(f"the float path takes LinkResidual and JointResidual terms, got {type(term).__name__}")
        unit = None if group_units is None else group_units[index]
        out[-1].unit = None if unit is None else unit.cpu().numpy()
        out[-1].tolerance = getattr(term, "tolerance", None)
    return out


def _measure(
    terms: list[_Term], tips: np.ndarray, jacobian: np.ndarray, theta: np.ndarray, units: int = 1
) -> tuple[list[float], np.ndarray, np.ndarray, np.ndarray, tuple[list[bool], list[float]]]:
    """Each of the ``units``' cost, the gradient ``(D,)``, the Gauss-Newton matrix ``(D, D)``
    (``least_squares._evaluate``), the tip forces ``(T, 3)`` (sum over groups of W_g r_g on their task tip, minus
    on their origin tip; the link terms' gradient is J^T force), and (whether each unit's groups in terms with a
    tolerance are all met, those groups' squared distances, 0 where their weight is).

    The generated function (``_generated``) computes the same for the problems that ``_Rows`` serves; these NumPy
    forms serve the others and trees beyond its products limits. On arrays of a few entries each NumPy call costs
    about a microsecond whatever it computes, so the forms here are the ones with the fewest calls: ``a.dot(b)``
    (not ``@``), a group's vector as index differences (``take``: a third of the cost of indexing with an
    array)."""
    dof = theta.shape[0]
    several = units > 1
    cost, gradient, normal, force = 0.0, None, None, None  # None: no term so far (zero)
    diagonal = None  # the joint terms' part of the Gauss-Newton matrix, its diagonal (D,)
    costs = None  # (C + 1,) with several units, entry C: groups no joint moves (None: zero so far)
    judged = [False] * (units + 1)  # whether a unit has a group with a tolerance, one not met (``_judge``)
    unmet = [False] * (units + 1)
    squares: list[float] = []
    for term in terms:
        weight = term.weight
        if term.task is None:  # the joints themselves
            joint_cost, joint_gradient, doubled = _joint_term(term, theta, units)
            if not several:
                cost += cast(float, joint_cost)
            else:
                costs = _plus(costs, cast(np.ndarray, joint_cost))
            gradient = _plus(gradient, joint_gradient)
            diagonal = _plus(diagonal, doubled)
            continue
        if term.spread is None:
            values, rows = tips - term.target, jacobian
        elif term.origin is None:  # p(task) - target
            values, rows = tips.take(term.task, 0) - term.target, jacobian.take(term.task, 0)
        else:  # p(task) - p(origin) - target
            values = tips.take(term.task, 0) - tips.take(term.origin, 0) - term.target
            rows = jacobian.take(term.task, 0) - jacobian.take(term.origin, 0)
        if term.per_coordinate:
            values, rows, weight = values.reshape(-1, 1), rows.reshape(-1, 1, dof), np.repeat(weight, 3)
        square = np.add.reduce(values * values, 1)  # ndarray.sum without its Python wrapper
        if term.huber is None:
            reweighted = weight + weight
            weighted_loss = weight * square if several else None
            if not several:
                cost += float(weight.dot(square))
        else:  # SmoothL1_delta(d) = s / m - min(s, delta^2) / (2 delta), m = max(d, delta), s = d^2
            delta = term.huber
            reach = np.maximum(np.sqrt(square), delta)
            reweighted = weight / reach
            near = np.minimum(square, delta * delta)
            if not several:
                cost += float(reweighted.dot(square)) - float(weight.dot(near)) * (0.5 / delta)
            else:
                weighted_loss = reweighted * square - weight * near * (0.5 / delta)
        if several:
            costs = _plus(costs, np.bincount(cast(np.ndarray, term.unit), weighted_loss, units + 1))
        if term.tolerance is not None:  # on floats: a few groups
            labels = cast(np.ndarray, term.unit).tolist() if several else None
            squares += _judge(square.tolist(), weight.tolist(), labels, term.tolerance, judged, unmet)
        flat = rows.reshape(-1, dof)
        normal = _plus(normal, (rows * reweighted[:, None, None]).reshape(-1, dof).T.dot(flat))
        weighted = (reweighted[:, None] * values).reshape(-1, 3)  # W^1/2 (W^1/2 r), by group
        force = _plus(force, weighted if term.spread is None else term.spread.dot(weighted))
    if force is None:
        force = np.zeros_like(tips)
    else:  # the link terms'
        gradient = _plus(gradient, force.reshape(-1).dot(jacobian.reshape(-1, dof)))
    if diagonal is not None:
        if normal is None:
            normal = np.diag(diagonal)
        else:  # this call's own array (a product or a sum): added in place
            normal.reshape(-1)[:: dof + 1] += diagonal
    return (
        [cost] if not several else [0.0] * units if costs is None else costs[:units].tolist(),
        np.zeros(dof) if gradient is None else gradient,
        np.zeros((dof, dof)) if normal is None else normal,
        force,
        (_met(judged, unmet, units), squares),
    )


def _joint_term(term: _Term, theta: np.ndarray, units: int) -> tuple[float | np.ndarray, np.ndarray, np.ndarray]:
    """A ``JointResidual``'s part at ``theta`` ``(D,)``: its cost (one unit: a float; several: ``(C + 1,)`` by
    unit), gradient 2 w (theta - target) ``(D,)`` and Gauss-Newton diagonal 2 w ``(D,)``."""
    weight = term.weight
    values = theta - term.target
    weighted = weight * values
    doubled = weight + weight
    if units == 1:
        return float(values.dot(weighted)), doubled * values, doubled
    return np.bincount(cast(np.ndarray, term.unit), weighted * values, units + 1), doubled * values, doubled


def _judge(
    sizes: list[float],
    weights: list[float],
    labels: list[int] | None,
    tolerance: float,
    judged: list[bool],
    unmet: list[bool],
) -> list[float]:
    """The squared distances ``sizes`` of groups in a term with a ``tolerance`` counted (0 where a group's weight is
    not > 0); marks each unit of those groups (``labels``, None: all unit 0) as judged, and as unmet where one of
    them is farther than ``tolerance`` (or NaN). On floats: a few groups."""
    counted = [size if weight > 0 else 0.0 for size, weight in zip(sizes, weights, strict=True)]
    for unit, size in zip(itertools.repeat(0) if labels is None else labels, counted, strict=False):
        judged[unit] = True
        if not math.sqrt(size) <= tolerance:
            unmet[unit] = True
    return counted


def _met(judged: list[bool], unmet: list[bool], units: int) -> list[bool]:
    """Each of the ``units``' tolerance test (``_judge``'s marks; entry C, the groups no joint moves, left out): some
    group judged and none unmet."""
    return [unit_judged and not missed for unit_judged, missed in zip(judged, unmet, strict=True)][:units]


def _plus(total: np.ndarray | None, part: np.ndarray) -> np.ndarray:
    """``total + part``, or ``part`` where ``total`` is None (none so far)."""
    return part if total is None else total + part


Curvature = tuple[np.ndarray, ...]
"""What the curvature term is computed from at some joints (``_curvature``): the columns, axes and tip forces there
(``FloatTree.curvature``'s), or the term itself (the generated function's)."""


def _curvature(tree: FloatTree, parts: Curvature) -> np.ndarray:
    """The curvature term ``(D, D)`` from ``parts`` (``Curvature``)."""
    return parts[0] if len(parts) == 1 else tree.curvature(*parts)


def _evaluate(
    tree: FloatTree,
    terms: list[_Term],
    theta: np.ndarray,
    second_order: bool,
    units: int = 1,
    rows: _Rows | None = None,
) -> tuple[list[float], np.ndarray, np.ndarray, Curvature | None, tuple[list[bool], list[float]], np.ndarray]:
    """Each unit's cost, the gradient, the Gauss-Newton matrix, (``second_order``) what the kinematics' curvature
    term is computed from (``_curvature``, where a step needs it: not after the last
    evaluation, nor at a rejected candidate), each unit's tolerance test with its groups' squared distances, and
    the tips ``(T, 3)`` at ``theta``. With ``rows`` (``_Rows.of(tree, terms, second_order, units)``) all of it from the
    tree's generated Gauss-Newton function, the rest on floats."""
    if rows is not None:
        return _generated(tree, rows, theta, second_order, units)
    if not second_order:
        tips, jacobian = tree.tips_and_jacobian(theta)
        cost, gradient, normal, _, met = _measure(terms, tips, jacobian, theta, units)
        return cost, gradient, normal, None, met, tips
    tips, jacobian, columns, axes = tree.kinematics(theta)
    cost, gradient, normal, force, met = _measure(terms, tips, jacobian, theta, units)
    return cost, gradient, normal, (columns, axes, force), met, tips


def _generated(
    tree: FloatTree, rows: _Rows, theta: np.ndarray, second_order: bool, units: int
) -> tuple[list[float], np.ndarray, np.ndarray, Curvature | None, tuple[list[bool], list[float]], np.ndarray]:
    """``_evaluate`` from the tree's generated Gauss-Newton function (``FloatCode.gauss_newton_of``) of ``rows``:
    the tips, distances, losses, gradient and matrix (and the curvature's inputs) from it, each unit's cost and
    the tolerance test from ``rows.tally`` (``_tally``)."""
    outputs = rows.function(theta.tolist(), *rows.inputs)
    gradient, normal = outputs[-3:-1] if second_order else outputs[-2:]
    joint_losses = outputs[3].tolist() if rows.joint is not None else None
    costs, met, squares = rows.tally(outputs[2].tolist(), joint_losses, outputs[1].tolist(), rows.tolerance)
    pending = (outputs[-1],) if second_order else None
    return costs, gradient, normal, pending, (met, squares), outputs[0]


Tally = Callable[
    [list[float], list[float] | None, list[float], float | None], tuple[list[float], list[bool], list[float]]
]
"""``tally(losses, joint_losses, squares, tolerance)``: from the generated function's rows' losses ``(T,)``, the
joint term's ``(D,)`` (None: none) and the rows' squared distances ``(T,)``, each unit's cost, its tolerance test and
the squared distances counted (``_measure``'s: ``_judge`` and ``_met``)."""


@functools.lru_cache(maxsize=256)
def _tally(
    cost_labels: tuple[int, ...],
    joint_labels: tuple[int, ...] | None,
    judged: tuple[int, ...] | None,
    counted: tuple[bool, ...],
    units: int,
) -> Tally:
    """The ``Tally`` of rows whose losses go to the units ``cost_labels`` (C: groups no joint moves, not returned),
    the joint term's to ``joint_labels`` (None: no joint term) and whose tolerance test is the units' ``judged`` (None:
    no tolerance), ``counted`` each row's weight > 0 (a row not counted is 0), as straight-line Python: each unit's
    cost summed from 0.0 in the order of ``_measure`` (its rows', then its joints'), a unit met where it has a judged
    group and each one's sqrt(s) <= tolerance (as ``_judge``: NaN is not met). One formula for every problem."""
    count = len(cost_labels)
    parts: list[list[str]] = [[] for _ in range(units + 1)]
    for row, unit in enumerate(cost_labels):
        parts[unit].append(f"l{row}")
    for joint, unit in enumerate(joint_labels or ()):
        parts[unit].append(f"j{joint}")
    costs = ", ".join("0.0" + "".join(f" + {name}" for name in part) for part in parts[:units])
    sizes = [f"s{row}" if on else "0.0" for row, on in enumerate(counted)]
    tests: list[list[str]] = [[] for _ in range(units + 1)]
    for row, unit in enumerate(judged or ()):
        tests[unit].append(f"sqrt({sizes[row]}) <= tolerance")
    met = ", ".join(" and ".join(test) or "False" for test in tests[:units])
    lines = [f"{''.join(f'l{row}, ' for row in range(count))}= losses" if count else "del losses"]
    if joint_labels:
        lines.append(f"{''.join(f'j{joint}, ' for joint in range(len(joint_labels)))}= joint_losses")
    if judged is not None and count:
        lines.append(f"{''.join(f's{row}, ' for row in range(count))}= squares")
    counted_squares = "squares" if all(counted) else f"[{', '.join(sizes)}]"
    lines.append(f"return [{costs}], [{met}], {counted_squares if judged is not None else '[]'}")
    namespace: dict[str, object] = {"sqrt": math.sqrt}
    source = "def tally(losses, joint_losses, squares, tolerance):\n" + "".join(f"    {line}\n" for line in lines)
    exec(source, namespace)
    return cast(Tally, namespace["tally"])


class _Rows(NamedTuple):
    """A problem of one link term on the tree's outputs in order (a distance per group) and at most one joint term
    as the inputs of the tree's generated Gauss-Newton function (``FloatCode.gauss_newton_of``), read as floats:
    the goals ``(T 3,)``, the weights ``(T,)``, each group's unit (None for one unit), the tolerance, the Huber
    loss's delta (None: none), the joint term (None: none), the function and its inputs after the joints, and the
    ``Tally`` of each unit's cost and tolerance test (``_tally``) among ``units``."""

    goal: list[float]
    weight: list[float]
    labels: list[int] | None
    tolerance: float | None
    huber: float | None
    joint: _Term | None
    function: Compiled
    inputs: tuple[list[float] | float, ...]
    tally: Tally

    @staticmethod
    def of(tree: FloatTree, terms: list[_Term], second_order: bool, units: int) -> _Rows | None:
        """The rows of ``terms`` on ``tree`` in a problem of ``units`` units, or None where the generated function does
        not serve them (``_measure`` does): other terms, or a tree whose Gauss-Newton products are more than
        ``GENERATED_PRODUCTS_MAX`` (``FloatTree.generated``)."""
        if not terms or len(terms) > 2 or not tree.generated:
            return None
        term, *joints = terms
        if term.task is None or term.spread is not None or term.per_coordinate:
            return None
        if any(joint.task is not None for joint in joints):
            return None
        goal, weight = term.target.reshape(-1).tolist(), term.weight.tolist()
        inputs: tuple[list[float] | float, ...] = (goal, weight) if term.huber is None else (goal, weight, term.huber)
        if joints:
            inputs += (joints[0].target.tolist(), joints[0].weight.tolist())
        labels = None if term.unit is None else term.unit.tolist()
        several = units > 1
        joint_labels = None
        if joints:
            joint_labels = tuple(cast(np.ndarray, joints[0].unit).tolist()) if several else (0,) * len(joints[0].target)
        tally = _tally(
            tuple(labels or [0] * len(weight)),
            joint_labels,
            None if term.tolerance is None else tuple(labels if several and labels is not None else [0] * len(weight)),
            tuple(value > 0 for value in weight),
            units,
        )
        return _Rows(
            goal,
            weight,
            labels,
            term.tolerance,
            term.huber,
            joints[0] if joints else None,
            tree.code.gauss_newton_of(term.huber is not None, bool(joints), second_order),
            inputs,
            tally,
        )


GENERATED_PRODUCTS_MAX = 400
"""The most products (``FloatCode.products``: the entries of J^T W J and J^T f over the Jacobian's structural
nonzeros) of a tree whose Gauss-Newton function is generated (``_Rows``), for first- and second-order steps (with
the curvature term generated too). First order: one iteration on it costs 0.8x NumPy's on svh_like (84 products),
hand16 (163) and 0.98x on shadow_like (333). Second order: an online retargeting frame 0.85x on inspire_like's
vectors (28), 0.83x on hand16's (267), 0.91x on svh_like's DexPilot pairs (207) and 1.06x on shadow_like's
vectors (643); a cold unreachable target 0.93x on shadow_like's tips (333). Beyond, NumPy's products on arrays
cost less than straight-line Python."""


def _cholesky_solve(system: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """``system^-1 rhs``, or None where ``system`` is not positive definite (its Cholesky factorization fails:
    the test; one LU solve is then cheaper than two triangular solves through NumPy). The gufuncs behind
    ``np.linalg.cholesky`` and ``np.linalg.solve``, called directly: their wrappers' checks and error state
    cost more than the factorizations of these small systems; a failed factorization is all NaN (and raises the
    invalid flag: called under ``np.errstate(invalid="ignore")``, which ``solve_floats`` enters once)."""
    if system.shape[0] == 0:
        return rhs.copy()
    factor = _umath_linalg.cholesky_lo(system)
    if factor[0, 0] != factor[0, 0]:  # NaN: not positive definite
        return None
    return _umath_linalg.solve1(system, rhs)


FLOAT_BLOCK_MAX = 8
"""The largest unit whose step ``_step_floats`` solves on Python floats; a problem with a larger one goes to
NumPy's LAPACK (``_step``). Measured, one step of one unit: on floats 0.6-0.7x LAPACK's time at 3-4 joints,
0.9x at 6, 1.0x at 7 and 1.2x at 8 for a pass with no joint held (the unrolled LDL^T's products grow as n^3 / 6,
LAPACK's gufunc calls are ~15 us whatever the size), 0.6x at 8 and 0.8x at 10 with a held joint (a masked system
and a second pass through NumPy); in the loop, svh_like's unit of 7 and the units of 4 of hand16, allegro_like and
leap_like frame 0.9x the time, shadow_like's unit of 20 1.14x. The two factorizations round differently: on
ill-conditioned steps (targets out of reach) the joints differ from LAPACK's by up to 1e-7 rad, as LAPACK's own
do between CPUs (its kernels with and without fused multiply-adds)."""


def _damping_shifts(mu: float, mean: float, entries: Sequence[float], joint_scale: bool) -> list[float]:
    """The damping shifts on the diagonal of a unit's free joints, from its damping ``mu`` and mean diagonal over
    its free joints ``mean``: mu mean + eps each, or (``joint_scale``) mu (the joint's own diagonal entry of
    ``entries``, at least ``JOINT_SCALE_MIN`` of the mean, + eps mean + eps), no absolute term."""
    if joint_scale:
        least, small = JOINT_SCALE_MIN * mean, _EPS * mean  # (the floor as max(entry, least) picks it, NaN kept)
        return [mu * ((least if least > entry else entry) + small + _EPS) for entry in entries]
    return [mu * mean + _EPS] * len(entries)


BlockSolver = Callable[[list[list[float]], Sequence[float] | dict[int, float], list[float], float], list[float] | None]
"""``solver(rows, gradient, diagonal, mu)``: ``-(A + diag(shifts))^-1 g`` for ``A`` the block of ``rows``
(``(D, D)`` lists) on a unit's free joints, ``g`` the entries of ``gradient`` there (indexed by joint: a list,
or a dict of the free joints) and ``shifts`` the unit's damping shifts (``_damping_shifts`` of ``mu`` and the
mean of ``diagonal`` ``(D,)`` over its free joints), or None where the damped block is not positive definite."""


def _solver_groups(free: tuple[int, ...], joint_scale: bool, mu: str, prefix: str) -> list[tuple[list[str], str]]:
    """The lines of the damped solve of the joints ``free`` (``_block_solver``'s formula; the damping ``mu`` an
    expression, the variables named with ``prefix``) in groups, each with the pivot that must be > 0 for the next
    group to run (the last group's, "": none): the mean diagonal, the shifts and row 0's pivot; each row's entries
    of ``L`` and its pivot; then ``L``, ``D`` and ``L^T`` solved in turn, the step's entries ``{prefix}x{i}``."""
    size, p = len(free), prefix
    if not size:
        return []
    total = "".join(f" + diagonal[{joint}]" for joint in free)  # summed in joint order, from 0.0
    shifts = ", ".join(f"{p}s{i}" for i in range(size))
    entries = ", ".join(f"diagonal[{joint}]" for joint in free)
    lines = [f"{p}mean = (0.0{total}) / {size}", f"{shifts}, = shifts({mu}, {p}mean, ({entries},), {joint_scale})"]
    lines += [f"{p}r{i} = rows[{joint}]" for i, joint in enumerate(free)]
    groups = []
    for i in range(size):
        for j in range(i):  # L_ij = (A_ij - sum_k L_ik L_jk D_k) / D_j
            terms = "".join(f" - {p}l{i}_{k} * {p}l{j}_{k} * {p}d{k}" for k in range(j))
            lines.append(f"{p}l{i}_{j} = ({p}r{i}[{free[j]}]{terms}) / {p}d{j}")
        terms = "".join(f" - {p}l{i}_{k} * {p}l{i}_{k} * {p}d{k}" for k in range(i))  # D_ii = A_ii - sum L_ik^2 D_k
        lines.append(f"{p}d{i} = {p}r{i}[{free[i]}] + {p}s{i}{terms}")
        groups.append((lines, f"{p}d{i}"))
        lines = []
    for i, joint in enumerate(free):  # L y = -g
        terms = "".join(f" - {p}l{i}_{k} * {p}y{k}" for k in range(i))
        lines.append(f"{p}y{i} = -gradient[{joint}]{terms}")
    for i in reversed(range(size)):  # D z = y, L^T x = z
        terms = "".join(f" - {p}l{k}_{i} * {p}x{k}" for k in range(i + 1, size))
        lines.append(f"{p}x{i} = {p}y{i} / {p}d{i}{terms}")
    return [*groups, (lines, "")]


@functools.cache
def _block_solver(free: tuple[int, ...], joint_scale: bool) -> BlockSolver:
    """The ``BlockSolver`` of the joints ``free`` (``joint_scale``: each joint's shift from its own diagonal
    entry) as straight-line Python: the mean diagonal and the shifts, the square-root-free Cholesky
    factorization ``A + diag(shifts) = L D L^T`` (unit lower ``L``) with the test LAPACK's ``potrf`` makes (a
    pivot ``D_ii`` = ``L_ii^2`` not > 0, or NaN, fails), then ``L``, ``D`` and ``L^T`` solved in turn (on one
    joint, a division). One formula for every size, unrolled here (``_solver_groups``)."""
    lines = []
    for group, pivot in _solver_groups(free, joint_scale, "mu", ""):
        lines += group + ([f"if not {pivot} > 0.0:", "    return None"] if pivot else [])
    lines.append(f"return [{', '.join(f'x{i}' for i in range(len(free)))}]")
    namespace: dict[str, object] = {"shifts": _damping_shifts}
    exec("def solve(rows, gradient, diagonal, mu):\n" + "".join(f"    {line}\n" for line in lines), namespace)
    return cast(BlockSolver, namespace["solve"])


FirstPasses = Callable[..., tuple[list[int], dict[int, list[float] | None]]]
"""``first(rows, gradient, diagonal, damping, theta, lower, upper, active, held, moved)``: the first projection pass
of each active unit with no joint held whose damped block is positive definite and whose step crosses no bound,
written into ``moved`` (the joints, a list); returns the other active units, which ``_step_floats`` steps one by
one, and the first solve of those that tried one (its step where it crosses a bound, None where the damped block is
not positive definite)."""


@dataclass(frozen=True)
class _UnitSteps:
    """The units of ``_step_floats``: each one's joints, ``joint_scale``, their ``FirstPasses`` (``_unit_steps``)."""

    joints: tuple[tuple[int, ...], ...]
    joint_scale: bool
    first: FirstPasses


@functools.lru_cache(maxsize=256)
def _unit_steps(joints: tuple[tuple[int, ...], ...], joint_scale: bool) -> _UnitSteps:
    """The ``_UnitSteps`` of units of ``joints``: their ``FirstPasses`` as straight-line Python, each unit's solve
    ``_block_solver``'s lines (``_solver_groups``) on all its joints, its steps tested against the bounds as
    ``_step_floats`` does. A tracking step (no joint held, no bound crossed) then makes no call per unit."""
    lines = ["left, tried = [], {}"]
    for unit, free in enumerate(joints):
        if not free:
            continue
        p = f"u{unit}_"
        held = " or ".join(f"held[{joint}]" for joint in free)
        lines += [f"if active[{unit}] and not ({held}):", f"    {p}ok = True"]
        for group, pivot in _solver_groups(free, joint_scale, f"damping[{unit}]", p):
            lines += [f"    if {p}ok:", *(f"        {line}" for line in group)]
            if pivot:
                lines.append(f"        {p}ok = {pivot} > 0.0")
        values = [f"theta[{joint}] + {p}x{i}" for i, joint in enumerate(free)]
        lines += [f"    if {p}ok:", *(f"        {p}v{i} = {value}" for i, value in enumerate(values))]
        crossing = " or ".join(f"{p}v{i} < lower[{joint}] or {p}v{i} > upper[{joint}]" for i, joint in enumerate(free))
        lines += [
            f"        if {crossing}:",
            f"            tried[{unit}] = [{', '.join(f'{p}x{i}' for i in range(len(free)))}]",
        ]
        lines += [f"            left.append({unit})", "        else:"]
        lines += [f"            moved[{joint}] = {p}v{i}" for i, joint in enumerate(free)]
        lines += ["    else:", f"        tried[{unit}] = None", f"        left.append({unit})"]
        lines += [f"elif active[{unit}]:", f"    left.append({unit})"]
    lines.append("return left, tried")
    namespace: dict[str, object] = {"shifts": _damping_shifts}
    source = "def first(rows, gradient, diagonal, damping, theta, lower, upper, active, held, moved):\n"
    exec(source + "".join(f"    {line}\n" for line in lines), namespace)
    return _UnitSteps(joints, joint_scale, cast(FirstPasses, namespace["first"]))


_UNTRIED = object()
"""``_step_floats``' mark of a unit whose first solve ``units.first`` did not try (a held joint)."""


def _step_floats(
    normal: np.ndarray,
    curvature: np.ndarray | None,
    gradient: list[float],
    theta: list[float],
    lower: list[float],
    upper: list[float],
    damping: Sequence[float],
    held: list[bool],
    passes: int,
    units: _UnitSteps,
    active: Sequence[bool],
) -> np.ndarray:
    """``_step`` of units of at most ``FLOAT_BLOCK_MAX`` joints on Python floats: each active unit's block of
    ``normal + curvature`` with its damping shift factored and solved by ``_block_solver``, its own
    Gauss-Newton fallback (``normal`` alone from the pass where the damped system is not positive definite; no
    step where that is not either), its own projection passes over its free joints (held joints: a step of 0,
    or onto the bound they crossed). The joints of units not ``active`` stay. ``(D,)`` candidate joints. The units'
    first passes where no joint is held run as one straight-line function (``units.first``); a unit it leaves
    (a held joint, a crossed bound, a block not positive definite) steps here, from the first solve it made."""
    model_rows = (normal if curvature is None else normal + curvature).tolist()
    normal_rows = model_rows if curvature is None else None
    diagonal = normal.diagonal().tolist()
    moved = list(theta)
    left, tried = (
        units.first(model_rows, gradient, diagonal, damping, theta, lower, upper, active, held, moved)
        if passes
        else ([], {})
    )
    held = list(held)  # the bound joints, then those that cross a bound
    for unit in left:
        joints, mu = units.joints[unit], damping[unit]
        rows = model_rows
        pinned: list[tuple[int, float]] = []  # the crossed joints and their steps onto their bounds
        attempt = tried.get(unit, _UNTRIED)  # the first solve, as ``units.first`` made it
        for _ in range(passes):
            for joint, step in pinned:
                moved[joint] = theta[joint] + step
            free = [joint for joint in joints if not held[joint]]
            solver = _block_solver(tuple(free), units.joint_scale)
            solved = None
            while solved is None:
                slope: Sequence[float] | dict[int, float] = gradient  # with pinned joints: plus their steps' part
                if pinned:
                    slope = {row: gradient[row] + sum([rows[row][at] * step for at, step in pinned]) for row in free}
                solved = (
                    solver(rows, slope, diagonal, mu) if attempt is _UNTRIED else cast("list[float] | None", attempt)
                )
                attempt = _UNTRIED
                if solved is None:
                    if rows is normal_rows:  # no step (rejected, the damping grows)
                        solved = [0.0] * len(free)
                    else:  # not positive definite: Gauss-Newton from here on
                        rows = normal_rows = normal.tolist()
            crossed = False
            for joint, step in zip(free, solved, strict=True):
                value = moved[joint] = theta[joint] + step
                if value < lower[joint] or value > upper[joint]:
                    crossed = held[joint] = True
                    pinned.append((joint, min(max(value, lower[joint]), upper[joint]) - theta[joint]))
            if not crossed:
                break
    raised = [low if value < low else value for value, low in zip(moved, lower, strict=True)]  # max(value, low)
    return np.array([high if value > high else value for value, high in zip(raised, upper, strict=True)])


def _step(
    normal: np.ndarray,
    curvature: np.ndarray | None,
    gradient: np.ndarray,
    theta: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    damping: float | Sequence[float],
    held: np.ndarray,
    passes: int,
    joint_scale: bool = False,
    labels: Sequence[int] | None = None,
) -> np.ndarray | None:
    """The projected damped step's candidate joints (``least_squares._step``): on ``normal + curvature`` while
    that damped system is positive definite, on the Gauss-Newton ``normal`` alone otherwise.

    With ``labels`` (each joint's unit, ``(D,)``) and ``damping`` (each unit's, ``(C,)``), every unit's step at
    once: the units share no residual group, so the systems are block diagonal and one solve is the units' own
    (each its own mean diagonal and damping, its joints' passes unchanged once it has none crossing); None where
    a damped system is not positive definite (which unit's is not known: the caller steps unit by unit). The
    damping's shift of each joint and the passes' bound tests are on floats (a few entries each)."""
    dof = theta.shape[0]
    fixed = None  # the held joints' steps onto their bounds (None: 0, until one crosses)
    moved = theta  # no pass: no step
    model = normal if curvature is None else normal + curvature
    diagonal = normal.diagonal()
    diagonal_floats = diagonal.tolist()
    lower_floats, upper_floats = lower.tolist(), upper.tolist()
    held_floats = held.tolist()
    for _ in range(passes):
        free = ~held
        free_count = dof - sum(held_floats)
        loose = free_count == dof  # no joint held: the masks below keep every entry (the same values, fewer ops)
        means: list[float]  # each unit's mean diagonal over its free joints, and its damping
        if labels is None:
            means, mus = [float(diagonal.dot(free)) / max(free_count, 1)], [cast(float, damping)]
        else:  # sums in joint order, as a bincount's
            mus = list(cast(Sequence[float], damping))
            totals, counts = [0.0] * len(mus), [0.0] * len(mus)
            for label, entry, on in zip(labels, diagonal_floats, held_floats, strict=True):
                weight = 0.0 if on else 1.0
                totals[label] += entry * weight
                counts[label] += weight
            means = [total / max(count, 1.0) for total, count in zip(totals, counts, strict=True)]
        shift: float | list[float] | np.ndarray
        if labels is None:  # without joint_scale one shift for every joint
            shift = _damping_shifts(mus[0], means[0], diagonal_floats if joint_scale else [0.0], joint_scale)
            shift = shift if joint_scale else shift[0]
        else:  # each joint's from its unit's damping and mean
            shift = [
                _damping_shifts(mus[label], means[label], (entry,), joint_scale)[0]
                for label, entry in zip(labels, diagonal_floats, strict=True)
            ]
        rhs = -gradient if fixed is None else -(gradient + model.dot(fixed))
        if loose:
            system = model.copy()
        else:
            shift = np.where(held, 1.0, shift)
            rhs[held] = 0.0
            system = model * (free[:, None] & free)
        system.reshape(-1)[:: dof + 1] += shift
        solved = _cholesky_solve(system, rhs)
        if solved is None and labels is not None:
            return None
        if solved is None and model is not normal:  # not positive definite: Gauss-Newton from here on
            model = normal
            rhs = -(gradient + model @ (np.zeros(dof) if fixed is None else fixed)) * free
            system = model * (free[:, None] & free)
            system.reshape(-1)[:: dof + 1] += shift
            solved = _cholesky_solve(system, rhs)
        if solved is None:  # no step (rejected, the damping grows)
            solved = np.zeros(dof)
        moved = theta + (solved if loose else np.where(held, 0.0 if fixed is None else fixed, solved))
        crossing = [
            not on and (value < low or value > high)
            for on, value, low, high in zip(held_floats, moved.tolist(), lower_floats, upper_floats, strict=True)
        ]
        if not any(crossing):
            if loose:  # every joint within its bounds
                return moved
            break
        fixed = np.where(crossing, np.minimum(np.maximum(moved, lower), upper) - theta, 0.0 if fixed is None else fixed)
        held_floats = [on or cross for on, cross in zip(held_floats, crossing, strict=True)]
        held = np.array(held_floats)
    return np.minimum(np.maximum(moved, lower), upper)


def tip_term(goal: np.ndarray, weight: np.ndarray, tolerance: float, unit: np.ndarray | None) -> _Term:
    """A ``LinkResidual`` on every tip in order as arrays: targets ``goal`` ``(T, 3)``, weights ``(T,)``, the stop
    ``tolerance`` and each tip's unit ``(T,)`` (C where no joint moves it; None for one unit)."""
    return _Term(_ALL, None, goal, weight, None, False, None, unit, tolerance)


_ALL = np.zeros(0, dtype=np.int64)
"""``tip_term``'s task: any array (``_measure`` reads the task only as a link term's mark; spread None: every tip)."""


class FloatSolution(NamedTuple):
    """What ``solve_floats`` returns for one sample."""

    theta: np.ndarray  # (D,) the joints
    cost: float
    iterations: int
    converged: list[bool]  # per unit
    bound: list[bool]  # (D,) the joints held on a bound at the end
    tips: np.ndarray  # (T, 3) the tips at the joints
    met: list[bool]  # per unit: its groups in terms with a tolerance are all met
    unit_iterations: list[int]  # per unit: the iterations it stepped in (``iterations`` is their largest)


@np.errstate(invalid="ignore")
def solve_floats(
    tree: FloatTree,
    arrays: list[_Term],
    initial: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    held: np.ndarray,
    settings: LeastSquaresSettings,
    units: _Units | None = None,
    damping: Sequence[float] | None = None,
    active: Sequence[bool] | None = None,
    near: Sequence[bool] | None = None,
) -> FloatSolution:
    """``solve_least_squares`` of one sample of the terms ``arrays`` (``_terms``, ``tip_term``). Each unit has
    its own damping, acceptance and stopping tests, and its own block of the step (the units share no residual
    group). ``damping`` and ``active`` (per unit): the state of a sample that the batched loop hands on mid-way
    (its damping so far, the units still iterating; default: ``settings.damping``, all), and ``near``, the units whose
    next step is tested for a predicted flat cost (``PREDICTED_AFTER``; default: none). NumPy's
    invalid-value state is off inside: a failed factorization, ``_cholesky_solve``'s test, is NaN."""
    units = units or _Units(1, (slice(None),))
    count = units.count
    joint_scale = settings.damping_scale == "joint"
    second = settings.second_order
    theta = np.minimum(np.maximum(initial, lower), upper)
    rows = _Rows.of(tree, arrays, second, count)
    cost, gradient, normal, pending, (met, squares), first_tips = _evaluate(tree, arrays, theta, second, count, rows)
    curvature = None  # the curvature term at theta, from ``pending`` once a step needs it
    tips: np.ndarray | None = first_tips
    judged: list[int] = []  # the unit of each of ``squares``' groups
    for term in arrays:
        if term.tolerance is not None:
            groups = term.weight.shape[0] * (3 if term.per_coordinate else 1)
            judged += [0] * groups if term.unit is None else term.unit.tolist()
    tolerance_units = set(judged)
    if damping is None:  # ``settings.unit_damping``, or ``settings.damping`` for every unit
        damping = settings.unit_damping or [settings.damping] * count
        if len(damping) != count:
            raise ValueError(f"LeastSquaresSettings.unit_damping has {len(damping)} values for {count} units")
    damping = list(damping)
    floor = max(settings.damping_min, 10.0 * _EPS)
    iterations, converged, active = 0, [False] * count, [True] * count if active is None else list(active)
    unit_iterations = [0] * count
    near = [False] * count if near is None else list(near)
    # with several units (the only case that reads them) each unit's joints are an index array and members is set
    unit_joints = cast(tuple[np.ndarray, ...], units.joints)
    unit_members = cast(np.ndarray, units.members)
    stepped: list[bool] = []  # the units iterating at the last step, and (D,) the joints of the others
    resting: np.ndarray | None = None
    # the per-joint and per-unit bookkeeping on floats: on a few entries a Python comparison costs less than a
    # NumPy call
    held_floats, lower_floats, upper_floats = held.tolist(), lower.tolist(), upper.tolist()
    theta_floats = theta.tolist()
    block_joints = [list(range(theta.shape[0]))] if count == 1 else cast(list[list[int]], units.joint_lists)
    small_blocks = max(map(len, block_joints)) <= FLOAT_BLOCK_MAX
    unit_steps = _unit_steps(tuple(map(tuple, block_joints)), joint_scale) if small_blocks else None
    for _ in range(settings.max_iterations):
        for unit in range(count):
            if active[unit] and met[unit]:
                converged[unit], active[unit] = True, False
        if not any(active):
            break
        gradient_floats = gradient.tolist()
        bound_floats = [
            keep or (at <= low and slope > 0) or (at >= high and slope < 0)
            for keep, at, low, high, slope in zip(
                held_floats, theta_floats, lower_floats, upper_floats, gradient_floats, strict=True
            )
        ]
        projected = units.largest(
            [0.0 if on else abs(slope) for on, slope in zip(bound_floats, gradient_floats, strict=True)]
        )
        for unit in range(count):
            if active[unit] and projected[unit] <= settings.gradient_tolerance:
                converged[unit], active[unit] = True, False
        if not any(active):
            break
        passes = settings.projection_passes
        if pending is not None and curvature is None:
            curvature = _curvature(tree, pending)
        candidate: np.ndarray | None  # None: the units step one by one (below)
        if small_blocks:
            candidate = _step_floats(
                normal, curvature, gradient_floats, theta_floats, lower_floats, upper_floats, damping, bound_floats,
                passes, cast(_UnitSteps, unit_steps), active,
            )  # fmt: skip
        elif count == 1:
            bound = np.array(bound_floats)
            candidate = _step(normal, curvature, gradient, theta, lower, upper, damping[0], bound, passes, joint_scale)
        else:  # every active unit at once; unit by unit where a system is not positive definite
            bound = np.array(bound_floats)
            if active != stepped:  # the joints of the units no longer iterating, held (None: every unit iterates)
                stepped, resting = list(active), None if all(active) else ~np.array(active)[units.labels]
            still = bound if resting is None else bound | resting
            candidate = _step(
                normal, curvature, gradient, theta, lower, upper, damping, still, passes, joint_scale, units.label_list
            )
        if candidate is None:
            candidate = theta.copy()
            for unit, joints in enumerate(unit_joints):
                if active[unit]:
                    block = np.ix_(joints, joints)
                    candidate[joints] = _step(
                        normal[block],
                        None if curvature is None else curvature[block],
                        gradient[joints],
                        theta[joints],
                        lower[joints],
                        upper[joints],
                        damping[unit],
                        bound[joints],
                        settings.projection_passes,
                        joint_scale,
                    )
        candidate_floats = candidate.tolist()
        tolerance = settings.cost_tolerance
        if settings.predicted_tolerance > 0.0 and any(near):  # units whose step is predicted flat stop, unevaluated
            slopes = units.sums(
                [
                    slope * (new - old)
                    for slope, new, old in zip(gradient_floats, candidate_floats, theta_floats, strict=True)
                ]
            )  # g^T d of each unit
            flat_slopes = [
                unit
                for unit in range(count)
                if active[unit]
                and near[unit]
                and unit not in tolerance_units
                and abs(slopes[unit]) <= settings.predicted_tolerance * cost[unit]
            ]  # not a unit with a tolerance group (its test, or the flat cost's)
            for unit in flat_slopes:
                converged[unit], active[unit] = True, False
                candidate[unit_joints[unit]] = theta[unit_joints[unit]]
            if not any(active):
                break
            if flat_slopes:
                candidate_floats = candidate.tolist()
        new_cost, new_gradient, new_normal, new_pending, (new_met, new_squares), new_tips = _evaluate(
            tree, arrays, candidate, second, count, rows
        )
        change = units.largest([abs(new - old) for new, old in zip(candidate_floats, theta_floats, strict=True)])
        gained = [False] * (count + 1)  # some tolerance group came closer by more than cost_tolerance of its own
        accepted = [new_cost[unit] < cost[unit] and active[unit] for unit in range(count)] + [False]
        for group, (unit, old, new) in enumerate(zip(judged, squares, new_squares, strict=True)):
            if old - new > tolerance * old:
                gained[unit] = True
            if accepted[unit]:
                squares[group] = new
        taken = []  # the units whose part of the step is accepted
        stepping = [unit for unit in range(count) if active[unit]]
        for unit in stepping:
            unit_iterations[unit] += 1
        for unit in range(count):
            if not active[unit]:
                continue
            accept = new_cost[unit] < cost[unit]
            tiny_step = change[unit] <= settings.step_tolerance
            flat = abs(cost[unit] - new_cost[unit]) <= settings.cost_tolerance * cost[unit] and not gained[unit]
            stuck = not accept and damping[unit] >= settings.damping_max
            near[unit] = accept and cost[unit] - new_cost[unit] <= PREDICTED_AFTER * cost[unit]
            if accept:
                taken.append(unit)
                cost[unit], met[unit] = new_cost[unit], new_met[unit]
            factor = settings.damping_decrease if accept else settings.damping_increase
            damping[unit] = min(max(damping[unit] * factor, floor), settings.damping_max)
            if tiny_step or flat or stuck:
                converged[unit], active[unit] = True, False
        if taken and len(taken) == len(stepping):  # every stepping unit's: the candidate (the others were held)
            theta, gradient, normal, tips = candidate, new_gradient, new_normal, new_tips
            theta_floats = candidate_floats
            pending, curvature = new_pending, None
        elif taken:  # the accepted units' joints and their blocks of the (block diagonal) matrices
            moved = cast(np.ndarray, unit_members[taken].any(0))  # (D,) the accepted units' joints
            pairs = moved[:, None] & moved
            theta, gradient = np.where(moved, candidate, theta), np.where(moved, new_gradient, gradient)
            theta_floats = theta.tolist()
            normal = np.where(pairs, new_normal, normal)
            if curvature is not None:
                curvature = np.where(pairs, _curvature(tree, cast(Curvature, new_pending)), curvature)
            tips = None  # some units' tips are the candidate's, the others' the old ones: measured at the end
        iterations += 1
        if not any(active):
            break
    held_at_end = [  # held, or on a bound that the gradient leads out of (on floats: a few entries)
        keep or (at <= low and slope >= 0) or (at >= high and slope <= 0)
        for keep, at, low, high, slope in zip(
            held_floats, theta_floats, lower_floats, upper_floats, gradient.tolist(), strict=True
        )
    ]
    tips = tree.tips(theta) if tips is None else tips
    return FloatSolution(theta, sum(cost), iterations, converged, held_at_end, tips, met, unit_iterations)


def float_tree(model: KinematicModel, vectors: tuple[tuple[int, int | None], ...] | None = None) -> FloatTree | None:
    """The ``FloatTree`` of ``model`` (of the ``vectors`` between its tips: ``FloatTree.of``; kept per model and
    vectors), or None where the float path does not serve it: not a ``KinematicTree``, or a learnable coupling
    (composed at every call)."""
    if not isinstance(model, KinematicTree) or model.learnable:
        return None
    kept = _cache.setdefault(model, {})
    tree = kept.get(vectors)
    if tree is None:
        tree = kept[vectors] = FloatTree.of(model, vectors)
    return tree


def solve_few(
    tree: FloatTree,
    terms: Sequence[object],
    initial: Tensor,
    lower: Tensor,
    upper: Tensor,
    held: Tensor | None,
    settings: LeastSquaresSettings,
    units: Units,
    group_units: Sequence[Tensor | None],
    state: tuple[Tensor, Tensor, Tensor, Tensor] | None = None,
    problems: Tensor | None = None,
) -> LeastSquaresSolution:
    """``solve_least_squares`` of a few samples ``(N, D)``, one after the other on floats, with ``units`` and each
    term's groups' units (``least_squares_problem.group_units``, None for one unit); ``state``: where the
    batched loop hands samples on mid-way, their damping and units still iterating ``(N, C)``, iterations so far
    ``(N,)`` and units whose next step is tested for a predicted flat cost ``(N, C)`` (the iterations returned
    count them, each unit's only its steps here; a unit not iterating is not converged here); ``problems``
    ``(N,)``: samples of one label are starts of one problem (``solve_least_squares``'s ``race``): a unit met in
    one does not iterate in the later ones."""
    lower_floats, upper_floats = lower.detach().double().numpy(), upper.detach().double().numpy()
    dof = initial.shape[1]
    always = np.zeros(dof, dtype=bool) if held is None else held.cpu().numpy()
    starts = initial.detach().double().numpy()
    split = _Units.of(units)
    tips = tree.tip_frame.shape[0]
    damping, active, done, near = (None, None, [0] * initial.shape[0], None) if state is None else (
        state[0].double().tolist(), state[1].tolist(), state[2].tolist(), state[3].tolist()
    )  # fmt: skip
    labels = None if problems is None else problems.tolist()
    met: dict[int, list[bool]] = {}  # each problem's units met so far
    outcomes = []
    for i in range(initial.shape[0]):
        going = None if active is None else active[i]
        if labels is not None:  # the units met in an earlier start of the problem do not iterate
            own = met.get(labels[i], [False] * units.count)
            going = [not stop and still for stop, still in zip(own, going or [True] * units.count, strict=True)]
        outcome = solve_floats(
            tree,
            _terms(terms, i, tips, group_units),
            starts[i],
            lower_floats,
            upper_floats,
            always,
            settings if state is None else replace(settings, max_iterations=settings.max_iterations - done[i]),
            split,
            None if damping is None else damping[i],
            going,
            None if near is None else near[i],
        )
        if labels is not None:
            met[labels[i]] = [before or now for before, now in zip(own, outcome.met, strict=True)]
        outcomes.append(outcome)
    theta = np.array([outcome.theta for outcome in outcomes]).reshape(-1, dof)
    converged = torch.tensor([outcome.converged for outcome in outcomes], dtype=torch.bool).reshape(-1, units.count)
    stepped = [outcome.unit_iterations for outcome in outcomes]
    return LeastSquaresSolution(
        torch.from_numpy(theta).to(initial.dtype),
        torch.tensor([outcome.cost for outcome in outcomes], dtype=initial.dtype),
        torch.tensor([outcome.iterations + done[i] for i, outcome in enumerate(outcomes)], dtype=torch.int32),
        converged.all(-1),
        torch.from_numpy(np.array([outcome.bound for outcome in outcomes], dtype=bool).reshape(-1, dof)),
        units.joint_unit,
        converged,
        torch.tensor(stepped, dtype=torch.int32).reshape(-1, units.count),  # this call's (a tail adds the loop's)
    )


FloatUnits = _Units
"""``Units`` as NumPy (``FloatUnits.of(units)``), what ``solve_floats`` takes."""


def float_terms(terms: Sequence[object], tips: int, group_units: Sequence[Tensor | None] | None = None) -> list[_Term]:
    """The first sample of ``terms`` (``LinkResidual``, ``JointResidual``) as the arrays that ``solve_floats`` reads
    (owned copies: a caller that solves one problem after another, as the online retargeter does, writes new
    targets and weights into them), each group with its unit from ``group_units`` (``least_squares_problem.
    group_units``; None for one unit), on a tree of ``tips`` tips."""
    arrays = _terms(terms, 0, tips, group_units)
    for term in arrays:
        term.target, term.weight = term.target.copy(), term.weight.copy()
    return arrays
