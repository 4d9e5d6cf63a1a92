"""Reading a URDF into a ``Robot``: links, joints, origins, axes, limits and ``<mimic>``.

Visuals, collisions, inertials, transmissions and plugins are ignored (mesh files need not exist).
The XML is parsed with expat directly: any encoding it knows (UTF-8, UTF-16 with a byte order mark,
Latin-1, the 8-bit codecs), no DOCTYPE (entity definitions, the vehicle of entity-expansion attacks,
are refused: a URDF needs none), at most ``MAX_DEPTH`` nested elements. Every number must be finite.
Each problem raises ``ValueError("<file>: <problem>")``.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
import xml.parsers.expat as expat
from pathlib import Path
from typing import NoReturn

from ..model.description import MOVING, Joint, Mimic, Robot

__all__ = ["MAX_DEPTH", "parse_urdf", "read_urdf"]

MAX_DEPTH = 64
"""Deepest element nesting accepted (a URDF needs 4-5 levels)."""

MIN_AXIS_NORM = 1e-6
"""An axis shorter than this is taken as zero, not normalized (e.g. ``0 0 1e-30``)."""

_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


class _Refused(Exception):
    """Raised inside an expat handler to stop the parse."""


def _elements(data: bytes, encoding: str | None) -> ET.Element:
    builder = ET.TreeBuilder()
    depth = 0

    def start(tag: str, attributes: dict[str, str]) -> None:
        nonlocal depth
        depth += 1
        if depth > MAX_DEPTH:
            raise _Refused(f"elements nested deeper than {MAX_DEPTH} levels (a URDF needs about 5)")
        builder.start(tag, attributes)

    def end(tag: str) -> None:
        nonlocal depth
        depth -= 1
        builder.end(tag)

    def doctype(*_: object) -> None:
        raise _Refused("a <!DOCTYPE> declaration: entity definitions are refused (entity expansion); a URDF needs none")

    parser = expat.ParserCreate(encoding)
    parser.StartElementHandler, parser.EndElementHandler = start, end
    parser.StartDoctypeDeclHandler = doctype
    parser.SetParamEntityParsing(expat.XML_PARAM_ENTITY_PARSING_NEVER)
    parser.Parse(data, True)
    return builder.close()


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
        hint = " (an unprocessed xacro file? run xacro first)" if "${" in text else ""
        if len(tokens) != count or not all(_NUMBER.fullmatch(token) for token in tokens):
            self.fail(f"{where}: {key}={text!r} is not {count} number(s){hint}")
        values = tuple(float(token) for token in tokens)
        if not all(math.isfinite(value) for value in values):
            self.fail(f"{where}: {key}={text!r} overflows float64 (expected finite numbers)")
        return values

    def robot(self, data: bytes, encoding: str | None = None) -> Robot:
        try:
            root = _elements(data, encoding)
        except _Refused as error:
            self.fail(f"refused XML: {error}")
        except expat.ExpatError as error:
            self.fail(f"malformed XML: {error}")
        except (LookupError, UnicodeError) as error:
            self.fail(f"cannot decode the file: {error}")
        if root.tag != "robot":
            self.fail(f"the root element is <{root.tag}>, expected <robot>")
        links = []
        for link in root.findall("link"):
            links.append(self.attribute(link, "name", "<link>"))
            if link.find("origin") is not None:
                self.fail(f"link {links[-1]!r} has an <origin>; URDF puts origins on joints only")
        joints = tuple(self.joint(element) for element in root.findall("joint"))
        return Robot(root.get("name", ""), tuple(links), joints, self.source)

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
            self.numbers(origin, "xyz", "0 0 0", f"{where} <origin>", 3),
            self.numbers(origin, "rpy", "0 0 0", f"{where} <origin>", 3),
            axis,
            limits,
            self.mimic(element.find("mimic"), f"{where} <mimic>"),
        )

    def axis(self, element: ET.Element | None, where: str) -> tuple[float, float, float]:
        axis = self.numbers(element, "xyz", "1 0 0", where, 3)  # URDF's default axis
        norm = math.hypot(*axis)
        if norm < MIN_AXIS_NORM:
            self.fail(f"{where}: xyz={' '.join(map(repr, axis))!r} has norm {norm:.3g}; expected a direction")
        return tuple(value / norm for value in axis)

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
