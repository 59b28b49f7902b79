"""`ros2 run monopcc_ros depth_node`: metric depth and camera odometry from an endoscope image stream.

Subscribes (relative names, remap them): `image` (sensor_msgs/Image; `image/compressed`, the
image_transport convention, when `image_transport` is "compressed") and `camera_info`, with sensor-data
QoS. Publishes, reliable, with the input image's header: `depth/image_rect` (32FC1 metres, NaN invalid)
and its sibling `depth/camera_info` (the layout depth_image_proc and image_transport camera subscribers
expect), `depth/colored` (bgr8, only while subscribed), `points` (PointCloud2, only while subscribed),
`odom` (nav_msgs/Odometry) and `/diagnostics` (diagnostic_msgs/DiagnosticArray, about 1 Hz). Its own
service `~/reset_odom` (std_srvs/Trigger), e.g. `/depth_node/reset_odom`.

Metric scale: depth, points and odom are at the model's stored scale, or, with `scale_topic`, at the scale
measured live from the camera's recorded trajectory on that topic (nav_msgs/Odometry or
geometry_msgs/PoseStamped, `scale_topic_type`; robot kinematics with a hand-eye calibration, or a tracker):
the recorded path length ÷ the path in model units over the last `scale_window` moving frames, matched by
stamp: with `scale_method` triangulation, the two-view translation between the frames (optical flow at the
image's size) aligned with each frame's depth, which follows the depth's own scale frame by frame; with
posenet, the PoseNet's translations (cheaper, but blind to the depth's frame-to-frame scale). While
the topic is silent or the camera still, the last good scale holds, else the stored one; /diagnostics says
which, and the log says when that changes. Poses in another frame, with zero stamps or stamps that go back
are refused (logged, rate-limited).

The image callback only keeps the newest message; one worker thread decodes it, runs the inference
engine and publishes. A frame that arrives while the worker is busy replaces the pending one and is
counted as dropped, so the node never queues stale frames.

SIGINT or SIGTERM stops it in order: the frame in hand is finished and published, the summary logged, the
node destroyed, then the context shut down; exit status 0. Further signals while it stops change nothing
(under `ros2 launch`, Ctrl-C reaches the node twice: the terminal's SIGINT and the one launch forwards).

`depth_node --managed` (or the `managed_depth_node` executable) is the same node as a managed (lifecycle)
node: configure loads the model (a failure is logged and the node stays unconfigured), activate subscribes
and publishes, deactivate stops, cleanup frees the model.
"""
from __future__ import annotations

import gc
import math
import os
import sys
import threading
import time
from collections import deque

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from monopcc.data.images import ImageDecodeError
from monopcc.evaluation.visualize import colorize_depth
from monopcc.inference.backends import BACKENDS
from monopcc.inference.engine import Engine, NonFiniteOutput
from monopcc.inference.live import (SCALE_WINDOWS, OdometryChain, OdometryScale, ScaleEstimate, camera_rays,
                                    frame_intrinsics, mask_depth_range, output_size, resize_colours, stamp_age,
                                    too_soon, two_view_length)
from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.messages import K_normalised_from_camera_info, K_pixels, pose_matrix, stamp_to_ns
from monopcc_ros import conversions as cv
from monopcc_ros import diagnostics
from monopcc_ros.diagnostics import Stats
from monopcc_ros.problem_log import ProblemLog
from monopcc_ros.signals import StopRequest

OUTPUT_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
INPUT_QOS = QoSProfile(depth=1, reliability=qos_profile_sensor_data.reliability,
                       history=qos_profile_sensor_data.history, durability=qos_profile_sensor_data.durability)
DIAGNOSTICS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
SCALE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)  # takes reliable publishers too
SCALE_TYPES = {"odometry": (Odometry, "nav_msgs/msg/Odometry"), "pose_stamped": (PoseStamped, "geometry_msgs/msg/PoseStamped")}
LOG_THROTTLE_S = 2.0
SIGNAL_CHECK_S = 0.1  # the spin loop looks for a stop request this often
STOP_TIMEOUT_S = 30.0  # longest wait for the frame in hand when stopping
DEPTH_TOPIC, DEPTH_INFO_TOPIC, COLORED_TOPIC = "depth/image_rect", "depth/camera_info", "depth/colored"
POINTS_TOPIC, ODOM_TOPIC, DIAGNOSTICS_TOPIC = "points", "odom", "/diagnostics"


def _float_range(low, high):
    return {"floating_point_range": [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]}


def _int_range(low, high, step=1):
    return {"integer_range": [IntegerRange(from_value=low, to_value=high, step=step)]}


SATURATION_FRAMES = 30  # frames over which /diagnostics reports the depth's share at the model's limits
# name → (default, description, descriptor extras). The user's parameters; config/depth_node.yaml lists each.
PARAMETERS = {
    "model": ("", "exported model file (.pt) or official MonoPCC weights folder; empty = the bundled model", {}),
    "device": ("auto", "auto | cpu | cuda | cuda:N", {}),
    "backend": ("auto", "inference backend: " + " | ".join(BACKENDS), {}),
    "input_width": (0, "network input width, multiple of 32; 0 = the model's", _int_range(0, 2048, 32)),
    "input_height": (0, "network input height, multiple of 32; 0 = the model's", _int_range(0, 2048, 32)),
    "depth_unit": ("auto", "depth unit of the model: auto (from the model file) | m | mm; output is always metres", {}),
    "image_transport": ("raw", "raw (sensor_msgs/Image on `image`) | compressed (CompressedImage on `image/compressed`)",
                        {}),
    "output_width": (0, "depth output width; 0 = the input image's (its aspect ratio when only output_height is set)",
                     _int_range(0, 8192)),
    "output_height": (0, "depth output height; 0 = the input image's (its aspect ratio when only output_width is set)",
                      _int_range(0, 8192)),
    "min_depth": (0.0, "depth below this (m) is published as NaN; 0 = no limit", _float_range(0.0, 1000.0)),
    "max_depth": (0.0, "depth above this (m) is published as NaN; 0 = no limit", _float_range(0.0, 1000.0)),
    "intrinsics": ([0.0], "normalised fx/W, fy/H, cx/W, cy/H used when no camera_info arrives; [0] = the model's", {}),
    "use_camera_info": (True, "take intrinsics from `camera_info` when it is published", {}),
    "odom_frame": ("odom", "frame_id of `odom`", {}),
    "camera_frame": ("", "child_frame_id of `odom`; empty = the image's frame_id", {}),
    "pose_scale": (1.0, "factor on the odometry's translation, which is the PoseNet's at the depth's scale "
                        "(the stored one, or the one measured from scale_topic)", _float_range(1e-6, 1e6)),
    "scale_topic": ("", "the camera's pose in a fixed frame, metres (robot kinematics with a hand-eye calibration, "
                        "or a tracker), from which the metric scale of depth, points and odom is measured; "
                        "empty = the model's stored scale", {}),
    "scale_topic_type": ("odometry", "message type of scale_topic: odometry (nav_msgs/Odometry, child_frame_id the "
                                     "image's frame_id) | pose_stamped (geometry_msgs/PoseStamped of the image's camera)",
                         {}),
    "scale_method": ("triangulation", "how far the camera went in model units, against the recorded poses: "
                                      "triangulation (two-view flow aligned with the frame's depth: metric depth "
                                      "frame by frame, costs optical flow per frame) | posenet (the PoseNet's "
                                      "translation)", {}),
    "scale_window": (0, "moving frames over which the scale is measured; 0 = the method's own (triangulation "
                        f"{SCALE_WINDOWS['triangulation']}, posenet {SCALE_WINDOWS['posenet']})", _int_range(0, 600)),
    "scale_min_motion": (2e-4, "frames whose recorded translation is below this (m) are left out of the scale",
                         _float_range(0.0, 1.0)),
    "scale_max_age": (2.0, "seconds without a matched moving frame after which the last good scale holds",
                      _float_range(0.01, 3600.0)),
    "publish_depth": (True, "publish `depth/image_rect` and `depth/camera_info`", {}),
    "publish_colored": (True, "publish `depth/colored` while it has subscribers", {}),
    "publish_points": (True, "publish `points` while it has subscribers", {}),
    "points_rgb": (True, "colour the points with the image", {}),
    "publish_odom": (True, "run PoseNet and publish `odom`", {}),
    "max_rate": (0.0, "process at most this many frames per second; 0 = as fast as possible", _float_range(0.0, 1000.0)),
    "summary_period": (10.0, "seconds between throughput/latency summaries in the log; 0 = never",
                       _float_range(0.0, 3600.0)),
    "diagnostics_period": (1.0, "seconds between /diagnostics messages; 0 = none", _float_range(0.0, 3600.0)),
    "expected_rate": (0.0, "diagnostics warn when the output rate falls below this (Hz); 0 = no rate check",
                      _float_range(0.0, 1000.0)),
    "max_drop_share": (0.1, "diagnostics warn when more than this share of the frames is dropped while busy",
                       _float_range(0.0, 1.0)),
    "max_range_saturation": (0.05, "diagnostics warn when more than this share of the depth (last "
                             f"{SATURATION_FRAMES} frames) sits at the near or far limit of the model's range",
                             _float_range(0.0, 1.0)),
}
# Fixed while the engine exists: at start-up for depth_node, while configured for the managed node (which
# takes new values while unconfigured). Setting one to its current value is accepted (`ros2 param load`).
STARTUP = ("model", "device", "backend", "input_width", "input_height", "depth_unit", "image_transport")
# Set by the node itself once the engine is built, for `ros2 param get`; read-only for everyone else.
REPORTED = {"resolved_backend": "the backend the engine runs (what `backend: auto` resolved to)",
            "resolved_device": "the device the engine runs on (what `device: auto` resolved to)"}
CHOICES = {"device": None, "backend": BACKENDS, "depth_unit": ("auto", "m", "mm"), "image_transport": ("raw", "compressed"),
           "scale_topic_type": tuple(SCALE_TYPES), "scale_method": tuple(SCALE_WINDOWS)}
SCALE = ("scale_topic", "scale_topic_type", "scale_method", "scale_window", "scale_min_motion", "scale_max_age")  # restart the scale


def check_device(value: str) -> str | None:
    """The reason a device string is unusable, or None."""
    if value in ("auto", "cpu") or value == "cuda" or (value.startswith("cuda:") and value[5:].isdigit()):
        return None
    return f"device must be auto, cpu, cuda or cuda:N, got {value!r}"


def check_parameters(values: dict, changed: set | None = None) -> str | None:
    """The reason a set of parameter values is unusable, or None when it is fine.

    `changed`: the names being set in one request (None: all, at start-up). Pairs are checked against
    each other only when both are in the request, so that `ros2 param set` and `ros2 param load`, which
    set one parameter at a time, never depend on the order; the node checks the pairs where it uses them.
    """
    changed = set(values) if changed is None else set(changed)
    for name, choices in CHOICES.items():
        if name in values and name in changed:
            if name == "device":
                if (reason := check_device(values[name])) is not None:
                    return reason
            elif values[name] not in choices:
                return f"{name} must be one of {', '.join(choices)}, got {values[name]!r}"
    if {"min_depth", "max_depth"} <= changed:
        if (reason := check_depth_range(values.get("min_depth", 0.0), values.get("max_depth", 0.0))) is not None:
            return reason
    if "intrinsics" in values and "intrinsics" in changed:
        k = list(values["intrinsics"])
        if k != [0.0] and (len(k) != 4 or not all(math.isfinite(v) and v > 0 for v in k)):
            return f"intrinsics must be [fx/W, fy/H, cx/W, cy/H], four positive numbers (or [0]), got {k}"
    if values.get("scale_topic") and "scale_topic" in changed:
        try:
            validate_topic_name(values["scale_topic"])
        except NameValidationException as error:
            return f"scale_topic: {error}"
    return None


def check_depth_range(low: float, high: float) -> str | None:
    if high > 0 and low >= high:
        return f"min_depth ({low}) must be below max_depth ({high})"
    return None


def check_input_size(width: int, height: int) -> str | None:
    if (width == 0) != (height == 0):
        return f"input_width and input_height must both be 0 or both be set, got {width}×{height}"
    return None


def _frame_problem_kind(error: Exception) -> tuple[str, str]:
    """(kind, log severity) of what made a frame fail: bad input is a warning, anything else is a bug."""
    if isinstance(error, ImageDecodeError):
        return "image", "warning"
    if isinstance(error, NonFiniteOutput):
        return "model_output", "warning"
    if isinstance(error, ValueError):  # e.g. a camera_info that does not match the image
        return "frame", "warning"
    return "internal", "error"


class DepthNodeCore:
    """Everything depth_node does, for a `Node` (DepthNode) or a `LifecycleNode` (ManagedDepthNode).

    `_setup` declares the parameters; `_configure` builds the engine, publishers and service; `_activate`
    subscribes and starts the worker and timers; `_deactivate` and `_cleanup` undo them in turn.
    """

    def _setup(self) -> None:
        for name, (default, description, extras) in PARAMETERS.items():
            if name in STARTUP:
                description += " (read-only while the engine exists)"
            self.declare_parameter(name, default, ParameterDescriptor(description=description, **extras))
        # rclpy ignores overrides (-p, params files) of names never declared: a misspelt one must not pass silently
        given = set(self._parameter_overrides)
        unknown = sorted(name for name in given if not self.has_parameter(name) and name not in REPORTED)
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; see depth_node --help")
        for name, description in REPORTED.items():  # a `ros2 param dump` used as a params file has them
            self.declare_parameter(name, "", ParameterDescriptor(description=description + " (read-only)"),
                                   ignore_override=True)
        if reported := sorted(given & set(REPORTED)):
            self.get_logger().warning(f"ignoring the given {', '.join(reported)}: the node reports "
                                      f"{'them' if len(reported) > 1 else 'it'} once the engine is built")
        if (reason := check_parameters(self._values())) is not None:
            raise ValueError(reason)
        self._internal_setter = None  # thread that may set REPORTED parameters
        self._audit_logged = False  # whether the engine's audit has been logged since it decided
        self.engine = self.model = None
        self._inputs, self._periodic, self._outputs = [], {}, []
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.stats = Stats()
        self._log = self.get_logger()
        self.problems = ProblemLog(self._log, LOG_THROTTLE_S)  # bad input by kind, one log line per kind per interval
        self._camera_info = None  # (CameraInfo, its normalised K), replaced as one
        self.odometry = OdometryChain()
        self.scale: OdometryScale | None = None  # built with the engine, whose stored scale it falls back to
        self.scale_estimate: ScaleEstimate | None = None  # the newest frame's
        self._scale_lock = threading.Lock()  # the executor adds poses, the worker motions
        self._scale_input = None
        self._scale_fixed_frame = None  # header.frame_id of the first pose accepted
        self._scale_refusal = None  # why the newest pose was refused, until one is accepted
        self._image_frame = None  # the camera: the newest image's header.frame_id
        self._last_processed = -math.inf
        self._reset_requested = False
        self._pending = None
        self._condition = threading.Condition()
        self._stopping = False
        self._worker = None
        self._input_topic = ""
        self._reset_service = None
        self._sizes = {"input size": "-", "output size": "-"}
        self._saturation = deque(maxlen=SATURATION_FRAMES)  # (near, far) shares of the newest frames
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)

    def _values(self) -> dict:
        return {name: self.get_parameter(name).value for name in PARAMETERS}

    def param(self, name: str):
        return self.get_parameter(name).value

    # --------------------------------------------------------------------------------------- transitions
    def _configure(self) -> None:
        """Build the engine (ValueError/FileNotFoundError/RuntimeError name what is wrong) and the outputs."""
        values = self._values()
        if (reason := check_input_size(values["input_width"], values["input_height"])) is not None:
            raise ValueError(reason)
        self._build_engine(values)
        self._report_engine()
        self.depth_pub = self._create_output(Image, DEPTH_TOPIC)
        self.info_pub = self._create_output(CameraInfo, DEPTH_INFO_TOPIC)
        self.colored_pub = self._create_output(Image, COLORED_TOPIC)
        self.points_pub = self._create_output(PointCloud2, POINTS_TOPIC)
        self.odom_pub = self._create_output(Odometry, ODOM_TOPIC)
        self.diagnostics_pub = self._create_output(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._reset_service = self.create_service(Trigger, "~/reset_odom", self._on_reset)

    def _activate(self) -> None:
        self.stats.restart_window()
        self._start_scale()
        self._stopping = False
        self._worker = threading.Thread(target=self._work, name="depth_node_inference", daemon=True)
        self._worker.start()
        if self.param("image_transport") == "compressed":
            topic = self.resolve_topic_name("image") + "/compressed"
            self._inputs.append(self.create_subscription(CompressedImage, topic, self._on_image, INPUT_QOS))
        else:
            topic = self.resolve_topic_name("image")
            self._inputs.append(self.create_subscription(Image, "image", self._on_image, INPUT_QOS))
        self._inputs.append(self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, INPUT_QOS))
        self._input_topic = topic
        for name in ("summary_period", "diagnostics_period"):
            self._start_timer(name, self.param(name))
        self._log.info(f"listening on {topic} ({self.param('image_transport')}); publishing "
                       f"{self.depth_pub.topic_name}, {self.info_pub.topic_name}, {self.odom_pub.topic_name}")

    def _deactivate(self) -> None:
        for subscription in self._inputs:
            self.destroy_subscription(subscription)
        self._inputs.clear()
        self._stop_scale()
        for name in list(self._periodic):
            self._start_timer(name, 0.0)
        self.stop()
        with self._condition:
            self._pending = None

    def _cleanup(self) -> None:
        for publisher in self._outputs:
            self._destroy_output(publisher)
        self._outputs.clear()
        if self._reset_service is not None:
            self.destroy_service(self._reset_service)
            self._reset_service = None
        self.engine = self.model = self.scale = self.scale_estimate = None
        self._camera_info = None
        self.odometry.reset()
        gc.collect()
        if torch.cuda.is_available():
            torch.cuda.empty_cache()

    def _create_output(self, msg_type, topic, qos=OUTPUT_QOS):
        publisher = self.create_publisher(msg_type, topic, qos)
        self._outputs.append(publisher)
        return publisher

    def _destroy_output(self, publisher) -> None:
        self.destroy_publisher(publisher)

    def _start_scale(self) -> None:
        """(Re)subscribe to scale_topic and measure the scale afresh, starting from the stored one."""
        self._stop_scale()
        window = self.param("scale_window") or SCALE_WINDOWS[self.param("scale_method")]
        self._scale_previous = None  # (stamp, RGB) of the last frame, for the two-view translation
        with self._scale_lock:
            self.scale = OdometryScale(self.engine.metres_per_depth, window=window, min_frames=min(5, window),
                                       min_motion=self.param("scale_min_motion"), max_age_s=self.param("scale_max_age"))
            self.scale_estimate = self.scale.stored
            self._scale_fixed_frame = self._scale_refusal = None
        if topic := self.param("scale_topic"):
            kind = self.param("scale_topic_type")
            self._scale_input = self.create_subscription(SCALE_TYPES[kind][0], topic, self._on_scale_pose, SCALE_QOS)
            self._log.info(f"measuring the metric scale from {self._scale_input.topic_name} ({SCALE_TYPES[kind][1]}); "
                           f"the stored {self.scale.stored.value:.4g} m per model unit until "
                           f"{self.scale.min_frames} moving frames match")

    def _stop_scale(self) -> None:
        if self._scale_input is not None:
            self.destroy_subscription(self._scale_input)
            self._scale_input = None

    def _start_timer(self, name: str, period: float) -> None:
        """(Re)start the steady-clock timer `name` with `period` s (0: none), so that summaries and
        diagnostics keep coming while a sim-time clock stands still."""
        if (timer := self._periodic.pop(name, None)) is not None:
            self.destroy_timer(timer)
        if period > 0:
            callback = self._log_summary if name == "summary_period" else self._publish_diagnostics
            self._periodic[name] = self.create_timer(period, callback, clock=self._steady)

    def _build_engine(self, values: dict) -> None:
        path = values["model"] or str(bundled_model_path())
        if not values["model"]:
            self._log.info(f"no model given: using the bundled model {path}")
        model = resolve_model(path, device="cpu")
        settings = dict(device=values["device"], backend=values["backend"])
        if values["input_width"] and values["input_height"]:
            settings.update(input_width=values["input_width"], input_height=values["input_height"])
        if values["depth_unit"] != "auto":
            settings["depth_unit"] = values["depth_unit"]
        self.engine = Engine.from_model(model, **settings)
        self.model = model
        self._model_path = path
        self._log.info(f"model {path}: {model.depth_net_name} DepthNet, network input "
                       f"{self.engine.width}×{self.engine.height}, backend {self.engine.backend} on {self.engine.device}, "
                       f"start-up {self.engine.startup_seconds:.1f} s"
                       + (f" ({self.engine.parity})" if self.engine.parity else "")
                       + (f"; {self.engine.race}" if self.engine.race else "")
                       + (f"; its depth audited on real frames against {self.engine.audit.against}'s"
                          if self.engine.audit else ""))

    def _report_engine(self) -> None:
        """Set the REPORTED parameters to what the engine runs."""
        self._internal_setter = threading.get_ident()
        try:
            self.set_parameters([Parameter("resolved_backend", value=str(self.engine.backend)),
                                 Parameter("resolved_device", value=str(self.engine.device))])
        finally:
            self._internal_setter = None

    def _report_audit(self) -> None:
        """A lossy backend's audit in the log: once when it first decides, and when it refuses (the engine then
        runs its twin, which the REPORTED parameters then say)."""
        audit = self.engine.audit
        if audit is None:
            return
        if self.engine.backend != self.get_parameter("resolved_backend").value:
            self._log.warning(str(audit))
            self._report_engine()
        elif audit.decided and not self._audit_logged:
            self._log.info(str(audit))
        self._audit_logged = audit.decided

    # -------------------------------------------------------------------------------------- parameters
    def _on_set_parameters(self, parameters) -> SetParametersResult:
        current = {p.name: self.get_parameter(p.name).value for p in parameters if self.has_parameter(p.name)}
        for p in parameters:
            unchanged = current.get(p.name) == p.value
            if p.name in REPORTED and not unchanged and self._internal_setter != threading.get_ident():
                return SetParametersResult(successful=False, reason=f"{p.name} is read-only: the node reports it")
            if p.name in STARTUP and self.engine is not None and not unchanged:
                hint = ("deactivate and clean up the managed node, set it, configure again" if self.managed
                        else "restart depth_node with the new value")
                return SetParametersResult(successful=False,
                                           reason=f"{p.name} is read-only while the engine runs ({hint})")
        values = self._values()
        values.update({p.name: p.value for p in parameters if p.name in PARAMETERS})
        reason = check_parameters(values, changed={p.name for p in parameters})
        return SetParametersResult(successful=reason is None, reason=reason or "")

    def _after_set_parameters(self, parameters) -> None:
        """A new summary or diagnostics period, or scale setting, takes effect at once while the node is active."""
        for p in parameters:
            if p.name in ("summary_period", "diagnostics_period") and self._inputs:
                self._start_timer(p.name, p.value)
        if self._inputs and any(p.name in SCALE for p in parameters):
            self._start_scale()

    # ----------------------------------------------------------------------------------------- callbacks
    def _on_image(self, msg) -> None:
        """Keep only the newest message; never blocks on inference."""
        received = time.monotonic()
        self._image_frame = msg.header.frame_id
        with self._condition:
            self.stats.record_received(received, replaced_pending=self._pending is not None)
            self._pending = (msg, received)
            self._condition.notify()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            K = K_normalised_from_camera_info(msg)
        except ValueError as error:
            self.problems.report("camera_info", f"ignoring camera_info: {error}")
            return
        self._camera_info = (msg, K)

    def _on_scale_pose(self, msg) -> None:
        """One recorded pose of the camera for the scale; refused (logged, rate-limited) unless it can be matched."""
        if self._image_frame is None:  # no image yet: the camera's frame is unknown, and no frame needs the pose
            return
        problem = self._scale_pose_problem(msg)
        if problem is None:
            try:
                with self._scale_lock:
                    self.scale.add_pose(stamp_to_ns(msg.header.stamp),
                                        pose_matrix(msg.pose.pose if isinstance(msg, Odometry) else msg.pose))
            except ValueError as error:  # stamps that go back, a pose that is no rigid transform
                problem = str(error)
        if problem is None:
            self._scale_fixed_frame, self._scale_refusal = msg.header.frame_id, None
            return
        self._scale_refusal = problem
        self.problems.report("scale_pose", f"refused a pose on {self._scale_input.topic_name}: {problem}")

    def _scale_pose_problem(self, msg) -> str | None:
        """Why a scale pose cannot be the camera's in the stream's fixed frame, at a usable stamp, or None."""
        if msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
            return "zero stamp: the poses' stamps must match the images'"
        fixed = msg.header.frame_id
        if not fixed:
            return "empty header.frame_id: the pose must be in a fixed frame"
        if self._scale_fixed_frame is not None and fixed != self._scale_fixed_frame:
            return f"header.frame_id changed from {self._scale_fixed_frame!r} to {fixed!r}: one fixed frame only"
        cameras = sorted({self._image_frame, self.param("camera_frame")} - {""})
        if isinstance(msg, Odometry) and msg.child_frame_id not in cameras:
            return (f"child_frame_id {msg.child_frame_id!r} is not the camera's frame "
                    f"{' or '.join(map(repr, cameras))} (the image's header.frame_id or camera_frame)")
        return None

    def _on_reset(self, request, response):
        self._reset_requested = True
        response.success, response.message = True, "odometry restarts at the identity with the next frame"
        return response

    def _log_summary(self) -> None:
        self._log.info(self.summary())

    def _publish_diagnostics(self) -> None:
        if self.engine is None:
            return
        info = {"backend": str(self.engine.backend), "device": str(self.engine.device), "model": str(self._model_path),
                "network input": f"{self.engine.width}×{self.engine.height}", **self._sizes,
                "input topic": self._input_topic, "image transport": self.param("image_transport"),
                "clock": "sim time (/clock)" if self.get_parameter("use_sim_time").value else "ROS time",
                "ignored camera_info": str(self.problems.counts["camera_info"]),
                "backend race": str(self.engine.race or "none (backend named)")}
        if self.engine.audit is not None:
            info["backend audit"] = str(self.engine.audit)
        estimate = self.scale_estimate
        if estimate is not None:
            info.update({"scale (m per model unit)": f"{estimate.value:.6g}", "scale source": estimate.source,
                         "scale frames used": str(estimate.frames_used),
                         "scale age (s)": "" if estimate.age_s is None else f"{estimate.age_s:.2f}",
                         "scale topic": self._scale_input.topic_name if self._scale_input else "none (stored scale)",
                         "refused scale poses": str(self.problems.counts["scale_pose"])})
        saturation = self._range_saturation(info)
        limits = self._depth_limits_problem()
        status = diagnostics.diagnostic_status(
            f"{self.get_fully_qualified_name()}: depth", self.stats, time.monotonic(),
            expected_rate=self.param("expected_rate"), max_drop_share=self.param("max_drop_share"), info=info,
            settings=([limits] if limits else []) + self._scale_problems() + saturation)
        self.diagnostics_pub.publish(diagnostics.diagnostic_array(status, self.get_clock().now().to_msg()))

    def _range_saturation(self, info: dict) -> list[str]:
        """Adds the model's depth range (m, at the current scale) and the newest frames' shares at its two ends to
        `info`; returns the warnings for shares above max_range_saturation (the scene is out of the model's range)."""
        scale = self.scale_estimate.value if self.scale_estimate is not None else self.engine.metres_per_depth
        low, high = self.engine.min_depth * scale, self.engine.max_depth * scale
        shares = np.mean(self._saturation, axis=0) if self._saturation else np.zeros(2)
        info.update({"model depth range (m)": f"{low:.4g}–{high:.4g}",
                     "range saturation near": f"{shares[0]:.3f}", "range saturation far": f"{shares[1]:.3f}"})
        limit = self.param("max_range_saturation")
        return [f"{share:.0%} of the depth at the model's {end} limit ({value * 1e3:.3g} mm) over the last "
                f"{len(self._saturation)} frames: the scene is {beyond} than the model can express"
                for share, end, value, beyond in ((shares[0], "near", low, "nearer"), (shares[1], "far", high, "farther"))
                if share > limit]

    def _scale_problems(self) -> list[str]:
        """What keeps scale_topic from giving poses: a publisher of another type, poses refused."""
        if self._scale_input is None:
            return []
        topic, kind = self._scale_input.topic_name, self.param("scale_topic_type")
        expected = SCALE_TYPES[kind][1]
        problems = [f"scale_topic {topic} is published as {other}, not {expected} (scale_topic_type {kind})"
                    for other in sorted({i.topic_type for i in self.get_publishers_info_by_topic(topic)} - {expected})]
        for problem in problems:
            self.problems.report("scale_topic", problem)
        if self._scale_refusal is not None:
            problems.append(f"scale_topic {topic}: poses refused ({self._scale_refusal})")
        return problems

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
            if too_soon(received, self._last_processed, self.param("max_rate")):
                self.stats.record_rate_skipped()
                continue
            try:
                self._process(msg, received)
            except Exception as error:  # nothing one frame provokes may end the worker
                if self._stopping:  # the outputs are going away under the frame in hand
                    return
                kind, severity = _frame_problem_kind(error)
                self.stats.record_error(time.monotonic(), kind)
                detail = str(error) if severity == "warning" else f"{type(error).__name__}: {error}"
                self.problems.report(kind, f"dropped frame {stamp_to_ns(msg.header.stamp)}: {detail}", severity)

    def _intrinsics(self, height: int, width: int) -> np.ndarray:
        """Normalised K for this frame: camera_info (which must match the image), else the parameter, else the model's."""
        camera_info = None
        if self.param("use_camera_info") and self._camera_info is not None:
            info, K_normalised = self._camera_info
            camera_info = (K_normalised, info.width, info.height)
        return frame_intrinsics(height, width, self.model.K_normalised, list(self.param("intrinsics")), camera_info)

    def _depth_limits_problem(self) -> str | None:
        """Why min_depth/max_depth are not applied (they contradict each other), or None."""
        reason = check_depth_range(self.param("min_depth"), self.param("max_depth"))
        return None if reason is None else f"{reason}: depth limits not applied until that is fixed"

    def _depth_limits(self) -> tuple[float, float]:
        if (problem := self._depth_limits_problem()) is not None:
            self._log.warning(problem, throttle_duration_sec=LOG_THROTTLE_S)
            return 0.0, 0.0
        return self.param("min_depth"), self.param("max_depth")

    def _process(self, msg, received: float) -> None:
        started = time.monotonic()
        rgb = cv.rgb_from_compressed(msg) if isinstance(msg, CompressedImage) else cv.rgb_from_image(msg)
        height, width = rgb.shape[:2]
        K_normalised = self._intrinsics(height, width)
        out_h, out_w = output_size(height, width, self.param("output_width"), self.param("output_height"))
        stamp = stamp_to_ns(msg.header.stamp)
        restarts = self.odometry.restarts_at(stamp)  # e.g. a bag played again
        if self._reset_requested or restarts:
            self._reset_requested = False
            self.engine.reset()
            self.odometry.reset()
        if restarts:
            with self._scale_lock:
                self.scale.reset()
            self._scale_previous = None
        previous_stamp = self.odometry.last_stamp_ns
        posenet_scale = self._scale_input is not None and self.param("scale_method") == "posenet"
        prediction = self.engine.infer(rgb, output_size=(out_h, out_w), pose=self.param("publish_odom") or posenet_scale)
        self._report_audit()
        scale = self._measure_scale(previous_stamp, stamp, self._travelled(stamp, rgb, prediction, K_normalised))
        depth = prediction.depth
        if scale.value != self.engine.metres_per_depth:
            depth *= np.float32(scale.value / self.engine.metres_per_depth)
        depth = mask_depth_range(depth, *self._depth_limits())
        header = msg.header
        if self.param("publish_depth"):
            self.depth_pub.publish(cv.depth_image(depth, header))
            like = self._camera_info[0] if self._camera_info is not None else None
            self.info_pub.publish(cv.camera_info(K_normalised, out_h, out_w, header, like=like))
        if self.param("publish_colored") and self.colored_pub.get_subscription_count() > 0:
            self.colored_pub.publish(cv.bgr8_image(colorize_depth(depth), header))
            self.stats.published[COLORED_TOPIC] += 1
        if self.param("publish_points") and self.points_pub.get_subscription_count() > 0:
            colors = resize_colours(rgb, out_h, out_w) if self.param("points_rgb") else None
            self.points_pub.publish(cv.point_cloud(depth, self._rays(K_normalised, out_h, out_w), header, colors))
            self.stats.published[POINTS_TOPIC] += 1
        odometry = self.odometry.advance(prediction.T_prev_to_curr, stamp, scale.value * self.param("pose_scale"))
        if self.param("publish_odom"):
            child = self.param("camera_frame") or header.frame_id
            self.odom_pub.publish(cv.odometry(odometry.odom_T_cam, header, self.param("odom_frame"), child,
                                              odometry.linear, odometry.angular))
        published = time.monotonic()
        self._last_processed = received
        self._sizes = {"input size": f"{width}×{height}", "output size": f"{out_w}×{out_h}"}
        self._saturation.append(prediction.range_saturation)
        age = stamp_age(self.get_clock().now().nanoseconds, stamp)
        self.stats.record_processed(received, started, published, prediction.forward, age)

    def _travelled(self, stamp: int, rgb: np.ndarray, prediction, K_normalised: np.ndarray) -> float | None:
        """How far the camera went since the previous frame in model units, by scale_method (before the scale is
        applied to `prediction`); None when there is no scale_topic or no usable measure."""
        if self._scale_input is None:
            return None
        if self.param("scale_method") == "posenet":
            T = prediction.T_prev_to_curr
            return None if T is None else float(np.linalg.norm(T[:3, 3]))
        previous, self._scale_previous = self._scale_previous, (stamp, rgb)
        if previous is None or previous[1].shape != rgb.shape:
            return None
        return two_view_length(rgb, previous[1], K_pixels(K_normalised, *rgb.shape[:2]),
                               prediction.depth / np.float32(self.engine.metres_per_depth))

    def _measure_scale(self, previous_stamp: int | None, stamp: int, travelled: float | None) -> ScaleEstimate:
        """This frame's scale (metres per model unit), with `travelled` (model units) since `previous_stamp`
        added; logs when its source changes."""
        with self._scale_lock:
            if travelled is not None and previous_stamp is not None:
                self.scale.add_length(previous_stamp, stamp, travelled)
            estimate = self.scale.estimate(stamp)
        scale_input = self._scale_input
        if scale_input is not None and estimate.source != self.scale_estimate.source:
            topic = scale_input.topic_name
            if estimate.source == "estimated":
                self._log.info(f"scale from {topic}: estimated, {estimate.value:.4g} m per model unit over "
                               f"{estimate.frames_used} moving frames")
            elif estimate.source == "last good":
                self._log.warning(f"scale from {topic}: no moving frame matched for {estimate.age_s:.1f} s (topic "
                                  f"silent or camera still): holding the last good {estimate.value:.4g} m per model unit")
            else:
                self._log.warning(f"scale from {topic}: none measured yet (a new sequence): the stored "
                                  f"{estimate.value:.4g} m per model unit")
        self.scale_estimate = estimate
        return estimate

    def _rays(self, K_normalised: np.ndarray, height: int, width: int) -> np.ndarray:
        key = (K_normalised.tobytes(), height, width)
        if getattr(self, "_rays_key", None) != key:
            self._rays_key, self._rays_cache = key, camera_rays(K_normalised, height, width)
        return self._rays_cache

    def summary(self) -> str:
        return f"{self.stats.summary()}; bad input by kind: {self.problems.summary()}"

    def stop(self) -> None:
        """Stop the worker after the frame in hand, if any, and wait for it."""
        with self._condition:
            self._stopping = True
            self._condition.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=STOP_TIMEOUT_S)
            if self._worker.is_alive():
                self._log.warning(f"the frame in hand did not finish in {STOP_TIMEOUT_S:g} s; stopping without it")


class DepthNode(DepthNodeCore, Node):
    """The node, configured and running from construction; see the module docstring."""

    managed = False

    def __init__(self, **kwargs):
        Node.__init__(self, "depth_node", **kwargs)
        self._setup()
        self._configure()
        self._activate()


class ManagedDepthNode(DepthNodeCore, LifecycleNode):
    """The same node as a managed (lifecycle) node: it starts unconfigured."""

    managed = True

    def __init__(self, **kwargs):
        LifecycleNode.__init__(self, "depth_node", **kwargs)
        self._setup()

    def _create_output(self, msg_type, topic, qos=OUTPUT_QOS):
        publisher = self.create_lifecycle_publisher(msg_type, topic, qos)
        self._outputs.append(publisher)
        return publisher

    def _destroy_output(self, publisher) -> None:
        self.destroy_lifecycle_publisher(publisher)

    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self._configure()
        except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
            self._log.error(f"configure failed: {error}")
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        self._log.info("configured: model loaded; activate to process frames")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        result = super().on_activate(state)  # enables the lifecycle publishers
        if result == TransitionCallbackReturn.SUCCESS:
            self._activate()
        return result

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._deactivate()
        self._log.info(f"deactivated: {self.summary()}")
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._cleanup()
        self._log.info("cleaned up: model released")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        if self._inputs:
            self._deactivate()
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS


def help_text() -> str:
    lines = [__doc__.strip(), "",
             "usage: depth_node [--managed] [--ros-args -p NAME:=VALUE ... -r image:=/camera/image_raw ...]",
             "", "parameters (read-only ones are fixed while the engine exists):"]
    for name, (default, description, _) in PARAMETERS.items():
        lines.append(f"  {name} (default {default!r}{', read-only' if name in STARTUP else ''}): {description}")
    for name, description in REPORTED.items():
        lines.append(f"  {name} (read-only, set by the node): {description}")
    return "\n".join(lines)


def main(argv: list[str] | None = None, managed: bool = False) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    user_args = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "-h" in user_args or "--help" in user_args:
        print(help_text())
        return 0
    if "--managed" in user_args:
        managed = True
        argv.remove("--managed")
    stop = StopRequest()
    node = None
    try:
        try:
            rclpy.init(args=["depth_node", *argv], signal_handler_options=SignalHandlerOptions.NO)
        except RuntimeError as error:  # rcl's own argument errors (RCLError), e.g. `-p name:=` without a value
            print(f"depth_node: bad command line: {error}", file=sys.stderr)
            return 2
        node = ManagedDepthNode() if managed else DepthNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        stop.spinning = True
        while not stop.requested:
            executor.spin_once(timeout_sec=SIGNAL_CHECK_S)
    except KeyboardInterrupt:  # a signal during start-up
        pass
    except (ValueError, FileNotFoundError, RuntimeError, ParameterException) as error:
        rclpy.logging.get_logger("depth_node").fatal(str(error))
        return 2
    finally:
        if node is not None:  # in this order, so that the last frame and the summary still reach their topics
            node.stop()
            node.get_logger().info(node.summary())
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def managed_main(argv: list[str] | None = None) -> int:
    return main(argv, managed=True)


def exit_at_once(status: int) -> None:
    """End the process with `status` once `main` has stopped the node and shut the context down, skipping
    the interpreter's teardown: collecting torch's heap takes seconds on a loaded machine, longer than the
    5 s that `ros2 launch` waits after SIGINT before it sends SIGTERM."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


if __name__ == "__main__":
    exit_at_once(main())
