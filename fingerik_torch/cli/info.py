"""``fingerik info``: a model's joints, couplings, limits, tips and the CSV header of its targets."""

from __future__ import annotations

import argparse

from . import arguments
from .arguments import CommandError


def run(args: argparse.Namespace) -> int:
    """Print a model's joints, couplings, limits, tips and the CSV header of its targets."""
    from ..urdf.info import hand_info

    try:
        text = hand_info(args.model, tips=args.tips)
    except (ValueError, OSError) as error:
        raise CommandError(f"cannot load the model {args.model!r}: {error}".replace("\n", " ")) from None
    print(text)
    return 0


def add_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "info",
        help="a model's joints, mimic couplings, limits, tips and the CSV columns of its targets",
        description="Print the independent joints (the columns of q) with their limits, the mimic joints with "
        "their couplings (multiplier, offset), the tips in order and the CSV header a `fingerik solve` input needs.",
    )
    parser.add_argument("model", help="a bundled model (hand16, coupled_hand, index, ...) or a URDF file")
    parser.add_argument("--tips", type=arguments.names, default=None, metavar="LINKS", help="tip links, in order")
    parser.set_defaults(run=run)
