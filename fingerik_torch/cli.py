"""The ``fingerik`` command line: ``demo``, ``info``, ``draw``, ``solve`` (a file of targets), ``retarget``
(a recording of human hand keypoints), ``reproduce``, ``study``, ``benchmark``.

Bad input (an unknown finger, a negative count, an output path that cannot be written) ends with
one line ``fingerik: error: ...`` on stderr and exit status 2, never a traceback. Every command writes
its files all or nothing (``reproduce.io.output_files``): a run that fails leaves the earlier outputs as
they were, and its message says so. Each command is one ``_add_<command>`` function in ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

import torch

from .finger import CoupledFinger
from .spec import PRESETS

USAGE_ERROR = 2
NOT_SOLVED = 1  # `fingerik solve --strict`: some target was not SOLVED
DESCRIPTION = """\
Inverse kinematics of coupled humanoid fingers (Kim 2014) and of URDF hands.

Each command has its own --help. Bad input ends with one line on stderr and exit status 2; a run that
fails writes none of its files (earlier ones stay as they were)."""
TRAJECTORY_FINGERS = ("index", "middle")  # the fingers with a Table 2 trajectory
STUDY_MAX_ITERATIONS = 5000


class CommandError(Exception):
    """Bad command-line input found after parsing; its message is the one-line error."""


class OneLineErrorParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (no usage block), exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _count(minimum: int) -> Callable[[str], int]:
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


def _seed(text: str) -> int:
    """A seed of torch.Generator and of the rate rule's xi streams: an integer in [0, 2**64)."""
    value = _count(0)(text)
    if value >= 1 << 64:
        raise argparse.ArgumentTypeError(f"expected a seed in [0, 2**64), got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _fingers(text: str) -> tuple[str, ...]:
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


def demo(args: argparse.Namespace) -> int:
    """Print FK, the Jacobian and the workspace of each preset finger."""
    theta = torch.tensor([math.radians(args.theta1), math.radians(args.theta2)], dtype=torch.float64)
    print(f"theta = ({args.theta1:g}, {args.theta2:g}) deg")
    for spec in PRESETS.values():
        finger = CoupledFinger(spec)
        tip, jacobian = finger(theta) * 1e3, finger.jacobian(theta) * 1e3
        r_min, r_max = (1e3 * float(r) for r in finger.reach)
        theta3 = math.degrees(finger.joints(theta)[2])
        rows = ", ".join(f"[{row[0]:8.3f}, {row[1]:8.3f}]" for row in jacobian.tolist())
        print(
            f"{spec.name:>6}: tip = ({tip[0]:8.3f}, {tip[1]:8.3f}) mm, theta3 = {theta3:6.2f} deg, J = [{rows}] mm/rad"
        )
        print(
            f"{'':>6}  theta2,max = {math.degrees(finger.theta2_max):.2f} deg, theta2* = "
            f"{math.degrees(finger.theta2_singular):.2f} deg, reach = [{r_min:.2f}, {r_max:.2f}] mm"
        )
    return 0


def reproduce(args: argparse.Namespace) -> int:
    """Section 4: the online learner on the Table 2 trajectories, Figs 4-11, the workspace, the summary."""
    from .reproduce.io import prepare_output_dir
    from .reproduce.paper import ReproduceSettings, run_reproduce

    out = prepare_output_dir(args.out)
    seed = {} if args.seed is None else {"seed": args.seed}  # None: ReproduceSettings' DEFAULT_SEED
    settings = ReproduceSettings(
        **seed, fingers=args.fingers, num_targets=args.targets, max_iterations=args.max_iterations
    )
    for path in run_reproduce(settings, out, progress=not args.quiet):
        print(path)
    if args.study:  # the study's own defaults: seeds 0.., its iteration cap
        return study(argparse.Namespace(**{**vars(args), "seed": 0, "max_iterations": STUDY_MAX_ITERATIONS}))
    return 0


def study(args: argparse.Namespace) -> int:
    """The adaptive-rate study: iterations to converge over many seeds, adaptive against fixed rates and Adam."""
    from .reproduce.io import prepare_output_dir
    from .reproduce.study import StudySettings, run_study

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


def benchmark(args: argparse.Namespace) -> int:
    """Run the benchmark (``fingerik_torch.benchmark``) with the remaining arguments."""
    from .benchmark import main as benchmark_main

    return benchmark_main(list(args.arguments))


def solve(args: argparse.Namespace) -> int:
    """Solve a .npy/.csv file of targets with a finger or a hand (``fingerik_torch.solve.command``)."""
    from .solve.command import SolveInputError, SolveJob, run_solve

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


def info(args: argparse.Namespace) -> int:
    """Print a model's joints, couplings, limits, tips and the CSV header of its targets."""
    from .urdf.info import hand_info

    try:
        print(hand_info(args.model, tips=args.tips))
    except (ValueError, OSError) as error:
        raise CommandError(f"cannot load the model {args.model!r}: {error}".replace("\n", " ")) from None
    return 0


def draw(args: argparse.Namespace) -> int:
    """Draw a model at a few fractions of its joint ranges, one panel per pose, into a PNG."""
    from .model.draw import draw_hand, poses_between_limits
    from .reproduce.io import output_files, prepare_output_dir
    from .urdf import load_hand
    from .urdf.load import model_file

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


def _names(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected link names separated by commas, e.g. index_tip,thumb_tip")
    return names


def _weights(text: str) -> tuple[float, ...]:
    try:
        weights = tuple(float(value) for value in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
    if not all(math.isfinite(value) and value >= 0 for value in weights):
        raise argparse.ArgumentTypeError(f"weights must be finite and >= 0, got {text!r}")
    return weights


def _fractions(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(value) for value in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, e.g. 0,0.5,1, got {text!r}") from None
    if not all(0.0 <= value <= 1.0 for value in values):
        raise argparse.ArgumentTypeError(f"expected fractions of the joint ranges in [0, 1], got {text!r}")
    return values


def _add_demo_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("demo", help="print FK, Jacobian and workspace of the four fingers")
    parser.add_argument("--theta1", type=float, default=20.0, help="MCP angle in degrees")
    parser.add_argument("--theta2", type=float, default=45.0, help="PIP angle in degrees")
    parser.set_defaults(run=demo)


def _add_info_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "info",
        help="a model's joints, mimic couplings, limits, tips and the CSV columns of its targets",
        description="Print the independent joints (the columns of q) with their limits, the mimic joints with "
        "their couplings (multiplier, offset), the tips in order and the CSV header a `fingerik solve` input needs.",
    )
    parser.add_argument("model", help="a bundled model (hand16, coupled_hand, index, ...) or a URDF file")
    parser.add_argument("--tips", type=_names, default=None, metavar="LINKS", help="tip links, in order")
    parser.set_defaults(run=info)


def _add_draw_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "draw",
        help="draw a model's skeleton at a few poses into a PNG",
        description="Draw a model's links and tips in 3-D (metres, equal axes), one panel per pose: each pose "
        "puts every independent joint the same fraction of the way from its lower to its upper limit.",
    )
    parser.add_argument("model", help="a bundled model (hand16, coupled_hand, index, ...) or a URDF file")
    parser.add_argument("--out", required=True, type=Path, metavar="PNG", help="the picture to write")
    parser.add_argument(
        "--poses", type=_fractions, default=(0.0, 0.45, 0.9), metavar="F", help="fractions (default 0,0.45,0.9)"
    )
    parser.add_argument("--tips", type=_names, default=None, metavar="LINKS", help="tip links, drawn as dots")
    parser.set_defaults(run=draw, writes_files=True)


def _add_solve_parser(commands: argparse._SubParsersAction) -> None:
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
        "--tips", type=_names, default=None, metavar="LINKS", help="tip links of a hand, in order (one for a finger)"
    )
    parser.add_argument("--format", choices=("npy", "csv"), default=None, help="outputs (default: the targets')")
    parser.add_argument("--chunk", type=_count(1), default=65_536, metavar="N", help="targets per chunk")
    parser.add_argument("--restarts", type=_count(1), default=1, metavar="K", help="starts per target (default 1)")
    parser.add_argument("--tolerance", type=_positive_float, default=None, metavar="M", help="SOLVED within, m")
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="(default float64)")
    parser.add_argument("--solver", choices=("dls", "exact"), default="dls", help="exact: the paper's fingers only")
    parser.add_argument("--weights", type=_weights, default=None, metavar="W", help="per-tip weights w1,w2,...")
    parser.add_argument(
        "--strict", action="store_true", help=f"exit status {NOT_SOLVED} if any target is not SOLVED (outputs written)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=solve, writes_files=True)


def _add_learning_options(parser: argparse.ArgumentParser, max_iterations: int) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument(
        "--fingers",
        type=_fingers,
        default=TRAJECTORY_FINGERS,
        metavar="NAMES",
        help="comma-separated fingers with a Table 2 trajectory (default: index,middle)",
    )
    parser.add_argument(
        "--targets", type=_count(1), default=None, metavar="N", help="targets along each trajectory (default 20)"
    )
    parser.add_argument(
        "--max-iterations",
        type=_count(1),
        default=max_iterations,
        metavar="N",
        help=f"iterations allowed per target (default {max_iterations})",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_reproduce_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "reproduce", help="the paper's Section 4: Figs 4-11, the workspace figure and the summary tables"
    )
    _add_learning_options(parser, max_iterations=20000)
    parser.add_argument(
        "--seed", type=_seed, default=None, help="seed of the initial weights and of xi (default 0, see README)"
    )
    parser.add_argument(
        "--study",
        action="store_true",
        help="also run the adaptive-rate study (seeds 0.., at most 5000 iterations per target)",
    )
    parser.add_argument("--seeds", type=_count(1), default=20, metavar="N", help="seeds of the study")
    parser.add_argument("--adam-lr", type=_positive_float, default=0.01, metavar="LR", help="Adam's lr")
    parser.set_defaults(run=reproduce, writes_files=True)


def _add_study_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "study", help="adaptive learning rate (two readings) against fixed rates and Adam over many seeds"
    )
    _add_learning_options(parser, max_iterations=STUDY_MAX_ITERATIONS)
    parser.add_argument("--seed", type=_seed, default=0, help="first seed (default 0)")
    parser.add_argument("--seeds", type=_count(1), default=20, metavar="N", help="number of seeds (default 20)")
    parser.add_argument(
        "--adam-lr", type=_positive_float, default=0.01, metavar="LR", help="torch.optim.Adam's lr (default 0.01)"
    )
    parser.set_defaults(run=study, writes_files=True)


def _add_benchmark_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "benchmark", help="the benchmark against pytorch-kinematics and plain PyTorch (see its --help)", add_help=False
    )
    # every further argument goes to the benchmark's own parser
    parser.set_defaults(run=benchmark, forward_arguments=True, writes_files=True)


def _add_retarget_parser(commands: argparse._SubParsersAction) -> None:
    from .retarget.command import add_parser

    add_parser(commands)


COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    _add_demo_parser,
    _add_info_parser,
    _add_draw_parser,
    _add_solve_parser,
    _add_retarget_parser,
    _add_reproduce_parser,
    _add_study_parser,
    _add_benchmark_parser,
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
    from .reproduce.io import OutputError, discarded_note, output_files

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


if __name__ == "__main__":
    sys.exit(main())
