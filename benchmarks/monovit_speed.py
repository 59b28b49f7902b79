"""Time the MonoViT DepthNet forward (batch 1) in fp32 eager, channels-last and reduced-precision modes.

Every mode runs the same weights on the same image; modes alternate repeat by repeat so that load
on the machine hits them alike. For each mode it prints the median and minimum latency, frames per
second, the ratio to fp32 eager, the largest disparity difference to fp32 eager (all four scales) and the
depth's Abs Rel against fp32 eager (the engine's parity measure, refused above 1 %). The int8 mode is
dynamic quantisation of the Linear layers after Conv+BatchNorm folding. With `--openvino`, also the network
as the openvino backends run it (the scale-0 disparity only, so the difference columns compare that scale):
OpenVINO fp32; "openvino-int8" (`monopcc.inference.onnx.int8_decoder`: the decoder in int8, calibrated on
textures); and every layer in int8 (NNCF's transformer preset, its overflow fix, calibrated alike).

Weights: an official folder (`--weights`, e.g. the released MonoPCC models), else the deterministic
reference weights rebuilt from the key TSVs beside the checkout, whose official outputs are known:
then the difference to the official disparities is printed too. `--official-root` times the official
network definition itself side by side, imported from a checkout of adam99goat/MonoPCC.

    .venv/bin/python -m benchmarks.monovit_speed                 # 256×320, 2 threads, CPU (+ GPU if any)
    .venv/bin/python -m benchmarks.monovit_speed --repeats 20 --official-root ~/src/MonoPCC
    .venv/bin/python -m benchmarks.monovit_speed --openvino --repeats 10 --warmup 1
"""
import argparse
import copy
import statistics
import sys
import tempfile
import time
from pathlib import Path

from monopcc.inference.threads import wait_passively

wait_passively()  # before torch is loaded: torch's and OpenVINO's workers do not spin against each other

import numpy as np  # noqa: E402
import torch  # noqa: E402

from monopcc.geometry import disp_to_depth  # noqa: E402
from monopcc.inference.backends import cpu_supports_bf16, fold_batch_norm  # noqa: E402
from monopcc.inference.engine import abs_rel  # noqa: E402
from monopcc.networks.monovit import MonoViTDepthNet  # noqa: E402
from monopcc.networks.official import load_official_folder  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_REFERENCE = REPO.parent / "shared" / "reference" / "official_monopcc"
OFFICIAL_FP32_SECONDS = 0.85  # official definition, fp32, 2 threads: the reference README's fastest run, on a loaded machine


def reference_network(reference: Path) -> MonoViTDepthNet:
    """MonoViT with the reference README's deterministic weights (rebuilt by tests/reference_weights.py)."""
    sys.path.insert(0, str(REPO / "tests"))
    from reference_weights import reference_state_dict
    from monopcc.networks.official import official_decoder_names, to_model_state

    net = MonoViTDepthNet()
    encoder = reference_state_dict(reference, "depth_encoder")
    decoder = reference_state_dict(reference, "depth_decoder")
    net.encoder.load_state_dict(to_model_state(encoder, net.encoder, "depth_encoder_keys.tsv"))
    net.decoder.load_state_dict(to_model_state(decoder, net.decoder, "depth_decoder_keys.tsv",
                                               official_decoder_names(net.decoder)))
    return net.eval()


def make_modes(net: MonoViTDepthNet, image: torch.Tensor) -> dict:
    """{mode name: (callable, input)} for the modes this machine supports."""
    channels_last = copy.deepcopy(net).to(memory_format=torch.channels_last)
    quantised = torch.ao.quantization.quantize_dynamic(fold_batch_norm(net), {torch.nn.Linear}, dtype=torch.qint8)
    modes = {"cpu fp32 eager": (net, image),
             "cpu fp32 channels_last": (channels_last, image.contiguous(memory_format=torch.channels_last)),
             "cpu int8 dynamic linear": (quantised, image)}
    if cpu_supports_bf16():
        modes["cpu bf16 autocast"] = (autocast(net, "cpu", torch.bfloat16), image)
        modes["cpu bf16 autocast channels_last"] = (autocast(channels_last, "cpu", torch.bfloat16),
                                                    image.contiguous(memory_format=torch.channels_last))
    if torch.cuda.is_available():
        gpu, gpu_image = copy.deepcopy(net).cuda(), image.cuda()
        modes["cuda fp32"] = (gpu, gpu_image)
        modes["cuda fp16 autocast"] = (autocast(gpu, "cuda", torch.float16), gpu_image)
        if torch.cuda.is_bf16_supported():
            modes["cuda bf16 autocast"] = (autocast(gpu, "cuda", torch.bfloat16), gpu_image)
        half = copy.deepcopy(net).cuda().half().to(memory_format=torch.channels_last)
        modes["cuda fp16 weights channels_last"] = (
            lambda x: half(x), gpu_image.half().contiguous(memory_format=torch.channels_last))
    return modes


def openvino_modes(net: MonoViTDepthNet, image: torch.Tensor, threads: int) -> dict:
    """{mode name: (callable, input)}: the DepthNet's ONNX export in OpenVINO fp32 and in int8, compiled as the
    openvino backends compile it; each callable gives [scale-0 disparity]."""
    import nncf
    import openvino
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, OverflowFix

    from monopcc.inference.onnx import calibration_textures, export_onnx, int8_decoder, openvino_settings
    from monopcc.networks import PoseNet

    height, width = image.shape[2:]
    core = openvino.Core()
    with tempfile.TemporaryDirectory() as scratch:
        graph = core.read_model(str(export_onnx(net, PoseNet(), scratch, height, width)[0]))
    graph.reshape([1, 3, height, width])
    textures = calibration_textures(height, width)
    every_layer = nncf.quantize(graph, nncf.Dataset(textures), subset_size=len(textures),
                                model_type=nncf.ModelType.TRANSFORMER,
                                advanced_parameters=AdvancedQuantizationParameters(overflow_fix=OverflowFix.ENABLE))
    graphs = {"openvino fp32": graph, "openvino-int8 (decoder int8)": int8_decoder(graph, image),
              "openvino int8 every layer": every_layer}
    modes = {}
    for name, model in graphs.items():
        compiled = core.compile_model(model, "CPU", openvino_settings(threads))
        modes[name] = (lambda x, compiled=compiled: [torch.from_numpy(next(iter(compiled(x.numpy()).values())))],
                       image)
    return modes


def autocast(module, device: str, dtype):
    def run(x):
        with torch.autocast(device, dtype=dtype):
            return module(x)
    return run


def official_network(root: Path, net: MonoViTDepthNet):
    """The official DepthNet (MPViT-small + DepthDecoder) from a MonoPCC checkout, with `net`'s weights."""
    from benchmarks.official_import import import_official_networks
    from monopcc.networks.official import official_decoder_state, official_encoder_state

    mpvit, hr_decoder = import_official_networks(root)
    encoder = mpvit.MPViT(num_stages=4, num_path=[2, 3, 3, 3], num_layers=[1, 3, 6, 3],
                          embed_dims=[64, 128, 216, 288], mlp_ratios=[4, 4, 4, 4], num_heads=[8, 8, 8, 8])
    decoder = hr_decoder.DepthDecoder()
    encoder.load_state_dict(official_encoder_state(net.encoder))
    decoder.load_state_dict(official_decoder_state(net.decoder))
    encoder.eval(), decoder.eval()
    return lambda x: [out for _, out in sorted(decoder(encoder(x)).items())]


def synchronize(x: torch.Tensor) -> None:
    if x.is_cuda:
        torch.cuda.synchronize()


def max_difference(outputs: list, baseline: list) -> float:
    return max((a.float().cpu() - b.float().cpu()).abs().max().item() for a, b in zip(outputs, baseline))


def depth_abs_rel(outputs: list, baseline: list) -> float:
    """Abs Rel of the scale-0 depth (the official 0.1–150 range) against the baseline's: the engine's parity."""
    depth = [disp_to_depth(o[0].float().cpu(), 0.1, 150.0)[1].numpy() for o in (outputs, baseline)]
    return abs_rel(*depth)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--weights", type=Path, help="official MonoPCC weights folder")
    parser.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE, help="reference data folder")
    parser.add_argument("--official-root", type=Path, help="checkout of adam99goat/MonoPCC to time side by side")
    parser.add_argument("--openvino", action="store_true", help="also OpenVINO fp32 and int8 (needs openvino, nncf)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    official_outputs = None
    if args.weights:
        net, source = load_official_folder(args.weights).depth_net, f"official folder {args.weights}"
        image = torch.rand(1, 3, args.height, args.width, generator=torch.Generator().manual_seed(0))
    elif args.reference.is_dir():
        net, source = reference_network(args.reference), f"reference weights rebuilt from {args.reference}"
        image = torch.from_numpy(np.load(args.reference / "depth_input.npy"))
        if image.shape[-2:] == (args.height, args.width):
            official_outputs = [torch.from_numpy(np.load(args.reference / f"depth_output_disp_{s}.npy"))
                                for s in range(4)]
        else:
            image = torch.nn.functional.interpolate(image, (args.height, args.width), mode="bilinear")
    else:
        raise SystemExit(f"no weights: pass --weights or --reference (looked for {args.reference})")

    modes = make_modes(net, image)
    if args.official_root:
        modes["official definition cpu fp32"] = (official_network(args.official_root, net), image)
    if args.openvino:
        modes.update(openvino_modes(net, image, args.threads))
    print(f"MonoViT DepthNet forward, batch 1, {args.height}x{args.width}, torch {torch.__version__}, "
          f"{args.threads} CPU threads ({torch.backends.cpu.get_cpu_capability()}), "
          f"GPU: {torch.cuda.get_device_name() if torch.cuda.is_available() else 'none'}")
    print(f"weights: {source}; warm-up {args.warmup}, repeats {args.repeats}, modes interleaved")
    print(f"cpu bf16 autocast: {'yes' if cpu_supports_bf16() else 'no (no avx512_bf16/amx_bf16)'}")

    times = {name: [] for name in modes}
    outputs = {}
    with torch.inference_mode():
        for name, (run, x) in modes.items():
            for _ in range(args.warmup):
                outputs[name] = run(x)
            synchronize(x)
        for _ in range(args.repeats):
            for name, (run, x) in modes.items():
                start = time.perf_counter()
                run(x)
                synchronize(x)
                times[name].append(time.perf_counter() - start)

    baseline_median = statistics.median(times["cpu fp32 eager"])
    header = (f"{'mode':34s} {'median ms':>10s} {'min ms':>9s} {'fps':>7s} {'x fp32':>7s} {'max|d| fp32':>12s} "
              f"{'AbsRel fp32':>12s}")
    print(header + (f" {'max|d| official':>16s}" if official_outputs else ""))
    for name, samples in times.items():
        median = statistics.median(samples)
        line = (f"{name:34s} {1e3 * median:10.1f} {1e3 * min(samples):9.1f} {1 / median:7.1f} "
                f"{baseline_median / median:7.2f} {max_difference(outputs[name], outputs['cpu fp32 eager']):12.2e} "
                f"{depth_abs_rel(outputs[name], outputs['cpu fp32 eager']):12.2e}")
        if official_outputs:
            line += f" {max_difference(outputs[name], official_outputs):16.2e}"
        print(line)
    official = times.get("official definition cpu fp32")
    if official:
        print(f"side by side: fp32 eager is {statistics.median(official) / baseline_median:.2f}x faster than the "
              f"official definition by median, {min(official) / min(times['cpu fp32 eager']):.2f}x by min")
    print(f"official definition, fp32, {args.threads} threads (reference README): "
          f"{1e3 * OFFICIAL_FP32_SECONDS:.0f} ms -> fp32 eager here is "
          f"{OFFICIAL_FP32_SECONDS / baseline_median:.2f}x faster by median, "
          f"{OFFICIAL_FP32_SECONDS / min(times['cpu fp32 eager']):.2f}x by min")


if __name__ == "__main__":
    main()
