"""Is the rotation in the warm-up's photometric term, and where does a checkpoint's PoseNet put it?
Answer: benchmarks/RESULTS.md, "Where the rotation goes".

On fixed training triplets (no augmentation) with ground-truth depth and odometry, the finest scale's
forward photometric term without the auto-mask:
1. **the term's sensitivity to the motion**: the true depth with the true rotation and translation each
   scaled (×0, ×0.5, ×1, ×1.5, ×−1 for rotation; ×0, ×0.5, ×2 for translation);
2. **the gradient**: every triplet's two rotation vectors optimised alone with Adam (true depth and
   translation, started at 1e-4·N(0,1)), and their per-axis correlation with the truth along the way;
3. per checkpoint given: the correlation of the true rotation vector (rows x, y, z) with the PoseNet's
   rotation vector and with its translation (columns x, y, z), and the mean sizes. A true pitch (x) that
   correlates with a predicted vertical translation (y) says the translation has taken the rotation's part.

    .venv/bin/python -m benchmarks.probes.rotation_probe --data data/varied/data.yaml \\
        --checkpoints runs/no_automask/checkpoints/step_00000150.pt
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import nets_from_checkpoint, rotation_vectors, true_depth, true_motion_triplets  # noqa: E402
from monopcc.geometry import transformation_from_parameters  # noqa: E402
from monopcc.method.steps import forward_photometric, views_from_batch  # noqa: E402
from monopcc.networks.pose import poses_target_to_sources  # noqa: E402
from monopcc.training.config import TrainConfig


def scaled_motion(T: torch.Tensor, rotation: float, translation: float) -> torch.Tensor:
    """(B,4,4) with the rotation angle × `rotation` (same axis) and the translation × `translation`."""
    out = T.clone()
    out[:, :3, :3] = torch.as_tensor(Rotation.from_rotvec(rotation_vectors(T) * rotation).as_matrix(), dtype=T.dtype)
    out[:, :3, 3] = T[:, :3, 3] * translation
    return out


def sensitivity(batches: list, config: TrainConfig, scales: list) -> dict:
    """{(rotation ×, translation ×): mean photometric term} at the true depth."""
    out = {}
    with torch.no_grad():
        for r, t in scales:
            terms = [forward_photometric(views_from_batch(b, config.loss), [true_depth(b)],
                                         [scaled_motion(T, r, t) for T in b["T"]], config.loss)[0]
                     for b in batches]
            out[r, t] = float(torch.stack(terms).mean())
    return out


def optimise_rotations(batch: dict, config: TrainConfig, iterations: int, lr: float, every: int) -> list:
    """[(iteration, term, per-axis correlation)] of free rotation vectors fitted to one batch."""
    torch.manual_seed(0)
    views, depth = views_from_batch(batch, config.loss), true_depth(batch)
    rotations = [(1e-4 * torch.randn(T.shape[0], 1, 3)).requires_grad_() for T in batch["T"]]
    optimizer = torch.optim.Adam(rotations, lr=lr)
    truth = np.concatenate([rotation_vectors(T) for T in batch["T"]])
    rows = []
    for iteration in range(1, iterations + 1):
        motion = [transformation_from_parameters(r, T[:, :3, 3].reshape(-1, 1, 3))
                  for r, T in zip(rotations, batch["T"])]
        term, _ = forward_photometric(views, [depth], motion, config.loss)
        optimizer.zero_grad()
        term.backward()
        optimizer.step()
        if iteration % every == 0:
            fitted = np.concatenate([r.detach()[:, 0].numpy() for r in rotations])
            correlation = [float(np.corrcoef(truth[:, i], fitted[:, i])[0, 1]) for i in range(3)]
            rows.append((iteration, term.item(), correlation))
    return rows


def where_rotation_goes(batches: list, path: Path) -> dict:
    """The checkpoint's PoseNet on `batches`: correlations of the true rotation with its rotation and
    translation (3×3 each, rows the true axes) and the mean rotation sizes (degrees)."""
    nets, config, _ = nets_from_checkpoint(path)
    true_rotation, rotation, translation = [], [], []
    with torch.no_grad():
        for batch in batches:
            views = views_from_batch(batch, config.loss)
            for T_true, T in zip(batch["T"], poses_target_to_sources(nets.pose, views.target, views.sources,
                                                                     config.loss.frame_offsets)):
                true_rotation.append(rotation_vectors(T_true))
                rotation.append(rotation_vectors(T))
                translation.append(T[:, :3, 3].numpy())
    true_rotation, rotation, translation = (np.concatenate(x) for x in (true_rotation, rotation, translation))
    return {"rotation": np.corrcoef(true_rotation.T, rotation.T)[:3, 3:],
            "translation": np.corrcoef(true_rotation.T, translation.T)[:3, 3:],
            "rotation_deg": float(np.degrees(np.linalg.norm(rotation, axis=1)).mean()),
            "true_rotation_deg": float(np.degrees(np.linalg.norm(true_rotation, axis=1)).mean())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a data description; its train bags are read")
    parser.add_argument("--checkpoints", type=Path, nargs="*", default=[], help="training checkpoints to probe")
    parser.add_argument("--triplets", type=int, default=48)
    parser.add_argument("--fit-triplets", type=int, default=16, help="triplets whose rotations are optimised")
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = TrainConfig(height=args.height, width=args.width)
    config = dataclasses.replace(config, loss=dataclasses.replace(config.loss, automask=False))
    batches = true_motion_triplets(args.data, config, args.triplets)
    print(f"{args.triplets} training triplets at {args.height}x{args.width}, no auto-mask; finest-scale "
          "photometric term at the true depth")
    scales = [(1, 1), (0, 1), (0.5, 1), (1.5, 1), (-1, 1), (1, 0), (1, 0.5), (1, 2), (0, 0)]
    for (r, t), term in sensitivity(batches, config, scales).items():
        print(f"  rotation ×{r:<4g} translation ×{t:<4g} {term:.5f}")
    print(f"{args.fit_triplets} triplets' rotation vectors optimised alone (Adam {args.lr:g}, true depth and "
          "translation): term, correlation with the truth x, y, z")
    fit_batch = true_motion_triplets(args.data, config, args.fit_triplets, batch_size=args.fit_triplets)[0]
    for iteration, term, correlation in optimise_rotations(fit_batch, config, args.iterations, args.lr,
                                                           max(1, args.iterations // 4)):
        print(f"  iteration {iteration:4d} {term:.5f}  {', '.join(f'{c:.3f}' for c in correlation)}")
    np.set_printoptions(precision=2, suppress=True)
    for path in args.checkpoints:
        found = where_rotation_goes(batches, path)
        print(f"{path}: rotation {found['rotation_deg']:.3f}° per frame (true {found['true_rotation_deg']:.3f}°)")
        print(f"  true rotation x, y, z (rows) against its rotation (columns)\n{found['rotation']}")
        print(f"  true rotation x, y, z (rows) against its translation (columns)\n{found['translation']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
