"""The arithmetic of a live stream around the engine: which intrinsics a frame gets, the output size, the
depth range, rays and points, and the odometry chained from frame-to-frame motion. Pure NumPy; the ROS
node only decodes, calls these and publishes.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from monopcc.data.fov import FieldOfViewError, detect_mask, read_mask, resized_mask
from monopcc.data.two_view import grey_levels, sampson_distance, tracked_corners, triangulated_points
from monopcc.messages import NS_PER_S, K_pixels
from monopcc.geometry import triangulation_scale


def too_soon(now: float, last: float, max_rate: float) -> bool:
    """True when a frame at `now` (seconds) would exceed `max_rate` frames per second after the last one
    processed at `last`; a `max_rate` of 0 is no limit."""
    return max_rate > 0 and now - last < 1.0 / max_rate


def stamp_age(now_ns: int, stamp_ns: int) -> float:
    """Seconds from a header stamp to `now_ns` on the same clock (negative for a stamp in the future)."""
    return (now_ns - stamp_ns) / NS_PER_S


ASPECT_TOLERANCE = 0.01  # relative: a camera_info whose width ÷ height is this close describes a resized image


@dataclass(frozen=True)
class FrameIntrinsics:
    """A frame's (3, 3) normalised K and where it comes from: "camera_info", "camera_info scaled" (a camera_info
    of another size, same aspect: a resized image), "parameter" or "model"; `note` says once why a camera_info
    of another size was scaled or passed over (None otherwise)."""

    K_normalised: np.ndarray
    source: str
    note: str | None = None


def frame_intrinsics(height: int, width: int, model_K: np.ndarray, parameter: list[float] | None = None,
                     camera_info: tuple[np.ndarray, int, int] | None = None) -> FrameIntrinsics:
    """The intrinsics of a (height, width) frame: the camera's `camera_info` (normalised K, width, height) of
    that size, or of another size with the same aspect (a resized image: the normalised K holds at any size);
    else `parameter` [fx/W, fy/H, cx/W, cy/H]; else the model's `model_K`. A camera_info of another aspect (a
    crop) describes other pixels and is passed over, with a note."""
    note = None
    if camera_info is not None:
        K_normalised, info_width, info_height = camera_info
        if (info_height, info_width) == (height, width):
            return FrameIntrinsics(K_normalised, "camera_info")
        sizes = f"camera_info is {info_width}×{info_height}, the image {width}×{height}"
        if abs(info_width * height / (info_height * width) - 1.0) <= ASPECT_TOLERANCE:
            return FrameIntrinsics(K_normalised, "camera_info scaled",
                                   f"{sizes}: same aspect, a resized image: its K scaled to the image")
        note = f"{sizes}, of another aspect (a crop?): its K does not fit the image"
    if parameter is not None and len(parameter) == 4:
        fx, fy, cx, cy = parameter
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return FrameIntrinsics(K, "parameter", note and f"{note}; using the intrinsics parameter")
    return FrameIntrinsics(np.asarray(model_K, dtype=np.float64), "model",
                           note and f"{note}; using the model's intrinsics (set `intrinsics` for this image)")


def output_size(image_height: int, image_width: int, width: int, height: int) -> tuple[int, int]:
    """(height, width) of the depth output for an image of (image_height, image_width).

    `width`/`height` 0 mean "from the image": both 0 gives the image's size, one of them 0 keeps the image's
    aspect ratio for the one given (rounded, at least 1 pixel).
    """
    if width > 0 and height > 0:
        return int(height), int(width)
    if width > 0:
        return max(1, round(image_height * width / image_width)), int(width)
    if height > 0:
        return int(height), max(1, round(image_width * height / image_height))
    return int(image_height), int(image_width)


def mask_depth_range(depth: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    """`depth` (H, W) with values below `min_depth` or above `max_depth` set to NaN, in place (a limit of
    0 is none); returns it."""
    if min_depth > 0:
        depth[depth < min_depth] = np.nan
    if max_depth > 0:
        depth[depth > max_depth] = np.nan
    return depth


class LiveFieldOfView:
    """Where depth_node publishes depth: everywhere (`given` ""), inside a mask image (its path; non-zero inside),
    or inside the view found from the stream ("auto": `monopcc.data.fov.detect_mask` of the first `frames`
    frames' brightest, applied from then on; the whole frame where no dark border shows)."""

    def __init__(self, given: str = "", frames: int = 30):
        self.given, self.frames = given, frames
        self._brightest, self._seen, self._sized = None, 0, {}
        self._mask = read_mask(given) if given not in ("", "auto") else None

    def apply(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """`depth` (h, w) with NaN outside the field of view, in place, after seeing the frame `rgb` (H, W, 3)."""
        if self.given == "auto" and self._seen < self.frames:
            grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            fits = self._brightest is not None and self._brightest.shape == grey.shape
            self._brightest, self._seen = (np.maximum(self._brightest, grey), self._seen + 1) if fits else (grey, 1)
            if self._seen == self.frames:
                try:
                    self._mask = detect_mask([self._brightest])
                except FieldOfViewError:  # every pixel dark so far: no view to keep to
                    self._mask = None
        if self._mask is None:
            return depth
        if depth.shape not in self._sized:
            self._sized[depth.shape] = resized_mask(self._mask, *depth.shape)
        depth[~self._sized[depth.shape]] = np.nan
        return depth


def camera_rays(K_normalised: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 2) float32 (x/z, y/z) of each pixel centre's ray in the optical frame: K⁻¹·(u, v, 1)."""
    K = K_pixels(K_normalised, height, width)
    u = (np.arange(width, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float64) - K[1, 2]) / K[1, 1]
    rays = np.empty((height, width, 2), np.float32)
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    return rays


class CameraRays:
    """`camera_rays` of the newest (K, size), computed again only when either changes: (H, W, 2) float32."""

    def __init__(self):
        self._key, self._rays = None, None

    def __call__(self, K_normalised: np.ndarray, height: int, width: int) -> np.ndarray:
        key = (np.asarray(K_normalised).tobytes(), height, width)
        if key != self._key:
            self._key, self._rays = key, camera_rays(K_normalised, height, width)
        return self._rays


def points_from_depth(depth: np.ndarray, rays: np.ndarray, channels: int = 3) -> np.ndarray:
    """(H, W, channels) float32 whose first three channels are x, y, z in the optical frame (NaN where the
    depth is); `depth` (H, W), `rays` (H, W, 2) from `camera_rays`. Extra channels are left unset."""
    if rays.shape != depth.shape + (2,):
        raise ValueError(f"rays {rays.shape} do not match depth {depth.shape}")
    points = np.empty(depth.shape + (channels,), np.float32)
    points[..., 2] = depth
    np.multiply(rays[..., 0], depth, out=points[..., 0])
    np.multiply(rays[..., 1], depth, out=points[..., 1])
    return points


def resize_colours(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB at (height, width), for colouring points of a depth map of that size."""
    return rgb if rgb.shape[:2] == (height, width) else cv2.resize(rgb, (width, height))


@dataclass
class OdometryStep:
    """odom_T_cam (4, 4): the camera's pose in the odometry frame; linear (3,) m/s and angular (3,) rad/s:
    its velocity in the current camera frame (zero on the first frame or without a time step)."""

    odom_T_cam: np.ndarray
    linear: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular: np.ndarray = field(default_factory=lambda: np.zeros(3))


class OdometryChain:
    """Camera odometry chained from frame-to-frame motion: odom_T_curr = odom_T_prev · (T_prev_to_curr)⁻¹,
    translations × `pose_scale`. It restarts at the identity on `reset()` and when a stamp does not move
    forward (a bag played again)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.odom_T_cam = np.eye(4)
        self.last_stamp_ns: int | None = None

    def restarts_at(self, stamp_ns: int) -> bool:
        """True when `stamp_ns` does not follow the last frame's: a new sequence starts there."""
        return self.last_stamp_ns is not None and stamp_ns <= self.last_stamp_ns

    def advance(self, T_prev_to_curr: np.ndarray | None, stamp_ns: int, pose_scale: float = 1.0) -> OdometryStep:
        """Take one frame's motion (None: no motion known, e.g. the first frame) at `stamp_ns`."""
        step = OdometryStep(self.odom_T_cam)
        if T_prev_to_curr is not None:
            motion = np.array(T_prev_to_curr, dtype=np.float64)
            motion[:3, 3] *= pose_scale
            prev_T_curr = np.linalg.inv(motion)
            self.odom_T_cam = self.odom_T_cam @ prev_T_curr
            step.odom_T_cam = self.odom_T_cam
            dt = (stamp_ns - self.last_stamp_ns) / NS_PER_S if self.last_stamp_ns is not None else 0.0
            if dt > 0:
                step.linear = -motion[:3, 3] / dt
                step.angular = Rotation.from_matrix(prev_T_curr[:3, :3]).as_rotvec() / dt
        self.last_stamp_ns = stamp_ns
        return step


# How `OdometryScale` measures the path in model units, and each method's window (moving frames): the frame's
# corners tracked into the frame before, triangulated with the recorded motion and aligned with the frame's depth
# (`PairTracks`), or the PoseNet's translation. Measured: benchmarks/RESULTS.md, "Metric scale from the robot".
SCALE_WINDOWS = {"triangulation": 3, "posenet": 30}
MAX_SAMPSON_PX = 1.0  # tracks further than this from the recorded motion's epipolar geometry moved by themselves


@dataclass(frozen=True)
class PairTracks:
    """A frame's corners tracked into the frame before (`monopcc.data.two_view.tracked_corners`: points_target,
    points_source (N, 2), px), the camera's pixel K (3, 3) at the frames' size (width, height), and the frame's
    depth (H', W') in model units. `length(T)` is how far the camera went in those units along a recorded motion:
    cheap enough for every frame of a live stream, and only once the recorded poses are in."""

    points_target: np.ndarray
    points_source: np.ndarray
    K: np.ndarray
    size: tuple[int, int]
    depth: np.ndarray

    @classmethod
    def of(cls, rgb: np.ndarray, previous_rgb: np.ndarray, K: np.ndarray, depth: np.ndarray) -> PairTracks:
        """The tracks of frame `rgb` into `previous_rgb` ((H, W, 3) uint8 RGB each, or (H, W) grey)."""
        grey, previous = grey_levels(rgb), grey_levels(previous_rgb)
        return cls(*tracked_corners(grey, previous), np.asarray(K, np.float64), grey.shape[::-1], depth)

    def length(self, T_target_to_source: np.ndarray) -> float | None:
        """The recorded motion's translation (T (4, 4), this frame's camera into the one before) in the depth's
        units: the tracks that agree with its epipolar geometry (`MAX_SAMPSON_PX`) triangulated with it at unit
        length, and the median of depth ÷ their depth (`monopcc.geometry.triangulation_scale`); None where no
        track triangulates in front of both cameras."""
        T = np.array(T_target_to_source, dtype=np.float64)
        T[:3, 3] /= max(np.linalg.norm(T[:3, 3]), 1e-12)
        agree = sampson_distance(self.points_target, self.points_source, T, self.K) <= MAX_SAMPSON_PX
        points, _ = triangulated_points(self.points_target[agree], self.points_source[agree], T, self.K, self.size,
                                        max(int(agree.sum()), 1))
        length = float(triangulation_scale(torch.from_numpy(np.ascontiguousarray(self.depth, np.float32))[None, None],
                                           torch.from_numpy(points).float()[None])[0])
        return length if np.isfinite(length) and length > 0 else None


@dataclass
class ScaleEstimate:
    """Metres per model depth unit, and where the value comes from: "estimated" (from the recorded
    trajectory's last `frames_used` moving frames, the newest `age_s` seconds before now), "last good" (the
    last estimate, kept while the trajectory is silent or still) or "stored" (the model's metric_scale)."""

    value: float
    source: str
    frames_used: int = 0
    age_s: float | None = None

    def describe(self) -> str:
        if self.source == "estimated":
            return f"estimated, {self.value:.4g} m per model unit over {self.frames_used} moving frames"
        if self.source == "last good":
            return (f"no moving frame matched for {self.age_s:.1f} s (topic silent or camera still): holding the "
                    f"last good {self.value:.4g} m per model unit")
        return f"none measured yet (a new sequence): the stored {self.value:.4g} m per model unit"


class OdometryScale:
    """The metric scale of a model's depth and odometry, measured live from a recorded camera trajectory (robot
    kinematics with a hand-eye calibration, or a tracker): over the last `window` moving frames, the distance
    the recorded poses travelled ÷ the distance the frames say the camera went in model units between the same
    stamps: the PoseNet's translations (`add_motion`; the depth and the PoseNet's translation share one unit),
    or the recorded motion's length at each frame's depth (`add_length` of `PairTracks.length`), which follows
    the depth's own scale frame by frame. A ratio of path lengths, not a median of per-frame ratios: one frame's
    PoseNet translation is noisy, and dividing by it biases the ratio. Recorded poses are matched to the frames'
    stamps within `tolerance_s`;
    frames whose recorded translation is below `min_motion` metres are left out (their ratio is noise). A motion
    whose poses have not arrived yet (live, a pose may come after its frame) waits until the recorded stamps pass
    its own by `tolerance_s`. With fewer than `min_frames` ratios, or none newer than `max_age_s`, the last good
    estimate stands, or else the model's stored scale."""

    def __init__(self, stored_scale: float, window: int = 30, min_frames: int = 5, min_motion: float = 2e-4,
                 tolerance_s: float = 0.02, max_age_s: float = 2.0, history: int = 600):
        self.stored = ScaleEstimate(float(stored_scale), "stored")
        self.window, self.min_frames, self.min_motion = window, min_frames, min_motion
        self.tolerance_ns, self.max_age_ns = int(tolerance_s * NS_PER_S), int(max_age_s * NS_PER_S)
        self.history = history
        self.reset()

    def reset(self) -> None:
        self.pose_stamps: list[int] = []
        self.poses: list[np.ndarray] = []
        self.ratios: list[tuple[int, float, float]] = []   # (frame stamp, recorded m, predicted units)
        self.waiting: list[tuple] = []  # (previous stamp, stamp, predicted units or their function) without poses yet
        self.last_good: ScaleEstimate | None = None

    def add_pose(self, stamp_ns: int, odom_T_cam: np.ndarray) -> None:
        """A recorded camera pose (4, 4) in a fixed frame, metres. Stamps must move forward (ValueError)."""
        if self.pose_stamps and stamp_ns <= self.pose_stamps[-1]:
            raise ValueError(f"scale poses must have increasing stamps: {stamp_ns} ns after {self.pose_stamps[-1]} ns")
        pose = np.asarray(odom_T_cam, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError("a scale pose must be a finite 4×4 matrix")
        self.pose_stamps.append(int(stamp_ns))
        self.poses.append(pose)
        del self.pose_stamps[:-self.history], self.poses[:-self.history]
        self._match_waiting()

    def _pose_at(self, stamp_ns: int) -> np.ndarray | None:
        if not self.pose_stamps:
            return None
        index = int(np.argmin(np.abs(np.asarray(self.pose_stamps) - stamp_ns)))
        return self.poses[index] if abs(self.pose_stamps[index] - stamp_ns) <= self.tolerance_ns else None

    def add_motion(self, previous_stamp_ns: int, stamp_ns: int, T_prev_to_curr: np.ndarray) -> bool:
        """The PoseNet's motion (4, 4), model units, between two frames: `add_length` of its translation."""
        return self.add_length(previous_stamp_ns, stamp_ns, float(np.linalg.norm(np.asarray(T_prev_to_curr)[:3, 3])))

    def add_length(self, previous_stamp_ns: int, stamp_ns: int, predicted: float | Callable) -> bool:
        """How far the camera went between two frames in model units: a number (the PoseNet's translation), or
        a function of the recorded motion T_target_to_source (4, 4), this frame's camera into the one before,
        that gives it or None (`PairTracks.length`); True when it gave a ratio at once (else it waits for its
        poses, or is left out)."""
        if not callable(predicted) and not predicted > 0:  # also NaN: no length
            return False
        self.waiting.append((int(previous_stamp_ns), int(stamp_ns), predicted if callable(predicted) else float(predicted)))
        del self.waiting[:-self.window]
        return int(stamp_ns) in self._match_waiting()

    def _match_waiting(self) -> list[int]:
        """Turn the waiting motions whose poses are in (or will never come) into ratios (or drop them); the
        stamps of the new ratios."""
        newest = self.pose_stamps[-1] if self.pose_stamps else None
        still_waiting, matched = [], []
        for previous_stamp_ns, stamp_ns, predicted in self.waiting:
            current = self._pose_at(stamp_ns)
            if current is None and (newest is None or newest < stamp_ns + self.tolerance_ns):
                still_waiting.append((previous_stamp_ns, stamp_ns, predicted))
                continue
            previous = self._pose_at(previous_stamp_ns)
            if current is None or previous is None:
                continue
            motion = np.linalg.inv(previous) @ current  # T_target_to_source: this frame's camera into the one before
            recorded = float(np.linalg.norm(motion[:3, 3]))
            if recorded < self.min_motion:
                continue
            if callable(predicted):
                predicted = predicted(motion)
            if predicted is not None:
                self.ratios.append((stamp_ns, recorded, predicted))
                del self.ratios[:-self.window]
                matched.append(stamp_ns)
        self.waiting = still_waiting
        return matched

    def estimate(self, now_ns: int) -> ScaleEstimate:
        """The scale to apply at `now_ns` (the newest frame's stamp, on the recorded poses' clock)."""
        if len(self.ratios) >= self.min_frames and now_ns - self.ratios[-1][0] <= self.max_age_ns:
            recorded, predicted = np.sum([r[1:] for r in self.ratios], axis=0)
            self.last_good = ScaleEstimate(float(recorded / predicted), "estimated",
                                           len(self.ratios), (now_ns - self.ratios[-1][0]) / NS_PER_S)
            return self.last_good
        if self.last_good is not None:
            return ScaleEstimate(self.last_good.value, "last good", self.last_good.frames_used,
                                 (now_ns - self.ratios[-1][0]) / NS_PER_S)
        return self.stored


class LiveScale:
    """`OdometryScale` fed by a live stream: `add_frame` with each frame once the network has run on it gives
    the scale to apply to that frame. With `method` "posenet" the measure is the PoseNet's translation; with
    "triangulation", the frame's corners tracked into the frame before (`PairTracks`), triangulated with the
    recorded motion once its poses are in: the frame's own step goes into its scale (on the sample bag, a scale
    one frame late, or measured on every second frame, is 1.2× further from the truth), and no two-view
    geometry is estimated on the publishing path. Poses (`add_pose`) come from another thread. `restart()`
    starts a new sequence."""

    def __init__(self, stored_scale: float, method: str, window: int, min_motion: float, max_age_s: float):
        if method not in SCALE_WINDOWS:
            raise ValueError(f"scale method must be one of {', '.join(SCALE_WINDOWS)}, got {method!r}")
        self.method = method
        self.estimator = OdometryScale(stored_scale, window=window, min_frames=min(5, window), min_motion=min_motion,
                                       max_age_s=max_age_s)
        self.estimate = self.estimator.stored
        self.fixed_frame: str | None = None  # frame_id of the first pose taken: the only one from then on
        self.refusal: str | None = None  # why the newest pose was refused, until one is taken
        self._lock = threading.Lock()
        self._previous: tuple[int, np.ndarray | None] | None = None  # (stamp, grey levels) of the frame before

    def add_pose(self, stamp_ns: int, frame_id: str, child_frame_id: str | None, pose, cameras: list[str]) -> str | None:
        """A recorded pose of the camera: `pose()` gives it (4, 4) in `frame_id`, of `child_frame_id` (None for a
        pose without one, e.g. PoseStamped), which must be one of `cameras`. Taken, or refused: the reason
        (also `refusal`, until a pose is taken) for a zero stamp, another frame than the first pose's, another
        child, a stamp that goes back or a pose that is no rigid transform."""
        if stamp_ns == 0:
            problem = "zero stamp: the poses' stamps must match the images'"
        elif not frame_id:
            problem = "empty header.frame_id: the pose must be in a fixed frame"
        elif self.fixed_frame is not None and frame_id != self.fixed_frame:
            problem = f"header.frame_id changed from {self.fixed_frame!r} to {frame_id!r}: one fixed frame only"
        elif child_frame_id is not None and child_frame_id not in cameras:
            problem = (f"child_frame_id {child_frame_id!r} is not the camera's frame "
                       f"{' or '.join(map(repr, cameras))} (the image's header.frame_id or camera_frame)")
        else:
            try:
                with self._lock:
                    self.estimator.add_pose(stamp_ns, pose())
                self.fixed_frame, problem = frame_id, None
            except ValueError as error:  # stamps that go back, a pose that is no rigid transform
                problem = str(error)
        self.refusal = problem
        return problem

    def add_frame(self, stamp_ns: int, rgb: np.ndarray, depth: np.ndarray, K_normalised: np.ndarray,
                  T_prev_to_curr: np.ndarray | None) -> ScaleEstimate:
        """A frame: (H, W, 3) uint8 RGB, its depth (H', W') in model units, normalised K (3, 3) and the PoseNet's
        motion from the frame before (4, 4, or None). The scale to apply to it."""
        grey = grey_levels(rgb) if self.method == "triangulation" else None  # kept as the next frame's source
        previous, self._previous = self._previous, (stamp_ns, grey)
        if previous is None:
            return self.estimate
        if self.method == "posenet":
            length = None if T_prev_to_curr is None else float(np.linalg.norm(np.asarray(T_prev_to_curr)[:3, 3]))
        elif previous[1].shape == grey.shape:
            length = PairTracks.of(grey, previous[1], K_pixels(K_normalised, *grey.shape), depth).length
        else:
            length = None
        with self._lock:
            if length is not None:
                self.estimator.add_length(previous[0], stamp_ns, length)
            self.estimate = self.estimator.estimate(stamp_ns)
        return self.estimate

    def restart(self) -> None:
        """A new sequence: no poses, no measures, the stored scale."""
        with self._lock:
            self.estimator.reset()
            self.estimate = self.estimator.stored
        self._previous = None
