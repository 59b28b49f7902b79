"""Training throughput (target images/s) of warm-up and follow-up steps, float32 vs bf16 networks.

One step = forward of the step's losses, backward and AdamW update, exactly as `monopcc.training.trainer` runs it
(follow-up: EMA first warp, STM, cycle, L_pcp). Batches are random images already in memory, so data
loading is not counted. bf16 autocasts the networks only (`trainer.autocast_networks`); geometry,
sampling and losses stay float32. Fp32 and bf16 are timed alternately in one run; the median of
`--repeats` steps after `--warmup` untimed ones is reported, with the bf16/fp32 speed-up.

    .venv/bin/python -m benchmarks.train_throughput                      # 128×160 and 256×320, batch 4, CPU
    .venv/bin/python -m benchmarks.train_throughput --device cuda --batch-size 12
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import bf16_supported, make_batch, time_steps  # noqa: E402
from monopcc.training.trainer import FOLLOWUP, WARMUP
from monopcc.training.config import TrainConfig



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["128x160", "256x320"], help="HxW")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    precisions = [False] + ([True] if bf16_supported(device) else [])
    print(f"device {args.device}, {args.threads} threads, batch {args.batch_size}, torch {torch.__version__}, "
          f"bf16 {'supported' if len(precisions) == 2 else 'not supported'}; median of {args.repeats} steps")
    print("| size | phase | fp32 s/step | fp32 images/s | bf16 s/step | bf16 images/s | bf16 speed-up |")
    print("|---|---|---|---|---|---|---|")
    for size in args.sizes:
        height, width = (int(v) for v in size.lower().split("x"))
        config = TrainConfig(height=height, width=width, batch_size=args.batch_size, device=args.device)
        batch = make_batch(args.batch_size, height, width, device)
        for phase in (WARMUP, FOLLOWUP):
            seconds = [time_steps(config, batch, phase, bf16, args.warmup, args.repeats) for bf16 in precisions]
            cells = [f"{s:.3f} | {args.batch_size / s:.2f}" for s in seconds]
            speedup = f"{seconds[0] / seconds[1]:.2f}×" if len(seconds) == 2 else "–"
            print(f"| {size} | {phase} | {' | '.join(cells)}{' | – | –' if len(seconds) == 1 else ''} | {speedup} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
