"""Run the benchmark from a source checkout: ``python scripts/benchmark.py --out results/bench``.

The benchmark itself is the package ``fingerik_torch.benchmark`` (also ``fingerik benchmark``).
"""

import sys

from fingerik_torch.benchmark import main

if __name__ == "__main__":
    sys.exit(main(prog="python scripts/benchmark.py"))
