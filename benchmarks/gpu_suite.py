"""The GPU rows in one prepared run: engine latency and parity per precision, depth_node's rate, training throughput.

    .venv/bin/python -m benchmarks.gpu_suite --out out/gpu_suite                 # on a GPU: about 5 minutes
    .venv/bin/python -m benchmarks.gpu_suite --device cpu --smoke --out /tmp/s    # the same code on tiny sizes

Three parts, each on randomly initialised lite and MonoViT networks (speed does not depend on weights):

1. Engine: the `cuda` backend in fp32, fp16 and bf16 (with `--device cpu`: the fp32, channels_last and bf16
   CPU backends), built with its parity check against fp32 eager, then timed in interleaved rounds on the
   sample bag's frames: median and p95 of the DepthNet forward and of the whole frame (depth + pose +
   overhead), and the ratio of each to fp32 of the same run.
2. depth_node as its own process on the device, fed 60 Hz and 120 Hz: output rate and receive→publish.
3. Training steps (warm-up and follow-up phases, batch 12, as in the paper) in fp32 and in bf16 autocast:
   images per second and the bf16/fp32 ratio.

Writes OUT/gpu_suite.json (every figure) and OUT/gpu_suite.md (the tables), and prints the tables.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import (SAMPLE_BAG, bf16_supported, machine, make_batch, random_model, run_rate,  # noqa: E402
                               sample_frames, time_steps)
from monopcc.inference.backends import BackendRejected, BackendUnavailable, default_backend  # noqa: E402
from monopcc.inference.engine import Engine  # noqa: E402
from monopcc.networks import PoseNet, build_depth_net  # noqa: E402
from monopcc.training.trainer import FOLLOWUP, WARMUP
from monopcc.training.config import TrainConfig

NETS = ("lite", "monovit")


def engine_modes(device: str) -> dict:
    """{mode: Engine keyword arguments}; the first mode is the fp32 eager baseline of the ratios."""
    if device == "cpu":
        return {"fp32": dict(backend="fp32"), default_backend("cpu"): dict(backend=default_backend("cpu"))}
    return {name: dict(backend="cuda", cuda_dtype=dtype)
            for name, dtype in (("fp32", torch.float32), ("fp16", torch.float16), ("bf16", torch.bfloat16))}


def stats(seconds: list) -> dict:
    values = np.asarray(seconds) * 1e3
    return {"median_ms": float(np.median(values)), "p95_ms": float(np.percentile(values, 95))}


def bench_engines(net_name: str, device: str, size: tuple, frames: list, repeats: int) -> list:
    """One engine per mode on the same networks, timed in interleaved rounds; rows with ratios to fp32."""
    torch.manual_seed(0)
    nets = (build_depth_net(net_name).eval(), PoseNet().eval())
    engines, rows = {}, []
    for mode, kwargs in engine_modes(device).items():
        started = time.perf_counter()
        try:
            engine = Engine(*nets, input_height=size[0], input_width=size[1], min_depth=0.1, max_depth=100.0,
                            device=device, **kwargs)
        except (BackendUnavailable, BackendRejected) as error:
            rows.append({"net": net_name, "mode": mode, "error": str(error)})
            continue
        engines[mode] = (engine, time.perf_counter() - started)
    times = {mode: {"depth": [], "frame": []} for mode in engines}
    for i in range(repeats + 1):
        for mode, (engine, _) in engines.items():
            started = time.perf_counter()
            result = engine.infer(frames[i % len(frames)])
            if i > 0:  # the first frame has no pose
                times[mode]["depth"].append(result.timings["depth_forward"])
                times[mode]["frame"].append(time.perf_counter() - started)
    first = next(iter(times), None)
    baseline = {part: stats(times[first][part])["median_ms"] for part in ("depth", "frame")} if first else {}
    for mode, (engine, startup) in engines.items():
        depth, frame = stats(times[mode]["depth"]), stats(times[mode]["frame"])
        rows.append({"net": net_name, "mode": mode, "backend": engine.backend, "startup_s": startup,
                     "abs_rel_vs_fp32": engine.parity.abs_rel if engine.parity else 0.0,
                     "depth": depth, "frame": frame, "frame_hz": 1e3 / frame["median_ms"],
                     "depth_speedup": baseline["depth"] / depth["median_ms"],
                     "frame_speedup": baseline["frame"] / frame["median_ms"]})
    return rows


def bench_node(net_name: str, device: str, size: tuple, rates: list, seconds: float, frames: list) -> list:
    model = random_model(*size, depth_net=net_name)
    options = types.SimpleNamespace(backend="auto", device=device, input_size=f"{size[0]}x{size[1]}")
    rows = []
    for rate in rates:
        result = run_rate(model, rate, seconds, frames, options)
        rows.append({"net": net_name, "input_hz": rate, "depth_hz": result["depth_hz"], "dropped": result["dropped"],
                     "frames_in": result["node_in"], "receive_to_publish_ms": result["receive_to_publish"],
                     "network_ms": result["network"]})
    return rows


def bench_training(net_name: str, device: str, size: tuple, batch_size: int, warmup: int, repeats: int) -> list:
    config = TrainConfig(height=size[0], width=size[1], batch_size=batch_size, device=device, depth_net=net_name)
    batch = make_batch(batch_size, *size, torch.device(device))
    precisions = [False] + ([True] if bf16_supported(torch.device(device)) else [])
    rows = []
    for phase in (WARMUP, FOLLOWUP):
        seconds = {bf16: time_steps(config, batch, phase, bf16, warmup, repeats) for bf16 in precisions}
        for bf16, step in seconds.items():
            rows.append({"net": net_name, "phase": phase, "precision": "bf16 autocast" if bf16 else "fp32",
                         "batch": batch_size, "step_s": step, "images_per_s": batch_size / step,
                         "speedup": seconds[False] / step})
    return rows


def markdown(report: dict) -> str:
    pair = lambda v: f"{v['median_ms']:.2f} / {v['p95_ms']:.2f}"  # noqa: E731
    lines = [f"Machine: {report['machine']}", "", f"Engine at {report['size']}, batch 1 (median / p95 ms; "
             "× = fp32 median / this median, same run):", "",
             "| net | mode | backend | Abs Rel vs fp32 | DepthNet | × | whole frame | × | Hz | start-up s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["engine"]:
        if "error" in r:
            lines.append(f"| {r['net']} | {r['mode']} | unavailable: {r['error']} |||||||")
            continue
        lines.append(f"| {r['net']} | {r['mode']} | {r['backend']} | {r['abs_rel_vs_fp32']:.1e} | "
                     f"{pair(r['depth'])} | {r['depth_speedup']:.2f} | {pair(r['frame'])} | {r['frame_speedup']:.2f} | "
                     f"{r['frame_hz']:.1f} | {r['startup_s']:.1f} |")
    lines += ["", "depth_node (backend auto), receive→publish and network median / p95 ms:", "",
              "| net | input Hz | depth Hz | dropped / in | receive→publish | network |", "|---|---|---|---|---|---|"]
    for r in report["node"]:
        lines.append(f"| {r['net']} | {r['input_hz']:.0f} | {r['depth_hz']:.1f} | {r['dropped']} / {r['frames_in']} | "
                     f"{r['receive_to_publish_ms'][0]:.1f} / {r['receive_to_publish_ms'][1]:.1f} | "
                     f"{r['network_ms'][0]:.1f} / {r['network_ms'][1]:.1f} |")
    lines += ["", "Training steps (median s/step; × = fp32 s/step / this):", "",
              "| net | phase | precision | batch | s/step | images/s | × |", "|---|---|---|---|---|---|---|"]
    for r in report["training"]:
        lines.append(f"| {r['net']} | {r['phase']} | {r['precision']} | {r['batch']} | {r['step_s']:.3f} | "
                     f"{r['images_per_s']:.1f} | {r['speedup']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="cuda[:N], or cpu to try the code path")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes and few repeats (CI)")
    parser.add_argument("--out", type=Path, required=True, help="folder for gpu_suite.json and gpu_suite.md")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu_suite: torch sees no CUDA GPU; use --device cpu", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    size, repeats, rates, seconds, batch, steps, nets = (256, 320), 50, [60.0, 120.0], 8.0, 12, (2, 5), NETS
    if args.smoke:  # the lite nets only: MonoViT's engine, node and training paths take minutes on a CPU
        size, repeats, rates, seconds, batch, steps, nets = (64, 96), 2, [60.0], 1.0, 1, (0, 1), NETS[:1]
    frames = sample_frames(SAMPLE_BAG, 8)
    report = {"machine": machine(), "platform": platform.platform(), "device": args.device,
              "size": f"{size[0]}x{size[1]}", "smoke": args.smoke, "engine": [], "node": [], "training": []}
    started = time.perf_counter()
    for net in nets:
        report["engine"] += bench_engines(net, args.device, size, frames, repeats)
        report["node"] += bench_node(net, args.device, size, rates, seconds, frames)
        report["training"] += bench_training(net, args.device, size, batch, *steps)
    report["seconds"] = time.perf_counter() - started
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gpu_suite.json").write_text(json.dumps(report, indent=1))
    table = markdown(report)
    (args.out / "gpu_suite.md").write_text(table)
    print(table + f"\n{report['seconds']:.0f} s; wrote {args.out / 'gpu_suite.json'} and {args.out / 'gpu_suite.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
