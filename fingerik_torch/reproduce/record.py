"""One finger's online run as numpy arrays, cut from a (batched) ``OnlineResult`` for the figures and tables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..finger import CoupledFinger
from ..kinematics import joint_angles
from ..learn.online import OnlineResult
from ..status import Status


@dataclass(frozen=True)
class FingerRun:
    """The run of one network on one finger. Lengths in metres, angles in radians, T targets, I iterations.

    targets ``(T, 2)``; iterations, status, accepted_at ``(T,)``; errors ``(T, 2)``; joints ``(T, 3)``:
    per target, as in ``OnlineResult``. Per iteration, up to the last acceptance: desired, actual,
    errors ``(I, 2)``, joints ``(I, 3)`` (theta1..theta3), learning_rate ``(I,)``.
    lengths (l1, l2, l3), coupling lambda, theta2_max, theta2_singular, reach (r_min, r_max): the finger.
    """

    name: str
    seed: int
    targets: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    accepted_at: np.ndarray
    errors: np.ndarray
    joints: np.ndarray
    desired: np.ndarray
    actual: np.ndarray
    trace_errors: np.ndarray
    trace_joints: np.ndarray
    learning_rate: np.ndarray
    lengths: tuple[float, float, float]
    coupling: float
    theta2_max: float
    theta2_singular: float
    reach: tuple[float, float]

    @property
    def solved(self) -> np.ndarray:
        """``(T,)`` bool: the target was accepted within the tolerance."""
        return self.status == int(Status.SOLVED)

    @property
    def status_names(self) -> list[str]:
        return [Status(int(code)).name for code in self.status]


def finger_run(result: OnlineResult, finger: CoupledFinger, seed: int, index: tuple[int, ...] = ()) -> FingerRun:
    """The run of network ``index`` (into the network dims of ``result``) on ``finger``."""
    pick: tuple[slice | int, ...] = (slice(None), *index)
    accepted_at = result.accepted_at[pick].cpu().numpy()
    end = int(accepted_at.max()) + 1 if accepted_at.size and accepted_at.max() >= 0 else 0
    trace_theta = result.trace_theta[pick][:end]
    targets = result.targets[pick].detach().cpu().numpy()
    desired = targets[result.trace_target[pick][:end].cpu().numpy()]  # (I, 2)
    trace_errors = result.trace_axis_errors[pick][:end].detach().cpu().numpy()
    lengths, coupling = finger.geometry(trace_theta)
    r_min, r_max = (float(r) for r in finger.reach)
    return FingerRun(
        name=finger.to_spec().name,
        seed=seed,
        targets=targets,
        iterations=result.iterations[pick].cpu().numpy(),
        status=result.status[pick].cpu().numpy(),
        accepted_at=accepted_at,
        errors=result.axis_errors[pick].detach().cpu().numpy(),
        joints=result.joints[pick].detach().cpu().numpy(),
        desired=desired,
        actual=desired - trace_errors,  # e = desired - actual, eqs 13-14
        trace_errors=trace_errors,
        trace_joints=joint_angles(trace_theta, coupling).detach().cpu().numpy(),
        learning_rate=result.trace_lr[pick][:end].detach().cpu().numpy(),
        lengths=tuple(float(length) for length in lengths),  # type: ignore[arg-type]
        coupling=float(coupling),
        theta2_max=float(finger.theta2_max),
        theta2_singular=float(finger.theta2_singular),
        reach=(r_min, r_max),
    )
