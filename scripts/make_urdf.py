"""Regenerate the URDF files in models/ from the FingerSpec presets.

python scripts/make_urdf.py              # writes models/{index,middle,ring,little,hand}.urdf
python scripts/make_urdf.py --check      # exits 1 if any file differs from what would be written
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fingerik_torch.spec import PRESETS
from fingerik_torch.urdf import finger_urdf, hand_urdf


def model_files() -> dict[str, str]:
    """File name -> URDF text, for each preset finger and the hand."""
    files = {f"{name}.urdf": finger_urdf(spec) for name, spec in PRESETS.items()}
    files["hand.urdf"] = hand_urdf(tuple(PRESETS.values()))
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("models"), help="output folder (default: models)")
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    args = parser.parse_args(argv)
    stale = []
    for name, text in model_files().items():
        path = args.out / name
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
            continue
        args.out.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")
    if stale:
        print(f"stale, rerun scripts/make_urdf.py: {', '.join(stale)}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
