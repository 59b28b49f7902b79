"""Where and how does a warm-up collapse: does the DepthNet's sigmoid disparity saturate along the run?
Answer: benchmarks/RESULTS.md, "Why the warm-up collapses".

The DepthNet's sigmoid disparity along a training run, checkpoint by checkpoint.

For each checkpoint of a run directory (every `--every` steps) on the validation bags: the sigmoid's 1st,
50th and 99th percentiles and the share of pixels saturated (above 0.98 or below 0.02), the median predicted
depth in model units, the median-scaled Abs Rel with its constant-depth floor and per-frame correlation,
and the PoseNet's median frame-to-frame translation (model units) with its correlation to the ground truth's.
A scale that drifts towards `min_depth` shows as a rising sigmoid, a falling median depth and a growing
saturated share; the near half of the scene is then clamped and the depth flattens.

    .venv/bin/python -m benchmarks.probes.saturation runs/effnet_warmup_fp32 data/varied/val/seq_2000 data/varied/val/seq_2001
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import nets_from_checkpoint  # noqa: E402
from monopcc.evaluation.metrics import collapse_diagnostics, evaluate_depth_image  # noqa: E402
from monopcc.evaluation.scoring import EvalSettings, read_sequence  # noqa: E402
from monopcc.geometry import disp_to_depth  # noqa: E402

SATURATED = 0.02  # a sigmoid within this of 0 or 1


def probe(checkpoint: Path, sequences: list, frames: int) -> dict:
    """The figures of one checkpoint on `sequences` (lists of `SequenceFrame`)."""
    nets, config, step = nets_from_checkpoint(checkpoint)
    low, high = config.loss.min_depth, config.loss.max_depth
    sigmoids, rows, translations = [], [], []
    for sequence in sequences:
        sequence = sequence[:frames]
        images = torch.stack([torch.from_numpy(cv2.resize(f.image, (config.width, config.height))).permute(2, 0, 1)
                              for f in sequence]).float() / 255
        with torch.no_grad():
            sigmoid = nets.depth(images)[0][:, 0].numpy()
            _, translation = nets.pose(torch.cat([images[:-1], images[1:]], 1))
        sigmoids.append(sigmoid.ravel())
        for frame, s in zip(sequence, sigmoid):
            disparity = disp_to_depth(torch.from_numpy(s), low, high)[0].numpy()
            disparity = cv2.resize(disparity, frame.depth.shape[::-1])
            errors, _ = evaluate_depth_image(frame.depth, disparity, 1e-3, np.inf)
            rows.append({**errors, **collapse_diagnostics(frame.depth, disparity, 1e-3, np.inf),
                         "median_depth": float(np.median(1 / disparity))})
        truth = [np.linalg.norm((np.linalg.inv(a.odom_T_cam) @ b.odom_T_cam)[:3, 3]) for a, b in zip(sequence, sequence[1:])]
        translations.append((translation[:, 0, 0].norm(dim=-1).numpy(), np.asarray(truth)))
    s = np.concatenate(sigmoids)
    predicted, truth = (np.concatenate(parts) for parts in zip(*translations))
    return {"step": step, "sigmoid_percentiles": np.percentile(s, [1, 50, 99]).round(4).tolist(),
            "saturated_share": float(np.mean((s > 1 - SATURATED) | (s < SATURATED))),
            "median_depth": float(np.median([r["median_depth"] for r in rows])),
            "abs_rel": float(np.mean([r["abs_rel"] for r in rows])),
            "floor_abs_rel": float(np.mean([r["floor_abs_rel"] for r in rows])),
            "correlation": float(np.mean([r["correlation"] for r in rows])),
            "translation": float(np.median(predicted)), "translation_correlation": float(np.corrcoef(predicted, truth)[0, 1])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("bags", nargs="+", help="validation bags with ground-truth depth and odometry")
    parser.add_argument("--every", type=int, default=50, help="probe the checkpoints of every N steps (default 50)")
    parser.add_argument("--frames", type=int, default=30, help="consecutive frames per bag (default 30)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    sequences = [read_sequence(bag, EvalSettings()) for bag in args.bags]
    checkpoints = sorted(p for p in (args.run_dir / "checkpoints").glob("step_*.pt")
                         if int(p.stem.split("_")[1]) % args.every == 0)
    if not checkpoints:
        raise SystemExit(f"saturation: no checkpoints of every {args.every} steps in {args.run_dir / 'checkpoints'}")
    print(f"{args.run_dir}: {len(checkpoints)} checkpoints, {', '.join(str(b) for b in args.bags)}, {args.frames} frames each")
    print(f"{'step':>5s} {'sigmoid p1/p50/p99':>22s} {'saturated':>9s} {'median depth':>12s} {'Abs Rel':>8s} "
          f"{'floor':>6s} {'corr':>6s} {'translation':>11s} {'t corr':>6s}")
    for checkpoint in checkpoints:
        r = probe(checkpoint, sequences, args.frames)
        p1, p50, p99 = r["sigmoid_percentiles"]
        print(f"{r['step']:5d} {p1:6.3f}/{p50:6.3f}/{p99:6.3f}  {r['saturated_share']:9.1%} {r['median_depth']:12.4f} "
              f"{r['abs_rel']:8.4f} {r['floor_abs_rel']:6.4f} {r['correlation']:6.3f} {r['translation']:11.5f} "
              f"{r['translation_correlation']:6.3f}", flush=True)
        print(json.dumps(r), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
