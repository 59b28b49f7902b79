"""What several benchmarks share: the sample bag and its frames, a line naming the machine, a random model
file, one depth_node process fed a live stream (`run_rate`, which reads the node's summary line,
`monopcc_ros.diagnostics.Stats.summary`), timed training steps (`time_steps`), a checkpoint's networks
(`nets_from_checkpoint`), training batches by step (`numbered_batches`), training triplets with their true
motion and depth (`true_motion_triplets`, `true_depth`) and rotation vectors (`rotation_vectors`). A library,
not a tool."""
from __future__ import annotations

import contextlib
import os
import platform
import re
import signal
import statistics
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
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import Image

from monopcc.data.bag import COMPRESSED_IMAGE_TOPIC, IMAGE_TOPIC, BagReader, image_from_msg
from monopcc.data.dataset import collate_triplets
from monopcc.data.images import encode_rgb8
from monopcc.data.spec import DataSpec, build_dataset
from monopcc.geometry import SCARED_K_NORMALISED, scale_intrinsics
from monopcc.inference.backends import cpu_supports_bf16
from monopcc.inference.model_file import export_model
from monopcc.networks import PoseNet, build_depth_net
from monopcc.training.checkpoint import load_checkpoint
from monopcc.training.trainer import (FOLLOWUP, WARMUP, Schedule, autocast_networks, build_nets,
                                      build_optimizer, learning_rates, new_ema, train_step)
from monopcc.training.config import TrainConfig
from monopcc_ros.conversions import odometry

REPO = Path(__file__).resolve().parents[1]

SAMPLE_BAG = REPO / "bags" / "synthetic_colon"


def sample_frames(bag: Path, count: int) -> list[np.ndarray]:
    with BagReader(bag) as reader:
        topic = IMAGE_TOPIC if IMAGE_TOPIC in reader.topics else COMPRESSED_IMAGE_TOPIC
        frames = []
        for _, _, msg in reader.messages([topic]):
            frames.append(image_from_msg(msg))
            if len(frames) == count:
                return frames
    return frames


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    gpu = f", GPU {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ""
    return (f"{cpu}, {os.cpu_count()} cores visible, torch threads {torch.get_num_threads()}, "
            f"bf16 CPU {'yes' if cpu_supports_bf16() else 'no'}{gpu}, torch {torch.__version__}")


SUMMARY = re.compile(
    r"frames in (\d+), out (\d+), dropped (\d+) \(busy\), (\d+) \(max_rate\), errors (\d+); output ([\d.]+) Hz; "
    r"median/p95 receive→publish \(wall clock\) ([\d.]+)/([\d.]+) ms, stamp age ([-\d.]+)/([-\d.]+) ms, "
    r"network ([\d.]+)/([\d.]+) ms, node overhead ([-\d.]+)/([-\d.]+) ms")


@contextlib.contextmanager
def client_node(name: str):
    """A node of this process on its own context, spun by a background executor; shut down on exit."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield node
    finally:
        executor.shutdown()
        spinner.join(timeout=5.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def wait_until_up(node_process: subprocess.Popen, ready, timeout: float) -> None:
    """Poll `ready()` until true; RuntimeError with the node's output if it exits or `timeout` s pass."""
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() > deadline or node_process.poll() is not None:
            output = node_process.stdout.read() if node_process.poll() is not None else ""
            raise RuntimeError("depth_node did not come up:\n" + output)
        time.sleep(0.05)


def random_model(height: int, width: int, depth_net: str = "lite") -> Path:
    """Randomly initialised networks (`depth_net` DepthNet, ResNet18 PoseNet) as a model file: speed does
    not depend on the weights."""
    torch.manual_seed(0)
    path = Path(tempfile.mkdtemp(prefix="node-latency-")) / f"{depth_net}_random.pt"
    return export_model(path, build_depth_net(depth_net), PoseNet(), depth_net_name=depth_net, depth_net_kwargs={},
                        input_height=height, input_width=width,
                        K_normalised=SCARED_K_NORMALISED, min_depth=0.1, max_depth=100.0)


def run_rate(model: Path, rate: float, seconds: float, frames, args, env: dict | None = None,
             poses: list | None = None, scale_method: str = "triangulation") -> dict:
    """One depth_node process fed `rate` Hz for `seconds` (after one second of pre-roll); `env`: the node's
    environment (default this process's). With `poses` (the camera's pose (4, 4) in metres, one per frame of
    `frames`) each frame's pose follows it on /bench/pose (nav_msgs/Odometry, the image's stamp), depth_node's
    `scale_topic`, measured by `scale_method`; "scale" in the result is the node's last log line on it."""
    command = [sys.executable, "-m", "monopcc_ros.depth_node", "--ros-args", "-p", f"model:={model}",
               "-p", "summary_period:=0.0", "-p", f"backend:={args.backend}", "-p", f"device:={args.device}",
               "-r", "image:=/bench/image", "-r", "depth/image_rect:=/bench/depth", "-r", "odom:=/bench/odom"]
    if poses is not None:
        command += ["-p", "scale_topic:=/bench/pose", "-p", f"scale_method:={scale_method}"]
    if args.input_size:
        height, width = args.input_size.split("x")
        command += ["-p", f"input_height:={height}", "-p", f"input_width:={width}"]
    node_process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
                                    env=env)
    messages = []
    for rgb in frames:
        encoding, step, data = encode_rgb8(rgb)
        messages.append(Image(height=rgb.shape[0], width=rgb.shape[1], encoding=encoding, step=step, data=data))
    arrivals = {"depth": [], "odom": []}
    with client_node("node_latency") as node:
        publisher = node.create_publisher(Image, "/bench/image", qos_profile_sensor_data)
        pose_publisher = node.create_publisher(Odometry, "/bench/pose", 100) if poses is not None else None
        node.create_subscription(Image, "/bench/depth", lambda m: arrivals["depth"].append((time.time(), m.header.stamp)),
                                 10)
        node.create_subscription(Odometry, "/bench/odom", lambda m: arrivals["odom"].append(time.time()), 10)
        # backend compile builds its kernels at start-up
        wait_until_up(node_process, lambda: publisher.get_subscription_count() and node.count_publishers("/bench/depth"),
                      600.0)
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
            if pose_publisher is not None:
                pose_publisher.publish(odometry(poses[i % len(poses)], msg.header, "odom", msg.header.frame_id))
            sent += measure_from is not None
            i += 1
        measure_to = time.time()
        time.sleep(0.5)
        node_process.send_signal(signal.SIGINT)
        output, _ = node_process.communicate(timeout=30)
    match = None
    for match in SUMMARY.finditer(output):
        pass
    if match is None:
        raise RuntimeError("no summary from depth_node:\n" + output[-3000:])
    depth_in_window = [(t, s) for t, s in arrivals["depth"] if measure_from <= t <= measure_to]
    odom_in_window = [t for t in arrivals["odom"] if measure_from <= t <= measure_to]
    stamp_to_receive = [t - (s.sec + s.nanosec * 1e-9) for t, s in depth_in_window]
    g = match.groups()
    scale_lines = [line for line in output.splitlines() if "scale from /bench/pose" in line]
    return {"scale": scale_lines[-1].split("scale from /bench/pose: ", 1)[-1] if scale_lines else "stored",
            "rate": rate, "sent": sent, "depth_hz": len(depth_in_window) / seconds, "odom_hz": len(odom_in_window) / seconds,
            "node_in": int(g[0]), "node_out": int(g[1]), "dropped": int(g[2]), "errors": int(g[4]),
            "receive_to_publish": (float(g[6]), float(g[7])), "stamp_to_publish": (float(g[8]), float(g[9])),
            "network": (float(g[10]), float(g[11])), "overhead": (float(g[12]), float(g[13])),
            "stamp_to_listener": tuple(np.percentile(np.asarray(stamp_to_receive) * 1e3, (50, 95)))
            if stamp_to_receive else (float("nan"),) * 2}


def bf16_supported(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def make_batch(batch_size: int, height: int, width: int, device="cpu", sources: int = 2) -> dict:
    """A collated training batch of seeded random frames (target + `sources`) with the SCARED K, on `device`."""
    frames = torch.rand(batch_size, 1 + sources, 3, height, width, generator=torch.Generator().manual_seed(0))
    K = scale_intrinsics(torch.tensor(SCARED_K_NORMALISED), height, width).expand(batch_size, 4, 4).contiguous()
    return {k: v.to(device) for k, v in
            {"frames": frames, "frames_aug": frames, "K": K, "inv_K": torch.linalg.inv(K)}.items()}


def time_steps(config: TrainConfig, batch: dict, phase: str, bf16: bool, warmup: int, repeats: int) -> float:
    nets = build_nets(config).to(config.device)
    modules = [nets.depth.encoder, nets.depth.decoder, nets.pose]
    handles = autocast_networks(modules, torch.device(config.device).type) if bf16 else []
    optimizer = build_optimizer(nets, config)
    ema = new_ema(nets, config) if phase == FOLLOWUP else None
    schedule = Schedule.from_config(config, 1)
    rates = learning_rates(config, schedule, 0 if phase == WARMUP else schedule.warmup_steps)
    times = []
    for i in range(warmup + repeats):
        if config.device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        train_step(nets, nets, optimizer, batch, phase, ema, rates)
        if ema is not None:
            ema.update(nets, i + 1)
        if config.device.startswith("cuda"):
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    for handle in handles:
        handle.remove()
    return statistics.median(times)


def nets_from_checkpoint(path: Path) -> tuple[torch.nn.Module, TrainConfig, int]:
    """A training checkpoint's networks (in eval mode), the config they were trained with and its step."""
    state = load_checkpoint(path)
    config = TrainConfig.from_json(state["config"])
    nets = build_nets(config)
    nets.load_state_dict(state["nets"])
    return nets.eval(), config, state["step"]


def numbered_batches(loader, steps: int):
    """(step, batch) for steps 1 … `steps`, going over `loader` again as often as needed."""
    step = 0
    while step < steps:
        for batch in loader:
            step += 1
            yield step, batch
            if step == steps:
                return


def true_motion_dataset(data: Path, config: TrainConfig):
    """The training bags of a data description, unaugmented, with ground-truth depth and the odometry's motion."""
    return build_dataset(DataSpec.from_yaml(data).train, config, augment=False, ground_truth=True, motion="odometry")


def true_motion_triplets(data: Path, config: TrainConfig, count: int, batch_size: int = 8) -> list:
    """`count` evenly spaced training triplets in batches: the collated tensors plus "T" (one (B,4,4) true
    T_target→source per source) and "depth_gt" (B,1,H,W) metres."""
    dataset = true_motion_dataset(data, config)
    items = [dataset[int(i)] for i in np.linspace(0, len(dataset) - 1, count).astype(int)]
    batches = [collate_triplets(items[start:start + batch_size]) for start in range(0, count, batch_size)]
    for batch in batches:
        batch["T"] = list(batch["T_target_to_sources"].unbind(1))
    return batches


def true_depth(batch: dict) -> torch.Tensor:
    """A `true_motion_triplets` batch's true depth (B,1,H,W) metres, invalid pixels at the batch median."""
    return batch["depth_gt"].nan_to_num(float(batch["depth_gt"].nanmedian()))


def rotation_vectors(T: torch.Tensor) -> np.ndarray:
    """(B,3) axis-angle vectors (radians) of the rotations of T (B,4,4)."""
    return Rotation.from_matrix(T[:, :3, :3].detach().double().numpy()).as_rotvec()


def rotation_agreement(true: list, predicted: list) -> dict:
    """How rotations predicted for `true_motion_triplets` agree with the truth: lists of (B,4,4) T each, paired.
    The mean angle of each (degrees) and the per-axis correlation of the axis-angle vectors."""
    true, predicted = ([rotation_vectors(T) for T in group] for group in (true, predicted))
    true, predicted = np.concatenate(true), np.concatenate(predicted)
    return {"rotation_deg": float(np.degrees(np.linalg.norm(predicted, axis=1)).mean()),
            "true_rotation_deg": float(np.degrees(np.linalg.norm(true, axis=1)).mean()),
            "axis_correlation": [float(np.corrcoef(true[:, i], predicted[:, i])[0, 1]) for i in range(3)]}
