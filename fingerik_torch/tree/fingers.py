"""The paper's fingers as tree descriptions: a ``FingerSpec`` (or several, a hand) to a ``Robot``.

A paper finger is planar in the x-y plane of its base link: the MCP, PIP and DIP joints turn about z,
link i runs along +x of its joint frame with length l_i, and a fixed ``<name>_tip`` link sits l3 after
the DIP joint. The DIP joint mimics the PIP joint with multiplier lambda and offset 0 (eq. 1).
``CoupledFinger.to_tree`` builds its tree from these; ``fingerik_torch.urdf.write`` writes them as URDF.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..spec import INDEX, LITTLE, MIDDLE, RING, FingerSpec
from .description import Joint, Mimic, Robot

__all__ = ["FINGER_SPACING", "HAND_ROOT", "finger_links", "finger_robot", "hand_robot"]

FINGER_SPACING = 0.02
"""Distance in metres between neighbouring finger planes in ``hand_urdf`` (illustrative: the paper has no palm)."""

HAND_ROOT = "palm"
"""The root link of ``hand_robot``."""

_Z = (0.0, 0.0, 1.0)


def finger_links(name: str) -> list[str]:
    """The links of the finger ``name``, root first: ``<name>_base``, ``_proximal``, ``_intermediate``, ``_distal``
    and ``_tip``."""
    return [f"{name}_{part}" for part in ("base", "proximal", "intermediate", "distal", "tip")]


def _finger_parts(
    spec: FingerSpec, mount: str | None, mount_xyz: tuple[float, float, float]
) -> tuple[list[str], list[Joint]]:
    """Links and joints of ``spec`` below ``<name>_base``, hung from ``mount`` by a fixed joint if given."""
    name = spec.name
    l1, l2, l3 = spec.lengths
    unbounded = (-math.inf, math.inf)
    theta1_limits, theta2_limits = spec.limits or (unbounded, unbounded)
    lower3, upper3 = sorted(spec.coupling * v for v in theta2_limits)
    theta3_limits = (lower3, upper3) if spec.limits else unbounded
    links = finger_links(name)
    base, proximal, intermediate, distal, tip = links
    kind = "continuous" if spec.limits is None else "revolute"
    joints = [
        Joint(f"{name}_mcp", kind, base, proximal, axis=_Z, limits=theta1_limits),
        Joint(f"{name}_pip", kind, proximal, intermediate, (l1, 0.0, 0.0), axis=_Z, limits=theta2_limits),
        Joint(
            f"{name}_dip",
            kind,
            intermediate,
            distal,
            (l2, 0.0, 0.0),
            axis=_Z,
            limits=theta3_limits,
            mimic=Mimic(f"{name}_pip", spec.coupling, 0.0),  # eq. 1
        ),
        Joint(f"{name}_tip_joint", "fixed", distal, tip, (l3, 0.0, 0.0)),
    ]
    if mount is not None:
        joints.append(Joint(f"{name}_mount", "fixed", mount, base, mount_xyz))
    return links, joints


def finger_robot(spec: FingerSpec, source: str = "<finger_robot>") -> Robot:
    """One finger as a ``Robot``; its root link is ``<name>_base`` and its leaf ``<name>_tip``.

    Joints ``<name>_mcp``, ``<name>_pip`` and ``<name>_dip`` turn about z; the DIP joint mimics the PIP
    joint with multiplier lambda. With ``spec.limits`` the joints are revolute (the DIP limits are lambda
    times the PIP limits), without them continuous.
    """
    links, joints = _finger_parts(spec, None, (0.0, 0.0, 0.0))
    return Robot(spec.name, tuple(links), tuple(joints), source)


def hand_robot(
    specs: Sequence[FingerSpec] = (INDEX, MIDDLE, RING, LITTLE),
    spacing: float = FINGER_SPACING,
    source: str = "<hand_robot>",
) -> Robot:
    """A hand as a ``Robot``: link ``palm`` (``HAND_ROOT``) with one finger per spec as a branch.

    Finger i hangs from the palm by a fixed joint ``<name>_mount`` at z = -i * spacing, so the fingers
    move in parallel planes. ``load_urdf(path, tip_link="<name>_tip")`` roots the finger at its
    ``<name>_base`` link, so the fingertip is expressed relative to that finger's MCP joint, as in
    ``CoupledFinger``.
    """
    names = [spec.name for spec in specs]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"hand_urdf needs one or more fingers with distinct names, got {names}")
    links, joints = [HAND_ROOT], []
    for i, spec in enumerate(specs):
        parts, finger_joints = _finger_parts(spec, HAND_ROOT, (0.0, 0.0, -i * spacing))
        links += parts
        joints += finger_joints
    return Robot("hand", tuple(links), tuple(joints), source)
