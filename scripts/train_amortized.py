"""Train the amortized IK networks (``fingerik_torch.solve.amortized``) with the FK loss alone.

    python scripts/train_amortized.py                    # the four presets -> models/amortized_<finger>.pt
    python scripts/train_amortized.py --finger index --steps 500 --out results/models

Deterministic for a seed on a given machine (one CPU thread by default). Prints the raw accuracy
of each trained model over a dense area-uniform reachable sample.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from fingerik_torch import PRESETS, CoupledFinger
from fingerik_torch.solve.amortized import MODELS_DIR, AmortizedIK, sample_reachable, train_amortized

EVALUATION_TARGETS = 200_000
EVALUATION_SEED = 12345


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--finger", choices=[*PRESETS, "all"], default="all", help="preset to train (default all)")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps (default 3000)")
    parser.add_argument("--batch-size", type=int, default=1024, help="targets per step (default 1024)")
    parser.add_argument("--lr", type=float, default=1e-2, help="initial learning rate, cosine decay (default 1e-2)")
    parser.add_argument("--hidden", type=int, nargs="+", default=[32, 32], help="hidden widths (default 32 32)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights and the targets (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--out", type=Path, default=MODELS_DIR, help=f"output folder (default {MODELS_DIR})")
    return parser.parse_args(argv)


def raw_accuracy(model: AmortizedIK) -> tuple[float, float]:
    """Median and max fingertip error (metres) of the raw network over a dense reachable sample."""
    finger = CoupledFinger(model.spec)
    generator = torch.Generator().manual_seed(EVALUATION_SEED)
    targets = sample_reachable(finger, (EVALUATION_TARGETS,), generator)
    with torch.no_grad():
        error = model.fingertip_error(targets)
    return float(error.median()), float(error.max())


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    names = list(PRESETS) if args.finger == "all" else [args.finger]
    for name in names:
        start = time.perf_counter()
        model = AmortizedIK(name, hidden=args.hidden, seed=args.seed)
        losses = train_amortized(
            model, steps=args.steps, batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed
        )
        median, worst = raw_accuracy(model)
        training = {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "seed": args.seed,
            "final_loss_mm2": losses[-1],
            "raw_median_error_m": median,
            "raw_max_error_m": worst,
        }
        path = model.save(args.out / f"amortized_{name}.pt", training=training)
        print(
            f"{name}: {time.perf_counter() - start:.1f} s, loss {losses[0]:.3g} -> {losses[-1]:.3g} mm^2, "
            f"raw error median {median * 1e3:.4f} mm, max {worst * 1e3:.4f} mm -> {path} "
            f"({path.stat().st_size / 1024:.1f} KiB)",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
