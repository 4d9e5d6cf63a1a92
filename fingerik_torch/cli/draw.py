"""``fingerik draw``: a model at a few fractions of its joint ranges, one panel per pose, into a PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import arguments
from .arguments import CommandError


def run(args: argparse.Namespace) -> int:
    """Draw a model at a few fractions of its joint ranges, one panel per pose, into a PNG."""
    from ..draw import draw_hand, poses_between_limits
    from ..output import output_files, prepare_output_dir
    from ..urdf import load_hand
    from ..urdf.load import model_file

    if args.out.suffix.lower() != ".png":
        raise CommandError(f"--out: expected a .png file, got {str(args.out)!r}")
    try:
        source = model_file(args.model)
        model = load_hand(source, tips=args.tips)
    except (ValueError, OSError) as error:
        raise CommandError(f"cannot load the model {args.model!r}: {error}".replace("\n", " ")) from None
    prepare_output_dir(args.out.parent)
    titles = [f"{model.name}, {fraction:.0%} of each range" for fraction in args.poses]
    with output_files(inputs=[source]):
        draw_hand(model, poses_between_limits(model, args.poses), args.out, titles=titles)
    print(args.out)
    return 0


def add_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "draw",
        help="draw a model's skeleton at a few poses into a PNG",
        description="Draw a model's links and tips in 3-D (metres, equal axes), one panel per pose: each pose "
        "puts every independent joint the same fraction of the way from its lower to its upper limit.",
    )
    parser.add_argument("model", help="a bundled model (hand16, coupled_hand, index, ...) or a URDF file")
    parser.add_argument("--out", required=True, type=Path, metavar="PNG", help="the picture to write")
    parser.add_argument(
        "--poses",
        type=arguments.fractions,
        default=(0.0, 0.45, 0.9),
        metavar="F",
        help="fractions (default 0,0.45,0.9)",
    )
    parser.add_argument("--tips", type=arguments.names, default=None, metavar="LINKS", help="tip links, drawn as dots")
    parser.set_defaults(run=run, writes_files=True)
