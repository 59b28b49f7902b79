"""Does a follow-up step cost at most 1.6× a warm-up step (forward + backward + optimizer step each)?
Answer: benchmarks/RESULTS.md, "Rerun on the idle machine".

One warm-up step and one follow-up step timed side by side.

Both use the lite DepthNet and PoseNet on the same random batch; the follow-up step runs the full
method (cycle + STM + EMA first warp + L_pcp). Steps alternate so that load on the machine hits
both alike. Each step is timed by the wall clock and by this process's CPU time (all its threads);
on a shared machine the CPU time is the steadier figure, since waiting for a core is not counted.
When the machine has more runnable threads than cores, PyTorch's worker threads also spin at their
barriers, which inflates both clocks; `--threads 1` then gives the cleanest figure.

    .venv/bin/python -m benchmarks.probes.step_ratio                      # 128×160, batch 4, 2 threads
    .venv/bin/python -m benchmarks.probes.step_ratio --repeats 10 --threads 1
"""
import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import make_batch  # noqa: E402
from monopcc.method.ema import EMA  # noqa: E402
from monopcc.method.steps import LossConfig, followup_losses, warmup_losses  # noqa: E402
from monopcc.networks import PoseNet, build_depth_net  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    config = LossConfig()
    nets = torch.nn.ModuleDict({"depth": build_depth_net("lite"), "pose": PoseNet()}).train()
    ema = EMA(nets)
    optimizer = torch.optim.AdamW(nets.parameters(), lr=1e-5)
    batch = make_batch(args.batch_size, args.height, args.width, sources=len(config.frame_offsets))

    def warmup_step():
        losses = warmup_losses(nets["depth"], nets["pose"], batch, config)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()

    def followup_step():
        losses = followup_losses(nets["depth"], nets["pose"], ema.module["depth"], ema.module["pose"], batch, config)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()
        ema.update(nets, 1)

    steps = {"warm-up": warmup_step, "follow-up": followup_step}
    clocks = {"wall": time.perf_counter, "cpu": time.process_time}
    times = {(name, clock): [] for name in steps for clock in clocks}
    warmup_step(), followup_step()  # first calls allocate and build the convolution kernels
    for _ in range(args.repeats):
        for name, step in steps.items():
            start = {clock: read() for clock, read in clocks.items()}
            step()
            for clock, read in clocks.items():
                times[name, clock].append(read() - start[clock])

    print(f"{args.height}x{args.width}, batch {args.batch_size}, CPU, {args.threads} threads, "
          f"lite DepthNet + PoseNet, {args.repeats} alternating repeats:")
    for clock in clocks:
        warm, follow = times["warm-up", clock], times["follow-up", clock]
        print(f"  {clock:4s} time  warm-up {statistics.median(warm):.3f} s (min {min(warm):.3f}), "
              f"follow-up {statistics.median(follow):.3f} s (min {min(follow):.3f}); "
              f"ratio {statistics.median(follow) / statistics.median(warm):.2f} (medians), "
              f"{min(follow) / min(warm):.2f} (minimums)")
    print("  target: follow-up <= 1.6 x warm-up")

if __name__ == "__main__":
    main()
