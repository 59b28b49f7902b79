"""Over how many frames should the triangulation scale of `scale_topic` pool, and at what image size must its tracks run?
Answer: benchmarks/RESULTS.md, "Metric scale from the robot" (3 frames; the image's own size).

depth_node's `scale_method: triangulation` measures each frame's step in the frame's own depth;
`OdometryScale` pools the last `scale_window` of them.

    .venv/bin/python -m benchmarks.probes.scale_window bags/synthetic_colon --windows 1 3 5 10 30 --flow-scale 1 0.5
    .venv/bin/python -m benchmarks.probes.scale_window bags/synthetic_colon --windows 3 --flow-scale 1 --hand-eye-error 0 1 2 5

For each flow scale (the frames resized by it for the tracks, K with them), every frame's `PairTracks` at its
predicted depth; then, per window, the causal `OdometryScale` estimate a node would apply (each length from
the bag's recorded motion), and the metric Abs Rel from `--from-frame` on against the median-scaled one.
`--hand-eye-error` degrees: the recorded camera poses as a hand-eye calibration that far off gives them
(each pose · E, E one fixed rotation by that angle about a seeded random axis), three axes per angle.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from monopcc.evaluation.metrics import evaluate_depth_map  # noqa: E402
from monopcc.evaluation.scoring import (EvalSettings, metres_per_model_unit, network_input,  # noqa: E402
                                        predict_disparity, read_sequence)
from monopcc.inference.live import OdometryScale, PairTracks  # noqa: E402
from monopcc.inference.model_file import bundled_model_path, resolve_model  # noqa: E402
from monopcc.messages import K_pixels  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--model", type=Path, help="default: the bundled model")
    parser.add_argument("--windows", type=int, nargs="+", default=[1, 3, 5, 10, 30])
    parser.add_argument("--flow-scale", type=float, nargs="+", default=[1.0, 0.5])
    parser.add_argument("--from-frame", type=int, default=30)
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--hand-eye-error", type=float, nargs="+", default=[0.0],
                        help="degrees of hand-eye calibration error on the recorded poses (default 0)")
    args = parser.parse_args(argv)
    model = resolve_model(args.model or bundled_model_path())
    frames = read_sequence(args.bag, EvalSettings(max_frames=args.max_frames))
    depths = []  # model units, at each frame's size
    for frame in frames:
        disparity = predict_disparity(model.depth_net, network_input([frame.image], model, "cpu"),
                                      model.min_depth, model.max_depth)[0]
        depths.append(1.0 / cv2.resize(disparity, frame.image.shape[1::-1], interpolation=cv2.INTER_LINEAR))
    median_scaled = [evaluate_depth_map(f.depth, d)[0]["abs_rel"] for f, d in zip(frames, depths)][args.from_frame:]
    print(f"{args.bag}, {len(frames)} frames, model {model.path}; median-scaled Abs Rel from frame "
          f"{args.from_frame}: {np.mean(median_scaled):.4f}")
    for flow_scale in args.flow_scale:
        lengths = [None]
        for previous, frame, depth in zip(frames, frames[1:], depths[1:]):
            images = [cv2.resize(f.image, None, fx=flow_scale, fy=flow_scale, interpolation=cv2.INTER_AREA)
                      if flow_scale != 1 else f.image for f in (frame, previous)]
            K = frame.K_normalised if frame.K_normalised is not None else model.K_normalised
            lengths.append(PairTracks.of(*images, K_pixels(K, *images[0].shape[:2]), depth).length)
        for window, degrees, axis in ((w, d, a) for w in args.windows for d in args.hand_eye_error
                                      for a in (range(3) if d else [0])):
            error = np.eye(4)
            direction = np.random.default_rng(axis).normal(size=3)
            error[:3, :3] = Rotation.from_rotvec(np.radians(degrees) * direction / np.linalg.norm(direction)).as_matrix()
            estimator = OdometryScale(metres_per_model_unit(model), window=window, min_frames=1)
            metric, measured = [], 0
            for index, (frame, depth) in enumerate(zip(frames, depths)):
                estimator.add_pose(frame.stamp_ns, frame.odom_T_cam @ error)
                if lengths[index] is not None:
                    measured += estimator.add_length(frames[index - 1].stamp_ns, frame.stamp_ns, lengths[index])
                scale = estimator.estimate(frame.stamp_ns).value
                if index >= args.from_frame:
                    metric.append(evaluate_depth_map(frame.depth, depth * scale, median_scaling=False)[0]["abs_rel"])
            hand_eye = f", hand-eye error {degrees:g}° (axis {axis})" if degrees else ""
            print(f"flow at {flow_scale:g}× the image, window {window:3d}{hand_eye}: metric Abs Rel {np.mean(metric):.4f}, "
                  f"{np.mean(metric) / np.mean(median_scaled):.2f}× the median-scaled "
                  f"({measured} frames measured)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
