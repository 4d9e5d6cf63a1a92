"""The benchmark's command line: pick suites, run them side by side, write ``benchmark.json`` and ``benchmark.md``."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

from ..output import OneLineErrorParser, output_files, write_text
from . import SUITES
from .common import Suite, attempt, finite, machine


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Adds ``(default: ...)`` once: not to flags, to None defaults, or to help that names its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False) or "default" in text:
            return text
        return super()._get_help_string(action) or text


def suite_modules(names: Sequence[str]) -> list[ModuleType]:
    return [importlib.import_module(f".{SUITES[name]}", __package__) for name in names]


def build_parser(prog: str = "fingerik benchmark") -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog=prog,
        description="Benchmark the solvers and kinematics against pytorch-kinematics and plain eager PyTorch.",
        formatter_class=_Help,
    )
    parser.add_argument("--suites", nargs="+", choices=list(SUITES), default=list(SUITES), help="suites to run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the targets and the restarts")
    parser.add_argument("--devices", nargs="+", default=None, help="devices (default: cpu, and cuda if present)")
    parser.add_argument("--min-seconds", type=float, default=0.5, help="repeat a timing until this much is spent")
    parser.add_argument("--max-repeats", type=int, default=5, help="at most this many timed repeats (best is kept)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory runs")
    parser.add_argument("--out", type=Path, default=None, help="folder for benchmark.json and benchmark.md")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    for module in suite_modules(list(SUITES)):
        module.add_arguments(parser)
    return parser


def parse_args(argv: Sequence[str] | None, prog: str = "fingerik benchmark") -> argparse.Namespace:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.max_repeats < 1 or args.min_seconds < 0:
        parser.error("--max-repeats must be >= 1 and --min-seconds >= 0")
    for module in suite_modules(args.suites):
        problem = module.check_arguments(args)
        if problem:
            parser.error(problem)
    return args


def _run_suite(name: str, args: argparse.Namespace, devices: list[str]) -> Suite:
    """The suite's results; a suite that fails as a whole is written as skipped with its error, so the others
    (and the report) still are."""
    skipped: list[dict[str, str]] = []
    suite = attempt(skipped, f"the {name} suite", partial(suite_modules([name])[0].run, args, devices))
    return suite if suite is not None else Suite(name, [], [], "The suite failed; nothing was measured.\n", skipped)


def run_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    devices = args.devices or ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    suites = [_run_suite(name, args, devices) for name in args.suites]
    settings = {key: (str(value) if isinstance(value, Path) else value) for key, value in vars(args).items()}
    return {
        "machine": {**machine(), "load_average_1min_at_start": load_before},
        "settings": settings,
        "suites": {suite.name: {"rows": suite.rows, "bars": suite.bars, "skipped": suite.skipped} for suite in suites},
        "tables": {suite.name: suite.table for suite in suites},
    }


def markdown(report: dict[str, Any]) -> str:
    info = report["machine"]
    lines = [
        f"Machine: {info['cpu']}, {info['cores']} cores ({info['torch_threads']} torch threads)"
        + (f", GPU {info['gpu']}" if info["gpu"] else ", no GPU")
        + f"; torch {info['torch']}, pytorch-kinematics {info['pytorch_kinematics']}; 1-min load average "
        f"{info['load_average_1min_at_start']:.1f} at the start, {info['load_average_1min']:.1f} at the end.",
    ]
    for name, suite in report["suites"].items():
        module = suite_modules([name])[0]
        lines += ["", f"## {module.TITLE}", "", report["tables"][name].rstrip("\n")]
        lines += [f"\nSkipped {item['method']}: {item['error']}" for item in suite["skipped"]]
        if suite["bars"]:
            lines += ["", "| bar | measured | verdict |", "|---|---|---|"]
            lines += [f"| {b['bar']} | {b['value']} | {b['verdict']} |" for b in suite["bars"]]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None, prog: str = "fingerik benchmark") -> int:
    args = parse_args(argv, prog)
    report = run_benchmark(args)
    table = markdown(report)
    print(table, end="")
    for suite in report["suites"].values():
        for bar in suite["bars"]:
            print(f"{bar['verdict']}: {bar['bar']}: {bar['value']}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        report = {key: value for key, value in report.items() if key != "tables"}
        with output_files():  # both files or neither, never a half-written one
            write_text(args.out / "benchmark.json", json.dumps(finite(report), indent=2, allow_nan=False) + "\n")
            write_text(args.out / "benchmark.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
