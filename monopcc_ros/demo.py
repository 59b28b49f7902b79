"""`python -m monopcc_ros.demo --out out/demo`: the sample bag through depth_node as a deployment runs it.

Three processes, the installed executables (`ros2 run monopcc_ros …` finds the same ones): `depth_node`
(bundled model unless `--model`, `use_sim_time`), `bag_record` recording what it publishes into
`OUT/output_bag`, and `bag_play --clock` playing the sample bag's images and camera_info in real time, after a
pre-roll (`--preroll`) in which /clock stands at the bag's start and the node's /diagnostics reach the recorder:
the first message from one process to another can wait up to a third of a second in Fast DDS's shared-memory
port check, and the pre-roll keeps those first messages out of the timed frames. When the node has handled
every frame, the recorder and the node are stopped with SIGINT and the recording is
scored: frames processed and latency (from the node's own /diagnostics, recorded with the rest), Abs Rel
against the bag's ground truth, odometry ATE and path ratio. It leaves in OUT: `frames/NNNN.png` (input |
depth | ground truth | error), `preview.mp4`, `trajectory.png`, `summary.json`, `logs/` (each process's
output), and prints a short table.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_DEPTH_GT_TOPIC, COMPRESSED_IMAGE_TOPIC,  # noqa: E402
                              DEPTH_GT_TOPIC, IMAGE_TOPIC, ODOM_GT_TOPIC, BagReader, depth_from_msg,
                              image_from_msg)
from monopcc.evaluation.metrics import compute_ate, evaluate_depth_map, local_motions, path_length_ratios  # noqa: E402
from monopcc.evaluation.scoring import aligned_trajectory  # noqa: E402
from monopcc.evaluation.visualize import colorize_depth, colorize_error  # noqa: E402
from monopcc.messages import pose_from_odometry, stamp_to_ns  # noqa: E402
from monopcc_ros.diagnostics import status_values  # noqa: E402

SAMPLE_BAGS = Path(__file__).resolve().parents[1] / "bags"
DEPTH, DEPTH_INFO, ODOM, DIAGNOSTICS = "/depth/image_rect", "/depth/camera_info", "/odom", "/diagnostics"
RECORDED = [DEPTH, DEPTH_INFO, ODOM, DIAGNOSTICS]
TARGETS = {"processed_share": 0.95, "latency_ms_p95": 60.0}  # at the recorded rate, with the bundled model
START_TIMEOUT_S = 180.0  # the node loads the model and checks the backend before it subscribes
# Fast DDS's reliable writers send their first heartbeat up to 3 s after their first message, and the recorder's
# first message to the node is its answer: a pre-roll of 3 s after the player starts (which is over a second after
# the recorder subscribed) covers it
PREROLL_S = 3.0


def sample_bag() -> Path:
    """The first bag under the repository's bags/ folder."""
    bags = sorted(p.parent for p in SAMPLE_BAGS.glob("*/metadata.yaml"))
    if not bags:
        raise FileNotFoundError(f"no sample bag (a folder with metadata.yaml) under {SAMPLE_BAGS}")
    return bags[0]


def executable(name: str) -> list[str]:
    """The command of this package's executable `name`, found as `ros2 run monopcc_ros NAME` finds it (the
    ament index); `python -m monopcc_ros.NAME` from this checkout when the package is not installed."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
        try:
            path = Path(get_package_prefix("monopcc_ros")) / "lib" / "monopcc_ros" / name
            if path.is_file() and os.access(path, os.X_OK):
                return [str(path)]
        except (PackageNotFoundError, ValueError, OSError):
            pass
    except ImportError:
        pass
    return [sys.executable, "-m", f"monopcc_ros.{name}"]


class Process:
    """A child process whose output goes to a log file; `stop()` sends SIGINT and waits."""

    def __init__(self, name: str, command: list[str], logs: Path):
        self.name, self.command, self.log_path = name, command, logs / f"{name}.log"
        self._log = open(self.log_path, "w")
        self.popen = subprocess.Popen(command, stdout=self._log, stderr=subprocess.STDOUT, env=dict(os.environ))

    def running(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout: float = 30.0) -> int:
        if self.running():
            self.popen.send_signal(signal.SIGINT)
        try:
            self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
        self._log.close()
        return self.popen.returncode

    def tail(self, lines: int = 15) -> str:
        if not self._log.closed:
            self._log.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])


class Watcher:
    """A small rclpy node of the demo's own: it counts subscribers, keeps depth_node's latest diagnostics and,
    once `watch_input` is called, the times the input images reach a subscriber beside the node's."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("demo_watch", context=self.context)
        self.latest: dict[str, str] | None = None
        self.updates = 0
        self.input_arrivals: list[float] = []  # monotonic s
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diagnostics, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith("depth_node: depth"):
                self.latest, self.updates = status_values(status), self.updates + 1

    def subscribed(self, topic: str) -> bool:
        return self.node.count_subscribers(topic) > 0

    def watch_input(self, topic: str, compressed: bool) -> None:
        """Record when each message on the input image topic arrives (sensor-data QoS, as depth_node's). /clock
        too (as a node's time source takes it), so the player's first message here is a tick of the pre-roll."""
        self.node.create_subscription(CompressedImage if compressed else Image, topic,
                                      lambda _: self.input_arrivals.append(time.monotonic()), qos_profile_sensor_data)
        self.node.create_subscription(Clock, "/clock", lambda _: None,
                                      QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))

    def input_gaps_ms(self) -> tuple[float | None, float | None]:
        """(median, longest) time between two input frames as seen beside the node: the player's pace."""
        gaps = np.diff(self.input_arrivals) * 1e3
        return (round(float(np.median(gaps)), 1), round(float(gaps.max()), 1)) if gaps.size else (None, None)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _wait(condition, timeout: float, processes: list[Process], what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        for process in processes:
            if not process.running():
                raise RuntimeError(f"{process.name} exited ({process.popen.returncode}) while waiting for {what}:\n"
                                   + process.tail())
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)


def _settled(watcher: Watcher, frames_sent: int, hold: float = 2.5, timeout: float = 30.0) -> None:
    """Wait until the node's diagnostics account for every frame it received and stop changing."""
    deadline, last, since = time.monotonic() + timeout, None, time.monotonic()
    while time.monotonic() < deadline:
        values = watcher.latest or {}
        counts = tuple(int(values.get(k, -1)) for k in ("frames in", "frames out", "dropped (busy)",
                                                          "skipped (max_rate)", "errors"))
        if counts != last:
            last, since = counts, time.monotonic()
        elif counts[0] >= 0 and counts[0] == sum(counts[1:]) and time.monotonic() - since >= hold:
            return
        time.sleep(0.1)


def run_processes(bag: Path, out: Path, model: str, rate: float, backend: str, preroll: float = PREROLL_S) -> dict:
    """depth_node, bag_record and bag_play as separate processes; returns what the node reported."""
    output_bag, logs = out / "output_bag", out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    with BagReader(bag) as reader:
        topics = reader.topics
        compressed = COMPRESSED_IMAGE_TOPIC in topics and IMAGE_TOPIC not in topics
        image_topic = COMPRESSED_IMAGE_TOPIC if compressed else IMAGE_TOPIC
        frames = reader.message_count(image_topic)
    node_args = ["--ros-args", *(["-p", f"model:={model}"] if model else []), "-p", f"backend:={backend}",
                 "-p", "use_sim_time:=true",
                 "-p", f"image_transport:={'compressed' if compressed else 'raw'}", "-p", "summary_period:=0.0",
                 "-r", f"image:={IMAGE_TOPIC}", "-r", f"camera_info:={CAMERA_INFO_TOPIC}"]
    processes = []
    watcher = Watcher()
    try:
        node = Process("depth_node", executable("depth_node") + node_args, logs)
        recorder = Process("bag_record", executable("bag_record") + [
            str(output_bag), "--topics", *RECORDED, "--discovery-timeout", str(START_TIMEOUT_S)], logs)
        processes = [node, recorder]
        watcher.watch_input(image_topic, compressed)
        _wait(lambda: watcher.subscribed(image_topic) and all(watcher.subscribed(t) for t in (DEPTH, ODOM)),
              START_TIMEOUT_S, processes, "depth_node to subscribe and bag_record to subscribe to its outputs")
        player = Process("bag_play", executable("bag_play") + [
            str(bag), "--clock", "--rate", str(rate), "--wait-for-subscribers", "30", "--delay", str(preroll),
            "--topics", *[t for t in (image_topic, CAMERA_INFO_TOPIC) if t in topics]], logs)
        processes.append(player)
        if player.popen.wait(timeout=60 + preroll + 2 * frames / 30.0 / rate) != 0:
            raise RuntimeError("bag_play failed:\n" + player.tail())
        _settled(watcher, frames)
        report = dict(watcher.latest or {})
        status = {"bag_record": recorder.stop(), "depth_node": node.stop()}
        if any(status.values()):
            raise RuntimeError(f"exit status {status}:\n" + recorder.tail() + "\n" + node.tail())
    finally:
        for process in processes:
            process.stop(timeout=10.0)
        watcher.close()
    with BagReader(output_bag) as recorded:
        depth_count = recorded.message_count(DEPTH)
        arrivals = [t for _, t, _ in recorded.raw_messages([DEPTH])]  # the recorder's receive times, ns
        recorded_report = None
        for _, _, msg in recorded.messages([DIAGNOSTICS]):
            for status in msg.status:
                if status.name.endswith("depth_node: depth"):
                    recorded_report = status_values(status)
    report = recorded_report if recorded_report and recorded_report.get("frames in") == report.get("frames in") \
        else report
    number = lambda key: float(report[key]) if report.get(key) not in (None, "", "n/a") else None  # noqa: E731
    return {"frames_in_bag": frames, "frames_in": int(report.get("frames in", 0)),
            "frames_out": depth_count, "processed_share": round(depth_count / frames, 3) if frames else 0.0,
            "dropped": int(report.get("dropped (busy)", 0)), "errors": int(report.get("errors", 0)),
            "output_rate_hz": round((len(arrivals) - 1) / ((arrivals[-1] - arrivals[0]) * 1e-9), 2)
            if len(arrivals) > 1 and arrivals[-1] > arrivals[0] else 0.0,
            "latency_ms_median": number("receive→publish median (ms)"),
            "latency_ms_p95": number("receive→publish p95 (ms)"),
            "stamp_age_ms_median": number("stamp age median (ms)"), "stamp_age_ms_p95": number("stamp age p95 (ms)"),
            "network_ms_median": number("network median (ms)"),
            **dict(zip(("input_gap_ms_median", "input_gap_ms_max"), watcher.input_gaps_ms())),
            "backend": report.get("backend"), "device": report.get("device"), "model": report.get("model"),
            "rate": rate, "preroll_s": preroll, "logs": str(logs)}


def read_by_stamp(bag: Path, topics: list[str], decode) -> dict:
    """{header stamp ns: decode(msg)} for the messages of the first of `topics` that the bag has."""
    with BagReader(bag) as reader:
        topic = next((t for t in topics if t in reader.topics), None)
        if topic is None:
            return {}
        return {stamp_to_ns(m.header.stamp): decode(m) for _, _, m in reader.messages([topic])}


def side_by_side(rgb: np.ndarray, depth: np.ndarray, gt: np.ndarray | None) -> tuple[np.ndarray, tuple | None]:
    """(H, 4W, 3) BGR panel: input | depth | ground truth | Abs Rel error map (median-scaled); and
    (Abs Rel median-scaled, Abs Rel of the metric depth as published) when there is ground truth."""
    height, width = depth.shape
    rgb = cv2.resize(rgb, (width, height)) if rgb.shape[:2] != (height, width) else rgb
    panels = [cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)]
    abs_rel = None
    if gt is not None:
        gt = cv2.resize(gt, (width, height), interpolation=cv2.INTER_NEAREST) if gt.shape != depth.shape else gt
        valid = np.isfinite(gt) & (gt > 0) & np.isfinite(depth)
        low, high = np.percentile(gt[valid], (2, 98)) if valid.any() else (None, None)
        scaled, error = depth, np.full(depth.shape, np.nan, np.float32)
        if valid.any():
            errors, ratio = evaluate_depth_map(gt, depth)
            abs_rel = (errors["abs_rel"], evaluate_depth_map(gt, depth, median_scaling=False)[0]["abs_rel"])
            scaled = depth * ratio
            error[valid] = np.abs(scaled[valid] - gt[valid]) / gt[valid]
        panels += [colorize_depth(scaled, low, high), colorize_depth(gt, low, high), colorize_error(error, 0.3)]
    else:
        panels += [colorize_depth(depth)] + [np.zeros_like(panels[0])] * 2
    panel = np.hstack(panels)
    for i, label in enumerate(("input", "depth (median-scaled)", "ground truth", "|error|/gt, 0-0.3")):
        cv2.putText(panel, label, (i * width + 4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return panel, abs_rel


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """MP4 (mp4v) of BGR frames; a GIF beside it when this OpenCV build cannot write MP4."""
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if writer.isOpened():
        for frame in frames:
            writer.write(frame)
        writer.release()
        return path
    from PIL import Image as PILImage
    gif = path.with_suffix(".gif")
    images = [PILImage.fromarray(cv2.cvtColor(f, cv2.COLOR_BGR2RGB)) for f in frames]
    images[0].save(gif, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return gif


def plot_trajectory(gt: np.ndarray, odom: np.ndarray, ate: float, path: Path) -> None:
    """Top (x–z) and side (z–y) views of both trajectories in the first camera's optical frame."""
    figure, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for axis, (i, j, names) in zip(axes, ((0, 2, "x, z"), (2, 1, "z, y"))):
        axis.plot(gt[:, i] * 1e3, gt[:, j] * 1e3, "k-", label="ground truth")
        axis.plot(odom[:, i] * 1e3, odom[:, j] * 1e3, "r.-", markersize=3, label="odom (sim(3)-aligned)")
        axis.set_xlabel(f"{names.split(', ')[0]} (mm)")
        axis.set_ylabel(f"{names.split(', ')[1]} (mm)")
        axis.axis("equal")
        axis.grid(True, alpha=0.3)
    axes[0].legend()
    figure.suptitle(f"depth_node odometry vs ground truth, ATE {ate * 1e3:.2f} mm")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def score(bag: Path, output_bag: Path, out: Path, fps: float) -> dict:
    """Preview frames, video, trajectory plot and the accuracy figures of a recorded output bag."""
    images = read_by_stamp(bag, [IMAGE_TOPIC, COMPRESSED_IMAGE_TOPIC], image_from_msg)
    gt_depth = read_by_stamp(bag, [DEPTH_GT_TOPIC, COMPRESSED_DEPTH_GT_TOPIC], depth_from_msg)
    gt_pose = read_by_stamp(bag, [ODOM_GT_TOPIC], pose_from_odometry)
    depth = read_by_stamp(output_bag, [DEPTH], depth_from_msg)
    odom = read_by_stamp(output_bag, [ODOM], pose_from_odometry)
    frames_dir = out / "frames"
    shutil.rmtree(frames_dir, ignore_errors=True)
    frames_dir.mkdir(parents=True)
    panels, abs_rels = [], []
    for i, stamp in enumerate(sorted(depth)):
        panel, abs_rel = side_by_side(images[stamp], depth[stamp], gt_depth.get(stamp))
        cv2.imwrite(str(frames_dir / f"{i:04d}.png"), panel)
        panels.append(panel)
        if abs_rel is not None:
            abs_rels.append(abs_rel)
    result = {"abs_rel_median_scaled": round(float(np.mean([a[0] for a in abs_rels])), 4) if abs_rels else None,
              "abs_rel_metric": round(float(np.mean([a[1] for a in abs_rels])), 4) if abs_rels else None,
              "preview_frames": str(frames_dir)}
    if panels:
        result["video"] = str(write_video(panels, out / "preview.mp4", fps))
    stamps = [s for s in sorted(odom) if s in gt_pose]
    if len(stamps) > 2:
        gt_odom_T_cam = np.stack([gt_pose[s] for s in stamps])
        local = local_motions(np.stack([odom[s] for s in stamps]))
        gt, aligned = aligned_trajectory(gt_odom_T_cam, local)
        ate = compute_ate(gt, aligned)
        plot_trajectory(gt, aligned, ate, out / "trajectory.png")
        ratios = path_length_ratios(local_motions(gt_odom_T_cam), local)
        result.update(ate_m=round(ate, 6), odometry_path_ratio=round(float(np.median(ratios)), 3),
                      trajectory_plot=str(out / "trajectory.png"))
    return result


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="monopcc_ros.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    parser.add_argument("--bag", type=Path, help="input bag (default: the sample under bags/)")
    parser.add_argument("--model", default="", help="model file or official weights folder (default: bundled)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0, real time)")
    parser.add_argument("--backend", default="auto", help="inference backend (default auto)")
    parser.add_argument("--preroll", type=float, default=PREROLL_S, metavar="SECONDS",
                        help=f"seconds between the player's start and the bag's first frame (default {PREROLL_S:g}; "
                             "0: none)")
    return parser


def _input_pace(median_ms: float | None, longest_ms: float | None) -> str:
    """What the input frame gaps say: steady, or a burst after the player fell behind (longest > 3 periods)."""
    if median_ms is None or longest_ms is None:
        return "no input frame seen beside the node"
    if longest_ms > 3 * median_ms:
        return "the player fell behind, then sent a burst: frames lost to it are not the node's"
    return "steady input"


def targets_met(summary: dict) -> dict[str, bool]:
    """Each of TARGETS against a run's summary: {"processed_share": …, "latency_ms_p95": …}."""
    p95 = summary["latency_ms_p95"]
    return {"processed_share": summary["processed_share"] >= TARGETS["processed_share"],
            "latency_ms_p95": p95 is not None and p95 <= TARGETS["latency_ms_p95"]}


def table(summary: dict) -> str:
    """The demo's result as a short table, with the targets where there are some."""
    def met(flag):
        return "met" if flag else "MISSED"
    share, p95, ok = summary["processed_share"], summary["latency_ms_p95"], targets_met(summary)
    rows = [
        ("frames in the bag / received by the node", f"{summary['frames_in_bag']} / {summary['frames_in']}",
         "best-effort input: a frame the node's executor is too late for is replaced"),
        ("gap between input frames, median / longest", f"{summary['input_gap_ms_median']} / "
         f"{summary['input_gap_ms_max']} ms", _input_pace(summary['input_gap_ms_median'], summary['input_gap_ms_max'])),
        ("frames processed", f"{summary['frames_out']} ({share:.0%})",
         f"≥ {TARGETS['processed_share']:.0%}: {met(ok['processed_share'])}"),
        ("dropped (busy) / errors", f"{summary['dropped']} / {summary['errors']}", ""),
        ("output rate", f"{summary['output_rate_hz']} Hz", f"bag played at {summary['rate']:g}× its 30 Hz"),
        ("receive→publish median / p95", f"{summary['latency_ms_median']} / {p95} ms",
         f"p95 ≤ {TARGETS['latency_ms_p95']:g} ms: {met(ok['latency_ms_p95'])}"),
        ("stamp age median / p95 (sim time)", f"{summary['stamp_age_ms_median']} / {summary['stamp_age_ms_p95']} ms", ""),
        ("backend / device", f"{summary['backend']} / {summary['device']}", ""),
        ("Abs Rel, median-scaled / metric", f"{summary['abs_rel_median_scaled']} / {summary['abs_rel_metric']}", ""),
        ("odometry ATE (scale-aligned)", f"{summary.get('ate_m')} m", ""),
        ("odometry path ÷ true path", f"{summary.get('odometry_path_ratio')}",
         "median of 5-frame snippets; 1 where the odometry is metric"),
    ]
    width = max(len(r[0]) for r in rows)
    value_width = max(len(r[1]) for r in rows)
    return "\n".join(f"  {name:<{width}}  {value:<{value_width}}  {note}".rstrip() for name, value, note in rows)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.preroll >= 0:
        parser.error(f"--preroll must be ≥ 0 s, got {args.preroll:g}")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out = args.out
    output_bag = out / "output_bag"
    try:
        bag = args.bag or sample_bag()
        out.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(output_bag, ignore_errors=True)
        shutil.rmtree(out / "logs", ignore_errors=True)
        print(f"playing {bag} through depth_node into {output_bag} (bag_play → depth_node → bag_record, "
              "three processes) …", flush=True)
        summary = run_processes(bag, out, args.model, args.rate, args.backend, args.preroll)
    except (FileNotFoundError, ValueError, RuntimeError) as error:  # no model, bad bag, graph never came up
        print(f"demo: {error}", file=sys.stderr)
        return 2
    summary.update(score(bag, output_bag, out, fps=max(summary["output_rate_hz"], 1.0)))
    summary["output_bag"] = str(output_bag)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(table(summary))
    print(f"pictures: {summary['preview_frames']}/*.png (input | depth | ground truth | error), "
          f"{summary.get('video', '-')}, {summary.get('trajectory_plot', '-')}")
    print(f"also in {out}: output_bag/ (the recorded topics), summary.json, logs/ (each process's output)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
