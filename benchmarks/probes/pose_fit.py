"""Does a PoseNet learn the rotation when the depth is not in question, and how fast?
Answer: benchmarks/RESULTS.md, "What the warm-up has not learnt: rotation" and "Where the rotation goes".

A fresh PoseNet trained alone on the warm-up's photometric term with the true depth in place of a DepthNet's.

Batches of training triplets (no augmentation unless `--augment`, shuffled with `--seed`) with ground-truth
depth; the depth is divided by its median over the batch (the units a DepthNet starts near), the PoseNet is
trained with AdamW at `--lr`, and every `--every` steps its rotation is compared with the truth on fixed
triplets: the mean predicted and true rotation angle and the per-axis correlation of the rotation vectors. A
rotation that stays near zero with the depth exact is the PoseNet's own difficulty, not the DepthNet's.
`--depth constant` gives it a flat depth instead (1 everywhere, the same units), the depth a collapsed
DepthNet offers.

    .venv/bin/python -m benchmarks.probes.pose_fit --data data/varied/data.yaml --lr 5e-5 5e-4 --steps 200
    .venv/bin/python -m benchmarks.probes.pose_fit --data data/varied/data.yaml --lr 1e-3 --steps 200 --no-automask \
        --depth true constant
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import numbered_batches, rotation_agreement, true_depth, true_motion_triplets  # noqa: E402
from monopcc.data.dataset import collate_triplets  # noqa: E402
from monopcc.data.spec import DataSpec, build_dataset  # noqa: E402
from monopcc.method.steps import forward_photometric, views_from_batch  # noqa: E402
from monopcc.networks.pose import PoseNet, poses_target_to_sources  # noqa: E402
from monopcc.training.config import TrainConfig


def pose_agreement(pose_net: PoseNet, batches: list, config: TrainConfig) -> dict:
    """`rotation_agreement` of the PoseNet's motion on `true_motion_triplets` batches."""
    true, predicted = [], []
    with torch.no_grad():
        for batch in batches:
            views = views_from_batch(batch, config.loss)
            true += batch["T"]
            predicted += poses_target_to_sources(pose_net, views.target, views.sources, config.loss.frame_offsets)
    return rotation_agreement(true, predicted)


def fit(data: Path, config: TrainConfig, lr: float, steps: int, every: int, seed: int, probe: list,
        depth_kind: str = "true", augment: bool = False) -> list:
    """Train a fresh PoseNet (`config.pose_net_kwargs`) for `steps` on the true depth ("true") or a flat one
    ("constant"); its rotation agreement every `every`."""
    torch.manual_seed(seed)
    dataset = build_dataset(DataSpec.from_yaml(data).train, config, augment=augment, ground_truth=True)
    loader = DataLoader(dataset, batch_size=config.batch_size, shuffle=True, collate_fn=collate_triplets,
                        generator=torch.Generator().manual_seed(seed))
    pose_net = PoseNet(**config.pose_net_kwargs)
    optimizer = torch.optim.AdamW(pose_net.parameters(), lr=lr, weight_decay=config.weight_decay)
    rows, start = [], time.perf_counter()
    for step, batch in numbered_batches(loader, steps):
        views = views_from_batch(batch, config.loss)
        depth = true_depth(batch)
        depth = depth / depth.median() if depth_kind == "true" else torch.ones_like(depth)
        T = poses_target_to_sources(pose_net, views.target, views.sources, config.loss.frame_offsets)
        loss, _ = forward_photometric(views, [depth], T, config.loss)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % every == 0:
            rows.append({"step": step, "loss": float(loss.detach()), "seconds": time.perf_counter() - start,
                         **pose_agreement(pose_net, probe, config)})
            print(json.dumps({"depth": depth_kind, "lr": lr, **rows[-1]}), file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a data description; its train bags are read")
    parser.add_argument("--lr", type=float, nargs="+", default=[5e-5, 5e-4])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=25)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--pose-net-kwargs", type=json.loads, default={"width": 16})
    parser.add_argument("--no-automask", dest="automask", action="store_false")
    parser.add_argument("--depth", nargs="+", default=["true"], choices=("true", "constant"),
                        help="the depth the PoseNet is trained with: the truth (median 1) or 1 everywhere")
    parser.add_argument("--augment", action="store_true", help="the trainer's colour jitter and flips")
    parser.add_argument("--triplets", type=int, default=48, help="fixed triplets the rotation is compared on")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = TrainConfig(height=args.height, width=args.width, batch_size=args.batch_size,
                         pose_net_kwargs=args.pose_net_kwargs)
    config = dataclasses.replace(config, loss=dataclasses.replace(config.loss, automask=args.automask))
    probe = true_motion_triplets(args.data, config, args.triplets)
    print(f"PoseNet {args.pose_net_kwargs} alone on a given depth, {args.height}x{args.width}, batch "
          f"{args.batch_size}, auto-mask {args.automask}, augmentation {args.augment}; rotation on "
          f"{args.triplets} fixed triplets")
    print(f"{'depth':>8s} {'lr':>8s} {'step':>5s} {'loss':>7s} {'rotation deg (true)':>20s} "
          f"{'axis correlation x,y,z':>24s}")
    for depth_kind in args.depth:
        for lr in args.lr:
            for row in fit(args.data, config, lr, args.steps, args.every, args.seed, probe, depth_kind,
                           args.augment):
                print(f"{depth_kind:>8s} {lr:8.0e} {row['step']:5d} {row['loss']:7.4f} {row['rotation_deg']:11.3f} "
                      f"({row['true_rotation_deg']:.3f}) {','.join(f'{c:5.2f}' for c in row['axis_correlation']):>24s}",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
