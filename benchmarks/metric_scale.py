"""Metric depth through depth_node: the scale measured live from the robot (`scale_topic`) against the
model's stored one, scored against the bag's ground-truth depth.

    .venv/bin/python benchmarks/metric_scale.py                 # the sample bag, the bundled model
    .venv/bin/python benchmarks/metric_scale.py --bag BAG --model models/<file>.pt --rate 0.25

The bag's images, camera_info and ground-truth odometry are played (at `--rate`) through depth_node on a
loopback graph in this process, with `scale_topic` = the odometry topic under each `scale_method`, and without
it (the stored scale); the published
depth is collected and scored per frame with `monopcc.evaluation.metrics.evaluate_depth_map`, over the frames
from `--from-frame` on: metric Abs Rel (as published) and median-scaled Abs Rel (each frame at its own best
scale). Also printed: the published depth's per-frame ratio median(truth) ÷ median(published) (1 = metric),
and the Abs Rel at the one constant scale that fits these frames best (an oracle: the floor of any global
scale, the live one included).
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from benchmarks.common import SAMPLE_BAG, machine  # noqa: E402
from monopcc.data.bag import CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC, ODOM_GT_TOPIC  # noqa: E402
from monopcc.evaluation.metrics import evaluate_depth_map  # noqa: E402
from monopcc.evaluation.scoring import EvalSettings, read_sequence  # noqa: E402
from monopcc.inference.live import SCALE_WINDOWS  # noqa: E402
from monopcc.inference.model_file import bundled_model_path  # noqa: E402
from monopcc.messages import stamp_to_ns  # noqa: E402
from monopcc_ros.bag_play import BagPlayer  # noqa: E402
from monopcc_ros.depth_node import DepthNode  # noqa: E402


def play_through_node(bag: Path, model: Path, rate: float, scale_topic: str, scale_method: str,
                      backend: str) -> tuple[dict, str]:
    """{stamp: published depth (H, W)} of one playback of `bag` through depth_node, and its scale at the end."""
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = MultiThreadedExecutor(num_threads=3, context=context)
    overrides = [Parameter(name, value=value) for name, value in (
        ("model", str(model)), ("backend", backend), ("image_transport", "compressed"), ("scale_topic", scale_topic),
        ("scale_method", scale_method), ("summary_period", 0.0), ("publish_points", False), ("publish_colored", False))]
    node = DepthNode(context=context, parameter_overrides=overrides,
                     cli_args=["--ros-args", "-r", "image:=/endoscope/image_raw", "-r", f"camera_info:={CAMERA_INFO_TOPIC}"])
    client = rclpy.create_node("metric_scale", context=context)
    depth = {}
    client.create_subscription(Image, "/depth/image_rect", lambda m: depth.update(
        {stamp_to_ns(m.header.stamp): np.frombuffer(m.data, "<f4").reshape(m.height, m.width)}), 200)
    player_node = rclpy.create_node("player", context=context)
    player = BagPlayer(player_node, bag, rate=rate,
                       topics=[COMPRESSED_IMAGE_TOPIC, CAMERA_INFO_TOPIC] + ([scale_topic] if scale_topic else []))
    nodes = (node, client, player_node)
    for each in nodes:
        executor.add_node(each)
    try:
        threading.Thread(target=executor.spin, daemon=True).start()
        deadline = time.monotonic() + 30.0
        while not (player.wait_for_subscribers(0.1) and client.count_publishers("/depth/image_rect")):
            if time.monotonic() > deadline:
                raise RuntimeError("depth_node's graph did not come up in 30 s")
        player.play()
        stats = node.stats
        settled = time.monotonic()
        while time.monotonic() - settled < 2.0:  # every frame accounted for and published, nothing for 2 s
            before = (stats.received, len(depth))
            time.sleep(0.5)
            if not stats.accounted() or (stats.received, len(depth)) != before or len(depth) < stats.processed:
                settled = time.monotonic()
        estimate = node.scale_estimate
        scale = f"{estimate.source} {estimate.value:.4g} m per model unit ({estimate.frames_used} frames)"
        return depth, f"{stats.summary()}; scale at the end: {scale}"
    finally:
        player.close()
        node.stop()
        executor.shutdown()
        for each in nodes:
            each.destroy_node()
        rclpy.try_shutdown(context=context)


def score(depth: dict, truth: dict, settings: EvalSettings) -> dict:
    """Mean Abs Rel, metric and median-scaled, over the frames in `depth`; the per-frame ratios; the oracle."""
    limits = (settings.gt_min_depth, settings.gt_max_depth)
    metric, scaled = zip(*[(evaluate_depth_map(truth[s], d, *limits, median_scaling=False)[0]["abs_rel"],
                            evaluate_depth_map(truth[s], d, *limits, median_scaling=True))
                           for s, d in depth.items()])
    ratios = np.array([ratio for _, ratio in scaled])
    constant = float(np.median(ratios))
    oracle = [evaluate_depth_map(truth[s], d, *limits, median_scaling=False, scale_factor=constant)[0]["abs_rel"]
              for s, d in depth.items()]
    return {"frames": len(depth), "metric": float(np.mean(metric)),
            "median_scaled": float(np.mean([errors["abs_rel"] for errors, _ in scaled])),
            "ratio": np.percentile(ratios, (10, 50, 90)), "oracle": float(np.mean(oracle))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bag", type=Path, default=SAMPLE_BAG, help="bag with images, odometry, depth ground truth")
    parser.add_argument("--model", type=Path, help="model file (default: the bundled model)")
    parser.add_argument("--rate", type=float, default=0.25, help="playback rate (default 0.25: few frames dropped)")
    parser.add_argument("--from-frame", type=int, default=30, help="score frames from this index on (default 30)")
    parser.add_argument("--backend", default="fp32", help="depth_node backend (default fp32)")
    args = parser.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    model = args.model or bundled_model_path()
    settings = EvalSettings()
    frames = read_sequence(args.bag, settings)
    scored = {f.stamp_ns for f in frames[args.from_frame:]}
    truth = {f.stamp_ns: f.depth for f in frames if f.depth is not None}
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f}")
    print(f"bag {args.bag} ({len(frames)} frames) played at rate {args.rate} through depth_node (backend "
          f"{args.backend}), model {model}; scored: frames {args.from_frame}… that depth_node published, ground truth "
          f"in ({settings.gt_min_depth:g}, {settings.gt_max_depth:g}) m")
    results = {}
    runs = [(f"scale_topic, {method}", ODOM_GT_TOPIC, method) for method in SCALE_WINDOWS]
    runs.append(("stored scale", "", "posenet"))
    for label, topic, method in runs:
        depth, summary = play_through_node(args.bag, model, args.rate, topic, method, args.backend)
        print(f"{label}: {summary}")
        results[label] = score({s: d for s, d in depth.items() if s in scored and s in truth}, truth, settings)
    print(f"{'':32s} {'frames':>6s} {'metric Abs Rel':>15s} {'median-scaled':>14s} {'ratio':>7s} "
          f"{'truth/published p10/p50/p90':>28s} {'oracle constant':>16s}")
    for label, r in results.items():
        print(f"{label:32s} {r['frames']:6d} {r['metric']:15.4f} {r['median_scaled']:14.4f} "
              f"{r['metric'] / r['median_scaled']:7.2f} {'/'.join(f'{v:.3f}' for v in r['ratio']):>28s} "
              f"{r['oracle']:16.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
