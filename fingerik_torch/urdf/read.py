"""Reading a URDF into a ``Robot``: links, joints, origins, axes, limits and ``<mimic>``.

Visuals, collisions, inertials, transmissions and plugins are ignored (mesh files need not exist).
Elements and attributes that URDF does not define where they stand (an ``<origin>`` under a ``<link>``,
an unknown tag, an extra attribute, a second ``<origin>`` in a joint) are ignored too, as other URDF
readers do, with one ``URDFWarning`` per file naming them. The XML is parsed with expat directly: any
encoding it knows (UTF-8, UTF-16 with a byte order mark, Latin-1, the 8-bit codecs), no DOCTYPE (entity
definitions, the vehicle of entity-expansion attacks, are refused: a URDF needs none), at most
``MAX_DEPTH`` nested elements, no unprocessed xacro. Every number must be finite. Each problem raises
``ValueError("<file>: <problem>")``.
"""

from __future__ import annotations

import math
import re
import sys
import warnings
import xml.etree.ElementTree as ET
import xml.parsers.expat as expat
from pathlib import Path
from types import FrameType
from typing import NoReturn

from ..tree.description import MOVING, Joint, Mimic, Robot

__all__ = ["MAX_DEPTH", "URDFWarning", "parse_urdf", "read_urdf"]

MAX_DEPTH = 64
"""Deepest element nesting accepted (a URDF needs 4-5 levels)."""

MIN_AXIS_NORM = 1e-6
"""An axis shorter than this is taken as zero, not normalized (e.g. ``0 0 1e-30``)."""

_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")

_DEFINED = {  # tag -> (its attributes, its children) as URDF defines them, for the elements read here
    "robot": ({"name", "version"}, {"link", "joint", "material", "transmission", "gazebo", "ros2_control"}),
    "link": ({"name"}, {"visual", "collision", "inertial"}),
    "joint": (
        {"name", "type"},
        {"origin", "parent", "child", "axis", "calibration", "dynamics", "limit", "mimic", "safety_controller"},
    ),
    "origin": ({"xyz", "rpy"}, set()),
    "parent": ({"link"}, set()),
    "child": ({"link"}, set()),
    "axis": ({"xyz"}, set()),
    "limit": ({"lower", "upper", "effort", "velocity"}, set()),
    "mimic": ({"joint", "multiplier", "offset"}, set()),
}
_READ_ONCE = ("origin", "parent", "child", "axis", "limit", "mimic")
"""Children of a joint read once: a second one is ignored (the first counts, as in other URDF readers)."""
_SHOWN = 8
"""Ignored elements named in the warning; the rest are counted."""


class URDFWarning(UserWarning):
    """A URDF holds elements or attributes that URDF does not define where they stand; they were ignored."""


def _caller_level() -> int:
    """The ``stacklevel`` of a warning that points at the first caller outside fingerik_torch."""
    frame: FrameType | None = sys._getframe(1)
    level = 1
    while frame is not None and frame.f_globals.get("__name__", "").startswith("fingerik_torch"):
        frame, level = frame.f_back, level + 1
    return level


class _Refused(Exception):
    """Raised inside an expat handler to stop the parse."""


class _Xacro(Exception):
    """An unprocessed xacro element or expression, found while parsing."""


_Checked = tuple[str, str, set[str]]
"""An element whose children are checked: its tag, how a warning names it, the children read once seen so far."""


def _elements(data: bytes, encoding: str | None) -> tuple[ET.Element, list[str]]:
    """The element tree, and what URDF does not define where it stands (``_DEFINED``), in one pass."""
    builder = ET.TreeBuilder()
    stack: list[_Checked | None] = []  # one entry per open element; None where its children are not checked
    ignored: list[str] = []

    def checked(tag: str, attributes: dict[str, str], label: str) -> _Checked:
        defined = _DEFINED[tag][0]
        ignored.extend(f"{label}: attribute {key!r}" for key in attributes if key not in defined and key[:5] != "xmlns")
        return (tag, label, set())

    def child(tag: str, attributes: dict[str, str]) -> _Checked | None:
        if not stack:
            return checked(tag, attributes, "<robot>") if tag == "robot" else None
        if stack[-1] is None:
            return None
        parent, label, seen = stack[-1]
        if tag not in _DEFINED[parent][1]:
            ignored.append(f"{label}: <{tag}>")
            return None
        if parent == "joint" and tag in _READ_ONCE and tag in seen:
            ignored.append(f"{label}: a second <{tag}> (the first is read)")
            return None
        seen.add(tag)
        if tag not in _DEFINED:
            return None  # a visual, a material, a transmission: not read
        name = f"{tag} {attributes.get('name')!r}" if tag in ("link", "joint") else f"{label} <{tag}>"
        return checked(tag, attributes, name)

    def start(tag: str, attributes: dict[str, str]) -> None:
        if len(stack) == MAX_DEPTH:
            raise _Refused(f"elements nested deeper than {MAX_DEPTH} levels (a URDF needs about 5)")
        if tag.startswith("xacro:"):
            raise _Xacro(f"<{tag}>")
        for key, value in attributes.items():
            if "$" in value and ("${" in value or "$(" in value):
                raise _Xacro(f"<{tag} {key}={value!r}>")
        stack.append(child(tag, attributes))
        builder.start(tag, attributes)

    def end(tag: str) -> None:
        stack.pop()
        builder.end(tag)

    def doctype(*_: object) -> None:
        raise _Refused("a <!DOCTYPE> declaration: entity definitions are refused (entity expansion); a URDF needs none")

    parser = expat.ParserCreate(encoding)
    parser.StartElementHandler, parser.EndElementHandler = start, end
    parser.StartDoctypeDeclHandler = doctype
    parser.SetParamEntityParsing(expat.XML_PARAM_ENTITY_PARSING_NEVER)
    parser.Parse(data, True)
    return builder.close(), ignored


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, problem: str) -> NoReturn:
        raise ValueError(f"{self.source}: {problem}")

    def attribute(self, element: ET.Element | None, key: str, where: str) -> str:
        value = None if element is None else element.get(key)
        if value is None:
            self.fail(f"{where} lacks the attribute {key!r}")
        return value

    def numbers(self, element: ET.Element | None, key: str, default: str, where: str, count: int) -> tuple[float, ...]:
        """``count`` finite numbers from an attribute; a missing element or attribute gives ``default``."""
        text = default if element is None else element.get(key, default)
        tokens = text.split()
        if len(tokens) != count or not all(_NUMBER.fullmatch(token) for token in tokens):
            self.fail(f"{where}: {key}={text!r} is not {count} number(s)")
        values = tuple(float(token) for token in tokens)
        if not all(math.isfinite(value) for value in values):
            self.fail(f"{where}: {key}={text!r} overflows float64 (expected finite numbers)")
        return values

    def robot(self, data: bytes, encoding: str | None = None) -> Robot:
        try:
            root, ignored = _elements(data, encoding)
        except _Refused as error:
            self.fail(f"refused XML: {error}")
        except _Xacro as error:
            self.fail(f"an unprocessed xacro file ({error}); run xacro first: xacro hand.urdf.xacro > hand.urdf")
        except expat.ExpatError as error:
            self.fail(f"malformed XML: {error}")
        except (LookupError, UnicodeError) as error:
            self.fail(f"cannot decode the file: {error}")
        if root.tag != "robot":
            self.fail(f"the root element is <{root.tag}>, expected <robot>")
        if ignored:
            more = f" and {len(ignored) - _SHOWN} more" if len(ignored) > _SHOWN else ""
            warnings.warn(
                f"{self.source}: ignored what URDF does not define there: {'; '.join(ignored[:_SHOWN])}{more}",
                URDFWarning,
                stacklevel=_caller_level(),
            )
        links = tuple(self.attribute(link, "name", "<link>") for link in root.findall("link"))
        joints = tuple(self.joint(element) for element in root.findall("joint"))
        return Robot(root.get("name", ""), links, joints, self.source)

    def joint(self, element: ET.Element) -> Joint:
        name = self.attribute(element, "name", "<joint>")
        where = f"joint {name!r}"
        kind = self.attribute(element, "type", where)
        if kind not in (*MOVING, "fixed"):
            self.fail(f"{where} has type {kind!r}; supported: {(*MOVING, 'fixed')}")
        origin = element.find("origin")
        axis, limits = (1.0, 0.0, 0.0), (-math.inf, math.inf)  # a fixed joint's are not read
        if kind in MOVING:
            axis = self.axis(element.find("axis"), f"{where} <axis>")
            limits = self.limits(element.find("limit"), kind, f"{where} <limit>")
        return Joint(
            name,
            kind,
            self.attribute(element.find("parent"), "link", f"{where} <parent>"),
            self.attribute(element.find("child"), "link", f"{where} <child>"),
            self.vector(origin, "xyz", "0 0 0", f"{where} <origin>"),
            self.vector(origin, "rpy", "0 0 0", f"{where} <origin>"),
            axis,
            limits,
            self.mimic(element.find("mimic"), f"{where} <mimic>"),
        )

    def axis(self, element: ET.Element | None, where: str) -> tuple[float, float, float]:
        x, y, z = self.vector(element, "xyz", "1 0 0", where)  # URDF's default axis
        norm = math.hypot(x, y, z)
        if norm < MIN_AXIS_NORM:
            self.fail(f"{where}: xyz={' '.join(map(repr, (x, y, z)))!r} has norm {norm:.3g}; expected a direction")
        return x / norm, y / norm, z / norm

    def vector(self, element: ET.Element | None, name: str, default: str, where: str) -> tuple[float, float, float]:
        """``numbers`` of 3 values, as a 3-tuple."""
        x, y, z = self.numbers(element, name, default, where, 3)
        return x, y, z

    def limits(self, element: ET.Element | None, kind: str, where: str) -> tuple[float, float]:
        if kind == "continuous" or element is None:
            return (-math.inf, math.inf)
        lower, upper = (self.numbers(element, key, "0", where, 1)[0] for key in ("lower", "upper"))  # URDF defaults
        if lower > upper:
            self.fail(f"{where}: lower limit {lower} > upper limit {upper}")
        return (lower, upper)

    def mimic(self, element: ET.Element | None, where: str) -> Mimic | None:
        if element is None:
            return None
        return Mimic(
            self.attribute(element, "joint", where),
            self.numbers(element, "multiplier", "1", where, 1)[0],
            self.numbers(element, "offset", "0", where, 1)[0],
        )


def parse_urdf(data: bytes | str, source: str = "<string>") -> Robot:
    """The ``Robot`` described by URDF text (a ``str`` ignores its encoding declaration); errors name ``source``."""
    if isinstance(data, str):
        return _Reader(source).robot(data.encode(), "utf-8")
    return _Reader(source).robot(data)


def read_urdf(path: str | Path) -> Robot:
    """The ``Robot`` described by the URDF file ``path``; errors name the file."""
    reader = _Reader(str(path))
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        reader.fail(f"cannot read the file ({error.strerror or error})")
    return reader.robot(data)
