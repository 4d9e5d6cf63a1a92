"""Whole-hand tip IK (``solve_model``) and its few-target path: up to ``FLOAT_MAX_SAMPLES`` targets of a
``KinematicTree`` on the CPU on NumPy floats; any other problem goes to ``lm``'s batched layer.

One whole-hand target per call (teleoperation, online retargeting) spends more in the tip-IK layer's small torch ops
than in the iteration itself. Here the checked targets are converted to NumPy once; the default start, the reach
proof, the weights' scaling, the core (``least_squares_floats.solve_floats``), the tip distances and the statuses
run on float64 arrays or, where they are a few numbers, on Python floats, and the result's tensors are made from
them at the end (``torch.from_numpy``, one per field). What does not change per model and dtype (``_Constants``: the
limits, the default start, the reach bounds, the units, the coupling, the default tolerance) is kept while the
buffers it reads are unchanged, and so are the masks that select every entry (``_constant``, ``_plain``). A call
whose model already has its constants kept passes one cheap test instead of the checks (``_tracking_constants``:
no weights, plain CPU tensors of the expected shapes and dtype, the few-target path's conditions); any other call,
a bad one included, goes through ``lm.check_problem``, which names what is wrong. A tracking call (finite targets,
no weights, nothing out of reach, every finger solved) then takes one reach test on Python floats
(``_within_reach``), applies no mask, scales no weight, and builds no unit errors, restarts' tests or status flags;
nor does a call whose every finger of every target is proven out of reach (none restarts: each is UNREACHABLE
unless SOLVED), whose reach proof runs on Python floats.
A target whose every finger is proven out of reach iterates without the tolerance, which none can meet: it stops
when a step changes its cost by rounding (the batched layer, which keeps the tolerance, goes on while single tips
still move by more: the same status and joints to rounding, in fewer iterations). The formulas are ``lm``'s
(``lm._beyond_reach`` with its thresholds ``lm.reach_thresholds``, ``lm._distance`` as NumPy rounds it on a row:
``_lengths``, ``lm._run``'s per-unit outcome), the statuses ``lm.status_codes`` of the same flags (on arrays); the
restarts, where a unit needs them, and the implicit gradients, where they are needed, are the batched layer's own
(``lm._restart``, ``implicit.attach_least_squares_gradient``).
tests/test_hand_ik_paths.py compares the two paths.
"""

from __future__ import annotations

import functools
import math
import operator
import weakref
from dataclasses import dataclass
from typing import NamedTuple, cast

import numpy as np
import torch
from torch import Tensor

from .._checks import nothing_traced
from ..result import IKResult, default_tolerance
from ..status import Status
from ..tree.protocol import KinematicModel
from ..tree.tree import KinematicTree
from .dls_settings import DLSSettings
from .implicit import _traced, attach_least_squares_gradient, tensors_need_gradient
from .least_squares import DEFAULT_CHUNK_SIZE, FLOAT_MAX_SAMPLES
from .least_squares_floats import FloatTree, _floats, _Units, float_tree, solve_floats, tip_term
from .least_squares_problem import LeastSquaresSettings, Units
from .lm import (
    _ROUNDED,
    NEAR_MINIMUM,
    _check_weights,
    _Outcome,
    _Problem,
    _restart,
    check_problem,
    core_settings,
    default_model_initial,
    determined_units,
    limits_in,
    model_extent,
    reach_thresholds,
    solve_checked,
    status_codes,
)
from .structure import Structure, reach_bounds

__all__ = ["solve_model"]

_cache: weakref.WeakKeyDictionary[KinematicTree, dict[torch.dtype, _Constants]] = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class _Constants:
    """A tree's arrays for the few-target path, in one dtype of the targets (float64 numbers).

    Attributes:
        sources, versions: the buffers read and their version counters (``_constants`` rebuilds when one changes).
        tree, structure: the model's ``FloatTree`` and ``Structure`` (both kept per model by their own caches).
        event: ``(T, 3)`` a target's shape; tolerance: ``result.default_tolerance`` of the dtype and the extent.
        lower, upper: ``(D,)`` ``lm.limits_in`` of the targets' dtype; middle, zero: ``(D,)`` the default start
            (``lm.default_model_initial``) and that of an invalid target (0 projected onto the limits); middles:
            ``(FLOAT_MAX_SAMPLES, D)`` read-only rows of the default start.
        centers, reach_limit, far: ``(T, 3)``, ``(T,)`` the reach bounds: a tip's target farther than
            ``reach_limit`` from its center is proven out of reach, one farther than ``far`` is moved onto the
            sphere of that radius (``lm._beyond_reach``); extent: ``lm.model_extent``.
        inside, center_floats: T floats, a squared distance from the center below which a target is within
            ``reach_limit`` however the square and the distance round (``_within_reach``), and the centers as floats;
            limit_floats, far_floats: ``reach_limit`` and ``far`` as floats.
        tip_unit, joint_unit: ``(T,)``, ``(D,)`` the ``Structure``'s units; tip_members, joint_members:
            ``(C, T)``, ``(C, D)`` bool, unit c holds tip t / joint j; unit_tips: each unit's tips (C tuples);
            joint_units: C', the units with joints; determined: C' bools, ``lm.determined_units``;
            held: ``(D,)`` all False, the core's joints held throughout (none).
        units, group_unit: the core's units (``_Units``) and each tip's unit among them (C' where no joint
            moves it; None for one unit).
        scale, bias, columns: ``(n,)`` ``model.joints``' q_j = scale_j theta_column_j + bias_j (``full_joint_names``
            order), in the targets' dtype; the columns an array.
        parameters: the model's parameters (a gradient reaches them only where some requires grad).
    """

    sources: tuple[Tensor, ...]
    versions: tuple[int, ...]
    tree: FloatTree
    structure: Structure
    event: tuple[int, int]
    tolerance: float
    lower: np.ndarray
    upper: np.ndarray
    middle: np.ndarray
    middles: np.ndarray
    zero: np.ndarray
    centers: np.ndarray
    reach_limit: np.ndarray
    far: np.ndarray
    inside: tuple[float, ...]
    center_floats: tuple[tuple[float, float, float], ...]
    limit_floats: tuple[float, ...]
    far_floats: tuple[float, ...]
    extent: float | None
    tip_unit: np.ndarray
    joint_unit: np.ndarray
    tip_members: np.ndarray
    joint_members: np.ndarray
    unit_tips: tuple[tuple[int, ...], ...]
    joint_units: int
    determined: tuple[bool, ...]
    held: np.ndarray
    units: _Units
    group_unit: np.ndarray | None
    scale: Tensor
    bias: Tensor
    columns: np.ndarray
    parameters: tuple[Tensor, ...]


_SOURCES = ("limits", "steps", "step_translations", "tip_offsets", "prismatic", "file_order")
"""The buffers of a ``KinematicTree`` that ``_Constants`` reads (besides those of ``FloatTree``, fixed per tree)."""
_VERSION = operator.attrgetter("_version")
_NONE: dict[torch.dtype, _Constants] = {}  # (never written: the lookup of a model not kept)


def _kept(model: KinematicTree, dtype: torch.dtype) -> _Constants | None:
    """The kept ``_Constants`` of ``model`` in ``dtype`` while the buffers they were made of are unchanged (else
    None)."""
    found = _cache.get(model, _NONE).get(dtype)
    if found is None:
        return None
    buffers = model._buffers  # read directly: nn.Module's attribute lookup costs more than the check
    sources = tuple(map(buffers.__getitem__, _SOURCES))  # (C-level maps: no frames)
    if all(map(operator.is_, sources, found.sources)) and tuple(map(_VERSION, sources)) == found.versions:
        return found
    return None


def _constants(model: KinematicTree, tree: FloatTree, structure: Structure, dtype: torch.dtype) -> _Constants:
    """The ``_Constants`` of ``model`` (its ``FloatTree`` ``tree``, its ``Structure``) in ``dtype``, kept per model
    and dtype while its buffers are unchanged."""
    found = _kept(model, dtype)
    if found is not None:
        return found
    buffers = model._buffers
    sources = cast("tuple[Tensor, ...]", tuple(map(buffers.__getitem__, _SOURCES)))
    limits = limits_in(model.limits, dtype).double().numpy()
    lower, upper = np.ascontiguousarray(limits[:, 0]), np.ascontiguousarray(limits[:, 1])
    middle = default_model_initial(model, (), dtype).double().numpy()
    bounds = reach_bounds(model)
    assert bounds is not None  # a KinematicTree exposes its chains
    reach_limit, far = (value.numpy() for value in reach_thresholds(bounds[0].double(), bounds[1].double()))
    tip_unit, joint_unit = structure.tip_unit.numpy(), structure.joint_unit.numpy()
    joint_units = int(joint_unit.max()) + 1 if joint_unit.size else 0
    units = Units.of(joint_unit.tolist(), torch.device("cpu"))
    with torch.no_grad():
        scale, bias = (value.to(dtype)[model.file_order] for value in model.coupling())
    extent = model_extent(model, bounds)
    constants = _Constants(
        sources=sources,
        versions=tuple(map(_VERSION, sources)),
        tree=tree,
        structure=structure,
        event=(len(tip_unit), structure.dim),
        tolerance=default_tolerance(dtype, extent),
        lower=lower,
        upper=upper,
        middle=middle,
        middles=_read_only(np.tile(middle, (FLOAT_MAX_SAMPLES, 1))),
        zero=np.minimum(np.maximum(0.0, lower), upper),
        centers=bounds[0].double().numpy(),
        reach_limit=reach_limit,
        far=far,
        inside=tuple(np.square(reach_limit * (1.0 - _INSIDE_MARGIN)).tolist()),
        center_floats=tuple(map(tuple, bounds[0].double().tolist())),
        limit_floats=tuple(reach_limit.tolist()),
        far_floats=tuple(far.tolist()),
        extent=extent,
        tip_unit=tip_unit,
        joint_unit=joint_unit,
        tip_members=tip_unit == np.arange(structure.units)[:, None],
        joint_members=joint_unit == np.arange(structure.units)[:, None],
        unit_tips=tuple(tuple(np.flatnonzero(tip_unit == unit).tolist()) for unit in range(structure.units)),
        joint_units=joint_units,
        determined=determined_units(model, structure),
        held=np.zeros(len(joint_unit), dtype=bool),
        units=_Units.of(units),
        group_unit=None if units.count == 1 else np.minimum(tip_unit, units.count),
        scale=scale,
        bias=bias,
        columns=model.coupling.column[model.file_order].numpy(),
        parameters=tuple(model.parameters()),
    )
    _cache.setdefault(model, {})[dtype] = constants
    return constants


_SOLVED, _UNREACHABLE = int(Status.SOLVED), int(Status.UNREACHABLE)
_INSIDE_MARGIN = 1e-9
"""``_Constants.inside``'s relative margin below the reach limit: far more than the rounding of a sum of three
squares and of ``_distance``'s scaled norm (a few eps), so that the shortcut never decides otherwise."""


def _read_only(array: np.ndarray) -> np.ndarray:
    """``array``, made read-only (it is kept and handed out)."""
    array.flags.writeable = False
    return array


@functools.lru_cache(maxsize=64, typed=True)
def _constant(shape: tuple[int, ...], value: bool | float) -> np.ndarray:
    """A read-only array of ``shape`` filled with ``value``: the masks and weights that select every entry, kept."""
    return _read_only(np.full(shape, value))


_kept_settings: dict[tuple[object, ...], tuple[DLSSettings, LeastSquaresSettings]] = {}


def _core_settings(
    settings: DLSSettings, dtype: torch.dtype, constants: _Constants, warm: bool, newton: bool
) -> LeastSquaresSettings:
    """``lm.core_settings`` of the few-target path (the CPU's chunk) for the model of ``constants``, kept per
    ``settings`` object (``DLSSettings.of`` keeps those per options: a tracking loop's calls share one) and the
    other arguments."""
    several, determined = constants.structure.several_tips, constants.determined
    key = (id(settings), dtype, several, determined, warm, newton)
    found = _kept_settings.get(key)
    if found is not None and found[0] is settings:
        return found[1]
    if len(_kept_settings) >= _KEPT_SETTINGS:
        _kept_settings.clear()
    chunk = settings.chunk_size or DEFAULT_CHUNK_SIZE["cpu"]
    core = core_settings(settings, dtype, chunk, several, warm, newton, determined)
    _kept_settings[key] = (settings, core)
    return core


_KEPT_SETTINGS = 64
"""The most ``_core_settings`` kept (all are dropped when it is reached)."""


def _distances(tips: np.ndarray, goal: np.ndarray) -> list[float]:
    """The distances of ``tips`` ``(T, 3)`` from ``goal`` ``(T, 3)``, sqrt((x^2 + y^2) + z^2) as NumPy's norm of a
    row rounds it, on Python floats (cheaper for a few tips than NumPy's four calls)."""
    return [
        math.sqrt((x - a) * (x - a) + (y - b) * (y - b) + (z - c) * (z - c))
        for (x, y, z), (a, b, c) in zip(tips.tolist(), goal.tolist(), strict=True)
    ]


def _lengths(differences: list[list[list[float]]]) -> list[list[float]]:
    """``(N, T)`` abs of each difference of ``differences`` ``(N, T, 3)`` over its coordinates without overflow
    (``lm._distance``: scaled by its largest coordinate where that is finite and > 0), on Python floats, rounded as
    NumPy's norm of a row: sqrt((x^2 + y^2) + z^2) of the scaled coordinates (NaN where one is NaN)."""
    lengths = []
    for row in differences:
        out = []
        for x, y, z in row:
            scale = max(abs(x), abs(y), abs(z))
            if not 0.0 < scale < math.inf:
                scale = 1.0
            x, y, z = x / scale, y / scale, z / scale
            out.append(math.sqrt(x * x + y * y + z * z) * scale)
        lengths.append(out)
    return lengths


def _array(value: Tensor) -> np.ndarray:
    """``least_squares_floats._floats`` of a CPU tensor: NumPy's view of a float64 one that records no gradient
    (without the detach and the checks that ``numpy(force=True)`` makes)."""
    if value.dtype != torch.float64 or value.requires_grad or value.is_neg():
        return _floats(value)
    return value.numpy()


def _within_reach(given: np.ndarray, constants: _Constants) -> bool:
    """Whether every target of ``given`` ``(N, T, 3)`` is finite and lies short of its tip's reach limit, whatever the
    rounding: its squared distance from its chain's center below ``inside``; else the targets are checked one by one.
    On Python floats (a few numbers: cheaper than NumPy's calls), whose squares overflow to inf without a warning; a
    non-finite target fails the test (NaN compares false, inf is not below)."""
    for target in given.tolist():
        for (x, y, z), (a, b, c), inside in zip(target, constants.center_floats, constants.inside, strict=True):
            if not (x - a) * (x - a) + (y - b) * (y - b) + (z - c) * (z - c) < inside:
                return False
    return True


def _counted(values: np.ndarray, counted: np.ndarray, weights: Tensor | None) -> np.ndarray:
    """``values`` ``(N, T)`` where ``counted`` (a weight > 0), else 0 (all of them where no ``weights`` are given)."""
    return values if weights is None else np.where(counted, values, 0.0)


def _by_unit(values: np.ndarray, members: np.ndarray) -> np.ndarray:
    """``(N, C)`` the largest of ``values`` ``(N, k)`` >= 0 over each unit's entries ``members`` ``(C, k)``."""
    return np.maximum.reduce(np.where(members, values[:, None, :], 0.0), axis=-1, initial=0.0)


def solve_model(
    model: KinematicModel,
    targets: object,
    weights: object,
    initial: object,
    restarts: int,
    settings: DLSSettings,
) -> IKResult:
    """``solve_dls`` for a whole-hand model (see ``fingerik_torch.solve.dls.solve_dls``): the few-target path on
    NumPy where ``_tracking_constants``' one test shows that the checks would pass the inputs unchanged (a tracking
    call), else ``lm.check_problem``, then the few-target path where ``_few_tree`` finds it serves, else
    ``lm.solve_checked``; the tolerance ``settings.tolerance`` or ``result.default_tolerance`` of the targets' dtype
    and the model's extent (the few-target path's kept one: ``lm.model_extent`` costs more than a tracking call's
    layer)."""
    constants = _tracking_constants(model, targets, weights, initial, settings)
    if constants is not None:
        model, targets, start = cast(KinematicTree, model), cast(Tensor, targets), cast("Tensor | None", initial)
        return _solve_few(model, constants, targets, None, start, restarts, settings)
    structure, targets, weights, given = check_problem(model, targets, weights, initial)
    tree = _few_tree(model, structure, settings, targets, weights, given)
    if tree is None:
        tolerance = settings.tolerance
        if tolerance is None:
            tolerance = default_tolerance(targets.dtype, model_extent(model))
        return solve_checked(model, structure, targets, weights, given, restarts, settings, tolerance)
    model = cast(KinematicTree, model)
    constants = _constants(model, tree, structure, targets.dtype)
    return _solve_few(model, constants, targets, weights, given, restarts, settings)


def _tracking_constants(
    model: object, targets: object, weights: object, initial: object, settings: DLSSettings
) -> _Constants | None:
    """The kept ``_Constants`` of ``model`` in the targets' dtype where one cheap test shows that ``check_problem``
    would pass the inputs unchanged and ``_few_tree`` serve them: a ``KinematicTree`` whose constants an earlier call
    kept (so it is on the CPU, with some moving joint and no learnable coupling), no weights, ``targets`` a plain CPU
    tensor ``(..., T, 3)`` of at most ``FLOAT_MAX_SAMPLES`` targets, ``initial`` None or a plain CPU tensor
    ``(..., D)`` of their dtype, the model's Jacobian, and no ``torch.func`` transform or forward-mode AD level.
    Else None: the full checks then name what is wrong, or take the path that serves."""
    if weights is not None or type(targets) is not Tensor or not isinstance(model, KinematicTree):
        return None
    constants = _kept(model, targets.dtype)
    if constants is None or targets.shape[-2:] != constants.event or not targets.is_cpu:
        return None
    if targets.numel() > FLOAT_MAX_SAMPLES * max(1, constants.event[0] * constants.event[1]):
        return None
    if initial is not None and not (
        type(initial) is Tensor
        and initial.dtype == targets.dtype
        and initial.is_cpu
        and initial.shape == (*targets.shape[:-2], len(constants.lower))
    ):
        return None
    return constants if settings.jacobian == "model" and nothing_traced() else None


def _few_tree(
    model: KinematicModel,
    structure: Structure,
    settings: DLSSettings,
    targets: Tensor,
    weights: Tensor | None,
    initial: Tensor | None,
) -> FloatTree | None:
    """The ``FloatTree`` of ``model`` where the few-target path serves: at most ``FLOAT_MAX_SAMPLES`` targets on the
    CPU of a ``KinematicTree`` with some moving joint (``float_tree``: not a learnable coupling), the model's
    Jacobian, and no ``torch.func`` transform or forward-mode AD on the inputs; else None."""
    few = targets.numel() <= FLOAT_MAX_SAMPLES * max(1, targets.shape[-2] * targets.shape[-1])
    if not (few and targets.is_cpu and settings.jacobian == "model" and structure.moving):
        return None
    if not nothing_traced() and any(_traced(value) for value in (targets, weights, initial) if value is not None):
        return None
    return float_tree(model)


class _Masks(NamedTuple):
    """What the checks of finiteness, the weights and the reach proof make of ``(N, T, 3)`` targets (samples first).

    Attributes:
        finite: ``(N, T)`` the tip's target is finite; counted: ``(N, T)`` its weight > 0; scaled: ``(N, T)`` the
            weights over their unit's largest (contiguous rows: the core's dot products round by the stride).
        valid: ``(N,)`` every counted tip's target finite; far: ``(N, T)`` the goal moved onto the far sphere;
            proven: ``(N, C)`` the unit has a tip proven out of reach; newton_rows: ``(N,)`` some unit of the target;
            hopeless: ``(N,)`` bools, every unit with joints of the target.
        within: every target finite and short of its reach (``_within_reach``); every_finite, every_valid: all of
            ``finite``, ``valid``; moved: some of ``far``; every_proven: all of ``proven``.
    """

    finite: np.ndarray
    counted: np.ndarray
    scaled: np.ndarray
    valid: np.ndarray
    far: np.ndarray
    proven: np.ndarray
    newton_rows: np.ndarray
    hopeless: tuple[bool, ...]
    within: bool
    every_finite: bool
    every_valid: bool
    moved: bool
    every_proven: bool


@functools.lru_cache(maxsize=64)
def _plain(count: int, tips: int, units: int) -> _Masks:
    """The ``_Masks`` of ``count`` targets of ``tips`` tips in ``units`` units, all finite and within reach, without
    weights: read-only masks that select every entry, kept."""
    everything, nothing = _constant((count, tips), True), _constant((count, tips), False)
    return _Masks(
        finite=everything,
        counted=everything,
        scaled=_constant((count, tips), 1.0),  # each unit's largest weight is 1: the scaled weights are the weights
        valid=_constant((count,), True),
        far=nothing,
        proven=_constant((count, units), False),
        newton_rows=_constant((count,), False),
        hopeless=(False,) * count,
        within=True,
        every_finite=True,
        every_valid=True,
        moved=False,
        every_proven=False,
    )


def _masks(given: np.ndarray, weights: Tensor | None, constants: _Constants, within: bool) -> tuple[_Masks, np.ndarray]:
    """The ``_Masks`` of targets ``given`` ``(N, T, 3)`` with ``weights`` ``(..., T)`` (None: every tip's 1), and the
    goals ``(N, T, 3)`` iterated: non-finite ones 0, those beyond the far sphere moved onto it (``lm._beyond_reach``);
    ``within``: ``_within_reach(given, constants)``."""
    count, tips = given.shape[:2]
    every_finite = within or all(map(math.isfinite, given.ravel().tolist()))  # (a few numbers: on floats)
    finite = _constant((count, tips), True) if every_finite else np.isfinite(given).all(-1)  # (N, T)
    if weights is None:  # each unit's largest weight is 1: the scaled weights are the weights
        counted, scaled = _constant((count, tips), True), _constant((count, tips), 1.0)
    else:
        weight = _floats(weights).reshape(count, tips)
        counted = weight > 0
        largest = _by_unit(weight, constants.tip_members)[:, constants.tip_unit]  # (N, T) each tip's unit's largest
        scaled = np.ascontiguousarray(np.where(largest > 0, weight / np.where(largest > 0, largest, 1.0), 0.0))
    valid = _constant((count,), True) if every_finite else (finite | ~counted).all(-1)  # (N,)
    goal = given
    far = _constant((count, tips), False)
    moved = False  # some goal moved onto the far sphere
    proven = _constant((count, constants.structure.units), False)  # (N, C)
    newton_rows = _constant((count,), False)  # the targets with a unit proven out of reach (N,)
    hopeless, every_proven = (False,) * count, False
    if not within:  # the reach proof (lm._beyond_reach), on Python floats (a few numbers)
        if not every_finite:
            goal = np.where(finite[..., None], given, 0.0)
        centers = constants.center_floats
        offsets = [
            [[x - a, y - b, z - c] for (x, y, z), (a, b, c) in zip(target, centers, strict=True)]
            for target in goal.tolist()
        ]
        reach_distance = _lengths(offsets)  # (N, T) each goal's distance from its chain's center
        beyond = [  # (N, T) a finite, counted target beyond its tip's reach limit
            [length > limit for length, limit in zip(lengths, constants.limit_floats, strict=True)]
            for lengths in reach_distance
        ]
        if not (every_finite and weights is None):  # some tip not finite or not counted
            usable = (finite & counted).tolist()
            beyond = [
                [out and flag for out, flag in zip(*pair, strict=True)] for pair in zip(usable, beyond, strict=True)
            ]
        if any(map(any, beyond)):
            proven_rows = [[any([row[tip] for tip in tips]) for tips in constants.unit_tips] for row in beyond]
            proven, newton_rows = np.array(proven_rows), np.array(list(map(any, proven_rows)))
            hopeless = tuple(all(row[: constants.joint_units]) for row in proven_rows)
            every_proven = all(map(all, proven_rows))
            far_rows = [
                [out and length > far for out, length, far in zip(row, lengths, constants.far_floats, strict=True)]
                for row, lengths in zip(beyond, reach_distance, strict=True)
            ]
            moved = any(map(any, far_rows))
            if moved:
                far = np.array(far_rows)
                shrink = np.where(far, constants.far / np.where(far, reach_distance, 1.0), 1.0)
                goal = constants.centers + (goal - constants.centers) * shrink[..., None]
    every_valid = every_finite or bool(valid.all())
    masks = _Masks(
        finite,
        counted,
        scaled,
        valid,
        far,
        proven,
        newton_rows,
        hopeless,
        within,
        every_finite,
        every_valid,
        moved,
        every_proven,
    )
    return masks, goal


def _start(initial: Tensor | None, constants: _Constants, count: int) -> tuple[np.ndarray, bool]:
    """The starts ``(N, D)`` of ``initial`` ``(..., D)`` (None: ``constants.middle``; a row with a non-finite entry
    gets it too), and whether every start is the caller's."""
    if initial is None:  # (the few-target path has at most FLOAT_MAX_SAMPLES targets)
        return constants.middles[:count], False
    start = _array(initial)
    start = start if start.ndim == 2 else start.reshape(count, len(constants.middle))
    if all(map(math.isfinite, start.ravel().tolist())):
        return start, True
    return np.where(np.isfinite(start).all(-1, keepdims=True), start, constants.middle), False


def _solve_few(
    model: KinematicTree,
    constants: _Constants,
    targets: Tensor,
    weights: Tensor | None,
    initial: Tensor | None,
    restarts: int,
    settings: DLSSettings,
) -> IKResult:
    """``lm.solve_checked`` of checked ``targets`` ``(..., T, 3)`` (at most ``FLOAT_MAX_SAMPLES``, on the CPU, no
    ``torch.func`` transform), ``weights`` ``(..., T)`` (None: every tip's 1) and ``initial`` ``(..., D)`` (or None)
    of ``model`` (its ``constants``) on NumPy floats. A mask that selects every target (all finite, none moved
    onto the far sphere) is not applied, nor are the restarts' tests run where every unit is solved: the one target
    of a tracking call pays for little more than its iteration."""
    structure, tree = constants.structure, constants.tree
    tolerance = constants.tolerance if settings.tolerance is None else settings.tolerance
    batch, dof, tips = targets.shape[:-2], model.dof, targets.shape[-2]
    count = math.prod(batch)
    given = _array(targets)
    given = given if given.ndim == 3 else given.reshape(count, tips, 3)
    within = _within_reach(given, constants)  # every target finite and short of its reach: a tracking call's one test
    if within and weights is None:
        masks, goal = _plain(count, tips, structure.units), given
    else:
        masks, goal = _masks(given, weights, constants, within)
    finite, counted, scaled, valid, far, proven, newton_rows, hopeless, _, every_finite, every_valid, moved, _ = masks
    start, warm = _start(initial, constants, count)
    # the joints: the core's answer for each valid target (from its start, which the core projects), 0 projected onto
    # the limits for the others
    theta = np.empty((count, dof)) if every_valid else np.where(valid[:, None], 0.0, constants.zero)
    core = _core_settings(settings, targets.dtype, constants, warm, False)
    newton = core if within else _core_settings(settings, targets.dtype, constants, warm, True)
    iterations = np.zeros(count, dtype=np.int32)
    distances = [[math.inf] * tips] * count  # each target's tips' distances from their goals (an invalid one's inf)
    solving = range(count) if every_valid else valid.nonzero()[0].tolist()
    unit_converged: dict[int, list[bool]] = {}  # each valid target's units with joints: converged (minimum or met)
    rounding = None if targets.dtype == torch.float64 else np.float32  # the joints returned in float32: measured there
    for row in solving:
        # a target whose every finger is proven out of reach meets no tolerance: without one, its iteration ends when
        # a step changes the cost by rounding (with one, a tip that moves closer by more than rounding goes on)
        term = tip_term(goal[row], scaled[row], tolerance, constants.group_unit)
        if hopeless[row]:
            term.tolerance = None
        steps = newton if newton_rows[row] else core  # as lm._first_run
        solution = solve_floats(
            tree, [term], start[row], constants.lower, constants.upper, constants.held, steps, constants.units
        )
        theta[row], iterations[row], reached = solution.theta, solution.iterations, solution.tips
        if rounding is not None:
            theta[row] = theta[row].astype(rounding)
            reached = tree.tips(theta[row])
        distances[row] = _distances(reached, goal[row])
        unit_converged[row] = solution.converged
    distance = np.array(distances) if count else np.zeros((0, tips))  # (N, T)
    if every_valid and not moved:  # the tips' distances are their errors
        tip_error = distance if every_finite else np.where(finite, distance, math.inf)
        error = np.maximum.reduce(_counted(tip_error, counted, weights), axis=-1, initial=0.0)
        errors = error.tolist()
        if max(errors, default=0.0) <= tolerance:  # every target SOLVED (its units too): none restarts
            status = np.array([_SOLVED] * count, dtype=np.int8)
            return _result(model, constants, targets, weights, theta, status, error, iterations, tip_error)
        if masks.every_proven:  # every unit of every target proven out of reach: none restarts (nor is a stall read)
            status = np.array([_SOLVED if value <= tolerance else _UNREACHABLE for value in errors], dtype=np.int8)
            return _result(model, constants, targets, weights, theta, status, error, iterations, tip_error)
    converged = np.ones((count, structure.units), dtype=bool)  # the tips that no joint moves: units of their own
    for row, units in unit_converged.items():
        converged[row, : constants.joint_units] = units
    rows = np.fromiter(unit_converged, dtype=np.int64, count=len(unit_converged))  # the valid targets
    unit_error = _by_unit(_counted(distance, counted, weights), constants.tip_members)  # (N, C)
    short = unit_error > tolerance
    stalled = converged & short & valid[:, None]
    unsolved = short & ~proven
    if restarts > 1 and settings.max_iterations and (unsolved if every_valid else unsolved[rows]).any():
        near = max(tolerance, NEAR_MINIMUM * (constants.extent or 0.0))
        at_limit = (theta <= constants.lower) | (theta >= constants.upper)
        bounded = _by_unit(at_limit * 1.0, constants.joint_members) > 0
        beside = stalled & ~bounded & (unit_error > _ROUNDED * tolerance) & (unit_error <= near)
        if (unsolved & ~beside)[rows].any():
            cost = np.where(constants.tip_members, (scaled * distance**2)[:, None, :], 0.0).sum(-1)
            theta[rows], distance[rows], stalled[rows], iterations[rows] = _restarted(
                model,
                structure,
                targets.dtype,
                (goal, scaled, counted, constants),
                (theta, distance, cost, unit_error, stalled, bounded, iterations),
                rows,
                settings,
                core,
                tolerance,
                restarts,
                proven,
                near,
            )
    if not every_valid or moved:  # invalid targets, moved goals: measured against the targets as given
        again = np.flatnonzero(~valid | far.any(-1))
        measured = np.stack([tree.tips(theta[row]) for row in again])
        distance[again] = _lengths((measured - given[again]).tolist())
    tip_error = distance if every_finite else np.where(finite, distance, math.inf)
    error = _counted(tip_error, counted, weights).max(-1, initial=0.0)
    if not every_valid:
        error = np.where(valid, error, math.inf)
    status = status_codes(np.logical_or.reduce(stalled, -1), newton_rows & valid, error <= tolerance, valid)
    return _result(model, constants, targets, weights, theta, status, error, iterations, tip_error)


def _restarted(
    model: KinematicTree,
    structure: Structure,
    dtype: torch.dtype,
    problem: tuple[np.ndarray, np.ndarray, np.ndarray, _Constants],
    first: tuple[np.ndarray, ...],
    rows: np.ndarray,
    settings: DLSSettings,
    core: LeastSquaresSettings,
    tolerance: float,
    restarts: int,
    proven: np.ndarray,
    near: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``lm._restart`` of the valid targets ``rows`` from the first start's outcome ``first`` (theta, distance, cost,
    error, stalled, bounded, iterations; samples first): their joints, tip distances, stalled units, iterations."""
    goal, scaled, counted, constants = problem

    def tensor(values: np.ndarray, kind: torch.dtype = dtype) -> Tensor:  # samples last
        return torch.from_numpy(np.ascontiguousarray(np.moveaxis(values[rows], 0, -1))).to(kind)

    theta, distance, cost, error, stalled, bounded, iterations = first
    best = _Outcome(
        tensor(theta),
        tensor(distance),
        tensor(cost),
        tensor(error),
        tensor(stalled, torch.bool),
        tensor(bounded, torch.bool),
        torch.from_numpy(iterations[rows]).to(torch.int32),
    )
    lower = torch.from_numpy(constants.lower).to(dtype)[:, None]
    upper = torch.from_numpy(constants.upper).to(dtype)[:, None]
    local = _Problem(tensor(goal), tensor(scaled), tensor(counted, torch.bool), lower, upper)
    proven_units = tensor(proven, torch.bool)
    best = _restart(model, local, structure, best, settings, core, tolerance, restarts, proven_units, near)
    return (
        best.theta.T.double().numpy(),
        best.distance.T.double().numpy(),
        best.stalled.T.numpy(),
        best.iterations.numpy(),
    )


def _result(
    model: KinematicTree,
    constants: _Constants,
    targets: Tensor,
    weights: Tensor | None,
    theta: np.ndarray,
    status: np.ndarray,
    error: np.ndarray,
    iterations: np.ndarray,
    tip_error: np.ndarray,
) -> IKResult:
    """The ``IKResult`` of the arrays (samples first), in the batch shape and dtype of ``targets``; the implicit
    gradient attached where the targets or the model's parameters require it. One tensor per field, each made from
    its array (``torch.from_numpy``; a float32 one cast): a tracking call's result costs little more than its six
    tensors."""
    batch, dtype = targets.shape[:-2], targets.dtype
    if len(batch) != 1:  # the arrays' samples in the targets' batch shape
        theta, tip_error = theta.reshape(*batch, theta.shape[-1]), tip_error.reshape(*batch, tip_error.shape[-1])
        status, error, iterations = status.reshape(batch), error.reshape(batch), iterations.reshape(batch)
    codes = torch.from_numpy(status)
    solved, error_tensor, tip_error_tensor = (
        torch.from_numpy(theta),
        torch.from_numpy(error),
        torch.from_numpy(tip_error),
    )
    if dtype != torch.float64:
        solved, error_tensor, tip_error_tensor = solved.to(dtype), error_tensor.to(dtype), tip_error_tensor.to(dtype)
    if (targets.requires_grad and torch.is_grad_enabled()) or (
        constants.parameters and tensors_need_gradient([targets, *constants.parameters])
    ):
        weights = _check_weights(None, targets) if weights is None else weights
        solved = attach_least_squares_gradient(model, solved, targets, weights, codes)
        joints = model.joints(solved)
    else:  # as model.joints, the joints' columns picked on NumPy (one conversion instead of a torch index)
        taken = torch.from_numpy(theta.take(constants.columns, -1))
        joints = torch.addcmul(constants.bias, constants.scale, taken if dtype == torch.float64 else taken.to(dtype))
    return IKResult(
        theta=solved,
        joints=joints,
        error=error_tensor,
        iterations=torch.from_numpy(iterations),
        status=codes,
        tip_error=tip_error_tensor,
    )
