"""``Retargeter``: human hand keypoints to the joints of a robot hand, online or for whole recordings.

Each frame minimizes an objective (``objective``: vectors, positions or DexPilot's) plus the temporal
term regularization * |q - q_previous|^2, inside the joint limits, with the bounded Levenberg-Marquardt
of ``fingerik_torch.solve.least_squares``. ``retarget`` takes ``(..., F, 21, 3)`` keypoints: the leading
axes are independent sequences, solved together.

* causal (``causal=True``, and ``step`` one frame at a time): frame f starts from frame f - 1's solution
  and its temporal term pulls toward it (dex-retargeting's semantics, batched over the sequences);
* offline (``causal=False``): every frame of every sequence at once, each started from the initial
  joints. With regularization 0 the frames are independent; otherwise the temporal term couples each
  frame to both neighbours and each sequence's cost,
  sum_f C_f(q_f) + regularization * sum_f |q_f - q_{f-1}|^2 (q_{-1} the initial joints), is minimized
  from the independent frames' joints by the same loop (``solve.least_squares_sequence``): each sequence
  one sample, its units the frames' units across all its frames, Newton steps on the exact Hessian
  (the frames' blocks, their robust groups' exact part included, and the temporal term's: block
  tridiagonal over the frames, ``solve.banded``), with the loop's damping per unit (brought down by at most
  ``SMOOTHING_DAMPING`` after an accepted step), acceptance on the true cost, active set at the limits and
  stopping tests (``LeastSquaresSettings``).

A frame with a non-finite keypoint that the objective reads (a dropped detection) holds the previous
frame's solution (the initial joints before the first) and is marked INVALID; the hysteresis of
DexPilot does not move on it.

``step`` without a gradient to carry, on the CPU, solves its frame on NumPy arrays (``online``), and so does
causal ``retarget`` of up to ``FLOAT_MAX_SAMPLES`` sequences, one after the other: the same terms and
iteration as ``solve_least_squares`` runs for a few samples, without torch's per-op overhead.

Gradients: ``theta`` carries the implicit gradient of the minimum with respect to the keypoints, a
learnable scaling and learnable coupling parameters. At a minimum the projected gradient of the cost
vanishes, G(theta*, x) = 0 on the free joints (those not on an active bound), so

    d theta*_free / d x = -(d^2 C / d theta_free^2)^-1 d^2 C / d theta_free d x,

with the exact Hessian of the cost (second derivatives of the kinematics included: the residuals do not
vanish at a retargeting minimum; ``least_squares.exact_derivatives``, by autograd on a learnable
model); held joints get none. In causal mode the
previous solution enters the temporal term, so the gradient also flows back through earlier frames.
Offline with regularization > 0 the same holds for each sequence's cost, with its block-tridiagonal
Hessian (``banded``) in place of the frames' own: the gradient of a frame's joints reaches every frame's
keypoints of the sequence; a sequence that did not converge gets none.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor, nn

from .._checks import nothing_traced
from ..solve import banded
from ..solve.implicit import attach_solution, tensors_need_gradient
from ..solve.least_squares import (
    FLOAT_MAX_SAMPLES,
    JointResidual,
    LeastSquaresSettings,
    LeastSquaresSolution,
    LinkResidual,
    SelectableTerm,
    Term,
    Units,
    exact_derivatives,
    problem_cost,
    solve_least_squares,
)
from ..solve.least_squares_curvature import TreeCurvature, tree_curvature
from ..solve.least_squares_sequence import Temporal, solve_sequences, temporal_band
from ..status import Status
from ..tree.tree import KinematicTree
from .config import DexConfig
from .frame import HANDS, check_hand_side
from .free_base import FREE_BASE_JOINTS, free_base_robot
from .objective import KEYPOINTS, Objective
from .online import FrameProblem, OnlineState, as_array, as_tensor

__all__ = [
    "FREE_BASE_JOINTS",
    "RETARGET_SETTINGS",
    "TRANSFORMS_REFUSED",
    "RetargetResult",
    "Retargeter",
    "free_base_robot",
]

RETARGET_SETTINGS = LeastSquaresSettings(cost_tolerance=1e-6, gradient_tolerance=1e-8)
"""A retargeter's solver settings where none are given: the solver's defaults but a frame stops when a step
changes its cost by at most 1e-6 of it (or its projected gradient is within 1e-8). From a warm start the
Newton steps converge quadratically: the solver's own 1e-10 and 1e-12 take one more step on most frames for
a change of the cost below 1e-9 of it. dex-retargeting's NLopt stops on an absolute change of the cost of
1e-6 (1e-5 for positions), 1e-5 to 1e-4 of a frame's cost. Keypoints the robot reaches are matched to about
1e-8 m (the gradient test; the cost test is relative), where the solver's defaults go on to rounding."""

SMOOTHING_DAMPING = 0.3
"""Offline smoothing: after an accepted step a sequence's damping shrinks by this factor at most (the settings'
``damping_decrease`` where larger): a sequence's step moves all its frames, and one that suits most of them can
still raise the cost of a few, so the damping comes down more gently than a frame's (16 sequences of 120 frames,
one thread, against 0.1: 1.04-1.39x the frames/s on the four benchmark configs, the same costs to 1e-6)."""
DERIVATIVE_BLOCK = 2048
"""Frames per block of ``exact_derivatives`` on the CPU: its intermediates (each frame's dense Jacobian and
Gauss-Newton rows) then stay in the cache (2.9x faster than one pass over 15,360 frames, hand16_vector)."""
TRANSFORMS_REFUSED = (
    "torch.func transforms (jacrev, jacfwd, jvp, grad, vmap) of retargeted joints are not supported: forward-mode "
    "derivatives are refused, and the implicit gradient is taken in reverse mode with torch.autograd (backward, "
    "torch.autograd.grad)"
)
_HAND_SPAN_LIMIT = 1.0
"""Metres: keypoints whose median frame spans more than this are refused (millimetres, most likely)."""


def _check_span(median: float) -> None:
    """Refuse keypoints whose frames span ``median`` (the median over the frames) more than ``_HAND_SPAN_LIMIT``."""
    if median > _HAND_SPAN_LIMIT:
        raise ValueError(
            f"keypoints span {median:.3g} (median over frames) between the keypoints the objective reads; a "
            f"human hand spans about 0.2 m: the keypoints must be in metres (were they given in millimetres?)"
        )


def _low_pass(current: Any, filtered: Any, alpha: float) -> Any:
    """The low-pass filter y <- y + alpha (theta - y): its output after ``current`` (a tensor or an array) from
    its last output ``filtered`` (None: the first frame, which passes, as every frame does with ``alpha`` 1)."""
    return current if filtered is None or alpha == 1.0 else filtered + alpha * (current - filtered)


@dataclass
class RetargetResult:
    """Robot joints for every frame of a batch of sequences ``(..., F)``.

    Attributes:
        theta: ``(..., F, D)`` the independent joints (``Retargeter.joint_names``), inside the limits (a
            mimic joint's own limits included); the low-pass filter's output where one is set (causal).
        joints: ``(..., F, n)`` every moving joint (``Retargeter.full_joint_names``) from ``theta``.
        cost: ``(..., F)`` the cost the solver reached at each frame, the temporal term included (offline smoothing:
            the frame's own cost plus regularization * |q_f - q_{f-1}|^2, summing to the sequence's cost).
        status: ``(..., F)`` int8 ``fingerik_torch.Status``: SOLVED (the iteration converged), NOT_CONVERGED
            (iteration cap), INVALID (a non-finite keypoint: the previous frame's joints held).
        iterations: ``(..., F)`` int32 solver steps.
    """

    theta: Tensor
    joints: Tensor
    cost: Tensor
    status: Tensor
    iterations: Tensor

    @property
    def valid(self) -> Tensor:
        """``(..., F)`` bool: the frame's keypoints were finite (status not INVALID)."""
        return self.status != Status.INVALID


def _link_tree(model: object, objective: Objective) -> KinematicTree:
    if not isinstance(model, KinematicTree):
        raise TypeError(f"model must be a KinematicTree (fingerik_torch.load_hand), got {type(model).__name__}")
    missing = [link for link in objective.links if link not in model.link_names]
    if missing:
        raise ValueError(
            f"the objective's links {missing} are not links of the model {model.name!r}; its links are "
            f"{list(model.link_names)}"
        )
    if not objective.free_base:
        return model.with_tips(objective.links)
    if model.learnable:
        raise ValueError("a free base on a learnable model is not supported: load the model with learnable=False")
    robot = free_base_robot(model.robot)
    tree = KinematicTree(robot, objective.links, None, False, model.limits.dtype)
    return tree.to(model.device)


class Retargeter(nn.Module):
    """Retarget human hand keypoints to a robot hand (module docstring).

    Args:
        model: the robot hand, a ``KinematicTree`` (``fingerik_torch.load_hand``) with any tips: the
            retargeter builds its own tree over ``objective.links`` from the same description.
        objective: a ``VectorObjective``, ``PositionObjective`` or ``DexPilotObjective``.
        regularization: the weight of every temporal term (dex-retargeting's ``normal_delta``); 0 switches
            them all off.
        low_pass_alpha: the output filter y <- y + alpha (theta - y) of causal retargeting and ``step``
            (1: no filter); the solver's warm start is the unfiltered solution.
        joints: the independent joints to solve for (dex-retargeting's ``target_joint_names``; default all);
            the others are held at their initial value.
        hand: the robot hand's side ("right", "left"; None: unknown): keypoints of the other hand warn
            (``frame.check_hand_side``).
        settings: ``LeastSquaresSettings`` (default ``RETARGET_SETTINGS``); ``options`` override its fields by
            name (unknown keys: ``TypeError``).

    Attributes:
        joint_names: the D independent joints of ``theta`` (a free base's first).
        full_joint_names: the n moving joints of ``joints``.
        model: the tree over the objective's links.
    """

    config: DexConfig  # the config read, on a retargeter from ``from_dex_config``
    held: Tensor  # (D,) bool buffer: the joints not in ``joints``

    def __init__(
        self,
        model: KinematicTree,
        objective: Objective,
        *,
        regularization: float = 4e-3,
        low_pass_alpha: float = 1.0,
        joints: Sequence[str] | None = None,
        hand: str | None = None,
        settings: LeastSquaresSettings | None = None,
        **options: Any,
    ) -> None:
        super().__init__()
        if hand not in (None, *HANDS):
            raise ValueError(f"hand must be one of {HANDS} or None, got {hand!r}")
        self.hand = hand
        if not isinstance(objective, Objective):
            raise TypeError(
                "objective must be a VectorObjective, PositionObjective or DexPilotObjective, "
                f"got {type(objective).__name__}"
            )
        if not (isinstance(regularization, (int, float)) and math.isfinite(regularization) and regularization >= 0):
            raise ValueError(f"regularization must be a finite number >= 0, got {regularization!r}")
        if not (isinstance(low_pass_alpha, (int, float)) and 0.0 < low_pass_alpha <= 1.0):
            raise ValueError(f"low_pass_alpha must be in (0, 1] (1: no filter), got {low_pass_alpha!r}")
        self.objective = objective
        self.model = _link_tree(model, objective)
        self.regularization = float(regularization)
        self.low_pass_alpha = float(low_pass_alpha)
        self.settings = LeastSquaresSettings.of(settings or RETARGET_SETTINGS, **options)
        self.joint_names, self.full_joint_names = self.model.joint_names, self.model.full_joint_names
        self.dof = self.model.dof
        if joints is None:
            held = [False] * self.dof
        else:
            unknown = [name for name in joints if name not in self.joint_names]
            if unknown or isinstance(joints, str):
                raise ValueError(
                    f"joints {unknown or joints!r} are not independent joints of the model; they are "
                    f"{list(self.joint_names)}"
                )
            held = [name not in joints for name in self.joint_names]
        self.register_buffer("held", torch.tensor(held, dtype=torch.bool, device=self.model.device))
        self.reset()

    @classmethod
    def from_dex_config(cls, path: Any, urdf_dir: Any = None, **overrides: Any) -> Retargeter:
        """A retargeter from a dex-retargeting YAML config (``fingerik_torch.retarget.config``)."""
        from . import config

        return config.from_dex_config(cls, path, urdf_dir, **overrides)

    # state ----------------------------------------------------------------------------------------
    @property
    def limits(self) -> Tensor:
        """``(D, 2)`` the limits of ``joint_names``."""
        return self.model.limits

    def reset(self) -> None:
        """Forget the online state of ``step``: the previous solution, the hysteresis, the filter."""
        self._online: OnlineState | None = None

    def _frame_problem(self, dtype: torch.dtype) -> FrameProblem | None:
        """``step``'s frame problem on arrays for keypoints of ``dtype`` (None: the float path does not serve it),
        kept for the last settings object, regularization, dtype and the limits' device and dtype."""
        limits = self.limits
        key = (dtype, self.regularization, limits.device, limits.dtype)
        kept = self.__dict__.get("_frame_problem_kept")  # (settings, key, problem): a plain attribute, not state
        if kept is None or kept[0] is not self.settings or kept[1] != key:
            kept = self.__dict__["_frame_problem_kept"] = (self.settings, key, FrameProblem.of(self, dtype))
        return kept[2]

    def default_initial(self, dtype: torch.dtype) -> Tensor:
        """``(D,)`` the middle of each joint's limits, 0 where one is infinite (projected onto the limits)."""
        limits = self.limits.to(dtype)
        lower, upper = limits[:, 0], limits[:, 1]
        middle = torch.where(lower.isfinite() & upper.isfinite(), 0.5 * (lower + upper), torch.zeros_like(lower))
        return torch.minimum(torch.maximum(middle, lower), upper)

    # checks ---------------------------------------------------------------------------------------
    def _check_keypoints(self, keypoints: object, name: str, frames: bool) -> Tensor:
        expected = f"(..., F, {KEYPOINTS}, 3)" if frames else f"({KEYPOINTS}, 3)"
        if isinstance(keypoints, np.ndarray):
            keypoints = torch.from_numpy(keypoints)
        if not isinstance(keypoints, Tensor):
            raise TypeError(
                f"{name} must be a torch.Tensor of shape {expected} in metres, got {type(keypoints).__name__}"
            )
        if keypoints.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"{name} must be float32 or float64, got {keypoints.dtype}")
        shape = tuple(keypoints.shape)
        if (frames and (len(shape) < 3 or shape[-2:] != (KEYPOINTS, 3))) or (not frames and shape != (KEYPOINTS, 3)):
            raise ValueError(
                f"{name} must have shape {expected}: {KEYPOINTS} MediaPipe hand keypoints (x, y, z) per frame, "
                f"got {shape}"
            )
        if keypoints.device != self.limits.device:
            raise ValueError(f"{name} is on {keypoints.device} but the retargeter is on {self.limits.device}")
        return keypoints

    def _used(self, keypoints: Tensor) -> Tensor:
        """``(..., K, 3)`` the keypoints the objective reads, detached."""
        index = getattr(self, "_used_index", None)  # kept from the last call (a plain attribute, not state)
        if index is None or index.device != keypoints.device:
            index = self._used_index = torch.tensor(self.objective.keypoints, dtype=torch.long, device=keypoints.device)
        return keypoints.detach().index_select(-2, index)

    def _valid(self, keypoints: Tensor) -> Tensor:
        """``(...)`` bool: every keypoint the objective reads is finite."""
        return self._used(keypoints).isfinite().flatten(-2).all(-1)

    def _check_units(self, keypoints: Tensor, valid: Tensor) -> None:
        used = self._used(keypoints)
        used = used[valid] if used.dim() > 2 else used[None]  # (M, K, 3)
        if used.shape[0] == 0:
            return
        low, high = torch.aminmax(used, dim=1)
        _check_span(float((high - low).norm(dim=-1).median()))  # of the frames' spans

    def _check_initial(self, initial: object, batch: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        shape = (*batch, self.dof)
        if initial is None:
            return self.default_initial(dtype).expand(shape)
        if not isinstance(initial, Tensor) or tuple(initial.shape) not in (shape, (self.dof,)):
            got = tuple(initial.shape) if isinstance(initial, Tensor) else type(initial).__name__
            raise ValueError(
                f"initial must be a tensor of shape {shape} or ({self.dof},): the joints {list(self.joint_names)} "
                f"before the first frame of each sequence, got {got}"
            )
        initial = initial.detach().to(device=self.limits.device, dtype=dtype)
        if not bool(initial.isfinite().all()):
            raise ValueError("initial must be finite")
        limits = self.limits.to(dtype)
        return torch.minimum(torch.maximum(initial, limits[:, 0]), limits[:, 1]).expand(shape)

    def _needs_gradient(self, keypoints: Tensor) -> bool:
        """Whether the joints must carry the implicit gradient; ``torch.func`` transforms are refused."""
        if not torch.is_grad_enabled() and nothing_traced():  # nothing can ask for a derivative
            return False
        tensors = [keypoints, *self.parameters()]
        if any(torch._C._functorch.is_functorch_wrapped_tensor(tensor) for tensor in tensors):
            raise NotImplementedError(TRANSFORMS_REFUSED)
        return tensors_need_gradient(tensors)

    # solving --------------------------------------------------------------------------------------
    def _solve(self, terms: list[Term], start: Tensor) -> LeastSquaresSolution:
        limits = self.limits.to(start.dtype)
        return solve_least_squares(
            self.model, terms, start, limits[:, 0], limits[:, 1], held=self.held, settings=self.settings
        )

    def _frame_terms(self, human: Tensor, valid: Tensor, state: Tensor | None, toward: Tensor | None) -> list[Term]:
        terms = self.objective.terms(human, valid, state)
        if toward is not None and self.regularization > 0.0:
            terms.append(JointResidual(toward, self.regularization * valid.to(human.dtype)))
        return terms

    def _cost_derivatives(self, terms: list[Term], theta: Tensor) -> tuple[Tensor, Tensor]:
        """The gradient ``(N, D)`` of the frames' costs at ``theta`` ``(N, D)``, with its graph to the keypoints and
        parameters, and their exact Hessian ``(N, D, D)`` (detached): by
        ``exact_derivatives`` where the tree's curvature applies (fixed couplings, link and joint terms), else by
        autograd, one pass per joint."""
        known = all(isinstance(term, (LinkResidual, JointResidual)) for term in terms)
        geometry = tree_curvature(self.model, theta) if known else None
        if geometry is not None:
            hessian = self._exact_hessian(geometry, terms, theta)
        theta = theta.detach().requires_grad_(True)
        with torch.enable_grad():
            cost = problem_cost(terms, self.model(theta), theta).sum()
            gradient = torch.autograd.grad(cost, theta, create_graph=True)[0]  # (N, D)
            if geometry is not None:
                return gradient, hessian
            rows = [
                torch.autograd.grad(gradient[:, j].sum(), theta, retain_graph=True, allow_unused=True)[0]
                for j in range(self.dof)
            ]
        hessian = torch.stack([torch.zeros_like(theta) if row is None else row for row in rows], 1).detach()
        return gradient, hessian

    def _exact_hessian(self, geometry: TreeCurvature, terms: list[Term], theta: Tensor) -> Tensor:
        """``exact_derivatives``' Hessian ``(N, D, D)`` at ``theta`` ``(N, D)``, on the CPU in blocks of
        ``DERIVATIVE_BLOCK`` frames; without a graph."""
        count = theta.shape[0]
        with torch.no_grad():
            if theta.device.type != "cpu" or count <= DERIVATIVE_BLOCK:
                return exact_derivatives(geometry, self.model, terms, theta)[2]
            parts = []
            for begin in range(0, count, DERIVATIVE_BLOCK):
                rows = torch.arange(begin, min(count, begin + DERIVATIVE_BLOCK), device=theta.device)
                block = [cast(SelectableTerm, term).select(rows) for term in terms]
                parts.append(exact_derivatives(geometry, self.model, block, theta[rows])[2])
        return torch.cat(parts)

    def _attach(self, terms: list[Term], solution: LeastSquaresSolution, keep: Tensor) -> Tensor:
        """``solution.theta`` with the implicit gradient (module docstring); frames not ``keep`` get none."""
        gradient, hessian = self._cost_derivatives(terms, solution.theta)
        theta = solution.theta
        free = (~solution.held & keep[:, None]).to(theta.dtype)  # (N, D)
        system = hessian * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free)
        rtol = torch.finfo(theta.dtype).eps ** 0.5
        inverse = torch.linalg.pinv(system, rtol=rtol, hermitian=True) * (free[:, :, None] * free[:, None, :])

        def adjoint(upstream: Tensor) -> Tensor:
            return -(inverse @ upstream[..., None])[..., 0]

        return attach_solution(gradient, solution.theta.detach(), adjoint)

    def _next_frame(
        self, human: Tensor, ok: Tensor, previous: Tensor, state: Tensor | None, gradient: bool
    ) -> tuple[Tensor, LeastSquaresSolution, Tensor | None]:
        """One causal frame of the sequences, keypoints ``(S, 21, 3)`` (finite), ``ok`` ``(S,)``: the joints ``(S, D)``
        (with the implicit gradient where ``gradient``), the solution and the objective's state after the frame."""
        state = self.objective.advance(human, ok, state)
        terms = self._frame_terms(human, ok, state, previous)
        solution = self._solve(terms, previous.detach())
        theta = self._attach(terms, solution, ok & solution.converged) if gradient else solution.theta
        return theta, solution, state

    def _attach_smoothed(
        self, terms: list[Term], solution: LeastSquaresSolution, start: Tensor, valid: Tensor
    ) -> Tensor:
        """``solution.theta`` of the smoothed sequences with the implicit gradient: the same as ``_attach`` with
        each sequence's Hessian (block tridiagonal, ``banded``) in place of the frames' own; a sequence that
        did not converge gets none."""
        count, frames = valid.shape
        shape = (count, frames, self.dof)
        gradient, hessian = self._cost_derivatives(terms, solution.theta)
        theta = solution.theta.view(shape)
        limits = self.limits.to(theta.dtype)
        total = gradient.detach().view(shape) + Temporal(start, self.regularization).gradient(theta)
        held = self.held | ((theta <= limits[:, 0]) & (total >= 0)) | ((theta >= limits[:, 1]) & (total <= 0))
        converged = solution.converged.view(count, frames).all(1)
        free = (~held & converged[:, None, None]).to(theta.dtype)
        units = Units.of(solution.unit.tolist(), theta.device)
        system = self._sequence_system(hessian.view(*shape, self.dof), free, units)

        def adjoint(upstream: Tensor) -> Tensor:
            return -(system.solve(upstream.view(shape) * free) * free).flatten(0, 1)

        return attach_solution(gradient, solution.theta.detach(), adjoint)

    def _causal(
        self, keypoints: Tensor, valid: Tensor, start: Tensor, state: Tensor | None, gradient: bool
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
        """Frame by frame over ``keypoints`` ``(S, F, 21, 3)``: joints ``(S, F, D)``, cost, status and
        iterations ``(S, F)``, and the objective's state after the last frame."""
        few = keypoints.shape[0] <= FLOAT_MAX_SAMPLES  # where ``solve_least_squares`` solves each on floats
        problem = self._frame_problem(keypoints.dtype) if few and not gradient else None
        if problem is not None:
            return self._causal_arrays(problem, keypoints, valid, start, state)
        previous, thetas, costs, statuses, iterations = start, [], [], [], []
        for frame in range(keypoints.shape[1]):
            ok = valid[:, frame]
            human = torch.where(ok[:, None, None], keypoints[:, frame], 0.0)
            theta, solution, state = self._next_frame(human, ok, previous, state, gradient)
            status = torch.where(solution.converged, Status.SOLVED, Status.NOT_CONVERGED).to(torch.int8)
            previous = torch.where(ok[:, None], theta, previous)
            thetas.append(previous)
            costs.append(solution.cost)
            statuses.append(torch.where(ok, status, Status.INVALID).to(torch.int8))
            iterations.append(solution.iterations)
        return (
            torch.stack(thetas, 1),
            torch.stack(costs, 1),
            torch.stack(statuses, 1),
            torch.stack(iterations, 1),
            state,
        )

    def _causal_arrays(
        self, problem: FrameProblem, keypoints: Tensor, valid: Tensor, start: Tensor, state: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
        """``_causal`` without a gradient on NumPy arrays (``online``), one sequence after the other as
        ``solve_least_squares`` solves a few: the same answers without torch ops per frame."""
        count, frames = valid.shape
        human, ok = keypoints.detach().numpy(), valid.numpy()
        theta = np.empty((count, frames, self.dof), dtype=problem.dtype)
        cost = np.zeros((count, frames), dtype=problem.dtype)  # an invalid frame: 0, as its weights are
        iterations = np.zeros((count, frames), dtype=np.int32)
        status = np.full((count, frames), Status.INVALID, dtype=np.int8)
        states = None if state is None else state.numpy().copy()
        for sequence in range(count):
            previous = start[sequence].numpy()
            hysteresis = None if states is None else states[sequence : sequence + 1]
            for frame in range(frames):
                if ok[sequence, frame]:
                    solution = problem.solve(human[sequence, frame], hysteresis, previous)
                    previous, hysteresis = solution.theta, solution.state
                    cost[sequence, frame], iterations[sequence, frame] = solution.cost, solution.iterations
                    status[sequence, frame] = Status.SOLVED if solution.converged else Status.NOT_CONVERGED
                theta[sequence, frame] = previous
            if states is not None and hysteresis is not None:
                states[sequence] = hysteresis[0]
        return (
            torch.from_numpy(theta),
            torch.from_numpy(cost),
            torch.from_numpy(status),
            torch.from_numpy(iterations),
            None if states is None else torch.from_numpy(states),
        )

    def _offline(
        self, keypoints: Tensor, valid: Tensor, start: Tensor, gradient: bool
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Every frame of ``keypoints`` ``(S, F, 21, 3)`` at once (module docstring)."""
        count, frames = keypoints.shape[:2]
        state = self.objective.state(count, keypoints.device)
        states = []
        if state is not None:  # the hysteresis depends on the human keypoints only: a scan over the frames
            for frame in range(frames):
                ok = valid[:, frame]
                state = self.objective.advance(torch.where(ok[:, None, None], keypoints[:, frame], 0.0), ok, state)
                states.append(cast(Tensor, state))  # an objective with a state keeps one
        flat_state = None if state is None else torch.stack(states, 1).flatten(0, 1)
        ok = valid.flatten()
        human = torch.where(ok[:, None, None], keypoints.flatten(0, 1), 0.0)
        initial = start[:, None].expand(count, frames, self.dof).flatten(0, 1)
        terms = self.objective.terms(human, ok, flat_state)
        solution = self._solve(terms, initial)
        if self.regularization > 0.0:
            solution = self._smoothed(terms, solution, start, valid)
            theta = self._attach_smoothed(terms, solution, start, valid) if gradient else solution.theta
        else:
            theta = self._attach(terms, solution, ok & solution.converged) if gradient else solution.theta
        converged = solution.converged.view(count, frames)
        theta = theta.view(count, frames, self.dof)
        # an invalid frame holds the last valid frame's joints (the initial ones before the first)
        index = torch.arange(frames, device=valid.device).expand(count, frames)
        last = torch.where(valid, index, -1).cummax(1).values  # (S, F)
        padded = torch.cat((start[:, None], theta), 1)
        theta = padded.gather(1, (last + 1)[..., None].expand(-1, -1, self.dof))
        status = torch.where(converged, Status.SOLVED, Status.NOT_CONVERGED).to(torch.int8)
        status = torch.where(valid, status, Status.INVALID).to(torch.int8)
        return theta, solution.cost.view(count, frames), status, solution.iterations.view(count, frames)

    def _smoothed(
        self, terms: list[Term], solution: LeastSquaresSolution, start: Tensor, valid: Tensor
    ) -> LeastSquaresSolution:
        """Each sequence's cost (the frames' costs and the temporal term) minimized from the independent frames'
        ``solution`` by ``solve_sequences`` (module docstring), frame by frame: each frame's cost its own plus its
        temporal term, its iterations the frame's and its sequence's, its sequence's convergence."""
        count, frames = valid.shape
        shape = (count, frames, self.dof)
        limits = self.limits.to(solution.theta.dtype)
        smoothed = solve_sequences(
            self.model,
            terms,
            solution.theta.view(shape),
            start,
            self.regularization,
            limits[:, 0],
            limits[:, 1],
            held=self.held,
            settings=replace(self.settings, damping_decrease=max(self.settings.damping_decrease, SMOOTHING_DAMPING)),
            units=solution.unit,
        )
        theta = smoothed.theta.view(shape)
        cost = self._sequence_cost(terms, theta, start)
        units = solution.unit_converged.shape[-1]
        return LeastSquaresSolution(
            theta.flatten(0, 1),
            cost.flatten(),
            (solution.iterations.view(count, frames) + smoothed.iterations[:, None]).flatten(),
            smoothed.converged[:, None].expand(count, frames).flatten(),
            smoothed.held.view(shape).flatten(0, 1),
            solution.unit,
            smoothed.converged[:, None, None].expand(count, frames, units).flatten(0, 1),
        )

    def _sequence_cost(self, terms: list[Term], theta: Tensor, start: Tensor) -> Tensor:
        """``(S, F)`` each frame's cost at ``theta`` ``(S, F, D)`` plus regularization * |q_f - q_{f-1}|^2
        (q_{-1} = ``start`` ``(S, D)``): a sequence's cost is their sum."""
        flat = theta.flatten(0, 1)
        data = problem_cost(terms, self.model(flat), flat).view(theta.shape[:2])
        return data + Temporal(start, self.regularization).cost(theta)

    def _sequence_system(
        self, hessian: Tensor, free: Tensor, units: Units
    ) -> banded.BlockTridiagonal | banded.UnitTridiagonal:
        """The factored Hessian of each sequence's cost from the frames' Hessians ``(S, F, D, D)`` and the temporal
        term's, on the ``free`` ``(S, F, D)`` joints (the identity on the others), unit by unit (``units``: no term
        couples them, the Hessian is zero between them; one unit: the whole band)."""
        edges, weight = temporal_band(self.regularization, free.shape[1], free)
        diagonal = hessian * (free[..., :, None] * free[..., None, :])
        diagonal = diagonal + torch.diag_embed(free * edges[:, None] + (1.0 - free))
        coupling = weight * free[:, :-1] * free[:, 1:]
        if units.count > 1:
            return banded.UnitTridiagonal.factor(diagonal, coupling, units.blocks)
        return banded.BlockTridiagonal.factor(diagonal, coupling)

    def _filter(self, theta: Tensor, filtered: Tensor | None) -> Tensor:
        """The low-pass filter over the frames of ``theta`` ``(S, F, D)``, from ``filtered`` ``(S, D)`` (None: the
        first frame)."""
        if self.low_pass_alpha == 1.0:
            return theta
        outputs = []
        for frame in range(theta.shape[1]):
            filtered = _low_pass(theta[:, frame], filtered, self.low_pass_alpha)
            outputs.append(filtered)
        return torch.stack(outputs, 1)

    # public ---------------------------------------------------------------------------------------
    def retarget(self, keypoints: Tensor, *, causal: bool = True, initial: Tensor | None = None) -> RetargetResult:
        """Joints for every frame of ``keypoints`` ``(..., F, 21, 3)`` (metres, operator frame).

        Args:
            keypoints: human hand keypoints; the leading axes are independent sequences.
            causal: frame by frame (True) or every frame at once (False): module docstring.
            initial: ``(..., D)`` or ``(D,)`` the joints before the first frame (default
                ``default_initial``): the first warm start and the first temporal term's target.

        Raises:
            TypeError / ValueError: keypoints that are not a float tensor of that shape, or that span
                more than a metre (millimetres); an ``initial`` of another shape.
        """
        keypoints = self._check_keypoints(keypoints, "keypoints", frames=True)
        batch, frames = tuple(keypoints.shape[:-3]), keypoints.shape[-3]
        valid = self._valid(keypoints)
        self._check_units(keypoints, valid)
        if self.hand is not None:
            check_hand_side(keypoints, self.hand)
        start = self._check_initial(initial, batch, keypoints.dtype).reshape(-1, self.dof)
        flat = keypoints.reshape(-1, frames, KEYPOINTS, 3)
        valid = valid.reshape(-1, frames)
        gradient = self._needs_gradient(keypoints)
        if causal:
            state = self.objective.state(flat.shape[0], flat.device)
            theta, cost, status, iterations, _ = self._causal(flat, valid, start, state, gradient)
            theta = self._filter(theta, None)
        else:
            theta, cost, status, iterations = self._offline(flat, valid, start, gradient)
        theta = theta.reshape(*batch, frames, self.dof)
        return RetargetResult(
            theta=theta,
            joints=self.model.joints(theta),
            cost=cost.reshape(*batch, frames),
            status=status.reshape(*batch, frames),
            iterations=iterations.reshape(*batch, frames),
        )

    def step(self, frame: Tensor) -> Tensor:
        """The joints ``(D,)`` for one frame ``(21, 3)``, warm-started from the previous call's solution and
        pulled toward it; the hysteresis and the low-pass filter keep their state (``reset`` clears it). A
        frame with a non-finite keypoint returns the previous output."""
        frame = self._check_keypoints(frame, "frame", frames=False)
        online = self._online
        first = online is None or online.dtype != frame.dtype
        if online is None or first:  # ``first`` holds ``online is None``; said again for the type checker
            initial = self.default_initial(frame.dtype)
            online = self._online = OnlineState(frame.dtype, initial, self.objective.state(1, frame.device), None)
        gradient = self._needs_gradient(frame)
        problem = None if gradient else self._frame_problem(frame.dtype)
        if problem is None:
            return self._step_tensors(frame, online, first, gradient)
        return self._step_arrays(frame, online, first, problem)

    def _step_tensors(self, frame: Tensor, online: OnlineState, first: bool, gradient: bool) -> Tensor:
        """``step`` on tensors, through ``solve_least_squares`` (with the implicit gradient where ``gradient``)."""
        human = frame[None]
        valid = self._valid(human)  # (1,)
        if not bool(valid[0]):
            return online.output()
        self._check_units(frame, valid[0])
        if first and self.hand is not None:
            check_hand_side(frame, self.hand)
        previous = as_tensor(online.previous)[None]
        hysteresis = None if online.hysteresis is None else as_tensor(online.hysteresis)
        theta, _, online.hysteresis = self._next_frame(human, valid, previous, hysteresis, gradient)
        online.previous = (theta if gradient else theta.detach())[0]
        filtered = None if online.filtered is None else as_tensor(online.filtered)[None]
        output = self._filter(theta[:, None], filtered)[:, 0]
        online.filtered = (output if gradient else output.detach())[0]
        return output[0]

    def _step_arrays(self, frame: Tensor, online: OnlineState, first: bool, problem: FrameProblem) -> Tensor:
        """``step`` on NumPy arrays (``online``): the same frame, state and answer as ``_step_tensors`` without a
        gradient; the state is left as arrays (a graph a previous frame left is dropped), the answer shares the
        filter's."""
        human = frame.detach().numpy()  # (21, 3)
        used = human.take(problem.used, 0)
        span = np.maximum.reduce(used, 0) - np.minimum.reduce(used, 0)  # NaN or inf where a keypoint is not finite
        squared = float(span.dot(span))
        if not squared <= _HAND_SPAN_LIMIT**2:  # one test passes a finite frame in metres; otherwise the diagnosis
            if not np.isfinite(used).all():
                return online.output()
            _check_span(math.sqrt(squared))
        if first and self.hand is not None:
            check_hand_side(frame, self.hand)
        hysteresis = None if online.hysteresis is None else as_array(online.hysteresis)
        solution = problem.solve(human, hysteresis, as_array(online.previous))
        filtered = None if online.filtered is None else as_array(online.filtered)
        output = _low_pass(solution.theta, filtered, self.low_pass_alpha)
        online.previous, online.hysteresis, online.filtered = solution.theta, solution.state, output
        return torch.from_numpy(output)
