"""Which depths do the recordings hold, to choose a model's depth range (`--min-depth`, `--max-depth`) from?
Answer: benchmarks/RESULTS.md, "A range made for endoscopes".

    .venv/bin/python -m benchmarks.probes.depth_range "data/varied/train/*" "data/narrow/train/*" bags/synthetic_colon

Per set of bags (a path or a glob), the nearest and farthest valid ground-truth depth and the 0.1, 1, 50, 99
and 99.9 % quantiles, in millimetres, over every `--every`-th frame and every 13th valid pixel of it.
"""
from __future__ import annotations

import argparse
import glob
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from monopcc.evaluation.scoring import EvalSettings, read_sequence  # noqa: E402

QUANTILES = (0.0, 0.001, 0.01, 0.5, 0.99, 0.999, 1.0)


def depth_quantiles(bags: list, every: int) -> np.ndarray:
    """The QUANTILES of the valid ground-truth depth (metres) of every `every`-th frame of `bags`."""
    values = []
    for bag in bags:
        for frame in read_sequence(bag, EvalSettings(frame_step=every)):
            if frame.depth is not None:
                depth = frame.depth[np.isfinite(frame.depth) & (frame.depth > 0)]
                values.append(depth[::13])
    if not values:
        raise SystemExit(f"no ground-truth depth in {', '.join(map(str, bags))}")
    return np.quantile(np.concatenate(values), QUANTILES)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sets", nargs="+", help="bags, or globs of bags, one set each")
    parser.add_argument("--every", type=int, default=10, help="every N-th frame")
    args = parser.parse_args(argv)
    print("| set | " + " | ".join("nearest" if q == 0 else "farthest" if q == 1 else f"{100 * q:g} %"
                                  for q in QUANTILES) + " |  (mm)")
    print("|---" * (len(QUANTILES) + 1) + "|")
    for pattern in args.sets:
        bags = sorted(glob.glob(pattern)) or [pattern]
        print(f"| {pattern} | " + " | ".join(f"{1e3 * v:.1f}" for v in depth_quantiles(bags, args.every)) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
