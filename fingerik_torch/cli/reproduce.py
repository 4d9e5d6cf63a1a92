"""``fingerik reproduce``: the paper's Section 4 (the online learner on the Table 2 trajectories, Figs 4-11,
the workspace, the summary), and with ``--study`` the adaptive-rate study after it."""

from __future__ import annotations

import argparse

from . import arguments, study


def run(args: argparse.Namespace) -> int:
    """Section 4: the online learner on the Table 2 trajectories, Figs 4-11, the workspace, the summary."""
    from ..output import prepare_output_dir
    from ..reproduce.paper import ReproduceSettings, run_reproduce

    out = prepare_output_dir(args.out)
    seed = {} if args.seed is None else {"seed": args.seed}  # None: ReproduceSettings' DEFAULT_SEED
    settings = ReproduceSettings(
        **seed, fingers=args.fingers, num_targets=args.targets, max_iterations=args.max_iterations
    )
    for path in run_reproduce(settings, out, progress=not args.quiet):
        print(path)
    if args.study:  # the study's own defaults: seeds 0.., its iteration cap
        return study.run(argparse.Namespace(**{**vars(args), "seed": 0, "max_iterations": study.MAX_ITERATIONS}))
    return 0


def add_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "reproduce", help="the paper's Section 4: Figs 4-11, the workspace figure and the summary tables"
    )
    arguments.add_learning_options(parser, max_iterations=20000)
    parser.add_argument(
        "--seed",
        type=arguments.seed,
        default=None,
        help="seed of the initial weights and of xi (default 0, see README)",
    )
    parser.add_argument(
        "--study",
        action="store_true",
        help=f"also run the adaptive-rate study (seeds 0.., at most {study.MAX_ITERATIONS} iterations per target)",
    )
    parser.add_argument("--seeds", type=arguments.count(1), default=20, metavar="N", help="seeds of the study")
    parser.add_argument("--adam-lr", type=arguments.positive_float, default=0.01, metavar="LR", help="Adam's lr")
    parser.set_defaults(run=run, writes_files=True)
