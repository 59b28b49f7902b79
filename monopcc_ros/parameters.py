"""depth_node's parameters: name, default, description and range of each (config/depth_node.yaml and
config/depth_node_startup.yaml list every one), which are fixed at start-up, which the node reports, and the
checks that refuse unusable values with a reason."""
from __future__ import annotations

import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange
from rclpy.exceptions import NameValidationException
from rclpy.validate_topic_name import validate_topic_name

from monopcc.data.fov import FieldOfViewError, read_mask
from monopcc.inference.backends import BACKENDS
from monopcc.inference.live import SCALE_WINDOWS

SCALE_TYPE_NAMES = {"odometry": "nav_msgs/msg/Odometry", "pose_stamped": "geometry_msgs/msg/PoseStamped"}


def _float_range(low, high):
    return {"floating_point_range": [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]}


def _int_range(low, high, step=1):
    return {"integer_range": [IntegerRange(from_value=low, to_value=high, step=step)]}


SATURATION_FRAMES = 30  # frames over which /diagnostics reports the depth's share at the model's limits
# name → (default, description, descriptor extras). The user's parameters; config/depth_node.yaml lists each.
PARAMETERS = {
    "model": ("", "exported model file (.pt), a bundled model's name or an official MonoPCC weights folder; empty = the bundled model", {}),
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
    "fov_mask": ("", "the field of view depth is published inside (NaN outside): '' = the whole frame, auto = found "
                     "from the first 30 frames' dark border, or a mask image (non-zero inside)", {}),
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
                                      "triangulation (the frame's corners tracked into the one before, "
                                      "triangulated with the recorded motion, aligned with the frame's depth: "
                                      "metric depth frame by frame) | posenet (the PoseNet's translation)", {}),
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
    "publish_tf": (True, "with publish_odom, broadcast the same pose on /tf: odom_frame → the camera (needs tf2_msgs)",
                   {}),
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
           "scale_topic_type": tuple(SCALE_TYPE_NAMES), "scale_method": tuple(SCALE_WINDOWS)}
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
    if values.get("fov_mask") not in (None, "", "auto") and "fov_mask" in changed:
        try:
            read_mask(values["fov_mask"])
        except FieldOfViewError as error:
            return f"fov_mask: {error}"
    if values.get("scale_topic") and "scale_topic" in changed:
        try:
            validate_topic_name(values["scale_topic"])
        except NameValidationException as error:
            return f"scale_topic: {error}"
    return None


def check_overrides(given: set[str], declared, values: dict) -> str | None:
    """At start-up, with the names of the overrides given (-p, params files), `declared(name)` and the values:
    raises ValueError for an unknown name or an unusable value; what to say about REPORTED ones given (ignored)."""
    if unknown := sorted(name for name in given if not declared(name) and name not in REPORTED):
        raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; see depth_node --help")
    if (reason := check_parameters(values)) is not None:
        raise ValueError(reason)
    if reported := sorted(given & set(REPORTED)):
        return (f"ignoring the given {', '.join(reported)}: the node reports "
                f"{'them' if len(reported) > 1 else 'it'} once the engine is built")
    return None


def check_change(current: dict, requested: dict, engine_runs: bool, managed: bool, reporting: bool) -> str | None:
    """Why a set-parameters request {name: value} cannot be taken, or None. `current`: every parameter's value;
    `reporting`: the node itself sets the REPORTED ones. Setting a parameter to its current value is taken."""
    for name, value in requested.items():
        if current.get(name) == value:
            continue
        if name in REPORTED and not reporting:
            return f"{name} is read-only: the node reports it"
        if name in STARTUP and engine_runs:
            hint = ("deactivate and clean up the managed node, set it, configure again" if managed
                    else "restart depth_node with the new value")
            return f"{name} is read-only while the engine runs ({hint})"
    values = {name: current[name] for name in PARAMETERS} | {k: v for k, v in requested.items() if k in PARAMETERS}
    return check_parameters(values, changed=set(requested))


def check_depth_range(low: float, high: float) -> str | None:
    if high > 0 and low >= high:
        return f"min_depth ({low}) must be below max_depth ({high})"
    return None


def check_input_size(width: int, height: int) -> str | None:
    if (width == 0) != (height == 0):
        return f"input_width and input_height must both be 0 or both be set, got {width}×{height}"
    return None


def help_text(doc: str) -> str:
    """`depth_node --help`: the node's docstring `doc`, its usage and every parameter."""
    lines = [doc.strip(), "",
             "usage: depth_node [--managed] [--ros-args -p NAME:=VALUE ... -r image:=/camera/image_raw ...]",
             "", "parameters (read-only ones are fixed while the engine exists):"]
    for name, (default, description, _) in PARAMETERS.items():
        lines.append(f"  {name} (default {default!r}{', read-only' if name in STARTUP else ''}): {description}")
    for name, description in REPORTED.items():
        lines.append(f"  {name} (read-only, set by the node): {description}")
    return "\n".join(lines)
