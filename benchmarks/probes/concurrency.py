"""Does running the DepthNet and the PoseNet of one frame at the same time pay on this CPU?
Answer: benchmarks/RESULTS.md, "Released-weights speed: MonoViT, lite and EfficientNet-Lite0 at 256×320 on the CPU".

Per frame the node runs the DepthNet on the frame and the PoseNet on (previous, frame), one after the other.
Timed here, side by side in one run, channels_last fp32 at batch 1 under `torch.inference_mode`:
- `sequential`: DepthNet then PoseNet, with the torch thread count given;
- `two threads`: the PoseNet submitted to a second Python thread while this one runs the DepthNet (torch
  releases the GIL inside its kernels), with the same thread count for torch's intra-op pool.
The networks are the bundled model's (or `--model`'s), and the ResNet18 lite nets with random weights. Printed:
median and p95 ms per frame and each figure's ratio against `sequential` at the most threads.

    .venv/bin/python -m benchmarks.probes.concurrency --sizes 256x320 --threads 2 1
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import machine  # noqa: E402
from monopcc.inference.model_file import bundled_model_path, load_model  # noqa: E402
from monopcc.networks import PoseNet, build_depth_net  # noqa: E402


def frame_times(run, repeats: int, warmup: int = 3) -> list[float]:
    """Milliseconds of each of `repeats` calls of `run()`, after `warmup` untimed ones."""
    for _ in range(warmup):
        run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append((time.perf_counter() - start) * 1e3)
    return times


def schedules(depth_net, pose_net, height: int, width: int, pool: ThreadPoolExecutor) -> dict:
    """{name: callable running one frame's DepthNet (1,3,H,W) and PoseNet (1,6,H,W)} on fixed inputs."""
    frame = torch.rand(1, 3, height, width).contiguous(memory_format=torch.channels_last)
    pair = torch.rand(1, 6, height, width).contiguous(memory_format=torch.channels_last)

    def depth():
        with torch.inference_mode():
            depth_net(frame)

    def pose():
        with torch.inference_mode():
            pose_net(pair)

    def sequential():
        depth()
        pose()

    def two_threads():
        pending = pool.submit(pose)
        depth()
        pending.result()

    return {"sequential": sequential, "two threads": two_threads}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, help="model file (default: the bundled model)")
    parser.add_argument("--sizes", nargs="+", default=["256x320"], help="HxW network input sizes")
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch intra-op thread counts")
    parser.add_argument("--repeats", type=int, default=20, help="timed frames per schedule")
    args = parser.parse_args(argv)
    model = load_model(args.model or bundled_model_path())
    torch.manual_seed(0)
    nets = {model.depth_net_name: (model.depth_net, model.pose_net),
            "lite (random)": (build_depth_net("lite"), PoseNet())}
    print(f"machine: {machine()}")
    with ThreadPoolExecutor(max_workers=1) as pool:
        for size in args.sizes:
            height, width = (int(v) for v in size.split("x"))
            for name, (depth_net, pose_net) in nets.items():
                depth_net = depth_net.float().eval().to(memory_format=torch.channels_last)
                pose_net = pose_net.float().eval().to(memory_format=torch.channels_last)
                print(f"{name} DepthNet + PoseNet at {height}×{width}, channels_last fp32, batch 1 "
                      f"(median / p95 ms per frame, ratio against sequential at {max(args.threads)} threads)")
                reference = None
                for threads in sorted(args.threads, reverse=True):
                    torch.set_num_threads(threads)
                    for schedule, run in schedules(depth_net, pose_net, height, width, pool).items():
                        times = frame_times(run, args.repeats)
                        median = statistics.median(times)
                        reference = reference or median
                        print(f"  {schedule:12s} threads {threads}  {median:7.1f} {np.percentile(times, 95):7.1f}"
                              f"  {median / reference:5.2f}×", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
