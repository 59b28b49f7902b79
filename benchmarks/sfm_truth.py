"""Structure from motion as truth: how far `monopcc-sfm` agrees with recordings whose truth is known.

    python -m benchmarks.sfm_truth out/sfm_scenes/test/seq_3000 out/sfm_scenes/test/seq_3001 [--max-frames 60]

Per bag (synthetic held-out scenes: exact depth and poses), `monopcc.data.sfm.run_sfm` with the bag's
intrinsics and its field-of-view mask found as monopcc-sfm finds it, then `monopcc.evaluation.scoring.
sfm_agreement`: frames registered, median relative rotation error against the true rotation per frame,
translation direction error, and the sparse depth's Abs Rel against the dense truth after one scale per
sequence, with the points per frame and the time. Targets: ≥ 95 % registered, rotation error ≤ 0.1°, depth
Abs Rel ≤ 0.02.
"""
from __future__ import annotations

import argparse
import json
import time

from benchmarks.common import machine
from monopcc.data.fov import detect_mask
from monopcc.data.sfm import SfmSettings, run_sfm
from monopcc.evaluation.scoring import EvalSettings, read_sequence, sfm_agreement
from monopcc.messages import K_pixels


def measure(bag: str, max_frames: int | None, settings: SfmSettings) -> dict:
    frames = read_sequence(bag, EvalSettings(max_frames=max_frames))
    height, width = frames[0].image.shape[:2]
    images = [f.image for f in frames]
    mask = detect_mask(images)
    start = time.perf_counter()
    model = run_sfm(images, K_pixels(frames[0].K_normalised, height, width), None if mask.all() else mask, settings)
    seconds = time.perf_counter() - start
    return {"bag": bag, **sfm_agreement(model, [f.odom_T_cam for f in frames], [f.depth for f in frames]),
            "fov": float(mask.mean()), "seconds": seconds, "size": f"{width}x{height}"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="+")
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args(argv)
    print(machine())
    print("| bag | size | field of view | frames | registered | rotation error ° (true per frame) | direction error ° "
          "| depth Abs Rel (one scale) | points/frame | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for bag in args.bags:
        row = measure(bag, args.max_frames, SfmSettings())
        rows.append(row)
        print(f"| {bag} | {row['size']} | {row['fov']:.0%} | {row['frames']} | {row['registered']:.0%} | "
              f"{row['rotation_error_deg']:.3f} ({row['true_rotation_deg']:.2f}) | {row['direction_error_deg']:.2f} | "
              f"{row['depth_abs_rel']:.4f} | {row['points_per_frame']:.0f} | {row['seconds']:.0f} |", flush=True)
    if args.json:
        with open(args.json, "w") as out:
            json.dump(rows, out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
