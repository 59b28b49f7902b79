"""Does the DepthNet keep improving when the motion is right, and how precise must that motion be?
Answer: benchmarks/RESULTS.md, "Where the rotation goes" and "How precise the recorded motion must be".

The warm-up's own step with the true motion in place of the PoseNet's, against the same step with the
PoseNet, from one model file.

Both arms start from `--init` (a model file) and train its DepthNet with the trainer's warm-up objective
(`monopcc.method.steps.warmup_losses`, the trainer's optimiser groups and rates) on the unaugmented training
bags, the same batches in the same order:
- `networks`: the model's PoseNet trained beside it at `--lr-pose` (the ordinary warm-up);
- `true`: the ground-truth T_target→source of every triplet in place of the PoseNet's, its translation divided
  by the model's `metric_scale` (metres per depth unit): the trainer's `--motion odometry` warm-up;
- `noisy`: as `true`, each recorded motion first composed with a random rigid error, drawn afresh for every
  triplet and source: a translation of `--noise-mm` and a rotation vector of `--noise-deg` standard deviation
  per axis. This is how precise a robot's frame-to-frame kinematics must be for the `true` arm's gain.
Every `--every` steps each arm's DepthNet is scored on the validation bags (median-scaled Abs Rel,
`monopcc.evaluation.scoring.evaluate_depth`). If the `true` arm keeps improving where `networks` collapses,
the motion is what limits the depth.

    .venv/bin/python -m benchmarks.probes.depth_fit --data data/varied/data.yaml \\
        --init models/monopcc_efficientnet_synthetic.pt --motion true networks --steps 150
    .venv/bin/python -m benchmarks.probes.depth_fit --data data/varied/data.yaml \\
        --init models/monopcc_efficientnet_synthetic.pt --motion noisy --noise-mm 0.3 --noise-deg 0.3
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import torch
from torch.utils.data import DataLoader

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import numbered_batches, true_motion_dataset  # noqa: E402
from monopcc.data.dataset import collate_triplets  # noqa: E402
from monopcc.data.spec import DataSpec, build_dataset  # noqa: E402
from monopcc.evaluation.scoring import evaluate_depth  # noqa: E402
from monopcc.geometry import transformation_from_parameters  # noqa: E402
from monopcc.inference.model_file import read_model_file  # noqa: E402
from monopcc.method.steps import warmup_losses  # noqa: E402
from monopcc.training.init_weights import init_from  # noqa: E402
from monopcc.training.trainer import build_nets, build_optimizer
from monopcc.training.config import TrainConfig


def perturbed_motion(T: torch.Tensor, translation_std: float, rotation_std: float,
                     generator: torch.Generator) -> torch.Tensor:
    """T (B,S,4,4) target→source motions (metres), each composed with T_error = [R(ω) | τ], ω ~ N(0,
    rotation_std²) rad and τ ~ N(0, translation_std²) m per axis, drawn independently per motion."""
    count = T.shape[0] * T.shape[1]
    axisangle = torch.randn(count, 1, 3, generator=generator, dtype=T.dtype) * rotation_std
    translation = torch.randn(count, 1, 3, generator=generator, dtype=T.dtype) * translation_std
    error = transformation_from_parameters(axisangle, translation).reshape(T.shape)
    return T @ error


def fit(args, config: TrainConfig, motion: str, metres_per_unit: float, val_set) -> list:
    """Validation rows every `args.every` steps of one arm."""
    torch.manual_seed(args.seed)
    nets = build_nets(config)
    init_from(nets.depth, nets.pose, args.init)
    nets.train()
    optimizer = build_optimizer(nets, config)
    loss = config.loss if motion == "networks" else \
        dataclasses.replace(config.loss, motion="odometry", odometry_scale=metres_per_unit)
    loader = DataLoader(true_motion_dataset(args.data, config), batch_size=config.batch_size,
                        shuffle=True, drop_last=True, collate_fn=collate_triplets,
                        generator=torch.Generator().manual_seed(args.seed))
    noise = torch.Generator().manual_seed(args.seed + 1)
    rows = []
    for step, batch in numbered_batches(loader, args.steps):
        if motion == "noisy":
            batch["T_target_to_sources"] = perturbed_motion(batch["T_target_to_sources"], args.noise_mm * 1e-3,
                                                            math.radians(args.noise_deg), noise)
        losses = warmup_losses(nets.depth, nets.pose, batch, loss)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()
        if step % args.every == 0:
            nets.eval()
            summary = evaluate_depth(nets.depth, val_set, config.loss.min_depth, config.loss.max_depth,
                                     config.gt_min_depth, config.gt_max_depth, max_frames=args.validate_frames)
            nets.train()
            rows.append({"motion": motion, "step": step, "loss": float(losses["loss"].detach()),
                         "val_abs_rel": summary["abs_rel"], "val_correlation": summary["correlation"]})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a data description with train and val bags")
    parser.add_argument("--init", type=Path, required=True, help="the model file both arms start from")
    parser.add_argument("--motion", nargs="+", choices=("true", "noisy", "networks"), default=["true", "networks"])
    parser.add_argument("--noise-mm", type=float, default=0.1,
                        help="noisy arm: standard deviation of the translation error per axis, mm")
    parser.add_argument("--noise-deg", type=float, default=0.1,
                        help="noisy arm: standard deviation of the rotation error per axis, degrees")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--every", type=int, default=25)
    parser.add_argument("--validate-frames", type=int, default=48)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr-depth-encoder", type=float, default=1e-4)
    parser.add_argument("--lr-rest", type=float, default=5e-5)
    parser.add_argument("--lr-pose", type=float, default=1e-3)
    parser.add_argument("--automask", action=argparse.BooleanOptionalAction, default=False)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = read_model_file(args.init)
    config = TrainConfig(height=model["input_height"], width=model["input_width"], batch_size=args.batch_size,
                         depth_net=model["depth_net"], depth_net_kwargs=model["depth_net_kwargs"],
                         pose_net_kwargs=model["pose_net_kwargs"], lr_depth_encoder=args.lr_depth_encoder,
                         lr_rest=args.lr_rest, lr_pose=args.lr_pose)
    config = dataclasses.replace(config, loss=dataclasses.replace(config.loss, automask=args.automask))
    val_set = build_dataset(DataSpec.from_yaml(args.data).val, config, augment=False, ground_truth=True)
    print(f"{args.init}: DepthNet {model['depth_net']} at {config.height}x{config.width}, batch {args.batch_size}, "
          f"rates {args.lr_depth_encoder:g} / {args.lr_rest:g} (PoseNet {args.lr_pose:g}), auto-mask {args.automask}; "
          f"validation Abs Rel on {args.validate_frames} frames"
          + (f"; noisy motion: {args.noise_mm:g} mm, {args.noise_deg:g}° per axis" if "noisy" in args.motion else ""))
    print(f"{'motion':>9s} {'step':>5s} {'loss':>7s} {'val Abs Rel':>12s} {'correlation':>12s}")
    for motion in args.motion:
        for row in fit(args, config, motion, model["metric_scale"], val_set):
            print(f"{motion:>9s} {row['step']:5d} {row['loss']:7.4f} {row['val_abs_rel']:12.4f} "
                  f"{row['val_correlation']:12.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
