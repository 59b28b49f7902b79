"""What the engine builds once and keeps: ONNX exports, compiled OpenVINO models and the `auto` race's
results, in the user's cache folder ($XDG_CACHE_HOME/monopcc, else ~/.cache/monopcc). Every file is named
by a digest of what it depends on (the weights, the input size, the library versions, this CPU) and
written atomically, so that another model, size, version or machine never reads a stale or half-written one.
"""
from __future__ import annotations

import glob
import hashlib
import inspect
import os
import platform
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable

import torch
from torch import nn


def user_cache_dir() -> Path:
    """$XDG_CACHE_HOME/monopcc, else ~/.cache/monopcc (created on first write, not here)."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "monopcc"


def digest(*parts: str) -> str:
    """16 hex digits of the SHA-256 of `parts`, joined."""
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


def weights_digest(*modules: nn.Module) -> str:
    """16 hex digits over the classes and settings (`repr`, with each module's `extra_repr`), the source files
    that define those classes, and the parameter names, dtypes, shapes and values of `modules`: the same weights
    under other settings, or under code that computes otherwise, are another network."""
    sha = hashlib.sha256()
    for source in sorted({_source_file(type(sub)) for module in modules for sub in module.modules()}):
        sha.update(Path(source).read_bytes() if source else b"")
    for module in modules:
        sha.update(repr(module).encode())
        for name, value in module.state_dict().items():
            sha.update(f"{name} {value.dtype} {tuple(value.shape)}".encode())
            sha.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return sha.hexdigest()[:16]


def _source_file(cls: type) -> str:
    """The path of the file that defines `cls`, "" where there is none (a class built into the interpreter)."""
    try:
        return inspect.getsourcefile(cls) or ""
    except TypeError:
        return ""


def cpu_fingerprint() -> str:
    """This CPU as a compiled model or a timing depends on it: model name, instruction-set flags, cores."""
    model, flags = platform.processor(), ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = " ".join(sorted(value.split()))
                break
    except OSError:
        flags = torch.backends.cpu.get_cpu_capability()
    return digest(model, flags, str(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()))


def write_atomically(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> None:
    """`write(file)` into a temporary file beside `path`, fsync, then `os.replace`: readers see the old file
    or the whole new one, never half of it. Temporary files a killed writer left are removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        stale.unlink(missing_ok=True)
