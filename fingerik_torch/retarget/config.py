"""dex-retargeting's YAML configs: read, checked and built into a ``Retargeter``.

The format as dex-retargeting publishes it (``RetargetingConfig``): one top-level key ``retargeting:``
holding

* ``type``: ``vector``, ``position`` or ``DexPilot`` (any case);
* ``urdf_path``: the robot's URDF, relative to ``urdf_dir``;
* vector: ``target_origin_link_names``, ``target_task_link_names`` (V links each) and
  ``target_link_human_indices`` ``[[origin keypoints], [task keypoints]]``; position:
  ``target_link_names`` and ``target_link_human_indices`` ``[keypoints]``; DexPilot:
  ``finger_tip_link_names`` (thumb first) and ``wrist_link_name`` (``target_link_human_indices``
  optional);
* optional: ``target_joint_names`` (the joints solved for; the others held), ``scaling_factor``
  (1.0; on positions too, where dex-retargeting ignores it), ``normal_delta`` (4e-3, the weight of the
  temporal term), ``huber_delta`` (0.02; dex-retargeting's DexPilot ignores it and uses 0.03, and so
  does this reader unless the file or an override sets it), ``project_dist`` (0.03) and
  ``escape_dist`` (0.05) of DexPilot, ``low_pass_alpha`` (0.1; outside [0, 1] no filter, as
  dex-retargeting), ``add_dummy_free_joint`` (false; a 6-DoF free base above the root, position
  only), ``ignore_mimic_joint`` (false; true reads every ``<mimic>`` joint as an independent one),
  ``has_joint_limits`` (true; false is refused).

An unknown key, a link the URDF lacks, a missing URDF file, a wrong list length and a missing required
key are each a ``ValueError`` naming the config file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn, TypeVar, cast

import torch
from torch import Tensor

from ..models import MODELS_DIR
from ..tree.description import Robot
from ..tree.tree import KinematicTree
from ..urdf.read import read_urdf
from .free_base import FREE_BASE_JOINTS
from .objective import DexPilotObjective, Objective, PositionObjective, VectorObjective

__all__ = [
    "CONFIG_DIR",
    "DexConfig",
    "build_model",
    "build_objective",
    "config_file",
    "config_names",
    "from_dex_config",
    "read_dex_config",
    "robot_side",
]

CONFIG_DIR = MODELS_DIR / "retarget"
"""The bundled configs (package data): ``<hand>_<type>.yml`` for the bundled robot hands."""
TYPES = {"vector": "vector", "position": "position", "dexpilot": "DexPilot"}
DEXPILOT_HUBER_DELTA = 0.03
"""dex-retargeting builds its DexPilot optimizer without the config's huber_delta: its own default."""
OVERRIDE_ALIASES = {"regularization": "normal_delta", "scaling": "scaling_factor"}
"""Keyword overrides by this project's names, for the config's keys."""
RETARGETER_OPTIONS = ("settings",)
"""Overrides passed to ``Retargeter`` as they are (solver settings)."""


@dataclass(frozen=True)
class DexConfig:
    """A dex-retargeting config as read: the file's keys with dex-retargeting's defaults (module docstring).

    ``urdf_path`` is the resolved file; ``source`` the config file (for messages); ``hand`` "right",
    "left" or None: the side the robot hand's thumb is on in its root frame (``robot_side``).
    """

    type: str
    urdf_path: Path
    source: str = "<config>"
    target_joint_names: tuple[str, ...] | None = None
    target_origin_link_names: tuple[str, ...] | None = None
    target_task_link_names: tuple[str, ...] | None = None
    target_link_names: tuple[str, ...] | None = None
    target_link_human_indices: tuple[Any, ...] | None = None
    finger_tip_link_names: tuple[str, ...] | None = None
    wrist_link_name: str | None = None
    scaling_factor: float = 1.0
    normal_delta: float = 4e-3
    huber_delta: float | None = None
    project_dist: float = 0.03
    escape_dist: float = 0.05
    low_pass_alpha: float = 0.1
    add_dummy_free_joint: bool = False
    ignore_mimic_joint: bool = False
    has_joint_limits: bool = True

    def fail(self, problem: str) -> NoReturn:
        raise ValueError(f"{self.source}: {problem}")

    @property
    def links(self) -> tuple[str, ...]:
        """Every robot link the config names."""
        groups = (
            self.target_origin_link_names,
            self.target_task_link_names,
            self.target_link_names,
            self.finger_tip_link_names,
            (self.wrist_link_name,) if self.wrist_link_name is not None else None,
        )
        return tuple(dict.fromkeys(link for group in groups if group for link in group))


_KEYS = tuple(field.name for field in dataclasses.fields(DexConfig) if field.name not in ("source",))
_NAME_LISTS = (
    "target_joint_names",
    "target_origin_link_names",
    "target_task_link_names",
    "target_link_names",
    "finger_tip_link_names",
)
_NUMBERS = ("scaling_factor", "normal_delta", "huber_delta", "project_dist", "escape_dist", "low_pass_alpha")
_FLAGS = ("add_dummy_free_joint", "ignore_mimic_joint", "has_joint_limits")
_Value = TypeVar("_Value")


def _required(value: _Value | None) -> _Value:
    """A key that ``_check_structure`` requires for the config's type: present on every config read."""
    return cast(_Value, value)


def config_names() -> list[str]:
    """The bundled configs' names, e.g. ``"leap_like_vector"``."""
    return sorted(path.stem for path in CONFIG_DIR.glob("*.yml"))


def config_file(path_or_name: str | os.PathLike[str]) -> Path:
    """A config file, or the bundled config named ``path_or_name`` (a name without a suffix)."""
    path = Path(path_or_name)
    if isinstance(path_or_name, str) and not path.suffix and not path.exists():
        if path_or_name in config_names():
            return CONFIG_DIR / f"{path_or_name}.yml"
        raise ValueError(
            f"{path_or_name!r} is neither a config file nor a bundled config; the bundled configs are {config_names()}"
        )
    return path


def _load_yaml(path: Path) -> dict[str, Any]:
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ValueError(f"{path}: cannot read the config ({error.strerror or error})") from None
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ValueError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
    if not isinstance(document, dict) or "retargeting" not in document:
        keys = list(document) if isinstance(document, dict) else type(document).__name__
        raise ValueError(f"{path}: expected a top-level key 'retargeting:' (dex-retargeting's format), got {keys}")
    extra = [key for key in document if key != "retargeting"]
    if extra:
        raise ValueError(f"{path}: unknown top-level keys {extra}; the config is the mapping under 'retargeting:'")
    section = document["retargeting"]
    if not isinstance(section, dict):
        raise ValueError(f"{path}: 'retargeting:' must be a mapping of keys, got {type(section).__name__}")
    return dict(section)


def _value(source: str, key: str, value: Any) -> Any:
    """``value`` of ``key`` checked and normalized (lists to tuples, numbers to floats)."""

    def fail(expected: str) -> NoReturn:
        raise ValueError(f"{source}: {key} must be {expected}, got {value!r}")

    if key in _NAME_LISTS:
        if isinstance(value, str) or not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            fail("a list of names")
        if not value:
            fail("a non-empty list of names")
        return tuple(value)
    if key == "wrist_link_name" and not isinstance(value, str):
        fail("a link name")
    if key in _NUMBERS:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail("a finite number")
        if key == "normal_delta" and value < 0:
            fail("a number >= 0 (0: no temporal term)")
        if key not in ("low_pass_alpha", "normal_delta") and value <= 0:
            fail("a number > 0")
        return float(value)
    if key in _FLAGS and not isinstance(value, bool):
        fail("true or false")
    if key == "target_link_human_indices":
        rows = value if isinstance(value, (list, tuple)) else fail("a list of keypoint indices (or a list of 2 lists)")
        nested = [row if isinstance(row, (list, tuple)) else [row] for row in rows]
        if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 20 for row in nested for v in row):
            fail("keypoint indices 0..20")
        return tuple(tuple(row) if isinstance(row, (list, tuple)) else row for row in rows)
    return value


def _resolve_urdf(source: str, urdf_path: Any, config_path: Path | None, urdf_dir: Any) -> Path:
    if not isinstance(urdf_path, (str, os.PathLike)):
        raise ValueError(f"{source}: urdf_path must be a file path, got {urdf_path!r}")
    path = Path(urdf_path)
    if urdf_dir is not None:
        places = [Path(urdf_dir)]
        if not places[0].is_dir():
            raise ValueError(f"urdf_dir {str(urdf_dir)!r} is not a folder")
    elif path.is_absolute():
        places = []
    else:  # dex-retargeting's default is the working folder; a bundled hand first, then beside the config
        places = [MODELS_DIR, *(() if config_path is None else (config_path.parent,)), Path.cwd()]
    candidates = [place / path for place in places] if places else [path]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    where = ", ".join(str(candidate) for candidate in candidates)
    raise ValueError(f"{source}: urdf_path {str(urdf_path)!r} is not a file (looked for {where}); pass urdf_dir=")


def read_dex_config(
    path_or_name: str | os.PathLike[str] | dict[str, Any],
    urdf_dir: str | os.PathLike[str] | None = None,
    **overrides: Any,
) -> DexConfig:
    """Read and check a dex-retargeting config (a file, a bundled config's name, or the mapping under
    ``retargeting:``), ``overrides`` replacing its keys (also by ``regularization`` and ``scaling``).

    Raises:
        ValueError: naming the file and the key (module docstring); TypeError: an unknown override.
    """
    if isinstance(path_or_name, dict):
        config_path, section, source = None, dict(path_or_name), "<config>"
    else:
        config_path = config_file(path_or_name)
        section, source = _load_yaml(config_path), str(config_path)
    unknown = [key for key in section if key not in _KEYS]
    if unknown:
        raise ValueError(f"{source}: unknown keys {unknown}; dex-retargeting's keys are {list(_KEYS)}")
    for key, value in overrides.items():
        name = OVERRIDE_ALIASES.get(key, key)
        if name not in _KEYS or name in ("type", "urdf_path"):
            known = [*OVERRIDE_ALIASES, *(k for k in _KEYS if k not in ("type", "urdf_path"))]
            raise TypeError(f"unknown override {key!r}; the overrides are {known} (and {list(RETARGETER_OPTIONS)})")
        if key in OVERRIDE_ALIASES and name in overrides:
            raise TypeError(f"override {key!r} and {name!r} are the same key; give one")
        section[name] = value
    if "type" not in section:
        raise ValueError(f"{source}: missing key 'type' (one of {list(TYPES.values())})")
    kind = str(section.pop("type")).lower()
    if kind not in TYPES:
        raise ValueError(f"{source}: type must be one of {list(TYPES.values())}, got {section.get('type', kind)!r}")
    if "urdf_path" not in section:
        raise ValueError(f"{source}: missing key 'urdf_path'")
    urdf = _resolve_urdf(source, section.pop("urdf_path"), config_path, urdf_dir)
    values = {key: _value(source, key, value) for key, value in section.items() if value is not None}
    config = DexConfig(type=kind, urdf_path=urdf, source=source, **values)
    _check_structure(config)
    return config


def _check_structure(config: DexConfig) -> None:
    required = {
        "vector": ("target_origin_link_names", "target_task_link_names", "target_link_human_indices"),
        "position": ("target_link_names", "target_link_human_indices"),
        "dexpilot": ("finger_tip_link_names", "wrist_link_name"),
    }[config.type]
    missing = [key for key in required if getattr(config, key) is None]
    if missing:
        config.fail(f"{TYPES[config.type]} retargeting needs the keys {missing}")
    if config.type == "vector":
        indices = _required(config.target_link_human_indices)
        count = len(_required(config.target_task_link_names))
        origins = _required(config.target_origin_link_names)
        if len(origins) != count:
            config.fail(
                f"target_origin_link_names has {len(origins)} links and "
                f"target_task_link_names {count}; expected one origin per task link"
            )
        if len(indices) != 2 or any(not isinstance(row, tuple) or len(row) != count for row in indices):
            config.fail(f"target_link_human_indices must be 2 lists of {count} keypoints (origins, tasks)")
    elif config.type == "position":
        indices = _required(config.target_link_human_indices)
        links = _required(config.target_link_names)
        flat = tuple(v for row in indices for v in (row if isinstance(row, tuple) else (row,)))
        if len(flat) != len(links):
            config.fail(f"target_link_human_indices must be {len(links)} keypoints, one per link")
        object.__setattr__(config, "target_link_human_indices", flat)
    if config.add_dummy_free_joint and config.type != "position":
        config.fail("add_dummy_free_joint is supported for position retargeting only (a hand flying in the world)")
    if not config.has_joint_limits:
        config.fail("has_joint_limits: false is not supported (the retargeter keeps every joint inside its limits)")
    if config.escape_dist < config.project_dist:
        config.fail(f"escape_dist ({config.escape_dist}) must be >= project_dist ({config.project_dist})")
    if config.low_pass_alpha == 0.0:
        config.fail("low_pass_alpha 0 holds the first frame forever; 1 (or any value outside [0, 1]) is no filter")


def build_robot(config: DexConfig) -> Robot:
    """The URDF's description, its ``<mimic>`` elements dropped where ``ignore_mimic_joint``; every link the
    config names checked against it."""
    robot = read_urdf(config.urdf_path)
    missing = [link for link in config.links if link not in robot.links]
    if missing:
        config.fail(f"links {missing} are not links of {config.urdf_path.name}; its links are {list(robot.links)}")
    if config.ignore_mimic_joint:
        joints = tuple(dataclasses.replace(joint, mimic=None) for joint in robot.joints)
        robot = Robot(robot.name, robot.links, joints, robot.source)
    return robot


def build_model(config: DexConfig, dtype: torch.dtype = torch.float64) -> KinematicTree:
    """The robot hand of ``config`` as a ``KinematicTree``."""
    return KinematicTree(build_robot(config), dtype=dtype)


def build_objective(config: DexConfig) -> Objective:
    """The objective of ``config``'s type with its links, keypoints and parameters."""
    huber = config.huber_delta
    if config.type == "vector":
        return VectorObjective(
            _required(config.target_origin_link_names),
            _required(config.target_task_link_names),
            [list(row) for row in _required(config.target_link_human_indices)],
            scaling=config.scaling_factor,
            huber_delta=0.02 if huber is None else huber,
        )
    if config.type == "position":
        return PositionObjective(
            _required(config.target_link_names),
            list(_required(config.target_link_human_indices)),
            scaling=config.scaling_factor,
            huber_delta=0.02 if huber is None else huber,
            free_base=config.add_dummy_free_joint,
        )
    indices = config.target_link_human_indices
    return DexPilotObjective(
        _required(config.finger_tip_link_names),
        _required(config.wrist_link_name),
        human_indices=None if indices is None else [list(row) for row in indices],
        scaling=config.scaling_factor,
        huber_delta=DEXPILOT_HUBER_DELTA if huber is None else huber,
        project_dist=config.project_dist,
        escape_dist=config.escape_dist,
    )


def thumb_and_little(config: DexConfig) -> tuple[str, str] | None:
    """The robot links the config matches to the human thumb tip (4) and to the most ulnar fingertip it
    uses (20, 16 or 12), or None where it matches no thumb tip."""
    if config.type == "dexpilot":
        tips = _required(config.finger_tip_link_names)
        return (tips[0], tips[-1]) if config.target_link_human_indices is None else None
    indices = _required(config.target_link_human_indices)
    if config.type == "vector":
        pairs = dict(zip(indices[1], _required(config.target_task_link_names), strict=True))
    else:
        pairs = dict(zip(indices, _required(config.target_link_names), strict=True))
    ulnar = [pairs[index] for index in (20, 16, 12) if index in pairs]
    return (pairs[4], ulnar[0]) if 4 in pairs and ulnar else None


def thumb_offset(config: DexConfig, model: KinematicTree) -> Tensor | None:
    """``(3,)`` the robot's thumb tip minus its most ulnar fingertip in the root frame, every joint at 0 (or
    its nearest limit); None where the config matches no thumb tip."""
    links = thumb_and_little(config)
    if links is None:
        return None
    tree = model.with_tips(links)
    lower, upper = tree.limits.unbind(-1)
    tips = tree(torch.zeros_like(lower).clamp(lower, upper)).detach()
    return tips[0] - tips[1]


def robot_side(config: DexConfig, model: KinematicTree) -> str | None:
    """ "right" or "left": the operator frame the robot hand is drawn in, from the side its thumb is on
    (``thumb_offset``: +y right, -y left); None where that offset is under 1 cm across y or mostly along
    another axis (a root frame turned away from the operator frame's), or the config has no thumb."""
    offset = thumb_offset(config, model)
    if offset is None or abs(float(offset[1])) < 0.01 or abs(float(offset[1])) < abs(float(offset[0])):
        return None
    return "right" if float(offset[1]) > 0 else "left"


def from_dex_config(
    cls: type, path: str | os.PathLike[str], urdf_dir: str | os.PathLike[str] | None = None, **overrides: Any
) -> Any:
    """``cls`` (``Retargeter``) built from a dex-retargeting config (``Retargeter.from_dex_config``).

    Args:
        path: a config file, or the name of a bundled config (``config_names()``).
        urdf_dir: the folder ``urdf_path`` is relative to (default: the bundled models, then the config's
            folder, then the working folder).
        overrides: config keys by dex-retargeting's names (``normal_delta=0``, ``project_dist=0.02``) or
            this project's (``regularization``, ``scaling``, ``huber_delta``, ``low_pass_alpha``), and
            ``settings`` (``LeastSquaresSettings``) for the solver.

    The retargeter gets ``hand`` (the robot's side, ``robot_side``) and ``config`` (the ``DexConfig``).

    Warns:
        UserWarning: a vector or DexPilot config whose robot has its thumb along x of its root frame (a
            root frame turned away from the operator frame's).
    """
    options = {key: overrides.pop(key) for key in RETARGETER_OPTIONS if key in overrides}
    config = read_dex_config(path, urdf_dir, **overrides)
    model = build_model(config)
    joints = config.target_joint_names
    if joints is not None and config.add_dummy_free_joint:
        joints = (*FREE_BASE_JOINTS, *joints)
    if joints is not None:
        unknown = [name for name in joints if name not in (*model.joint_names, *FREE_BASE_JOINTS)]
        if unknown:
            mimic = [name for name in unknown if name in model.full_joint_names]
            note = f" ({mimic} follow others by <mimic>; set ignore_mimic_joint: true to solve them)" if mimic else ""
            config.fail(
                f"target_joint_names {unknown} are not independent joints of {config.urdf_path.name}{note}; "
                f"they are {list(model.joint_names)}"
            )
    alpha = config.low_pass_alpha if 0.0 <= config.low_pass_alpha <= 1.0 else 1.0
    hand = robot_side(config, model)
    offset = thumb_offset(config, model)
    if hand is None and offset is not None and config.type != "position" and abs(float(offset[0])) > 0.01:
        warnings.warn(
            f"{config.source}: the thumb of {config.urdf_path.name} lies along x of its root frame, not along y: "
            "its root frame does not look like the operator frame (x palmar, y towards the thumb, z along the "
            "fingers), in which vector and DexPilot retargeting compare the robot's vectors with the human's",
            stacklevel=3,
        )
    retargeter = cls(
        model,
        build_objective(config),
        regularization=config.normal_delta,
        low_pass_alpha=alpha,
        joints=joints,
        hand=hand,
        **options,
    )
    retargeter.config = config
    return retargeter
