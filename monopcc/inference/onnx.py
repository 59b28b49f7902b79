"""ONNX export of the two heads, and the two runtimes that run that one exported graph: onnxruntime (the
"onnx" backend) and OpenVINO (the "openvino" backend, and "openvino-int8" with the DepthNet's decoder in
int8). All keep what they build in a cache folder (`monopcc.inference.cache`) under a key of the model's
weights, the input size and the versions."""
from __future__ import annotations

import copy
import functools
import importlib.metadata
import importlib.util
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from monopcc.inference.cache import cpu_fingerprint, digest, weights_digest, write_atomically
from monopcc.inference.heads import DepthHead, PoseHead
from monopcc.inference.textures import warmup_frames

OPSET = 17
_PIP_NAMES = {"onnx": "onnx", "onnxruntime": "onnxruntime", "openvino": "openvino", "nncf": "nncf"}
INT8_CALIBRATION_FRAMES = 32  # chosen on a validation scene: 0.62 % Abs Rel from fp32 at 256×320, 0.87 % with 8


def missing_package(*runtimes: str) -> str | None:
    """Which of the packages needed to export (onnx) and run (`runtimes`: onnxruntime, or openvino and for
    int8 nncf) is not installed, or None."""
    for package in ("onnx", *runtimes):
        if importlib.util.find_spec(package) is None:
            return _PIP_NAMES[package]
    return None


_ONNX_HEADS = {DepthHead: ("depth", ["disp"]), PoseHead: ("pose", ["axisangle", "translation"])}


def _export_head(head: nn.Module, example: torch.Tensor, path: Path, opset: int = OPSET) -> None:
    """One head to ONNX at `path`, dynamic H and W; written beside it first, then renamed into place."""
    if importlib.util.find_spec("onnx") is None:
        raise ModuleNotFoundError("ONNX export needs the 'onnx' package, which is not installed: "
                                  "pip install 'monopcc_ros[onnx]'", name="onnx")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".export-") as scratch:
        partial = Path(scratch) / path.name
        with warnings.catch_warnings():  # the exporter's notes on its own constant folding: nothing to act on
            warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.onnx")
            torch.onnx.export(head, (example,), str(partial), input_names=["image"],
                              output_names=_ONNX_HEADS[type(head)][1], opset_version=opset, dynamo=False,
                              dynamic_axes={"image": {2: "height", 3: "width"}})
        os.replace(partial, path)


def export_onnx(depth_net: nn.Module, pose_net: nn.Module, out_dir: str | Path, height: int, width: int,
                opset: int = OPSET) -> tuple[Path, Path]:
    """Write `depth.onnx` ((1,3,H,W) → scale-0 disparity) and `pose.onnx` ((1,6,H,W) → axisangle,
    translation (1,1,3)) with dynamic H and W; returns their paths."""
    paths = []
    for head, channels in ((DepthHead(copy.deepcopy(depth_net).float().eval()), 3),
                           (PoseHead(copy.deepcopy(pose_net).float().eval()), 6)):
        path = Path(out_dir) / f"{_ONNX_HEADS[type(head)][0]}.onnx"
        _export_head(head, torch.rand(1, channels, height, width), path, opset)
        paths.append(path)
    return paths[0], paths[1]


def onnx_cache_key(head: nn.Module, example: torch.Tensor) -> str:
    """The digest of the head's weights, the input shape, the torch version and the opset: the name its
    export is cached under, so that another model or input size never reuses a stale file."""
    return digest(weights_digest(head), str(tuple(example.shape)), torch.__version__, str(OPSET))


def _cached_export(head: nn.Module, example: torch.Tensor, cache_dir: Path) -> Path:
    """The head's ONNX file in `cache_dir`, exported there first unless it already is."""
    path = Path(cache_dir) / f"{_ONNX_HEADS[type(head)][0]}-{onnx_cache_key(head, example)}.onnx"
    if not path.is_file():
        _export_head(head, example, path)
    return path


def _head_outputs(arrays):
    """A runtime's numpy outputs as the torch heads return them: one tensor, or a tuple of them."""
    outputs = [torch.from_numpy(a) for a in arrays]
    return outputs[0] if len(outputs) == 1 else tuple(outputs)


class _OnnxRunner:
    """An onnxruntime session called like the torch heads: tensors in, tensors out."""

    def __init__(self, session):
        self.session = session
        self.input = session.get_inputs()[0].name

    def __call__(self, x: torch.Tensor):
        return _head_outputs(self.session.run(None, {self.input: x.numpy()}))


def onnx_runner(head: nn.Module, example: torch.Tensor, cache_dir: Path, threads: int) -> _OnnxRunner:
    """An onnxruntime session (CPU provider, `threads` intra-op threads that sleep, not spin, between runs)
    of the head's export in `cache_dir`."""
    import onnxruntime
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # cores are shared: wait passively
    return _OnnxRunner(onnxruntime.InferenceSession(str(_cached_export(head, example, cache_dir)), options,
                                                    providers=["CPUExecutionProvider"]))


class _OpenVinoRunner:
    """An OpenVINO compiled model called like the torch heads: tensors in, tensors out."""

    def __init__(self, compiled):
        self.request = compiled.create_infer_request()

    def __call__(self, x: torch.Tensor):
        return _head_outputs(self.request.infer({0: x.numpy()}, share_inputs=True).values())


@functools.cache
def _openvino_core():
    """The process's one OpenVINO Core, kept for the process's life: the CPU plugin and its thread pool are
    loaded once, not unloaded and loaded again with every model built."""
    import openvino
    return openvino.Core()


def int8_decoder_settings(model) -> dict:
    """`nncf.quantize` keyword arguments that put the convolutions of a DepthNet graph's decoder in int8 and
    leave its encoder (convolutions and, in MonoViT, attention's matrix products) in fp32, with NNCF's overflow
    fix on every layer: 7-bit weights, so that a CPU without VNNI, whose int8 multiply-add saturates at 16
    bits, computes what the quantised graph means. The split that holds parity with fp32 (benchmarks/int8.py:
    int8 in the encoder too departed by 2–3 %)."""
    import nncf
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, OverflowFix
    encoder = [op.get_friendly_name() for op in model.get_ordered_ops()
               if op.get_type_name() in ("Convolution", "GroupConvolution", "MatMul")
               and "/encoder/" in op.get_friendly_name()]
    return {"ignored_scope": nncf.IgnoredScope(names=encoder),
            "advanced_parameters": AdvancedQuantizationParameters(overflow_fix=OverflowFix.ENABLE)}


def calibration_textures(height: int, width: int) -> list[np.ndarray]:
    """`INT8_CALIBRATION_FRAMES` smooth random textures as prepared frames (1,3,H,W) float32 in [0, 1]: what int8
    is calibrated on at start-up (other ones than the engine's parity check sees)."""
    return [(frame.transpose(2, 0, 1)[None] / np.float32(255.0)).astype(np.float32)
            for frame in warmup_frames(height, width, INT8_CALIBRATION_FRAMES, seed=1)]


def int8_decoder(model, example: torch.Tensor):
    """The OpenVINO DepthNet `model` with `int8_decoder_settings`, calibrated on `calibration_textures` at the
    example's size."""
    import logging

    import nncf
    nncf.set_log_level(logging.ERROR)
    frames = calibration_textures(*example.shape[2:])
    return nncf.quantize(model, nncf.Dataset(frames), subset_size=len(frames), **int8_decoder_settings(model))


def openvino_settings(threads: int) -> dict:
    """What the openvino backends compile with (thread pinning aside): `threads` threads, one stream, the
    latency hint, fp32 arithmetic."""
    return {"INFERENCE_NUM_THREADS": int(threads), "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": "f32"}


def openvino_runner(head: nn.Module, example: torch.Tensor, cache_dir: Path, threads: int,
                    pinned: bool = False, int8: bool = False) -> _OpenVinoRunner:
    """OpenVINO's CPU plugin in fp32, `threads` threads, on the head's ONNX export (the file the "onnx"
    backend runs), compiled for the example's fixed shape. The compiled model is kept in `cache_dir`
    under the export's key, the OpenVINO version and this CPU: the next build loads it and compiles nothing.
    `pinned`: each thread bound to a core (OpenVINO's own default); off, they float, which was faster where
    other processes share the cores (benchmarks/probes/threads.py --pinning). `int8` (a DepthNet head): its decoder
    in int8 (`int8_decoder`; a few seconds at the first build), cached under a key of its own."""
    import openvino
    core = _openvino_core()
    # the import takes the settings again: without the precision hint a bf16 CPU would run the compiled fp32 model
    # in bf16
    runtime = {**openvino_settings(threads), "ENABLE_CPU_PINNING": pinned}
    precision = ("int8-decoder", str(INT8_CALIBRATION_FRAMES), importlib.metadata.version("nncf")) if int8 else ()
    key = digest(onnx_cache_key(head, example), openvino.get_version(), cpu_fingerprint(), *precision)
    blob = Path(cache_dir) / f"{_ONNX_HEADS[type(head)][0]}-{key}.openvino"
    if blob.is_file():
        return _OpenVinoRunner(core.import_model(blob.read_bytes(), "CPU", runtime))
    model = core.read_model(str(_cached_export(head, example, cache_dir)))
    model.reshape(list(example.shape))
    if int8:
        model = int8_decoder(model, example)
    compiled = core.compile_model(model, "CPU", runtime)
    write_atomically(blob, lambda f: f.write(compiled.export_model().getvalue()))
    return _OpenVinoRunner(compiled)
