"""A tree's kinematics as straight-line Python on floats, generated once per tree (``FloatTree``'s evaluation).

One sample's tips and Jacobian are a few hundred multiplications, but as NumPy on arrays of a few entries
each they cost about a hundred array ops of a microsecond each. Here the tree's constants are folded into
Python source once. Each joint's frame is first turned so that its axis is z (``_along_z``): its transform
from its parent is then M Rot_z(q) with a constant M as sparse as its axis allows (the identity between
parallel joints), linear in (sin q, cos q, q, 1); a frame from the root multiplies only the entries that are
not 0 (nor +-1), a joint no other joint hangs below has no rotation from the root (its tips are o_j +
R_parent (M Rot_z(q) offset)), an axis is R_parent M z, and a Jacobian column is a_j x (p_t - o_j) over the
joints on tip t's path (a_j for a prismatic joint), mapped to the independent joints through the nonzero
entries of the coupling A (coupled joints of one axis through one cross product). A sum met again is not
computed again, and the variables are renamed to as few as are live at once (``_renamed``). CPython's cost
is about one operation per multiplication, addition or negation, and one more instruction per load of a
local past the 255th. Each compiled function takes the independent joints as a list of floats and returns
read-only arrays.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import math
import re
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar, cast

import numpy as np

__all__ = ["Compiled", "FloatCode", "JointCode", "compile_kinematics"]

Value = float | str
"""An entry of the generated code: a constant folded in, or the name of a local variable (``-name``: its
negative, which takes no line of its own)."""
_Entry = TypeVar("_Entry")
_NAME = re.compile(r"\b[vsc]\d+\b")
"""The names of the generated code's local variables as generated (``t`` the joints, ``v`` sums, ``s`` and ``c``
sines and cosines), before ``_renamed`` names them ``r``."""


@dataclass(frozen=True)
class JointCode:
    """One moving joint of a tree, its parent first (joints in depth order).

    Attributes:
        parent: the parent joint's index (-1: the root frame).
        rotation: ``(3, 3)`` R0 and translation: ``(3,)`` t0, its origin in the parent frame.
        axis: ``(3,)`` the joint's axis in its own frame; revolute: False for a prismatic joint.
        coupling: ``(D,)`` and bias: q = coupling @ theta + bias.
    """

    parent: int
    rotation: np.ndarray
    translation: np.ndarray
    axis: np.ndarray
    revolute: bool
    coupling: np.ndarray
    bias: float

    @property
    def block(self) -> np.ndarray:
        """``(3, 4, 4)`` the transform from the parent frame, rows 0-2, linear in w = (sin q, cos q, q, 1): entry
        [a, b] is block[a, b] @ w. Revolute: R0 (I + sin q K + (1 - cos q) K^2) = R0 (cos q I + sin q K + (1 - cos q)
        a a^T) (K = [a]x) with t0; prismatic: R0 with t0 + q R0 a."""
        block = np.zeros((3, 4, 4))
        if self.revolute:  # I + K^2 = a a^T: R0 (I + K^2) is zero where R0 a or a is (no rounding residue there)
            along = np.outer(self.rotation @ self.axis, self.axis)
            block[:, :3, 0], block[:, :3, 1], block[:, :3, 3] = (
                self.rotation @ np.cross(np.eye(3), self.axis),
                -along,
                along,
            )
            block[:, :3, 1] += self.rotation
        else:
            block[:, :3, 3] = self.rotation
            block[:, 3, 2] = self.rotation @ self.axis
        block[:, 3, 3] = self.translation
        return block


@dataclass(frozen=True)
class Compiled:
    """One generated function and where its values go: called on the D independent joints (a list of floats)
    it returns its outputs as read-only arrays of their shapes. The function returns every entry, the constant
    ones (a structural zero, a tip fixed to the root) among them, packed as float64 bytes (``struct``): reading
    those is a few times cheaper than converting a list of floats, and cheaper than placing the varying entries.

    Attributes:
        function: ``function(theta, sin, cos, *inputs)``, the entries in order as float64 bytes.
        template: every output entry, one after the other, the constants in place (0 for one that varies).
        positions: each varying entry's place in ``template``.
        outputs: each output's (start, end) in ``template`` and its shape.
    """

    function: Callable[..., bytes]
    template: np.ndarray
    positions: np.ndarray
    outputs: tuple[tuple[int, int, tuple[int, ...]], ...]

    def __call__(self, theta: list[float], *inputs: list[float] | float) -> list[np.ndarray]:
        try:
            values = self.function(theta, math.sin, math.cos, *inputs)
        except ValueError:  # an infinite joint: NaN below it, as on arrays (``math.sin(inf)`` raises)
            values = self.function(theta, _SIN, _COS, *inputs)
        out = np.frombuffer(values)  # read only: ``FloatTree`` hands the same arrays to a later call at these joints
        return [out[start:end] if shape is None else out[start:end].reshape(shape) for start, end, shape in self.slices]

    @functools.cached_property
    def slices(self) -> tuple[tuple[int, int, tuple[int, ...] | None], ...]:
        """``outputs`` with the shape of a flat one None (its slice is not reshaped)."""
        return tuple((start, end, shape if len(shape) > 1 else None) for start, end, shape in self.outputs)


@dataclass(frozen=True)
class FloatCode:
    """The compiled functions of one tree (``Compiled``), each of the D independent joints as a list of floats.

    Attributes:
        tips: the tips ``(T, 3)``.
        tips_and_jacobian: those and the Jacobian ``(T, 3, D)``.
        kinematics: those, the derivatives of the tips by the n moving joints ``(T, 3, n)`` (zero where a joint
            does not move a tip) and the revolute joints' axes ``(n, 3)`` in the root frame (zero for a prismatic
            one). These two are compiled at their first use (a tree of vectors that a frame problem turns down never
            uses them).
        gauss_newton: ``gauss_newton_of(False, False, False)``: a link term alone, no Huber loss, first order.
        products: the products of the Gauss-Newton function's J^T f and J^T W J (``_products``), of the form it
            takes: over the tips' Jacobians where the outputs are vectors between tips and that takes fewer
            (``through_tips``: DexPilot's pairs of fingertips, each fingertip's products formed once), else over
            the outputs' own.
    """

    tips_and_jacobian: Compiled
    parts: tuple[Sequence[JointCode], Sequence[tuple[int, np.ndarray]], int, Sequence[tuple[int, int | None]] | None]
    products: int
    through_tips: bool

    variants: dict[tuple[bool, bool, bool], Compiled] = field(default_factory=dict, compare=False, repr=False)

    @functools.cached_property
    def tips(self) -> Compiled:
        return _compiled(*self.parts[:3], "tips", self.parts[3])

    @functools.cached_property
    def kinematics(self) -> Compiled:
        return _compiled(*self.parts[:3], "all", self.parts[3])

    @property
    def gauss_newton(self) -> Compiled:
        return self.gauss_newton_of(False, False, False)

    def gauss_newton_of(self, huber: bool, joint: bool, second: bool) -> Compiled:
        """The generated Gauss-Newton function of a link term on the outputs in order (compiled at its first use,
        kept). Of the joints, the goals ``(T 3,)`` and weights w ``(T,)``, (``huber``) delta and (``joint``) a
        joint term's targets and weights ``(D,)``: the tips ``(T, 3)``, the squared distances s ``(T,)`` of the
        residuals r_t = p_t - goal_t, each row's loss ``(T,)`` (w s; ``huber``: SmoothL1's, s rate - w min(s,
        delta^2) / (2 delta) with the rate w / max(sqrt(s), delta); else the rate is 2 w), (``joint``) each
        joint's loss w_j (theta_j - target_j)^2 ``(D,)``, the gradient ``(D,)`` J^T f of the forces
        f_t = rate_t r_t (plus the joint term's 2 w_j (theta_j - target_j)) and the matrix ``(D, D)``
        J^T diag(rate) J (plus diag(2 w_j)); (``second``) also the curvature term ``(D, D)`` sum_t f_t . d^2 p_t /
        dtheta^2 (``FloatTree.curvature`` of the forces, from their moments sum_t c_tj x f_t about the columns
        c_tj = dp_t / dq_j: ``_curvature_entries``)."""
        found = self.variants.get((huber, joint, second))
        if found is None:
            kind = " ".join(name for name, on in (("huber", huber), ("joint", joint), ("second", second)) if on)
            kind = f"{kind} gauss_newton"
            found = _compiled(*self.parts[:3], kind, self.parts[3], self.through_tips)
            self.variants[huber, joint, second] = found
        return found


class _Source:
    """Lines of straight-line code, each a sum of products with the constants folded in."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.named: dict[tuple[tuple[str, float], ...], str] = {}  # each sum's variable (a sum met again)

    def combine(self, terms: Sequence[Sequence[Value]], constant: float = 0.0) -> Value:
        """sum over ``terms`` of the product of each one's factors, plus ``constant``: a constant where no
        factor is a variable, the variable itself (or its negative) for one factor 1 x (or -1 x), the variable
        (or the negative of the variable) of the same sum (or of its negative) met before, else a new variable.
        Two summands go in either order (x + y = y + x, exactly), one not negative first."""
        products: list[tuple[str, float]] = []  # (the variables' product, its coefficient); "": the constant
        for factors in terms:
            coefficient, names = 1.0, []
            for factor in factors:
                if isinstance(factor, str):
                    negative = factor.startswith("-")
                    coefficient = -coefficient if negative else coefficient
                    names.append(factor[1:] if negative else factor)
                else:
                    coefficient *= factor
            if coefficient == 0.0:
                continue
            if not names:
                constant += coefficient
                continue
            products.append(("*".join(names), coefficient))
        if not products:
            return constant
        if constant != 0.0:
            products.append(("", constant))
        if len(products) == 1 and "*" not in products[0][0] and abs(products[0][1]) == 1.0:
            return products[0][0] if products[0][1] > 0.0 else f"-{products[0][0]}"
        key = _ordered(products)
        name = self.named.get(key)
        if name is not None:
            return name
        opposite = self.named.get(_ordered([(product, -coefficient) for product, coefficient in products]))
        if opposite is not None:
            return f"-{opposite}"
        name = self.named[key] = f"v{len(self.lines)}"
        self.lines.append(f"{name} = {''.join(map(_summand, key)).removeprefix('+')}")
        return name


def _ordered(products: list[tuple[str, float]]) -> tuple[tuple[str, float], ...]:
    """The summands of ``_Source.combine`` in the order they are added: two of them a positive one first (their
    sum is the same either way), three or more as they come (a sum in another order rounds otherwise)."""
    if len(products) == 2:
        return tuple(sorted(products, key=lambda summand: (summand[1] < 0.0, summand)))
    return tuple(products)


def _summand(summand: tuple[str, float]) -> str:
    """One summand of a line: ``+x*y``, ``-x*y``, ``+x*y*c`` or the constant ``+c``."""
    product, coefficient = summand
    if not product:
        return f"+{coefficient!r}"
    return (
        f"+{product}" if coefficient == 1.0 else f"-{product}" if coefficient == -1.0
        else f"+{product}*{coefficient!r}"
    )  # fmt: skip


def _compiled(
    joints: Sequence[JointCode],
    tips: Sequence[tuple[int, np.ndarray]],
    dof: int,
    outputs: str,
    vectors: Sequence[tuple[int, int | None]] | None,
    through_tips: bool = False,
) -> Compiled:
    """The ``Compiled`` function of ``outputs``: "tips", "jacobian" or "all" (``FloatCode``'s three), or
    "[huber] [joint] [second] gauss_newton" (``FloatCode.gauss_newton_of``), of the tips or of the ``vectors``
    between them (``compile_kinematics``); a Gauss-Newton function over the tips' Jacobians (``through_tips``) or
    over the outputs' own (``_gauss_newton``)."""
    code = _Source()
    theta = [f"t{d}" for d in range(dof)]
    identity: list[list[Value]] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    root: list[Value] = [0.0, 0.0, 0.0]  # the root frame's origin
    blocks = [joint.block for joint in joints]
    parents = {joint.parent for joint in joints}
    rotation: list[list[list[Value]] | None] = []  # per joint, R from the root (3 x 3; None: a joint with no child)
    origin: list[list[Value]] = []  # per joint, its origin from the root (3)
    axes: list[list[Value]] = []  # per joint, its axis from the root: R_parent (R0 a), the same at every q
    angles: list[tuple[Value, Value, Value]] = []  # per joint, (sin q, cos q, q)
    trigonometry: dict[str, tuple[str, str]] = {}  # the sine and cosine of each angle (joints at one angle share them)
    for index, joint in enumerate(joints):
        q = code.combine([(name, float(value)) for name, value in zip(theta, joint.coupling, strict=True)], joint.bias)
        sine: Value = math.sin(q) if isinstance(q, float) else trigonometry.get(q, (f"s{index}", ""))[0]
        cosine: Value = math.cos(q) if isinstance(q, float) else trigonometry.get(q, ("", f"c{index}"))[1]
        if isinstance(q, str) and joint.revolute and q not in trigonometry:
            trigonometry[q] = (f"s{index}", f"c{index}")
            code.lines.append(f"s{index} = sin({q}); c{index} = cos({q})")
        angles.append((sine, cosine, q))
        local = [[_linear(code, angles[index], blocks[index][a, b]) for b in range(4)] for a in range(3)]
        above = identity if joint.parent < 0 else _rotation_of(rotation, joint.parent)
        start = root if joint.parent < 0 else origin[joint.parent]
        rotation.append(
            [[code.combine([(above[a][k], local[k][b]) for k in range(3)]) for b in range(3)] for a in range(3)]
            if index in parents
            else None
        )
        origin.append([code.combine([(above[a][k], local[k][3]) for k in range(3)] + [(start[a],)]) for a in range(3)])
        along = joint.rotation @ joint.axis  # R0 a: Rot(a, q) a = a
        axes.append([code.combine([(above[a][k], float(along[k])) for k in range(3)]) for a in range(3)])
    positions = []
    levers: list[list[Value] | None] = []  # per tip on a joint with no child, p - o_j = R_parent R0 Rot(a, q) offset
    for frame, offset in tips:
        if frame < 0 or rotation[frame] is not None:
            turn, start = (identity, root) if frame < 0 else (_rotation_of(rotation, frame), origin[frame])
            positions.append(
                [code.combine([(turn[a][k], float(offset[k])) for k in range(3)] + [(start[a],)]) for a in range(3)]
            )
            levers.append(None)
            continue
        parent = joints[frame].parent
        above = identity if parent < 0 else _rotation_of(rotation, parent)
        turned = [_linear(code, angles[frame], np.tensordot(blocks[frame][a, :3], offset, (0, 0))) for a in range(3)]
        lever = [code.combine([(above[a][k], turned[k]) for k in range(3)]) for a in range(3)]
        levers.append(lever)
        positions.append([code.combine([(origin[frame][a],), (lever[a],)]) for a in range(3)])
    rows = [(tip, None) for tip in range(len(tips))] if vectors is None else vectors
    row_tips = [_minus(code, positions[task], _at(positions, base)) for task, base in rows]
    returned: list[list[Value]] = [[value for row in row_tips for value in row]]
    inputs = ""
    kind = outputs.split()
    huber, joint_term, second = "huber" in kind, "joint" in kind, "second" in kind
    if outputs != "tips":
        columns: list[dict[int, list[Value]]] = []  # per tip, the moving joints' columns d p_t / d q_j
        arms: list[dict[int, list[list[tuple[float, Value]]]]] = []  # per tip, the revolute joints' p - o_j as terms
        for (frame, _), tip, own in zip(tips, positions, levers, strict=True):
            on_path: dict[int, list[Value]] = {}
            arms.append({})
            joint_index = frame
            while joint_index >= 0:
                a, o = axes[joint_index], origin[joint_index]
                if joints[joint_index].revolute:  # a x (p - o)
                    arms[-1][joint_index] = (
                        [[(1.0, value)] for value in own] if joint_index == frame and own is not None
                        else [[(1.0, tip[k]), (-1.0, o[k])] for k in range(3)]
                    )  # fmt: skip
                    lever = [code.combine(terms) for terms in arms[-1][joint_index]]
                    on_path[joint_index] = _cross(code, a, lever)
                else:
                    on_path[joint_index] = list(a)
                joint_index = joints[joint_index].parent
            columns.append(on_path)
        jacobian = [
            _jacobian(code, joints, axes, on_path, arm, dof) for on_path, arm in zip(columns, arms, strict=True)
        ]
        row_jacobian = [_minus(code, jacobian[task], _at(jacobian, base)) for task, base in rows]
        if "gauss_newton" in kind:  # over the tips' Jacobians and columns, or over the rows' own
            basis = jacobian if through_tips else row_jacobian
            pairs = rows if through_tips else [(row, None) for row in range(len(rows))]
            returned = _gauss_newton(code, row_tips, basis, pairs, dof, theta if joint_term else None, huber)
            if second:  # the curvature term (D, D) from the forces' moments, in place of the forces
                moving = columns if through_tips else _row_columns(code, columns, rows)
                order = _tip_order(pairs)
                forces = [returned[-1][3 * tip + k] for tip in order for k in range(3)]
                moments = _moments(code, [moving[tip] for tip in order], forces, len(joints))
                returned[-1] = _curvature_entries(code, joints, axes, moments, dof)
            else:
                returned.pop()
            inputs = ", goal, weight" + ", huber" * huber + ", target, joint_weight" * joint_term
        else:
            returned.append([value for row in row_jacobian for value in row])
        if outputs == "all":
            zero: list[Value] = [0.0, 0.0, 0.0]
            moved = _row_columns(code, columns, rows)
            returned.append([row.get(j, zero)[k] for row in moved for k in range(3) for j in range(len(joints))])
            returned.append([axes[j][k] if joint.revolute else 0.0 for j, joint in enumerate(joints) for k in range(3)])
    entries = [value for output in returned for value in output]
    varying = [place for place, value in enumerate(entries) if isinstance(value, str)]
    packed = [value for value in entries if not _zero(value)]
    result = f"return pack({', '.join(map(str, packed))})"
    lines, result = _renamed(_needed(code.lines, result), result)
    body = [f"{', '.join(theta)}, = theta" if dof else "del theta", *lines, result]
    if inputs:  # the goals and weights by row, delta's square and half its inverse, the joint term by joint
        body[:0] = [f"{', '.join(_GOAL % i for i in range(3 * len(rows)))}, = goal" if rows else "del goal"]
        body[:0] = [f"{', '.join(_WEIGHT % i for i in range(len(rows)))}, = weight" if rows else "del weight"]
        if huber:
            body[:0] = ["near = huber*huber; half = 0.5/huber"]
        if joint_term and dof:
            body[:0] = [f"{', '.join(_TARGET % d for d in range(dof))}, = target"]
            body[:0] = [f"{', '.join(_JOINT_WEIGHT % d for d in range(dof))}, = joint_weight"]
    source = f"def kinematics(theta, sin, cos{inputs}):\n" + "".join(f"    {line}\n" for line in body)
    namespace: dict[str, Callable[..., object]] = {"pack": struct.Struct(_layout(entries)).pack}
    namespace["sqrt"] = math.sqrt
    exec(compile(source, "<fingerik_torch kinematics>", "exec"), namespace)
    ends = np.cumsum([len(output) for output in returned]).tolist()
    count = len(rows)
    kinematic_shapes = ((count, 3, len(joints)), (len(joints), 3))
    shapes: tuple[tuple[int, ...], ...] = ((count, 3), (count, 3, dof), *kinematic_shapes)
    if "gauss_newton" in kind:
        shapes = ((count, 3), (count,), (count,), *[(dof,)] * joint_term, (dof,), (dof, dof))
        shapes += ((dof, dof),) if second else ()
    return Compiled(
        cast(Callable[..., bytes], namespace["kinematics"]),
        np.array([0.0 if isinstance(value, str) else value for value in entries], dtype=np.float64),
        np.array(varying, dtype=np.intp),
        tuple(zip([0, *ends[:-1]], ends, shapes[: len(returned)], strict=True)),
    )


_GOAL, _WEIGHT, _TARGET, _JOINT_WEIGHT = "g%d", "w%d", "j%d", "u%d"
"""The names of the Gauss-Newton function's inputs: the rows' goals (3 a row) and weights, the joint term's
targets and weights."""


def _tip_order(rows: Sequence[tuple[int, int | None]]) -> list[int]:
    """The tips of the (task, origin) ``rows``, each once, in the order the rows first name them (task first)."""
    return list(dict.fromkeys(tip for row in rows for tip in row if tip is not None))


def _row_columns(
    code: _Source, columns: Sequence[dict[int, list[Value]]], rows: Sequence[tuple[int, int | None]]
) -> list[dict[int, list[Value]]]:
    """Per (task, origin) row, the moving joints' columns: those of its task tip minus those of its origin."""
    zero: list[Value] = [0.0, 0.0, 0.0]
    moved = []
    for task, base in rows:  # base: the origin tip (``origin`` holds the joints' origins)
        other = _at(columns, base) or {}
        moved.append({j: _minus(code, columns[task].get(j, zero), other.get(j, zero)) for j in columns[task] | other})
    return moved


def _gauss_newton(
    code: _Source,
    vectors: Sequence[Sequence[Value]],
    jacobian: Sequence[Sequence[Value]],
    rows: Sequence[tuple[int, int | None]],
    dof: int,
    theta: Sequence[str] | None,
    huber: bool,
) -> list[list[Value]]:
    """The outputs of ``FloatCode.gauss_newton_of`` from each row's vector ``(3,)``, the Jacobians ``(3 D,)`` of the
    tips the rows join (``rows``: each row's (task, origin) tips, origin None: the task alone; a row of the outputs'
    own Jacobians is (row, None)) and with a joint term the joints' names ``theta``; last the tips' forces ``(3,)``
    each (F_t, the forces of the rows on their task tip minus those on their origin). The gradient is sum_t J_t^T
    F_t and the matrix sum_ab M_ab J_a^T J_b over the pairs of tips of one row, M_ab = sum_r rate_r s_ra s_rb
    (s_ra = +1 on the task, -1 on the origin; a row alone: rate_r J_r^T J_r), each entry a sum over the tips that
    move its joints only (the Jacobian's structural zeros are no terms). The rates and losses are
    ``least_squares_floats._measure``'s, operation for operation."""
    residuals = [
        [code.combine([(tip[k],), (-1.0, _GOAL % (3 * row + k))]) for k in range(3)] for row, tip in enumerate(vectors)
    ]
    squares = [code.combine([(value, value) for value in residual]) for residual in residuals]
    rates: list[Value] = []
    losses: list[Value] = []
    for row, square in enumerate(squares):
        weight = _WEIGHT % row
        if huber:  # rate = w / max(d, delta), d = sqrt(s); loss = s rate - w min(s, delta^2) / (2 delta)
            rates.append(f"v{len(code.lines)}")
            code.lines.append(f"{rates[-1]} = {weight}/max(sqrt({square}), huber)")
            losses.append(f"v{len(code.lines)}")
            code.lines.append(f"{losses[-1]} = {rates[-1]}*{square} - {weight}*min({square}, near)*half")
        else:  # rate = 2 w; loss = w s
            rates.append(code.combine([(weight,), (weight,)]))
            losses.append(code.combine([(weight, square)]))
    forces = [
        [code.combine([(rate, value)]) for value in residual] for rate, residual in zip(rates, residuals, strict=True)
    ]
    order = _tip_order(rows)
    parts: dict[int, list[tuple[float, list[Value]]]] = {tip: [] for tip in order}  # each tip's signed row forces
    shares: dict[tuple[int, int], list[Sequence[Value]]] = {}  # M_ab's terms (sign, rate), a pair in one order
    for (task, base), rate, force in zip(rows, rates, forces, strict=True):
        parts[task].append((1.0, force))
        shares.setdefault((task, task), []).append((rate,))
        if base is not None:
            parts[base].append((-1.0, force))
            shares.setdefault((base, base), []).append((rate,))
            shares.setdefault((base, task) if (base, task) in shares else (task, base), []).append((-1.0, rate))
    tip_forces = {
        tip: [code.combine([(sign, force[k]) for sign, force in parts[tip]]) for k in range(3)] for tip in order
    }
    gradient_terms: list[list[Sequence[Value]]] = [
        [(jacobian[tip][k * dof + d], tip_forces[tip][k]) for tip in order for k in range(3)] for d in range(dof)
    ]
    weights = {pair: code.combine(terms) for pair, terms in shares.items()}
    matrix_terms: list[list[list[Sequence[Value]]]] = [[[] for _ in range(dof)] for _ in range(dof)]
    for d in range(dof):  # (d, e): M_ab (sum_k J_akd J_bke (+ J_bkd J_ake for a != b)) over the pairs, e >= d
        for e in range(d, dof):
            for (a, b), share in weights.items():
                first, second = jacobian[a], jacobian[b]
                products = [(first[k * dof + d], second[k * dof + e]) for k in range(3)]
                if a != b:
                    products += [(second[k * dof + d], first[k * dof + e]) for k in range(3)]
                matrix_terms[d][e].append((share, code.combine(products)))
    joint_losses: list[list[Value]] = []
    if theta is not None:  # w_j (theta_j - target_j)^2; its gradient 2 w_j (theta_j - target_j), its diagonal 2 w_j
        values = [code.combine([(name,), (-1.0, _TARGET % d)]) for d, name in enumerate(theta)]
        doubled = [code.combine([(_JOINT_WEIGHT % d,), (_JOINT_WEIGHT % d,)]) for d in range(dof)]
        joint_losses.append([code.combine([(value, _JOINT_WEIGHT % d, value)]) for d, value in enumerate(values)])
        for d in range(dof):
            gradient_terms[d].append((doubled[d], values[d]))
            matrix_terms[d][d].append((doubled[d],))
    gradient = [code.combine(terms) for terms in gradient_terms]
    matrix: list[list[Value]] = [[0.0] * dof for _ in range(dof)]
    for d in range(dof):
        for e in range(d, dof):
            matrix[d][e] = matrix[e][d] = code.combine(matrix_terms[d][e])
    zero: list[Value] = [0.0, 0.0, 0.0]
    return [
        [value for tip in vectors for value in tip],
        squares,
        losses,
        *joint_losses,
        gradient,
        [value for line in matrix for value in line],
        [value for tip in range(len(jacobian)) for value in tip_forces.get(tip, zero)],
    ]


def _moments(
    code: _Source, columns: Sequence[dict[int, list[Value]]], forces: Sequence[Value], count: int
) -> list[Value]:
    """``(3, n)`` flat: the moments m_j = sum_t c_tj x f_t of the forces ``(T 3,)`` about their columns by the n
    moving joints (``columns``: per tip or row, those of the joints that move it), ``FloatTree.curvature``'s."""
    moments: list[Value] = []
    for k in range(3):  # (c x f)_k = c_k+1 f_k+2 - c_k+2 f_k+1
        after, last = (k + 1) % 3, (k + 2) % 3
        for j in range(count):
            terms: list[Sequence[Value]] = []
            for row, on_path in enumerate(columns):
                if j in on_path:
                    column, force = on_path[j], forces[3 * row : 3 * row + 3]
                    terms += [(column[after], force[last]), (-1.0, column[last], force[after])]
            moments.append(code.combine(terms))
    return moments


def _curvature_entries(
    code: _Source, joints: Sequence[JointCode], axes: Sequence[list[Value]], moments: Sequence[Value], dof: int
) -> list[Value]:
    """``(D, D)`` flat: ``FloatTree.curvature``, sum_t f_t . d^2 p_t / dtheta^2 = A^T S A from the moments ``(3, n)``
    flat (``_moments``) and the axes: S_ij = S_ji = a_i . m_j for a revolute joint i on the path of j (i = j
    included, once), 0 elsewhere; entry (d, e) sums A_id A_je S_ij over the nonzero entries of the coupling A."""
    count = len(joints)
    terms: list[list[list[Sequence[Value]]]] = [[[] for _ in range(dof)] for _ in range(dof)]
    for j in range(count):
        i = j
        while i >= 0:
            if joints[i].revolute:  # a_i . m_j
                value = code.combine([(axes[i][k], moments[k * count + j]) for k in range(3)])
                for row, column in ((i, j), (j, i)) if i != j else ((i, j),):
                    for d in np.flatnonzero(joints[row].coupling).tolist():
                        for e in np.flatnonzero(joints[column].coupling[d:]).tolist():
                            share = float(joints[row].coupling[d] * joints[column].coupling[d + e])
                            terms[d][d + e].append((share, value))
            i = joints[i].parent
    matrix: list[list[Value]] = [[0.0] * dof for _ in range(dof)]
    for d in range(dof):
        for e in range(d, dof):
            matrix[d][e] = matrix[e][d] = code.combine(terms[d][e])
    return [value for line in matrix for value in line]


def _linear(code: _Source, angle: tuple[Value, Value, Value], coefficients: np.ndarray) -> Value:
    """The entry ``coefficients`` ``(4,)`` @ (sin q, cos q, q, 1) of ``angle`` (sin q, cos q, q)."""
    sine, cosine, q = angle
    terms = [(sine, float(coefficients[0])), (cosine, float(coefficients[1])), (q, float(coefficients[2]))]
    return code.combine(terms, float(coefficients[3]))


def _jacobian(
    code: _Source,
    joints: Sequence[JointCode],
    axes: Sequence[list[Value]],
    columns: dict[int, list[Value]],
    arms: dict[int, list[list[tuple[float, Value]]]],
    dof: int,
) -> list[Value]:
    """``(3 D,)`` one tip's Jacobian sum_j A_jd c_j from the columns c_j of the joints on its path, those of the
    revolute joints of one axis a (the same variables) as a x sum_j A_jd (p - o_j) (``arms``: each one's p - o_j
    as (coefficient, value) terms), one cross product."""
    entries: list[list[Value]] = [[0.0] * dof for _ in range(3)]
    for d in range(dof):
        moved = [(j, float(joints[j].coupling[d])) for j in columns if joints[j].coupling[d] != 0.0]
        parallel: dict[tuple[Value, ...], list[tuple[int, float]]] = {}
        for j, share in moved:
            if j in arms:
                parallel.setdefault(tuple(axes[j]), []).append((j, share))
        terms: list[list[Sequence[Value]]] = [[] for _ in range(3)]
        for j, share in moved:
            if j not in arms or len(parallel[tuple(axes[j])]) == 1:
                for k in range(3):
                    terms[k].append((share, columns[j][k]))
        for axis, group in parallel.items():
            if len(group) > 1:
                arm = [
                    code.combine(_merged([(share * c, value) for j, share in group for c, value in arms[j][k]]))
                    for k in range(3)
                ]
                for k, value in enumerate(_cross(code, list(axis), arm)):
                    terms[k].append((value,))
        for k in range(3):
            entries[k][d] = code.combine(terms[k])
    return [value for line in entries for value in line]


def _cross(code: _Source, first: Sequence[Value], second: Sequence[Value]) -> list[Value]:
    """``first x second``: (a x b)_k = a_k+1 b_k+2 - a_k+2 b_k+1."""
    return [
        code.combine([(first[(k + 1) % 3], second[(k + 2) % 3]), (-1.0, first[(k + 2) % 3], second[(k + 1) % 3])])
        for k in range(3)
    ]


def _merged(terms: Sequence[tuple[float, Value]]) -> list[tuple[float, Value]]:
    """``terms`` (coefficient, value) with the coefficients of one value summed, in their first order."""
    merged: dict[Value, float] = {}
    for coefficient, value in terms:
        merged[value] = merged.get(value, 0.0) + coefficient
    return [(coefficient, value) for value, coefficient in merged.items()]


def _needed(lines: Sequence[str], result: str) -> list[str]:
    """The ``lines`` that ``result`` reads, directly or through other lines (a rotation entry that no child,
    tip or axis reads is left out)."""
    read = set(_NAME.findall(result))
    kept = []
    for line in reversed(lines):
        written = [part.split("=", 1)[0].strip() for part in line.split(";")]
        if read.intersection(written):
            kept.append(line)
            read.update(_NAME.findall(line))
    return kept[::-1]


def _renamed(lines: Sequence[str], result: str) -> tuple[list[str], str]:
    """``lines`` and ``result`` with their variables renamed ``r0``, ``r1``, ...: a name is taken again once the
    variable it held is read no more, so that there are as few names as variables live at once. CPython reads a local
    of index 256 or more through one more instruction (and without its paired loads)."""
    last: dict[str, int] = {}  # each variable's last line read (len(lines): the result)
    for index, line in enumerate([*lines, result]):
        for name in _NAME.findall(line.split("=", 1)[1] if index < len(lines) else line):
            last[name] = index
    names: dict[str, str] = {}
    free: list[int] = []  # a heap of the names not taken
    count = 0
    renamed = []
    for index, line in enumerate(lines):
        reads = set(_NAME.findall(line.split("=", 1)[1]))
        written = [part.split("=", 1)[0].strip() for part in line.split(";")]
        for name in written:
            if free:
                names[name] = f"r{heapq.heappop(free)}"
            else:
                names[name], count = f"r{count}", count + 1
        renamed.append(_NAME.sub(lambda match: names[match.group()], line))
        for name in {*written, *reads}:
            if last.get(name, -1) <= index:  # read no more (or never)
                heapq.heappush(free, int(names[name][1:]))
    return renamed, _NAME.sub(lambda match: names[match.group()], result)


def _rotation_of(rotation: Sequence[list[list[Value]] | None], joint: int) -> list[list[Value]]:
    """``rotation[joint]``, a joint with a child (one with none has no rotation from the root)."""
    found = rotation[joint]
    assert found is not None
    return found


def _zero(value: Value) -> bool:
    """Whether ``value`` is the constant +0.0 (all its bytes zero)."""
    return not isinstance(value, str) and value == 0.0 and math.copysign(1.0, value) > 0.0


def _layout(entries: Sequence[Value]) -> str:
    """The ``struct`` format of ``entries`` as float64, each run of zeros (``_zero``) pad bytes: the zeros of a
    sparse matrix cost no argument."""
    runs = [(zero, len(list(run))) for zero, run in itertools.groupby(map(_zero, entries))]
    return "=" + "".join(f"{8 * length}x" if zero else f"{length}d" for zero, length in runs)


def _at(values: Sequence[_Entry], index: int | None) -> _Entry | None:
    """``values[index]`` (None for None)."""
    return None if index is None else values[index]


def _minus(code: _Source, first: Sequence[Value], second: Sequence[Value] | None) -> list[Value]:
    """``first - second`` entry by entry (``first`` where ``second`` is None)."""
    if second is None:
        return list(first)
    return [code.combine([(a,), (-1.0, b)]) for a, b in zip(first, second, strict=True)]


def _finite_or_nan(function: Callable[[float], float]) -> Callable[[float], float]:
    """``function`` with NaN for an infinite argument (as NumPy's; ``math.sin(inf)`` raises)."""
    return lambda x: function(x) if math.isfinite(x) else math.nan


_SIN, _COS = _finite_or_nan(math.sin), _finite_or_nan(math.cos)


def compile_kinematics(
    joints: Sequence[JointCode],
    tips: Sequence[tuple[int, np.ndarray]],
    dof: int,
    vectors: Sequence[tuple[int, int | None]] | None = None,
) -> FloatCode:
    """The ``FloatCode`` of a tree of ``joints`` (depth order) with ``tips`` (each its joint frame, -1 for the
    root, and its offset ``(3,)`` in that frame) and ``dof`` independent joints. With ``vectors`` (task, origin)
    tip indices (origin None: the task tip itself) its outputs are those vectors p(task) - p(origin) instead of
    the tips, their Jacobians and columns the differences of the tips' (a residual between links without index
    differences and spread matrices on arrays; the curvature formula holds for them, being linear in the
    columns)."""
    joints, tips = _along_z(joints, tips)
    jacobian = _compiled(joints, tips, dof, "jacobian", vectors)
    rows = jacobian.outputs[1][2][0]
    products = _products(jacobian, [(row, None) for row in range(rows)])
    through_tips = False
    if vectors is not None and all(task != base for task, base in vectors):  # over the tips' where that takes fewer
        over_tips = _products(_compiled(joints, tips, dof, "jacobian", None), vectors)
        through_tips, products = over_tips < products, min(over_tips, products)
    return FloatCode(jacobian, (joints, tips, dof, vectors), products, through_tips)


def _products(function: Compiled, rows: Sequence[tuple[int, int | None]]) -> int:
    """The products of ``_gauss_newton``'s J^T f and J^T W J over the Jacobian ``(T, 3, D)`` of ``function``'s
    outputs and the (task, origin) ``rows`` between them: per coordinate, n (n + 3) / 2 for each tip's n structural
    nonzeros and n_a n_b for two tips a, b of one row."""
    start, end, shape = function.outputs[1]
    entries = function.template != 0.0
    entries[function.positions] = True
    counts = entries[start:end].reshape(shape).sum(-1)  # (T, 3)
    pairs = {(min(task, base), max(task, base)) for task, base in rows if base is not None and base != task}
    own = sum(int((counts[tip] * (counts[tip] + 3) // 2).sum()) for tip in _tip_order(rows))
    return own + sum(int((counts[a] * counts[b]).sum()) for a, b in pairs)


_ROUNDED_ZERO = 1e-15
"""Entries of a frame change this small (relative to their vector's length) are the rounding of zero: taken as
zero."""


def _cleaned(vector: np.ndarray, scale: float | None = None) -> np.ndarray:
    """``vector`` (or each column) with the entries that are rounding residues of zero set to zero: below
    ``_ROUNDED_ZERO`` times ``scale`` (None: the length of the vector)."""
    length = np.linalg.norm(vector, axis=0) if scale is None else scale
    return np.where(np.abs(vector) < _ROUNDED_ZERO * length, 0.0, vector)


def _unit(vector: np.ndarray) -> np.ndarray:
    """``vector`` (or each column) cleaned (``_cleaned``) and of length 1: a lone entry +-1."""
    cleaned = _cleaned(vector)
    return cleaned / np.linalg.norm(cleaned, axis=0)


def _turn_to(axis: np.ndarray) -> np.ndarray:
    """``(3, 3)`` a rotation whose column 2 is the unit ``axis``, with as few entries that are not 0 or +-1 (then
    not 0) as one of its columns 0 along e_i x axis gives (the identity for the z axis)."""
    best: np.ndarray | None = None
    for unit in np.eye(3)[[1, 0, 2]]:
        normal = np.cross(unit, axis)
        if np.linalg.norm(normal) < 0.5:  # one of the three is at least sqrt(2 / 3)
            continue
        first = _unit(normal)
        turn = np.stack((first, _unit(np.cross(axis, first)), axis), axis=1)
        if best is None or _cost(turn) < _cost(best):
            best = turn
    assert best is not None
    return best


def _cost(turn: np.ndarray) -> tuple[int, int]:
    """A rotation's entries that are not 0 or +-1 (products by it), then those not 0 (sums)."""
    return int((~np.isin(turn, (0.0, 1.0, -1.0))).sum()), int((turn != 0.0).sum())


def _along_z(
    joints: Sequence[JointCode], tips: Sequence[tuple[int, np.ndarray]]
) -> tuple[list[JointCode], list[tuple[int, np.ndarray]]]:
    """The same tree in joint frames turned (a constant rotation C_j about each joint's origin) so that each axis is
    z: its rotation from the parent's turned frame is M_j Rot_z(q) with M_j = C_parent^T R0 C_j, its offset
    C_parent^T t0, a tip's offset C_j^T offset. A joint's turn about its axis is free: one with a child not
    parallel to it takes its x along their common normal (a x R0_c a_c, Denavit and Hartenberg's choice), so that
    the child's M has column 0 or 1 along x; every M is taken in the sparsest form with its column 2
    (``_turn_to``), the difference a turn Rot_z(gamma) about the axis, which a revolute joint's angle takes
    (q + gamma), a prismatic one's frame (C_j). Parallel axes then give M = I, an axis along a coordinate axis of
    the root an M of 0 and +-1."""
    frames: list[np.ndarray] = []  # per joint, C_j
    turned_joints = []
    for index, joint in enumerate(joints):
        above = np.eye(3) if joint.parent < 0 else frames[joint.parent]
        turned = above.T @ joint.rotation  # C_parent^T R0
        axis = _unit(joint.axis)
        sparse = _turn_to(_unit(turned @ axis))
        frame, shift = turned.T @ sparse, 0.0  # M = the sparse form
        children = [child for child in joints[index + 1 :] if child.parent == index]
        normals = [_cleaned(np.cross(axis, child.rotation @ _unit(child.axis)), 1.0) for child in children]
        normal = next((normal for normal in normals if normal.any()), None)
        if joint.revolute and normal is not None:
            first = normal - (normal @ axis) * axis
            first /= np.linalg.norm(first)
            frame = np.stack((first, np.cross(axis, first), axis), axis=1)
            turn = sparse.T @ turned @ frame  # M = sparse Rot_z(gamma)
            shift = math.atan2(turn[1, 0], turn[0, 0])
            kept = _unit(turned @ frame)
            if _cost(kept) <= _cost(sparse):  # gamma a multiple of pi / 2: M as sparse without it
                sparse, shift = kept, 0.0
        frames.append(frame)
        turned_joints.append(
            JointCode(
                joint.parent,
                sparse,
                _cleaned(above.T @ joint.translation),
                np.array([0.0, 0.0, 1.0]),
                joint.revolute,
                joint.coupling,
                joint.bias + shift,
            )
        )
    turned_tips = [(frame, offset if frame < 0 else _cleaned(frames[frame].T @ offset)) for frame, offset in tips]
    return turned_joints, turned_tips
