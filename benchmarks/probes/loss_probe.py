"""How much depth do the forward and cycle objectives see at the exact geometry, and what does brightness cost?
Answer: benchmarks/RESULTS.md, "What the two objectives see at the exact geometry".

On synthetic triplets (I_s−, I_t, I_s+) with ground-truth depth and poses, evaluate
- **forward**: Monodepth2's min over sources of L_pht(I_t, I_s→t) (no auto-mask), and
- **cycle**: min over sources of L_pht(I_t, I_t⇄s) with STM, the first warp from exact (D_s, T_s→t),
with the warp into the target view built from exact geometry and from wrong geometry (constant depth at
the median, depth ×0.5 translation, identity pose). Two figures per objective and perturbation:
- *at truth*: the loss at the exact geometry; what a brightness perturbation adds there is error the
  networks cannot remove by getting the geometry right;
- *depth signal*: loss(constant depth) / loss(truth), how strongly the objective prefers the true depth
  over a flat one. Near 1 there is little for a depth network to learn from.

Renders each (speed, noise) pair once per perturbation with the same per-frame noise and perturbation
draws, so the rows differ only in what the flags say.

    .venv/bin/python -m benchmarks.probes.loss_probe                           # the ablation's settings
    .venv/bin/python -m benchmarks.probes.loss_probe --speed 0.04 --noise-std 0.008
    .venv/bin/python -m benchmarks.probes.loss_probe --family sinus --family-seeds 1000 1001 1002 --perturbations none

With `--family`, the scenes are that family's `random_config` of each of `--family-seeds` (the training sets'
seeds; their own speed, noise, camera and wet tissue) instead of the `--speed` × `--noise-std` grid.
"""
import argparse

import numpy as np
import torch

from monopcc.data.synthetic import (PERTURBATIONS, SCENE_FAMILIES, SyntheticConfig, make_scene, random_config,
                                    render_frame)
from monopcc.geometry import reproject, scale_intrinsics
from monopcc.method.cycle import warp_target_to_source
from monopcc.method.losses import photometric_error


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(array), dtype=torch.float32)


def triplets(config: SyntheticConfig, targets: list) -> list:
    """Per target index t: {"images", "depths"} for t−1, t, t+1 and the exact relative poses."""
    scene = make_scene(config)
    K = scale_intrinsics(torch.tensor(config.K_normalised), config.height, config.width)
    out = []
    for t in targets:
        frames = {i: render_frame(scene, i) for i in (t - 1, t, t + 1)}
        out.append({
            "t": t, "K": K, "inv_K": torch.linalg.inv(K),
            "image": {i: _tensor(f.image).permute(2, 0, 1)[None] / 255 for i, f in frames.items()},
            "depth": {i: _tensor(np.nan_to_num(f.depth, nan=config.max_depth))[None, None] for i, f in frames.items()},
            # pose[a, b] = T_a→b: points of frame a's camera into frame b's
            "pose": {(a, b): _tensor(np.linalg.inv(frames[b].odom_T_cam) @ frames[a].odom_T_cam)[None]
                     for a in frames for b in frames if a != b},
        })
    return out


def _constant(depth):
    return torch.full_like(depth, float(depth.median()))


def _half_translation(T):
    T = T.clone()
    T[:, :3, 3] *= 0.5
    return T


GEOMETRIES = {  # (target depth, T_t→s) -> the geometry the warp into the target view uses
    "truth": lambda depth, T: (depth, T),
    "constant depth": lambda depth, T: (_constant(depth), T),
    "translation x0.5": lambda depth, T: (depth, _half_translation(T)),
    "identity pose": lambda depth, T: (depth, torch.eye(4)[None]),
}


def probe(sample: dict, objective: str, geometry: str) -> float:
    t, errors = sample["t"], []
    K, inv_K = sample["K"], sample["inv_K"]
    for s in (t - 1, t + 1):
        depth, T = GEOMETRIES[geometry](sample["depth"][t], sample["pose"][(t, s)])
        if objective == "forward":
            warped = reproject(sample["image"][s], depth, T, K, inv_K)
        else:
            transplanted = warp_target_to_source(sample["image"][t], sample["image"][s], sample["depth"][s],
                                                 sample["pose"][(s, t)], K, inv_K, stm=True)[1]
            warped = reproject(transplanted, depth, T, K, inv_K)
        errors.append(photometric_error(warped, sample["image"][t]))
    return float(torch.minimum(*errors).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--speed", type=float, nargs="+", default=[0.12], help="camera speed(s), m/s")
    parser.add_argument("--noise-std", type=float, nargs="+", default=[0.002], help="sensor noise level(s)")
    parser.add_argument("--scene-seed", type=int, default=11)
    parser.add_argument("--targets", type=int, nargs="+", default=[20, 60, 100, 140])
    parser.add_argument("--perturbations", nargs="+", default=list(PERTURBATIONS), choices=PERTURBATIONS)
    parser.add_argument("--family", choices=SCENE_FAMILIES, help="scenes of this family instead of the speed grid")
    parser.add_argument("--family-seeds", type=int, nargs="+", default=[1000, 1001, 1002])
    args = parser.parse_args()
    torch.set_num_threads(1)
    frames = max(args.targets) + 2
    if args.family:
        scenes = [(f"{args.family} {seed}", lambda perturbation, seed=seed: random_config(
            seed, frames, perturbation, family=args.family)) for seed in args.family_seeds]
    else:
        scenes = [(f"{speed} m/s, noise {noise}", lambda perturbation, speed=speed, noise=noise: SyntheticConfig(
            width=args.width, height=args.height, frames=frames, seed=args.scene_seed, perturbation=perturbation,
            speed=speed, noise_std=noise)) for speed in args.speed for noise in args.noise_std]
    print("| scene | perturbation | objective | " + " | ".join(GEOMETRIES) + " | depth signal |")
    print("|---|---|---|" + "---|" * (len(GEOMETRIES) + 1))
    with torch.no_grad():
        for name, config_of in scenes:
            for perturbation in args.perturbations:
                samples = triplets(config_of(perturbation), args.targets)
                for objective in ("forward", "cycle"):
                    losses = {g: np.mean([probe(s, objective, g) for s in samples]) for g in GEOMETRIES}
                    cells = " | ".join(f"{losses[g]:.4f}" for g in GEOMETRIES)
                    print(f"| {name} | {perturbation} | {objective} | {cells} | "
                          f"{losses['constant depth'] / losses['truth']:.2f} |", flush=True)
    where = f"{args.family} scenes {args.family_seeds}" if args.family else f"scene {args.scene_seed}, {args.height}x{args.width}"
    print(f"mean over target frames {args.targets} of {where}")


if __name__ == "__main__":
    main()
