"""OpenVINO int8 (NNCF post-training quantisation) of a DepthNet against OpenVINO fp32: depth parity on
a validation scene and on held-out scenes, and speed side by side in one process.

    .venv/bin/python -m training.make_synthetic_set out/heldout --train 0 --val 1 --test 2 --eval-frames 40 \\
        --image-size 320 256             # scenes that calibration never sees
    .venv/bin/python -m benchmarks.int8 --validation out/heldout/val/seq_2000 \\
        --held-out out/heldout/test/seq_3000,out/heldout/test/seq_3001 --sizes 128x160,256x320
    .venv/bin/python -m benchmarks.int8 --validation out/heldout/val/seq_2000 \\
        --held-out out/heldout/test/seq_3000 --sizes 128x160 --variants default --accuracy-control
    .venv/bin/python -m training.make_synthetic_set out/qat_train --train 6 --val 0 --test 0 --frames 40 \\
        --image-size 320 256             # frames to fine-tune on: other seeds than the scenes above
    .venv/bin/python -m benchmarks.int8 --validation out/heldout/val/seq_2000 \\
        --held-out out/heldout/test/seq_3000,out/heldout/test/seq_3001 --variants overflow-fix-all-stem-fp32 \\
        --fine-tune-steps 400 --fine-tune-bags "bags/synthetic_colon,$(ls -d out/qat_train/train/* | paste -sd,)"

The DepthNet head (the model's, default the bundled one) is exported to ONNX as the openvino backend exports
it, read by OpenVINO at each size and compiled with the same settings: fp32 as the backend runs it, and int8
after `nncf.quantize` with `--calibration-frames` frames of the sample bag (bags/synthetic_colon), prepared
as the engine prepares them, in each of `--variants` (VARIANTS: NNCF's defaults; its overflow fix on every
layer instead of the first only; that with the stem convolution left in fp32; that with only the encoder's
or only the decoder's convolutions in int8, or only those of the decoder's last, full-resolution stage;
NNCF's mixed preset; and "openvino-int8", what that backend
builds: the decoder's convolutions in int8, calibrated on smooth random textures instead of the sample
bag). The overflow fix keeps weights to 7 bits, so that an AVX2 CPU without VNNI, whose int8 multiply-add
sums pairs of products into 16 bits with saturation, computes what the quantised graph means.
With `--accuracy-control`, also int8 from `nncf.quantize_with_accuracy_control`, which puts layers back to
fp32 until the depth's Abs Rel against fp32 on every third calibration frame is below 0.8 % (minutes per
size). With `--fine-tune-steps N`, also int8 by quantisation-aware fine-tuning (`fine_tuned_int8`: N steps
of distillation from the fp32 head on the frames of `--fine-tune-bags`, then exported to OpenVINO; NNCF
builds a small C++ extension the first time, which needs a compiler). Printed per variant: its depth's Abs Rel
against the fp32 depth (the parity bound is 1 %) on the validation scene (choose a variant there) and on each
held-out scene, and each one's median-scaled Abs Rel against ground truth; with "openvino-int8" among the
variants, what that backend's audit on real frames (`monopcc.inference.engine.Audit`) decides on each scene's
frames in order (kept, or fallen back to openvino); then all run in alternating rounds of `--repeats` frames:
median and minimum ms of the DepthNet forward, and the ratio.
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
from monopcc.inference.backends import fold_batch_norm_in_place  # noqa: E402
from monopcc.inference.engine import Engine, abs_rel  # noqa: E402
from monopcc.inference.heads import DepthHead  # noqa: E402
from monopcc.inference.model_file import bundled_model_path, resolve_model  # noqa: E402
from monopcc.inference.onnx import (export_onnx, int8_decoder, int8_decoder_settings,  # noqa: E402
                                    openvino_settings)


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


def quantisation_settings(variant: str, graph) -> dict:
    """`nncf.quantize` keyword arguments of one of VARIANTS (but "openvino-int8") for the OpenVINO `graph`
    (the DepthNet head)."""
    import nncf
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, OverflowFix
    if variant == "decoder-only":
        return int8_decoder_settings(graph)
    convolutions = [op.get_friendly_name() for op in graph.get_ordered_ops()
                    if op.get_type_name() in ("Convolution", "GroupConvolution")]
    in_fp32 = {"default": [], "mixed-preset": [], "overflow-fix-all": [],
               "overflow-fix-all-stem-fp32": convolutions[:1],  # the stem: the one layer that reads the image
               "encoder-only": [name for name in convolutions if "/decoder/" in name],
               "decoder-full-resolution": [name for name in convolutions  # int8 only in the last upsampling stage
                                           if not any(f"/decoder/{conv}.0/" in name
                                                      for conv in ("upconv_in", "upconv_out"))]}[variant]
    settings = {"ignored_scope": nncf.IgnoredScope(names=in_fp32)} if in_fp32 else {}
    if variant == "mixed-preset":
        settings["preset"] = nncf.QuantizationPreset.MIXED
    elif variant != "default":
        settings["advanced_parameters"] = AdvancedQuantizationParameters(overflow_fix=OverflowFix.ENABLE)
    return settings


def with_folded_units(module: torch.nn.Module) -> torch.nn.Module:
    """`module` with each child that holds a BatchNorm2d (a Conv→BN unit) folded by the engine's fold, in
    place: the whole stays an eager module, as NNCF's torch quantiser takes it (a torch.fx graph at the top
    would take its FX path)."""
    for name, child in module.named_children():
        if any(isinstance(c, torch.nn.BatchNorm2d) for c in child.children()):
            setattr(module, name, fold_batch_norm_in_place(child))
        else:
            with_folded_units(child)
    return module


def fine_tuned_int8(model, calibration: list[np.ndarray], training: torch.Tensor, steps: int, lr: float,
                    batch: int, example: torch.Tensor):
    """int8 by quantisation-aware fine-tuning, as an OpenVINO model: NNCF's torch quantiser (overflow fix on
    every layer) on the folded DepthNet head, calibrated on `calibration`, then `steps` Adam steps on batches
    of `training` (N,3,H,W) frames, every other batch flipped, that pull its log depth toward the fp32 head's
    (L1), the rate falling linearly from `lr` to 0."""
    import nncf
    import openvino
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, OverflowFix
    from tqdm import tqdm
    teacher = with_folded_units(DepthHead(copy.deepcopy(model.depth_net).float().eval()))
    student = nncf.quantize(copy.deepcopy(teacher), nncf.Dataset([torch.from_numpy(x) for x in calibration]),
                            subset_size=len(calibration),
                            advanced_parameters=AdvancedQuantizationParameters(overflow_fix=OverflowFix.ENABLE))

    def log_depth(disp):
        return -torch.log(disp_to_depth(disp, model.min_depth, model.max_depth)[0])
    optimiser = torch.optim.Adam(student.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda step: 1 - step / steps)
    generator = torch.Generator().manual_seed(0)
    student.train()
    for step in tqdm(range(steps), desc="quantisation-aware fine-tuning", unit="step"):
        x = training[torch.randint(len(training), (batch,), generator=generator)]
        x = x.flip(3) if step % 2 else x
        with torch.no_grad():
            target = log_depth(teacher(x))
        loss = (log_depth(student(x)) - target).abs().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    return openvino.convert_model(student.eval(), example_input=example)


VARIANTS = ("default", "overflow-fix-all", "overflow-fix-all-stem-fp32", "encoder-only", "decoder-only",
            "decoder-full-resolution", "mixed-preset", "openvino-int8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="model file (default: the bundled model)")
    parser.add_argument("--validation", type=Path, required=True,
                        help="bag with ground truth to choose a variant on (calibration never sees it)")
    parser.add_argument("--held-out", required=True,
                        help="comma-separated bags with ground truth to report on (nothing is chosen on them)")
    parser.add_argument("--variants", default=",".join(VARIANTS[:3]), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--sizes", default="256x320", help="HxW network input sizes")
    parser.add_argument("--calibration-frames", type=int, default=100, help="sample-bag frames to calibrate on")
    parser.add_argument("--held-out-frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=40, help="timed frames per variant")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--accuracy-control", action="store_true", help="also int8 with NNCF's accuracy control")
    parser.add_argument("--fine-tune-steps", type=int, default=0,
                        help="also int8 by quantisation-aware fine-tuning for this many steps (about 2 s each at "
                             "256×320 on 2 cores)")
    parser.add_argument("--fine-tune-bags", default=str(SAMPLE_BAG),
                        help="comma-separated bags whose frames the fine-tuning trains on (not the scenes above)")
    parser.add_argument("--fine-tune-lr", type=float, default=2e-5)
    parser.add_argument("--fine-tune-batch", type=int, default=4)
    args = parser.parse_args(argv)
    import nncf
    import openvino
    torch.set_num_threads(args.threads)
    model = resolve_model(args.model or bundled_model_path())
    calibration_rgb = sample_frames(SAMPLE_BAG, args.calibration_frames)
    scenes = {"validation": held_out(args.validation, args.held_out_frames)}
    scenes.update({f"held-out {Path(bag).name}": held_out(Path(bag), args.held_out_frames)
                   for bag in args.held_out.split(",")})
    print(f"machine: {machine()}; OpenVINO {openvino.get_version()}, NNCF {nncf.__version__}, {args.threads} threads")
    print(f"{model.depth_net_name} DepthNet of {model.path.name}; calibration: {len(calibration_rgb)} frames of "
          f"{SAMPLE_BAG.name}; validation: {args.validation}; held out: {args.held_out}; "
          f"{args.held_out_frames} frames each")
    core = openvino.Core()
    config = openvino_settings(args.threads)
    for size in args.sizes.split(","):
        height, width = (int(v) for v in size.split("x"))
        with tempfile.TemporaryDirectory() as scratch:
            depth_path, _ = export_onnx(copy.deepcopy(model.depth_net), model.pose_net, scratch, height, width)
            graph = core.read_model(str(depth_path))
        graph.reshape([1, 3, height, width])
        engine = Engine.from_model(model, input_height=height, input_width=width, backend="fp32", warmup=0,
                                   check_parity=False)
        calibration = [engine.prepare(rgb).numpy().copy() for rgb in calibration_rgb]  # as the engine prepares
        dataset = nncf.Dataset(calibration)
        print(f"\n{height}×{width}:")
        variants = {"fp32": core.compile_model(graph, "CPU", config)}
        for variant in args.variants.split(","):
            started = time.perf_counter()
            quantised = (int8_decoder(graph, torch.empty(1, 3, height, width)) if variant == "openvino-int8" else
                         nncf.quantize(graph, dataset, subset_size=len(calibration),
                                       **quantisation_settings(variant, graph)))
            print(f"  int8 {variant}: quantised in {time.perf_counter() - started:.1f} s")
            variants[f"int8 {variant}"] = core.compile_model(quantised, "CPU", config)
        if args.accuracy_control:
            started = time.perf_counter()
            controlled = accuracy_controlled(graph, dataset, variants["fp32"], calibration[::3], model,
                                             len(calibration))
            print(f"  int8 with accuracy control: quantised in {time.perf_counter() - started:.1f} s")
            variants["int8, accuracy control"] = core.compile_model(controlled, "CPU", config)
        if args.fine_tune_steps:
            torch.manual_seed(0)
            training = torch.cat([torch.from_numpy(engine.prepare(rgb).numpy().copy())
                                  for bag in args.fine_tune_bags.split(",") for rgb in sample_frames(Path(bag), 10**6)])
            started = time.perf_counter()
            tuned = fine_tuned_int8(model, calibration, training, args.fine_tune_steps, args.fine_tune_lr,
                                    args.fine_tune_batch, torch.rand(1, 3, height, width))
            print(f"  int8, fine-tuned: {args.fine_tune_steps} steps on {len(training)} frames in "
                  f"{time.perf_counter() - started:.0f} s")
            variants[f"int8 fine-tuned {args.fine_tune_steps} steps"] = core.compile_model(tuned, "CPU", config)
        images = {scene: [engine.prepare(rgb).numpy().copy() for rgb, _ in pairs] for scene, pairs in scenes.items()}
        sigmoid = np.concatenate([next(iter(variants["fp32"](x).values())).ravel() for x in images["validation"]])
        print("  fp32 sigmoid output on the validation scene, 5 / 50 / 95 %: "
              + " / ".join(f"{q:.4f}" for q in np.quantile(sigmoid, [0.05, 0.5, 0.95])))
        maps = {(name, scene): [depth_of(compiled, x, model, gt.shape) for x, (_, gt) in zip(images[scene], pairs)]
                for name, compiled in variants.items() for scene, pairs in scenes.items()}
        print("  per scene: depth vs fp32 depth, Abs Rel (parity bound 1 %) | median-scaled Abs Rel vs ground truth")
        for name in variants:
            cells = []
            for scene, pairs in scenes.items():
                truth = np.mean([evaluate_depth_map(gt, d)[0]["abs_rel"]
                                 for d, (_, gt) in zip(maps[name, scene], pairs)])
                change = float(np.mean([abs_rel(q, f) for q, f in zip(maps[name, scene], maps["fp32", scene])]))
                bound = "" if change <= 0.01 else " (ABOVE)"
                cells.append(f"{scene} {100 * change:.2f} %{bound} | {truth:.4f}")
            print(f"  {name:34s} " + "; ".join(cells))
        if "openvino-int8" in args.variants.split(","):
            print("  the openvino-int8 backend's audit on each scene's frames, in order:")
            with tempfile.TemporaryDirectory() as cache:
                for scene, pairs in scenes.items():
                    audited = Engine.from_model(model, input_height=height, input_width=width,
                                                backend="openvino-int8", cache_dir=cache)
                    for rgb, _ in pairs:
                        audited.infer(rgb, pose=False)
                    print(f"    {scene}: {audited.audit}")
        images = images["validation"]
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
