"""The latency path of ``solve_least_squares``: one sample on NumPy float64 arrays.

An online retargeter solves one frame at a time, where the batched loop's cost is per-op torch
overhead (a few hundred small tensor ops per iteration). ``FloatTree.of(tree)`` flattens a
``KinematicTree`` once into NumPy arrays (each moving joint's parent, constant transform, axis and
kind by depth, the coupling A and b, each tip's frame and offset); ``solve_floats`` then runs the same
iteration as ``solve_least_squares`` (the same reweighting, projected damped step with its active set,
acceptance on the true cost, damping and stopping rules, on the same ``LinkResidual`` and
``JointResidual`` terms, their tensors read as arrays) for one sample. Its results equal the batched
loop's to rounding (tests/test_retarget.py checks them side by side).
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..model.layout import Layout
from ..model.tree import KinematicTree
from .least_squares_problem import (
    JOINT_SCALE_MIN,
    JointResidual,
    LeastSquaresSettings,
    LeastSquaresSolution,
    LinkResidual,
    Units,
)

__all__ = ["FloatTree", "float_tree", "solve_floats", "solve_few"]

_cache: weakref.WeakKeyDictionary[KinematicTree, FloatTree] = weakref.WeakKeyDictionary()


def _cross_matrices() -> np.ndarray:
    matrices = np.zeros((3, 3, 3))
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # [v]x_ab = -eps_abc v_c
        matrices[c, a, b], matrices[c, b, a] = -1.0, 1.0
    return matrices.reshape(3, 9)


_CROSS = _cross_matrices()
"""``(3, 9)``: v @ _CROSS is [v]x ``(3, 3)`` flattened (the Levi-Civita symbol, [v]x_ab = -eps_abc v_c)."""


@dataclass(frozen=True)
class FloatTree:
    """A ``KinematicTree`` as float64 arrays, its n moving joints by depth (``Layout``).

    Attributes:
        levels: per depth, (joint indices ``(k,)``, their parents ``(k,)`` (n for the root)).
        rotation, translation: ``(n, 3, 3)``, ``(n, 3)`` each joint's constant transform from its parent frame.
        cross, square: ``(n, 3, 3)`` R0 K and R0 K^2 (K = [a]x, zero for a prismatic joint).
        revolute_axis, prismatic_axis: ``(n, 3)`` a of the revolute / prismatic joints, 0 for the others.
        slide: ``(n, 3)`` R0 a of the prismatic joints, 0 for the others.
        matrix, bias: ``(n, D)``, ``(n,)`` q_full = A q + b by depth.
        tip_frame: ``(T,)`` each tip's joint frame (n: the root); tip_offset: ``(T, 3)`` the tip in it.
        moves: ``(T, n)`` joint j moves tip t.
        above: ``(n, n)`` revolute joint i is joint j or one of its ancestors (the pairs where
            d^2 p / dq_i dq_j = a_i x dp/dq_j; zero elsewhere).
    """

    levels: tuple[tuple[np.ndarray, np.ndarray], ...]
    rotation: np.ndarray
    translation: np.ndarray
    cross: np.ndarray
    square: np.ndarray
    revolute_axis: np.ndarray
    prismatic_axis: np.ndarray
    slide: np.ndarray
    matrix: np.ndarray
    bias: np.ndarray
    tip_frame: np.ndarray
    tip_offset: np.ndarray
    moves: np.ndarray
    above: np.ndarray

    @classmethod
    def of(cls, tree: KinematicTree) -> FloatTree:
        layout = Layout.of(tree.robot, tree.root_name)
        order, index = layout.order, layout.index
        count = len(order)
        transforms = np.array([layout.origin[joint.name][1].numpy() for joint in order]).reshape(count, 4, 4)
        rotation, translation = transforms[:, :3, :3], transforms[:, :3, 3]
        axis = np.array([joint.axis for joint in order], dtype=np.float64).reshape(count, 3)
        revolute = np.array([joint.kind != "prismatic" for joint in order], dtype=bool)
        cross = np.zeros((count, 3, 3))
        x, y, z = axis.T
        cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -z, y, -x
        cross[:, 1, 0], cross[:, 2, 0], cross[:, 2, 1] = z, -y, x
        cross = cross * revolute[:, None, None]
        parents = np.array([index[layout.origin[joint.name][0]] for joint in order], dtype=np.int64)
        depth = np.array([layout.depth[joint.name] for joint in order])
        levels = tuple(
            (np.flatnonzero(depth == level), parents[depth == level])
            for level in range(1, int(depth.max(initial=0)) + 1)
        )
        with torch.no_grad():  # A and b through the public map q -> A q + b, rows by depth
            basis = torch.cat((torch.zeros(1, tree.dof), torch.eye(tree.dof))).to(tree.limits)
            full = tree.joints(basis).double().cpu().numpy()  # (1 + D, n) in full_joint_names order
        rows = [tree.full_joint_names.index(joint.name) for joint in order]
        bias, matrix = full[0, rows], (full[1:, rows] - full[0, rows]).T
        frames = np.array([index[layout.placement[tip][0]] for tip in tree.tip_names], dtype=np.int64)
        offsets = np.array([layout.placement[tip][1][:3, 3].numpy() for tip in tree.tip_names]).reshape(-1, 3)
        moves = np.zeros((len(frames), count), dtype=bool)
        for tip, frame in enumerate(frames):
            moves[tip, layout.path(int(frame))] = True
        above = np.zeros((count, count), dtype=bool)
        for joint in range(count):
            above[layout.path(joint), joint] = True
        above &= revolute[:, None]
        return cls(
            levels,
            rotation,
            translation,
            rotation @ cross,
            rotation @ cross @ cross,
            axis * revolute[:, None],
            axis * ~revolute[:, None],
            (rotation @ axis[..., None])[..., 0] * ~revolute[:, None],
            matrix,
            bias,
            frames,
            offsets,
            moves,
            above,
        )

    def tips_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip positions ``(T, 3)`` and their Jacobian ``(T, 3, D)`` at the independent joints ``(D,)``."""
        tips, columns, _ = self.kinematics(theta)
        return tips, columns.transpose(0, 2, 1) @ self.matrix

    def kinematics(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tip positions ``(T, 3)``, their derivatives by the n moving joints ``(T, n, 3)`` (zero where a joint
        does not move a tip) and the revolute joints' axes ``(n, 3)`` in the root frame (zero for a prismatic
        joint), at the independent joints ``(D,)``."""
        q = self.matrix @ theta + self.bias
        count = q.shape[0]
        turn = self.rotation + np.sin(q)[:, None, None] * self.cross + (1.0 - np.cos(q))[:, None, None] * self.square
        shift = self.translation + q[:, None] * self.slide
        rotations = np.empty((count + 1, 3, 3))
        positions = np.empty((count + 1, 3))
        rotations[count], positions[count] = np.eye(3), 0.0
        for joints, parents in self.levels:
            above = rotations[parents]
            rotations[joints] = above @ turn[joints]
            positions[joints] = positions[parents] + (above @ shift[joints][..., None])[..., 0]
        tips = (rotations[self.tip_frame] @ self.tip_offset[..., None])[..., 0] + positions[self.tip_frame]
        joints = rotations[:count]
        axes = (joints @ self.revolute_axis[..., None])[..., 0]  # (n, 3): R_j a_j, 0 for a prismatic joint
        slides = (joints @ self.prismatic_axis[..., None])[..., 0]
        skew = (axes @ _CROSS).reshape(count, 3, 3)  # [a_j]x
        # a_j x (p_t - o_j) = [a_j]x p_t - a_j x o_j
        turning = (skew.reshape(3 * count, 3) @ tips.T).reshape(count, 3, -1).transpose(2, 0, 1)  # (T, n, 3)
        fixed = slides - (skew @ positions[:count, :, None])[..., 0]  # (n, 3)
        return tips, (turning + fixed) * self.moves[..., None], axes

    def curvature(self, columns: np.ndarray, axes: np.ndarray, force: np.ndarray) -> np.ndarray:
        """``(D, D)`` sum_t force_t . d^2 p_t / dtheta^2: the second derivatives of the tips weighted by
        ``force`` ``(T, 3)``, from ``kinematics``' ``columns`` and ``axes``. For revolute i equal to or above
        j, d^2 p / dq_i dq_j = a_i x dp/dq_j, so force . (a_i x c_j) = a_i . (c_j x force); q = A theta + b."""
        count = columns.shape[1]
        skew = (force @ _CROSS).reshape(-1, 3)  # (T 3, 3): [force_t]x; c x f = c^T [f]x as a row
        moment = columns.transpose(1, 0, 2).reshape(count, -1) @ skew  # (n, 3): sum_t c_tj x force_t
        upper = (axes @ moment.T) * self.above  # (n, n), i above or equal to j
        full = upper + upper.T - np.diag(np.diagonal(upper))
        return self.matrix.T @ full @ self.matrix


@dataclass
class _Term:
    """A term's arrays: ``task``, ``origin`` (or None) indices, ``target`` ``(G, 3)`` or ``(D,)``, ``weight``,
    ``spread`` ``(T, G)`` (+1 at each group's task tip, -1 at its origin: the weighted residuals to tip forces),
    ``unit`` ``(G,)`` each group's unit (None for one unit) and the term's ``tolerance``."""

    task: np.ndarray | None
    origin: np.ndarray | None
    target: np.ndarray
    weight: np.ndarray
    huber: float | None
    per_coordinate: bool
    spread: np.ndarray | None = None
    unit: np.ndarray | None = None
    tolerance: float | None = None


@dataclass(frozen=True)
class _Units:
    """``Units`` as NumPy: C, each unit's joints (``slice(None)`` for one unit)."""

    count: int
    joints: tuple[np.ndarray | slice, ...]

    @staticmethod
    def of(units: Units) -> _Units:
        if units.count == 1:
            return _Units(1, (slice(None),))
        labels = units.joint_unit.cpu().numpy()
        return _Units(units.count, tuple(np.flatnonzero(labels == unit) for unit in range(units.count)))


def _terms(
    terms: Sequence[object], sample: int, tips: int, group_units: Sequence[Tensor | None] | None = None
) -> list[_Term]:
    out = []
    for index, term in enumerate(terms):
        if isinstance(term, LinkResidual):
            task = term.task.cpu().numpy()
            origin = None if term.origin is None else term.origin.cpu().numpy()
            target, weight = (value[sample].detach().double().cpu().numpy() for value in (term.target, term.weight))
            spread = np.zeros((tips, task.shape[0]))
            groups = np.arange(task.shape[0])
            spread[task, groups] = 1.0  # one task and at most one origin per group
            if origin is not None:
                spread[origin, groups] -= 1.0
            out.append(_Term(task, origin, target, weight, term.huber, term.per_coordinate, spread))
        elif isinstance(term, JointResidual):
            weight = torch.as_tensor(term.weight, dtype=torch.float64).detach().reshape(-1)
            weight = weight[sample if weight.numel() > 1 else 0].item()
            target = term.target[sample].detach().double().cpu().numpy()
            out.append(_Term(None, None, target, np.full(target.shape, weight), None, False))
        else:
            raise TypeError(f"the float path takes LinkResidual and JointResidual terms, got {type(term).__name__}")
        unit = None if group_units is None else group_units[index]
        out[-1].unit = None if unit is None else unit.cpu().numpy()
        out[-1].tolerance = getattr(term, "tolerance", None)
    return out


def _measure(
    terms: list[_Term], tips: np.ndarray, jacobian: np.ndarray, theta: np.ndarray, units: int = 1
) -> tuple[list[float], np.ndarray, np.ndarray, np.ndarray, tuple[list[bool], np.ndarray]]:
    """Each of the ``units``' cost, the gradient ``(D,)``, the Gauss-Newton matrix ``(D, D)``
    (``least_squares._evaluate``), the tip forces ``(T, 3)`` (sum over groups of W_g r_g on their task tip, minus
    on their origin tip), and (whether each unit's groups in terms with a tolerance are all met, those groups'
    squared distances, 0 where their weight is)."""
    dof = theta.shape[0]
    cost, gradient, normal, force = 0.0, np.zeros(dof), np.zeros((dof, dof)), np.zeros_like(tips)
    costs = np.zeros(units + 1) if units > 1 else None  # entry C: groups no joint moves
    unmet, judged = np.zeros(units + 1), np.zeros(units + 1, dtype=bool)
    squares = []
    for term in terms:
        if term.task is None:  # the joints themselves
            values = theta - term.target
            if costs is None:
                cost += float(term.weight @ (values * values))
            else:
                costs += np.bincount(term.unit, weights=term.weight * values * values, minlength=units + 1)
            gradient += 2.0 * term.weight * values
            normal[np.diag_indices(dof)] += 2.0 * term.weight
            continue
        values, rows = tips[term.task] - term.target, jacobian[term.task]
        if term.origin is not None:
            values, rows = values - tips[term.origin], rows - jacobian[term.origin]
        weight = term.weight
        if term.per_coordinate:
            values, rows, weight = values.reshape(-1, 1), rows.reshape(-1, 1, dof), np.repeat(weight, 3)
        square = (values * values).sum(-1)
        if term.huber is None:
            loss = square
            reweighted = 2.0 * weight
        else:
            delta = term.huber
            distance = np.sqrt(square)
            loss = np.where(distance > delta, distance - 0.5 * delta, 0.5 * square / delta)
            reweighted = weight / np.maximum(distance, delta)
        if costs is None:
            cost += float(weight @ loss)
        else:
            costs += np.bincount(term.unit, weights=weight * loss, minlength=units + 1)
        if term.tolerance is not None:
            counted = np.where(weight > 0, square, 0.0)
            squares.append(counted)
            off = ~(np.sqrt(counted) <= term.tolerance)
            if costs is None:
                unmet[0] += off.sum()
                judged[0] = True
            else:
                unmet += np.bincount(term.unit, weights=off, minlength=units + 1)
                judged[term.unit] = True
        weighted = reweighted[:, None] * values  # W^1/2 (W^1/2 r)
        flat = rows.reshape(-1, dof)
        scaled = flat * np.repeat(reweighted, values.shape[-1])[:, None]
        gradient += flat.T @ weighted.reshape(-1)
        normal += scaled.T @ flat
        force += term.spread @ weighted.reshape(-1, 3)
    met = ((unmet == 0) & judged)[:units].tolist()
    squared = np.concatenate(squares) if squares else np.zeros(0)
    return [cost] if costs is None else costs[:units].tolist(), gradient, normal, force, (met, squared)


def _evaluate(
    tree: FloatTree, terms: list[_Term], theta: np.ndarray, second_order: bool, units: int = 1
) -> tuple[list[float], np.ndarray, np.ndarray, np.ndarray | None, tuple[list[bool], np.ndarray]]:
    """Each unit's cost, the gradient, the Gauss-Newton matrix, (``second_order``) the kinematics' curvature term
    and each unit's tolerance test with its groups' squared distances at ``theta``."""
    tips, columns, axes = tree.kinematics(theta)
    cost, gradient, normal, force, met = _measure(terms, tips, columns.transpose(0, 2, 1) @ tree.matrix, theta, units)
    return cost, gradient, normal, tree.curvature(columns, axes, force) if second_order else None, met


def _cholesky_solve(system: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """``system^-1 rhs``, or None where ``system`` is not positive definite (its Cholesky factorization fails:
    the test; one LU solve is then cheaper than two triangular solves through NumPy)."""
    try:
        np.linalg.cholesky(system)
    except np.linalg.LinAlgError:
        return None
    return np.linalg.solve(system, rhs)


def _step(
    normal: np.ndarray,
    curvature: np.ndarray | None,
    gradient: np.ndarray,
    theta: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    damping: float,
    held: np.ndarray,
    passes: int,
    joint_scale: bool = False,
) -> np.ndarray:
    """The projected damped step's candidate joints (``least_squares._step``): on ``normal + curvature`` while
    that damped system is positive definite, on the Gauss-Newton ``normal`` alone otherwise."""
    dof = theta.shape[0]
    eps = np.finfo(np.float64).eps
    fixed = np.zeros_like(theta)
    step = fixed
    model = normal if curvature is None else normal + curvature
    for _ in range(passes):
        free = ~held
        scale = np.diagonal(normal)[free].sum() / max(int(free.sum()), 1)
        if joint_scale:  # each joint's own diagonal, at least a fraction of the mean
            own = np.maximum(np.diagonal(normal), JOINT_SCALE_MIN * scale)
            shift = np.where(free, damping * (own + eps * scale + eps), 1.0)  # no absolute term
        else:
            shift = np.where(free, damping * scale + eps, 1.0)
        mask = np.outer(free, free)
        rhs = -(gradient + model @ fixed) * free
        system = model * mask
        system[np.diag_indices(dof)] += shift
        solved = _cholesky_solve(system, rhs)
        if solved is None and model is not normal:  # not positive definite: Gauss-Newton from here on
            model = normal
            rhs = -(gradient + model @ fixed) * free
            system = model * mask
            system[np.diag_indices(dof)] += shift
            solved = _cholesky_solve(system, rhs)
        if solved is None:  # no step (rejected, the damping grows)
            solved = np.zeros_like(theta)
        step = np.where(held, fixed, solved)
        moved = theta + step
        crossing = ~held & ((moved < lower) | (moved > upper))
        if not crossing.any():
            break
        fixed = np.where(crossing, np.clip(moved, lower, upper) - theta, fixed)
        held = held | crossing
    return np.minimum(np.maximum(theta + step, lower), upper)


def solve_floats(
    tree: FloatTree,
    terms: Sequence[object],
    initial: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    held: np.ndarray,
    settings: LeastSquaresSettings,
    sample: int = 0,
    units: _Units | None = None,
    group_units: Sequence[Tensor | None] | None = None,
) -> tuple[np.ndarray, float, int, list[bool], np.ndarray]:
    """``solve_least_squares`` of sample ``sample`` of ``terms``: joints ``(D,)``, cost, iterations, whether each
    of the ``units`` (default: one) converged, and the held joints ``(D,)``; ``group_units``: the unit of each
    term's groups (``least_squares_problem.group_units``; None for one unit). Each unit has its own damping,
    acceptance and stopping tests, and its own block of the step (the units share no residual group)."""
    units = units or _Units(1, (slice(None),))
    count = units.count
    joint_scale = settings.damping_scale == "joint"
    arrays = _terms(terms, sample, tree.tip_frame.shape[0], group_units)
    second = settings.second_order
    theta = np.minimum(np.maximum(initial, lower), upper)
    cost, gradient, normal, curvature, (met, squares) = _evaluate(tree, arrays, theta, second, count)
    judged = [
        np.zeros(term.weight.shape[0] * (3 if term.per_coordinate else 1), dtype=np.int64)
        if term.unit is None
        else term.unit
        for term in arrays
        if term.tolerance is not None
    ]
    judged_units = np.concatenate(judged) if judged else None  # the unit of each of ``squares``' groups
    damping = [settings.damping] * count
    floor = max(settings.damping_min, 10.0 * np.finfo(np.float64).eps)
    iterations, converged, active = 0, [False] * count, [True] * count
    for _ in range(settings.max_iterations):
        bound = held | ((theta <= lower) & (gradient > 0)) | ((theta >= upper) & (gradient < 0))
        projected = np.abs(np.where(bound, 0.0, gradient))
        for unit, joints in enumerate(units.joints):
            if active[unit] and (met[unit] or projected[joints].max(initial=0.0) <= settings.gradient_tolerance):
                converged[unit], active[unit] = True, False
        if not any(active):
            break
        if count == 1:
            passes = settings.projection_passes
            candidate = _step(normal, curvature, gradient, theta, lower, upper, damping[0], bound, passes, joint_scale)
        else:
            candidate = theta.copy()
            for unit, joints in enumerate(units.joints):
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
        new_cost, new_gradient, new_normal, new_curvature, (new_met, new_squares) = _evaluate(
            tree, arrays, candidate, second, count
        )
        change = np.abs(candidate - theta)
        gained = [False] * count  # some tolerance group came closer by more than cost_tolerance of its own
        if judged_units is not None:
            closer = squares - new_squares > settings.cost_tolerance * squares
            gained = (np.bincount(judged_units, weights=closer, minlength=count + 1)[:count] > 0).tolist()
            accepted = np.array([new_cost[unit] < cost[unit] and active[unit] for unit in range(count)] + [False])
            squares = np.where(accepted[judged_units], new_squares, squares)
        if count > 1:
            theta, gradient, normal = theta.copy(), gradient.copy(), normal.copy()
            curvature = None if curvature is None else curvature.copy()
        for unit, joints in enumerate(units.joints):
            if not active[unit]:
                continue
            accept = new_cost[unit] < cost[unit]
            tiny_step = change[joints].max(initial=0.0) <= settings.step_tolerance
            flat = abs(cost[unit] - new_cost[unit]) <= settings.cost_tolerance * cost[unit] and not gained[unit]
            stuck = not accept and damping[unit] >= settings.damping_max
            if accept and count == 1:
                theta, gradient, normal, curvature = candidate, new_gradient, new_normal, new_curvature
            elif accept:
                block = np.ix_(joints, joints)
                theta[joints], gradient[joints], normal[block] = (
                    candidate[joints],
                    new_gradient[joints],
                    new_normal[block],
                )
                if curvature is not None:
                    curvature[block] = new_curvature[block]
            if accept:
                cost[unit], met[unit] = new_cost[unit], new_met[unit]
            factor = settings.damping_decrease if accept else settings.damping_increase
            damping[unit] = min(max(damping[unit] * factor, floor), settings.damping_max)
            if tiny_step or flat or stuck:
                converged[unit], active[unit] = True, False
        iterations += 1
        if not any(active):
            break
    bound = held | ((theta <= lower) & (gradient >= 0)) | ((theta >= upper) & (gradient <= 0))
    return theta, sum(cost), iterations, converged, bound


def float_tree(model: Any) -> FloatTree | None:
    """The ``FloatTree`` of ``model`` (kept per model), or None where the float path does not serve it: not a
    ``KinematicTree``, or a learnable coupling (composed at every call)."""
    if not isinstance(model, KinematicTree) or model.learnable:
        return None
    tree = _cache.get(model)
    if tree is None:
        tree = _cache[model] = FloatTree.of(model)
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
) -> LeastSquaresSolution:
    """``solve_least_squares`` of a few samples ``(N, D)``, one after the other on floats, with ``units`` and each
    term's groups' units (``least_squares_problem.group_units``, None for one unit)."""
    bounds = [value.detach().double().numpy() for value in (lower, upper)]
    dof = initial.shape[1]
    always = np.zeros(dof, dtype=bool) if held is None else held.cpu().numpy()
    starts = initial.detach().double().numpy()
    split = _Units.of(units)
    outcomes = [
        solve_floats(tree, terms, starts[i], *bounds, always, settings, i, split, group_units)
        for i in range(initial.shape[0])
    ]
    theta = np.array([outcome[0] for outcome in outcomes]).reshape(-1, dof)
    converged = torch.tensor([outcome[3] for outcome in outcomes], dtype=torch.bool).reshape(-1, units.count)
    return LeastSquaresSolution(
        torch.from_numpy(theta).to(initial.dtype),
        torch.tensor([outcome[1] for outcome in outcomes], dtype=initial.dtype),
        torch.tensor([outcome[2] for outcome in outcomes], dtype=torch.int32),
        converged.all(-1),
        torch.from_numpy(np.array([outcome[4] for outcome in outcomes]).reshape(-1, dof)),
        units.joint_unit,
        converged,
    )
