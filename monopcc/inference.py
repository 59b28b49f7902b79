"""The inference engine: uint8 RGB frames in, metric depth and relative camera motion out.

One `Engine` holds a DepthNet and a PoseNet prepared for one backend and one network input size:

    prepare  (resize with OpenCV into a preallocated buffer, one tensor conversion to [0, 1])
    → DepthNet on the current frame → scale-0 disparity → metric depth at the requested output size
    → PoseNet on (previous, current), where the previous frame's prepared tensor is kept, not redone.

Backends (`BACKENDS`): "fp32" eager (the reference); "channels_last" (Conv+BatchNorm folded, NHWC);
"bf16" (that, in bf16 weights and activations, on CPUs with avx512_bf16 or AMX); "compile" (the best
CPU setting under `torch.compile` with frozen weights: the fastest here, minutes at start-up); "cuda"
(fp32, fp16 or bf16 on an NVIDIA GPU, pinned host buffers and non-blocking copies); "onnx" (onnxruntime,
when installed). Each is a `Backend` strategy in `STRATEGIES`. "auto" takes cuda on a GPU, else bf16
where the CPU has it, else channels_last. Every backend but fp32 is checked against fp32 eager when
built (`Engine.check_parity`), and refused when its depth departs by more than 1 % Abs Rel.
"""
from __future__ import annotations

import copy
import hashlib
import logging
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from monopcc.geometry import disp_to_depth, transformation_from_parameters

DEPTH_UNIT_METRES = {"m": 1.0, "mm": 1e-3}
PARITY_MAX_ABS_REL = 0.01

log = logging.getLogger(__name__)


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run here (no GPU, no bf16 CPU, onnxruntime not installed)."""


class BackendRejected(RuntimeError):
    """The backend runs but its depth departs from fp32 eager by more than `PARITY_MAX_ABS_REL`."""


class NonFiniteOutput(RuntimeError):
    """A network produced NaN or infinite values for this frame."""


def cpu_supports_bf16() -> bool:
    """True when this CPU has native bf16 matrix instructions (avx512_bf16 or AMX), which make bf16 fast."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        flags = []
    if {"avx512_bf16", "amx_bf16"} & set(flags):
        return True
    return torch.backends.cpu.get_cpu_capability() == "AVX512_BF16"  # not Linux, or no /proc


def resolve_device(device: str) -> str:
    """"auto" → "cuda" when torch sees a GPU, else "cpu"; any other device name is returned unchanged."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return str(device)


class Backend:
    """One backend as a strategy: where it runs, its dtype and memory layout, and how it builds a head.

    Subclasses override what differs. `fold`: Conv+BatchNorm folded first. `layout`: memory format of
    the weights and the prepared frames. `unavailable()`: why it cannot run here, or None.
    `dtype(cuda_dtype)`: dtype of weights and frames. `build(head, example, cache_dir)`: the callable
    that runs a head (already folded, cast and moved) on inputs shaped like `example`.
    """

    name = ""
    on_gpu = False
    fold = True
    layout = torch.channels_last

    def unavailable(self) -> str | None:
        return None

    def dtype(self, cuda_dtype: torch.dtype) -> torch.dtype:
        return torch.float32

    def build(self, head: nn.Module, example: torch.Tensor, cache_dir):
        return head


class _Fp32(Backend):
    name, fold, layout = "fp32", False, torch.contiguous_format


class _ChannelsLast(Backend):
    name = "channels_last"


class _Bf16(Backend):
    """bf16 weights and activations (CPU autocast would re-cast every op)."""

    name = "bf16"

    def unavailable(self):
        if not cpu_supports_bf16():
            return ("backend 'bf16' needs a CPU with avx512_bf16 or AMX; this one has neither "
                    "(bf16 would be emulated and slower than fp32): use 'channels_last'")
        return None

    def dtype(self, cuda_dtype):
        return torch.bfloat16


class _Compile(Backend):
    """The bf16 (else channels_last) setting under `torch.compile`: frozen weights (folded, packed for oneDNN
    once) and inductor's C++ wrapper (no Python between kernels). Minutes at start-up on 2 cores."""

    name = "compile"

    def dtype(self, cuda_dtype):
        return torch.bfloat16 if cpu_supports_bf16() else torch.float32

    def build(self, head, example, cache_dir):
        import torch._inductor.config as inductor_config
        compiled = torch.compile(head, dynamic=False)
        with inductor_config.patch(freezing=True, cpp_wrapper=True), torch.inference_mode():
            compiled(example)  # compiles now, at start-up
        return compiled


class _Cuda(Backend):
    """`cuda_dtype` weights on an NVIDIA GPU, under autocast when that is fp16 or bf16."""

    name, on_gpu = "cuda", True

    def unavailable(self):
        return None if torch.cuda.is_available() else "backend 'cuda' asked for, but torch sees no CUDA GPU"

    def dtype(self, cuda_dtype):
        return cuda_dtype

    def build(self, head, example, cache_dir):
        if example.dtype == torch.float32:
            return head

        def run(x):
            with torch.autocast("cuda", dtype=example.dtype):
                return head(x)
        return run


class _Onnx(Backend):
    """onnxruntime's CPU provider on a float32 export of the head (exported once per model and size)."""

    name, fold, layout = "onnx", False, torch.contiguous_format

    def unavailable(self):
        import importlib.util
        if importlib.util.find_spec("onnxruntime") is None:
            return "backend 'onnx' needs onnxruntime, which is not installed: pip install 'monopcc_ros[onnx]'"
        return None

    def build(self, head, example, cache_dir):
        return _onnx_runner(head, example, cache_dir)


STRATEGIES = {backend.name: backend for backend in (_Fp32(), _ChannelsLast(), _Bf16(), _Compile(), _Cuda(), _Onnx())}
BACKENDS = ("auto",) + tuple(STRATEGIES)


def resolve_backend(backend: str, device: str) -> str:
    """"auto" → cuda | bf16 | channels_last for this device; other names are checked for availability."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    on_gpu = resolve_device(device).startswith("cuda")
    if backend == "auto":
        backend = "cuda" if on_gpu else ("bf16" if cpu_supports_bf16() else "channels_last")
    strategy = STRATEGIES[backend]
    if strategy.on_gpu != on_gpu:
        raise BackendUnavailable(f"backend {backend!r} does not run on device {device!r}: "
                                 "use backend 'cuda' with device 'cuda[:N]' and a CPU backend otherwise")
    reason = strategy.unavailable()
    if reason is not None:
        raise BackendUnavailable(reason)
    return backend


def fold_batch_norm(module: nn.Module) -> nn.Module:
    """A copy of `module` with each Conv2d→BatchNorm2d folded into one Conv2d (eval-mode arithmetic)."""
    return _fold_in_place(copy.deepcopy(module))


def _fold_in_place(module: nn.Module) -> nn.Module:
    """Fold `module` as one torch.fx graph where it traces; where it does not (shape-dependent code, as in
    MonoViT's transformer), fold each child on its own, so that its convolution units are still folded."""
    from torch.fx.experimental.optimization import fuse
    if not any(isinstance(m, nn.BatchNorm2d) for m in module.modules()):
        return module
    try:
        return fuse(module, inplace=True)
    except Exception:  # torch.fx raises TraceError and assorted errors on code it cannot trace
        for name, child in module.named_children():
            setattr(module, name, _fold_in_place(child))
        return module


def abs_rel(prediction: np.ndarray, reference: np.ndarray) -> float:
    """Mean |prediction − reference| / reference over pixels where both are finite and reference > 0."""
    valid = np.isfinite(prediction) & np.isfinite(reference) & (reference > 0)
    if not valid.any():
        return math.inf
    return float(np.mean(np.abs(prediction[valid] - reference[valid]) / reference[valid]))


@dataclass
class Parity:
    """How far a backend's depth is from fp32 eager over some frames (metres; Abs Rel is a fraction)."""

    backend: str
    max_abs_diff: float
    median_abs_diff: float
    abs_rel: float

    @property
    def accepted(self) -> bool:
        return self.abs_rel <= PARITY_MAX_ABS_REL

    def __str__(self) -> str:
        return (f"{self.backend} vs fp32: max |Δdepth| {self.max_abs_diff:.2e} m, median {self.median_abs_diff:.2e} m, "
                f"Abs Rel {self.abs_rel:.2e} ({'accepted' if self.accepted else 'refused'})")


def parity(engine: "Engine", reference: "Engine", frames) -> Parity:
    """Run both engines on the same uint8 RGB frames (in order) and compare the depth maps."""
    diffs, rels = [], []
    engine.reset()
    reference.reset()
    for frame in frames:
        got = engine.infer(frame, pose=False).depth
        want = reference.infer(frame, pose=False).depth
        valid = np.isfinite(got) & np.isfinite(want)
        diffs.append(np.abs(got[valid] - want[valid]))
        rels.append(abs_rel(got, want))
    engine.reset()
    reference.reset()
    diffs = np.concatenate(diffs) if diffs else np.array([math.inf])
    return Parity(engine.backend, float(diffs.max()), float(np.median(diffs)), float(np.mean(rels)))


def warmup_frames(height: int, width: int, count: int = 2, seed: int = 0) -> list[np.ndarray]:
    """Smooth random uint8 RGB textures, shifted a little from frame to frame, for warm-up and parity."""
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 256, (height // 8 + 2, width // 8 + 2, 3), dtype=np.uint8),
                      (width + 8 * count, height), interpolation=cv2.INTER_CUBIC)
    return [np.ascontiguousarray(base[:, 8 * i: 8 * i + width]) for i in range(count)]


@dataclass
class Prediction:
    """One frame's result.

    depth: (H_out, W_out) float32 metres, NaN where invalid. T_prev_to_curr: (4, 4) float64 mapping points
    in the previous frame's camera into the current one's, None for the first frame (or `pose=False`).
    timings: seconds per stage: prepare, depth_forward, pose_forward, postprocess.
    """

    depth: np.ndarray
    T_prev_to_curr: np.ndarray | None
    timings: dict = field(default_factory=dict)

    @property
    def overhead(self) -> float:
        """Seconds spent outside the two network forwards."""
        return self.timings["prepare"] + self.timings["postprocess"]


class _DepthHead(nn.Module):
    """DepthNet → its full-resolution disparity only: (B,3,H,W) → (B,1,H,W)."""

    def __init__(self, depth_net: nn.Module):
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image):
        return self.depth_net(image)[0]


class _PoseHead(nn.Module):
    """PoseNet → the motion earlier→later of the pair as (axisangle, translation), each (B,1,3)."""

    def __init__(self, pose_net: nn.Module):
        super().__init__()
        self.pose_net = pose_net

    def forward(self, pair):
        axisangle, translation = self.pose_net(pair)
        return axisangle[:, 0], translation[:, 0]


class Engine:
    """DepthNet + PoseNet on one backend at one network input size; see the module docstring.

    depth_net, pose_net: the networks (copied, never modified). input_height/width: network input size
    (multiples of 32). Depth in metres = depth from `disp_to_depth(disp, min_depth, max_depth)` ×
    `metric_scale` (model units) × the unit's metres (`depth_unit` "m" or "mm"). device: "cpu", "cuda[:N]"
    or "auto" (`resolve_device`). `startup_seconds`: building, compiling and warming up, parity excluded.
    """

    def __init__(self, depth_net: nn.Module, pose_net: nn.Module, *, input_height: int, input_width: int,
                 min_depth: float, max_depth: float, metric_scale: float = 1.0, depth_unit: str = "m",
                 backend: str = "auto", device: str = "cpu", cuda_dtype: torch.dtype = torch.float16,
                 warmup: int = 2, check_parity: bool = True, onnx_dir: str | Path | None = None):
        if input_height <= 0 or input_width <= 0 or input_height % 32 or input_width % 32:
            raise ValueError(f"network input size must be positive multiples of 32, got {input_height}×{input_width}")
        if depth_unit not in DEPTH_UNIT_METRES:
            raise ValueError(f"depth_unit must be one of {sorted(DEPTH_UNIT_METRES)}, got {depth_unit!r}")
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.requested = backend
        device = resolve_device(device)
        self.height, self.width = int(input_height), int(input_width)
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.metres_per_depth = float(metric_scale) * DEPTH_UNIT_METRES[depth_unit]
        self._source_nets = (depth_net, pose_net)
        self._settings = dict(input_height=input_height, input_width=input_width, min_depth=min_depth,
                              max_depth=max_depth, metric_scale=metric_scale, depth_unit=depth_unit)
        self._cuda_dtype, self._onnx_dir = cuda_dtype, onnx_dir
        self._frames_for_checks = warmup_frames(self.height, self.width, count=max(warmup, 2))
        self._warmup = warmup
        self._start(resolve_backend(backend, device), device)
        self.parity = self.check_parity() if check_parity and self.backend != "fp32" else None

    def _start(self, backend: str, device: str) -> None:
        """Build the heads for `backend`, allocate the frame buffers and warm up (timed as start-up)."""
        started = time.perf_counter()
        self.backend = backend
        self.strategy = STRATEGIES[backend]
        self.device = torch.device(device if self.strategy.on_gpu else "cpu")
        self.dtype = self.strategy.dtype(self._cuda_dtype)
        self.memory_format = self.strategy.layout
        self._allocate()
        self._depth, self._pose = self._build()
        try:
            for frame in self._frames_for_checks[:self._warmup]:
                self.infer(frame)
        except NonFiniteOutput as error:
            log.warning("warm-up: %s; frames giving NaN will be refused", error)
        self.reset()
        self.startup_seconds = time.perf_counter() - started
        log.info("inference backend %s (asked for %s) on %s, %d×%d, start-up %.2f s", self.backend, self.requested,
                 self.device, self.height, self.width, self.startup_seconds)

    def check_parity(self) -> Parity:
        """Compare this engine's depth with fp32 eager's on the warm-up frames. A departure above
        `PARITY_MAX_ABS_REL` raises `BackendRejected`, or with backend "auto" falls back to fp32 eager."""
        reference = Engine(*self._source_nets, **self._settings, backend="fp32", warmup=0, check_parity=False)
        report = parity(self, reference, self._frames_for_checks)
        log.info("%s", report)
        if not report.accepted:
            if self.requested != "auto":
                raise BackendRejected(f"{report}: more than {PARITY_MAX_ABS_REL:.0%} Abs Rel")
            log.warning("%s: falling back to fp32 eager", report)
            self._start("fp32", "cpu")
        return report

    @classmethod
    def from_model(cls, model, **kwargs) -> "Engine":
        """An engine for a `monopcc.model_file.LoadedModel` (or anything with the same fields)."""
        settings = dict(input_height=model.input_height, input_width=model.input_width,
                        min_depth=model.min_depth, max_depth=model.max_depth, metric_scale=model.metric_scale,
                        depth_unit=model.depth_unit)
        settings.update(kwargs)
        return cls(model.depth_net, model.pose_net, **settings)

    # ------------------------------------------------------------------------------------------- building
    def _build(self) -> tuple:
        """(depth head, pose head) as the strategy runs them: copied, folded, cast, laid out, built."""
        heads = []
        for wrap, net, example in zip((_DepthHead, _PoseHead), self._source_nets, (self._frames[0], self._pair)):
            head = wrap(copy.deepcopy(net).float().eval())
            if self.strategy.fold:
                head = _fold_in_place(head)
            head = head.to(self.device, self.dtype).to(memory_format=self.memory_format)
            heads.append(self.strategy.build(head, torch.rand_like(example), self._onnx_dir))
        return tuple(heads)

    def _allocate(self) -> None:
        """The per-frame buffers, made once: resized uint8 frame, two prepared frames, the pose pair."""
        h, w = self.height, self.width
        pin = self.device.type == "cuda"
        self._resized_tensor = torch.empty((h, w, 3), dtype=torch.uint8, pin_memory=pin)
        self._resized = self._resized_tensor.numpy()
        self._resized_device = (torch.empty((h, w, 3), dtype=torch.uint8, device=self.device) if pin
                                else self._resized_tensor)
        self._frames = [torch.empty((1, 3, h, w), dtype=self.dtype, device=self.device)
                        .contiguous(memory_format=self.memory_format) for _ in range(2)]
        self._pair = torch.empty((1, 6, h, w), dtype=self.dtype, device=self.device
                                 ).contiguous(memory_format=self.memory_format)
        self._current = 0
        self._has_previous = False
        self._host_disp = torch.empty((h, w), dtype=torch.float32, pin_memory=pin)

    def reset(self) -> None:
        """Forget the previous frame: the next `infer` gives no pose (a new sequence starts)."""
        self._has_previous = False

    # ----------------------------------------------------------------------------------------- per frame
    def prepare(self, rgb: np.ndarray) -> torch.Tensor:
        """uint8 RGB (H, W, 3) → the next prepared frame (1,3,h,w) in [0, 1], in the engine's dtype/layout."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"engine needs (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
        if rgb.shape[:2] == (self.height, self.width):
            np.copyto(self._resized, rgb)
        else:
            interpolation = cv2.INTER_AREA if rgb.shape[0] > self.height else cv2.INTER_LINEAR
            cv2.resize(rgb, (self.width, self.height), dst=self._resized, interpolation=interpolation)
        if self._resized_device is not self._resized_tensor:
            self._resized_device.copy_(self._resized_tensor, non_blocking=True)
        self._current ^= 1
        frame = self._frames[self._current]
        # (H,W,3) viewed as (1,3,H,W) is already NHWC in memory: one fused convert-and-scale pass
        torch.mul(self._resized_device.permute(2, 0, 1).unsqueeze(0), 1.0 / 255.0, out=frame)
        return frame

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @torch.inference_mode()
    def infer(self, rgb: np.ndarray, output_size: tuple[int, int] | None = None, pose: bool = True) -> Prediction:
        """One frame: uint8 RGB (H, W, 3) → `Prediction` with depth at `output_size` (height, width;
        default the input's size) and, from the second frame on, T_prev_to_curr.

        Raises `NonFiniteOutput` (and keeps the previous frame) when a network gives NaN or inf.
        """
        out_h, out_w = output_size if output_size is not None else rgb.shape[:2]
        if out_h <= 0 or out_w <= 0:
            raise ValueError(f"output size must be positive, got {out_h}×{out_w}")
        timings = {}
        t0 = time.perf_counter()
        frame = self.prepare(rgb)
        self._sync()
        t1 = time.perf_counter()
        disp = self._depth(frame)
        self._sync()
        t2 = time.perf_counter()
        T = None
        if pose and self._has_previous:
            self._pair[:, :3].copy_(self._frames[self._current ^ 1])
            self._pair[:, 3:].copy_(frame)
            axisangle, translation = self._pose(self._pair)
            T = transformation_from_parameters(axisangle.float(), translation.float())[0]
            T = T.to(torch.float64).cpu().numpy()
        self._sync()
        t3 = time.perf_counter()
        depth = self._metric_depth(disp, out_h, out_w)
        if not np.isfinite(depth).all() or (T is not None and not np.isfinite(T).all()):
            self._current ^= 1  # keep the last good frame as the previous one
            raise NonFiniteOutput("the model produced NaN or infinite " + ("depth" if not np.isfinite(depth).all()
                                                                           else "pose") + " for this frame")
        self._has_previous = True
        t4 = time.perf_counter()
        timings.update(prepare=t1 - t0, depth_forward=t2 - t1, pose_forward=t3 - t2, postprocess=t4 - t3)
        return Prediction(depth, T, timings)

    def _metric_depth(self, disp, out_h: int, out_w: int) -> np.ndarray:
        """(1,1,h,w) sigmoid disparity → (out_h, out_w) float32 metres, resized as disparity (as evaluation does)."""
        scaled_disp, _ = disp_to_depth(disp[0, 0].float(), self.min_depth, self.max_depth)
        self._host_disp.copy_(scaled_disp, non_blocking=True)
        self._sync()
        small = self._host_disp.numpy()
        resized = small if (out_h, out_w) == small.shape else cv2.resize(small, (out_w, out_h),
                                                                         interpolation=cv2.INTER_LINEAR)
        depth = np.empty((out_h, out_w), np.float32)
        np.divide(np.float32(self.metres_per_depth), resized, out=depth)
        return depth


# ------------------------------------------------------------------------------------------------ models
def bundled_model_path() -> Path:
    """The default model shipped with the package, `share/monopcc_ros/models/*.pt`, looked up in order in:
    the package's share directory from the ament index (a colcon workspace, or any prefix on
    AMENT_PREFIX_PATH), the install prefix this module was installed under, the interpreter's prefix (a pip
    install), and `models/` in the source tree."""
    candidates = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            candidates.append(Path(get_package_share_directory("monopcc_ros")) / "models")
        except (PackageNotFoundError, ValueError, OSError):  # not in the index, or AMENT_PREFIX_PATH unset
            pass
    except ImportError:  # no ament_index_python: a plain pip environment
        pass
    here = Path(__file__).resolve()
    site = here.parents[1]  # …/lib/pythonX.Y/site-packages when installed
    if site.name in ("site-packages", "dist-packages") and site.parent.parent.name == "lib":
        candidates.append(site.parents[2] / "share" / "monopcc_ros" / "models")
    candidates += [Path(sys.prefix) / "share" / "monopcc_ros" / "models", here.parents[1] / "models"]
    candidates = list(dict.fromkeys(candidates))
    for folder in candidates:
        found = sorted(folder.glob("*.pt"))
        if found:
            return found[0]
    raise FileNotFoundError("no bundled model found in " + " or ".join(str(c) for c in candidates)
                            + "; give a model file or an official weights folder")


# ------------------------------------------------------------------------------------------------- ONNX
_ONNX_HEADS = {_DepthHead: ("depth.onnx", ["disp"]), _PoseHead: ("pose.onnx", ["axisangle", "translation"])}


def _export_head(head: nn.Module, example: torch.Tensor, path: Path, opset: int) -> None:
    """One head to ONNX at `path`, dynamic H and W; written beside it first, then renamed into place."""
    import importlib.util
    if importlib.util.find_spec("onnx") is None:
        raise BackendUnavailable("ONNX export needs the 'onnx' package, which is not installed: "
                                 "pip install 'monopcc_ros[onnx]'")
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
    for head, channels in ((_DepthHead(copy.deepcopy(depth_net).float().eval()), 3),
                           (_PoseHead(copy.deepcopy(pose_net).float().eval()), 6)):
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


def _onnx_runner(head: nn.Module, example: torch.Tensor, cache_dir) -> _OnnxRunner:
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
