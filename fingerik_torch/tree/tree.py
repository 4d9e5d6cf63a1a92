"""``KinematicTree``: batched forward kinematics and Jacobians of any tree of links with coupled joints.

The constants (``layout``: each joint's origin with the fixed joints above it folded in, the Rodrigues
terms of its axis, the tips' offsets) are computed once in float64 from the file's numbers and kept as
buffers; a call in another dtype uses their casts, made once per dtype and kept until a buffer is replaced
or changed in place (``_derived``; never for a learnable coupling, composed at every call). Tips come
from nested matrix-vector products from each tip inward (``kernel.tips_inward``); the Jacobian by forward
mode along the same products (``kernel.tips_and_derivatives``), only in the independent joints that move
each tip, one pass per group of tips with the same path length and as many such joints; frames from
products depth by depth (``kernel.frames_by_depth``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import cast

import torch
from torch import Tensor, nn

from .._checks import check_conversion, check_points, check_storage_dtype
from . import kernel
from .coupling import Coupling, coupled_limits
from .description import Robot
from .layout import Layout
from .protocol import JacobianEntries, KinematicModel, implements

__all__ = ["KinematicTree", "default_tips"]

_TIP_BLOCK_BYTES = 2**17
"""Samples per block of ``forward`` on the CPU: this many bytes of one coordinate (2^15 float32, 2^14 float64)."""
_FRAME_BLOCK = 4096
"""Samples per block of ``jacobian`` and ``frames`` on the CPU (their intermediates hold each tip's derivatives,
every joint frame)."""


class _Level(nn.Module):
    """The joints ``start:end`` of one depth for ``kernel.frames_by_depth``: each one's parent index within the
    depth above ``(k,)`` (none at depth 1) and their Rodrigues columns, in the storage dtype."""

    parent: Tensor
    columns: Tensor

    def __init__(self, start: int, end: int, parent: Tensor, columns: Tensor) -> None:
        super().__init__()
        self.start, self.end = start, end
        self.register_buffer("parent", parent)
        self.register_buffer("columns", columns)


class _TipGroup(nn.Module):
    """The tips whose paths have the same length S_g and are moved by as many independent joints B_g
    (``kernel.tips_and_derivatives``): their slices of the tree's step constants, in the storage dtype.

    Attributes:
        joints: ``(T_g, B_g)`` long, the independent joints that move each tip.
        steps: ``(S_g, T_g)`` long, the joints on each tip's path.
        matrices, translations, slides: ``(S_g, T_g, 9, 3)``, ``(S_g, T_g, 3, 1)``, ``(S_g, T_g, 3, 1)``.
        offsets: ``(T_g, 3, 1)`` each tip's position in its frame.
    """

    joints: Tensor
    steps: Tensor
    matrices: Tensor
    translations: Tensor
    slides: Tensor
    offsets: Tensor

    def __init__(self, tree: KinematicTree, tips: Tensor, length: int, joints: Tensor) -> None:
        super().__init__()
        self.register_buffer("joints", joints)
        self.register_buffer("steps", tree.steps[:length, tips])
        self.register_buffer("matrices", tree.step_matrices[:length, tips])
        self.register_buffer("translations", tree.step_translations[:length, tips])
        self.register_buffer("slides", tree.step_slides[:length, tips])
        self.register_buffer("offsets", tree.tip_offsets[tips])


@implements(KinematicModel, JacobianEntries)
class KinematicTree(nn.Module):
    """A tree of links with revolute, continuous, prismatic and fixed joints, some coupled by ``<mimic>``.

    ``tree(q)`` maps the D independent joints q ``(..., D)`` (radians, metres for prismatic joints, in
    the order of ``joint_names``) to the T tip positions ``(..., T, 3)`` in metres in the root link's frame;
    ``tree.jacobian(q)`` gives ``(..., T, 3, D)``, ``tree.joints(q)`` the n moving joints ``(..., n)`` =
    A q + b (order ``full_joint_names``), ``tree.frames(q)`` all link poses ``(..., L, 4, 4)`` (order
    ``link_names``; ``link_parents`` names each one's parent link, None for the root). Any batch shape,
    float32 and float64 inputs whatever the storage dtype, CPU or CUDA (``.to()`` moves everything),
    differentiable (autograd, ``torch.func.jacrev``, ``torch.vmap``). Build one with
    ``fingerik_torch.load_hand``.

    Args:
        robot: the tree as read from a URDF (``fingerik_torch.urdf.read_urdf``) or built by hand.
        tips: links whose positions ``forward`` returns (default: the leaf links that end a branch of
            moving joints, ``default_tips``: not an IMU or ``ee_link`` fixed to the palm or the root).
        root: the link whose frame the positions are in (default: the robot's root); only the links
            below it are loaded.
        learnable: hold the mimic multipliers and offsets as ``nn.Parameter``s (``tree.coupling``).
        dtype: storage dtype of the constants (computed in float64 either way).

    Attributes:
        limits: ``(D, 2)`` (lower, upper) of the independent joints, +-inf where none; a mimic joint's own
            limits narrow its leader's range (through the file's multiplier and offset).
    """

    limits: Tensor
    coupling: Coupling
    levels: nn.ModuleList  # of _Level, by depth
    tip_groups: nn.ModuleList  # of _TipGroup
    prismatic: Tensor  # the constants of ``layout.KernelConstants``, in the storage dtype
    steps: Tensor
    step_matrices: Tensor
    step_translations: Tensor
    step_slides: Tensor
    tip_offsets: Tensor
    link_frame: Tensor
    link_rotations: Tensor
    link_offsets: Tensor
    tip_rows: Tensor  # (T 3,) long: the tip groups' rows back in tip order
    jacobian_entries: Tensor
    file_order: Tensor  # (n,) long: each of ``full_joint_names``' row in the layout

    def __init__(
        self,
        robot: Robot,
        tips: Sequence[str] | str | None = None,
        root: str | None = None,
        learnable: bool = False,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        check_storage_dtype(dtype)
        root = robot.root if root is None else root
        if root not in robot.links:
            robot.fail(f"root {root!r} is not a link of the file")
        below = set(robot.descendants(root))
        layout = Layout.of(robot, root)
        moving = [joint for joint in robot.joints if joint.name in layout.origin]  # file order
        self.name, self.root_name = robot.name, root
        self.robot = robot  # the description, to build trees over other tips (``with_tips``)
        self.link_names = tuple(link for link in robot.links if link in below)
        parents = {joint.child: joint.parent for joint in robot.joints}
        self.link_parents = tuple(None if link == root else parents[link] for link in self.link_names)
        self.full_joint_names = tuple(joint.name for joint in moving)
        self.joint_names = tuple(joint.name for joint in moving if joint.mimic is None)
        self.dof = len(self.joint_names)
        self.tip_names = _tips(robot, tips, self.link_names, layout)
        order = [joint.name for joint in layout.order]
        self.coupling = Coupling(robot, order, self.joint_names, learnable, dtype, padding=1)
        self.register_buffer("limits", coupled_limits(robot, moving, self.joint_names).to(dtype))
        constants = layout.constants(self.tip_names, self.link_names)
        self._has_prismatic = any(joint.kind == "prismatic" for joint in layout.order)
        self.levels = nn.ModuleList(
            _Level(start, end, parent, columns.to(dtype)) for start, end, parent, columns in constants.levels
        )
        self.register_buffer("prismatic", constants.prismatic.to(dtype))
        self.register_buffer("steps", constants.steps)
        self.register_buffer("step_matrices", constants.step_matrices.to(dtype))
        self.register_buffer("step_translations", constants.step_translations.to(dtype))
        self.register_buffer("step_slides", constants.step_slides.to(dtype))
        self.register_buffer("tip_offsets", constants.tip_offsets.to(dtype))
        self.register_buffer("link_frame", constants.link_frame)
        self.register_buffer("link_rotations", constants.link_rotations.to(dtype))
        self.register_buffer("link_offsets", constants.link_offsets.to(dtype))
        self._derived_values: dict[tuple[object, ...], tuple[tuple[int, ...], tuple[Tensor, ...], Tensor]] = {}
        groups = _tip_groups(self.coupling, self.steps)
        self.tip_groups = nn.ModuleList(_TipGroup(self, members, length, joints) for members, length, joints in groups)
        rows = [(members[:, None] * 3 + torch.arange(3)).flatten() for members, _, _ in groups]  # (T_g 3,) into (T 3)
        entries = [
            (row.view(-1, 3, 1) * self.dof + joints[:, None, :]).flatten()  # into (T 3 D)
            for row, (_, _, joints) in zip(rows, groups, strict=True)
        ]
        self.register_buffer("tip_rows", torch.cat(rows).argsort())  # the groups' tip rows back in tip order
        self.register_buffer("jacobian_entries", torch.cat(entries))
        self.register_buffer(
            "file_order", torch.tensor([layout.index[name] for name in self.full_joint_names], dtype=torch.long)
        )

    def with_tips(self, tips: Sequence[str] | str) -> KinematicTree:
        """A tree of the same description and root whose tips are ``tips`` (any links of this tree), in the same
        storage dtype and on the same device; a learnable coupling is shared with this tree, not copied."""
        tree = KinematicTree(self.robot, tips, self.root_name, self.learnable, self.limits.dtype).to(self.device)
        if self.learnable:
            tree.coupling = self.coupling
        return tree

    # kinematics ---------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.limits.device

    @property
    def learnable(self) -> bool:
        return self.coupling.learnable

    def check_q(self, q: object) -> Tensor:
        q = check_points(q, "q", (self.dof,), f"the independent joints {self.joint_names}", self.device)
        if q.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"q must be float32 or float64, got {q.dtype}")
        return q

    def _derived(self, key: tuple[object, ...], sources: tuple[Tensor, ...], build: Callable[[], Tensor]) -> Tensor:
        """``build()`` of ``sources``, kept under ``key`` until one of them is replaced (``.to()``, a new buffer)
        or changed in place (``load_state_dict``, ``copy_``: its version counter moves)."""
        try:
            stamp = tuple(value._version for value in sources)
        except RuntimeError:  # inference tensors keep no version counter: nothing to check a copy against
            return build()
        entry = self._derived_values.get(key)
        if entry is not None and entry[0] == stamp and all(a is b for a, b in zip(entry[1], sources, strict=True)):
            return entry[2]
        value = build()
        self._derived_values[key] = (stamp, sources, value)
        return value

    def _cast(self, value: Tensor, dtype: torch.dtype) -> Tensor:
        """The buffer ``value`` in ``dtype`` (itself in its own dtype, else a cast made once, kept while ``value``
        is: the entry holds it, so its id names no other tensor meanwhile)."""
        if value.dtype == dtype:
            return value
        return self._derived(("cast", id(value), dtype), (value,), lambda: value.to(dtype))

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True) -> KinematicTree:
        check_conversion(fn, "KinematicTree")  # .half() and .bfloat16() are refused like dtype=torch.float16
        self._derived_values.clear()  # the buffers are replaced: drop the casts of the old ones
        return super()._apply(fn, recurse)

    def _coupling(self, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
        """A ``(n + 1, D)`` (dense, for one matrix product per call), b and A's non-zero per row ``(n + 1,)``, the
        padding joint's zeros last, in ``dtype``: made once per dtype, or composed at every call when learnable."""

        def dense(scale: Tensor) -> Tensor:
            rows = torch.arange(scale.shape[0] - 1, device=scale.device)
            return scale.new_zeros(scale.shape[0], self.dof).index_put((rows, self.coupling.column[:-1]), scale[:-1])

        if self.learnable:
            scale, bias = (value.to(dtype) for value in self.coupling())
            return dense(scale), bias, scale
        scale, bias = (self._derived(("coupling", index, dtype), (value,), partial(value.to, dtype))
                       for index, value in enumerate(self.coupling()))  # fmt: skip
        return self._derived(("coupling matrix", dtype), (scale,), lambda: dense(scale)), bias, scale

    def _coefficients(self, group: _TipGroup, scale: Tensor) -> Tensor:
        """``(S, T_g, B_g)`` A_ji of the steps' joints j and the independent joints i of the tip group."""
        steps, joints, column = group.steps, group.joints, self.coupling.column

        def build() -> Tensor:
            return torch.where(column[steps][:, :, None] == joints, scale[steps][:, :, None], 0.0)

        if self.learnable:
            return build()
        return self._derived(("coefficients", id(group), scale.dtype), (scale, steps, joints), build)

    def _angles(self, flat: Tensor) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """For q ``(N, D)``: sin, 1 - cos and the prismatic displacement (or None) of the n + 1 joints
        ``(n + 1, N)`` (the last the padding joint), and A's non-zero per row ``(n + 1,)`` in q's dtype."""
        matrix, bias, scale = self._coupling(flat.dtype)
        q_full = torch.addmm(bias[:, None], matrix, flat.T)  # (n + 1, N): A q + b
        slide = q_full * self._cast(self.prismatic, flat.dtype)[:, None] if self._has_prismatic else None
        return torch.sin(q_full), 1.0 - torch.cos(q_full), slide, scale

    def _per_block(self, function: Callable[[Tensor], Tensor], q: Tensor, shape: tuple[int, ...], size: int) -> Tensor:
        """``function`` of q ``(..., D)`` flattened to ``(N, D)``, reshaped to ``(..., *shape)``; on the CPU in
        blocks of ``size`` samples whose intermediates stay in the cache (2-4x faster at N = 1e6)."""
        flat = q.reshape(math.prod(q.shape[:-1]), self.dof)
        if flat.device.type == "cpu" and flat.shape[0] > size:
            result = torch.cat([function(block) for block in flat.split(size)])
        else:
            result = function(flat)
        return result.reshape(*q.shape[:-1], *shape)

    def forward(self, q: Tensor) -> Tensor:
        """Tip positions ``(..., T, 3)`` in metres in the root link's frame."""
        q = self.check_q(q)
        return self._per_block(self._tips, q, (len(self.tip_names), 3), _TIP_BLOCK_BYTES // q.element_size())

    def jacobian(self, q: Tensor) -> Tensor:
        """Analytic Jacobian ``(..., T, 3, D)`` = J_full(A q + b) A."""
        shape = (len(self.tip_names), 3, self.dof)
        return self._per_block(self._jacobian, self.check_q(q), shape, _FRAME_BLOCK)

    def tips_and_entries(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``forward(q)`` ``(..., T, 3)`` and the Jacobian's entries ``(..., E)`` at ``jacobian_entries`` (those
        that are not structurally zero) from one pass, as views of samples-last storage: what ``solve_dls``
        reads without a copy (``protocol.JacobianEntries``)."""
        q = self.check_q(q)
        tips, entries = self._tips_and_entries(q.reshape(math.prod(q.shape[:-1]), self.dof))
        batch = q.shape[:-1]
        return tips.T.reshape(*batch, len(self.tip_names), 3), entries.T.reshape(*batch, entries.shape[0])

    def frames(self, q: Tensor) -> Tensor:
        """Poses ``(..., L, 4, 4)`` of all links in the root link's frame, in the order of ``link_names``."""
        return self._per_block(self._frames, self.check_q(q), (len(self.link_names), 4, 4), _FRAME_BLOCK)

    def joint_frames(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """World rotations ``(n + 1, 3, 3, N)`` and positions ``(n + 1, 3, N)`` of the joint frames at q ``(N, D)``,
        samples last, the moving joints in ``file_order``'s rows (each depth after the one above) and the root
        last: one ``kernel.frames_by_depth`` pass, without the links' poses."""
        sin, versine, slide, _ = self._angles(self.check_q(q))
        dtype = sin.dtype
        levels = [(level.start, level.end, level.parent, self._cast(level.columns, dtype)) for level in self._depths()]
        return kernel.frames_by_depth(sin, versine, slide, levels)

    def joints(self, q: Tensor) -> Tensor:
        """The moving joints ``(..., n)`` = A q + b, in the order of ``full_joint_names``."""
        q = self.check_q(q)
        scale, bias = (value.to(q.dtype)[self.file_order] for value in self.coupling())
        return torch.addcmul(bias, scale, q[..., self.coupling.column[self.file_order]])

    def _groups(self) -> list[_TipGroup]:
        return cast("list[_TipGroup]", list(self.tip_groups))

    def _depths(self) -> list[_Level]:
        return cast("list[_Level]", list(self.levels))

    def _tips(self, flat: Tensor) -> Tensor:
        return self._tips_at(*self._angles(flat)[:3]).permute(2, 0, 1)

    def _tips_at(self, sin: Tensor, versine: Tensor, slide: Tensor | None) -> Tensor:
        """Tip positions ``(T, 3, N)`` from the joints' sin, 1 - cos and displacements ``(n + 1, N)``."""
        dtype = sin.dtype
        return kernel.tips_inward(
            sin,
            versine,
            slide,
            self.steps,
            self._cast(self.step_matrices, dtype),
            self._cast(self.step_translations, dtype),
            self._cast(self.step_slides, dtype),
            self._cast(self.tip_offsets, dtype),
        )

    def _tips_and_entries(self, flat: Tensor) -> tuple[Tensor, Tensor]:
        """Tips ``(T 3, N)`` and the Jacobian's entries ``(E, N)``, samples last, in one forward-mode pass per
        group of tips with paths of the same length moved by as many independent joints (no padding)."""
        sin, versine, slide, scale = self._angles(flat)
        dtype, tips, entries = flat.dtype, [], []
        for group in self._groups():
            group_tips, derivatives = kernel.tips_and_derivatives(
                sin,
                versine,
                slide,
                group.steps,
                self._cast(group.matrices, dtype),
                self._cast(group.translations, dtype),
                self._cast(group.slides, dtype),
                self._cast(group.offsets, dtype),
                self._coefficients(group, scale),  # (S, T_g, B_g): A_ji
            )  # (T_g, 3, N), (T_g, 3, B_g, N)
            tips.append(group_tips.flatten(0, 1))
            entries.append(derivatives.flatten(0, 2))
        return torch.cat(tips).index_select(0, self.tip_rows), torch.cat(entries)

    def _jacobian(self, flat: Tensor) -> Tensor:
        entries = self._tips_and_entries(flat)[1]
        jacobian = entries.new_zeros(len(self.tip_names) * 3 * self.dof, flat.shape[0])
        jacobian = jacobian.index_copy(0, self.jacobian_entries, entries)  # (T 3 D, N)
        return jacobian.T.reshape(flat.shape[0], len(self.tip_names), 3, self.dof)

    def _frames(self, flat: Tensor) -> Tensor:
        dtype = flat.dtype
        rotations, positions = self.joint_frames(flat)
        rotation = torch.einsum("limn,lmj->lijn", rotations[self.link_frame], self.link_rotations.to(dtype))
        position = kernel.points(rotations, positions, self.link_frame, self.link_offsets.to(dtype))  # (L, 3, N)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype, device=flat.device)[None, None, :, None]
        bottom = bottom.expand(len(self.link_names), 1, 4, position.shape[-1])
        poses = torch.cat((torch.cat((rotation, position[:, :, None]), dim=2), bottom), dim=1)  # (L, 4, 4, N)
        return poses.permute(3, 0, 1, 2)

    def extra_repr(self) -> str:
        return (
            f"{self.name!r}, dof={self.dof}, joints={len(self.full_joint_names)}, tips={self.tip_names}, "
            f"learnable={self.learnable}"
        )


def _tip_groups(coupling: Coupling, steps: Tensor) -> list[tuple[Tensor, int, Tensor]]:
    """The tips grouped by (joints on the path, independent joints moving them): each group's tips ``(T_g,)``,
    its path length S_g and each tip's independent joints ``(T_g, B_g)`` (the columns of A's non-zeros on its
    path)."""
    padding = coupling.column.shape[0] - 1
    column = coupling.column.tolist()
    groups: dict[tuple[int, int], list[tuple[int, list[int]]]] = {}
    for tip, path in enumerate(steps.T.tolist()):
        path = [joint for joint in path if joint != padding]
        joints = sorted({column[joint] for joint in path})
        groups.setdefault((len(path), len(joints)), []).append((tip, joints))
    return [
        (
            torch.tensor([tip for tip, _ in members], dtype=torch.long),
            length,
            torch.tensor([joints for _, joints in members], dtype=torch.long).reshape(len(members), width),
        )
        for (length, width), members in groups.items()
    ]


def _tips(robot: Robot, tips: object, links: Sequence[str], layout: Layout) -> tuple[str, ...]:
    """The tips named, else the default: the leaf links that end a branch of moving joints (see ``default_tips``)."""
    if tips is None:
        return default_tips(robot, links, layout)
    if isinstance(tips, str):
        tips = (tips,)
    elif isinstance(tips, Sequence) and all(isinstance(link, str) for link in tips):
        tips = tuple(tips)
    else:
        raise TypeError(f"tips must be a link name or a sequence of link names (or None for the default), got {tips!r}")
    if not tips:
        robot.fail("tips is empty; name one or more links (or None for the default, the fingertips)")
    for link in tips:
        if link not in links:
            robot.fail(f"tip {link!r} is not a link of the loaded tree; the links are {list(links)}")
    if len(set(tips)) != len(tips):
        robot.fail(f"tips must be distinct, got {list(tips)}")
    return tips


def default_tips(robot: Robot, links: Sequence[str], layout: Layout) -> tuple[str, ...]:
    """The leaf links (of ``links``, in their order) that end a branch of moving joints.

    A leaf fixed to a body that carries moving joints of its own (an IMU or an ``ee_link`` on the palm,
    the forearm or the root, beside the fingers) is no tip; where no leaf is left (a tree without moving
    joints), the leaves are the tips.
    """
    leaves = set(robot.leaves())
    carrying = {frame for frame, _ in layout.origin.values()}  # the frames that moving joints hang from
    ends = tuple(link for link in links if link in leaves and layout.placement[link][0] not in carrying)
    return ends or tuple(link for link in links if link in leaves)
