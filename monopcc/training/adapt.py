"""Adapting a model to one endoscope's recording, self-supervised: no pose topic, no depth, no settings to choose.

The recording is split in time: its last `val_fraction` of frames are held out, and how far the depth there is
from the recording's own two-view geometry (`monopcc.training.trainer.two_view_validation`: the points the flow
triangulates, scale-invariant) is the score that stops training once it no longer improves (`TrainConfig.early_stop_patience`) or the time is up; the networks of the best score
are exported. The motion of the warps is two-view geometry of optical flow by default (its sources chosen by
parallax; rotation and direction from the flow, length by triangulation against the depth, the scale held by the
anchor), or structure from motion of the recording ("sfm"). The recipe is the one measured on real video in
benchmarks/RESULTS.md ("Real endoscope video"): the bundled model's networks and input size, warm-up forward
warping without the auto-mask, batch 8, AdamW 1e-4 (depth encoder), 5e-5 (decoder), 1e-3 (PoseNet).
"""
from __future__ import annotations

import copy
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from monopcc.data.spec import BagSource, build_dataset, dataset_K_normalised, motion_flags
from monopcc.inference.model_file import read_model_file, depth_limits
from monopcc.method.steps import LossConfig, TWO_VIEW_MOTIONS
from monopcc.training.config import TrainConfig
from monopcc.training.init_weights import init_from
from monopcc.training.run import match_depth_range
from monopcc.training.trainer import TrainResult, build_nets, two_view_validation, train


@dataclass(frozen=True)
class AdaptSettings:
    """What `adapt` may be told; the defaults are the measured recipe's. `time_limit_s` counts from the start of
    `adapt` (reading the recording and its motion included); `shading_weight` adds the light's shading loss."""

    motion: str = "flow"
    val_fraction: float = 0.2
    max_steps: int = 400
    validate_every: int = 25
    patience: int = 4
    time_limit_s: float = 600.0
    shading_weight: float = 0.0
    batch_size: int = 8
    seed: int = 0
    progress: bool = True

    def __post_init__(self):
        if self.motion not in TWO_VIEW_MOTIONS:
            raise ValueError(f"adaptation moves with {' or '.join(TWO_VIEW_MOTIONS)} (no pose topic), "
                             f"got {self.motion!r}")
        if not 0.05 <= self.val_fraction <= 0.5:
            raise ValueError(f"val_fraction must be in [0.05, 0.5], got {self.val_fraction}")
        if self.max_steps <= 0 or self.validate_every <= 0 or self.patience <= 0 or self.time_limit_s <= 0:
            raise ValueError("max_steps, validate_every, patience and time_limit_s must be positive")


@dataclass
class AdaptResult:
    model_path: Path
    run_dir: Path
    steps: int
    best_step: int | None
    stopped: str | None          # why it ended before max_steps
    start_score: float           # the held-out two-view error of the starting model
    best_score: float | None     # the same at the exported step
    train_triplets: int
    val_triplets: int
    motion_pairs: dict
    seconds: float


def adapt_config(model_path: str | Path, settings: AdaptSettings) -> TrainConfig:
    """The adaptation recipe for the networks of `model_path`: its depth net, input size and depth limits."""
    payload = read_model_file(model_path)
    min_depth, max_depth = depth_limits(payload)
    loss = LossConfig(min_depth=min_depth, max_depth=max_depth, automask=False, motion=settings.motion,
                      flow_fallback="skip", shading_weight=settings.shading_weight)
    return TrainConfig(height=payload["input_height"], width=payload["input_width"], batch_size=settings.batch_size,
                       depth_net=payload["depth_net"], depth_net_kwargs=payload["depth_net_kwargs"],
                       pose_net_kwargs=payload["pose_net_kwargs"], loss=loss, warmup_steps=settings.max_steps,
                       followup_steps=0, epoch_steps=175, lr_depth_encoder=1e-4, lr_rest=5e-5, lr_pose=1e-3,
                       checkpoint_every=settings.validate_every, keep_checkpoints=2,
                       validate_every=settings.validate_every, validate_frames=64, validation="two_view",
                       early_stop_patience=settings.patience, seed=settings.seed, progress=settings.progress)


def split_recording(recording: str | Path, config: TrainConfig, val_fraction: float):
    """(training triplets, augmented, of the first 1 − `val_fraction` of the frames; validation triplets of the
    rest), both with the two-view motion of `config.loss.motion` (computed once, cached)."""
    train_set = build_dataset([BagSource(str(recording))], config, augment=True, motion=config.loss.motion)
    val_set = copy.copy(train_set)  # the same index, mask and motion, read once
    val_set.augment = False
    return train_set.keep_span(0.0, 1.0 - val_fraction), val_set.keep_span(1.0 - val_fraction, 1.0)


def adapt(recording: str | Path, out: str | Path, run_dir: str | Path, model_path: str | Path,
          settings: AdaptSettings = AdaptSettings()) -> AdaptResult:
    """Adapt the model file `model_path` to the bag `recording`; write the adapted model to `out` (atomically)."""
    started = time.monotonic()
    config = adapt_config(model_path, settings)
    train_set, val_set = split_recording(recording, config, settings.val_fraction)
    nets = build_nets(config)
    source = init_from(nets.depth, nets.pose, model_path)
    match_depth_range(nets.depth, source, config, train_set)
    torch.manual_seed(config.seed)
    start_score = two_view_validation(nets, val_set, config)["score"]
    left = settings.time_limit_s - (time.monotonic() - started) - 15.0  # the export and copy
    if left <= 0:
        raise TimeoutError(f"{settings.time_limit_s:.0f} s were spent before training could start (reading "
                           f"{recording} and its motion); give more time")
    flags = motion_flags(train_set)
    result: TrainResult = train(config, train_set, run_dir, K_normalised=dataset_K_normalised(train_set),
                                val_set=val_set, nets=nets, time_limit_s=left, metric_scale=source[2],
                                provenance={"adapted_from": str(model_path), "recording": str(recording),
                                            "motion": settings.motion},
                                run_info={"adapt": {"recording": str(recording), "model": str(model_path),
                                                    "val_fraction": settings.val_fraction},
                                          "motion_pairs": flags})
    if result.model_path is None:
        raise KeyboardInterrupt(f"adaptation interrupted ({result.interrupted}); {run_dir} holds its checkpoint")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial")
    shutil.copyfile(result.model_path, partial)
    partial.replace(out)
    return AdaptResult(out, Path(run_dir), result.step, result.best_step, result.stopped, start_score,
                       result.best_score, len(train_set), len(val_set), flags, time.monotonic() - started)
