"""Batched bounded Levenberg-Marquardt over a sum of residual terms read from a model's link positions.

A problem is a list of terms. Each term gives, from the positions of the model's links ``(N, L, 3)``,
their Jacobians ``(N, L, 3, D)`` and the joints theta ``(N, D)``, a ``Residual``: G groups of k
residuals r_g ``(N, G, k)``, their Jacobian ``(N, G, k, D)`` (or None: the joints themselves, r = theta -
target), a weight w_g >= 0 per group and an optional Huber threshold delta. A term's cost is

    quadratic:  sum_g w_g |r_g|^2,
    robust:     sum_g w_g h(|r_g|),  h(d) = d^2 / (2 delta) for d < delta, d - delta / 2 above
                (``torch.nn.SmoothL1Loss(beta=delta)`` of the distance),

and the problem's cost the sum over its terms: tip-position IK is one quadratic term on the tips
(``LinkResidual(tips, None, targets, weights, tolerance=...)``), retargeting robust terms on vectors
between links plus a quadratic term toward the previous solution (``JointResidual``).

Robust terms go through iteratively reweighted least squares: at every step each group's weight is
W_g = w_g h'(d_g) / d_g at its current distance d_g (2 w_g for a quadratic group), so that the gradient
g = sum_g W_g J_g^T r_g is the cost's exact gradient and H = sum_g W_g J_g^T J_g its Gauss-Newton matrix.
A step solves (H + S + mu s I) delta = -g, s the mean diagonal of H over the free joints and S the
kinematics' curvature sum_g W_g r_g . d^2 r_g / dtheta^2 (``least_squares_curvature``; with it the
step is Newton's on the kinematics, quadratic where the robot cannot match its targets and Gauss-Newton
is linear at the rate of the residual over the lever arm; on H alone where H + S + mu s I is not
positive definite, or with ``second_order=False``), and is accepted when it lowers the true (robust)
cost; mu shrinks after an accepted step, grows after a rejected one. Where the problem is ``exact`` (a sequence's
frames, ``least_squares_sequence``), H is less each robust group's part past its threshold beyond its Hessian,
sum_g W_g (J_g^T u_g)(J_g^T u_g)^T (u_g = r_g / d_g; ``_radial``, on the units' blocks too): with S, the exact
Hessian, and Newton's step where Gauss-Newton's is linear along u_g.

Units: the joints split into units that no residual group couples (``units_of``: two joints share a unit
when some group reads a link that both move; a hand's fingers without a shared wrist are units of their
own), so H and S are block diagonal and the problem is one independent problem per unit. Each unit of
each sample has its own mu, s, step acceptance (on its own cost) and stopping tests, and its block is
solved on its own (the units of one size batched together): exactly as if the units were solved one by
one. A problem of one unit is the plain loop. A block's H is summed from the products of the Jacobian entries
of each residual row that are not structurally zero (the model's ``jacobian_entries``): a unit joined by a
shared joint (svh_like's palm) moves each tip by a few of its joints only, so most products of its dense rows
would be zeros.

The loop reads a sample's evaluation and its linear algebra through the problem's ``system``, the structure of
its matrices: ``BlockDiagonal`` (the above: one block per unit) for every problem of ``solve_least_squares``;
``least_squares_sequence.Frames`` makes a sequence of frames coupled by a temporal term one sample, its units the
frames' units across all its frames, each unit's system block tridiagonal over the frames. Everything else (the
damping, the acceptance, the active set and the stopping tests below) is the one loop's.

Bounds by an active set: a joint at a bound whose descent direction -g points out of its range is held
(as is every joint of ``held``); a free joint that the step would carry past a bound is put on the bound
and held, and the others are solved again given that move (up to ``projection_passes`` times), so a step
never leaves the limits and no joint is merely clipped.

Samples are independent and batched on the first axis, with no per-sample Python (up to
``FLOAT_MAX_SAMPLES`` samples on the CPU go through the same iteration on NumPy floats instead,
``least_squares_floats``, where torch's per-op overhead would dominate, and so do the last
``FLOAT_TAIL_SAMPLES`` samples of a batch that are still iterating, from where they are). They stream through
a working set of ``chunk_size`` samples: finished ones leave it and queued ones join it when it falls to half.
The one host synchronisation per iteration is the test whether any sample is still going (on the CPU, also
whether a projection pass put a new joint on a bound). A unit stops when every group of weight > 0 of its
terms with a ``tolerance`` is within it, when a step changes its cost by at most ``cost_tolerance``
relative (lowers it, or raises it by rounding at a minimum), its projected gradient is within
``gradient_tolerance``, its step is within ``step_tolerance``, or mu reaches ``damping_max`` (a minimum to
rounding), or, with ``predicted_tolerance``, before a step whose first-order change in its cost is within it is
evaluated: converged; a sample stops when all its units have, or at ``max_iterations``: not converged.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor

from ..tree.protocol import JacobianEntries, KinematicModel
from .least_squares_curvature import TreeCurvature, tree_curvature
from .least_squares_problem import (
    JOINT_SCALE_MIN,
    PREDICTED_AFTER,
    JointResidual,
    LeastSquaresSettings,
    LeastSquaresSolution,
    LinkResidual,
    Residual,
    SelectableTerm,
    Term,
    Units,
    group_units,
    squared_norms,
    tip_units,
    units_of,
)
from .spd import solve_spd

if TYPE_CHECKING:
    from ..tree.tree import KinematicTree
    from .least_squares_floats import FloatTree

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "FLOAT_MAX_SAMPLES",
    "FLOAT_TAIL_SAMPLES",
    "JointResidual",
    "LeastSquaresSettings",
    "LeastSquaresSolution",
    "LinkResidual",
    "Residual",
    "SelectableTerm",
    "Term",
    "Units",
    "exact_derivatives",
    "links_and_jacobian",
    "problem_cost",
    "solve_least_squares",
    "units_of",
]


COMPACT_MIN_SAMPLES = 64
"""A working set of at least this many samples drops its finished ones when they are a quarter of it."""
FLOAT_MAX_SAMPLES = 16
"""Up to this many samples on the CPU, a ``KinematicTree`` with fixed coupling is solved on NumPy floats
(``least_squares_floats``), one after the other: the same iteration without per-op torch overhead. A batch of at
most ``FLOAT_TAIL_SAMPLES`` would go on on floats after its first torch evaluation anyway, paying only torch's set-up
and that evaluation; beyond, the crossover depends on the hand (solve_dls of N random reachable targets, one thread,
best of 5, this constant set to N against 0: one batched call costs 1.3-1.8x the floats at N = 8 to 16 on
coupled_hand, inspire_like, hand16 and shadow_like, 0.9-1.1x at N = 20, 0.64-0.75x at N = 32 but on shadow_like,
whose one unit of 20 joints makes each batched step dear: 1.4x at 24, 1.1x at 32)."""
FLOAT_TAIL_SAMPLES = 16
"""When the batched loop on the CPU is down to this many samples still iterating (and none queued), they go on
on NumPy floats from where they are (their joints, damping and iterations so far): a torch step of a few samples
is all per-op overhead, about six float steps of one sample, and on floats each sample stops on its own where
the batch steps until its slowest (solve_dls at N = 1000 on the hands with a long tail: 16 measured best of 4,
8, 16 and 32)."""
DEFAULT_CHUNK_SIZE = {"cpu": 1 << 13, "cuda": 1 << 20}
"""Samples iterated at a time where ``LeastSquaresSettings.chunk_size`` is None, by device type."""


def links_and_jacobian(model: KinematicModel, theta: Tensor, jacobian: bool = True) -> tuple[Tensor, Tensor | None]:
    """The model's tip (link) positions ``(N, L, 3)`` and, with ``jacobian``, their Jacobian ``(N, L, 3, D)``,
    from one pass where the model has ``tips_and_entries`` (``protocol.JacobianEntries``)."""
    if not jacobian:
        return model(theta), None
    if hasattr(model, "tips_and_entries"):
        one_pass = cast(JacobianEntries, model)
        tips, entries = one_pass.tips_and_entries(theta)
        count, dof = theta.shape
        dense = entries.new_zeros(count, tips.shape[1] * tips.shape[2] * dof)
        dense.index_copy_(1, one_pass.jacobian_entries, entries)
        return tips, dense.view(count, tips.shape[1], tips.shape[2], dof)
    return model(theta), model.jacobian(theta)


def _differences(model: KinematicModel, theta: Tensor, units: Units, tip_unit: Tensor) -> tuple[Tensor, Tensor]:
    """The links ``(N, L, d)`` and their Jacobian ``(N, L, d, D)`` by forward differences of ``model(q)``,
    h = sqrt(eps) (1 + abs(q)), grouped (Curtis, Powell and Reid 1974): one evaluation moves joint i of every
    unit and gives the column of each, so units of at most b joints cost b evaluations beyond the links."""
    links = model(theta)
    dof = theta.shape[1]
    step = (theta + torch.finfo(theta.dtype).eps ** 0.5 * (1.0 + theta.abs())) - theta  # exactly representable
    jacobian = links.new_zeros(*links.shape, dof)
    own = tip_unit[:, None] == units.joint_unit[None, :]  # (L, D): joint j moves link l
    for color in range(max((block.shape[0] for block in units.blocks), default=0)):
        joints = torch.cat([block[color] for block in units.blocks if block.shape[0] > color])
        moved = theta.index_add(1, joints, step.index_select(1, joints))
        change = model(moved) - links  # (N, L, d)
        columns = change[..., None] / step.index_select(1, joints)[:, None, None, :]  # (N, L, d, j)
        mask = own.index_select(1, joints)[None, :, None, :]
        jacobian.index_add_(3, joints, torch.where(mask, columns, 0.0))
    return links, jacobian


def problem_cost(terms: Sequence[Term], links: Tensor, theta: Tensor) -> Tensor:
    """``(N,)`` the sum of the terms' costs at link positions ``(N, L, 3)`` and joints ``(N, D)``
    (differentiable: what the implicit gradient differentiates twice)."""
    return cast(Tensor, sum(term.residual(links, None, theta).cost() for term in terms))


def _solve_block(
    matrix: Tensor,
    gradient: Tensor,
    moved: Tensor | None,
    free: Tensor,
    shift: Tensor,
    test: bool = False,
    systems: int | None = None,
) -> tuple[Tensor, Tensor | None]:
    """The free joints' step ``(b, k, N)`` of a block of k units: ``matrix`` ``(b, b, k, N)`` restricted to the
    ``free`` joints plus the damping ``shift`` (1 on the held joints) against the gradient ``(b, k, N)`` given the
    held joints' ``moved`` (or None); 0 where the system is not positive definite, to rounding, and with ``test``
    ``(k, N)`` whether each was (``solve_spd`` gives 0 for a system that is not; a zero right-hand side counts as
    one), else None; ``systems``: see ``solve_spd``."""
    if moved is not None:
        gradient = gradient + (matrix * moved[None]).sum(1)
    if matrix.device.type != "cpu" or not bool((free != 0).all()):  # the held joints' rows and columns out
        system = matrix * (free[:, None] * free[None, :])
    else:
        system = matrix.clone()
    system.diagonal(dim1=0, dim2=1).add_(shift.permute(1, 2, 0))
    rhs = -gradient * free
    if system.shape[0] == 1:  # one joint: a division (0 where the system is not positive)
        solution = torch.where(system[0] > 0.0, rhs / system[0], 0.0)
    else:
        solution = solve_spd(system, rhs, systems)
    return solution, (solution != 0).any(0) | (rhs == 0).all(0) if test else None


class BlockDiagonal:
    """The structure of a sample's system in the loop (``_run``, ``_step``): block diagonal over its units, one
    ``(b, b)`` block per unit of b joints (the blocks of k units of one size ``(b, b, k, N)``, samples last). The
    loop reads a sample only through it: its evaluation, the selection of its terms, the diagonal of its blocks
    and their damped solve; another structure (a sequence's frames, ``least_squares_sequence``) plugs in its own.
    ``compact_min``: a working set of at least this many samples drops its finished ones when they are a quarter of
    it."""

    compact_min = COMPACT_MIN_SAMPLES

    def evaluate(self, problem: _Problem, terms: Sequence[Term], theta: Tensor, shared: bool = False) -> _Evaluation:
        """The ``_Evaluation`` at joints ``(N, D)`` (``_evaluate``)."""
        return _evaluate(problem, terms, theta, shared)

    def select(self, terms: Sequence[Term], index: Tensor) -> list[Term]:
        """The terms of the samples ``index``."""
        return [cast(SelectableTerm, term).select(index) for term in terms]

    def diagonal(self, block: Tensor) -> Tensor:
        """``(b, k, N)`` the diagonal of a block ``(b, b, k, N)``."""
        return block.diagonal(dim1=0, dim2=1).permute(2, 0, 1)

    solve = staticmethod(_solve_block)
    """A block's damped step (``_solve_block``)."""


BLOCK_DIAGONAL = BlockDiagonal()
"""The structure of every ``solve_least_squares`` problem."""


@dataclass
class _Problem:
    """What the loop reads at every evaluation: the model, its curvature geometry (or None), the units, the
    tips' units (None for one unit), each term's groups' units, and ``differences``; ``judged_units``: the unit
    of each group of the terms with a tolerance, in order (``_measure``'s squares); ``block_rows``: each
    block's Jacobian entries that are not structurally zero (``_block_rows``, None for one unit), read from the
    model's Jacobian entries where ``entries`` (else from the dense Jacobian), with a zero row appended where
    ``zero_row``; ``floats``: the model's ``FloatTree`` where the float path can finish the last few samples
    (else None); ``judged``: the units with a tolerance group (``_judged``); ``exact``: H less the part of the
    Huber groups past their threshold beyond their Hessian (``_radial_parts``: the exact Hessian, with the
    curvature; the dense Jacobian, ``block_rows`` None and not ``entries``); ``system``: how a sample is evaluated
    and its system solved (``BlockDiagonal``: a sample's units, one block each; a sequence's frames:
    ``least_squares_sequence``)."""

    model: KinematicModel
    geometry: TreeCurvature | None
    units: Units
    tip_unit: Tensor | None
    group_units: list[Tensor | None]
    differences: bool
    judged_units: Tensor
    block_rows: list[_BlockRows] | None
    entries: bool = False
    zero_row: bool = True
    floats: FloatTree | None = None
    judged: Tensor | None = None
    exact: bool = False
    system: BlockDiagonal = BLOCK_DIAGONAL


@dataclass(frozen=True)
class _BlockRows:
    """The weighted Jacobian entries of a block of k units of b joints that are not structurally zero, samples
    last: ``task`` and ``origin`` ``(M,)`` long, the rows of the link Jacobian (flat over (link, coordinate,
    joint), or the model's entries) whose difference is the entry (``origin`` None: no term has an origin);
    ``row`` ``(M,)`` long, the residual row it belongs to; ``joint`` ``(M,)`` long, its joint; and the products
    of two entries of one residual row that make up the upper triangle of J^T W J (J^T W J is symmetric, and
    a b = b a in floating point, so the lower triangle is the same sums): ``left``, ``right`` ``(P,)`` long into the
    M entries and ``pair`` ``(P,)`` long, the place of their product among the upper triangle's U entries i <= j of
    the k units (in the order of the rows, so that each entry of the block sums its rows in order); ``mirror``
    ``(b b k,)`` long, the place in those U entries of each entry of the block ``(b, b, k)`` flat. ``dense``: r > 0
    where no entry of the block is a structural zero (every unit has r rows; the entries are ``(r, k, b)`` in order
    and the products the rows' outer products, one broadcast op, with no pairs listed), else 0. For the robust
    groups' exact part (``_Problem.exact``): ``spot`` ``(M,)`` long, each entry's place g b + i among the G b of
    J_g^T u_g (its row's group g of the G in all, its joint's place i in the unit), and ``unit_spots`` ``(k h b,)``
    long, the places of the h groups at most of each unit (G b, a zero, past a unit's own)."""

    task: Tensor
    origin: Tensor | None
    row: Tensor
    joint: Tensor
    left: Tensor
    right: Tensor
    pair: Tensor
    mirror: Tensor
    spot: Tensor
    unit_spots: Tensor
    groups: int
    dense: int = 0


def _block_rows(
    terms: Sequence[Term],
    groups: Sequence[Tensor | None],
    units: Units,
    dof: int,
    links: int,
    entries: list[int] | None,
    nonzero: set[int] | None = None,
) -> tuple[list[_BlockRows], bool]:
    """Each of ``units``' blocks' entries (``_BlockRows``) over the residual rows of the ``LinkResidual`` terms in
    order, into the flat Jacobian of ``links`` links (``(links 3 D,)``, or the model's ``entries`` at those flat
    indices), where index Z, the last, is a zero row; ``nonzero``: the flat indices that are not structurally
    zero where known (a flat index outside them, or outside ``entries``, is skipped); and whether some kept entry
    reads Z (one side of a difference that is a structural zero, or a term without an origin beside one with).
    Kept per structure (``_kept``): the terms' kinds, links and layout, the groups' and the joints' units, the
    device and the Jacobian's layout (what they read, not the targets or weights)."""
    shape = tuple(
        (type(term).__name__, tuple(term.task.tolist()), None if term.origin is None else tuple(term.origin.tolist()),
         term.per_coordinate) if isinstance(term, LinkResidual) else type(term).__name__
        for term in terms
    )  # fmt: skip
    key = (
        shape,
        tuple(None if unit is None else tuple(unit.tolist()) for unit in groups),
        tuple(units.joint_unit.tolist()),
        units.joint_unit.device,
        dof,
        links,
        None if entries is None else tuple(entries),
        None if nonzero is None else tuple(sorted(nonzero)),
    )
    if key in _kept:
        return _kept[key]
    if len(_kept) >= _BLOCK_ROWS_KEPT:
        del _kept[next(iter(_kept))]  # the oldest
    zero = links * 3 * dof if entries is None else len(entries)
    lookup = None if entries is None else {flat: index for index, flat in enumerate(entries)}
    known = nonzero if lookup is None else set(lookup)
    origins = any(isinstance(term, LinkResidual) and term.origin is not None for term in terms)
    row_unit: list[int] = []
    row_task: list[int] = []  # the flat row (link, coordinate) of each residual row
    row_origin: list[int] = []  # -1: none
    row_group: list[int] = []  # the residual group of each row, numbered over the terms
    for term, unit in zip(terms, groups, strict=True):
        if isinstance(term, LinkResidual) and unit is not None:
            row_unit += unit.repeat_interleave(1 if term.per_coordinate else 3).tolist()
            first, rows_of = len(row_group), 3 * term.task.numel()
            row_group += [first + (r if term.per_coordinate else r // 3) for r in range(rows_of)]
            sources = term.origin.tolist() if term.origin is not None else [-1] * term.task.numel()
            for task, source in zip(term.task.tolist(), sources, strict=True):
                row_task += [3 * task + c for c in range(3)]
                row_origin += [3 * source + c if source >= 0 else -1 for c in range(3)]

    def flat(link_row: int, joint: int) -> int:
        if link_row < 0:
            return zero
        index = link_row * dof + joint
        if known is not None and index not in known:
            return zero
        return index if lookup is None else lookup[index]

    blocks, reads_zero = [], False
    for joints, block_units in zip(units.blocks, units.block_units, strict=True):
        size, width = joints.shape
        at = joints.T.tolist()  # (k, b)
        rows = [[row for row, owner in enumerate(row_unit) if owner == unit] for unit in block_units.tolist()]
        depth = max(0, *(len(own) for own in rows))
        task, origin, row, joint, left, right, pair, spot = [], [], [], [], [], [], [], []
        upper = [[0] * size for _ in range(size)]  # the place of (i, j) and (j, i), i <= j, in the upper triangle
        triangle = [(i, j) for i in range(size) for j in range(i, size)]
        for index, (i, j) in enumerate(triangle):
            upper[i][j] = upper[j][i] = index
        mirror = [upper[i][j] * width + place for i in range(size) for j in range(size) for place in range(width)]
        for slot in range(depth):  # row ``slot`` of each unit, so that each entry of the block sums its rows in order
            for place, own in enumerate(rows):
                if slot >= len(own):
                    continue
                kept = []  # (entry, joint's place in the unit) of this row
                for position, column in enumerate(at[place]):
                    source = flat(row_task[own[slot]], column)
                    other = flat(row_origin[own[slot]], column) if origins else zero
                    if source == zero and other == zero:
                        continue  # a structural zero
                    reads_zero |= origins and (source == zero or other == zero)
                    kept.append((len(task), position))
                    task.append(source)
                    origin.append(other)
                    row.append(own[slot])
                    joint.append(column)
                    spot.append(row_group[own[slot]] * size + position)
                for first, first_position in kept:
                    for second, second_position in kept:
                        if first_position <= second_position:
                            left.append(first)
                            right.append(second)
                            pair.append(upper[first_position][second_position] * width + place)
        dense = len(task) == depth * size * width  # no structural zero: the entries are (r, k, b) in order
        if dense:
            left, right, pair = [], [], []

        def long(values: list[int], device: torch.device = joints.device) -> Tensor:
            return torch.tensor(values, dtype=torch.long, device=device)

        kept_origin = long(origin) if origins else None
        pairs = (long(left), long(right), long(pair), long(mirror))
        group_count = len(row_group)  # an upper bound of the groups' numbers
        unit_groups = [sorted({row_group[r] for r in own}) for own in rows]
        most = max(1, *(len(own) for own in unit_groups))
        unit_spots = [
            own[g] * size + i if g < len(own) else group_count * size
            for own in unit_groups
            for g in range(most)
            for i in range(size)
        ]
        entries_of = (long(task), kept_origin, long(row), long(joint), *pairs, long(spot), long(unit_spots))
        blocks.append(_BlockRows(*entries_of, group_count, depth if dense else 0))
    _kept[key] = blocks, reads_zero
    return blocks, reads_zero


_BLOCK_ROWS_KEPT = 64
"""``_block_rows`` of this many problem structures are kept (a few targets' solve would build them at every call)."""
_kept: dict[tuple[Any, ...], tuple[list[_BlockRows], bool]] = {}


@dataclass
class _Evaluation:
    """At joints ``(N, D)``: each unit's cost ``(N, C)``, the gradient g ``(N, D)``, the Gauss-Newton matrix H and
    the curvature S (or None) as blocks, one ``(b, b, k, N)`` per block of ``Units`` (samples last; one unit:
    one ``(D, D, 1, N)`` block), whether each unit's tolerance groups are all met ``(N, C)`` and those groups'
    squared distances ``(N, G)`` (0 where their weight is)."""

    cost: Tensor
    gradient: Tensor
    normal: list[Tensor]
    curvature: list[Tensor] | None
    met: Tensor
    squares: Tensor


def _measure(
    terms: Sequence[Term],
    links: Tensor,
    jacobian: Tensor,
    theta: Tensor,
    forces: bool = False,
    units: Units | None = None,
    groups: Sequence[Tensor | None] | None = None,
    block_rows: list[_BlockRows] | None = None,
    judged: Tensor | None = None,
    exact: bool = False,
) -> tuple[Tensor, Tensor, Tensor | list[Tensor], Tensor | None, Tensor, Tensor]:
    """The cost, the gradient g ``(N, D)``, the Gauss-Newton matrix H ``(N, D, D)``, with ``forces`` the weighted
    residuals gathered on the links ``(N, L, 3)`` (``LinkResidual.forces``; else None), whether each unit's
    groups in terms with a tolerance are all met, and those groups' squared distances ``(N, G)`` (0 where their
    weight is). Without ``units`` (one unit) the cost is ``(N,)`` and the
    test ``(N, 1)``; with them (and ``groups``, each term's groups' units) both are per unit ``(N, C)``. With
    ``block_rows`` (``_block_rows``) ``jacobian`` is the flat link Jacobian samples last ``(S, N)`` that they
    index and H comes as the units' blocks ``(b, b, k, N)``; else ``jacobian`` is ``(N, L, 3, D)`` and H dense
    ``(N, D, D)``; ``judged``: ``(C + 1,)`` bool, the units with a group in a term with a tolerance (``_judged``;
    None: computed here); ``exact``: less each robust term's ``_radial`` part (on blocks, unit by unit)."""
    count, dof = theta.shape
    single = units is None or units.count == 1
    width = 1 if units is None else units.count
    by_blocks = block_rows is not None and units is not None
    cost = theta.new_zeros(count) if single else theta.new_zeros(count, width + 1)  # column C: no joint moves
    unmet = torch.zeros(count, width + 1, dtype=torch.int32, device=theta.device)  # groups not met
    judged = _judged(terms, groups, width, theta.device) if judged is None else judged
    gradient = theta.new_zeros(count, dof)
    normal: Tensor | None = None  # dense, summed in place (0 + x is x: as from zeros)
    diagonal_sum = None  # the joints' own terms (blocks)
    roots, weighted_rows, radial_rows = [], [], []  # the blocks' residual rows, samples last
    force = links.new_zeros(links.shape) if forces else None
    squares = []
    for index, term in enumerate(terms):
        residual = term.residual(links, None if by_blocks else jacobian, theta)
        group_unit = None if groups is None else groups[index]
        norms = squared_norms(residual.values)  # (N, G)
        if group_unit is None:
            cost = cost + residual.group_cost(norms).sum(-1)
        else:
            cost.index_add_(1, group_unit, residual.group_cost(norms))
        tolerance = getattr(term, "tolerance", None)
        if tolerance is not None:
            square = torch.where(residual.weight > 0, norms, 0.0)  # (N, G)
            squares.append(square)
            off = ~(square.sqrt() <= tolerance)
            if group_unit is None:
                unmet[:, 0] += off.sum(-1, dtype=torch.int32)
            else:
                unmet.index_add_(1, group_unit, off.to(torch.int32))
        weight = residual.reweighted(norms)  # (N, G)
        if not isinstance(term, LinkResidual) if by_blocks else residual.jacobian is None:  # the joints themselves
            values, diagonal = residual.values.reshape(count, dof), weight.reshape(count, dof)
            gradient = gradient + diagonal * values
            if by_blocks:
                diagonal_sum = diagonal if diagonal_sum is None else diagonal_sum + diagonal
            else:
                normal = theta.new_zeros(count, dof, dof) if normal is None else normal
                normal.diagonal(dim1=1, dim2=2).add_(diagonal)
            continue
        root = weight.sqrt()[..., None]  # (N, G, 1)
        weighted = (residual.values * root).reshape(count, -1, 1)  # W^1/2 r
        if by_blocks:
            roots.append(root.expand(residual.values.shape).permute(1, 2, 0).reshape(-1, count))
            weighted_rows.append(weighted[..., 0].T)
            if exact:  # r_g / d_g of the robust groups past their threshold, else 0: J_g^T u_g from W^1/2 J
                robust = cast(LinkResidual, term).huber
                linear = norms > robust * robust if robust is not None else torch.zeros_like(norms, dtype=torch.bool)
                inverse = torch.where(linear, torch.where(linear, norms, 1.0).rsqrt(), 0.0)  # 1 / d_g (N, G)
                radial_rows.append((residual.values * inverse[..., None]).permute(1, 2, 0).reshape(-1, count))
        else:
            # not by blocks: the dense normal, and a term with a Jacobian
            rows = (cast(Tensor, residual.jacobian) * root[..., None]).reshape(count, -1, dof)  # W^1/2 J (N, G k, D)
            gradient = gradient + (rows.mT @ weighted)[..., 0]
            product = rows.mT @ rows
            normal = product if normal is None else normal.add_(product)
            if exact and isinstance(term, LinkResidual) and term.huber is not None:
                normal.sub_(_radial(term.huber, residual))
        if force is not None:  # second order: known terms, and only a LinkResidual comes here
            force = force + cast(LinkResidual, term).forces(residual.values * weight[..., None], links.shape[1])
    met = ((unmet == 0) & judged)[:, :width]
    if not single:
        cost = cost[:, :width]
    elif units is not None:
        cost = cost[:, None]
    squared = _joined(squares, -1) if squares else theta.new_zeros(count, 0)
    if not by_blocks:
        normal = theta.new_zeros(count, dof, dof) if normal is None else normal
        return cost, gradient, normal, force, met, squared
    assert block_rows is not None and units is not None
    root_rows = _joined(roots, 0) if roots else theta.new_zeros(0, count)  # (R, N), samples last
    residual_rows = _joined(weighted_rows, 0) if weighted_rows else root_rows
    own_gradient = theta.new_zeros(dof, count) if diagonal_sum is None else gradient.T.contiguous()  # (D, N)
    radial_row = _joined(radial_rows, 0) if radial_rows else None  # (R, N)
    blocks = []
    for block_row, joints in zip(block_rows, units.blocks, strict=True):
        size, width = joints.shape
        part = jacobian.index_select(0, block_row.task)  # the entries (M, N)
        if block_row.origin is not None:
            part = part - jacobian.index_select(0, block_row.origin)
        part = part * root_rows.index_select(0, block_row.row)  # W^1/2 J
        own_gradient.index_add_(0, block_row.joint, part * residual_rows.index_select(0, block_row.row))
        if block_row.dense:  # the rows' outer products, summed row after row into one block (b, b, k, N)
            entry_rows = part.view(block_row.dense, width, size, count).transpose(1, 2).unbind(0)  # r of (b, k, N)
            first = entry_rows[0]
            block = torch.mul(first[:, None], first[None], out=part.new_empty(size, size, width, count))
            product = torch.empty_like(block) if len(entry_rows) > 1 else block
            for row in entry_rows[1:]:  # in row order, without the (r, b, b, k, N) products of one broadcast op
                block += torch.mul(row[:, None], row[None], out=product)
        else:
            products = part.index_select(0, block_row.left) * part.index_select(0, block_row.right)
            upper = part.new_zeros(size * (size + 1) // 2 * width, count).index_add_(0, block_row.pair, products)
            block = upper.index_select(0, block_row.mirror).view(size, size, width, count)  # (b, b, k, N)
        if diagonal_sum is not None:
            block.diagonal(dim1=0, dim2=1).add_(diagonal_sum[:, joints].permute(2, 0, 1))
        if radial_row is not None:  # less sum_g W_g (J_g^T u_g)(J_g^T u_g)^T (``_radial``), unit by unit
            moment = part * radial_row.index_select(0, block_row.row)  # W_g^1/2 J^T u_g's terms (M, N)
            spread = part.new_zeros(block_row.groups * size + 1, count).index_add_(0, block_row.spot, moment)
            own_moments = spread.index_select(0, block_row.unit_spots).view(width, -1, size, count)  # (k, h, b, N)
            block = block - torch.einsum("kgin,kgjn->ijkn", own_moments, own_moments)
        blocks.append(block)
    return cost, own_gradient.T, blocks, force, met, squared


def _joined(parts: list[Tensor], dim: int) -> Tensor:
    """``torch.cat(parts, dim)``, without a copy of a single part."""
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim)


def exact_derivatives(
    geometry: TreeCurvature, model: KinematicTree, terms: Sequence[Term], theta: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """The cost ``(N,)``, its gradient ``(N, D)`` and its exact Hessian ``(N, D, D)`` at joints ``(N, D)`` of a sum
    of ``LinkResidual`` and ``JointResidual`` terms on ``model``'s tips, without autograd: ``_measure``'s
    Gauss-Newton matrix H plus the kinematics' curvature S (``geometry``), less the rest of a robust term's
    Hessian: a group past its Huber threshold (d_g > delta) has the Hessian W_g (I - u_g u_g^T) in its residual
    (u_g = r_g / d_g), not the W_g I of its Gauss-Newton model, so H + S - sum W_g (J_g^T u_g)(J_g^T u_g)^T."""
    tips, entries, columns, axes = geometry.kinematics(model, theta)
    links, jacobian = tips.permute(2, 0, 1), geometry.dense(entries, tips.shape[0])
    cost, gradient, normal, force, _, _ = _measure(terms, links, jacobian, theta, True)
    curvature = geometry.curvature(columns, axes, cast(Tensor, force).permute(1, 2, 0))
    hessian = cast(Tensor, normal) + curvature.permute(2, 0, 1)
    for radial in _radial_parts(terms, links, jacobian, theta):
        hessian = hessian - radial
    return cost, gradient, hessian


def _radial_parts(terms: Sequence[Term], links: Tensor, jacobian: Tensor, theta: Tensor) -> Iterator[Tensor]:
    """Each robust term's ``(N, D, D)`` sum_g W_g (J_g^T u_g)(J_g^T u_g)^T over its groups past the Huber threshold
    (u_g = r_g / d_g; at links ``(N, L, 3)``, their dense Jacobian ``(N, L, 3, D)`` and joints ``(N, D)``): what the
    Gauss-Newton matrix W_g J_g^T J_g of such a group has beyond its Hessian in the residual, W_g J_g^T (I - u_g
    u_g^T) J_g (``exact_derivatives``)."""
    for term in terms:
        if isinstance(term, LinkResidual) and term.huber is not None:
            yield _radial(term.huber, term.residual(links, jacobian, theta))


def _radial(huber: float, residual: Residual) -> Tensor:
    """``(N, D, D)`` ``_radial_parts``' part of one term of Huber threshold ``huber`` from its ``residual`` (with
    its Jacobian)."""
    weight, square = residual.reweighted(), squared_norms(residual.values)  # W_g, d_g^2 (N, G)
    linear = square > huber * huber  # as ``Residual.group_cost``
    scale = torch.where(linear, weight / torch.where(linear, square, 1.0), 0.0).sqrt()  # (W_g / d_g^2)^1/2
    radial = (cast(Tensor, residual.jacobian) * residual.values[..., None]).sum(2) * scale[..., None]  # (N, G, D)
    return radial.mT @ radial


def _judged(terms: Sequence[Term], groups: Sequence[Tensor | None] | None, width: int, device: torch.device) -> Tensor:
    """``(C + 1,)`` bool: the units (of ``width``, plus the column of no joint) with a group in a term with a
    ``tolerance`` (``groups``: each term's groups' units, None: one unit)."""
    judged = torch.zeros(width + 1, dtype=torch.bool, device=device)
    for index, term in enumerate(terms):
        if getattr(term, "tolerance", None) is not None:
            group_unit = None if groups is None else groups[index]
            judged[0 if group_unit is None else group_unit] = True
    return judged


def _blocks(matrix: Tensor, units: Units) -> list[Tensor]:
    """The units' blocks ``(b, b, k, N)`` of a block diagonal ``(N, D, D)`` matrix (one unit: a view)."""
    if units.count == 1:
        return [matrix.permute(1, 2, 0)[:, :, None]]
    return [matrix[:, joints[:, None, :], joints[None, :, :]].permute(1, 2, 3, 0) for joints in units.blocks]


def _evaluate(problem: _Problem, terms: Sequence[Term], theta: Tensor, shared: bool = False) -> _Evaluation:
    """The costs, gradient, Gauss-Newton matrix, curvature and tolerance test at ``theta`` (module docstring);
    ``shared``: every sample has the first one's joints (a common start), whose links and Jacobian are computed
    once (without curvature or differences)."""
    units, geometry = problem.units, problem.geometry
    count = theta.shape[0]
    if shared and geometry is None and not problem.differences:
        theta = theta[:1]
    else:
        shared = False
    if geometry is not None:
        tree = cast("KinematicTree", problem.model)  # a geometry is a KinematicTree's (``tree_curvature``)
        tips, jacobian, columns, axes = geometry.kinematics(tree, theta)  # samples last
        links = tips.permute(2, 0, 1)
        if problem.block_rows is None:
            jacobian = geometry.dense(jacobian, tips.shape[0])
    elif problem.differences:
        assert problem.tip_unit is not None
        links, jacobian = _differences(problem.model, theta, units, problem.tip_unit)
    elif problem.entries:
        links, entries = cast(JacobianEntries, problem.model).tips_and_entries(theta)  # ``entries``: it has them
        jacobian = entries.T  # (E, N): a view of samples-last storage
    else:
        links, dense = links_and_jacobian(problem.model, theta)
        jacobian = cast(Tensor, dense)  # asked for: not None
    if shared:  # the one sample's links and Jacobian for all (a view: no copy)
        links = links.expand(count, *links.shape[1:])
        jacobian = jacobian.expand(-1, count) if problem.entries else jacobian.expand(count, *jacobian.shape[1:])
        theta = theta.expand(count, -1)
    if problem.block_rows is not None and geometry is None:
        if not problem.entries:
            jacobian = jacobian.reshape(theta.shape[0], -1).T  # (L 3 D, N)
        if problem.zero_row:
            jacobian = torch.cat((jacobian, jacobian.new_zeros(1, theta.shape[0])))
    cost, gradient, normal, force, met, squares = _measure(
        terms,
        links,
        jacobian,
        theta,
        geometry is not None,
        units,
        problem.group_units,
        problem.block_rows,
        problem.judged,
        problem.exact,
    )
    blocks = _blocks(normal, units) if isinstance(normal, Tensor) else normal
    curvature = None
    if geometry is not None:
        curvature = geometry.curvature_blocks(columns, axes, cast(Tensor, force).permute(1, 2, 0), units)
    return _Evaluation(cost, gradient, blocks, curvature, met, squares)


def _step(
    normal: list[Tensor],
    curvature: list[Tensor] | None,
    gradient: Tensor,
    theta: Tensor,
    lower: Tensor,
    upper: Tensor,
    damping: Tensor,
    held: Tensor,
    passes: int,
    units: Units,
    joint_scale: bool = False,
    system: BlockDiagonal = BLOCK_DIAGONAL,
) -> tuple[Tensor, Tensor]:
    """The projected damped step's candidate joints ``(N, D)`` and the joints it holds ``(N, D)`` (module
    docstring), unit by unit on the blocks of H (and S) ``(b, b, k, N)`` with each unit's damping ``(N, C)``
    (``joint_scale``: on each joint's own diagonal, ``LeastSquaresSettings.damping_scale="joint"``): each pass
    puts the free joints that the solved step carries past a bound on that bound. A unit steps on H + S where
    that damped block is positive definite, on H elsewhere; ``system``: the blocks' structure (``BlockDiagonal``).
    (Worked samples last, as the blocks.)"""
    eps = torch.finfo(theta.dtype).eps
    count = theta.shape[0]
    theta, gradient, held = theta.T.contiguous(), gradient.T.contiguous(), held.T.contiguous()  # (D, N)
    lower, upper, damping = lower[:, None], upper[:, None], damping.T.contiguous()

    flat_joints = [joints.reshape(-1) for joints in units.blocks]

    def own(values: Tensor, block: int) -> Tensor:  # (b, k, N) of ``values`` (D, N)
        return values.index_select(0, flat_joints[block]).view(*units.blocks[block].shape, count)

    fixed = torch.zeros_like(theta)  # the step of the held joints: 0, or onto the bound they would cross
    models = normal if curvature is None else [h + c for h, c in zip(normal, curvature, strict=True)]
    solved = torch.empty_like(theta)
    # what no pass changes, per block: the diagonal of H (b, k, N), the gradient (b, k, N) and mu (k, N)
    diagonals = [system.diagonal(hessian) for hessian in normal]
    gradients = [own(gradient, block) for block in range(len(units.blocks))]
    dampings = [damping.index_select(0, block_units) for block_units in units.block_units]
    again = None  # the samples solved again in a later pass on the CPU: those with a joint newly on a bound
    for index in range(passes):
        free = (~held).to(theta.dtype)
        for block in range(len(units.blocks)):
            hessian, model, diagonal, mu = normal[block], models[block], diagonals[block], dampings[block]
            own_free = own(free, block)  # (b, k, N)
            scale = (diagonal * own_free).sum(0) / own_free.sum(0).clamp_min(1.0)  # s (k, N)
            if joint_scale:  # each joint's own diagonal, at least a fraction of the mean; no absolute term
                shift = mu * (torch.maximum(diagonal, JOINT_SCALE_MIN * scale) + eps * scale + eps)
            else:
                shift = mu * scale + eps
            shift = shift * own_free + (1.0 - own_free)
            own_gradient = gradients[block]
            moved = own(fixed, block) if index else None  # nothing moved in the first pass
            test = curvature is not None
            if again is not None and moved is not None:  # the others' systems and steps are the last pass's
                chosen = (_samples(value, again) for value in (model, own_gradient, moved, own_free, shift))
                matrix_part, gradient_part, moved_part, free_part, shift_part = chosen
                parts = (gradient_part, moved_part, free_part, shift_part)
                systems = shift[0].numel()  # solved as in the whole batch
                step, definite = system.solve(matrix_part, *parts, test, systems)
                if definite is not None and not bool(definite.all()):  # Gauss-Newton from here on
                    matrix_part = torch.where(definite, matrix_part, _samples(hessian, again))
                    model[..., again] = matrix_part  # ``model``, H + S, is this step's own
                    step = torch.where(definite, step, system.solve(matrix_part, *parts, systems=systems)[0])
                solved[flat_joints[block][:, None], again] = step.reshape(-1, again.numel())
                continue
            step, definite = system.solve(model, own_gradient, moved, own_free, shift, test)
            if definite is not None and (theta.device.type != "cpu" or not bool(definite.all())):
                if theta.device.type == "cpu":  # solved again: only the samples with a unit on H + S not definite
                    failed = (~definite).any(0).nonzero()[:, 0]
                    kept = definite.index_select(-1, failed)
                    # Gauss-Newton from here on (``model``, H + S, is this step's own)
                    model[..., failed] = torch.where(kept, _samples(model, failed), _samples(hessian, failed))
                    again_step = system.solve(  # as in the whole batch
                        _samples(model, failed),
                        _samples(own_gradient, failed),
                        None if moved is None else _samples(moved, failed),
                        _samples(own_free, failed),
                        _samples(shift, failed),
                        systems=shift[0].numel(),
                    )[0]
                    step[..., failed] = torch.where(kept, step.index_select(-1, failed), again_step)
                else:
                    model = torch.where(definite, model, hessian)  # Gauss-Newton from here on
                    models[block] = model
                    step = torch.where(definite, step, system.solve(model, own_gradient, moved, own_free, shift)[0])
            solved.index_copy_(0, flat_joints[block], step.reshape(-1, count))
        step = torch.where(held, fixed, solved)
        moved = theta + step
        crossing = ~held & ((moved < lower) | (moved > upper))
        if theta.device.type == "cpu":
            again = crossing.any(0).nonzero()[:, 0]
            if again.numel() == 0:
                break
        fixed = torch.where(crossing, torch.minimum(torch.maximum(moved, lower), upper) - theta, fixed)
        held = held | crossing
    return torch.minimum(torch.maximum(theta + step, lower), upper).T, held.T


def _samples(value: Tensor, index: Tensor) -> Tensor:
    """The samples ``index`` of ``value`` ``(..., N)`` laid out in memory as ``value`` is (samples last, or first as a
    block viewed from ``(N, D, D)``), so that the sums over its joints round as in the whole batch."""
    if value.stride(-1) == 1 or value.shape[-1] == 1:
        return value.index_select(-1, index)
    return value.movedim(-1, 0).index_select(0, index).movedim(0, -1)


def _held(theta: Tensor, gradient: Tensor, lower: Tensor, upper: Tensor, always: Tensor) -> Tensor:
    """``(n, D)`` the joints held at the end: on a bound that the gradient presses against, or held throughout."""
    return ((theta <= lower) & (gradient >= 0)) | ((theta >= upper) & (gradient <= 0)) | always


def _gained(before: Tensor, after: Tensor, tolerance: float, problem: _Problem) -> Tensor:
    """``(n, C)`` whether some group of a unit's terms with a tolerance came closer by more than ``tolerance`` of its
    own squared distance (``before``, ``after`` ``(n, G)``): progress, even where the unit's cost barely moved (a
    group of small weight beside one of large weight)."""
    closer = (before - after > tolerance * before).to(torch.int32)
    found = closer.new_zeros(closer.shape[0], problem.units.count + 1)
    return found.index_add_(1, problem.judged_units, closer)[:, : problem.units.count] > 0


@dataclass
class _Work:
    """The working set, samples first: joints ``(n, D)``, the ``_Evaluation`` there, per unit ``(n, C)`` the damping,
    whether it is still iterating and whether it stopped by a test, iterations ``(n,)``, each sample's place in
    the batch ``(n,)``, each unit's iterations ``(n, C)`` and whether its next step is tested for a predicted flat
    cost ``(n, C)`` (``PREDICTED_AFTER``)."""

    theta: Tensor
    at: _Evaluation
    damping: Tensor
    active: Tensor
    converged: Tensor
    iterations: Tensor
    columns: Tensor
    unit_iterations: Tensor
    near: Tensor

    def select(self, index: Tensor) -> _Work:
        """The samples ``index`` of the working set."""
        return _Work(*(_pick(value, index) for value in self._values()))

    def cat(self, other: _Work) -> _Work:
        """This working set and ``other`` after it."""
        return _Work(*(_join(first, second) for first, second in zip(self._values(), other._values(), strict=True)))

    def _values(self) -> list[Any]:
        return [getattr(self, field.name) for field in fields(self)]

    def take(
        self, theta: Tensor, evaluation: _Evaluation, accept: Tensor, problem: _Problem, in_place: bool = False
    ) -> None:
        """Move the units ``accept`` ``(n, C)`` to joints ``theta`` ``(n, D)`` and their ``evaluation``; ``in_place``:
        into the working set's own tensors where they are laid out as the evaluation's (no fresh buffers, whose first
        touch costs more than the copy on the CPU; the layout decides how later sums over joints round; not under a
        ``torch.func`` transform)."""
        units, at = problem.units, self.at
        joints = units.spread(accept)

        def choose(condition: Tensor, new: Tensor, old: Tensor) -> Tensor:  # else a fresh one, laid out as torch picks
            if in_place and new.stride() == old.stride():  # (a compacted block is samples last, a fresh one may not be)
                return torch.where(condition, new, old, out=old)
            return torch.where(condition, new, old)

        self.theta = choose(joints, theta, self.theta)
        taken = [accept.index_select(1, block_units).T for block_units in units.block_units]  # (k, N) per block

        def blocks(new: list[Tensor], old: list[Tensor]) -> list[Tensor]:
            return [choose(a, n, o) for a, n, o in zip(taken, new, old, strict=True)]

        self.at = _Evaluation(
            choose(accept, evaluation.cost, at.cost),
            choose(joints, evaluation.gradient, at.gradient),
            blocks(evaluation.normal, at.normal),
            None if at.curvature is None else blocks(cast(list[Tensor], evaluation.curvature), at.curvature),
            choose(accept, evaluation.met, at.met),
            choose(accept.index_select(1, problem.judged_units), evaluation.squares, at.squares),
        )


def _pick(value: Any, index: Tensor) -> Any:
    """The samples ``index`` of a working set's value (blocks samples last, an ``_Evaluation`` field by field)."""
    if isinstance(value, _Evaluation):
        return _Evaluation(*(_pick(getattr(value, field.name), index) for field in fields(value)))
    if isinstance(value, list):  # blocks, samples last
        return [block.index_select(-1, index) for block in value]
    return None if value is None else value[index]


def _join(first: Any, second: Any) -> Any:
    """Two working sets' values one after the other (as ``_pick``)."""
    if isinstance(first, _Evaluation):
        return _Evaluation(*(_join(getattr(first, f.name), getattr(second, f.name)) for f in fields(first)))
    if isinstance(first, list):  # blocks, samples last
        return [torch.cat(pair, -1) for pair in zip(first, second, strict=True)]
    return None if first is None else torch.cat((first, second))


def _start(
    problem: _Problem, terms: Sequence[Term], theta: Tensor, columns: Tensor, settings: LeastSquaresSettings
) -> _Work:
    """The working set of samples ``columns`` from joints ``theta`` ``(n, D)``."""
    shared = theta.shape[0] > 1 and bool((theta == theta[:1]).all())  # a common start (solve_dls's default)
    evaluation = problem.system.evaluate(problem, terms, theta, shared)
    count, units = theta.shape[0], problem.units.count
    flags = torch.zeros(count, units, dtype=torch.bool, device=theta.device)
    return _Work(
        theta,
        evaluation,
        _initial_damping(settings, count, units, theta),
        torch.full_like(flags, settings.max_iterations > 0),
        flags,
        torch.zeros(count, dtype=torch.int32, device=theta.device),
        columns,
        torch.zeros(count, units, dtype=torch.int32, device=theta.device),
        flags.clone(),
    )


def _initial_damping(settings: LeastSquaresSettings, count: int, units: int, theta: Tensor) -> Tensor:
    """``(count, units)`` each unit's initial mu: ``settings.unit_damping``, or ``settings.damping`` for all."""
    if settings.unit_damping is None:
        return torch.full((count, units), settings.damping, dtype=theta.dtype, device=theta.device)
    if len(settings.unit_damping) != units:
        raise ValueError(f"LeastSquaresSettings.unit_damping has {len(settings.unit_damping)} values for {units} units")
    return torch.tensor(settings.unit_damping, dtype=theta.dtype, device=theta.device).expand(count, units).clone()


def solve_least_squares(
    model: KinematicModel,
    terms: Sequence[Term],
    initial: Tensor,
    lower: Tensor,
    upper: Tensor,
    *,
    held: Tensor | None = None,
    settings: LeastSquaresSettings | None = None,
    units: Tensor | None = None,
    race: int = 1,
) -> LeastSquaresSolution:
    """Minimize the sum of ``terms`` over the joints of ``model`` inside ``lower`` <= theta <= ``upper``.

    Args:
        model: a model whose tips are the links the terms read (``model(q)`` -> ``(N, L, 3)``, ``jacobian``),
            e.g. a ``KinematicTree`` over those links (a model with ``float_tree()``, such as
            ``planar_model.PlanarTips``, gives the float path its kinematics: a ``FloatTree`` or None).
        terms: the residual terms (``LinkResidual``, ``JointResidual`` or any ``Term``).
        initial: ``(N, D)`` the starting joints (projected onto the limits).
        lower, upper: ``(D,)`` the limits (+-inf where none).
        held: ``(D,)`` bool, joints held at their initial value throughout.
        settings: ``LeastSquaresSettings``.
        units: ``(D,)`` integer labels of the units (joints that no residual group couples: the caller
            vouches for it); None: ``units_of(model, terms)``.
        race: the samples come in groups of ``race`` consecutive starts of one problem (restarts): a unit that
            meets its terms' tolerance in one of them stops in the others (which are then not converged).

    Returns:
        ``LeastSquaresSolution``, without a graph (run under ``torch.no_grad``).
    """
    settings = settings or LeastSquaresSettings()
    terms = list(terms)
    count = initial.shape[0]
    split, tip_unit, groups = problem_units(model, terms, initial.shape[1], initial.device, settings, units)
    known = all(isinstance(term, (LinkResidual, JointResidual)) for term in terms)
    floats = None
    on_floats = initial.device.type == "cpu" and known and settings.jacobian == "model"
    if on_floats and _plain(initial, lower, upper, *(value for term in terms for value in vars(term).values())):
        from .least_squares_floats import float_tree, solve_few

        floats = cast("FloatTree | None", model.float_tree()) if hasattr(model, "float_tree") else float_tree(model)
        if floats is not None and count <= FLOAT_MAX_SAMPLES:
            problems = torch.arange(count) // race if race > 1 else None  # a unit met in one start stops the rest
            return solve_few(floats, terms, initial, lower, upper, held, settings, split, groups, problems=problems)
    with torch.no_grad():
        theta = torch.minimum(torch.maximum(initial.detach(), lower), upper)
        problem = make_problem(model, terms, theta, settings, split, tip_unit, groups, floats)
        return _run(problem, terms, theta, lower, upper, held, settings, race)


def problem_units(
    model: KinematicModel,
    terms: Sequence[Term],
    dof: int,
    device: torch.device,
    settings: LeastSquaresSettings,
    units: Tensor | None = None,
) -> tuple[Units, Tensor | None, list[Tensor | None]]:
    """A problem's units (``units`` the caller's labels ``(D,)``, None: ``units_of``), its tips' units (None where
    they are not needed) and each term's groups' units (None for one unit); refuses labels of another shape and
    units over terms whose groups do not name their links."""
    if units is None:
        split = units_of(model, terms, dof, device)
    else:
        if tuple(units.shape) != (dof,):
            raise ValueError(f"units must have shape ({dof},): one label per joint, got {tuple(units.shape)}")
        split = Units.of(units.tolist(), device)
    known = all(isinstance(term, (LinkResidual, JointResidual)) for term in terms)
    if split.count > 1 and not known:
        raise ValueError("units need terms whose groups name their links (LinkResidual, JointResidual)")
    tip_unit = None if split.count == 1 and settings.jacobian == "model" else tip_units(model, split)
    groups = [None if split.count == 1 else group_units(term, split, tip_unit) for term in terms]
    return split, tip_unit, groups


def make_problem(
    model: KinematicModel,
    terms: Sequence[Term],
    theta: Tensor,
    settings: LeastSquaresSettings,
    split: Units,
    tip_unit: Tensor | None,
    groups: list[Tensor | None],
    floats: FloatTree | None = None,
) -> _Problem:
    """What the loop reads of the problem of ``terms`` on ``model`` at joints ``(N, D)`` with its units
    (``problem_units``) and ``floats`` (the float path's kinematics, or None)."""
    known = all(isinstance(term, (LinkResidual, JointResidual)) for term in terms)
    dof = theta.shape[1]
    second = settings.second_order and settings.jacobian == "model" and known
    geometry = tree_curvature(model, theta) if second else None
    judged = [
        torch.zeros(
            cast(LinkResidual, term).task.numel() * (3 if cast(LinkResidual, term).per_coordinate else 1),
            dtype=torch.long,
            device=theta.device,
        )
        if unit is None
        else unit
        for term, unit in zip(terms, groups, strict=True)
        if getattr(term, "tolerance", None) is not None
    ]
    judged_units = torch.cat(judged) if judged else torch.zeros(0, dtype=torch.long, device=theta.device)
    differences = settings.jacobian == "differences"
    entries = split.count > 1 and geometry is None and not differences and hasattr(model, "tips_and_entries")
    block_rows, zero_row = None, True
    if split.count > 1:
        assert tip_unit is not None
        structural = hasattr(model, "jacobian_entries")  # the model knows its structural zeros
        flat_entries = cast(JacobianEntries, model).jacobian_entries.tolist() if structural else None
        lookup = flat_entries if entries else None
        if geometry is not None:  # its Jacobian: the entries that are not structurally zero, a zero row last
            lookup = list(geometry.entry_places)
        nonzero = None if flat_entries is None else set(flat_entries)
        block_rows, zero_row = _block_rows(terms, groups, split, dof, tip_unit.numel(), lookup, nonzero)
    judged_mask = _judged(terms, groups, split.count, theta.device)
    return _Problem(
        model,
        geometry,
        split,
        tip_unit,
        groups,
        differences,
        judged_units,
        block_rows,
        entries,
        zero_row,
        floats,
        judged_mask,
    )


def _plain(*values: object) -> bool:
    """Whether the tensors among ``values`` hold their own data (no ``torch.func`` transform wraps them), so that
    NumPy can read them."""
    wrapped = torch._C._functorch.is_functorch_wrapped_tensor
    return not any(isinstance(value, Tensor) and wrapped(value) for value in values)


def _run(
    problem: _Problem,
    terms: list[Term],
    theta: Tensor,
    lower: Tensor,
    upper: Tensor,
    held: Tensor | None,
    settings: LeastSquaresSettings,
    race: int = 1,
) -> LeastSquaresSolution:
    """The loop over the samples of ``theta`` ``(N, D)``, streamed through the working set (module docstring);
    ``race``: see ``solve_least_squares``."""
    units = problem.units
    if settings.predicted_tolerance > 0.0 and problem.system is not BLOCK_DIAGONAL:
        raise ValueError("LeastSquaresSettings.predicted_tolerance serves solve_least_squares problems, not a sequence")
    untested = problem.judged[: units.count] if problem.judged is not None else None  # units with a tolerance group
    predicting = settings.predicted_tolerance > 0.0 and not (untested is not None and bool(untested.all()))
    raced = torch.zeros(max(1, theta.shape[0] // race), units.count, dtype=torch.int32, device=theta.device)
    count, dof = theta.shape
    device = theta.device
    always = torch.zeros(dof, dtype=torch.bool, device=device) if held is None else held
    floor = max(settings.damping_min, 10.0 * torch.finfo(theta.dtype).eps)
    selectable = all(hasattr(term, "select") for term in terms)
    chunk = settings.chunk_size or DEFAULT_CHUNK_SIZE.get(device.type, DEFAULT_CHUNK_SIZE["cpu"])
    chunk = chunk if selectable else max(count, 1)
    out_theta, out_held = torch.empty_like(theta), torch.empty_like(theta, dtype=torch.bool)
    out_cost = theta.new_empty(count)
    out_iterations = torch.zeros(count, dtype=torch.int32, device=device)
    out_converged = torch.zeros(count, units.count, dtype=torch.bool, device=device)
    out_unit_iterations = torch.zeros(count, units.count, dtype=torch.int32, device=device)
    work: _Work | None = None
    local = terms
    queued = 0
    steps = 0  # steps taken by the loop: at least those of any sample
    known = all(isinstance(term, (LinkResidual, JointResidual)) for term in terms)
    in_place = known and _plain(theta, *(value for term in terms for value in vars(term).values()))  # not transformed
    while True:
        size = 0 if work is None else work.theta.shape[0]
        if queued < count and size <= chunk // 2:
            joining = torch.arange(queued, min(count, queued + chunk - size), device=device)
            queued += joining.numel()
            whole = joining.numel() == count  # the usual case: no copy of the terms
            fresh_terms: list[Term] = terms if whole else problem.system.select(terms, joining)
            fresh = _start(problem, fresh_terms, theta if whole else theta[joining], joining, settings)
            work = fresh if work is None else work.cat(fresh)
            local = fresh_terms if work is fresh else problem.system.select(terms, work.columns)
        assert work is not None
        bound = ((work.theta <= lower) & (work.at.gradient > 0)) | ((work.theta >= upper) & (work.at.gradient < 0))
        bound = bound if held is None else always | bound
        small = units.reduce(torch.where(bound, 0.0, work.at.gradient).abs(), "max") <= settings.gradient_tolerance
        if steps >= settings.max_iterations:  # before, no sample has taken that many steps
            work.active &= (work.iterations < settings.max_iterations)[:, None]
        done = work.active & (small | work.at.met)
        work.converged |= done
        work.active ^= done  # done is within active: active & ~done
        if race > 1:  # a unit met in one start of a problem stops in its other starts
            owner = work.columns // race
            raced.index_add_(0, owner, work.at.met.to(torch.int32))
            work.active &= raced.index_select(0, owner) == 0
        going = work.active.any(-1)
        remaining = int(going.sum())
        size = work.theta.shape[0]
        refill = queued < count and remaining <= chunk // 2
        compact = selectable and 4 * (size - remaining) >= size and size >= problem.system.compact_min
        tail = selectable and problem.floats is not None and queued == count
        tail &= remaining <= FLOAT_TAIL_SAMPLES
        if remaining < size and (remaining == 0 or refill or compact or tail):
            finished = (~going).nonzero()[:, 0]
            places = work.columns[finished]
            out_theta[places], gradient = work.theta[finished], work.at.gradient[finished]
            out_held[places] = _held(out_theta[places], gradient, lower, upper, always)
            out_cost[places] = work.at.cost[finished].sum(-1)
            out_iterations[places], out_converged[places] = work.iterations[finished], work.converged[finished]
            out_unit_iterations[places] = work.unit_iterations[finished]
            keep = going.nonzero()[:, 0]
            work = work.select(keep)
            local = problem.system.select(terms, work.columns) if selectable else local
            bound = bound[keep]
            size = remaining
        if size == 0:
            if queued == count:
                break
            work = None
            continue
        if tail:  # the last few samples go on on floats from where they are (no torch overhead per op)
            from .least_squares_floats import solve_few

            state = (work.damping, work.active, work.iterations, work.near)
            tree = cast("FloatTree", problem.floats)  # ``tail`` is only where there is one
            problems = work.columns // race if race > 1 else None
            groups = problem.group_units
            rest = solve_few(tree, local, work.theta, lower, upper, held, settings, units, groups, state, problems)
            places = work.columns
            out_theta[places], out_held[places], out_cost[places] = rest.theta, rest.held, rest.cost
            out_iterations[places], out_converged[places] = rest.iterations, work.converged | rest.unit_converged
            assert rest.unit_iterations is not None  # ``solve_few`` counts each unit's steps
            out_unit_iterations[places] = work.unit_iterations + rest.unit_iterations
            break
        if refill:
            continue
        steps += 1
        candidate, _ = _step(
            work.at.normal,
            work.at.curvature,
            work.at.gradient,
            work.theta,
            lower,
            upper,
            work.damping,
            bound,
            settings.projection_passes,
            units,
            settings.damping_scale == "joint",
            problem.system,
        )
        if predicting:  # units whose step is predicted flat stop where they are, unevaluated
            slope = units.reduce(work.at.gradient * (candidate - work.theta), "sum")  # g^T d of each unit
            predicted = work.active & work.near & (slope.abs() <= settings.predicted_tolerance * work.at.cost)
            if untested is not None:  # not a unit with a tolerance group (its test, or the flat cost's)
                predicted &= ~untested
            work.converged |= predicted
            work.active ^= predicted  # predicted is within active
            candidate = torch.where(units.spread(predicted), work.theta, candidate)
            if device.type == "cpu" and not bool(work.active.any()):  # (elsewhere, no sync: evaluated, not taken)
                continue
        evaluation = problem.system.evaluate(problem, local, candidate)
        active = work.active
        accept = active & (evaluation.cost < work.at.cost)
        tiny_step = units.reduce((candidate - work.theta).abs(), "max") <= settings.step_tolerance
        flat = active & ((work.at.cost - evaluation.cost).abs() <= settings.cost_tolerance * work.at.cost)
        if device.type != "cpu" or bool(flat.any()):  # on the CPU, no unit flat (most passes): nothing to test
            flat &= ~_gained(work.at.squares, evaluation.squares, settings.cost_tolerance, problem)
        stuck = (active ^ accept) & (work.damping >= settings.damping_max)  # accept is within active
        if predicting:  # the units whose step is tested next (``PREDICTED_AFTER``)
            near = accept & (work.at.cost - evaluation.cost <= PREDICTED_AFTER * work.at.cost)
            work.near = torch.where(active, near, work.near)
        work.take(candidate, evaluation, accept, problem, in_place)
        factor = torch.where(accept, settings.damping_decrease, settings.damping_increase)
        work.damping = torch.where(active, (work.damping * factor).clamp(floor, settings.damping_max), work.damping)
        work.iterations += active.any(-1)
        work.unit_iterations += active
        stop = active & (tiny_step | flat | stuck)
        work.converged |= stop
        work.active = active ^ stop  # stop is within active
    return LeastSquaresSolution(
        out_theta,
        out_cost,
        out_iterations,
        out_converged.all(-1),
        out_held,
        units.joint_unit,
        out_converged,
        out_unit_iterations,
    )
