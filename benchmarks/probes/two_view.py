"""How exact is the two-view motion of optical flow, against the recorded camera motion of bags that have one?
Answer: benchmarks/RESULTS.md, "The two-view motion itself".

For each bag, every `--every`-th pair of neighbouring frames: the rotation error (degrees, the angle of
R_true·R⁻¹) and the translation direction error (degrees) of `monopcc.data.two_view.estimate_motion` over the
usable pairs, the true rotation for scale, the share of pairs flagged (by flag), the time per pair, and, with
`--every 1`, RE (rad) as `monopcc-evaluate` computes it for a PoseNet, over the 5-frame snippets whose pairs
are all usable (`monopcc.evaluation.metrics.evaluate_pose_snippets`; RE sees rotations only). The
frames are read at the bag's own size unless `--size` is given; `--perturbation` applies MonoPCC's brightness
perturbations first, as `monopcc-train --perturbation` would.

    .venv/bin/python -m benchmarks.probes.two_view data/varied/val/seq_2000 data/varied/val/seq_2001 --every 2
    .venv/bin/python -m benchmarks.probes.two_view data/varied/val/seq_2000 --size 160 128 --perturbation global+local
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import machine  # noqa: E402
from monopcc.data.bag import ODOM_GT_TOPIC, BagReader, image_from_msg  # noqa: E402
from monopcc.data.dataset import BagTripletDataset  # noqa: E402
from monopcc.data.synthetic import PERTURBATIONS, perturb_brightness  # noqa: E402
from monopcc.data.two_view import estimate_motion  # noqa: E402
from monopcc.evaluation.metrics import TRACK_LENGTH, compute_re, evaluate_pose_snippets  # noqa: E402


def native_size(bag: Path, topic: str) -> tuple[int, int]:
    """(width, height) of the bag's first image on `topic`."""
    with BagReader(bag) as reader:
        _, _, msg = next(reader.messages([topic]))
    image = image_from_msg(msg)
    return image.shape[1], image.shape[0]


def score_bag(bag: Path, every: int, size, perturbation: str, pose_topic: str) -> dict:
    """The estimator's errors on one bag's neighbouring pairs."""
    probe = BagTripletDataset(bag, (1,), 32, 32, pose_topic=pose_topic)
    width, height = size or native_size(bag, probe.bags[0].image_topic)
    pairs = BagTripletDataset(bag, (1,), height, width, pose_topic=pose_topic, require_poses=True)
    rng = np.random.default_rng(0)
    rotation, direction, true_rotation, seconds, flags = [], [], [], [], {}
    true_local, estimated_local, usable = [], [], []
    for index in range(0, len(pairs), every):
        item = pairs[index]
        frames = (item["frames"].numpy().transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)
        if perturbation != "none":
            frames = [perturb_brightness(frame, perturbation, rng) for frame in frames]
        T_true = item["T_target_to_sources"][0].numpy().astype(np.float64)
        start = time.perf_counter()
        motion = estimate_motion(frames[0], frames[1], item["K"].numpy()[:3, :3].astype(np.float64))
        seconds.append(time.perf_counter() - start)
        flags[motion.flag or "usable"] = flags.get(motion.flag or "usable", 0) + 1
        true_local.append(np.linalg.inv(T_true))  # T_{t+1→t}: the pose of the next frame in this one's camera
        estimated_local.append(np.linalg.inv(motion.T_target_to_source))
        usable.append(motion.usable)
        true_rotation.append(np.degrees(compute_re(T_true[None, :3, :3], np.eye(3)[None])))
        if motion.usable:
            rotation.append(np.degrees(compute_re(T_true[None, :3, :3], motion.T_target_to_source[None, :3, :3])))
            heading = T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])
            direction.append(np.degrees(np.arccos(np.clip(heading @ motion.T_target_to_source[:3, 3], -1, 1))))
    re = None
    if every == 1 and len(usable) > 1:
        _, res = evaluate_pose_snippets(np.stack(true_local), np.stack(estimated_local))
        whole = [i for i in range(len(res)) if all(usable[i:i + TRACK_LENGTH - 1])]
        re = float(np.mean(res[whole])) if whole else None
    return {"bag": str(bag), "size": [width, height], "pairs": sum(flags.values()), "flags": flags, "re": re,
            "true_rotation_deg_median": float(np.median(true_rotation)),
            "rotation_error_deg_median": float(np.median(rotation)) if rotation else None,
            "rotation_error_deg_p90": float(np.percentile(rotation, 90)) if rotation else None,
            "direction_error_deg_median": float(np.median(direction)) if direction else None,
            "direction_error_deg_p90": float(np.percentile(direction, 90)) if direction else None,
            "ms_per_pair_median": 1000 * float(np.median(seconds))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 2)[2],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bags", nargs="+", type=Path, help="bags with a pose topic")
    parser.add_argument("--every", type=int, default=1, help="score every N-th pair")
    parser.add_argument("--size", type=int, nargs=2, metavar=("WIDTH", "HEIGHT"), help="default: each bag's own")
    parser.add_argument("--perturbation", choices=PERTURBATIONS, default="none")
    parser.add_argument("--pose-topic", default=ODOM_GT_TOPIC)
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    print(f"machine: {machine()}")
    rows = [score_bag(bag, args.every, args.size, args.perturbation, args.pose_topic) for bag in args.bags]
    print("| bag | size | pairs | usable | true rotation ° | rotation error ° median (p90) | "
          "direction error ° median (p90) | RE (rad) | ms/pair |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        def pair(name):
            median, p90 = row[f"{name}_deg_median"], row[f"{name}_deg_p90"]
            return "n/a" if median is None else f"{median:.3f} ({p90:.3f})"
        print(f"| {Path(row['bag']).name} | {row['size'][0]}×{row['size'][1]} | {row['pairs']} | "
              f"{row['flags'].get('usable', 0)} | {row['true_rotation_deg_median']:.2f} | {pair('rotation_error')} | "
              f"{pair('direction_error')} | {'n/a' if row['re'] is None else format(row['re'], '.4f')} | "
              f"{row['ms_per_pair_median']:.1f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
