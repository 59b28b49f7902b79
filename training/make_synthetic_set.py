"""Render a varied synthetic training set (many short sequences) with validation and held-out test sequences.

    python -m training.make_synthetic_set out/varied --train 20 --val 2 --test 4 --frames 150 --workers 2

Every sequence is a scene of its own (`monopcc.data.synthetic.random_config`: tube shape, folds, texture,
lighting, noise, exposure, camera speed, field of view and image size drawn per seed, from the ranges of
`--family`: colon by default; narrow, another endoscope's scenes; sinus and stomach, cavities seen through a
camera, a field of view and wet tissue drawn per scene as well: `monopcc.data.synthetic.SCENE_FAMILIES`). The three splits
use disjoint seeds: train 1000+i, val 2000+i, test 3000+i (`--seed-offset` shifts all three). Written:
OUT/{train,val,test}/seq_NNNN (compressed mcap bags), OUT/data.yaml (train + val, for `monopcc-train
--data`), OUT/scenes.json (every sequence's resolved settings). Existing sequences are kept, so an
interrupted run continues where it stopped.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

from tqdm import tqdm

from monopcc.data.fov import SHAPES as FIELD_OF_VIEW_SHAPES
from monopcc.data.synthetic import (PERTURBATIONS, SCENE_FAMILIES, drawn_response_gamma, random_config,
                                    write_synthetic_bag)

SPLIT_SEEDS = {"train": 1000, "val": 2000, "test": 3000}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 2)[2],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("output", type=Path, help="directory for the splits")
    parser.add_argument("--train", type=int, default=20, help="training sequences")
    parser.add_argument("--val", type=int, default=2, help="validation sequences (choose settings on these)")
    parser.add_argument("--test", type=int, default=4, help="held-out test sequences (report on these only)")
    parser.add_argument("--frames", type=int, default=150, help="frames per training sequence")
    parser.add_argument("--eval-frames", type=int, default=100, help="frames per validation and test sequence")
    parser.add_argument("--perturbation", choices=PERTURBATIONS, default="none",
                        help="MonoPCC brightness perturbation of the training and validation images")
    parser.add_argument("--test-perturbation", choices=PERTURBATIONS, default="none")
    parser.add_argument("--seed-offset", type=int, default=0)
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("WIDTH", "HEIGHT"),
                        help="render every sequence at this size instead of a drawn one")
    parser.add_argument("--family", choices=sorted(SCENE_FAMILIES), default="colon",
                        help="the scene family the sequences are drawn from (monopcc.data.synthetic.SCENE_FAMILIES)")
    parser.add_argument("--workers", type=int, default=1, help="processes rendering frames")
    parser.add_argument("--fov-shape", choices=FIELD_OF_VIEW_SHAPES,
                        help="render every sequence inside this field of view, in a black frame (a real endoscope's "
                             "circle, octagon or rounded rectangle; default: the family's, full for colon and narrow)")
    parser.add_argument("--fov-extent", type=float, help="with --fov-shape: the field of view's height ÷ the image's "
                                                         "(above 1 the shape is cropped by the sensor; default 0.95)")
    parser.add_argument("--speed-scale", type=float, default=1.0,
                        help="× every sequence's drawn camera speed (e.g. 0.25: the slow motion of a hand-held scope)")
    parser.add_argument("--response-gamma", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="draw every sequence's camera response (image = radiance^(1/gamma)) log-uniformly from "
                             "this range instead of the family's (1 is a linear camera; the scenes stay the same)")
    args = parser.parse_args(argv)
    if args.response_gamma and not 0 < args.response_gamma[0] <= args.response_gamma[1]:
        parser.error("--response-gamma needs 0 < LOW ≤ HIGH")
    if args.fov_extent is not None and not args.fov_shape:
        parser.error("--fov-extent needs --fov-shape")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    plan = []
    for split, count in (("train", args.train), ("val", args.val), ("test", args.test)):
        for i in range(count):
            seed = SPLIT_SEEDS[split] + args.seed_offset + i
            config = random_config(seed, frames=args.frames if split == "train" else args.eval_frames,
                                   perturbation=args.test_perturbation if split == "test" else args.perturbation,
                                   family=args.family)
            if args.image_size:
                config = dataclasses.replace(config, width=args.image_size[0], height=args.image_size[1])
            if args.fov_shape:
                config = dataclasses.replace(config, fov_shape=args.fov_shape,
                                             fov_extent=0.95 if args.fov_extent is None else args.fov_extent)
            config = dataclasses.replace(config, speed=config.speed * args.speed_scale)
            if args.response_gamma:
                config = dataclasses.replace(config, response_gamma=drawn_response_gamma(seed, *args.response_gamma))
            plan.append((split, args.output / split / f"seq_{seed:04d}", config))
    args.output.mkdir(parents=True, exist_ok=True)
    scenes = {str(path.relative_to(args.output)): dataclasses.asdict(config) for _, path, config in plan}
    (args.output / "scenes.json").write_text(json.dumps(scenes, indent=1) + "\n")
    with tqdm(total=sum(c.frames for *_, c in plan), unit="frame", desc="rendering") as bar:
        for split, path, config in plan:
            if (path / "metadata.yaml").is_file():
                bar.update(config.frames)
                continue
            partial = path.parent / ".partial" / path.name  # renamed into place when complete
            shutil.rmtree(partial, ignore_errors=True)
            partial.parent.mkdir(parents=True, exist_ok=True)
            start = bar.n
            write_synthetic_bag(partial, config, compressed=True, workers=args.workers,
                                progress=lambda done: bar.update(start + done - bar.n))
            partial.rename(path)
            partial.parent.rmdir()
    splits = {split: [str(p.relative_to(args.output)) for s, p, _ in plan if s == split] for split in SPLIT_SEEDS}
    (args.output / "data.yaml").write_text(
        "# written by training.make_synthetic_set; the test split is held out and not listed here\n"
        + json.dumps({"train": splits["train"], "val": splits["val"]}, indent=1) + "\n")
    print(f"wrote {len(plan)} sequences to {args.output} (train {args.train}, val {args.val}, "
          f"test {args.test}); train with: monopcc-train --data {args.output / 'data.yaml'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
