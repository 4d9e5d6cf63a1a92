"""The ``fingerik`` command line: ``demo``, ``info``, ``draw``, ``solve`` (a file of targets), ``retarget``
(a recording of human hand keypoints), ``reproduce``, ``study``, ``benchmark``.

Bad input (an unknown finger, a negative count, an output path that cannot be written) ends with
one line ``fingerik: error: ...`` on stderr and exit status 2, never a traceback. Every command writes
its files all or nothing (``fingerik_torch.output.output_files``): a run that fails leaves the earlier
outputs as they were, and its message says so. Each command is one module of this package with its
``add_parser(commands)`` in ``COMMANDS``; its parser sets ``run``, the function the command runs.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

from ..output import USAGE_ERROR, OneLineErrorParser, OutputError, discarded_note, output_files
from . import benchmark, demo, draw, info, reproduce, retarget, solve, study
from .arguments import CommandError

__all__ = ["COMMANDS", "USAGE_ERROR", "CommandError", "OneLineErrorParser", "build_parser", "main"]

DESCRIPTION = """\
Inverse kinematics of coupled humanoid fingers (Kim 2014) and of URDF hands.

Each command has its own --help. Bad input ends with one line on stderr and exit status 2; a run that
fails writes none of its files (earlier ones stay as they were)."""


COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    demo.add_parser,
    info.add_parser,
    draw.add_parser,
    solve.add_parser,
    retarget.add_parser,
    reproduce.add_parser,
    study.add_parser,
    benchmark.add_parser,
)
"""One function per subcommand, in the order of ``fingerik --help``: each adds its parser and sets ``run``
(and ``writes_files=True`` for a command that writes files: its error messages say that a failed run wrote none)."""


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog="fingerik", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True, parser_class=OneLineErrorParser)
    for add_command in COMMANDS:
        add_command(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if getattr(args, "forward_arguments", False):
        args.arguments = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")

    def note(error: BaseException) -> str:  # a command that writes files says that a failed run wrote none
        return discarded_note(error) if getattr(args, "writes_files", False) else ""

    try:
        with output_files():  # every file of the run is renamed into place only if the whole run succeeds
            return args.run(args)
    except (CommandError, OutputError) as error:
        parser.exit(USAGE_ERROR, f"fingerik: error: {error}{note(error)}\n")
    except BrokenPipeError:  # stdout closed early, as by `fingerik demo | head -1`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as error:  # an output that could not be written half-way through
        where = f" {error.filename!r}" if error.filename else ""
        reason = error.strerror or error
        parser.exit(USAGE_ERROR, f"fingerik: error: cannot write{where}: {reason}{note(error)}\n")
    except KeyboardInterrupt as error:
        parser.exit(130, f"fingerik: interrupted{note(error)}\n")
