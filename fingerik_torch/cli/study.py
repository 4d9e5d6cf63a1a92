"""``fingerik study``: iterations to converge over many seeds, the adaptive rate against fixed rates and Adam."""

from __future__ import annotations

import argparse

from . import arguments
from .arguments import CommandError

MAX_ITERATIONS = 5000


def run(args: argparse.Namespace) -> int:
    """The adaptive-rate study: iterations to converge over many seeds, adaptive against fixed rates and Adam."""
    from ..output import prepare_output_dir
    from ..reproduce.study import StudySettings, run_study

    if args.seed + args.seeds > 1 << 64:
        raise CommandError(f"--seed {args.seed} with --seeds {args.seeds} runs past the largest seed, 2**64 - 1")
    out = prepare_output_dir(args.out)
    settings = StudySettings(
        num_seeds=args.seeds,
        first_seed=args.seed,
        fingers=args.fingers,
        num_targets=args.targets,
        max_iterations=args.max_iterations,
        adam_lr=args.adam_lr,
    )
    for path in run_study(settings, out, progress=not args.quiet):
        print(path)
    return 0


def add_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "study", help="adaptive learning rate (two readings) against fixed rates and Adam over many seeds"
    )
    arguments.add_learning_options(parser, max_iterations=MAX_ITERATIONS)
    parser.add_argument("--seed", type=arguments.seed, default=0, help="first seed (default 0)")
    parser.add_argument(
        "--seeds", type=arguments.count(1), default=20, metavar="N", help="number of seeds (default 20)"
    )
    parser.add_argument(
        "--adam-lr",
        type=arguments.positive_float,
        default=0.01,
        metavar="LR",
        help="torch.optim.Adam's lr (default 0.01)",
    )
    parser.set_defaults(run=run, writes_files=True)
