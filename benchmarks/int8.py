"""OpenVINO int8 (NNCF post-training quantisation) of a DepthNet against OpenVINO fp32: depth parity on
held-out frames, and speed side by side in one process.

    .venv/bin/pip install nncf==3.4.0    # not one of the project's requirements: int8 was measured, not kept
    .venv/bin/python -m training.make_synthetic_set out/heldout --train 0 --val 0 --test 1 --eval-frames 40 \\
        --image-size 320 256             # a scene that calibration never sees
    .venv/bin/python -m benchmarks.int8 --held-out out/heldout/test/seq_3000 --sizes 128x160,256x320
    .venv/bin/python -m benchmarks.int8 --held-out out/heldout/test/seq_3000 --sizes 128x160 --accuracy-control

The DepthNet head (the model's, default the bundled one) is exported to ONNX as the openvino backend exports
it, read by OpenVINO at each size and compiled with the same settings: fp32 as the backend runs it, and int8
after `nncf.quantize` with `--calibration-frames` frames of the sample bag (bags/synthetic_colon), prepared
as the engine prepares them. With `--accuracy-control`, also int8 from `nncf.quantize_with_accuracy_control`,
which puts layers back to fp32 until the depth's Abs Rel against fp32 on every third calibration frame is
below 0.8 % (minutes per size). On the held-out bag's frames it prints each int8 depth's Abs Rel against the
fp32 depth (the parity bound is 1 %) and each one's median-scaled Abs Rel against ground truth; then all run
in alternating rounds of `--repeats` frames: median and minimum ms of the DepthNet forward, and the ratio.
"""
from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from monopcc.inference.threads import wait_passively  # noqa: E402

wait_passively()  # before torch is loaded, as depth_node does

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.common import SAMPLE_BAG, machine, sample_frames  # noqa: E402
from monopcc.data.bag import BagReader, depth_from_msg, image_from_msg  # noqa: E402
from monopcc.evaluation.metrics import evaluate_depth_map  # noqa: E402
from monopcc.geometry import disp_to_depth  # noqa: E402
from monopcc.inference.engine import Engine, abs_rel  # noqa: E402
from monopcc.inference.model_file import bundled_model_path, resolve_model  # noqa: E402
from monopcc.inference.onnx import export_onnx  # noqa: E402


def held_out(bag: Path, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(RGB frame, ground-truth depth in metres) pairs of a bag with ground truth, evenly spaced."""
    with BagReader(bag) as reader:
        topics = reader.topics
        image = next(t for t in topics if t.startswith("/endoscope/image_raw"))
        depth = next(t for t in topics if t.startswith("/ground_truth/depth"))
        images = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: image_from_msg(m)
                  for _, _, m in reader.messages([image])}
        depths = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: depth_from_msg(m)
                  for _, _, m in reader.messages([depth])}
    stamps = sorted(set(images) & set(depths))
    chosen = np.linspace(0, len(stamps) - 1, min(count, len(stamps))).astype(int)
    return [(images[stamps[i]], depths[stamps[i]]) for i in chosen]


def depth_of(compiled, image: np.ndarray, model, size: tuple[int, int]) -> np.ndarray:
    """Depth (H, W) of one prepared image (model units × metric_scale), resized to `size` as the engine resizes
    disparity."""
    disp = torch.from_numpy(next(iter(compiled(image).values())))
    scaled, _ = disp_to_depth(disp[0, 0], model.min_depth, model.max_depth)
    return model.metric_scale / cv2.resize(scaled.numpy(), (size[1], size[0]), interpolation=cv2.INTER_LINEAR)


def accuracy_controlled(graph, calibration, fp32, validation: list[np.ndarray], model, subset: int):
    """int8 with the layers that cost the most depth put back to fp32, until the depth's Abs Rel against fp32
    on the prepared `validation` images is within 0.8 %."""
    import nncf
    items = [(x, depth_of(fp32, x, model, x.shape[2:])) for x in validation]

    def agreement(compiled, data) -> float:  # 1 − Abs Rel against fp32: NNCF wants a non-zero metric
        return 1.0 - float(np.mean([abs_rel(depth_of(compiled, x, model, x.shape[2:]), want) for x, want in data]))
    return nncf.quantize_with_accuracy_control(graph, calibration, nncf.Dataset(items, lambda item: item[0]),
                                               validation_fn=agreement, max_drop=0.008,
                                               drop_type=nncf.DropType.ABSOLUTE, subset_size=subset)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="model file (default: the bundled model)")
    parser.add_argument("--held-out", type=Path, required=True, help="bag with ground truth that calibration never sees")
    parser.add_argument("--sizes", default="256x320", help="HxW network input sizes")
    parser.add_argument("--calibration-frames", type=int, default=100, help="sample-bag frames to calibrate on")
    parser.add_argument("--held-out-frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=40, help="timed frames per variant")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--accuracy-control", action="store_true", help="also int8 with NNCF's accuracy control")
    args = parser.parse_args(argv)
    import nncf
    import openvino
    torch.set_num_threads(args.threads)
    model = resolve_model(args.model or bundled_model_path())
    calibration_rgb = sample_frames(SAMPLE_BAG, args.calibration_frames)
    pairs = held_out(args.held_out, args.held_out_frames)
    print(f"machine: {machine()}; OpenVINO {openvino.get_version()}, NNCF {nncf.__version__}, {args.threads} threads")
    print(f"{model.depth_net_name} DepthNet of {model.path.name}; calibration: {len(calibration_rgb)} frames of "
          f"{SAMPLE_BAG.name}; held out: {len(pairs)} frames of {args.held_out}")
    core = openvino.Core()
    config = {"INFERENCE_NUM_THREADS": args.threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
              "INFERENCE_PRECISION_HINT": "f32"}
    for size in args.sizes.split(","):
        height, width = (int(v) for v in size.split("x"))
        with tempfile.TemporaryDirectory() as scratch:
            depth_path, _ = export_onnx(copy.deepcopy(model.depth_net), model.pose_net, scratch, height, width)
            graph = core.read_model(str(depth_path))
        graph.reshape([1, 3, height, width])
        started = time.perf_counter()
        engine = Engine.from_model(model, input_height=height, input_width=width, backend="fp32", warmup=0,
                                   check_parity=False)
        calibration = [engine.prepare(rgb).numpy().copy() for rgb in calibration_rgb]  # as the engine prepares
        dataset = nncf.Dataset(calibration)
        quantised = nncf.quantize(graph, dataset, subset_size=len(calibration_rgb))
        print(f"\n{height}×{width}: quantised in {time.perf_counter() - started:.1f} s")
        variants = {"fp32": core.compile_model(graph, "CPU", config), "int8": core.compile_model(quantised, "CPU", config)}
        if args.accuracy_control:
            started = time.perf_counter()
            controlled = accuracy_controlled(graph, dataset, variants["fp32"], calibration[::3], model, len(calibration))
            print(f"  int8 with accuracy control: quantised in {time.perf_counter() - started:.1f} s")
            variants["int8, accuracy control"] = core.compile_model(controlled, "CPU", config)
        images = [engine.prepare(rgb).numpy().copy() for rgb, _ in pairs]
        depths = {name: [depth_of(c, x, model, gt.shape) for x, (_, gt) in zip(images, pairs)]
                  for name, c in variants.items()}
        truth = {name: float(np.mean([evaluate_depth_map(gt, d)[0]["abs_rel"] for d, (_, gt) in zip(maps, pairs)]))
                 for name, maps in depths.items()}
        print(f"  median-scaled Abs Rel vs ground truth: fp32 {truth['fp32']:.4f}")
        for name in list(variants)[1:]:
            change = float(np.mean([abs_rel(q, f) for q, f in zip(depths[name], depths["fp32"])]))
            print(f"  {name}: depth vs fp32 depth on the held-out frames, Abs Rel {change:.4f} "
                  f"({'within' if change <= 0.01 else 'ABOVE'} the 1 % parity bound); vs ground truth {truth[name]:.4f}")
        times = {name: [] for name in variants}
        for i in range(args.repeats + 1):
            for name, compiled in variants.items():
                begun = time.perf_counter()
                compiled(images[i % len(images)])
                if i:  # the first round warms up
                    times[name].append(time.perf_counter() - begun)
        median = {name: 1e3 * float(np.median(t)) for name, t in times.items()}
        for name, t in times.items():
            print(f"  {name}: DepthNet forward median {median[name]:.1f} ms, min {1e3 * min(t):.1f} ms, "
                  f"{median[name] / median['fp32']:.2f}× fp32")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
