"""ONNX export of the two heads, and the onnxruntime runner of the "onnx" backend with its cache keyed by
the model's weights and the input size."""
from __future__ import annotations

import copy
import hashlib
import importlib.util
import os
import tempfile
from pathlib import Path

import torch
from torch import nn

from monopcc.inference.heads import DepthHead, PoseHead



def missing_package() -> str | None:
    """Which of the two ONNX packages (export: onnx; running: onnxruntime) is not installed, or None."""
    for package in ("onnx", "onnxruntime"):
        if importlib.util.find_spec(package) is None:
            return package
    return None


_ONNX_HEADS = {DepthHead: ("depth.onnx", ["disp"]), PoseHead: ("pose.onnx", ["axisangle", "translation"])}


def _export_head(head: nn.Module, example: torch.Tensor, path: Path, opset: int) -> None:
    """One head to ONNX at `path`, dynamic H and W; written beside it first, then renamed into place."""
    if importlib.util.find_spec("onnx") is None:
        raise ModuleNotFoundError("ONNX export needs the 'onnx' package, which is not installed: "
                                  "pip install 'monopcc_ros[onnx]'", name="onnx")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".export-") as scratch:
        partial = Path(scratch) / path.name
        torch.onnx.export(head, (example,), str(partial), input_names=["image"],
                          output_names=_ONNX_HEADS[type(head)][1], opset_version=opset, dynamo=False,
                          dynamic_axes={"image": {2: "height", 3: "width"}})
        os.replace(partial, path)


def export_onnx(depth_net: nn.Module, pose_net: nn.Module, out_dir: str | Path, height: int, width: int,
                opset: int = 17) -> tuple[Path, Path]:
    """Write `depth.onnx` ((1,3,H,W) → scale-0 disparity) and `pose.onnx` ((1,6,H,W) → axisangle,
    translation (1,1,3)) with dynamic H and W; returns their paths."""
    paths = []
    for head, channels in ((DepthHead(copy.deepcopy(depth_net).float().eval()), 3),
                           (PoseHead(copy.deepcopy(pose_net).float().eval()), 6)):
        path = Path(out_dir) / _ONNX_HEADS[type(head)][0]
        _export_head(head, torch.rand(1, channels, height, width), path, opset)
        paths.append(path)
    return paths[0], paths[1]


def onnx_cache_key(head: nn.Module, example: torch.Tensor) -> str:
    """A digest of the head's class, its weights, the input shape and the torch version: the name its
    export is cached under, so that another model or input size never reuses a stale file."""
    digest = hashlib.sha256(f"{type(head).__name__} {tuple(example.shape)} {torch.__version__}".encode())
    for name, value in head.state_dict().items():
        digest.update(f"{name} {value.dtype} {tuple(value.shape)}".encode())
        digest.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:16]


class _OnnxRunner:
    """An onnxruntime session called like the torch heads: tensors in, tensors out."""

    def __init__(self, session):
        self.session = session
        self.input = session.get_inputs()[0].name

    def __call__(self, x: torch.Tensor):
        outputs = [torch.from_numpy(o) for o in self.session.run(None, {self.input: x.numpy()})]
        return outputs[0] if len(outputs) == 1 else tuple(outputs)


def onnx_runner(head: nn.Module, example: torch.Tensor, cache_dir) -> _OnnxRunner:
    """An onnxruntime session of `head`: exported into `cache_dir` under `onnx_cache_key` and reused from
    there, or, without `cache_dir`, exported into a temporary folder that is removed once loaded."""
    import onnxruntime
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = torch.get_num_threads()
    stem, suffix = _ONNX_HEADS[type(head)][0].split(".")
    with tempfile.TemporaryDirectory(prefix="monopcc-onnx-") as scratch:
        folder = Path(cache_dir) if cache_dir is not None else Path(scratch)
        path = folder / f"{stem}-{onnx_cache_key(head, example)}.{suffix}"
        if not path.is_file():
            _export_head(head, example, path, opset=17)
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return _OnnxRunner(session)
