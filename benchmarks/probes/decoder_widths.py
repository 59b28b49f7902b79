"""Which decoder widths should the EfficientNet-Lite0 DepthNet have, for its inference time and size?
Answer: benchmarks/RESULTS.md, "Depth worth publishing: ImageNet encoder, varied scenes, the bundled model".

Inference time and size for several decoder widths, beside the ResNet18 lite net.

    .venv/bin/python -m benchmarks.probes.decoder_widths --size 256x320 --repeats 15

Each network runs in eval mode, channels_last, with bf16 weights and activations where the CPU has native
bf16 (else fp32), on one random frame; printed: median and minimum ms of the forward (interleaved rounds,
so that a shared machine slows all alike), parameters, and the ratio to the ResNet18 lite DepthNet.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from monopcc.inference.backends import cpu_supports_bf16  # noqa: E402
from monopcc.networks import build_depth_net  # noqa: E402

WIDTHS = ((16, 32, 64, 128, 256), (16, 24, 48, 96, 160), (16, 24, 40, 80, 128), (8, 16, 32, 64, 128))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="256x320", help="HxW")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    height, width = (int(v) for v in args.size.split("x"))
    dtype = torch.bfloat16 if cpu_supports_bf16() else torch.float32
    nets = {"lite (ResNet18)": build_depth_net("lite")}
    nets |= {f"efficientnet_lite0 {w}": build_depth_net("efficientnet_lite0", num_ch_dec=w) for w in WIDTHS}
    nets = {k: v.eval().to(memory_format=torch.channels_last, dtype=dtype) for k, v in nets.items()}
    image = torch.rand(1, 3, height, width).to(memory_format=torch.channels_last, dtype=dtype)
    times = {k: [] for k in nets}
    with torch.no_grad():
        for net in nets.values():
            net(image)
        for _ in range(args.repeats):
            for name, net in nets.items():
                start = time.perf_counter()
                net(image)
                times[name].append(time.perf_counter() - start)
    base = np.median(times["lite (ResNet18)"])
    print(f"{args.size}, {dtype}, {args.threads} threads, torch {torch.__version__}; median of {args.repeats}")
    print("| DepthNet | median ms | min ms | parameters (M) | ÷ lite |")
    print("|---|---|---|---|---|")
    for name, values in times.items():
        params = sum(p.numel() for p in nets[name].parameters()) / 1e6
        print(f"| {name} | {np.median(values) * 1e3:.1f} | {np.min(values) * 1e3:.1f} | {params:.2f} | "
              f"{np.median(values) / base:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
