"""End-to-end rate and latency of depth_node, run as its own process, fed a live 30 Hz and 60 Hz stream.

    .venv/bin/python benchmarks/node_latency.py                    # lite model at 256×320, 30 and 60 Hz
    .venv/bin/python benchmarks/node_latency.py --rates 30 --seconds 20 --model models/<file>.pt

This process publishes the sample bag's frames as sensor_msgs/Image rgb8, stamped with the current time,
at each rate, and listens to `depth` and `odom`. depth_node runs as a separate process (`python -m
monopcc_ros.depth_node`), one per rate, and prints its own summary when stopped. Printed per rate: the
achieved output rate, frames dropped, latency receive→publish (inside the node) and stamp→publish, the
network forwards, and the node's own overhead per frame excluding the forwards.
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
import torch
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from monopcc.data.images import encode_rgb8  # noqa: E402
from monopcc.inference.model_file import bundled_model_path  # noqa: E402
from monopcc.inference.model_file import export_model  # noqa: E402
from monopcc.networks import PoseNet, build_depth_net  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from inference import SAMPLE_BAG, machine, sample_frames  # noqa: E402

SUMMARY = re.compile(
    r"frames in (\d+), out (\d+), dropped (\d+) \(busy\), (\d+) \(max_rate\), errors (\d+); output ([\d.]+) Hz; "
    r"median/p95 receive→publish \(wall clock\) ([\d.]+)/([\d.]+) ms, stamp age ([-\d.]+)/([-\d.]+) ms, "
    r"network ([\d.]+)/([\d.]+) ms, node overhead ([-\d.]+)/([-\d.]+) ms")


def random_model(height: int, width: int, depth_net: str = "lite") -> Path:
    """Randomly initialised networks (`depth_net` DepthNet, ResNet18 PoseNet) as a model file: speed does
    not depend on the weights."""
    torch.manual_seed(0)
    path = Path(tempfile.mkdtemp(prefix="node-latency-")) / f"{depth_net}_random.pt"
    return export_model(path, build_depth_net(depth_net), PoseNet(), depth_net_name=depth_net, depth_net_kwargs={},
                        input_height=height, input_width=width,
                        K_normalised=[[0.82, 0, 0.5], [0, 1.02, 0.5], [0, 0, 1]], min_depth=0.1, max_depth=100.0)


def run_rate(model: Path, rate: float, seconds: float, frames, args) -> dict:
    """One depth_node process fed `rate` Hz for `seconds` (after one second of pre-roll)."""
    command = [sys.executable, "-m", "monopcc_ros.depth_node", "--ros-args", "-p", f"model:={model}",
               "-p", "summary_period:=0.0", "-p", f"backend:={args.backend}", "-p", f"device:={args.device}",
               "-r", "image:=/bench/image", "-r", "depth/image_rect:=/bench/depth", "-r", "odom:=/bench/odom"]
    if args.input_size:
        height, width = args.input_size.split("x")
        command += ["-p", f"input_height:={height}", "-p", f"input_width:={width}"]
    node_process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("node_latency", context=context)
    publisher = node.create_publisher(Image, "/bench/image", qos_profile_sensor_data)
    arrivals = {"depth": [], "odom": []}
    node.create_subscription(Image, "/bench/depth", lambda m: arrivals["depth"].append((time.time(), m.header.stamp)), 10)
    node.create_subscription(Odometry, "/bench/odom", lambda m: arrivals["odom"].append(time.time()), 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    messages = []
    for rgb in frames:
        encoding, step, data = encode_rgb8(rgb)
        messages.append(Image(height=rgb.shape[0], width=rgb.shape[1], encoding=encoding, step=step, data=data))
    deadline = time.monotonic() + 600.0  # backend compile builds its kernels at start-up
    while publisher.get_subscription_count() == 0 or node.count_publishers("/bench/depth") == 0:
        if time.monotonic() > deadline or node_process.poll() is not None:
            raise RuntimeError("depth_node did not come up:\n" + (node_process.stdout.read() if node_process.poll() is not None else ""))
        time.sleep(0.05)
    period = 1.0 / rate
    start = time.monotonic() + 1.0  # pre-roll second, not counted below
    sent, i = 0, 0
    measure_from = None
    while True:
        due = start - 1.0 + i * period
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        if measure_from is None and time.monotonic() >= start:
            measure_from = time.time()
        if time.monotonic() >= start + seconds:
            break
        msg = messages[i % len(messages)]
        stamp = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.header.frame_id = "endoscope_optical_frame"
        publisher.publish(msg)
        sent += measure_from is not None
        i += 1
    measure_to = time.time()
    time.sleep(0.5)
    node_process.send_signal(signal.SIGINT)
    output, _ = node_process.communicate(timeout=30)
    executor.shutdown()
    spinner.join(timeout=5.0)
    node.destroy_node()
    rclpy.try_shutdown(context=context)
    match = None
    for match in SUMMARY.finditer(output):
        pass
    if match is None:
        raise RuntimeError("no summary from depth_node:\n" + output[-3000:])
    depth_in_window = [(t, s) for t, s in arrivals["depth"] if measure_from <= t <= measure_to]
    odom_in_window = [t for t in arrivals["odom"] if measure_from <= t <= measure_to]
    stamp_to_receive = [t - (s.sec + s.nanosec * 1e-9) for t, s in depth_in_window]
    g = match.groups()
    return {"rate": rate, "sent": sent, "depth_hz": len(depth_in_window) / seconds, "odom_hz": len(odom_in_window) / seconds,
            "node_in": int(g[0]), "node_out": int(g[1]), "dropped": int(g[2]), "errors": int(g[4]),
            "receive_to_publish": (float(g[6]), float(g[7])), "stamp_to_publish": (float(g[8]), float(g[9])),
            "network": (float(g[10]), float(g[11])), "overhead": (float(g[12]), float(g[13])),
            "stamp_to_listener": tuple(np.percentile(np.asarray(stamp_to_receive) * 1e3, (50, 95)))
            if stamp_to_receive else (float("nan"),) * 2}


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
    args = parser.parse_args(argv)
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
    frames = sample_frames(SAMPLE_BAG, 16)
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f}")
    print(f"model {model}, network input {args.input_size or 'from the model'}, backend {args.backend}; "
          f"input {frames[0].shape[1]}×{frames[0].shape[0]} rgb8, {args.seconds:.0f} s per rate")
    print(f"{'input':>6s} {'depth':>7s} {'odom':>7s} {'dropped':>9s} {'receive→publish':>16s} {'stamp→publish':>16s} "
          f"{'stamp→listener':>16s} {'network':>16s} {'node overhead':>16s}")
    print(f"{'Hz':>6s} {'Hz':>7s} {'Hz':>7s} {'of in':>9s} {'median/p95 ms':>16s} {'median/p95 ms':>16s} "
          f"{'median/p95 ms':>16s} {'median/p95 ms':>16s} {'median/p95 ms':>16s}")
    for rate in (float(r) for r in args.rates.split(",")):
        r = run_rate(model, rate, args.seconds, frames, args)
        pair = lambda v: f"{v[0]:.1f}/{v[1]:.1f}"  # noqa: E731
        print(f"{rate:6.0f} {r['depth_hz']:7.1f} {r['odom_hz']:7.1f} {r['dropped']:>4d}/{r['node_in']:<4d} "
              f"{pair(r['receive_to_publish']):>16s} {pair(r['stamp_to_publish']):>16s} {pair(r['stamp_to_listener']):>16s} "
              f"{pair(r['network']):>16s} {pair(r['overhead']):>16s}", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
