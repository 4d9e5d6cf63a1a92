"""The benchmark: ``fingerik benchmark`` (or ``python -m fingerik_torch.benchmark``).

Each suite is a module of this package with ``TITLE``, ``add_arguments(parser)``,
``check_arguments(args) -> str | None`` and ``run(args, devices) -> common.Suite``; ``SUITES`` names
them in the order they run. A suite's options carry its name (``--hand-fk-n``), except the finger
suite's, which came first. Every speed claim is a ratio measured side by side in one run against a
baseline written in the suite (pytorch-kinematics, or the plain eager PyTorch a user would write).
"""

from __future__ import annotations

__all__ = ["SUITES", "main"]

SUITES: dict[str, str] = {
    "finger": "finger",
    "hand_fk": "hand_fk",
    "learner": "learner",
    "hand_ik": "hand_ik",
    "latency": "latency",
    "retarget": "retarget",
}
"""Suite name -> module of this package."""


def main(argv: list[str] | None = None, prog: str = "fingerik benchmark") -> int:
    """Run the benchmark command line; see ``fingerik benchmark --help``."""
    from .run import main as run_main

    return run_main(argv, prog)
