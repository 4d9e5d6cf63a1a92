"""``fingerik benchmark``: the benchmark suites (``fingerik_torch.benchmark``), every further argument theirs."""

from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    """Run the benchmark with the remaining arguments."""
    from ..benchmark import main as benchmark_main

    return benchmark_main(list(args.arguments))


def add_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "benchmark", help="the benchmark against pytorch-kinematics and plain PyTorch (see its --help)", add_help=False
    )
    # every further argument goes to the benchmark's own parser
    parser.set_defaults(run=run, forward_arguments=True, writes_files=True)
