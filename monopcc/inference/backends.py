"""Engine backends as strategies: where each runs, its dtype and memory layout, and how it builds a head.

"fp32" eager (the reference); "channels_last" (Conv+BatchNorm folded, NHWC); "bf16" (that, in bf16 weights
and activations, on CPUs with avx512_bf16 or AMX); "compile" (the best CPU setting under `torch.compile`
with frozen weights: the fastest here, minutes at start-up); "cuda" (fp32, fp16 or bf16 on an NVIDIA GPU);
"onnx" (onnxruntime) and "openvino" (OpenVINO's CPU plugin, fp32), both on the same ONNX export, when
installed; "openvino-int8" (that, with the DepthNet's decoder in int8 through NNCF, when installed; a lossy
backend, whose depth the engine audits on real frames against "openvino"'s). "auto" takes cuda on a GPU; on a
CPU it races `race_candidates` (the engine measures them at start-up and keeps the result), of which
`default_backend` (bf16 where the CPU has it, else channels_last) is always one. Under the engine, over the
runtimes of `monopcc.inference.onnx`.
"""
from __future__ import annotations

import copy
from pathlib import Path

import torch
from torch import nn

from monopcc.inference.heads import DepthHead
from monopcc.inference.onnx import missing_package, onnx_runner, openvino_runner


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run here (no GPU, no bf16 CPU, onnxruntime or openvino not installed)."""


class BackendRejected(RuntimeError):
    """The backend runs but its depth departs from fp32 eager by more than `PARITY_MAX_ABS_REL`."""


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
    the weights and the prepared frames. `audited_against`: for a lossy backend, the backend (same dtype and
    layout) whose depth it is audited against on real frames (`monopcc.inference.engine.Audit`), else None.
    `unavailable()`: why it cannot run here, or None.
    `dtype(cuda_dtype)`: dtype of weights and frames. `build(head, example, cache_dir)`: the callable
    that runs a head (already folded, cast and moved) on inputs shaped like `example`.
    """

    name = ""
    on_gpu = False
    fold = True
    layout = torch.channels_last
    audited_against: str | None = None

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
    runtimes = ("onnxruntime",)

    def unavailable(self):
        if (package := missing_package(*self.runtimes)) is not None:
            return (f"backend {self.name!r} needs {package}, which is not installed: "
                    f"pip install 'monopcc_ros[{self.name}]'")
        return None

    def build(self, head, example, cache_dir):
        return onnx_runner(head, example, cache_dir, torch.get_num_threads())


class _OpenVino(_Onnx):
    """OpenVINO's CPU plugin in fp32 on the same export as "onnx", compiled at the input size and cached."""

    name = "openvino"
    runtimes = ("openvino",)

    def build(self, head, example, cache_dir):
        return openvino_runner(head, example, cache_dir, torch.get_num_threads())


class _OpenVinoInt8(_OpenVino):
    """"openvino" with the DepthNet's decoder convolutions in int8 and its encoder in fp32
    (`monopcc.inference.onnx.int8_decoder_settings`), quantised by NNCF at the first build and cached; the
    PoseNet as in "openvino". Its parity at start-up is checked on textures only, which can miss a departure on
    real frames, so the engine also audits it on real frames against "openvino"."""

    name = "openvino-int8"
    runtimes = ("openvino", "nncf")
    audited_against = "openvino"

    def build(self, head, example, cache_dir):
        return openvino_runner(head, example, cache_dir, torch.get_num_threads(), int8=isinstance(head, DepthHead))


STRATEGIES = {backend.name: backend for backend in
              (_Fp32(), _ChannelsLast(), _Bf16(), _Compile(), _Cuda(), _Onnx(), _OpenVino(), _OpenVinoInt8())}
BACKENDS = ("auto",) + tuple(STRATEGIES)
RACED_RUNTIMES = ("openvino", "onnx")  # what `auto` races against the default on a CPU, where installed
# ("openvino-int8" is not: at the bundled model's own input size it departs from fp32 by more than the bound on a
# validation scene, where its start-up check on textures and its audit's first frames both accepted it)


def default_backend(device: str) -> str:
    """The backend chosen without measuring: cuda on a GPU, else bf16 where the CPU has it, else channels_last."""
    if resolve_device(device).startswith("cuda"):
        return "cuda"
    return "bf16" if cpu_supports_bf16() else "channels_last"


def race_candidates(device: str) -> tuple[str, ...]:
    """What `auto` chooses among on `device`, `default_backend` first: on a GPU cuda alone; on a CPU also
    the runtimes of `RACED_RUNTIMES` that are installed. ("compile" is left out: minutes to start.)"""
    default = default_backend(device)
    if default == "cuda":
        return (default,)
    return (default,) + tuple(name for name in RACED_RUNTIMES if STRATEGIES[name].unavailable() is None)


def resolve_backend(backend: str, device: str) -> str:
    """"auto" → `default_backend` for this device; other names are checked for availability."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    on_gpu = resolve_device(device).startswith("cuda")
    if backend == "auto":
        backend = default_backend(device)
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
    return fold_batch_norm_in_place(copy.deepcopy(module))


def fold_batch_norm_in_place(module: nn.Module) -> nn.Module:
    """Fold `module` as one torch.fx graph where it traces; where it does not (shape-dependent code, as in
    MonoViT's transformer), fold each child on its own, so that its convolution units are still folded."""
    from torch.fx.experimental.optimization import fuse
    if not any(isinstance(m, nn.BatchNorm2d) for m in module.modules()):
        return module
    try:
        return fuse(module, inplace=True)
    except Exception:  # torch.fx raises TraceError and assorted errors on code it cannot trace
        for name, child in module.named_children():
            setattr(module, name, fold_batch_norm_in_place(child))
        return module
