"""``fingerik demo``: FK, the Jacobian and the workspace of each preset finger."""

from __future__ import annotations

import argparse
import math

import torch

from ..finger import CoupledFinger
from ..spec import PRESETS


def run(args: argparse.Namespace) -> int:
    """Print FK, the Jacobian and the workspace of each preset finger."""
    theta = torch.tensor([math.radians(args.theta1), math.radians(args.theta2)], dtype=torch.float64)
    print(f"theta = ({args.theta1:g}, {args.theta2:g}) deg")
    for spec in PRESETS.values():
        finger = CoupledFinger(spec)
        tip, jacobian = finger(theta) * 1e3, finger.jacobian(theta) * 1e3
        r_min, r_max = (1e3 * float(r) for r in finger.reach)
        theta3 = math.degrees(finger.joints(theta)[2])
        rows = ", ".join(f"[{row[0]:8.3f}, {row[1]:8.3f}]" for row in jacobian.tolist())
        print(
            f"{spec.name:>6}: tip = ({tip[0]:8.3f}, {tip[1]:8.3f}) mm, theta3 = {theta3:6.2f} deg, J = [{rows}] mm/rad"
        )
        print(
            f"{'':>6}  theta2,max = {math.degrees(finger.theta2_max):.2f} deg, theta2* = "
            f"{math.degrees(finger.theta2_singular):.2f} deg, reach = [{r_min:.2f}, {r_max:.2f}] mm"
        )
    return 0


def add_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("demo", help="print FK, Jacobian and workspace of the four fingers")
    parser.add_argument("--theta1", type=float, default=20.0, help="MCP angle in degrees")
    parser.add_argument("--theta2", type=float, default=45.0, help="PIP angle in degrees")
    parser.set_defaults(run=run)
