"""`ros2 run monopcc_ros depth_node`: metric depth and camera odometry from an endoscope image stream.

Subscribes (relative names, remap them): `image` (sensor_msgs/Image; `image/compressed`, the
image_transport convention, when `image_transport` is "compressed") and `camera_info`, with sensor-data
QoS. Publishes, reliable, with the input image's header: `depth/image_rect` (32FC1 metres, NaN invalid)
and its sibling `depth/camera_info` (the layout depth_image_proc and image_transport camera subscribers
expect), `depth/colored` (bgr8, only while subscribed), `points` (PointCloud2, only while subscribed),
`odom` (nav_msgs/Odometry), the same pose on `/tf` (`publish_tf`; where tf2_msgs is installed) and
`/diagnostics` (diagnostic_msgs/DiagnosticArray, about 1 Hz). Its own service `~/reset_odom`
(std_srvs/Trigger), e.g. `/depth_node/reset_odom`. A camera_info of another size than the images applies
scaled where its aspect is theirs (a resized stream), and is passed over with a warning where it is not.
Outside the field of view (`fov_mask`: a mask image, or "auto") the depth is NaN.

Metric scale: depth, points and odom are at the model's stored scale, or, with `scale_topic`, at the scale
measured live from the camera's recorded trajectory on that topic (`monopcc.inference.live.LiveScale`, by
`scale_method`). While the topic is silent or the camera still, the last good scale holds, else the stored one;
/diagnostics says which, the log when that changes. Poses it cannot match are refused (logged, rate-limited).

The image callback keeps the newest message; one worker thread decodes it, runs the engine and publishes. A
frame that arrives meanwhile replaces the pending one (counted as dropped): the node never queues stale frames.

SIGINT or SIGTERM stops it in order: the frame in hand published, the summary logged, the node destroyed, the
context shut down; exit 0. Further signals change nothing (under `ros2 launch` Ctrl-C reaches the node twice).

`depth_node --managed` (or `managed_depth_node`) is the same node as a managed (lifecycle) node: configure loads
the model (a failure is logged, the node stays unconfigured), activate subscribes and publishes, deactivate
stops, cleanup frees the model.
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
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from monopcc.evaluation.visualize import colorize_depth
from monopcc.inference.engine import Engine
from monopcc.inference.live import (SCALE_WINDOWS, CameraRays, LiveFieldOfView, LiveScale, OdometryChain,
                                    ScaleEstimate, frame_intrinsics, mask_depth_range, output_size, resize_colours,
                                    stamp_age, too_soon)
from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.messages import K_normalised_from_camera_info, pose_matrix, stamp_to_ns
from monopcc_ros import conversions as cv
from monopcc_ros import diagnostics
from monopcc_ros.diagnostics import Stats
from monopcc_ros.parameters import (PARAMETERS, REPORTED, SATURATION_FRAMES, SCALE, SCALE_TYPE_NAMES, STARTUP,
                                    check_change, check_depth_range, check_input_size, check_overrides, help_text)
from monopcc_ros.problem_log import ProblemLog, frame_problem_kind
from monopcc_ros.signals import StopRequest

OUTPUT_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
INPUT_QOS = QoSProfile(depth=1, reliability=qos_profile_sensor_data.reliability,
                       history=qos_profile_sensor_data.history, durability=qos_profile_sensor_data.durability)
DIAGNOSTICS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
SCALE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)  # takes reliable publishers too
SCALE_TYPES = {"odometry": Odometry, "pose_stamped": PoseStamped}
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)  # tf2_ros's for /tf
LOG_THROTTLE_S = 2.0
SIGNAL_CHECK_S = 0.1  # the spin loop looks for a stop request this often
STOP_TIMEOUT_S = 30.0  # longest wait for the frame in hand when stopping
DEPTH_TOPIC, DEPTH_INFO_TOPIC, COLORED_TOPIC = "depth/image_rect", "depth/camera_info", "depth/colored"
POINTS_TOPIC, ODOM_TOPIC, TF_TOPIC, DIAGNOSTICS_TOPIC = "points", "odom", "/tf", "/diagnostics"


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
        if (ignored := check_overrides(set(self._parameter_overrides), self.has_parameter, self._values())) is not None:
            self.get_logger().warning(ignored)
        for name, description in REPORTED.items():  # a `ros2 param dump` used as a params file has them
            self.declare_parameter(name, "", ParameterDescriptor(description=description + " (read-only)"),
                                   ignore_override=True)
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
        self.scale: LiveScale | None = None  # while scale_topic is set
        self.scale_estimate: ScaleEstimate | None = None  # the newest frame's (the stored scale without scale_topic)
        self._rays = CameraRays()
        self._intrinsics_note = None  # the last thing said about a camera_info of another size
        self._image_frame = None  # the camera: the newest image's header.frame_id
        self._scale_input = self._pending = self._worker = self._reset_service = None
        self._last_processed = -math.inf
        self._reset_requested = self._stopping = False
        self._condition = threading.Condition()
        self._input_topic = ""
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
        try:  # every ROS 2 install has tf2_msgs, the PyPI wheels do not
            from tf2_msgs.msg import TFMessage
            self._tf_message, self.tf_pub = TFMessage, self._create_output(TFMessage, TF_TOPIC, TF_QOS)
        except ImportError:
            self._tf_message = self.tf_pub = None
            if self.param("publish_tf"):
                self._log.warning("publish_tf: tf2_msgs is not installed (a ROS 2 install has it): no /tf, `odom` only")
        self.diagnostics_pub = self._create_output(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._reset_service = self.create_service(Trigger, "~/reset_odom", self._on_reset)

    def _activate(self) -> None:
        self.fov = LiveFieldOfView(self.param("fov_mask"))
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
        self.engine = self.model = self.scale_estimate = None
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
        self.scale_estimate = ScaleEstimate(self.engine.metres_per_depth, "stored")
        if topic := self.param("scale_topic"):
            method, kind = self.param("scale_method"), self.param("scale_topic_type")
            self.scale = LiveScale(self.engine.metres_per_depth, method, self.param("scale_window") or SCALE_WINDOWS[method],
                                   self.param("scale_min_motion"), self.param("scale_max_age"))
            self._scale_input = self.create_subscription(SCALE_TYPES[kind], topic, self._on_scale_pose, SCALE_QOS)
            self._log.info(f"measuring the metric scale from {self._scale_input.topic_name} ({SCALE_TYPE_NAMES[kind]}); "
                           f"the stored {self.scale_estimate.value:.4g} m per model unit until "
                           f"{self.scale.estimator.min_frames} moving frames match")

    def _stop_scale(self) -> None:
        if self._scale_input is not None:
            self.destroy_subscription(self._scale_input)
            self._scale_input = None
        self.scale = None

    def _start_timer(self, name: str, period: float) -> None:
        """(Re)start the steady-clock timer `name` with `period` s (0: none), so that summaries and
        diagnostics keep coming while a sim-time clock stands still."""
        if (timer := self._periodic.pop(name, None)) is not None:
            self.destroy_timer(timer)
        if period > 0:
            callback = self._publish_diagnostics if name == "diagnostics_period" else lambda: self._log.info(self.summary())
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
        self._model_path = str(model.path)  # a bundled model's bare name, resolved
        self._log.info(f"model {model.path}: {diagnostics.engine_summary(self.engine, model.depth_net_name)}")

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
        current = {**self._values(), **{name: self.get_parameter(name).value for name in REPORTED}}
        reason = check_change(current, {p.name: p.value for p in parameters}, engine_runs=self.engine is not None,
                              managed=self.managed, reporting=self._internal_setter == threading.get_ident())
        return SetParametersResult(successful=reason is None, reason=reason or "")

    def _after_set_parameters(self, parameters) -> None:
        """A new summary or diagnostics period, or scale setting, takes effect at once while the node is active."""
        for p in parameters:
            if p.name in ("summary_period", "diagnostics_period") and self._inputs:
                self._start_timer(p.name, p.value)
        if self._inputs and any(p.name in SCALE for p in parameters):
            self._start_scale()
        if any(p.name == "fov_mask" for p in parameters):
            self.fov = LiveFieldOfView(self.param("fov_mask"))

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
        scale = self.scale
        if self._image_frame is None or scale is None:  # no image yet: no camera frame, and no frame needs it
            return
        odometry = isinstance(msg, Odometry)
        problem = scale.add_pose(stamp_to_ns(msg.header.stamp), msg.header.frame_id,
                                 msg.child_frame_id if odometry else None,
                                 lambda: pose_matrix(msg.pose.pose if odometry else msg.pose),
                                 sorted({self._image_frame, self.param("camera_frame")} - {""}))
        if problem is not None:
            self.problems.report("scale_pose", f"refused a pose on {self._scale_input.topic_name}: {problem}")

    def _on_reset(self, request, response):
        self._reset_requested = True
        response.success, response.message = True, "odometry restarts at the identity with the next frame"
        return response

    def _publish_diagnostics(self) -> None:
        if self.engine is None:
            return
        info = {**diagnostics.engine_info(self.engine, self._model_path), **self._sizes,
                "input topic": self._input_topic, "image transport": self.param("image_transport"),
                "clock": "sim time (/clock)" if self.get_parameter("use_sim_time").value else "ROS time",
                "ignored camera_info": str(self.problems.counts["camera_info"])}
        if self.scale_estimate is not None:
            info.update(diagnostics.scale_info(self.scale_estimate, self._scale_input and self._scale_input.topic_name,
                                               self.problems.counts["scale_pose"]))
        scale = self.scale_estimate.value if self.scale_estimate is not None else self.engine.metres_per_depth
        saturation = diagnostics.range_saturation(self._saturation, self.engine.min_depth * scale,
                                                  self.engine.max_depth * scale, self.param("max_range_saturation"), info)
        limits = self._depth_limits()[1]
        status = diagnostics.diagnostic_status(
            f"{self.get_fully_qualified_name()}: depth", self.stats, time.monotonic(),
            expected_rate=self.param("expected_rate"), max_drop_share=self.param("max_drop_share"), info=info,
            settings=([limits] if limits else []) + self._scale_problems() + saturation)
        self.diagnostics_pub.publish(diagnostics.diagnostic_array(status, self.get_clock().now().to_msg()))

    def _scale_problems(self) -> list[str]:
        """What keeps scale_topic from giving poses: a publisher of another type, poses refused."""
        if self._scale_input is None or self.scale is None:
            return []
        topic = self._scale_input.topic_name
        wrong = diagnostics.scale_topic_types(topic, self.param("scale_topic_type"), SCALE_TYPE_NAMES,
                                              {i.topic_type for i in self.get_publishers_info_by_topic(topic)})
        for problem in wrong:
            self.problems.report("scale_topic", problem)
        refused = [] if self.scale.refusal is None else [f"scale_topic {topic}: poses refused ({self.scale.refusal})"]
        return wrong + refused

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
                kind, severity = frame_problem_kind(error)
                self.stats.record_error(time.monotonic(), kind)
                detail = str(error) if severity == "warning" else f"{type(error).__name__}: {error}"
                self.problems.report(kind, f"dropped frame {stamp_to_ns(msg.header.stamp)}: {detail}", severity)

    def _intrinsics(self, height: int, width: int):
        """This frame's normalised K (3, 3) and the camera_info it follows (None: it follows none); says once what
        a camera_info of another size became."""
        camera_info = self._camera_info if self.param("use_camera_info") else None
        info = None if camera_info is None else (camera_info[1], camera_info[0].width, camera_info[0].height)
        intrinsics = frame_intrinsics(height, width, self.model.K_normalised, list(self.param("intrinsics")), info)
        if intrinsics.note is not None and intrinsics.note != self._intrinsics_note:
            self._intrinsics_note = intrinsics.note
            if intrinsics.source == "camera_info scaled":  # rclpy: one severity per call site
                self._log.info(intrinsics.note)
            else:
                self._log.warning(intrinsics.note)
        return intrinsics.K_normalised, camera_info[0] if intrinsics.source.startswith("camera_info") else None

    def _depth_limits(self) -> tuple[tuple[float, float], str | None]:
        """(min_depth, max_depth) to apply, and why they are not (they contradict each other), or None."""
        if (reason := check_depth_range(self.param("min_depth"), self.param("max_depth"))) is not None:
            return (0.0, 0.0), f"{reason}: depth limits not applied until that is fixed"
        return (self.param("min_depth"), self.param("max_depth")), None

    def _process(self, msg, received: float) -> None:
        started = time.monotonic()
        rgb = cv.rgb_from_compressed(msg) if isinstance(msg, CompressedImage) else cv.rgb_from_image(msg)
        height, width = rgb.shape[:2]
        K_normalised, camera_info = self._intrinsics(height, width)
        out_h, out_w = output_size(height, width, self.param("output_width"), self.param("output_height"))
        stamp = stamp_to_ns(msg.header.stamp)
        restarts = self.odometry.restarts_at(stamp)  # e.g. a bag played again
        if self._reset_requested or restarts:
            self._reset_requested = False
            self.engine.reset()
            self.odometry.reset()
        if (live_scale := self.scale) is not None and restarts:  # one for the frame: scale_topic may change under it
            live_scale.restart()
        posenet_scale = live_scale is not None and live_scale.method == "posenet"
        prediction = self.engine.infer(rgb, output_size=(out_h, out_w), pose=self.param("publish_odom") or posenet_scale)
        self._report_audit()
        scale = self._measure_scale(live_scale, stamp, rgb, prediction, K_normalised)
        depth = prediction.depth
        if scale.value != self.engine.metres_per_depth:
            depth *= np.float32(scale.value / self.engine.metres_per_depth)
        limits, problem = self._depth_limits()
        if problem is not None:
            self._log.warning(problem, throttle_duration_sec=LOG_THROTTLE_S)
        depth = self.fov.apply(rgb, mask_depth_range(depth, *limits))
        header = msg.header
        if self.param("publish_depth"):
            self.depth_pub.publish(cv.depth_image(depth, header))
            self.info_pub.publish(cv.camera_info(K_normalised, out_h, out_w, header, like=camera_info))
        if self.param("publish_colored") and self.colored_pub.get_subscription_count() > 0:
            self.colored_pub.publish(cv.bgr8_image(colorize_depth(depth), header))
            self.stats.published[COLORED_TOPIC] += 1
        if self.param("publish_points") and self.points_pub.get_subscription_count() > 0:
            colors = resize_colours(rgb, out_h, out_w) if self.param("points_rgb") else None
            self.points_pub.publish(cv.point_cloud(depth, self._rays(K_normalised, out_h, out_w), header, colors))
            self.stats.published[POINTS_TOPIC] += 1
        odometry = self.odometry.advance(prediction.T_prev_to_curr, stamp, scale.value * self.param("pose_scale"))
        if self.param("publish_odom"):
            frame, child = self.param("odom_frame"), self.param("camera_frame") or header.frame_id
            self.odom_pub.publish(cv.odometry(odometry.odom_T_cam, header, frame, child, odometry.linear,
                                              odometry.angular))
            if self.tf_pub is not None and self.param("publish_tf"):
                self.tf_pub.publish(self._tf_message(transforms=[cv.transform(odometry.odom_T_cam, header, frame, child)]))
        published = time.monotonic()
        self._last_processed = received
        self._sizes = {"input size": f"{width}×{height}", "output size": f"{out_w}×{out_h}"}
        self._saturation.append(prediction.range_saturation)
        age = stamp_age(self.get_clock().now().nanoseconds, stamp)
        self.stats.record_processed(received, started, published, prediction.forward, age)

    def _measure_scale(self, live_scale: LiveScale | None, stamp: int, rgb: np.ndarray, prediction,
                       K_normalised: np.ndarray) -> ScaleEstimate:
        """This frame's scale (metres per model unit): from scale_topic, else the stored one; logs when its source
        changes."""
        scale_input = self._scale_input
        if live_scale is None or scale_input is None:
            return self.scale_estimate
        depth = prediction.depth / np.float32(self.engine.metres_per_depth)  # model units, before the scale
        estimate = live_scale.add_frame(stamp, rgb, depth, K_normalised, prediction.T_prev_to_curr)
        if estimate.source != self.scale_estimate.source:
            change = f"scale from {scale_input.topic_name}: {estimate.describe()}"
            if estimate.source == "estimated":  # rclpy: one severity per call site
                self._log.info(change)
            else:
                self._log.warning(change)
        self.scale_estimate = estimate
        return estimate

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
        self._deactivate()  # nothing to undo where it never activated
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    on_error = on_shutdown


def main(argv: list[str] | None = None, managed: bool = False) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    user_args = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "-h" in user_args or "--help" in user_args:
        print(help_text(__doc__))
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
