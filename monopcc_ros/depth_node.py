"""`ros2 run monopcc_ros depth_node`: metric depth and camera odometry from an endoscope image stream.

Subscribes (relative names, remap them): `image` (sensor_msgs/Image; `image/compressed`, the
image_transport convention, when `image_transport` is "compressed") and `camera_info`, with sensor-data
QoS. Publishes, reliable, with the input image's header: `depth` (32FC1 metres, NaN invalid),
`depth/camera_info`, `depth/colored` (bgr8, only while subscribed), `points` (PointCloud2, only while
subscribed) and `odom` (nav_msgs/Odometry). Service `reset_odom` (std_srvs/Trigger).

The image callback only keeps the newest message; one worker thread decodes it, runs the inference
engine and publishes. A frame that arrives while the worker is busy replaces the pending one and is
counted as dropped, so the node never queues stale frames.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import cv2
import numpy as np
import rclpy
import torch
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from monopcc.data.images import ImageDecodeError
from monopcc.inference import BACKENDS, Engine, NonFiniteOutput, bundled_model_path
from monopcc.model_file import resolve_model
from monopcc.visualize import colorize_depth
from monopcc_ros import conversions as cv
from monopcc_ros.problem_log import ProblemLog

OUTPUT_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
INPUT_QOS = QoSProfile(depth=1, reliability=qos_profile_sensor_data.reliability,
                       history=qos_profile_sensor_data.history, durability=qos_profile_sensor_data.durability)
LOG_THROTTLE_S = 2.0


def _float_range(low, high):
    return {"floating_point_range": [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]}


def _int_range(low, high, step=1):
    return {"integer_range": [IntegerRange(from_value=low, to_value=high, step=step)]}


# name → (default, description, descriptor extras). Read-only ones are fixed when the engine is built.
PARAMETERS = {
    "model": ("", "exported model file (.pt) or official MonoPCC weights folder; empty = the bundled model",
              {"read_only": True}),
    "device": ("auto", "auto | cpu | cuda | cuda:N", {"read_only": True}),
    "backend": ("auto", "inference backend: " + " | ".join(BACKENDS), {"read_only": True}),
    "input_width": (0, "network input width, multiple of 32; 0 = the model's", {"read_only": True, **_int_range(0, 2048, 32)}),
    "input_height": (0, "network input height, multiple of 32; 0 = the model's", {"read_only": True, **_int_range(0, 2048, 32)}),
    "depth_unit": ("auto", "depth unit of the model: auto (from the model file) | m | mm; output is always metres",
                   {"read_only": True}),
    "image_transport": ("raw", "raw (sensor_msgs/Image on `image`) | compressed (CompressedImage on `image/compressed`)",
                        {"read_only": True}),
    "output_width": (0, "depth output width; 0 = the input image's", _int_range(0, 8192)),
    "output_height": (0, "depth output height; 0 = the input image's", _int_range(0, 8192)),
    "min_depth": (0.0, "depth below this (m) is published as NaN; 0 = no limit", _float_range(0.0, 1000.0)),
    "max_depth": (0.0, "depth above this (m) is published as NaN; 0 = no limit", _float_range(0.0, 1000.0)),
    "intrinsics": ([0.0], "normalised fx/W, fy/H, cx/W, cy/H used when no camera_info arrives; [0] = the model's", {}),
    "use_camera_info": (True, "take intrinsics from `camera_info` when it is published", {}),
    "odom_frame": ("odom", "frame_id of `odom`", {}),
    "camera_frame": ("", "child_frame_id of `odom`; empty = the image's frame_id", {}),
    "pose_scale": (1.0, "metres per PoseNet translation unit (monocular scale is unknown)", _float_range(1e-6, 1e6)),
    "publish_depth": (True, "publish `depth` and `depth/camera_info`", {}),
    "publish_colored": (True, "publish `depth/colored` while it has subscribers", {}),
    "publish_points": (True, "publish `points` while it has subscribers", {}),
    "points_rgb": (True, "colour the points with the image", {}),
    "publish_odom": (True, "run PoseNet and publish `odom`", {}),
    "max_rate": (0.0, "process at most this many frames per second; 0 = as fast as possible", _float_range(0.0, 1000.0)),
    "summary_period": (10.0, "seconds between throughput/latency summaries in the log; 0 = never",
                       _float_range(0.0, 3600.0)),
}
CHOICES = {"device": None, "backend": BACKENDS, "depth_unit": ("auto", "m", "mm"), "image_transport": ("raw", "compressed")}


def check_device(value: str) -> str | None:
    """The reason a device string is unusable, or None."""
    if value in ("auto", "cpu") or value == "cuda" or (value.startswith("cuda:") and value[5:].isdigit()):
        return None
    return f"device must be auto, cpu, cuda or cuda:N, got {value!r}"


def check_parameters(values: dict) -> str | None:
    """The reason a set of parameter values is inconsistent, or None when it is fine."""
    for name, choices in CHOICES.items():
        if name in values:
            if name == "device":
                if (reason := check_device(values[name])) is not None:
                    return reason
            elif values[name] not in choices:
                return f"{name} must be one of {', '.join(choices)}, got {values[name]!r}"
    low, high = values.get("min_depth", 0.0), values.get("max_depth", 0.0)
    if high > 0 and low >= high:
        return f"min_depth ({low}) must be below max_depth ({high})"
    if "intrinsics" in values:
        k = list(values["intrinsics"])
        if k != [0.0] and (len(k) != 4 or not all(math.isfinite(v) and v > 0 for v in k)):
            return f"intrinsics must be [fx/W, fy/H, cx/W, cy/H], four positive numbers (or [0]), got {k}"
    for kind in ("input", "output"):
        if (values.get(f"{kind}_width", 0) == 0) != (values.get(f"{kind}_height", 0) == 0):
            return f"{kind}_width and {kind}_height must both be 0 or both be set"
    return None


@dataclass
class Stats:
    """Counters and recent latencies (seconds) since start; `summary()` is what the log prints."""

    received: int = 0
    processed: int = 0
    dropped: int = 0          # replaced while the worker was busy
    rate_skipped: int = 0     # above max_rate
    errors: int = 0           # bad messages or model outputs, logged and dropped
    published: Counter = field(default_factory=Counter)  # messages out, by topic
    receive_to_publish: deque = field(default_factory=lambda: deque(maxlen=1000))
    stamp_to_publish: deque = field(default_factory=lambda: deque(maxlen=1000))
    forward: deque = field(default_factory=lambda: deque(maxlen=1000))
    overhead: deque = field(default_factory=lambda: deque(maxlen=1000))
    publish_times: deque = field(default_factory=lambda: deque(maxlen=1000))

    def output_rate(self) -> float:
        times = self.publish_times
        return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0

    def summary(self) -> str:
        def ms(values):
            if not values:
                return "-"
            median, p95 = np.percentile(np.asarray(values), (50, 95)) * 1e3
            return f"{median:.1f}/{p95:.1f} ms"
        return (f"frames in {self.received}, out {self.processed}, dropped {self.dropped} (busy), "
                f"{self.rate_skipped} (max_rate), errors {self.errors}; output {self.output_rate():.1f} Hz; "
                f"median/p95 receive→publish {ms(self.receive_to_publish)}, stamp→publish {ms(self.stamp_to_publish)}, "
                f"network {ms(self.forward)}, node overhead {ms(self.overhead)}")


def _frame_problem_kind(error: Exception) -> tuple[str, str]:
    """(kind, log severity) of what made a frame fail: bad input is a warning, anything else is a bug."""
    if isinstance(error, ImageDecodeError):
        return "image", "warning"
    if isinstance(error, NonFiniteOutput):
        return "model_output", "warning"
    if isinstance(error, ValueError):  # e.g. a camera_info that does not match the image
        return "frame", "warning"
    return "internal", "error"


class DepthNode(Node):
    """The node; see the module docstring. `stats` holds its counters and latencies."""

    def __init__(self, **kwargs):
        super().__init__("depth_node", **kwargs)
        for name, (default, description, extras) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=description, **extras))
        # rclpy ignores overrides (-p, params files) of names never declared: a misspelt one must not pass silently
        unknown = sorted(name for name in self._parameter_overrides if not self.has_parameter(name))
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; see depth_node --help")
        values = {name: self.get_parameter(name).value for name in PARAMETERS}
        if (reason := check_parameters(values)) is not None:
            raise ValueError(reason)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.stats = Stats()
        self._log = self.get_logger()
        self.problems = ProblemLog(self._log, LOG_THROTTLE_S)  # bad input by kind, one log line per kind per interval
        self._build_engine(values)
        self._camera_info = None  # (CameraInfo, its normalised K), replaced as one
        self._odom_T_cam = np.eye(4)
        self._last_stamp_ns = None
        self._last_processed = -math.inf
        self._reset_requested = False
        self._pending = None
        self._condition = threading.Condition()
        self._stopping = False

        self.depth_pub = self.create_publisher(Image, "depth", OUTPUT_QOS)
        self.info_pub = self.create_publisher(CameraInfo, "depth/camera_info", OUTPUT_QOS)
        self.colored_pub = self.create_publisher(Image, "depth/colored", OUTPUT_QOS)
        self.points_pub = self.create_publisher(PointCloud2, "points", OUTPUT_QOS)
        self.odom_pub = self.create_publisher(Odometry, "odom", OUTPUT_QOS)
        if values["image_transport"] == "compressed":
            topic = self.resolve_topic_name("image") + "/compressed"
            self.create_subscription(CompressedImage, topic, self._on_image, INPUT_QOS)
        else:
            topic = self.resolve_topic_name("image")
            self.create_subscription(Image, "image", self._on_image, INPUT_QOS)
        self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, INPUT_QOS)
        self.create_service(Trigger, "reset_odom", self._on_reset)
        if values["summary_period"] > 0:
            self.create_timer(values["summary_period"], lambda: self._log.info(self.summary()))
        self._worker = threading.Thread(target=self._work, name="depth_node_inference", daemon=True)
        self._worker.start()
        self._log.info(f"listening on {topic} ({values['image_transport']}); publishing depth, odom, points")

    # --------------------------------------------------------------------------------------------- setup
    def _build_engine(self, values: dict) -> None:
        path = values["model"] or str(bundled_model_path())
        if not values["model"]:
            self._log.info(f"no model given: using the bundled model {path}")
        device = values["device"]
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        model = resolve_model(path, device="cpu")
        settings = dict(device=device, backend=values["backend"])
        if values["input_width"] and values["input_height"]:
            settings.update(input_width=values["input_width"], input_height=values["input_height"])
        if values["depth_unit"] != "auto":
            settings["depth_unit"] = values["depth_unit"]
        self.engine = Engine.from_model(model, **settings)
        self.model = model
        self._log.info(f"model {path}: {model.depth_net_name} DepthNet, network input "
                       f"{self.engine.width}×{self.engine.height}, backend {self.engine.backend} on {self.engine.device}, "
                       f"start-up {self.engine.startup_seconds:.1f} s"
                       + (f" ({self.engine.parity})" if self.engine.parity else ""))

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        values = {name: self.get_parameter(name).value for name in PARAMETERS}
        values.update({p.name: p.value for p in parameters})
        reason = check_parameters(values)
        return SetParametersResult(successful=reason is None, reason=reason or "")

    def param(self, name: str):
        return self.get_parameter(name).value

    # ----------------------------------------------------------------------------------------- callbacks
    def _on_image(self, msg) -> None:
        """Keep only the newest message; never blocks on inference."""
        received = time.monotonic()
        with self._condition:
            self.stats.received += 1
            if self._pending is not None:
                self.stats.dropped += 1
            self._pending = (msg, received)
            self._condition.notify()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            K = cv.K_normalised_from_camera_info(msg)
        except ValueError as error:
            self.problems.report("camera_info", f"ignoring camera_info: {error}")
            return
        self._camera_info = (msg, K)

    def _on_reset(self, request, response):
        self._reset_requested = True
        response.success, response.message = True, "odometry restarts at the identity with the next frame"
        return response

    # -------------------------------------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            with self._condition:
                while self._pending is None and not self._stopping:
                    self._condition.wait()
                if self._stopping:
                    return
                msg, received = self._pending
                self._pending = None
            max_rate = self.param("max_rate")
            if max_rate > 0 and received - self._last_processed < 1.0 / max_rate:
                self.stats.rate_skipped += 1
                continue
            try:
                self._process(msg, received)
            except Exception as error:  # nothing one frame provokes may end the worker
                self.stats.errors += 1
                kind, severity = _frame_problem_kind(error)
                detail = str(error) if severity == "warning" else f"{type(error).__name__}: {error}"
                self.problems.report(kind, f"dropped frame {cv.stamp_ns(msg.header)}: {detail}", severity)

    def _intrinsics(self, height: int, width: int) -> np.ndarray:
        """Normalised K for this frame: camera_info (which must match the image), else the parameter, else the model's."""
        if self.param("use_camera_info") and self._camera_info is not None:
            info, K_normalised = self._camera_info
            if (info.height, info.width) != (height, width):
                raise ValueError(f"camera_info is {info.width}×{info.height} but the image is {width}×{height}")
            return K_normalised
        k = list(self.param("intrinsics"))
        if len(k) == 4:
            return np.array([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]])
        return self.model.K_normalised

    def _process(self, msg, received: float) -> None:
        started = time.monotonic()
        rgb = cv.rgb_from_compressed(msg) if isinstance(msg, CompressedImage) else cv.rgb_from_image(msg)
        height, width = rgb.shape[:2]
        K_normalised = self._intrinsics(height, width)
        out_size = (self.param("output_height"), self.param("output_width"))
        out_h, out_w = out_size if out_size[0] > 0 else (height, width)
        stamp = cv.stamp_ns(msg.header)
        # a stamp going backwards is a new sequence (a bag played again): start the odometry afresh
        if self._reset_requested or (self._last_stamp_ns is not None and stamp <= self._last_stamp_ns):
            self._reset_requested = False
            self.engine.reset()
            self._odom_T_cam = np.eye(4)
        prediction = self.engine.infer(rgb, output_size=(out_h, out_w), pose=self.param("publish_odom"))
        depth = prediction.depth
        low, high = self.param("min_depth"), self.param("max_depth")
        if low > 0:
            depth[depth < low] = np.nan
        if high > 0:
            depth[depth > high] = np.nan
        header = msg.header
        if self.param("publish_depth"):
            self.depth_pub.publish(cv.depth_image(depth, header))
            like = self._camera_info[0] if self._camera_info is not None else None
            self.info_pub.publish(cv.camera_info(K_normalised, out_h, out_w, header, like=like))
        if self.param("publish_colored") and self.colored_pub.get_subscription_count() > 0:
            self.colored_pub.publish(cv.bgr8_image(colorize_depth(depth), header))
            self.stats.published["depth/colored"] += 1
        if self.param("publish_points") and self.points_pub.get_subscription_count() > 0:
            colors = None
            if self.param("points_rgb"):
                colors = rgb if (out_h, out_w) == (height, width) else cv2.resize(rgb, (out_w, out_h))
            self.points_pub.publish(cv.point_cloud(depth, self._rays(K_normalised, out_h, out_w), header, colors))
            self.stats.published["points"] += 1
        if self.param("publish_odom"):
            self._publish_odom(prediction.T_prev_to_curr, header, stamp)
        self._last_stamp_ns = stamp
        published = time.monotonic()
        self._last_processed = received
        forward = prediction.timings["depth_forward"] + prediction.timings["pose_forward"]
        self.stats.processed += 1
        self.stats.publish_times.append(published)
        self.stats.receive_to_publish.append(published - received)
        self.stats.stamp_to_publish.append(time.time() - stamp * 1e-9)
        self.stats.forward.append(forward)
        self.stats.overhead.append(published - started - forward)

    def _rays(self, K_normalised: np.ndarray, height: int, width: int) -> np.ndarray:
        key = (K_normalised.tobytes(), height, width)
        if getattr(self, "_rays_key", None) != key:
            self._rays_key, self._rays_cache = key, cv.camera_rays(K_normalised, height, width)
        return self._rays_cache

    def _publish_odom(self, T_prev_to_curr: np.ndarray | None, header, stamp: int) -> None:
        """Chain odom_T_curr = odom_T_prev · (T_prev_to_curr)⁻¹, translations × pose_scale."""
        linear = angular = np.zeros(3)
        if T_prev_to_curr is not None:
            step = T_prev_to_curr.copy()
            step[:3, 3] *= self.param("pose_scale")
            prev_T_curr = np.linalg.inv(step)
            self._odom_T_cam = self._odom_T_cam @ prev_T_curr
            dt = (stamp - self._last_stamp_ns) * 1e-9 if self._last_stamp_ns is not None else 0.0
            if dt > 0:
                # the camera's velocity, expressed in the current camera frame (child_frame_id)
                linear = -step[:3, 3] / dt
                angular = Rotation.from_matrix(prev_T_curr[:3, :3]).as_rotvec() / dt
        child = self.param("camera_frame") or header.frame_id
        self.odom_pub.publish(cv.odometry(self._odom_T_cam, header, self.param("odom_frame"), child, linear, angular))

    def summary(self) -> str:
        return f"{self.stats.summary()}; bad input by kind: {self.problems.summary()}"

    def stop(self) -> None:
        """Stop the worker (after the frame in hand, if any) and wait for it briefly."""
        with self._condition:
            self._stopping = True
            self._condition.notify_all()
        self._worker.join(timeout=5.0)


def help_text() -> str:
    lines = [__doc__.strip(), "", "usage: depth_node [--ros-args -p NAME:=VALUE ... -r image:=/camera/image_raw ...]",
             "", "parameters:"]
    for name, (default, description, _) in PARAMETERS.items():
        lines.append(f"  {name} (default {default!r}): {description}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    user_args = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "-h" in user_args or "--help" in user_args:
        print(help_text())
        return 0
    rclpy.init(args=["depth_node", *argv])
    node = None
    try:
        node = DepthNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileNotFoundError, RuntimeError, ParameterException) as error:
        if not rclpy.ok():  # SIGINT/SIGTERM during start-up shut the context down under us
            return 0
        rclpy.logging.get_logger("depth_node").fatal(str(error))
        return 2
    finally:
        if node is not None:
            node.stop()
            summary = node.summary()
            node.destroy_node()  # first: after a signal its rosout publisher is dead and would complain
            rclpy.logging.get_logger("depth_node").info(summary)
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
