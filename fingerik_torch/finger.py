"""The coupled finger and the hand as differentiable ``nn.Module``s (eqs 1-5, Sec. 7.2)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, cast

import torch
from torch import Tensor, nn

from . import kinematics, workspace
from ._checks import check_conversion, check_points, check_storage_dtype
from ._deprecation import warn_renamed
from .bounded import LowerBounded
from .spec import INDEX, LITTLE, MIDDLE, RING, FingerSpec, get_spec
from .tree.protocol import KinematicModel, PlanarClosedForm, implements
from .workspace.limits import distance_to_workspace

if TYPE_CHECKING:
    from .tree.tree import KinematicTree

__all__ = ["PlanarFingers", "CoupledFinger", "PlanarHand"]

_UNBOUNDED = (-math.inf, math.inf)
_REACHES_KEPT = 64
"""``PlanarFingers._kept_reach`` keeps the reach of this many fingers (all are dropped when it is reached)."""
_kept_reaches: dict[int, tuple[PlanarFingers, list[object], tuple[Tensor, Tensor]]] = {}


class Fixed(nn.Module):
    """A constant tensor held as a buffer, the non-learnable twin of ``LowerBounded``."""

    value: Tensor

    def __init__(self, value: Tensor) -> None:
        super().__init__()
        self.register_buffer("value", value)

    def forward(self) -> Tensor:
        return self.value


def _joint_limits(specs: Sequence[FingerSpec], dtype: torch.dtype) -> Tensor:
    """``(D, 2)``, D = 2 F: (lower, upper) of theta1 and theta2 of each finger in turn, +-inf where none."""
    rows = [row for spec in specs for row in (spec.limits or (_UNBOUNDED, _UNBOUNDED))]
    return torch.tensor(rows, dtype=dtype).reshape(2 * len(specs), 2)


@implements(KinematicModel, PlanarClosedForm)
class PlanarFingers(nn.Module):
    """Kinematics shared by one coupled finger and by F of them side by side: a ``KinematicModel`` with the
    paper's closed forms (``PlanarClosedForm``).

    ``event_shape`` is ``(2,)`` for a finger (``squeeze``), ``(F, 2)`` for a hand. The geometry has
    the shape of the fingers, ``lengths`` ``(*fingers, 3)`` and ``coupling`` ``(*fingers)``, and is
    cast to the dtype of each input, so a float64 finger serves float32 and float64 callers.

    Attributes:
        names: the F finger names.
        dof: D = 2 F independent joints, ``joint_names`` ``<name>_mcp`` and ``<name>_pip`` of each finger.
        full_joint_names: ``<name>_mcp``, ``<name>_pip`` and ``<name>_dip`` of each finger.
        tip_names: ``<name>_tip`` of each finger; ``link_names`` the links of ``to_tree()``.
        limits: ``(D, 2)`` (lower, upper) of theta1 and theta2 of each finger in turn, +-inf where none
            (``limits.reshape(*event_shape, 2)`` per finger).
    """

    event_shape: tuple[int, ...]
    limits: Tensor
    link_lengths: LowerBounded | Fixed
    joint_coupling: LowerBounded | Fixed

    def __init__(self, specs: Sequence[FingerSpec], learnable: bool, dtype: torch.dtype, squeeze: bool) -> None:
        super().__init__()
        check_storage_dtype(dtype)
        lengths = torch.tensor([spec.lengths for spec in specs], dtype=dtype)  # (F, 3)
        coupling = torch.tensor([spec.coupling for spec in specs], dtype=dtype)  # (F,)
        if squeeze:
            lengths, coupling = lengths[0], coupling[0]
        self.event_shape = (2,) if squeeze else (len(specs), 2)
        self.names = tuple(spec.name for spec in specs)
        self.dof = 2 * len(specs)
        self.joint_names = tuple(f"{name}_{joint}" for name in self.names for joint in ("mcp", "pip"))
        self.full_joint_names = tuple(f"{name}_{joint}" for name in self.names for joint in ("mcp", "pip", "dip"))
        self.tip_names = tuple(f"{name}_tip" for name in self.names)
        self._has_limits = tuple(spec.limits is not None for spec in specs)
        self.link_lengths = LowerBounded(lengths, 0.0) if learnable else Fixed(lengths)
        self.joint_coupling = LowerBounded(coupling, -1.0) if learnable else Fixed(coupling)
        self.register_buffer("limits", _joint_limits(specs, dtype))
        from .tree.fingers import HAND_ROOT, finger_links  # the tree descriptions load on first use

        fingers = [link for name in self.names for link in finger_links(name)]
        self.link_names = tuple(fingers if squeeze else [HAND_ROOT, *fingers])

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True) -> PlanarFingers:
        check_conversion(fn, type(self).__name__)  # .half() and .bfloat16() are refused like dtype=torch.float16
        return super()._apply(fn, recurse)

    # geometry ---------------------------------------------------------------------------------
    @property
    def lengths(self) -> Tensor:
        """``(*fingers, 3)`` link lengths (l1, l2, l3) in metres."""
        return self.link_lengths()

    @property
    def coupling(self) -> Tensor:
        """``(*fingers)`` coupling lambda of eq. 1."""
        return self.joint_coupling()

    @property
    def learnable(self) -> bool:
        return isinstance(self.link_lengths, LowerBounded)

    @property
    def device(self) -> torch.device:
        return self.limits.device

    def geometry(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """``(lengths, coupling)`` in ``like``'s dtype (differentiable when learnable)."""
        return self.lengths.to(like.dtype), self.coupling.to(like.dtype)

    def _finger_limits(self) -> Tensor:
        """``limits`` per finger, ``(*fingers, 2, 2)``: rows theta1, theta2, columns lower, upper."""
        return self.limits.reshape(*self.event_shape, 2)

    def check_theta(self, theta: object) -> Tensor:
        return check_points(theta, "theta", self.event_shape, "(theta1, theta2)", self.device)

    def check_targets(self, targets: object) -> Tensor:
        return check_points(targets, "targets", self.event_shape, "(x, y) in metres", self.device)

    # kinematics -------------------------------------------------------------------------------
    def forward(self, theta: Tensor) -> Tensor:
        """Fingertip ``(..., *event_shape)`` = (x_f, y_f) in metres for theta (theta1, theta2)."""
        theta = self.check_theta(theta)
        return kinematics.fingertip(theta, *self.geometry(theta))

    def jacobian(self, theta: Tensor) -> Tensor:
        """Analytic Jacobian ``(..., *event_shape[:-1], 2, 2)`` of the fingertip in theta."""
        theta = self.check_theta(theta)
        return kinematics.fingertip_jacobian(theta, *self.geometry(theta))

    def joints(self, theta: Tensor) -> Tensor:
        """Full joint vector ``(..., *event_shape[:-1], 3)`` = (theta1, theta2, theta3), eq. 4."""
        theta = self.check_theta(theta)
        return kinematics.joint_angles(theta, self.geometry(theta)[1])

    def posture(self, theta: Tensor) -> Tensor:
        """Posture theta_f ``(..., *event_shape[:-1])``, eq. 5."""
        theta = self.check_theta(theta)
        return kinematics.posture(theta, self.geometry(theta)[1])

    # workspace --------------------------------------------------------------------------------
    @property
    def theta2_max(self) -> Tensor:
        """The paper's theta2,max in radians, from its auxiliary equation (Sec. 7.2)."""
        return workspace.theta2_max(self.lengths, self.coupling)

    @property
    def theta2_singular(self) -> Tensor:
        """theta2* in radians: the first theta2 > 0 where det J = 0."""
        return workspace.theta2_singular(self.lengths, self.coupling)

    @property
    def reach(self) -> tuple[Tensor, Tensor]:
        """``(r_min, r_max)`` in metres: the distances the fingertip reaches with theta2 inside its limits
        (``workspace.theta2_domain``; without limits theta2 in [-pi, pi]), differentiable in the geometry."""
        return workspace.reach(self.lengths, self.coupling, limits=self._finger_limits())

    def geometry_values(self) -> list[object] | None:
        """What the limits and the geometry are made from, as Python values: their device and dtype and the entries
        of the limits and of each geometry module's own tensors (a ``Fixed`` buffer, a ``LowerBounded`` parameter),
        read directly (``nn.Module``'s attribute lookup costs more than a cache's test). Equal while those hold: a
        cache that compares it also sees a change made through ``.data``, which no version counter sees. None
        under a ``torch.func`` transform of them (nothing to keep)."""
        held = [self._buffers["limits"]]
        for name in ("link_lengths", "joint_coupling"):
            module = self._modules[name]
            assert module is not None
            held += [*module._parameters.values(), *module._buffers.values()]
        sources = cast("list[Tensor]", held)
        if any(map(torch._C._functorch.is_functorch_wrapped_tensor, sources)):
            return None
        return [str(sources[0].device), sources[0].dtype, *(source.tolist() for source in sources)]

    def _kept_reach(self) -> tuple[Tensor, Tensor]:
        """``reach`` without a graph, kept while ``geometry_values`` holds (``is_reachable`` decides by it: its
        workspace search costs milliseconds a call)."""
        values = self.geometry_values()
        if values is None:
            return self.reach  # under a ``torch.func`` transform of the geometry: not kept
        found = _kept_reaches.get(id(self))
        if found is not None and found[0] is self and found[1] == values:
            return found[2]
        if len(_kept_reaches) >= _REACHES_KEPT:
            _kept_reaches.clear()
        with torch.no_grad():
            reach = workspace.reach(self.lengths, self.coupling, limits=self._finger_limits())
        _kept_reaches[id(self)] = (self, values, reach)
        return reach

    def is_reachable(self, targets: Tensor, tolerance: float = 0.0) -> Tensor:
        """Boolean ``(..., *event_shape[:-1])``: the target lies within ``tolerance`` of the workspace inside the
        joint limits. That is r_min - tolerance <= abs(p) <= r_max + tolerance (``reach``, widened by 8 ulps of
        r_max for the rounding of a fingertip), and where theta1's limits leave less than a whole turn, also a
        solution inside them or a nearest point that near (``workspace.limits.distance_to_workspace``, as
        ``solve_exact`` decides UNREACHABLE).

        Non-finite targets are not reachable.
        """
        targets = self.check_targets(targets)
        r_min, r_max = (r.to(targets.dtype) for r in self._kept_reach())
        distance = torch.linalg.vector_norm(targets, dim=-1)
        slack = tolerance + 8.0 * torch.finfo(targets.dtype).eps * r_max  # the rounding of an FK output
        reachable = (distance >= r_min - slack) & (distance <= r_max + slack) & targets.isfinite().all(-1)
        lower, upper = self.limits[0::2].unbind(-1)  # theta1 of each finger
        if bool((upper - lower < 2.0 * math.pi).any()) and bool(reachable.any()):
            geometry = (self.lengths.reshape(-1, 3), self.coupling.reshape(-1), self.limits.reshape(-1, 2, 2))
            reachable &= distance_to_workspace(*geometry, targets) <= slack
        return reachable

    # the same finger as a tree -----------------------------------------------------------------
    def frames(self, theta: Tensor) -> Tensor:
        """Poses ``(..., L, 4, 4)`` of the links of ``to_tree()`` (``link_names``), for drawing: from a snapshot of
        the geometry, differentiable in theta only."""
        theta = self.check_theta(theta)
        batch = theta.shape[: theta.dim() - len(self.event_shape)]
        return self.to_tree().frames(theta.reshape(*batch, self.dof))

    def to_tree(self, learnable: bool = False) -> KinematicTree:
        """The equivalent ``KinematicTree`` (a snapshot of the current geometry), in 3-D.

        Its q is the angles flattened to ``(..., 2 F)`` (``joint_names``), its tips ``(..., F, 3)`` are
        the closed form's fingertips with z = 0: every finger's base sits at the origin, as in the closed form.
        """
        from .tree.fingers import finger_robot, hand_robot
        from .tree.tree import KinematicTree

        specs, source = [self._spec(finger) for finger in range(len(self.names))], f"{type(self).__name__}.to_tree()"
        robot = finger_robot(specs[0], source) if len(self.event_shape) == 1 else hand_robot(specs, 0.0, source)
        return KinematicTree(robot, learnable=learnable, dtype=self.limits.dtype).to(self.device)

    def _spec(self, finger: int) -> FingerSpec:
        """The current geometry of finger ``finger`` as a ``FingerSpec``."""
        lengths, coupling = self.lengths.detach().reshape(-1, 3)[finger], self.coupling.detach().reshape(-1)[finger]
        theta1, theta2 = self.limits.detach()[2 * finger : 2 * finger + 2].tolist()
        l1, l2, l3 = lengths.tolist()
        limits = ((theta1[0], theta1[1]), (theta2[0], theta2[1])) if self._has_limits[finger] else None
        return FingerSpec(self.names[finger], (l1, l2, l3), float(coupling), limits)


class CoupledFinger(PlanarFingers):
    """One planar finger with theta3 = lambda * theta2.

    Args:
        spec: a ``FingerSpec`` or a preset name (``"index"``, ``"middle"``, ``"ring"``, ``"little"``).
        learnable: hold the lengths and lambda as ``nn.Parameter``s (kept > 0 and > -1) instead
            of buffers, to calibrate the finger by gradient descent.
        dtype: storage dtype of the geometry; inputs of other floating dtypes are served too.

    Example:
        >>> finger = CoupledFinger(INDEX)
        >>> finger(torch.zeros(5, 2, dtype=torch.float64)).shape
        torch.Size([5, 2])
    """

    def __init__(self, spec: FingerSpec | str, learnable: bool = False, dtype: torch.dtype = torch.float64) -> None:
        super().__init__([get_spec(spec)], learnable, dtype, squeeze=True)

    def to_spec(self) -> FingerSpec:
        """The current geometry as a ``FingerSpec`` (after calibration, the learned values)."""
        return self._spec(0)

    def extra_repr(self) -> str:
        lengths = ", ".join(f"{v:.4g}" for v in self.lengths.tolist())
        return f"{self.names[0]!r}, lengths=({lengths}), coupling={float(self.coupling):.4g}"


class PlanarHand(PlanarFingers):
    """F coupled fingers batched over a finger dimension (default: the four of Table 1).

    ``hand(theta)`` maps ``(..., F, 2)`` angles to ``(..., F, 2)`` fingertips, and
    ``hand.jacobian(theta)`` gives ``(..., F, 2, 2)``. Arguments as for ``CoupledFinger``.
    """

    def __init__(
        self,
        specs: Sequence[FingerSpec | str] = (INDEX, MIDDLE, RING, LITTLE),
        learnable: bool = False,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        resolved = [get_spec(spec) for spec in specs]
        if not resolved:
            raise ValueError("PlanarHand needs at least one finger spec, got none")
        super().__init__(resolved, learnable, dtype, squeeze=False)

    def to_specs(self) -> list[FingerSpec]:
        """The current geometry of each finger as a ``FingerSpec``."""
        return [self._spec(finger) for finger in range(len(self.names))]

    def finger(self, name_or_index: str | int) -> CoupledFinger:
        """A stand-alone ``CoupledFinger`` with the current geometry of one finger (a copy)."""
        index = self.names.index(name_or_index) if isinstance(name_or_index, str) else name_or_index
        return CoupledFinger(self._spec(index), dtype=self.limits.dtype).to(self.device)

    def extra_repr(self) -> str:
        return f"fingers={self.names}"


_RENAMED = {"Hand": "PlanarHand", "CoupledChain": "PlanarFingers"}
"""Old public names kept for one release: each resolves to its new class with a DeprecationWarning."""


def __getattr__(name: str) -> type:
    if name in _RENAMED:
        warn_renamed(f"fingerik_torch.{name}", f"fingerik_torch.{_RENAMED[name]}")
        return globals()[_RENAMED[name]]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
