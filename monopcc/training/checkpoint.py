"""Training checkpoints: atomic writes, `weights_only` loads, and the random-number state for exact resume.

A checkpoint is `<run>/checkpoints/step_<NNNNNNNN>.pt`, a dict of plain types and tensors. Writes go to a
temporary file that is renamed into place, so a run killed at any moment leaves only complete files; the
newest complete one is what `--resume` continues from.
"""
from __future__ import annotations

import random
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from monopcc.inference.model_file import atomic_torch_save
from monopcc.safe_load import load_weights_only

_NAME = re.compile(r"^step_(\d{8})\.pt$")


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from; the message names the file and the problem."""


def capture_rng_state() -> dict:
    """The torch (CPU and CUDA), Python and NumPy global generators, as tensors and plain types."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "python": [list(t) if isinstance(t, tuple) else t for t in random.getstate()],
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict) -> None:
    """Inverse of `capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_path(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}.pt"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first (temporary files of an interrupted write are ignored)."""
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if _NAME.match(p.name))


def save_checkpoint(run_dir: str | Path, step: int, state: dict, keep: int = 2, keep_step: int | None = None) -> Path:
    """Write `state` atomically as the checkpoint of `step`, then delete all but the newest `keep` (and that of
    `keep_step`: the best validation's)."""
    path = checkpoint_path(run_dir, step)
    atomic_torch_save(state, path)
    kept = None if keep_step is None else checkpoint_path(run_dir, keep_step)
    for old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        if old != kept:
            old.unlink(missing_ok=True)
    for stale in path.parent.glob(".step_*.tmp"):  # left by a writer killed mid-write (one writer per run)
        stale.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint with `weights_only=True`; errors name the file."""
    path = Path(path)
    state = load_weights_only(path, CheckpointError, "checkpoint")
    if not isinstance(state, dict) or "step" not in state:
        raise CheckpointError(f"{path}: not a training checkpoint (no 'step' entry)")
    if (where := _first_non_finite(state)) is not None:
        raise CheckpointError(f"{path}: {where} holds NaN or infinite values")
    return state


def _first_non_finite(value, where: str = "") -> str | None:
    """The key path of the first floating tensor in a nested state with a NaN or inf, or None."""
    if isinstance(value, torch.Tensor):
        return where if value.is_floating_point() and not torch.isfinite(value).all() else None
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for key, item in items:
        if (found := _first_non_finite(item, f"{where}.{key}" if where else str(key))) is not None:
            return found
    return None


def check_run_dir(run_dir: str | Path, needed_bytes: int) -> None:
    """Before training starts: the run directory can be written and its disk has `needed_bytes` free.

    A run that finds out at its first checkpoint, hours in, that it cannot save has lost those hours.
    """
    folder = Path(run_dir) / "checkpoints"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder) as probe:
            probe.write(b"0" * 4096)
            probe.flush()
    except OSError as e:
        raise CheckpointError(f"{folder}: the run directory is not writable ({e.strerror or e})") from e
    free = shutil.disk_usage(folder).free
    if free < needed_bytes:
        raise CheckpointError(f"{folder}: only {free / 2**20:.1f} MiB free on its disk, checkpoints and the "
                              f"exported model need about {needed_bytes / 2**20:.1f} MiB")


def latest_checkpoint(run_dir: str | Path) -> Path:
    """The newest complete checkpoint of a run; CheckpointError when there is none."""
    found = list_checkpoints(run_dir)
    if not found:
        raise CheckpointError(f"{Path(run_dir) / 'checkpoints'}: no checkpoint to resume from")
    return found[-1]
