"""A training run from a config, the data description and a run folder: what `monopcc-train` and the
ablation call. Builds the datasets and the networks, loads initial weights, then `monopcc.training.trainer.train`."""
from __future__ import annotations

from pathlib import Path

from monopcc.data.spec import DataSpec, build_dataset, dataset_K_normalised
from monopcc.training.init_weights import init_depth_encoder, init_from, init_pose_encoder
from monopcc.training.trainer import TrainResult, build_nets, train
from monopcc.training.config import TrainConfig


def run_training(config: TrainConfig, data: DataSpec, run_dir: str | Path, *, init_from_path=None,
                 init_depth_from_path=None, init_pose_from_path=None, init_depth_encoder_path=None,
                 init_pose_encoder_path=None, resume: bool = False, override: bool = False,
                 provenance: dict | None = None) -> TrainResult:
    """Train `config` on `data` in `run_dir`. Initial weights (ignored on resume): both networks from a
    run, model file or official folder, then the DepthNet alone and the PoseNet alone from others, then
    ImageNet encoders ('imagenet' or a file) on top."""
    train_set = build_dataset(data.train, config, augment=data.augment, perturbation=data.perturbation,
                              motion=config.loss.motion if config.loss.motion != "posenet" else None)
    val_set = build_dataset(data.val, config, augment=False, ground_truth=True) if data.val else None
    nets = None
    if not resume:
        nets = build_nets(config)
        if init_from_path:
            init_from(nets.depth, nets.pose, init_from_path)
        if init_depth_from_path:
            init_from(nets.depth, None, init_depth_from_path)
        if init_pose_from_path:
            init_from(None, nets.pose, init_pose_from_path)
        if init_depth_encoder_path:
            init_depth_encoder(nets.depth, init_depth_encoder_path)
        if init_pose_encoder_path:
            init_pose_encoder(nets.pose, init_pose_encoder_path)
    return train(config, train_set, run_dir, K_normalised=dataset_K_normalised(train_set), val_set=val_set,
                 resume=resume, override=override, nets=nets, provenance=provenance,
                 run_info={"data": data.to_json()})
