"""The kinematics' curvature in the batched least-squares step: sum_l f_l . d^2 p_l / dtheta^2.

A cost through link positions p_l has the Hessian J^T W J + sum_l f_l . d^2 p_l / dtheta^2, f_l the weighted
residuals gathered on link l (``LinkResidual.forces``). Where the robot cannot match its targets the
residuals stay large at the minimum and the second part is what Gauss-Newton misses (its convergence is
then linear, at the rate of the residual over the lever arm). For a revolute joint i equal to or above
joint j on the path to link l, d^2 p_l / dq_i dq_j = a_i x dp_l/dq_j (a_i the axis in the root frame;
zero for a prismatic i), so

    f_l . d^2 p_l / dq_i dq_j = a_i . (c_lj x f_l),    c_lj = dp_l / dq_j,

summed over the links, and q = A theta + b folds the couplings in: A^T S A. ``TreeCurvature`` reads
the axes, joint origins and tip positions from one ``KinematicTree.joint_frames`` pass, samples last; the NumPy path
(``least_squares_floats.FloatTree.curvature``) applies the same formula to one sample.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..tree.protocol import KinematicModel
from ..tree.tree import KinematicTree
from .least_squares_problem import Units

__all__ = ["TreeCurvature", "tree_curvature"]

_cache: weakref.WeakKeyDictionary[KinematicTree, dict[tuple[torch.dtype, torch.device], TreeCurvature]] = (
    weakref.WeakKeyDictionary()
)


@dataclass(frozen=True)
class TreeCurvature:
    """A ``KinematicTree``'s structure for its tips' Jacobian and curvature from its joint frames
    (``KinematicTree.joint_frames``, samples last), on the P (tip, joint) pairs where the joint moves the tip and
    the Q (joint, joint) pairs on one path, and the nonzero entries of A (the other entries are structural zeros:
    a finger's joints move only its tips). Joints are numbered as the tree's joint frames (``file_order``).

    Attributes:
        tip_frame: ``(T,)`` the joint frame each tip hangs from (n: the root); tip_offset: ``(T, 3, 1)`` its
            position there.
        axis: ``(n, 3, 1)`` each joint's axis in its frame.
        revolute: ``(n, 1, 1)`` 1 for a revolute joint, 0 for a prismatic one.
        pair_tip, pair_joint: ``(P,)`` the tip t and the moving joint j of each pair where j moves t.
        entries: ``(E,)`` the Jacobian's entries that are not structurally zero, at their places t 3 D + c D + d in
            the flat ``(T, 3, D)`` Jacobian, ascending (``entry_places``: the same as a tuple).
        first_source, first_weight: ``(E,)`` a row 3 p + c of the pairs' columns ``(P 3, N)`` and A_jd, one term of
            each entry (t, c, d): pair p = (t, j), A_jd nonzero.
        more_entry, more_source, more_weight: ``(R,)`` the other terms (a mimic joint on the same path as its leader).
        upper_row, upper_column: ``(Q,)`` revolute joint i and joint j, i equal to or above j.
        fold_pair, fold_weight: ``(M,)`` a pair (i, j), in either order, and A_id A_je for each nonzero one.
        fold_entry: ``(M,)`` its place d D + e in the flat ``(D, D)`` curvature.
        dof: D.
    """

    tip_frame: Tensor
    tip_offset: Tensor
    axis: Tensor
    revolute: Tensor
    pair_tip: Tensor
    pair_joint: Tensor
    entries: Tensor
    entry_places: tuple[int, ...]
    first_source: Tensor
    first_weight: Tensor
    more_entry: Tensor
    more_source: Tensor
    more_weight: Tensor
    upper_row: Tensor
    upper_column: Tensor
    fold_pair: Tensor
    fold_weight: Tensor
    fold_entry: Tensor
    dof: int
    _kept_places: dict[tuple[int, ...], tuple[Tensor, list[tuple[int, int, int]]]] = field(
        default_factory=dict, compare=False, repr=False
    )

    @classmethod
    def of(cls, tree: KinematicTree, dtype: torch.dtype, device: torch.device) -> TreeCurvature:
        robot = tree.robot
        by_child = {joint.child: joint for joint in robot.joints}
        row = tree.file_order.tolist()  # full joint k -> its joint frame
        frame_names = [""] * len(row)
        for name, index in zip(tree.full_joint_names, row, strict=True):
            frame_names[index] = name
        position = {name: index for index, name in enumerate(frame_names)}
        joints = [robot.by_name[name] for name in frame_names]

        def path(link: str) -> list[int]:  # the moving joints above ``link``
            moving = []
            while link != tree.root_name:
                joint = by_child[link]
                if joint.name in position:
                    moving.append(position[joint.name])
                link = joint.parent
            return sorted(moving)

        revolute = [joint.kind != "prismatic" for joint in joints]
        with torch.no_grad():  # A through the public map q -> A q + b
            basis = torch.cat((torch.zeros(1, tree.dof), torch.eye(tree.dof))).to(tree.limits)
            full = tree.joints(basis).double()  # (1 + D, n)
        by_full = (full[1:] - full[0]).T.tolist()  # (n, D), rows in full_joint_names order
        matrix = [by_full[k] for k in sorted(range(len(row)), key=row.__getitem__)]  # rows by joint frame
        dof = tree.dof
        nonzero = [[(d, value) for d, value in enumerate(line) if value != 0.0] for line in matrix]
        pairs = [(tip, joint) for tip, name in enumerate(tree.tip_names) for joint in path(name)]
        terms: dict[int, list[tuple[int, float]]] = {}  # entry place -> (column row, A_jd)
        for p, (tip, joint) in enumerate(pairs):
            for d, value in nonzero[joint]:
                for c in range(3):
                    terms.setdefault(tip * 3 * dof + c * dof + d, []).append((3 * p + c, value))
        places = sorted(terms)
        more = [(e, source, value) for e, place in enumerate(places) for source, value in terms[place][1:]]
        uppers = [(i, j) for j, joint in enumerate(joints) for i in path(joint.child) if revolute[i]]
        orders = [(q, i, j) for q, (i, j) in enumerate(uppers)] + [
            (q, j, i) for q, (i, j) in enumerate(uppers) if i != j
        ]
        fold = [(q, a * b, d * dof + e) for q, i, j in orders for d, a in nonzero[i] for e, b in nonzero[j]]
        tips = torch.tensor([tree.link_names.index(name) for name in tree.tip_names], dtype=torch.long)

        def long(values: list[int]) -> Tensor:
            return torch.tensor(values, dtype=torch.long, device=device)

        def real(values: list[float]) -> Tensor:
            return torch.tensor(values, dtype=dtype, device=device)

        return cls(
            tree.link_frame[tips].to(device),
            tree.link_offsets[tips].to(dtype=dtype, device=device),
            torch.tensor([joint.axis for joint in joints], dtype=dtype, device=device).reshape(len(joints), 3, 1),
            real([float(kind) for kind in revolute])[:, None, None],
            long([tip for tip, _ in pairs]),
            long([joint for _, joint in pairs]),
            long(places),
            tuple(places),
            long([terms[place][0][0] for place in places]),
            real([terms[place][0][1] for place in places]),
            long([e for e, _, _ in more]),
            long([source for _, source, _ in more]),
            real([value for _, _, value in more]),
            long([i for i, _ in uppers]),
            long([j for _, j in uppers]),
            long([q for q, _, _ in fold]),
            real([value for _, value, _ in fold]),
            long([entry for _, _, entry in fold]),
            dof,
        )

    def kinematics(self, model: KinematicTree, theta: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """At joints ``(N, D)``, samples last: the tips ``(T, 3, N)``, the Jacobian's ``entries`` ``(E + 1, N)`` with
        a zero row last (what ``_block_rows`` reads for a structural zero), the derivatives dp_t / dq_j of the
        pairs ``(P, 3, N)`` and the joints' axes in the root frame ``(n, 3, N)`` (0 for a prismatic joint)."""
        rotations, positions = model.joint_frames(theta)  # (n + 1, 3, 3, N), (n + 1, 3, N)
        frame, offset = self.tip_frame, self.tip_offset
        tips = (rotations.index_select(0, frame) * offset[:, None]).sum(2) + positions.index_select(0, frame)
        joints = self.axis.shape[0]
        world = (rotations[:joints] * self.axis[:, None]).sum(2)  # (n, 3, N)
        axes = world * self.revolute
        lever = tips.index_select(0, self.pair_tip) - positions.index_select(0, self.pair_joint)
        columns = _cross(axes.index_select(0, self.pair_joint), lever)
        columns += (world - axes).index_select(0, self.pair_joint)  # a prismatic joint: its axis
        rows = columns.view(-1, theta.shape[0])  # (P 3, N)
        jacobian = rows.new_empty(self.entries.shape[0] + 1, theta.shape[0])
        jacobian[-1] = 0.0
        jacobian[:-1] = rows.index_select(0, self.first_source).mul_(self.first_weight[:, None])
        if self.more_entry.numel():
            jacobian.index_add_(0, self.more_entry, rows.index_select(0, self.more_source) * self.more_weight[:, None])
        return tips, jacobian, columns, axes

    def dense(self, jacobian: Tensor, tips: int) -> Tensor:
        """``(N, T, 3, D)`` the Jacobian from ``kinematics``' ``(E + 1, N)`` entries, samples first (what the dense
        Gauss-Newton products read)."""
        count = jacobian.shape[1]
        flat = jacobian.new_zeros(count, tips * 3 * self.dof).index_copy_(1, self.entries, jacobian[:-1].T)
        return flat.view(count, tips, 3, self.dof)

    def curvature(self, columns: Tensor, axes: Tensor, force: Tensor) -> Tensor:
        """``(D, D, N)`` sum_t force_t . d^2 p_t / dtheta^2 from ``kinematics``' ``columns`` and ``axes`` and the
        tip forces ``(T, 3, N)`` (module docstring), samples last."""
        dof, count = self.dof, axes.shape[-1]
        folded = self._folded(columns, axes, force)
        return folded.new_zeros(dof * dof, count).index_add_(0, self.fold_entry, folded).view(dof, dof, count)

    def curvature_blocks(self, columns: Tensor, axes: Tensor, force: Tensor, units: Units) -> list[Tensor]:
        """``curvature`` as the units' blocks ``(b, b, k, N)`` (it is zero between units), folded into them."""
        if units.count == 1:
            return [self.curvature(columns, axes, force)[:, :, None]]
        places, shapes = self._places(units)
        folded = self._folded(columns, axes, force)
        sizes = [math.prod(shape) for shape in shapes]
        blocks = folded.new_zeros(sum(sizes) + 1, axes.shape[-1]).index_add_(0, places, folded)
        return [block.view(*shape, -1) for block, shape in zip(blocks[:-1].split(sizes), shapes, strict=True)]

    def _folded(self, columns: Tensor, axes: Tensor, force: Tensor) -> Tensor:
        """``(M, N)`` A_id A_je a_i . (c_tj x f_t) summed over the tips, for each of ``fold_entry``'s places."""
        pair_moment = _cross(columns, force.index_select(0, self.pair_tip))  # c_tj x f_t (P, 3, N)
        moment = axes.new_zeros(axes.shape).index_add_(0, self.pair_joint, pair_moment)  # (n, 3, N)
        upper = (axes.index_select(0, self.upper_row) * moment.index_select(0, self.upper_column)).sum(1)  # (Q, N)
        return upper.index_select(0, self.fold_pair) * self.fold_weight[:, None]

    def _places(self, units: Units) -> tuple[Tensor, list[tuple[int, int, int]]]:
        """``(M,)`` the place of each fold entry (d, e) in the units' blocks ``(b, b, k)`` laid end to end, and their
        shapes (kept per units); an entry between two units (a pair of joints whose tips below no term reads: its
        value is 0) goes to one more row past the blocks."""
        key = tuple(units.joint_unit.tolist())
        if key not in self._kept_places:
            sizes = [joints.shape[0] ** 2 * joints.shape[1] for joints in units.blocks]
            table = torch.full((self.dof * self.dof,), sum(sizes), dtype=torch.long)
            offset = 0
            for joints, size in zip(units.blocks, sizes, strict=True):
                rows = joints.cpu()[:, None, :] * self.dof + joints.cpu()[None, :, :]  # (b, b, k): d D + e
                table[rows.flatten()] = offset + torch.arange(size)
                offset += size
            shapes = [(joints.shape[0], joints.shape[0], joints.shape[1]) for joints in units.blocks]
            self._kept_places[key] = (table[self.fold_entry.cpu()].to(self.fold_entry.device), shapes)
        return self._kept_places[key]


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """``(K, 3, N)`` the cross products a x b of ``(K, 3, N)`` vectors, coordinate by coordinate (each a row of N
    samples: 5x faster than ``torch.linalg.cross`` over dim 1), differentiable."""
    product = torch.empty_like(a)
    for i, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):
        product[:, i].copy_(a[:, k]).mul_(b[:, j]).neg_().addcmul_(a[:, j], b[:, k])  # as linalg.cross rounds
    return product


def tree_curvature(model: KinematicModel, theta: Tensor) -> TreeCurvature | None:
    """The ``TreeCurvature`` of ``model`` in ``theta``'s dtype and device (kept per model), or None where it
    does not apply: not a ``KinematicTree``, or a learnable coupling (A composed at every call)."""
    if not isinstance(model, KinematicTree) or model.learnable:
        return None
    kept = _cache.setdefault(model, {})
    key = (theta.dtype, theta.device)
    if key not in kept:
        kept[key] = TreeCurvature.of(model, theta.dtype, theta.device)
    return kept[key]
