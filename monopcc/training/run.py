"""A training run from a config, the data description and a run folder: what `monopcc-train` and the
ablation call. Builds the datasets and the networks, loads initial weights, then `monopcc.training.trainer.train`."""
from __future__ import annotations

import math
from pathlib import Path

import torch

from monopcc.data.spec import DataSpec, build_dataset, dataset_K_normalised, motion_flags
from monopcc.training.init_weights import init_depth_encoder, init_from, init_pose_encoder
from monopcc.training.trainer import TrainResult, build_nets, refit_depth_range, train
from monopcc.training.config import TrainConfig


def run_training(config: TrainConfig, data: DataSpec, run_dir: str | Path, *, init_from_path=None,
                 init_depth_from_path=None, init_pose_from_path=None, init_depth_encoder_path=None,
                 init_pose_encoder_path=None, resume: bool = False, override: bool = False,
                 provenance: dict | None = None) -> TrainResult:
    """Train `config` on `data` in `run_dir`. Initial weights (ignored on resume): both networks from a
    run, model file or official folder, then the DepthNet alone and the PoseNet alone from others, then
    ImageNet encoders ('imagenet' or a file) on top. A DepthNet from a model file of other depth limits, in
    metres where the run's are known (`--motion odometry`), else in model units, is refitted to them
    (`match_depth_range`)."""
    motion = config.loss.motion if config.loss.motion != "posenet" else None
    train_set = build_dataset(data.train, config, augment=data.augment, perturbation=data.perturbation, motion=motion)
    two_view = config.validation == "two_view"  # the run's two-view motion and its points, no truth
    val_set = build_dataset(data.val, config, augment=False, ground_truth=not two_view,
                            motion=motion if two_view else None) if data.val else None
    flags = motion_flags(train_set)
    if flags and config.progress:
        print(f"motion of the training pairs ({config.loss.motion}): " + ", ".join(f"{count} {flag}" for flag, count
                                                                                  in sorted(flags.items()))
              + f"; {len(train_set)} triplets")
    nets = None
    if not resume:
        nets = build_nets(config)
        depth_source = None
        if init_from_path:
            depth_source = init_from(nets.depth, nets.pose, init_from_path)
        if init_depth_from_path:
            depth_source = init_from(nets.depth, None, init_depth_from_path)
        if depth_source is not None:
            match_depth_range(nets.depth, depth_source, config, train_set)
        if init_pose_from_path:
            init_from(None, nets.pose, init_pose_from_path)
        if init_depth_encoder_path:
            init_depth_encoder(nets.depth, init_depth_encoder_path)
        if init_pose_encoder_path:
            init_pose_encoder(nets.pose, init_pose_encoder_path)
    return train(config, train_set, run_dir, K_normalised=dataset_K_normalised(train_set), val_set=val_set,
                 resume=resume, override=override, nets=nets, provenance=provenance,
                 run_info={"data": data.to_json(), **({"motion_pairs": flags} if flags else {})})


def match_depth_range(depth_net, source: tuple, config: TrainConfig, train_set, frames: int = 16) -> None:
    """Refit (`refit_depth_range`, on `frames` training images) a DepthNet whose source stated the limits and
    scale `source` = (min_depth, max_depth, metric_scale) when they differ from the run's: the run's scale is
    its odometry's with `--motion odometry`, else the source's (model units carry over)."""
    low, high, scale = source
    run_scale = config.loss.odometry_scale if config.loss.motion == "odometry" else scale
    wanted = (config.loss.min_depth, config.loss.max_depth)
    if all(math.isclose(a * scale, b * run_scale, rel_tol=1e-6) for a, b in zip((low, high), wanted)):
        return
    picks = torch.linspace(0, len(train_set) - 1, min(frames, len(train_set))).long().tolist()
    images = torch.stack([train_set[i]["frames"][0] for i in picks])
    error = refit_depth_range(depth_net, images, (low, high), wanted, scale / run_scale)
    print(f"DepthNet refitted from its file's depth range {low * scale:.4g}–{high * scale:.4g} m to this run's "
          f"{wanted[0] * run_scale:.4g}–{wanted[1] * run_scale:.4g} m (model units {wanted[0]:g}–{wanted[1]:g} at "
          f"{run_scale:g} m): its depths off by {math.expm1(error):.1%} (median) on {len(picks)} training frames; training takes it on", flush=True)
