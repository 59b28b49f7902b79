"""End-to-end rate and latency of depth_node, run as its own process, fed a live 30 Hz and 60 Hz stream.

    .venv/bin/python benchmarks/node_latency.py                    # lite model at 256×320, 30 and 60 Hz
    .venv/bin/python benchmarks/node_latency.py --rates 30 --seconds 20 --model models/<file>.pt
    .venv/bin/python benchmarks/node_latency.py --rates 30 --scale off,triangulation   # scale_topic's cost

This process publishes the sample bag's frames as sensor_msgs/Image rgb8, stamped with the current time,
at each rate, and listens to `depth` and `odom`. depth_node runs as a separate process (`python -m
monopcc_ros.depth_node`), one per rate, and prints its own summary when stopped. Printed per rate: the
achieved output rate, frames dropped, latency receive→publish (inside the node) and stamp→publish, the
network forwards, and the node's own overhead per frame excluding the forwards. With `--scale`, each rate runs
once per entry: "off" (no scale_topic), or a `scale_method` with the sample bag's recorded camera poses
published beside its frames on depth_node's `scale_topic` (all 100 frames, looped), and the node's last word on
the scale.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import SAMPLE_BAG, machine, random_model, run_rate  # noqa: E402
from monopcc.evaluation.scoring import EvalSettings, read_sequence  # noqa: E402
from monopcc.inference.live import SCALE_WINDOWS  # noqa: E402
from monopcc.inference.model_file import bundled_model_path  # noqa: E402



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", default="30,60", help="input rates in Hz (default 30,60)")
    parser.add_argument("--seconds", type=float, default=8.0, help="measured seconds per rate (default 8)")
    parser.add_argument("--model", help="model file (default: the bundled model, else random lite networks)")
    parser.add_argument("--depth-net", help="random networks with this DepthNet instead of the bundled model "
                        "(lite, efficientnet_lite0, monovit)")
    parser.add_argument("--input-size", default="256x320", help="network input HxW (default 256x320; '' = the model's)")
    parser.add_argument("--backend", default="auto", help="depth_node backend (default auto)")
    parser.add_argument("--device", default="auto", help="depth_node device: auto | cpu | cuda[:N] (default auto)")
    parser.add_argument("--scale", default="off", help="comma-separated: off | triangulation | posenet, each a run "
                        "per rate with scale_topic fed the sample bag's poses by that scale_method (default off)")
    args = parser.parse_args(argv)
    scales = args.scale.split(",")
    if unknown := set(scales) - {"off", *SCALE_WINDOWS}:
        parser.error(f"--scale: unknown {', '.join(sorted(unknown))} (off, {', '.join(SCALE_WINDOWS)})")
    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if args.model:
        model = Path(args.model)
    elif args.depth_net:
        height, width = (int(v) for v in (args.input_size or "256x320").split("x"))
        model = random_model(height, width, args.depth_net)
    else:
        try:
            model = bundled_model_path()
        except FileNotFoundError:
            height, width = (int(v) for v in (args.input_size or "256x320").split("x"))
            model = random_model(height, width)
    sequence = read_sequence(SAMPLE_BAG, EvalSettings())
    frames, poses = [f.image for f in sequence], [f.odom_T_cam for f in sequence]
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f}")
    print(f"model {model}, network input {args.input_size or 'from the model'}, backend {args.backend}; "
          f"input {frames[0].shape[1]}×{frames[0].shape[0]} rgb8, {args.seconds:.0f} s per rate")
    print(f"{'scale':>13s} {'input':>6s} {'depth':>7s} {'odom':>7s} {'dropped':>9s} {'receive→publish':>16s} {'stamp→publish':>16s} "
          f"{'stamp→listener':>16s} {'network':>16s} {'node overhead':>16s}")
    print(f"{'':>13s} {'Hz':>6s} {'Hz':>7s} {'Hz':>7s} {'of in':>9s} {'median/p95 ms':>16s} {'median/p95 ms':>16s} "
          f"{'median/p95 ms':>16s} {'median/p95 ms':>16s} {'median/p95 ms':>16s}")
    scale_words = []
    for rate, scale in ((float(r), scale) for r in args.rates.split(",") for scale in scales):
        r = run_rate(model, rate, args.seconds, frames, args, poses=None if scale == "off" else poses,
                     scale_method=scale)
        scale_words.append(f"{scale} at {rate:g} Hz: {r['scale']}")
        pair = lambda v: f"{v[0]:.1f}/{v[1]:.1f}"  # noqa: E731
        print(f"{scale:>13s} {rate:6.0f} {r['depth_hz']:7.1f} {r['odom_hz']:7.1f} {r['dropped']:>4d}/{r['node_in']:<4d} "
              f"{pair(r['receive_to_publish']):>16s} {pair(r['stamp_to_publish']):>16s} {pair(r['stamp_to_listener']):>16s} "
              f"{pair(r['network']):>16s} {pair(r['overhead']):>16s}", flush=True)
    if scales != ["off"]:
        print("the scale at the end:", *scale_words, sep="\n  ")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
