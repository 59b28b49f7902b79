"""Camera motion between two frames from dense optical flow: two-view geometry, no sensor and no network.

Following Zhao et al. (CVPR 2020, "Towards Better Generalization: Joint Depth-Pose Learning without PoseNet"),
the relative pose comes from the essential matrix of dense correspondences:

1. DIS optical flow (OpenCV, preset MEDIUM) target→source and source→target on grey levels;
2. correspondences on a regular grid, without pixels that fail the forward–backward check, over-exposed
   pixels (specular highlights move with the light, not with the wall), the dark vignetted border and the
   image margin;
3. E by RANSAC, then R and the translation direction (`cv2.recoverPose`);
4. confidence: the inlier share and the parallax, the flow that no homography (a camera turning on the spot)
   explains. Pairs whose translation the flow cannot tell are flagged, not returned as motion: too little
   flow ("still"), too little parallax ("pure_rotation"), too few inliers ("few_inliers").

T_target_to_source maps target-camera points into the source camera (X_s = R·X_t + t), REP 103 optical
frame, with ‖t‖ = 1: two views fix the translation's direction only.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np

from .sfm import SfmSettings

FLAGS = ("still", "few_inliers", "pure_rotation")


class TwoViewError(ValueError):
    """Input that two-view geometry cannot use (a blank frame, frames of different sizes, bad intrinsics)."""


@dataclass(frozen=True)
class TwoViewSettings:
    """Thresholds of `estimate_motion`; pixel values at the frames' own size."""

    grid_step: int = 4               # correspondences every grid_step pixels
    max_fb_error: float = 0.5        # px: |flow_fwd(p) + flow_bwd(p + flow_fwd(p))|
    saturated: int = 240             # grey level at and above which a pixel counts as a highlight
    dark: int = 12                   # grey level at and below which a pixel counts as vignetted border
    margin: int = 4                  # px left out at the image's edge
    ransac_threshold: float = 0.5    # px, findEssentialMat
    ransac_confidence: float = 0.999
    min_flow: float = 0.3            # px median flow under which the pair is "still"
    min_inliers: int = 60
    min_inlier_share: float = 0.1   # measured: a higher share did not mean a better motion (RESULTS.md)
    min_parallax: float = 0.12       # px of `homography_parallax` under which the pair is "pure_rotation"
    triangulated: int = 64           # inliers kept with their two-view depth, for the translation's length
    max_gap: int = 4                 # a source offset o may move up to this many frames further out (same side),
    #                                  to the nearest frame whose pair is usable: slow motion still gives parallax


@dataclass(frozen=True)
class TwoViewMotion:
    """The motion of one pair and how far to trust it.

    T_target_to_source (4, 4), unit translation; flag None when usable, else one of `FLAGS` (T then holds
    what was found, or the identity). inlier_share: RANSAC inliers of E ÷ correspondences; parallax:
    `homography_parallax` (px); flow: median flow (px); correspondences: how many passed the masks.
    points_target, points_source (N, 3): up to `settings.triangulated` inliers as (x / (W − 1), y / (H − 1),
    z) in each camera, z the depth triangulated with the unit translation (NaN rows where fewer): a depth map
    D in model units gives the translation's length in those units as median(D(x, y) / z).
    """

    T_target_to_source: np.ndarray
    flag: str | None
    inlier_share: float
    parallax: float
    flow: float
    correspondences: int
    points_target: np.ndarray
    points_source: np.ndarray

    @property
    def usable(self) -> bool:
        return self.flag is None


def grey_levels(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey levels of an (H, W, 3) RGB or (H, W) image, uint8 or float in [0, 1]."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise TwoViewError(f"an image must be (H, W) or (H, W, 3), got shape {image.shape}")
    return image


def dense_flow(from_grey: np.ndarray, to_grey: np.ndarray) -> np.ndarray:
    """DIS optical flow (H, W, 2) in px that carries each pixel of `from_grey` to `to_grey` (uint8, (H, W))."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(from_grey, to_grey, None)


def unusable_pixels(grey: np.ndarray, settings: TwoViewSettings, fov: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: highlights, the dark border and pixels outside the field of view `fov` ((H, W) bool, True
    inside), grown by 2 px."""
    unusable = (grey >= settings.saturated) | (grey <= settings.dark)
    if fov is not None:
        unusable |= ~fov
    return cv2.dilate(unusable.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def correspondences(target_grey: np.ndarray, source_grey: np.ndarray, settings: TwoViewSettings,
                    fov: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Grid points of the target (N, 2) and where the flow puts them in the source (N, 2), in px, after the
    forward–backward, highlight, dark-border, field-of-view (`fov` (H, W) bool, True inside) and margin masks;
    and the median flow over the grid (px), inside the field of view."""
    forward = dense_flow(target_grey, source_grey)
    backward = dense_flow(source_grey, target_grey)
    height, width = target_grey.shape
    step, margin = settings.grid_step, settings.margin
    ys, xs = np.mgrid[margin:height - margin:step, margin:width - margin:step]
    xs, ys = xs.ravel().astype(np.float32), ys.ravel().astype(np.float32)
    if fov is not None:
        seen = fov[ys.astype(int), xs.astype(int)]
        xs, ys = xs[seen], ys[seen]
    moved = forward[ys.astype(int), xs.astype(int)]
    xt, yt = xs + moved[:, 0], ys + moved[:, 1]
    median_flow = float(np.median(np.hypot(moved[:, 0], moved[:, 1]))) if len(moved) else 0.0
    inside = (xt >= margin) & (xt < width - margin) & (yt >= margin) & (yt < height - margin)
    back = cv2.remap(backward, xt.reshape(1, -1), yt.reshape(1, -1), cv2.INTER_LINEAR)[0]
    consistent = np.hypot(moved[:, 0] + back[:, 0], moved[:, 1] + back[:, 1]) <= settings.max_fb_error
    source_unusable = unusable_pixels(source_grey, settings, fov).astype(np.uint8)
    exposed = ~unusable_pixels(target_grey, settings, fov)[ys.astype(int), xs.astype(int)]
    exposed &= cv2.remap(source_unusable, xt.reshape(1, -1), yt.reshape(1, -1), cv2.INTER_NEAREST)[0] == 0
    keep = inside & consistent & exposed
    return (np.stack([xs[keep], ys[keep]], 1), np.stack([xt[keep], yt[keep]], 1), median_flow)


def tracked_corners(target_grey: np.ndarray, source_grey: np.ndarray, settings: TwoViewSettings = TwoViewSettings(),
                    corners: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Up to `corners` Shi–Tomasi corners of the target (N, 2) away from highlights and the dark border
    (`unusable_pixels`), and where pyramidal Lucas–Kanade tracks them in the source (N, 2), px: the tracks that
    come back within `settings.max_fb_error` and stay `settings.margin` inside the image. A few hundred
    correspondences in about a tenth of `correspondences`' time, for where time is short (the live scale)."""
    found = cv2.goodFeaturesToTrack(target_grey, corners, 0.01, 7,
                                    mask=(~unusable_pixels(target_grey, settings)).astype(np.uint8))
    if found is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    lucas_kanade = dict(winSize=(11, 11), maxLevel=2)
    tracked, ok, _ = cv2.calcOpticalFlowPyrLK(target_grey, source_grey, found, None, **lucas_kanade)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(source_grey, target_grey, tracked, None, **lucas_kanade)
    found, tracked, back = found.reshape(-1, 2), tracked.reshape(-1, 2), back.reshape(-1, 2)
    height, width = target_grey.shape
    margin = settings.margin
    keep = (ok.ravel() == 1) & (ok_back.ravel() == 1) & (np.hypot(*(back - found).T) <= settings.max_fb_error)
    keep &= (tracked[:, 0] >= margin) & (tracked[:, 0] < width - margin)
    keep &= (tracked[:, 1] >= margin) & (tracked[:, 1] < height - margin)
    return found[keep], tracked[keep]


def homography_parallax(points_target: np.ndarray, points_source: np.ndarray, settings: TwoViewSettings) -> float:
    """Median distance (px) of the source points from where the best RANSAC homography puts their target points:
    the flow that no camera turning on the spot (and no single plane) explains, so only translation with
    depth does. Near zero for a pure rotation, whose translation direction the flow cannot tell."""
    H, _ = cv2.findHomography(points_target, points_source, cv2.RANSAC, settings.ransac_threshold)
    if H is None:
        return float("inf")
    mapped = cv2.perspectiveTransform(points_target.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    return float(np.median(np.hypot(*(points_source - mapped).T)))


def triangulated_points(points_target: np.ndarray, points_source: np.ndarray, T: np.ndarray, K: np.ndarray,
                        size: tuple, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Up to `count` correspondences (px, (N, 2) each) triangulated with T_target_to_source (unit
    translation), evenly chosen, as (count, 3) rows (x / (W − 1), y / (H − 1), z) in the target and in the
    source camera; NaN rows pad. size: (width, height)."""
    out = np.full((2, count, 3), np.nan)
    if len(points_target) == 0:
        return out[0], out[1]
    P_target = K @ np.eye(3, 4)
    P_source = K @ T[:3]
    X = cv2.triangulatePoints(P_target, P_source, points_target.T.astype(np.float64),
                              points_source.T.astype(np.float64))
    X = X[:3] / X[3]
    z_target, z_source = X[2], (T[:3, :3] @ X + T[:3, 3:])[2]
    good = np.flatnonzero(np.isfinite(z_target) & (z_target > 0) & (z_source > 0))
    chosen = good[np.linspace(0, len(good) - 1, min(count, len(good))).round().astype(int)] if len(good) else good
    scale = np.array([size[0] - 1, size[1] - 1], np.float64)
    for side, (points, z) in enumerate(((points_target, z_target), (points_source, z_source))):
        out[side, :len(chosen), :2] = points[chosen] / scale
        out[side, :len(chosen), 2] = z[chosen]
    return out[0], out[1]


def sampson_distance(points_target: np.ndarray, points_source: np.ndarray, T: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) px: how far each correspondence (px, (N, 2) each) is from the epipolar geometry of the motion
    T_target_to_source (4, 4) of a camera with pixel K (3, 3), to first order (Sampson): a track that moved
    with the camera is near 0, one on something that moved by itself (an instrument, a highlight) is not."""
    t = T[:3, 3] / max(np.linalg.norm(T[:3, 3]), 1e-12)
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    K_inv = np.linalg.inv(K)
    F = K_inv.T @ skew @ T[:3, :3] @ K_inv
    x_t = np.column_stack([points_target, np.ones(len(points_target))])
    x_s = np.column_stack([points_source, np.ones(len(points_source))])
    line_s, line_t = x_t @ F.T, x_s @ F  # epipolar lines in the source and in the target
    residual = np.sum(x_s * line_s, axis=1)
    return np.abs(residual) / np.sqrt(line_s[:, 0] ** 2 + line_s[:, 1] ** 2 + line_t[:, 0] ** 2 + line_t[:, 1] ** 2)


def estimate_motion(target: np.ndarray, source: np.ndarray, K: np.ndarray,
                    settings: TwoViewSettings = TwoViewSettings(), fov: np.ndarray | None = None) -> TwoViewMotion:
    """T_target_to_source of two frames ((H, W, 3) RGB or (H, W), uint8 or float in [0, 1]) of a camera with
    pixel intrinsics K (3, 3) at that size, from correspondences inside the field of view `fov` ((H, W) bool, None:
    the whole frame). Raises TwoViewError for input it cannot use."""
    target_grey, source_grey = grey_levels(target), grey_levels(source)
    if target_grey.shape != source_grey.shape:
        raise TwoViewError(f"the two frames differ in size: {target_grey.shape[::-1]} and {source_grey.shape[::-1]}"
                           " (width, height)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise TwoViewError(f"K must be finite 3×3 pixel intrinsics with positive focal lengths, got {K.tolist()}")
    for name, grey in (("target", target_grey), ("source", source_grey)):
        if grey.std() < 1.0:
            raise TwoViewError(f"the {name} frame is blank (grey levels {int(grey.min())}–{int(grey.max())}): "
                               "no texture to match")
    if fov is not None and fov.shape != target_grey.shape:
        raise TwoViewError(f"the field-of-view mask is {fov.shape[::-1]} (width, height), the frames "
                           f"{target_grey.shape[::-1]}")
    points_target, points_source, median_flow = correspondences(target_grey, source_grey, settings, fov)
    count = len(points_target)
    none = np.full((settings.triangulated, 3), np.nan)

    def flagged(flag: str, parallax: float = 0.0) -> TwoViewMotion:
        return TwoViewMotion(np.eye(4), flag, 0.0, parallax, median_flow, count, none, none)

    if median_flow < settings.min_flow:
        return flagged("still")
    if count < max(settings.min_inliers, 5):
        return flagged("few_inliers")
    parallax = homography_parallax(points_target, points_source, settings)
    if parallax < settings.min_parallax:
        return flagged("pure_rotation", parallax)
    E, inliers = cv2.findEssentialMat(points_target, points_source, K, method=cv2.RANSAC,
                                      prob=settings.ransac_confidence, threshold=settings.ransac_threshold)
    if E is None or E.shape != (3, 3):  # several solutions or none: take none
        return flagged("few_inliers", parallax)
    inliers = inliers.ravel().astype(bool)
    _, R, t, pose_inliers = cv2.recoverPose(E, points_target, points_source, K, mask=inliers.astype(np.uint8).copy())
    inliers &= pose_inliers.ravel() > 0
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel() / max(np.linalg.norm(t), 1e-12)
    share = float(inliers.sum() / count)
    flag = "few_inliers" if inliers.sum() < settings.min_inliers or share < settings.min_inlier_share else None
    in_target, in_source = triangulated_points(points_target[inliers], points_source[inliers], T, K,
                                               target_grey.shape[::-1], settings.triangulated)
    return TwoViewMotion(T, flag, share, parallax, median_flow, count, in_target, in_source)


def sequence_motions(frames: list, K: np.ndarray, frame_offsets, settings: TwoViewSettings = TwoViewSettings(),
                     progress=None, fov: np.ndarray | None = None) -> tuple:
    """The two-view motion of every frame to each of its sources in a sequence, the sources chosen by parallax.

    frames: F images of one size; K: (F, 3, 3) pixel intrinsics per frame; frame_offsets: the sources, each of
    which moves out on its own side, up to `settings.max_gap` − 1 frames further, to the nearest frame whose
    pair is usable (slow motion: too little parallax at the offset itself); fov: the field of view (H, W) bool
    (`estimate_motion`). Returns T (F, S, 4, 4) T_target_to_source with unit translation (NaN where no source is
    inside the sequence), usable (F, S) bool, points (F, S, N, 3) the triangulated inliers in the target camera
    (`TwoViewMotion.points_target`), the count of each flag over the distinct pairs finally chosen (a frame
    TwoViewError refused counts as "unusable_input"), and sources (F, S) int64, each source's frame (the offset's own where
    none is usable; −1 outside the sequence). Each pair is estimated once, from its earlier frame: the
    later-to-earlier motion is its inverse, with the points seen from the later frame. `progress(done)` is called
    after each target, `done` counting pairs at the offsets' own gaps (their total: F − gap per distinct gap).
    """
    count, offsets = len(frames), [int(o) for o in frame_offsets]
    T = np.full((count, len(offsets), 4, 4), np.nan)
    usable = np.zeros((count, len(offsets)), bool)
    points = np.full((count, len(offsets), settings.triangulated, 3), np.nan)
    sources = np.full((count, len(offsets)), -1, np.int64)
    none = points[0, 0]
    estimated: dict = {}

    def pair(earlier: int, later: int):
        """(T earlier→later, usable, flag, (points in earlier, in later)), estimated once."""
        if (earlier, later) not in estimated:
            try:
                motion = estimate_motion(frames[earlier], frames[later], K[earlier], settings, fov)
                estimated[earlier, later] = (motion.T_target_to_source, motion.usable, motion.flag,
                                             (motion.points_target, motion.points_source))
            except TwoViewError:
                estimated[earlier, later] = (np.eye(4), False, "unusable_input", (none, none))
        return estimated[earlier, later]

    pairs = sum(count - gap for gap in {abs(o) for o in offsets} if gap < count)
    chosen_pairs: dict = {}  # (earlier, later) → flag, of the pairs the items use
    for target in range(count):
        for column, offset in enumerate(offsets):
            side = 1 if offset > 0 else -1
            reach = [target + side * gap for gap in range(abs(offset), abs(offset) + max(settings.max_gap, 1))]
            reach = [source for source in reach if 0 <= source < count]
            if not reach:
                continue
            chosen = next((source for source in reach if pair(*sorted((target, source)))[1]), reach[0])
            forward, ok, flag, seen = pair(*sorted((target, chosen)))
            sources[target, column], usable[target, column] = chosen, ok
            if chosen > target:
                T[target, column], points[target, column] = forward, seen[0]
            else:
                T[target, column], points[target, column] = np.linalg.inv(forward), seen[1]
            chosen_pairs[tuple(sorted((target, chosen)))] = flag
        if progress is not None:
            progress(round(pairs * (target + 1) / count))
    flags: dict = {}
    for flag in chosen_pairs.values():
        flags[flag] = flags.get(flag, 0) + 1
    return T, usable, points, flags, sources


def cached_sequence_motions(cache_dir, key: str, compute) -> tuple:
    """`compute()` → (T, usable, points, flags, sources) of `sequence_motions`, stored in `cache_dir/KEY.npz` and read
    from there when present (written atomically; a file that does not read is recomputed). `key` names the content."""
    path = Path(cache_dir) / f"{key}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as stored:
                flags = dict(zip(stored["flag_names"].tolist(), stored["flag_counts"].tolist()))
                return stored["T"], stored["usable"], stored["points"], \
                    {None if k == "" else k: v for k, v in flags.items()}, stored["sources"]
        except (OSError, ValueError, KeyError):
            pass
    T, usable, points, flags, sources = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + f".{os.getpid()}.partial")
    with open(partial, "wb") as out:
        np.savez(out, T=T, usable=usable, points=points, sources=sources, flag_names=np.array(["" if k is None else k for k in flags], dtype=str),
                 flag_counts=np.array(list(flags.values()), np.int64))
    os.replace(partial, path)
    return T, usable, points, flags, sources


def motion_cache_key(content_digest: str, frame_offsets, size: tuple, perturbation: str, settings) -> str:
    """The cache name of a sequence's motions: its content, the frame offsets, the image size (width, height),
    the perturbation the frames saw, the settings (a `TwoViewSettings`, or `monopcc.data.sfm.SfmSettings`, with
    COLMAP's version) and the OpenCV version."""
    versions = {"opencv": cv2.__version__}
    if isinstance(settings, SfmSettings):
        versions["pycolmap"] = version("pycolmap")
    described = json.dumps({"content": content_digest, "offsets": [int(o) for o in frame_offsets],
                            "size": list(size), "perturbation": perturbation, "settings": asdict(settings),
                            "kind": type(settings).__name__, **versions}, sort_keys=True)
    return hashlib.sha256(described.encode()).hexdigest()[:32]


def default_cache_dir() -> Path:
    """Where two-view motions are cached: $MONOPCC_CACHE_DIR/two_view, else the user's cache folder
    ($XDG_CACHE_HOME or ~/.cache)/monopcc/two_view."""
    root = os.environ.get("MONOPCC_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "monopcc"
    return Path(root) / "two_view"
