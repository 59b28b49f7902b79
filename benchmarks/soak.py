"""Soak: the sample bag replayed in a loop at 60 Hz into depth_node for minutes; memory, rate, drops, latency.

    .venv/bin/python benchmarks/soak.py                  # 10 minutes (the default), bundled model
    .venv/bin/python benchmarks/soak.py --seconds 60     # the short version

depth_node runs as its own process (`python -m monopcc_ros.depth_node`, compressed transport). This
process publishes every CompressedImage of bags/synthetic_colon, over and over, at `--rate` Hz with the
bag's CameraInfo, each stamped with the current time (so the node's odometry runs on as one sequence),
and listens to `depth`. Per interval it prints frames sent, depth outputs and their rate, frames that
gave no output (busy drops and best-effort losses), stamp→listener latency and the node's resident memory
(VmRSS from /proc). At the end: RSS at start, after the warm-up and at the end, the growth after the
warm-up (target ≤ 5 %), latency creep (the interval medians of the first and second half after the
warm-up, their ratio near 1, and their linear trend), the node's own summary (received, dropped, errors by kind) and how fast it exits on SIGINT.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from monopcc.data.bag import CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC, BagReader  # noqa: E402
from monopcc.inference.model_file import bundled_model_path  # noqa: E402
from monopcc.messages import intrinsics_from_camera_info  # noqa: E402
from monopcc_ros import conversions as cv  # noqa: E402

from benchmarks.common import SAMPLE_BAG, SUMMARY, client_node, machine, wait_until_up  # noqa: E402

NS = 1_000_000_000


def bag_stream(bag: Path) -> tuple[list[CompressedImage], tuple]:
    """The bag's CompressedImages as rclpy messages (data as bytes) and (normalised K, height, width)."""
    with BagReader(bag) as reader:
        images = [CompressedImage(format=m.format, data=bytes(m.data))
                  for _, _, m in reader.messages([COMPRESSED_IMAGE_TOPIC])]
        info = next(m for _, _, m in reader.messages([CAMERA_INFO_TOPIC]))
    K_pixels, width, height = intrinsics_from_camera_info(info)
    K_normalised = np.array(K_pixels, dtype=np.float64)
    K_normalised[0] /= width
    K_normalised[1] /= height
    return images, (K_normalised, height, width)


def rss_mib(pid: int) -> float:
    """Resident memory of a process (VmRSS), MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


class Listener:
    """Arrival times and stamp→arrival latencies of `depth`, read out per interval."""

    def __init__(self):
        self._lock = threading.Lock()
        self._latencies = []

    def on_depth(self, msg: Image) -> None:
        latency = time.time() - (msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        with self._lock:
            self._latencies.append(latency)

    def take(self) -> list[float]:
        with self._lock:
            taken, self._latencies = self._latencies, []
        return taken


def start_node(model: Path, backend: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "monopcc_ros.depth_node", "--ros-args", "-p", f"model:={model}",
               "-p", f"backend:={backend}", "-p", "image_transport:=compressed", "-p", "summary_period:=0.0",
               "-r", "image:=/soak/image", "-r", "camera_info:=/soak/camera_info", "-r", "depth/image_rect:=/soak/depth"]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="soak duration (default 600 = 10 min)")
    parser.add_argument("--rate", type=float, default=60.0, help="input rate, Hz (default 60)")
    parser.add_argument("--interval", type=float, help="seconds per table row (default: duration / 10, ≥ 5)")
    parser.add_argument("--warmup", type=float, help="seconds not counted for growth and creep (default: 1st row)")
    parser.add_argument("--model", help="model file or official folder (default: the bundled model)")
    parser.add_argument("--backend", default="auto", help="depth_node backend (default auto)")
    args = parser.parse_args(argv)
    interval = args.interval or max(5.0, args.seconds / 10)
    warmup = args.warmup if args.warmup is not None else interval
    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    model = Path(args.model) if args.model else bundled_model_path()
    images, (K_normalised, height, width) = bag_stream(SAMPLE_BAG)

    node_process = start_node(model, args.backend)
    with client_node("soak") as node:
        image_pub = node.create_publisher(CompressedImage, "/soak/image/compressed", qos_profile_sensor_data)
        info_pub = node.create_publisher(CameraInfo, "/soak/camera_info", qos_profile_sensor_data)
        listener = Listener()
        node.create_subscription(Image, "/soak/depth", listener.on_depth, 10)
        wait_until_up(node_process, lambda: image_pub.get_subscription_count() and node.count_publishers("/soak/depth"), 180.0)

        print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f}")
        print(f"model {model}, backend {args.backend}; {len(images)} frames of {SAMPLE_BAG.name} ({width}×{height} "
              f"jpeg) looped at {args.rate:.0f} Hz for {args.seconds:.0f} s; warm-up {warmup:.0f} s")
        print(f"{'t s':>6s} {'sent':>6s} {'out':>5s} {'out Hz':>7s} {'no output':>10s} "
              f"{'latency median/p95 ms':>22s} {'node RSS MiB':>13s} {'load':>5s}", flush=True)
        rows = []
        rss_start = rss_mib(node_process.pid)
        period = 1.0 / args.rate
        started = time.monotonic()
        next_row, sent_in_row, i = started + interval, 0, 0
        while True:
            due = started + i * period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            if time.monotonic() >= next_row:
                time.sleep(0.2)  # let the frames in flight arrive before the row is read out
                latencies = np.asarray(listener.take()) * 1e3
                row = dict(t=next_row - started, sent=sent_in_row, out=len(latencies), rss=rss_mib(node_process.pid),
                           load=os.getloadavg()[0],
                           latency=tuple(np.percentile(latencies, (50, 95))) if len(latencies) else (np.nan, np.nan))
                rows.append(row)
                print(f"{row['t']:6.0f} {row['sent']:6d} {row['out']:5d} {row['out'] / interval:7.1f} "
                      f"{row['sent'] - row['out']:10d} {row['latency'][0]:10.1f}/{row['latency'][1]:<11.1f} "
                      f"{row['rss']:13.1f} {row['load']:5.2f}", flush=True)
                sent_in_row = 0
                next_row += interval
                if row["t"] >= args.seconds - 1e-6:
                    break
            header = Header(frame_id="endoscope_optical_frame")
            header.stamp.sec, header.stamp.nanosec = divmod(time.time_ns(), NS)
            msg = images[i % len(images)]
            msg.header = header
            info_pub.publish(cv.camera_info(K_normalised, height, width, header))
            image_pub.publish(msg)
            sent_in_row += 1
            i += 1

        signalled = time.monotonic()
        node_process.send_signal(signal.SIGINT)
        output, _ = node_process.communicate(timeout=30)
        stopped_in = time.monotonic() - signalled
    summaries = [line for line in output.splitlines() if SUMMARY.search(line)]
    if not summaries:
        print("depth_node gave no summary:\n" + output[-3000:])
        return 1
    summary = summaries[-1]

    measured = [r for r in rows if r["t"] > warmup + 1e-6] or rows
    rss_warm = next((r["rss"] for r in rows if r["t"] >= warmup - 1e-6), rows[0]["rss"])
    rss_end = rows[-1]["rss"]
    growth = 100.0 * (rss_end - rss_warm) / rss_warm
    medians = np.array([r["latency"][0] for r in measured])
    half = max(len(medians) // 2, 1)
    early, late = float(np.nanmedian(medians[:half])), float(np.nanmedian(medians[-half:]))
    minutes = np.array([r["t"] for r in measured]) / 60
    slope = float(np.polyfit(minutes, medians, 1)[0]) if len(medians) > 1 else 0.0
    sent, out = sum(r["sent"] for r in rows), sum(r["out"] for r in rows)
    print(f"node RSS: start {rss_start:.1f} MiB, after warm-up {rss_warm:.1f} MiB, end {rss_end:.1f} MiB: "
          f"growth after warm-up {growth:+.2f} % (target ≤ 5 %) {'OK' if growth <= 5.0 else 'ABOVE TARGET'}")
    print(f"latency creep: median of the interval medians, first/second half after warm-up {early:.1f}/{late:.1f} ms "
          f"(ratio {late / early:.2f}); linear trend {slope:+.1f} ms per minute (the load column shows other jobs)")
    print(f"total: sent {sent}, depth out {out} ({out / (rows[-1]['t']):.1f} Hz), no output {sent - out}")
    print(f"depth_node: {summary.split(']: ', 1)[-1]}")
    print(f"depth_node exited {stopped_in:.2f} s after SIGINT with status {node_process.returncode}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    noise = [line for line in output.splitlines() if "Traceback" in line or "Failed to publish" in line]
    if noise:
        print("depth_node's shutdown was not clean:\n" + "\n".join(noise))
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
