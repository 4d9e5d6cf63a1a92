"""``fingerik solve``: a .npy/.csv file of targets solved with a finger or a hand (``solve_job``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from . import arguments
from .arguments import CommandError

NOT_SOLVED = 1  # `fingerik solve --strict`: some target was not SOLVED


def run(args: argparse.Namespace) -> int:
    """Solve a .npy/.csv file of targets with a finger or a hand."""
    from .solve_job import SolveInputError, SolveJob, run_solve

    job = SolveJob(
        model=args.model,
        targets=args.targets,
        out=args.out,
        tips=args.tips,
        output_format=args.format,
        chunk=args.chunk,
        restarts=args.restarts,
        tolerance=args.tolerance,
        dtype=torch.float32 if args.dtype == "float32" else torch.float64,
        solver=args.solver,
        weights=args.weights,
        progress=not args.quiet,
    )
    try:
        summary = run_solve(job)
    except SolveInputError as error:
        raise CommandError(str(error)) from None
    print(summary.line())
    for path in summary.paths:
        print(path)
    if not summary.failed:
        return 0
    if args.strict:  # the outputs are written all the same, to see which targets failed and why
        print(f"fingerik: error: {summary.failures()} The outputs were written (--strict).", file=sys.stderr)
        return NOT_SOLVED
    print(f"fingerik: {summary.failures()}", file=sys.stderr)
    return 0


def add_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "solve",
        help="solve a .npy/.csv file of fingertip targets (N x 2 for a finger, N x T x 3 for a hand)",
        description="Solve the targets of a .npy or .csv file with a finger or a hand, chunk by chunk, and write "
        "the joints, the errors and the statuses (.npy or .csv) to --out, all of them or, if the run fails, none. "
        "`fingerik info MODEL` prints the columns the targets need.",
    )
    parser.add_argument("model", help="a paper finger (index, middle, ring, little), a bundled hand or a URDF file")
    parser.add_argument("targets", type=Path, help="N x 2 (x, y), N x T x 3 or N x 3T targets in metres")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument(
        "--tips",
        type=arguments.names,
        default=None,
        metavar="LINKS",
        help="tip links of a hand, in order (one for a finger)",
    )
    parser.add_argument("--format", choices=("npy", "csv"), default=None, help="outputs (default: the targets')")
    parser.add_argument("--chunk", type=arguments.count(1), default=65_536, metavar="N", help="targets per chunk")
    parser.add_argument(
        "--restarts",
        type=arguments.count(1),
        default=None,
        metavar="K",
        help="starts per target at most (default: solve_dls's, 32 in rounds)",
    )
    parser.add_argument(
        "--tolerance", type=arguments.positive_float, default=None, metavar="M", help="SOLVED within, m"
    )
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="(default float64)")
    parser.add_argument("--solver", choices=("dls", "exact"), default="dls", help="exact: the paper's fingers only")
    parser.add_argument(
        "--weights", type=arguments.weights, default=None, metavar="W", help="per-tip weights w1,w2,..."
    )
    parser.add_argument(
        "--strict", action="store_true", help=f"exit status {NOT_SOLVED} if any target is not SOLVED (outputs written)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=run, writes_files=True)
