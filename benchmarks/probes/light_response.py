"""How steeply does the grey level fall with depth, on real video and on renders, and does a model's depth follow?
Answer: benchmarks/RESULTS.md, "The light's falloff blended into the bundled model".

Per bag (real SfM bags or renders with dense truth), inside the field of view, median-scaled per frame, means
over frames: the depth ∝ grey^(−k) of the blurred grey level (`monopcc.method.light.irradiance_disparity` raised
to 2k: k = ½ is the inverse square through a linear camera, k ≈ γ/2 through a response of γ) for each
`--exponents` k, as Abs Rel ÷ a constant depth's and Pearson's r; with `--model`, that model's depth on the
frames raised to each `--input-powers` p (p > 1 stretches the grey levels' ratios, as a steeper falloff would).

    .venv/bin/python -m benchmarks.probes.light_response REAL/ddl_sfm REAL/ede_sfm data/varied/test/seq_3000 \
        --model models/monopcc_efficientnet_synthetic.pt --input-powers 1 2 3
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import machine  # noqa: E402
from monopcc.data.fov import recording_mask, resized_mask  # noqa: E402
from monopcc.evaluation.metrics import collapse_diagnostics, evaluate_depth_image  # noqa: E402
from monopcc.evaluation.scoring import EvalSettings, network_input, predict_disparity, read_sequence  # noqa: E402
from monopcc.inference.model_file import resolve_model  # noqa: E402
from monopcc.method.light import irradiance_disparity  # noqa: E402


def scored(frames: list, disparities: list, settings: EvalSettings) -> tuple[float, float]:
    """(mean Abs Rel ÷ mean constant-depth Abs Rel, mean r) of `disparities` against the frames' truth."""
    rows = []
    for frame, disparity in zip(frames, disparities):
        errors, _ = evaluate_depth_image(frame.depth, disparity, settings.gt_min_depth, settings.gt_max_depth)
        diagnostics = collapse_diagnostics(frame.depth, disparity, settings.gt_min_depth, settings.gt_max_depth)
        rows.append((errors["abs_rel"], diagnostics["floor_abs_rel"], diagnostics["correlation"]))
    rows = np.array(rows)
    return rows[:, 0].mean() / rows[:, 1].mean(), rows[:, 2].mean()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="+", type=Path)
    parser.add_argument("--exponents", type=float, nargs="+", default=[0.35, 0.5, 0.75, 1.0, 1.25])
    parser.add_argument("--model", help="a model file whose depth is scored on the frames raised to --input-powers")
    parser.add_argument("--input-powers", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    args = parser.parse_args(argv)
    settings = EvalSettings()
    model = resolve_model(args.model, "cpu") if args.model else None
    print(f"# {machine()}")
    print("| bag | depth | ÷ constant depth | r |\n|---|---|---|---|")
    for bag in args.bags:
        frames = read_sequence(bag, settings)
        mask = recording_mask(bag, [f.image for f in frames], settings.fov_mask)
        frames = [f for f in frames if f.depth is not None]
        for frame in frames:
            if mask is not None:
                frame.depth = np.where(resized_mask(mask, *frame.depth.shape), frame.depth, np.nan)
        root = [irradiance_disparity(f.image) for f in frames]  # √(blurred grey)
        for k in args.exponents:
            ratio, r = scored(frames, [d ** (2 * k) for d in root], settings)
            print(f"| {bag.name} | grey^(−{k:g}) | {ratio:.3f} | {r:+.3f} |")
        for power in args.input_powers if model else []:
            disparities = []
            for start in range(0, len(frames), settings.batch_size):
                chunk = frames[start:start + settings.batch_size]
                images = network_input([f.image for f in chunk], model, "cpu") ** power
                with torch.no_grad():
                    disparities += list(predict_disparity(model.depth_net, images, model.min_depth, model.max_depth))
            ratio, r = scored(frames, disparities, settings)
            print(f"| {bag.name} | {Path(args.model).name}, input^{power:g} | {ratio:.3f} | {r:+.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
