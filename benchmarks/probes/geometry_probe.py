"""Which part of the geometry (depth, rotation, translation) has a warm-up not learnt?
Answer: benchmarks/RESULTS.md, "What the warm-up has not learnt: rotation".

The warm-up's photometric term with the networks' depth and motion swapped, part by part, for the ground
truth's.

On fixed training triplets (no augmentation) with ground-truth depth and odometry, the finest scale's
forward photometric term (auto-masked when the run's settings say so) of
- the truth (true depth and motion) and a constant depth at the true motion, once;
- per checkpoint: the networks' depth and motion; their depth (median-scaled to metres) with the true
  motion; their motion with the true rotation in place of theirs; with the true translation (scaled to
  their depth) in place of theirs;
and the PoseNet's rotation and translation against the truth: mean rotation angle, per-axis correlation of
the rotation vectors, cosine between translation directions. A term far above the truth's that falls to
near it when one part is swapped for the truth names the part the networks have not learned.

    .venv/bin/python -m benchmarks.probes.geometry_probe runs/effnet_warmup_fp32 150 300 --data data/varied/data.yaml
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import nets_from_checkpoint, rotation_agreement, true_depth, true_motion_triplets  # noqa: E402
from monopcc.method.steps import forward_photometric, full_resolution_depths, views_from_batch  # noqa: E402
from monopcc.networks.pose import poses_target_to_sources  # noqa: E402
from monopcc.training.config import TrainConfig


def with_parts(T: torch.Tensor, rotation_from: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(B,4,4) with the rotation of `rotation_from` (B,4,4) and `translation` (B,3)."""
    out = T.clone()
    out[:, :3, :3] = rotation_from[:, :3, :3]
    out[:, :3, 3] = translation
    return out


def probe(batches: list, nets, config: TrainConfig) -> dict:
    """The photometric terms of one checkpoint's nets and its PoseNet's agreement with the truth."""
    terms: dict = {}
    true_T, net_T, cosines = [], [], []

    def add(name, views, depth, T):
        loss, _ = forward_photometric(views, [depth], T, config.loss)
        terms.setdefault(name, []).append(float(loss))

    with torch.no_grad():
        for batch in batches:
            views = views_from_batch(batch, config.loss)
            truth = true_depth(batch)
            depth = full_resolution_depths(nets.depth(views.target)[:1], *views.target.shape[-2:], config.loss)[0]
            T_net = poses_target_to_sources(nets.pose, views.target, views.sources, config.loss.frame_offsets)
            ratio = truth.flatten(1).median(1).values / depth.flatten(1).median(1).values  # metres per unit, (B,)
            add("truth", views, truth, batch["T"])
            add("constant depth, true motion", views, truth.flatten(1).median(1).values[:, None, None, None]
                * torch.ones_like(truth), batch["T"])
            add("networks", views, depth, T_net)
            add("their depth, true motion", views, depth * ratio[:, None, None, None], batch["T"])
            add("their translation, true rotation", views, depth,
                [with_parts(n, t, n[:, :3, 3]) for n, t in zip(T_net, batch["T"])])
            add("their rotation, true translation", views, depth,
                [with_parts(n, n, t[:, :3, 3] / ratio[:, None]) for n, t in zip(T_net, batch["T"])])
            true_T += batch["T"]
            net_T += T_net
            for t, n in zip(batch["T"], T_net):
                cosines.append(torch.nn.functional.cosine_similarity(t[:, :3, 3], n[:, :3, 3], dim=1).numpy())
    return {"terms": {k: float(np.mean(v)) for k, v in terms.items()}, **rotation_agreement(true_T, net_T),
            "translation_cosine": float(np.mean(np.concatenate(cosines)))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("steps", type=int, nargs="+", help="checkpoint steps to probe")
    parser.add_argument("--data", type=Path, required=True, help="the run's data description (its train bags are read)")
    parser.add_argument("--triplets", type=int, default=48)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    batches, rows = None, []
    for step in args.steps:
        path = args.run_dir / "checkpoints" / f"step_{step:08d}.pt"
        nets, config, _ = nets_from_checkpoint(path)
        batches = batches or true_motion_triplets(args.data, config, args.triplets)
        rows.append((step, probe(batches, nets, config)))
    print(f"{args.run_dir}: {args.triplets} training triplets at {config.height}x{config.width}, auto-mask "
          f"{config.loss.automask}; finest-scale photometric term")
    names = list(rows[0][1]["terms"])
    print(f"{'':34s}" + "".join(f"{'step ' + str(s):>12s}" for s, _ in rows))
    for name in names:
        print(f"{name:34s}" + "".join(f"{r['terms'][name]:12.5f}" for _, r in rows))
    print(f"{'rotation, predicted / true (deg)':34s}" + "".join(f"{r['rotation_deg']:6.3f}/{r['true_rotation_deg']:.3f}"
                                                              for _, r in rows))
    print(f"{'rotation vector correlation x,y,z':34s}" + "".join(
        "  " + ",".join(f"{c:.2f}" for c in r["axis_correlation"]) for _, r in rows))
    print(f"{'translation direction cosine':34s}" + "".join(f"{r['translation_cosine']:12.3f}" for _, r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
