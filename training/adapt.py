"""Adapt a depth model to your endoscope: one command on one recording, no pose topic, no depth.

    monopcc-adapt RECORDING --out MODEL [--model FILE] [--minutes 10] [--motion flow|sfm]

RECORDING is a bag of your endoscope's video (a folder of images or a video: `monopcc-convert folder` first). The
model (default: the bundled one) trains on the recording's first 80 % with the camera motion of optical flow, and
how far its depth is from the points the flow triangulates in the last 20 % decides when to stop: after 4 validations without a better one, at
--max-steps, or when --minutes are up, whichever comes first. MODEL is the best validation's networks, ready for
`depth_node --ros-args -p model:=MODEL`. The run's folder (--run-dir) keeps its log and checkpoints.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import torch

from monopcc.data.bag import BagError
from monopcc.inference.model_file import ModelFileError, bundled_model_path
from monopcc.method.steps import TWO_VIEW_MOTIONS
from monopcc.training.adapt import AdaptSettings, adapt
from monopcc.training.checkpoint import CheckpointError


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="monopcc-adapt", description=__doc__.splitlines()[0],
                                     epilog="\n".join(__doc__.splitlines()[2:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = AdaptSettings()
    parser.add_argument("recording", type=Path, help="a bag of the endoscope's video")
    parser.add_argument("--out", type=Path, required=True, help="the adapted model file to write")
    parser.add_argument("--model", type=Path, help="the model to start from (default: the bundled model)")
    parser.add_argument("--minutes", type=float, default=defaults.time_limit_s / 60,
                        help="wall-clock limit, reading the recording included (default: %(default)g)")
    parser.add_argument("--motion", choices=TWO_VIEW_MOTIONS, default=defaults.motion,
                        help="the warps' camera motion: two-view geometry of optical flow, or structure from "
                             "motion of the recording (pycolmap; slower to start) (default: %(default)s)")
    parser.add_argument("--max-steps", type=int, default=defaults.max_steps,
                        help="at most this many training steps (default: %(default)s)")
    parser.add_argument("--validate-every", type=int, default=defaults.validate_every,
                        help="steps between validations (default: %(default)s)")
    parser.add_argument("--patience", type=int, default=defaults.patience,
                        help="validations without a better score before stopping (default: %(default)s)")
    parser.add_argument("--val-fraction", type=float, default=defaults.val_fraction,
                        help="the recording's last fraction, held out for validation (default: %(default)s)")
    parser.add_argument("--shading-weight", type=float, default=defaults.shading_weight,
                        help="weight of the light's shading loss (default: %(default)s)")
    parser.add_argument("--run-dir", type=Path, help="the run's folder (default: a new one beside --out)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: every core)")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    try:
        settings = AdaptSettings(motion=args.motion, val_fraction=args.val_fraction, max_steps=args.max_steps,
                                 validate_every=args.validate_every, patience=args.patience,
                                 time_limit_s=args.minutes * 60, shading_weight=args.shading_weight,
                                 seed=args.seed, progress=not args.no_progress)
        model = args.model or bundled_model_path()
        if args.run_dir is None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            run_dir = Path(tempfile.mkdtemp(prefix=f"{args.out.stem}_run_", dir=args.out.parent))
        else:
            run_dir = args.run_dir
        print(f"adapting {model} to {args.recording}: at most {settings.max_steps} steps or {args.minutes:g} min, "
              f"motion {settings.motion}; run folder {run_dir}", flush=True)
        result = adapt(args.recording, args.out, run_dir, model, settings)
    except (ValueError, BagError, ModelFileError, CheckpointError, FileNotFoundError, TimeoutError) as e:
        print(f"monopcc-adapt: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print(f"monopcc-adapt: {e or 'interrupted'}", file=sys.stderr)
        return 130
    pairs = ", ".join(f"{count} {flag}" for flag, count in sorted(result.motion_pairs.items()))
    change = (f"{result.start_score:.5f} → {result.best_score:.5f} "
              f"({result.best_score / result.start_score - 1:+.1%})" if result.best_score is not None else
              f"{result.start_score:.5f} at the start")
    print(f"trained {result.steps} steps in {result.seconds / 60:.1f} min on {result.train_triplets} triplets "
          f"(pairs: {pairs}); " + (f"stopped after {result.stopped}; " if result.stopped else "")
          + f"held-out two-view error ({result.val_triplets} triplets) {change}"
          + (f", best at step {result.best_step}" if result.best_step is not None else ""))
    if result.best_score is not None and result.best_score >= result.start_score:
        print("the held-out error never fell below the starting model's: keep the starting model for this "
              "recording, or record more motion", file=sys.stderr)
    print(f"model: {result.model_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
