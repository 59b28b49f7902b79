"""Latency of the inference engine per backend, with its parity against fp32 eager.

    .venv/bin/python benchmarks/inference.py                       # everything (several minutes on 2 cores)
    .venv/bin/python benchmarks/inference.py --nets lite --sizes 256x320 --repeats 20
    .venv/bin/python benchmarks/inference.py --model models/monopcc_efficientnet_synthetic.pt --sizes 256x320 \
        --backends fp32,channels_last,onnx,openvino,auto

For each DepthNet (lite, efficientnet_lite0 with the EfficientNet PoseNet, monovit; or, with `--model`, the
model's own networks, labelled by the model's DepthNet) and each network input size, one engine per backend
is built on the same weights (random, or the model's); the backends then run in interleaved rounds on
frames of the sample bag, each first in turn, so that a noisy shared machine (and a runtime whose threads
linger after it) slows them alike. Backend `auto` races the others
at start-up (or reads its race from the cache) and runs as the one it chose. OpenMP's workers wait
passively (`monopcc.inference.threads`), as in depth_node. Printed per backend: median and p95
of the DepthNet forward, the PoseNet forward, the engine's own overhead (prepare + postprocess, i.e.
everything except the forwards) and the whole frame; then the parity of each backend's depth against fp32
eager on the same frames (max and median |Δdepth|, Abs Rel; refused above 1 %). Times are median, p95
and minimum: where other jobs share the cores, the minimum is the best estimate of the uncontended cost.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from monopcc.inference.threads import wait_passively  # noqa: E402

wait_passively()  # before torch is loaded, as depth_node does

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.common import SAMPLE_BAG, machine, sample_frames  # noqa: E402
from monopcc.inference.backends import BackendRejected, BackendUnavailable  # noqa: E402
from monopcc.inference.engine import Engine, abs_rel  # noqa: E402
from monopcc.inference.model_file import resolve_model  # noqa: E402
from monopcc.networks import PoseNet, build_depth_net  # noqa: E402


def percentiles(values) -> str:
    """median, p95 and minimum in ms: on a shared machine the minimum is the closest to the uncontended time."""
    values = np.asarray(values) * 1e3
    median, p95 = np.percentile(values, (50, 95))
    return f"{median:6.1f} {p95:6.1f} {values.min():6.1f}"


def bench_size(nets, name: str, height: int, width: int, backends: list[str], frames, repeats: int) -> None:
    engines = {}
    for backend in backends:
        device = "cuda" if backend == "cuda" else "cpu"
        started = time.perf_counter()
        try:
            engines[backend] = Engine(*nets, input_height=height, input_width=width, min_depth=0.1, max_depth=100.0,
                                      backend=backend, device=device, check_parity=False)
        except (BackendUnavailable, BackendRejected) as error:
            print(f"  {backend:14s} unavailable: {error}")
            continue
        if backend == "compile":
            print(f"  compile: built and warmed up in {time.perf_counter() - started:.1f} s")
        if engines[backend].race is not None:
            print(f"  {engines[backend].race}")
    timings = {b: {"depth": [], "pose": [], "overhead": [], "total": []} for b in engines}
    depths = {b: [] for b in engines}
    names = list(engines)
    for i in range(repeats):
        for backend in names[i % len(names):] + names[:i % len(names)]:  # each goes first in turn
            engine = engines[backend]
            started = time.perf_counter()
            result = engine.infer(frames[i % len(frames)])
            total = time.perf_counter() - started
            if i == 0:
                continue  # the first frame has no previous one: no pose
            timings[backend]["depth"].append(result.timings["depth_forward"])
            timings[backend]["pose"].append(result.timings["pose_forward"])
            timings[backend]["overhead"].append(result.overhead)
            timings[backend]["total"].append(total)
            depths[backend].append(result.depth)
    print(f"  {'backend':14s} {name + ' DepthNet':>20s} {'PoseNet':>20s} {'engine overhead':>20s} {'whole frame':>20s}"
          "   (median p95 min, ms)   whole frame ÷ the fastest named backend's (medians)")
    medians = {backend: float(np.median(t["total"])) for backend, t in timings.items()}
    fastest = min((m for backend, m in medians.items() if backend != "auto"), default=math.nan)
    for backend, engine in engines.items():
        t = timings[backend]
        label = f"auto→{engine.backend}" if backend == "auto" else backend
        print(f"  {label:14s} {percentiles(t['depth'])} {percentiles(t['pose'])} {percentiles(t['overhead'])} "
              f"{percentiles(t['total'])}   {medians[backend] / fastest:5.2f}")
    if "fp32" in depths:
        for backend in engines:
            if backend == "fp32":
                continue
            diffs = np.concatenate([np.abs(a - b)[np.isfinite(a - b)] for a, b in zip(depths[backend], depths["fp32"])])
            rel = float(np.mean([abs_rel(a, b) for a, b in zip(depths[backend], depths["fp32"])]))
            verdict = "accepted" if rel <= 0.01 else "REFUSED"
            print(f"  parity {backend:14s} max |Δdepth| {diffs.max():.2e} m, median {np.median(diffs):.2e} m, "
                  f"Abs Rel vs fp32 {rel:.2e} ({verdict})")


def networks(args):
    """(DepthNet name, where the weights come from, (depth_net, pose_net)) for each network pair to time: the
    model's one pair with `--model`, else each of `--nets` with random weights."""
    if args.model:
        model = resolve_model(args.model)
        yield model.depth_net_name, f"weights of {Path(args.model).name}", (model.depth_net, model.pose_net)
        return
    torch.manual_seed(0)
    for name in args.nets.split(","):
        pose_encoder = "efficientnet_lite0" if name == "efficientnet_lite0" else "resnet18"
        yield name, "random weights", (build_depth_net(name).eval(), PoseNet(encoder=pose_encoder).eval())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nets", default="lite,efficientnet_lite0,monovit",
                        help="DepthNets to time (lite, efficientnet_lite0 with its PoseNet, monovit)")
    parser.add_argument("--sizes", default="128x160,192x256,256x320", help="HxW network input sizes")
    parser.add_argument("--backends", default="fp32,channels_last,bf16,onnx,openvino,auto"
                        + (",cuda" if torch.cuda.is_available() else ""),
                        help="backends to compare (add compile to try it)")
    parser.add_argument("--repeats", type=int, default=12, help="frames per backend and size (lite)")
    parser.add_argument("--monovit-repeats", type=int, default=5, help="frames per backend and size (monovit)")
    parser.add_argument("--model", help="model file or official folder: time its networks instead of --nets' "
                        "(default: random init)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"machine: {machine()}")
    frames = sample_frames(SAMPLE_BAG, 8)
    print(f"frames: {len(frames)} of {SAMPLE_BAG.name}, {frames[0].shape[1]}×{frames[0].shape[0]}; "
          f"load average before: {os.getloadavg()[0]:.2f}")
    for name, what, nets in networks(args):
        for size in args.sizes.split(","):
            height, width = (int(v) for v in size.split("x"))
            print(f"\n{name} DepthNet + PoseNet ({what}) at {height}×{width}, batch 1:")
            bench_size(nets, name, height, width, args.backends.split(","), frames,
                       (args.monovit_repeats if name == "monovit" else args.repeats) + 1)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
