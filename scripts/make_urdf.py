"""Regenerate the URDF files in models/: the paper's fingers and hand from the FingerSpec presets, two
test hands of this project's own design, and the robot hands of ``scripts/robot_hands.py`` (this project's
own designs with the structures of real hands: leap_like, allegro_like, shadow_like, inspire_like,
ability_like, svh_like).

python scripts/make_urdf.py              # writes models/*.urdf
python scripts/make_urdf.py --check      # exits 1 if any file differs from what would be written

``coupled_hand``: 12 revolute joints, 6 independent, in the style of the Inspire hand. Four fingers of two
joints, the second a <mimic> of the first with a multiplier and an offset; a thumb of four joints whose
yaw and pitch are independent and whose last two joints follow the pitch (a chain of mimics: the distal
joint mimics the intermediate one, which mimics the pitch); origins with rpy, axes not along z; the
mimic joints' limits narrow their leaders' ranges.

``hand16``: 16 revolute joints, no mimic, 4 fingertips, in the style of the Allegro and LEAP hands: three
fingers of a spread joint and three flexion joints, a thumb of four joints.

The numbers are illustrative (of the order of a human hand), not those of any product.
"""

from __future__ import annotations

import argparse
import math
import runpy
import sys
from pathlib import Path

from fingerik_torch.model.description import Joint, Mimic, Robot
from fingerik_torch.spec import PRESETS
from fingerik_torch.urdf import finger_urdf, hand_urdf, robot_urdf


def _unit(x: float, y: float, z: float) -> tuple[float, float, float]:
    norm = math.sqrt(x * x + y * y + z * z)
    return (x / norm, y / norm, z / norm)


def coupled_hand() -> Robot:
    """The Inspire-style coupled hand: 6 independent joints drive 12."""
    links = ["base_link", "palm"]
    joints = [Joint("palm_joint", "fixed", "base_link", "palm", (0.0, 0.0, 0.02), (0.0, 0.0, 0.1))]
    flexion = _unit(1.0, 0.0, 0.05)
    fingers = {  # name: (base xyz on the palm, base rpy, proximal length, intermediate length, multiplier, offset)
        "index": ((0.032, 0.004, 0.145), (0.05, -0.06, 0.0), 0.032, 0.034, 1.06, -0.045),
        "middle": ((0.011, 0.002, 0.148), (0.02, -0.02, 0.0), 0.033, 0.038, 1.08, -0.05),
        "ring": ((-0.010, 0.001, 0.144), (-0.02, 0.03, 0.0), 0.032, 0.035, 1.05, -0.04),
        "little": ((-0.031, 0.000, 0.138), (-0.05, 0.08, 0.0), 0.030, 0.028, 1.04, -0.035),
    }
    for name, (xyz, rpy, proximal, intermediate, multiplier, offset) in fingers.items():
        links += [f"{name}_proximal", f"{name}_intermediate", f"{name}_tip"]
        joints += [
            Joint(f"{name}_proximal_joint", "revolute", "palm", f"{name}_proximal", xyz, rpy, flexion, (0.0, 1.47)),
            Joint(
                f"{name}_intermediate_joint",
                "revolute",
                f"{name}_proximal",
                f"{name}_intermediate",
                (0.0, 0.004, proximal),
                (0.0, 0.0, 0.0),
                flexion,
                (-0.04, 1.55),
                Mimic(f"{name}_proximal_joint", multiplier, offset),
            ),
            Joint(f"{name}_tip_joint", "fixed", f"{name}_intermediate", f"{name}_tip", (0.0, 0.006, intermediate)),
        ]
    links += ["thumb_base", "thumb_proximal", "thumb_intermediate", "thumb_distal", "thumb_tip"]
    pitch = _unit(1.0, 0.1, 0.0)
    joints += [
        Joint("thumb_yaw_joint", "revolute", "palm", "thumb_base", (-0.027, 0.021, 0.069), (0.3, -0.4, 1.2),
              _unit(0.0, 0.6, 0.8), (-0.1, 1.3)),
        Joint("thumb_pitch_joint", "revolute", "thumb_base", "thumb_proximal", (0.012, 0.004, 0.018), (1.1, 0.0, 0.2),
              pitch, (0.0, 0.6)),
        Joint("thumb_intermediate_joint", "revolute", "thumb_proximal", "thumb_intermediate", (0.0, 0.002, 0.045),
              (0.0, 0.1, 0.0), pitch, (0.0, 0.8), Mimic("thumb_pitch_joint", 1.33, 0.0)),
        Joint("thumb_distal_joint", "revolute", "thumb_intermediate", "thumb_distal", (0.0, 0.0, 0.022),
              (0.0, 0.0, 0.0), pitch, (0.0, 1.2), Mimic("thumb_intermediate_joint", 0.5, 0.02)),
        Joint("thumb_tip_joint", "fixed", "thumb_distal", "thumb_tip", (0.0, 0.004, 0.021), (0.0, 0.0, 0.3)),
    ]  # fmt: skip
    return Robot("coupled_hand", tuple(links), tuple(joints), "coupled_hand")


def hand16() -> Robot:
    """The Allegro/LEAP-style hand: 16 independent joints, 4 tips."""
    links, joints = ["palm"], []
    spread, bend = (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)
    fingers = {  # name: (base xyz, base roll, link lengths from the spread joint on)
        "index": ((0.0, 0.045, 0.1), -0.09, (0.016, 0.052, 0.037, 0.028)),
        "middle": ((0.0, 0.0, 0.102), 0.0, (0.016, 0.055, 0.039, 0.028)),
        "ring": ((0.0, -0.045, 0.099), 0.09, (0.016, 0.051, 0.036, 0.027)),
    }
    limits = ((-0.5, 0.5), (-0.2, 1.6), (-0.17, 1.7), (-0.23, 1.6))
    for name, (xyz, roll, lengths) in fingers.items():
        parts = [f"{name}_{part}" for part in ("base", "proximal", "middle", "distal", "tip")]
        links += parts
        parents = ["palm", *parts[:3]]
        origins = [(xyz, (roll, 0.0, 0.0)), *(((0.0, 0.0, length), (0.0, 0.0, 0.0)) for length in lengths[:3])]
        for i, (parent, child, (origin, rpy)) in enumerate(zip(parents, parts[:4], origins, strict=True)):
            axis = spread if i == 0 else bend
            joints.append(Joint(f"{name}_joint_{i}", "revolute", parent, child, origin, rpy, axis, limits[i]))
        joints.append(Joint(f"{name}_tip_joint", "fixed", parts[3], parts[4], (0.0, 0.0, lengths[3])))
    thumb = [f"thumb_{part}" for part in ("base", "proximal", "middle", "distal", "tip")]
    links += thumb
    joints += [
        Joint("thumb_joint_0", "revolute", "palm", thumb[0], (0.018, 0.032, 0.025), (-0.7, 0.0, 0.2),
              (-1.0, 0.0, 0.0), (-0.3, 0.9)),
        Joint("thumb_joint_1", "revolute", thumb[0], thumb[1], (-0.027, 0.005, 0.0), (0.0, 0.0, 0.0), spread,
              (-0.1, 1.16)),
        Joint("thumb_joint_2", "revolute", thumb[1], thumb[2], (0.0, 0.0, 0.055), (0.0, 0.0, 0.0), bend, (-0.19, 1.64)),
        Joint("thumb_joint_3", "revolute", thumb[2], thumb[3], (0.0, 0.0, 0.051), (0.0, 0.0, 0.0), bend, (-0.16, 1.72)),
        Joint("thumb_tip_joint", "fixed", thumb[3], thumb[4], (0.0, 0.0, 0.042)),
    ]  # fmt: skip
    return Robot("hand16", tuple(links), tuple(joints), "hand16")


_TEST_HANDS_NOTE = (
    "Generated by scripts/make_urdf.py; do not edit. A test hand of fingerik_torch (illustrative numbers, no "
    "product's). Lengths in metres, angles in radians."
)


_ROBOT_HANDS_NOTE = (
    "Generated by scripts/make_urdf.py from scripts/robot_hands.py; do not edit. A robot hand of fingerik_torch's "
    "own design with the kinematic structure of the product it is named after (its joints, couplings and "
    "limits; the geometry is illustrative, of a human hand's size). Lengths in metres, angles in radians."
)


def model_files() -> dict[str, str]:
    """File name -> URDF text, for each preset finger, the paper's hand, the test hands and the robot hands."""
    files = {f"{name}.urdf": finger_urdf(spec) for name, spec in PRESETS.items()}
    files["hand.urdf"] = hand_urdf(tuple(PRESETS.values()))
    for robot in (coupled_hand(), hand16()):
        files[f"{robot.name}.urdf"] = robot_urdf(robot, _TEST_HANDS_NOTE)
    robot_hands = runpy.run_path(str(Path(__file__).with_name("robot_hands.py")))["ROBOT_HANDS"]
    for design in robot_hands:
        robot = design()
        files[f"{robot.name}.urdf"] = robot_urdf(robot, _ROBOT_HANDS_NOTE)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("models"), help="output folder (default: models)")
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    args = parser.parse_args(argv)
    stale = []
    for name, text in model_files().items():
        path = args.out / name
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
            continue
        args.out.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")
    if stale:
        print(f"stale, rerun scripts/make_urdf.py: {', '.join(stale)}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
