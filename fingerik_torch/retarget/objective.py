"""The retargeting objectives: what a robot hand's links should match in 21 human hand keypoints.

Each objective reads human keypoints ``(N, 21, 3)`` (MediaPipe order, metres, operator frame) and gives
the residual terms of ``fingerik_torch.solve.least_squares`` on the positions of its robot ``links`` (the
tips of the retargeter's tree, in the order of ``links``). The costs are dex-retargeting's:

* ``VectorObjective``: mean over the V vectors of SmoothL1_delta(|v_robot,i(q) - s v_human,i|), with
  v = p(task) - p(origin) and s the scaling factor;
* ``PositionObjective``: SmoothL1_delta of every coordinate of p_robot,i(q) - s p_human,i, averaged over
  the 3 V coordinates (``torch.nn.SmoothL1Loss`` of the positions);
* ``DexPilotObjective``: DexPilot's vectors (every fingertip pair, then the wrist to every fingertip),
  weighted sum / V, where a thumb-finger pair closer than ``project_dist`` is driven to a vector of length
  ``eta1`` along the human's (and two fingers both pinched by the thumb and within 3 cm to ``eta2``) until
  it opens past ``escape_dist``: a hysteresis kept in a per-sequence state.

The retargeter adds the temporal term regularization * |q - q_previous|^2 (``JointResidual``).

The per-frame quantities (``human_vectors``, ``targets``, ``advance``) are written once for torch tensors and
NumPy arrays alike (``_constants`` gives the objective's index and weight arrays in the keypoints' own kind
and dtype): ``terms`` wraps them in a ``LinkResidual`` for the batched solver (with their graph to the
keypoints and the scaling), and the online step reads them on arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor, nn

from ..solve.least_squares import LinkResidual, Term

__all__ = ["KEYPOINTS", "DexPilotObjective", "Objective", "PositionObjective", "VectorObjective"]

KEYPOINTS = 21
"""Human hand keypoints per frame (MediaPipe: 0 the wrist, 4 8 12 16 20 the fingertips)."""
_PAIR_REACH = 0.03
"""Metres within which two non-thumb fingertips both pinched by the thumb are drawn together (DexPilot)."""
_DIRECTION_EPS = 1e-6
"""Added to a human vector's length before it is normalised (DexPilot)."""


def _names(value: Sequence[str] | str, name: str) -> tuple[str, ...]:
    if isinstance(value, str) or not all(isinstance(item, str) for item in value):
        raise TypeError(f"{name} must be a sequence of link names (str), got {value!r}")
    if not value:
        raise ValueError(f"{name} must name at least one link")
    return tuple(value)


def _indices(value: object, name: str, shape: tuple[int, ...], meaning: str) -> Tensor:
    """``value`` as a long tensor of ``shape`` holding keypoint indices 0..20."""
    try:
        indices = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"{name} must be integers of shape {shape} ({meaning}), got {value!r}") from None
    whole = not indices.is_floating_point() or bool((indices == indices.round()).all())
    if indices.dtype == torch.bool or indices.is_complex() or not whole:
        raise TypeError(f"{name} must be integers of shape {shape} ({meaning}), got {indices.dtype}")
    if tuple(indices.shape) != shape:
        raise ValueError(f"{name} must have shape {shape} ({meaning}), got {tuple(indices.shape)}")
    indices = indices.long()
    if indices.numel() and not bool(((indices >= 0) & (indices < KEYPOINTS)).all()):
        raise ValueError(f"{name} must be keypoint indices in 0..{KEYPOINTS - 1}, got {indices.tolist()}")
    return indices


Array = Any
"""A ``torch.Tensor`` or a NumPy array: the per-frame quantities take either (``Objective._constants``)."""


def _backend(like: Array) -> Any:
    """The module whose functions act on ``like``: ``numpy`` for an array, ``torch`` for a tensor."""
    return np if isinstance(like, np.ndarray) else torch


def _norm(vectors: Array) -> Array:
    """``(...)`` the lengths of ``vectors`` ``(..., 3)``."""
    if isinstance(vectors, np.ndarray):
        return np.sqrt(np.add.reduce(vectors * vectors, -1))  # ndarray.sum without its Python wrapper
    return vectors.norm(dim=-1)


def _columns(values: Array, index: Array) -> Array:
    """``values[:, index]`` of ``values`` ``(N, K, ...)`` (for an array ``take``: a third of the cost of indexing)."""
    return values.take(index, 1) if isinstance(values, np.ndarray) else values[:, index]


def _vectors(human: Array, constants: SimpleNamespace) -> Array:
    """``(N, V, 3)`` the human vectors of ``human`` ``(N, 21, 3)`` between the keypoints ``constants.human_origin``
    and ``constants.human_task`` (``Objective._constants``)."""
    return _columns(human, constants.human_task) - _columns(human, constants.human_origin)


def _positive(value: float, name: str) -> float:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0.0 and value < float("inf")):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


class Objective(nn.Module):
    """What the objectives share: the robot ``links`` they read (the retargeter's tree is built over them,
    in this order), the human ``keypoints`` they read (a frame with one of them not finite is held), the
    scaling factor (a number, or an ``nn.Parameter`` to learn it) and ``free_base``.

    ``state(count)`` starts the per-sequence state (None where there is none), ``advance`` moves it by one
    frame, ``targets`` gives the targets and weights of a batch of frames and ``terms`` their residual terms.
    """

    links: tuple[str, ...]
    keypoints: tuple[int, ...]
    free_base: bool = False
    scaling: Tensor
    _constant_names: tuple[str, ...] = ()
    """The buffers that ``targets`` and ``advance`` read (besides ``scaling``)."""

    def _set_scaling(self, scaling: float | Tensor) -> None:
        if isinstance(scaling, nn.Parameter):
            self.scaling = scaling
        elif isinstance(scaling, Tensor):
            if scaling.numel() != 1 or not bool(scaling.detach().isfinite().all()):
                raise ValueError(f"scaling must be one finite number, got {scaling}")
            self.register_buffer("scaling", scaling.detach().reshape(()).double())
        else:
            self.register_buffer("scaling", torch.tensor(_positive(scaling, "scaling"), dtype=torch.float64))

    def _link_index(self, names: Sequence[str]) -> Tensor:
        return torch.tensor([self.links.index(name) for name in names], dtype=torch.long)

    def _constants(self, like: Array) -> SimpleNamespace:
        """The buffers ``_constant_names`` and ``scaling`` for keypoints ``like``: for a tensor the buffers, the
        floating ones (and the scaling, with its graph) in its dtype; for an array NumPy copies in its dtype
        (kept per dtype; the scaling read at every call)."""
        if isinstance(like, Tensor):
            values = {name: getattr(self, name) for name in self._constant_names}
            values = {name: v.to(like.dtype) if v.is_floating_point() else v for name, v in values.items()}
            return SimpleNamespace(**values, scaling=self.scaling.to(like.dtype))
        kept = self.__dict__.setdefault("_numpy_constants", {})  # a plain attribute, not module state
        found = kept.get(like.dtype)
        if found is None:
            found = kept[like.dtype] = SimpleNamespace()
            for name in self._constant_names:
                value = getattr(self, name).detach().cpu().numpy()
                setattr(found, name, value.astype(like.dtype) if value.dtype.kind == "f" else value)
        found.scaling = like.dtype.type(self.scaling.item())
        return found

    def state(self, count: int, device: torch.device) -> Tensor | None:
        """The state of ``count`` sequences before their first frame (None: the objective keeps none)."""
        return None

    def advance(self, human: Array, valid: Array, state: Array | None) -> Array | None:
        """The state after the frames ``human`` ``(N, 21, 3)``; frames not ``valid`` ``(N,)`` leave it (tensors
        or NumPy arrays)."""
        return state

    def targets(self, human: Array, state: Array | None) -> tuple[Array, Array]:
        """The targets ``(N, G, 3)`` and weights ``(N, G)`` (or ``(1, G)``: the same for every frame) of the
        residual groups of the frames ``human`` ``(N, 21, 3)`` (finite) in their ``state``, tensors or NumPy
        arrays as ``human``."""
        raise NotImplementedError

    def terms(self, human: Tensor, valid: Tensor, state: Tensor | None) -> list[Term]:
        """The residual terms of the frames ``human`` ``(N, 21, 3)`` (finite), ``valid`` ``(N,)`` (weight 0 if
        not) in their ``state``."""
        target, weight = self.targets(human, state)
        return [self._residual(target, weight * valid.to(human.dtype)[:, None])]

    def _residual(self, target: Tensor, weight: Tensor) -> LinkResidual:
        """The objective's ``LinkResidual`` with ``target`` ``(N, G, 3)`` and ``weight`` ``(N, G)``."""
        raise NotImplementedError


class VectorObjective(Objective):
    """Vectors between robot links against vectors between human keypoints (dex-retargeting's ``vector``).

    Args:
        origin_links, task_links: V robot links each: vector i runs from ``origin_links[i]`` to ``task_links[i]``.
        human_indices: ``(2, V)`` keypoint indices: row 0 the origin of each human vector, row 1 its end.
        scaling: s, robot size over human size (a number, or an ``nn.Parameter`` to learn it).
        huber_delta: delta of SmoothL1 in metres.
    """

    origin_index: Tensor
    task_index: Tensor
    human_origin: Tensor
    human_task: Tensor
    group_weight: Tensor
    _constant_names = ("human_origin", "human_task", "group_weight")

    def __init__(
        self,
        origin_links: Sequence[str],
        task_links: Sequence[str],
        human_indices: object,
        *,
        scaling: float | Tensor = 1.0,
        huber_delta: float = 0.02,
    ) -> None:
        super().__init__()
        origin, task = _names(origin_links, "origin_links"), _names(task_links, "task_links")
        if len(origin) != len(task):
            raise ValueError(
                f"origin_links and task_links must have the same length, got {len(origin)} and {len(task)}"
            )
        human = _indices(human_indices, "human_indices", (2, len(task)), "origin and task keypoint of each vector")
        self.links = tuple(dict.fromkeys(origin + task))
        self.keypoints = tuple(sorted(set(human.flatten().tolist())))
        self.huber_delta = _positive(huber_delta, "huber_delta")
        self._set_scaling(scaling)
        self.register_buffer("origin_index", self._link_index(origin))
        self.register_buffer("task_index", self._link_index(task))
        self.register_buffer("human_origin", human[0])
        self.register_buffer("human_task", human[1])
        weight = torch.full((len(task),), 1.0 / len(task), dtype=torch.float64)
        self.register_buffer("group_weight", weight, persistent=False)  # derived: not in the state dict

    def human_vectors(self, human: Array) -> Array:
        """``(N, V, 3)`` the human vectors."""
        return _vectors(human, self._constants(human))

    def targets(self, human: Array, state: Array | None) -> tuple[Array, Array]:
        constants = self._constants(human)
        return constants.scaling * _vectors(human, constants), constants.group_weight[None]

    def _residual(self, target: Tensor, weight: Tensor) -> LinkResidual:
        return LinkResidual(self.task_index, self.origin_index, target, weight, self.huber_delta)


class PositionObjective(Objective):
    """Robot link positions against human keypoint positions (dex-retargeting's ``position``).

    Args:
        links: V robot links.
        human_indices: ``(V,)`` the keypoint of each link.
        scaling: s, on the human positions.
        huber_delta: delta of SmoothL1 in metres, on each coordinate.
        free_base: prepend a 6-DoF free base (dex-retargeting's ``add_dummy_free_joint``: prismatic
            ``dummy_{x,y,z}_translation_joint`` then revolute ``dummy_{x,y,z}_rotation_joint``), for a hand
            flying in the keypoints' frame.
    """

    link_index: Tensor
    human_index: Tensor
    group_weight: Tensor
    _constant_names = ("human_index", "group_weight")

    def __init__(
        self,
        links: Sequence[str],
        human_indices: object,
        *,
        scaling: float | Tensor = 1.0,
        huber_delta: float = 0.02,
        free_base: bool = False,
    ) -> None:
        super().__init__()
        names = _names(links, "links")
        human = _indices(human_indices, "human_indices", (len(names),), "the keypoint of each link")
        self.links = tuple(dict.fromkeys(names))
        self.keypoints = tuple(sorted(set(human.tolist())))
        self.huber_delta = _positive(huber_delta, "huber_delta")
        self.free_base = bool(free_base)
        self._set_scaling(scaling)
        self.register_buffer("link_index", self._link_index(names))
        self.register_buffer("human_index", human)
        weight = torch.full((len(names),), 1.0 / (3 * len(names)), dtype=torch.float64)
        self.register_buffer("group_weight", weight, persistent=False)  # derived: not in the state dict

    def targets(self, human: Array, state: Array | None) -> tuple[Array, Array]:
        constants = self._constants(human)
        target = constants.scaling * _columns(human, constants.human_index)
        return target, constants.group_weight[None]

    def _residual(self, target: Tensor, weight: Tensor) -> LinkResidual:
        return LinkResidual(self.link_index, None, target, weight, self.huber_delta, per_coordinate=True)


class DexPilotObjective(Objective):
    """DexPilot's fingertip vectors with its pinch projection (dex-retargeting's ``DexPilot``).

    With the wrist as link 0 and the fingertips 1..n (thumb first), the vectors are every pair (i < j,
    from fingertip j to fingertip i: the n - 1 thumb pairs first) and then the wrist to each fingertip;
    the human's default are the same between keypoints 0, 4, 8, 12, 16 (4 times the link numbers).
    Weights: 1 per pair, 200 for a projected thumb pair and 400 for a projected finger pair, and
    n (n - 1) / 2 + n per wrist vector; the cost is their weighted sum of SmoothL1 / V.

    Args:
        finger_tip_links: 2 to 5 fingertip links, thumb first.
        wrist_link: the wrist link.
        human_indices: ``(2, V)`` keypoint indices of the vectors (default: 4 times the link numbers).
        scaling: s, on the vectors that are not projected.
        huber_delta: delta of SmoothL1 in metres (dex-retargeting's DexPilot default, 0.03).
        project_dist, escape_dist: a thumb pair's human distance below which it is projected and above
            which it is released (metres).
        eta1, eta2: the projected length of a thumb pair and of a finger pair (metres).
    """

    origin_index: Tensor
    task_index: Tensor
    human_origin: Tensor
    human_task: Tensor
    pair_first: Tensor
    pair_second: Tensor
    projected_weight: Tensor
    projected_length: Tensor
    wrist_weight: Tensor
    _constant_names = (
        "human_origin",
        "human_task",
        "pair_first",
        "pair_second",
        "projected_weight",
        "projected_length",
        "wrist_weight",
    )

    def __init__(
        self,
        finger_tip_links: Sequence[str],
        wrist_link: str,
        *,
        human_indices: object = None,
        scaling: float | Tensor = 1.0,
        huber_delta: float = 0.03,
        project_dist: float = 0.03,
        escape_dist: float = 0.05,
        eta1: float = 1e-4,
        eta2: float = 3e-2,
    ) -> None:
        super().__init__()
        tips = _names(finger_tip_links, "finger_tip_links")
        if not 2 <= len(tips) <= 5:
            raise ValueError(f"finger_tip_links must name 2 to 5 fingertips (thumb first), got {len(tips)}")
        if not isinstance(wrist_link, str):
            raise TypeError(f"wrist_link must be a link name (str), got {wrist_link!r}")
        fingers = len(tips)
        origin = [j for i in range(1, fingers) for j in range(i + 1, fingers + 1)] + [0] * fingers
        task = [i for i in range(1, fingers) for _ in range(i + 1, fingers + 1)] + list(range(1, fingers + 1))
        if human_indices is None:
            human_indices = [[4 * index for index in origin], [4 * index for index in task]]
        human = _indices(human_indices, "human_indices", (2, len(task)), "origin and task keypoint of each vector")
        names = (wrist_link, *tips)
        if len(set(names)) != len(names):
            raise ValueError(f"wrist_link and finger_tip_links must be distinct links, got {list(names)}")
        self.links = names
        self.keypoints = tuple(sorted(set(human.flatten().tolist())))
        self.fingers, self.pairs, self.thumb_pairs = fingers, fingers * (fingers - 1) // 2, fingers - 1
        self.huber_delta = _positive(huber_delta, "huber_delta")
        self.project_dist, self.escape_dist = (
            _positive(project_dist, "project_dist"),
            _positive(escape_dist, "escape_dist"),
        )
        if self.escape_dist < self.project_dist:
            raise ValueError(f"escape_dist ({escape_dist}) must be >= project_dist ({project_dist})")
        self.eta1, self.eta2 = _positive(eta1, "eta1"), _positive(eta2, "eta2")
        self._set_scaling(scaling)
        self.register_buffer("origin_index", torch.tensor(origin, dtype=torch.long))
        self.register_buffer("task_index", torch.tensor(task, dtype=torch.long))
        self.register_buffer("human_origin", human[0])
        self.register_buffer("human_task", human[1])
        # finger pair (a, b), 2 <= a < b <= n: the indices of the thumb pairs (1, a) and (1, b)
        first = [a - 2 for a in range(2, fingers) for _ in range(a + 1, fingers + 1)]
        second = [b - 2 for a in range(2, fingers) for b in range(a + 1, fingers + 1)]
        self.register_buffer("pair_first", torch.tensor(first, dtype=torch.long))
        self.register_buffer("pair_second", torch.tensor(second, dtype=torch.long))
        high = [200.0] * self.thumb_pairs + [400.0] * (self.pairs - self.thumb_pairs)
        self.register_buffer("projected_weight", torch.tensor(high, dtype=torch.float64))
        lengths = [eta1] * self.thumb_pairs + [eta2] * (self.pairs - self.thumb_pairs)
        self.register_buffer("projected_length", torch.tensor(lengths, dtype=torch.float64))
        wrist = torch.full((fingers,), float(self.pairs + fingers), dtype=torch.float64)
        self.register_buffer("wrist_weight", wrist, persistent=False)  # derived: not in the state dict

    def human_vectors(self, human: Array) -> Array:
        """``(N, V, 3)`` the human vectors (pairs first, then the wrist vectors)."""
        return _vectors(human, self._constants(human))

    def state(self, count: int, device: torch.device) -> Tensor:
        """``(count, P)`` bool: which fingertip pairs are projected (none at the start)."""
        return torch.zeros(count, self.pairs, dtype=torch.bool, device=device)

    def advance(self, human: Array, valid: Array, state: Array | None) -> Array:
        if isinstance(human, Tensor):
            human = human.detach()
        constants, xp = self._constants(human), _backend(human)
        distance = _norm(_vectors(human, constants)[:, : self.pairs])  # (N, P)
        state = cast(Array, state)  # this objective's state (``state``) is never None
        thumb = distance[:, : self.thumb_pairs]
        old = state[:, : self.thumb_pairs]
        pinched = (thumb < self.project_dist) | (old & ~(thumb > self.escape_dist))
        both = _columns(pinched, constants.pair_first) & _columns(pinched, constants.pair_second)
        fingers = both & (distance[:, self.thumb_pairs :] <= _PAIR_REACH)
        return xp.where(valid[:, None], xp.concatenate((pinched, fingers), axis=1), state)

    def targets(self, human: Array, state: Array | None) -> tuple[Array, Array]:
        state = cast(Array, state)  # this objective's state (``state``) is never None
        constants, xp = self._constants(human), _backend(human)
        vectors = _vectors(human, constants)  # (N, V, 3)
        pairs = vectors[:, : self.pairs]
        direction = pairs / (_norm(pairs)[..., None] + _DIRECTION_EPS)
        projected = direction * constants.projected_length[:, None]
        scaled = constants.scaling * vectors
        target = xp.concatenate(
            (xp.where(state[..., None], projected, scaled[:, : self.pairs]), scaled[:, self.pairs :]), axis=1
        )
        weight = xp.where(state, constants.projected_weight, 1.0)
        wrist = xp.ones_like(weight[:, :1]) * constants.wrist_weight  # (N, fingers)
        return target, xp.concatenate((weight, wrist), axis=1) * (1.0 / (self.pairs + self.fingers))  # / V

    def _residual(self, target: Tensor, weight: Tensor) -> LinkResidual:
        return LinkResidual(self.task_index, self.origin_index, target, weight, self.huber_delta)
