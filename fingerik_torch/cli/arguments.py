"""What the commands share: the error of bad input found after parsing, and the parsers of option values.

An option value that does not parse is refused by argparse with a one-line error naming the option
(``OneLineErrorParser``); ``CommandError`` is the same for what only the command can check.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from ..learn.trajectory import DEFAULT_TARGETS
from ..spec import PRESETS

TRAJECTORY_FINGERS = ("index", "middle")  # the fingers with a Table 2 trajectory


class CommandError(Exception):
    """Bad command-line input found after parsing; its message is the one-line error."""


def count(minimum: int) -> Callable[[str], int]:
    """A parser of an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def seed(text: str) -> int:
    """A seed of torch.Generator and of the rate rule's xi streams: an integer in [0, 2**64)."""
    value = count(0)(text)
    if value >= 1 << 64:
        raise argparse.ArgumentTypeError(f"expected a seed in [0, 2**64), got {value}")
    return value


def number(accept: Callable[[float], bool], expected: str) -> Callable[[str], float]:
    """A parser of a number that ``accept`` takes; any other is refused as not ``expected``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    parse.__name__ = expected
    return parse


positive_float = number(lambda value: math.isfinite(value) and value > 0.0, "a finite number > 0")


def fingers(text: str) -> tuple[str, ...]:
    """Comma-separated preset fingers that have a Table 2 trajectory."""
    names = tuple(name.strip().lower() for name in text.split(",") if name.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected finger names separated by commas, e.g. index,middle")
    for name in names:
        if name not in PRESETS:
            raise argparse.ArgumentTypeError(f"unknown finger {name!r}; known fingers: {', '.join(PRESETS)}")
        if name not in TRAJECTORY_FINGERS:
            raise argparse.ArgumentTypeError(
                f"the paper gives no trajectory (Table 2) for the {name} finger; "
                f"choose from {', '.join(TRAJECTORY_FINGERS)}"
            )
    return tuple(dict.fromkeys(names))


def names(text: str) -> tuple[str, ...]:
    """Comma-separated link names."""
    found = tuple(name.strip() for name in text.split(",") if name.strip())
    if not found:
        raise argparse.ArgumentTypeError("expected link names separated by commas, e.g. index_tip,thumb_tip")
    return found


def weights(text: str) -> tuple[float, ...]:
    """Comma-separated finite weights >= 0."""
    try:
        values = tuple(float(value) for value in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
    if not all(math.isfinite(value) and value >= 0 for value in values):
        raise argparse.ArgumentTypeError(f"weights must be finite and >= 0, got {text!r}")
    return values


def fractions(text: str) -> tuple[float, ...]:
    """Comma-separated fractions of the joint ranges, in [0, 1]."""
    try:
        values = tuple(float(value) for value in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, e.g. 0,0.5,1, got {text!r}") from None
    if not all(0.0 <= value <= 1.0 for value in values):
        raise argparse.ArgumentTypeError(f"expected fractions of the joint ranges in [0, 1], got {text!r}")
    return values


def add_learning_options(parser: argparse.ArgumentParser, max_iterations: int) -> None:
    """The options ``reproduce`` and ``study`` share: the output folder, the fingers, targets, iterations."""
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument(
        "--fingers",
        type=fingers,
        default=TRAJECTORY_FINGERS,
        metavar="NAMES",
        help="comma-separated fingers with a Table 2 trajectory (default: index,middle)",
    )
    parser.add_argument(
        "--targets",
        type=count(1),
        default=DEFAULT_TARGETS,
        metavar="N",
        help=f"targets along each trajectory (default {DEFAULT_TARGETS})",
    )
    parser.add_argument(
        "--max-iterations",
        type=count(1),
        default=max_iterations,
        metavar="N",
        help=f"iterations allowed per target (default {max_iterations})",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
