"""Structure from motion of a recording (COLMAP through pycolmap): geometric truth and camera motion on real video.

A monocular endoscope has no depth sensor; the field takes its truth and its motion from the video itself. COLMAP
finds SIFT features, matches each frame with its sequential neighbours, and registers the frames: by default all
at once (GLOMAP's global mapper: the rotations averaged over every matched pair, then the positions and points, then
bundle adjustment), or incrementally from an initial pair. The global mapper holds where the camera moves forward
through a narrow view, which the incremental one confuses with rotation (benchmarks/RESULTS.md). Every stage runs
on one thread, so that a run repeats exactly. What comes out is, per registered frame, the camera pose and the
sparse points it observes, all at one scale of its own: SfM has no metres, so depth from it is scored
median-scaled only. The model also says how far to trust it without any truth: the 1σ of the rotation between
neighbouring frames from bundle adjustment's covariance (`relative_rotation_sd_deg`), and its direction of travel
against the two-view geometry of frames far apart (`two_view_direction_deg`), which catches a wrong solution that
the covariance is sure of (`uncertainty_warning`). Where that is so, `run_sfm` starts again from the poses the
two views give alone (`two_view_restart`) and keeps the new model where they agree with it.

Conventions here: pixel coordinates as ROS and OpenCV have them (the centre of the top-left pixel at (0, 0));
COLMAP's put it at (0.5, 0.5), and `_COLMAP_PIXEL` converts. Poses `cam_T_world` map world points into the camera
(REP 103 optical frame). A model is brought to its own scale: the median depth of all observed points is 1
(`SCALE_NOTE`). Where the camera has distortion the frames are undistorted to a pinhole camera of the same size
and the same fx, fy, cx, cy (`undistortion_maps`), and the observations with them.

pycolmap is imported where it is used, so that the rest of the library runs without it.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

_COLMAP_PIXEL = 0.5  # COLMAP's pixel coordinate of the centre of pixel (0, 0)
SCALE_NOTE = "arbitrary: structure from motion, median point depth 1"
SFM_STATS_KEY = "monopcc.sfm"  # custom_data of an SfM bag: the model's stats, JSON
MAPPERS = ("global", "incremental")  # `SfmSettings.mapper`: COLMAP's global (GLOMAP) or incremental mapper
COLMAP_STAGES = ("extraction", "matching", "verification", "mapping")  # `SfmSettings.colmap`: which options object
DISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV", "SIMPLE_RADIAL_FISHEYE",
                    "RADIAL_FISHEYE", "THIN_PRISM_FISHEYE", "FOV")
UNCERTAIN_ROTATION_DEG = 0.024  # `relative_rotation_sd_deg`'s median above which a model is not truth: under
#                                 the lowest of the 8 renders (of 26, validation and held-out) whose rotation error
#                                 was over 0.1°, above 16 of the other 18; checked on fresh renders (RESULTS.md)
MAPPER_LOSS = "CAUCHY"  # the global mapper's bundle adjustment loss (COLMAP's default: Huber's); Cauchy's gave a
#                        lower rotation error on all 8 validation renders
TWO_VIEW_MIN_GAP = 8  # `two_view_direction_deg`: frames between the two of a pair at the least
TWO_VIEW_DISAGREEMENT_DEG = 10.0  # `two_view_direction_deg` above which a model is not truth: above all 12 validation
#                                   renders that met the truth target (the highest 9.4°), below 6 of the 7 whose
#                                   rotation error was over 0.1° (the 7th warned by its 1σ); checked on held-out
#                                   renders (RESULTS.md)
FOUND_CAMERA_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV")  # `SfmSettings.camera_model`: what COLMAP finds when
#                          K is not known (its fisheye models registered no pair of a real colonoscopy clip)


class SfmError(ValueError):
    """A recording or model that structure from motion cannot use; the message says why."""


@dataclass(frozen=True)
class SfmSettings:
    """What `run_sfm` asks of COLMAP."""

    mapper: str = "global"           # COLMAP's global mapper (GLOMAP: rotation averaging, then positions), or
    #                                  "incremental" (one frame at a time from an initial pair)
    overlap: int = 10                # sequential matching: each frame with the frames 2^k after it, k < overlap
    #                                  (COLMAP's quadratic overlap; 1, 2 … 10 frames after it did no better)
    max_features: int = 8192         # SIFT features per frame
    peak_threshold: float = 0.002    # SIFT's contrast threshold (COLMAP's default 0.0067 finds too few on wet tissue)
    equalise: bool = True            # features on CLAHE-equalised lightness (the truth is the frames' own)
    mask_highlights: bool = True     # no features on specular highlights (`highlights`): they move with the light
    min_inliers: int = 30            # incremental: inlier matches of the initial pair (COLMAP: 100), 15 of a frame
    min_frames: int = 3
    seed: int = 0                    # COLMAP's random seed; with one thread a run repeats exactly
    refine_intrinsics: bool = False  # with known intrinsics: keep them fixed (True: let bundle adjustment refine them)
    camera_model: str = "SIMPLE_RADIAL"  # without known intrinsics: the COLMAP camera model found (focal length,
    #                                      principal point, distortion), one of FOUND_CAMERA_MODELS
    max_point_error: float = 1.0     # px: points of a larger mean reprojection error are not kept as truth (on the
    #                                  sample bag that takes the sparse depth's Abs Rel from 0.035 to 0.022)
    min_point_angle: float = 4.0     # degrees: points seen under a smaller triangulation angle are not kept as truth
    restart: bool = True             # where the direction of travel is warned of: try `two_view_restart`
    colmap: tuple = ()               # further COLMAP options, ("STAGE.NAME", "VALUE") pairs (`set_colmap_options`)


@dataclass
class SparseView:
    """One frame of a model: `cam_T_world (4, 4)` (None where the frame was not registered) and `points (N, 3)`,
    the model's points it observes as (u, v) pixels in the undistorted frame and z, their depth in its camera."""

    name: str
    cam_T_world: np.ndarray | None
    points: np.ndarray

    @property
    def registered(self) -> bool:
        return self.cam_T_world is not None


@dataclass
class SfmModel:
    """A reconstruction in frame order: pinhole `K (3, 3)` at (`width`, `height`) px, one `SparseView` per frame,
    the undistortion of the frames (`undistort`: (H, W, C) → (H, W, C), None for a pinhole camera), and
    `stats` (frames, registered, points, mean track length, mean reprojection error in px, camera model, and
    rotation_sd_deg: the median `relative_rotation_sd_deg`)."""

    K: np.ndarray
    width: int
    height: int
    views: list[SparseView]
    undistort: Callable[[np.ndarray], np.ndarray] | None = None
    stats: dict = field(default_factory=dict)

    def odom_T_cam(self) -> list[np.ndarray | None]:
        """Each frame's camera pose in `odom`, the first registered camera (REP 105: camera to world), None where
        not registered."""
        first = next((v.cam_T_world for v in self.views if v.registered), None)
        if first is None:
            return [None] * len(self.views)
        return [None if v.cam_T_world is None else first @ np.linalg.inv(v.cam_T_world) for v in self.views]

    def sparse_points(self, count: int = 256) -> np.ndarray:
        """(F, count, 3) each frame's points as (x / (W − 1), y / (H − 1), z), evenly chosen, NaN rows pad (all NaN
        for a frame not registered): the layout of `monopcc.data.two_view` points, at the model's scale."""
        out = np.full((len(self.views), count, 3), np.nan)
        scale = np.array([self.width - 1, self.height - 1, 1.0])
        for index, view in enumerate(self.views):
            if len(view.points):
                chosen = np.linspace(0, len(view.points) - 1, min(count, len(view.points))).round().astype(int)
                out[index, :len(chosen)] = view.points[chosen] / scale
        return out

    def pair_motions(self, frame_offsets, count: int = 256) -> tuple:
        """The camera motion of every frame to each of its sources in the layout of
        `monopcc.data.two_view.sequence_motions`: T (F, S, 4, 4) T_target_to_source with unit translation (NaN
        where the source is outside the sequence), usable (F, S), points (F, S, count, 3) the target's points
        (`sparse_points`) with z for the unit translation (z ÷ ‖t‖), the count of each flag: "unregistered"
        (either frame), "still" (no translation), and sources (F, S) the source frames (the offsets': every
        registered pair has the reconstruction's parallax; −1 outside the sequence). The translations' lengths stay in the points: D_t at them gives
        each pair's length in D_t's units, in the ratios the reconstruction fixed."""
        offsets = [int(o) for o in frame_offsets]
        frames = len(self.views)
        T = np.full((frames, len(offsets), 4, 4), np.nan)
        usable = np.zeros((frames, len(offsets)), bool)
        points = np.full((frames, len(offsets), count, 3), np.nan)
        sparse = self.sparse_points(count)
        sources = np.full((frames, len(offsets)), -1, np.int64)
        flags: dict = {}  # over distinct pairs, as `sequence_motions` counts them

        def count_flag(flag, target: int, source: int) -> None:
            if target < source or -(source - target) not in offsets:  # each pair once, from its earlier frame
                flags[flag] = flags.get(flag, 0) + 1
        for target, view in enumerate(self.views):
            for column, offset in enumerate(offsets):
                source = target + offset
                if not 0 <= source < frames:
                    continue
                sources[target, column] = source
                if not (view.registered and self.views[source].registered):
                    count_flag("unregistered", target, source)
                    T[target, column] = np.eye(4)
                    continue
                motion = self.views[source].cam_T_world @ np.linalg.inv(view.cam_T_world)
                length = float(np.linalg.norm(motion[:3, 3]))
                if length < 1e-9:
                    count_flag("still", target, source)
                    T[target, column] = np.eye(4)
                    continue
                motion[:3, 3] /= length
                T[target, column], usable[target, column] = motion, True
                points[target, column] = sparse[target] / np.array([1.0, 1.0, length])
                count_flag(None, target, source)
        return T, usable, points, flags, sources

    def sparse_depth(self, index: int, K: np.ndarray | None = None) -> np.ndarray | None:
        """`(H, W)` float32 depth of frame `index` at the pixels its points fall on (the nearest where several
        do), 0 elsewhere; None where the frame was not registered. K: another pinhole camera's pixel intrinsics
        (3, 3) to put the points in, each where its ray meets that camera's image (default: the model's own)."""
        view = self.views[index]
        if not view.registered:
            return None
        if K is None:
            return sparse_depth_map(view.points, self.height, self.width)
        rays = np.column_stack([view.points[:, :2], np.ones(len(view.points))]) @ (K @ np.linalg.inv(self.K)).T
        return sparse_depth_map(np.column_stack([rays[:, :2] / rays[:, 2:], view.points[:, 2]]), self.height,
                                self.width)


def sparse_depth_map(points: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, 3) rows (u, v px, z) → `(H, W)` float32 depth, each point at its nearest pixel, the nearest point where
    several share one, 0 where none."""
    depth = np.zeros((height, width), np.float32)
    if len(points) == 0:
        return depth
    points = points[np.isfinite(points).all(axis=1)]
    u, v = np.rint(points[:, 0]).astype(int), np.rint(points[:, 1]).astype(int)
    z = points[:, 2].astype(np.float32)
    keep = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (z > 0)
    order = np.argsort(-z[keep])  # far first, so the nearest is written last
    depth[v[keep][order], u[keep][order]] = z[keep][order]
    return depth


# ------------------------------------------------------------------------------------------ COLMAP models
def read_colmap(sparse_dir: str | Path):
    """A COLMAP model folder (cameras, images, points3D as .bin or .txt) → pycolmap.Reconstruction."""
    import pycolmap

    sparse_dir = Path(sparse_dir)
    if not sparse_dir.is_dir():
        raise SfmError(f"{sparse_dir}: not a folder")
    for suffix in (".bin", ".txt"):
        present = [(sparse_dir / f"{name}{suffix}").is_file() for name in ("cameras", "images", "points3D")]
        if all(present):
            break
    else:
        raise SfmError(f"{sparse_dir}: a COLMAP model needs cameras, images and points3D (.bin or .txt); "
                       f"found {sorted(p.name for p in sparse_dir.iterdir()) or 'nothing'}")
    reconstruction = pycolmap.Reconstruction()
    try:
        reconstruction.read(sparse_dir)
    except Exception as error:  # pycolmap raises RuntimeError or ValueError for a damaged file
        raise SfmError(f"{sparse_dir}: cannot read the COLMAP model: {error}") from error
    return reconstruction


def undistortion_maps(camera) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """A pycolmap camera → (pinhole K (3, 3) in ROS pixels, (map_x, map_y) float32 for `cv2.remap` from the
    distorted frame, or None where the model has no distortion). The pinhole camera keeps the size and the
    focal lengths and principal point of the distorted one."""
    fx, fy = camera.focal_length_x, camera.focal_length_y
    cx, cy = camera.principal_point_x - _COLMAP_PIXEL, camera.principal_point_y - _COLMAP_PIXEL
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if camera.model_name not in DISTORTED_MODELS:
        return K, None
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    distorted = camera.img_from_cam(rays, False) - _COLMAP_PIXEL
    maps = distorted.reshape(camera.height, camera.width, 2).astype(np.float32)
    return K, (np.ascontiguousarray(maps[..., 0]), np.ascontiguousarray(maps[..., 1]))


def triangulation_angle_deg(point: np.ndarray, centres: np.ndarray) -> float:
    """The largest angle (degrees) at a point (3,) between the rays to the camera centres (N, 3) that see it: small
    angles leave its depth uncertain."""
    rays = centres - point
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))


def trusted_points(reconstruction, max_error: float, min_angle: float) -> set:
    """The ids of the points kept as truth: mean reprojection error at most `max_error` px and triangulation angle
    at least `min_angle` degrees (`triangulation_angle_deg`)."""
    centres = {image_id: image.projection_center() for image_id, image in reconstruction.images.items()
               if image.has_pose}
    kept = set()
    for point_id, point in reconstruction.points3D.items():
        if point.error > max_error:
            continue
        seen = np.array([centres[e.image_id] for e in point.track.elements if e.image_id in centres])
        if len(seen) >= 2 and triangulation_angle_deg(point.xyz, seen) >= min_angle:
            kept.add(point_id)
    return kept


def relative_rotation_sd_deg(reconstruction, names: list[str]) -> np.ndarray:
    """(F − 1,) the standard deviation in degrees of the relative rotation of each frame `names[i]` to the next,
    along its least certain axis: bundle adjustment's covariance at the model's solution (the camera held, the
    points marginalised), the keypoints' noise per axis taken from the mean reprojection error ê as ê / √(π/2).
    NaN where either frame is not registered or the covariance is not finite; +inf where either observes fewer
    than 3 points, which leave its pose free (it is then left out of the problem); all NaN where the covariance
    cannot be estimated. Where the reprojection error has a flat valley (forward motion through a narrow view: a
    translation that looks like a rotation) it is large, and so is the rotation error (benchmarks/RESULTS.md)."""
    import pycolmap

    sd = np.full(max(len(names) - 1, 0), np.nan)
    by_name = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    constrained = {name for name, image in by_name.items() if image.num_points3D >= 3}
    config = pycolmap.BundleAdjustmentConfig()
    for name in sorted(constrained):  # in one order: the gauge's points, and so the last digits, follow it
        config.add_image(by_name[name].image_id)
    for camera_id in reconstruction.cameras:
        config.set_constant_cam_intrinsics(camera_id)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.solver_options.num_threads = 1
    covariance_options = pycolmap.BACovarianceOptions()
    covariance_options.params = pycolmap.BACovarianceOptionsParams.POSES
    try:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, reconstruction)
        covariance = pycolmap.estimate_ba_covariance(covariance_options, reconstruction, adjuster)
    except (RuntimeError, ValueError):  # too few points or images for a gauge or a covariance
        covariance = None
    if covariance is None:
        return sd
    noise = reconstruction.compute_mean_reprojection_error() ** 2 / (np.pi / 2)
    for index, (a, b) in enumerate(zip(names, names[1:])):
        first, second = by_name.get(a), by_name.get(b)
        if first is None or second is None:
            continue
        if not {a, b} <= constrained:
            sd[index] = np.inf
            continue
        pair = covariance.get_cam2_cov_from_cam1(first.image_id, first.cam_from_world(), second.image_id,
                                                 second.cam_from_world())
        if pair is not None and np.isfinite(pair[:3, :3]).all():  # [rotation, translation] per px² of noise
            sd[index] = np.degrees(np.sqrt(noise * max(np.linalg.eigvalsh(pair[:3, :3]).max(), 0.0)))
    return sd


@dataclass(frozen=True)
class TwoViewMotion:
    """The motion between two registered frames that their own verified matches give, read from no other frame."""

    first: str             # image names, `first` earlier in the recording
    second: str
    gap: int               # frames between them in the recording
    rotation: np.ndarray   # (3, 3) second_R_first
    direction: np.ndarray  # (3,) unit: the direction of second_t_first (the first camera's centre in the second's)


def two_view_motions(database_path: str | Path, reconstruction, names: list[str]) -> list[TwoViewMotion]:
    """Per pair of frames COLMAP verified in the database at `database_path`, both registered in `reconstruction`
    and both among `names` (recording order): the essential matrix it verified them with, decomposed at its
    inlier matches by cheirality (normalised through the model's camera). Pairs with fewer than 8 inliers or no
    essential matrix are left out."""
    import pycolmap

    order = {name: index for index, name in enumerate(names)}
    posed = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    motions, keypoints = [], {}
    with pycolmap.Database.open(str(database_path)) as database:
        by_id = {image.image_id: image.name for image in database.read_all_images()}

        def normalised(image_id: int, indices: np.ndarray) -> np.ndarray:
            if image_id not in keypoints:
                keypoints[image_id] = database.read_keypoints(image_id)[:, :2].astype(np.float64)
            return posed[by_id[image_id]].camera.cam_from_img(keypoints[image_id][indices])

        for pair_id, geometry in zip(*database.read_two_view_geometries()):
            first, second = pycolmap.pair_id_to_image_pair(pair_id)
            a, b = by_id.get(first), by_id.get(second)
            if not {a, b} <= posed.keys() & order.keys() or len(geometry.inlier_matches) < 8 or geometry.E is None:
                continue
            E, matches = np.asarray(geometry.E, np.float64), geometry.inlier_matches  # x_secondᵀ E x_first = 0
            if order[a] > order[b]:
                first, second, a, b, E, matches = second, first, b, a, E.T, matches[:, ::-1]
            _, R, t, _ = cv2.recoverPose(E, normalised(first, matches[:, 0]), normalised(second, matches[:, 1]))
            motions.append(TwoViewMotion(a, b, order[b] - order[a], R, t[:, 0] / np.linalg.norm(t)))
    return motions


def two_view_direction_deg(motions: list[TwoViewMotion], reconstruction, min_gap: int = TWO_VIEW_MIN_GAP
                           ) -> float | None:
    """The median angle in degrees between the model's direction of travel from a frame to another `min_gap` or
    more frames later and the direction their own two-view geometry gives (`two_view_motions`); None where there
    is no such pair. The two views of a pair read nothing of the other frames: where bundle adjustment settles in
    a wrong solution that a long baseline contradicts, this is large while the covariance of that solution is
    small (benchmarks/RESULTS.md)."""
    posed = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    angles = []
    for motion in motions:
        if motion.gap < min_gap or not {motion.first, motion.second} <= posed.keys():
            continue
        travel = (posed[motion.second].cam_from_world() * posed[motion.first].cam_from_world().inverse()).translation
        if np.linalg.norm(travel) > 0:
            cosine = motion.direction @ travel / np.linalg.norm(travel)
            angles.append(float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))))
    return float(np.median(angles)) if angles else None


def _joined(motions: list[TwoViewMotion], index: dict) -> bool:
    """Whether the motions join every frame of `index` {name: i} into one graph."""
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    edges = np.array([[index[m.first], index[m.second]] for m in motions]).reshape(-1, 2)
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(index),) * 2)
    return connected_components(graph, directed=False)[0] == 1


def averaged_rotations(motions: list[TwoViewMotion], names: list[str], first_R_world: np.ndarray) -> list[np.ndarray]:
    """Rotation averaging: the cam_R_world (3, 3) of each of `names` that best agrees with every motion,
    second_R_world = second_R_first · first_R_world (chordal least squares, each pair weighted by its gap: the
    longer the baseline, the surer its rotation), the first of `names` held at `first_R_world`, each then
    projected onto the rotations. The motions must join every frame (`_joined`)."""
    import scipy.sparse
    import scipy.sparse.linalg

    index = {name: i for i, name in enumerate(names)}
    rows, cols, values = [], [], []
    for p, motion in enumerate(motions):  # 3 rows a pair: w (R_second − second_R_first R_first) = 0
        a, b = 3 * index[motion.first], 3 * index[motion.second]
        for i in range(3):
            rows += [3 * p + i] * 4
            cols += [b + i, a, a + 1, a + 2]
            values += [motion.gap, *(-motion.gap * motion.rotation[i])]
    A = scipy.sparse.csr_matrix((values, (rows, cols)), shape=(3 * len(motions), 3 * len(names)))
    free = A[:, 3:]
    stacked = scipy.sparse.linalg.spsolve((free.T @ free).tocsc(), -(free.T @ (A[:, :3] @ first_R_world)))
    rotations = [first_R_world]
    for M in np.asarray(stacked).reshape(len(names) - 1, 3, 3):
        U, _, Vt = np.linalg.svd(M)
        rotations.append(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt)
    return rotations


def positioned_centres(motions: list[TwoViewMotion], names: list[str], cam_R_world: list[np.ndarray],
                       smoothness: float = 1e-3) -> np.ndarray:
    """Translation averaging: the camera centres (N, 3) in the world of `cam_R_world` (per name, (3, 3)) along
    which every motion's direction runs, up to one scale: the first of `names` at the origin, the rest of unit
    norm together, their travel along the motions' directions positive in sum. The least squares of each pair's
    cross product (direction × travel, weighted by its gap) as the smallest eigenvector, with a weak pull towards
    even motion between neighbouring frames (`smoothness` × the mean squared gap, on second differences): video
    moves smoothly, and directions alone leave positions along a straight path free."""
    import scipy.sparse
    import scipy.sparse.linalg

    index = {name: i for i, name in enumerate(names)}
    n = len(names)
    rows, cols, values, g = [], [], [], np.zeros(3 * n)
    for p, motion in enumerate(motions):  # the second's centre − the first's ∥ −second_R_worldᵀ direction
        a, b = 3 * index[motion.first], 3 * index[motion.second]
        d = -cam_R_world[index[motion.second]].T @ motion.direction
        cross = motion.gap * np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
        for i in range(3):
            rows += [3 * p + i] * 6
            cols += [b, b + 1, b + 2, a, a + 1, a + 2]
            values += [*cross[i], *(-cross[i])]
        g[b:b + 3] += motion.gap * d
        g[a:a + 3] -= motion.gap * d
    A = scipy.sparse.csr_matrix((values, (rows, cols)), shape=(3 * len(motions), 3 * n))
    second = scipy.sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(max(n - 2, 0), n))
    D = scipy.sparse.kron(second, scipy.sparse.identity(3))
    weight = smoothness * np.mean([m.gap for m in motions]) ** 2
    normal = (A.T @ A + weight * (D.T @ D)).tocsc()[3:, 3:]
    normal += scipy.sparse.identity(normal.shape[0]) * 1e-12 * normal.diagonal().mean()  # never exactly singular
    _, vector = scipy.sparse.linalg.eigsh(normal, k=1, sigma=0.0)  # min ‖Ac‖² + w‖Dc‖² at ‖c‖ = 1
    free = vector[:, 0] * np.sign(g[3:] @ vector[:, 0])
    return np.vstack([np.zeros(3), free.reshape(n - 1, 3)])


def two_view_restart(reconstruction, motions: list[TwoViewMotion], names: list[str], refine_intrinsics: bool):
    """A copy of `reconstruction` started anew from the poses its frames' two-view motions give alone
    (`averaged_rotations`, then `positioned_centres` at the model's path length), its points `retriangulated`
    (`with_poses`), bundle-adjusted (`bundle_adjusted`), filtered as COLMAP filters and adjusted again; None where the motions do
    not join every registered frame. Where bundle adjustment settled in a wrong solution that the two views
    contradict, this start lies where the right one is (benchmarks/RESULTS.md)."""
    import pycolmap

    posed = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    ordered = [name for name in names if name in posed]
    motions = [m for m in motions if {m.first, m.second} <= posed.keys()]
    if len(ordered) < 3 or not motions or not _joined(motions, {name: i for i, name in enumerate(ordered)}):
        return None
    first = posed[ordered[0]].cam_from_world()
    rotations = averaged_rotations(motions, ordered, first.rotation.matrix())
    centres = positioned_centres(motions, ordered, rotations)
    found = np.array([posed[name].projection_center() for name in ordered])
    length = np.linalg.norm(np.diff(found, axis=0), axis=1).sum() / np.linalg.norm(np.diff(centres, axis=0),
                                                                                    axis=1).sum()
    centres = found[0] + length * centres
    restart = with_poses(reconstruction, {name: np.vstack([np.column_stack([R, -R @ centre]), [0.0, 0.0, 0.0, 1.0]])
                                          for name, R, centre in zip(ordered, rotations, centres)})
    bundle_adjusted(restart, refine_intrinsics)
    limits = pycolmap.IncrementalMapperOptions()  # COLMAP's filter after adjustment: 4 px, 1.5°
    pycolmap.ObservationManager(restart).filter_all_points3D(limits.filter_max_reproj_error,
                                                             limits.filter_min_tri_angle)
    return bundle_adjusted(restart, refine_intrinsics)


def with_poses(reconstruction, cam_T_world: dict):
    """A copy of `reconstruction` with the poses {image name: cam_T_world (4, 4)} (the others as they were), its
    points `retriangulated`."""
    import pycolmap

    moved = pycolmap.Reconstruction(reconstruction)
    for image in moved.images.values():
        if image.name in cam_T_world:
            pose = cam_T_world[image.name]
            moved.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:3, :3]),
                                                                           pose[:3, 3])
    return retriangulated(moved)


def restart_summary(restart: dict | None) -> str | None:
    """How `run_sfm`'s stats["two_view_restart"] reads in a line of text; None where no restart was tried."""
    if restart is None:
        return None
    if restart["after_deg"] is None:
        return "no restart from the two views (their pairs do not join every frame)"
    return (f"restarted from the two views ({restart['before_deg']:.1f}° → {restart['after_deg']:.1f}°, "
            f"{'kept' if restart['kept'] else 'not kept'})")


def retriangulated(reconstruction):
    """Every point of `reconstruction` anew from its track and the cameras' poses, in place (linear least squares on
    the normalised image plane); returns it."""
    for point in reconstruction.points3D.values():
        rows = []
        for element in point.track.elements:
            image = reconstruction.image(element.image_id)
            x, y = image.camera.cam_from_img(image.points2D[element.point2D_idx].xy)
            P = image.cam_from_world().matrix()
            rows += [x * P[2] - P[0], y * P[2] - P[1]]
        solution = np.linalg.svd(np.array(rows))[2][-1]
        if abs(solution[3]) > 1e-12:
            point.xyz = solution[:3] / solution[3]
    return reconstruction


def bundle_adjusted(reconstruction, refine_intrinsics: bool):
    """Bundle adjustment of every pose and point in place with the global mapper's loss (`MAPPER_LOSS`), on one
    thread, the intrinsics fixed unless `refine_intrinsics`; returns it."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = refine_intrinsics
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, MAPPER_LOSS)
    options.ceres.solver_options.num_threads = 1
    options.ceres.solver_options.max_num_iterations = 300
    pycolmap.bundle_adjustment(reconstruction, options)
    return reconstruction


def uncertainty_warning(stats: dict) -> str | None:
    """What to say of a model that its own figures, which read no truth, show is not truth: its rotations' 1σ
    (rotation_sd_deg) above `UNCERTAIN_ROTATION_DEG` or not estimated, or its direction of travel against its
    frames' two-view geometry (two_view_direction_deg) above `TWO_VIEW_DISAGREEMENT_DEG`; None where neither (or
    where the stats do not say: a bag made before they did)."""
    if "rotation_sd_deg" not in stats:
        return None
    sd, direction = stats["rotation_sd_deg"], stats.get("two_view_direction_deg")
    advice = ("its poses and depth are not truth to score or train on; more pixels (the recording at its full "
              "resolution, not a downscaled copy), more travel (a longer stretch of the recording), a wider view or "
              "more texture may give truth that holds")
    if sd is None:
        return "the uncertainty of its rotations could not be estimated; check its truth against another source"
    if sd > UNCERTAIN_ROTATION_DEG:
        return (f"its rotations between neighbouring frames are uncertain (1σ {sd:.3f}° median, above "
                f"{UNCERTAIN_ROTATION_DEG}°; on held-out renders all but one of the reconstructions above it were "
                f"more than 0.1° off per frame): {advice}")
    if direction is not None and direction > TWO_VIEW_DISAGREEMENT_DEG:
        return (f"its direction of travel disagrees with its frames' own two-view geometry ({direction:.0f}° "
                f"median between frames {TWO_VIEW_MIN_GAP} or more apart, above {TWO_VIEW_DISAGREEMENT_DEG:.0f}°): "
                f"bundle adjustment settled in a wrong solution, however certain of it (1σ {sd:.3f}°); {advice}")
    return None


def recorded_stats(reader) -> dict:
    """The stats (`SfmModel.stats`) in the metadata of an SfM bag open in `reader` (a `monopcc.data.bag.BagReader`),
    {} for a bag without them."""
    text = reader.custom_data.get(SFM_STATS_KEY)
    return json.loads(text) if text else {}


def _observations(reconstruction, image, camera, K: np.ndarray, cam_T_world: np.ndarray, trusted: set
                  ) -> np.ndarray:
    """(N, 3) (u, v, z) of the `trusted` points `image` observes: the observed pixel, undistorted, and the point's
    depth."""
    points2D = [p for p in image.points2D if p.has_point3D() and p.point3D_id in trusted]
    if not points2D:
        return np.zeros((0, 3))
    xy = np.array([p.xy for p in points2D], np.float64)
    normalised = camera.cam_from_img(xy)  # (N, 2) on the plane z = 1, distortion removed
    uv = normalised @ K[:2, :2].T + K[:2, 2]
    world = np.array([reconstruction.point3D(p.point3D_id).xyz for p in points2D])
    z = world @ cam_T_world[2, :3] + cam_T_world[2, 3]
    return np.column_stack([uv, z])


def sfm_model(reconstruction, names: list[str], settings: SfmSettings = SfmSettings()) -> SfmModel:
    """A pycolmap.Reconstruction → `SfmModel` over the frames `names` in that order (frames the model does not
    hold count as not registered), at its own scale (`SCALE_NOTE`), with the points `trusted_points` keeps by
    `settings`. One camera model for all frames."""
    by_name = {image.name: image for image in reconstruction.images.values()}
    cameras = {image.camera_id for image in by_name.values() if image.name in set(names)}
    if not cameras:
        raise SfmError(f"the model holds none of the {len(names)} frames (its images: "
                       f"{', '.join(sorted(by_name)[:5]) or 'none'}…)")
    params = {tuple(reconstruction.camera(c).params) + (reconstruction.camera(c).model_name,
                                                        reconstruction.camera(c).width, reconstruction.camera(c).height)
              for c in cameras}
    if len(params) > 1:
        raise SfmError(f"the model's frames have {len(params)} different cameras; one camera per recording")
    camera = reconstruction.camera(next(iter(cameras)))
    K, maps = undistortion_maps(camera)
    trusted = trusted_points(reconstruction, settings.max_point_error, settings.min_point_angle)
    views = []
    for name in names:
        image = by_name.get(name)
        if image is None or not image.has_pose:
            views.append(SparseView(name, None, np.zeros((0, 3))))
            continue
        cam_T_world = np.eye(4)
        cam_T_world[:3] = image.cam_from_world().matrix()
        views.append(SparseView(name, cam_T_world, _observations(reconstruction, image, camera, K, cam_T_world,
                                                                        trusted)))
    depths = np.concatenate([v.points[:, 2] for v in views if v.registered])
    depths = depths[depths > 0]
    if depths.size == 0:
        raise SfmError("the model's registered frames observe no point in front of the camera")
    scale = 1.0 / float(np.median(depths))
    for view in views:
        if view.registered:
            view.cam_T_world[:3, 3] *= scale
            view.points[:, 2] *= scale
    undistort = None if maps is None else \
        (lambda frame: cv2.remap(frame, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    registered = [v for v in views if v.registered]
    rotation_sd = relative_rotation_sd_deg(reconstruction, names)
    stats = {"frames": len(views), "registered": len(registered), "points": len(trusted),
             "rotation_sd_deg": float(np.nanmedian(rotation_sd)) if np.isfinite(rotation_sd).any() else None,
             "observations_per_frame": float(np.mean([len(v.points) for v in registered])),
             "mean_track_length": float(reconstruction.compute_mean_track_length()),
             "reprojection_error_px": float(reconstruction.compute_mean_reprojection_error()),
             "camera_model": camera.model_name}
    return SfmModel(K, int(camera.width), int(camera.height), views, undistort, stats)


# ---------------------------------------------------------------------------------------------- running
def _quiet_colmap() -> None:
    """COLMAP's own log: fatal errors only (its INFO lines are per image and per bundle adjustment; what fails is
    raised as an `SfmError` that says why)."""
    import pycolmap

    pycolmap.logging.minloglevel = 3
    pycolmap.logging.stderrthreshold = 3


def colmap_option_pairs(texts) -> tuple:
    """"STAGE.NAME=VALUE" texts (a command line's) → `SfmSettings.colmap` pairs; SfmError on a malformed one."""
    pairs = []
    for text in texts:
        name, equals, value = text.partition("=")
        if not equals or name.split(".")[0] not in COLMAP_STAGES or "." not in name:
            raise SfmError(f"a COLMAP option is STAGE.NAME=VALUE with STAGE one of {', '.join(COLMAP_STAGES)}, "
                           f"got {text!r}")
        pairs.append((name, value))
    return tuple(pairs)


def set_colmap_options(stage: str, options, pairs) -> None:
    """Set the `SfmSettings.colmap` pairs of `stage` on that stage's pycolmap options object (FeatureExtractionOptions,
    FeatureMatchingOptions, TwoViewGeometryOptions, or the mapper's Global/IncrementalPipelineOptions). A name is
    a dotted path under it ("mapper.bundle_adjustment.ceres.loss_function_type"); the value, text or not, is read
    as the type the option has (a number, true/false, an enum member's name). SfmError names a wrong one."""
    for name, value in pairs:
        if name.split(".")[0] != stage:
            continue
        *path, last = name.split(".")[1:]
        target = options
        try:
            for part in path:
                target = getattr(target, part)
            current = getattr(target, last)
        except AttributeError:
            raise SfmError(f"COLMAP has no option {name!r} ({type(options).__name__})") from None
        try:
            if hasattr(type(current), "__members__"):  # an enum
                value = type(current).__members__[str(value).upper()]
            elif isinstance(current, bool):
                text = str(value).lower()
                if text not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                value = text in ("true", "1")
            elif isinstance(current, (int, float)):
                value = type(current)(value)
            setattr(target, last, value)
        except (KeyError, TypeError, ValueError):
            raise SfmError(f"COLMAP's {name} cannot be {value!r} (it is {current!r})") from None


def highlights(frame: np.ndarray, saturated: int = 230, relative: float = 1.3, radius: int = 15) -> np.ndarray:
    """(H, W) bool: the specular highlights of an (H, W, 3) uint8 RGB frame, near-saturated pixels and pixels
    `relative` times brighter than their surroundings' median (a `radius` px box), grown by 3 px. The light rides on
    the endoscope, so a highlight follows the camera, not the wall: a feature on one triangulates far off."""
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    surroundings = cv2.medianBlur(grey, 2 * radius + 1).astype(np.float32)
    bright = (grey >= saturated) | ((grey > 100) & (grey > relative * surroundings))
    return cv2.dilate(bright.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)


def equalised(frame: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB with its lightness (CIE L*) equalised by CLAHE: the faint texture of wet tissue,
    which SIFT misses at its own contrast, brought out for the features."""
    lab = cv2.cvtColor(frame, cv2.COLOR_RGB2LAB)
    lab[..., 0] = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)


def run_sfm(frames: list[np.ndarray], K: np.ndarray | None = None, mask: np.ndarray | None = None,
            settings: SfmSettings = SfmSettings(), progress: Callable[[str, int, int], None] | None = None,
            workdir: str | Path | None = None) -> SfmModel:
    """Structure from motion of a sequence: SIFT features, sequential matching, global or incremental mapping
    (`settings.mapper`), the model with the most registered frames.

    frames: F (H, W, 3) uint8 RGB frames of one size, in recording order; K: pixel intrinsics (3, 3) at that
    size (fixed unless `settings.refine_intrinsics`), or None to let COLMAP find a camera of
    `settings.camera_model` (frames then come back undistorted through `SfmModel.undistort`); mask: (H, W) bool,
    True where the frames see tissue (features only there). `progress(stage, done, total)` is called per frame of each stage ("features",
    "matching", "mapping"). The database and images are written to `workdir` (a temporary folder by default).
    """
    import pycolmap

    if settings.mapper not in MAPPERS:
        raise SfmError(f"the mapper must be one of {', '.join(MAPPERS)}, got {settings.mapper!r}")
    if settings.camera_model not in FOUND_CAMERA_MODELS:
        raise SfmError(f"the camera model must be one of {', '.join(FOUND_CAMERA_MODELS)}, got "
                       f"{settings.camera_model!r}")
    if len(frames) < settings.min_frames:
        raise SfmError(f"structure from motion needs at least {settings.min_frames} frames, got {len(frames)}")
    shapes = {frame.shape for frame in frames}
    if len(shapes) > 1 or len(next(iter(shapes))) != 3:
        raise SfmError(f"the frames must be (H, W, 3) of one size, got {sorted(shapes)[:4]}")
    height, width = frames[0].shape[:2]
    if mask is not None and mask.shape != (height, width):
        raise SfmError(f"the field-of-view mask is {mask.shape[::-1]} (width, height), the frames "
                       f"{(width, height)}")
    for stage, options in zip(COLMAP_STAGES, (pycolmap.FeatureExtractionOptions, pycolmap.FeatureMatchingOptions,
                                              pycolmap.TwoViewGeometryOptions, pycolmap.GlobalPipelineOptions
                                              if settings.mapper == "global" else pycolmap.IncrementalPipelineOptions)):
        set_colmap_options(stage, options(), settings.colmap)  # a wrong option fails before the work starts
    _quiet_colmap()
    pycolmap.set_random_seed(settings.seed)
    report = progress or (lambda stage, done, total: None)
    with tempfile.TemporaryDirectory(prefix="monopcc_sfm_") as scratch:
        root = Path(workdir or scratch)
        images = root / "images"
        images.mkdir(parents=True, exist_ok=True)
        names = [f"{i:06d}.png" for i in range(len(frames))]
        for name, frame in zip(names, frames):
            cv2.imwrite(str(images / name), cv2.cvtColor(equalised(frame) if settings.equalise else frame,
                                                         cv2.COLOR_RGB2BGR))
        database = root / "database.db"
        database.unlink(missing_ok=True)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = settings.camera_model
        if K is not None:
            reader.camera_model = "PINHOLE"
            reader.camera_params = ",".join(str(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2] + _COLMAP_PIXEL,
                                                                    K[1, 2] + _COLMAP_PIXEL))
        if mask is not None or settings.mask_highlights:
            masks = root / "masks"  # COLMAP's per-image masks: NAME.png for image NAME, 0 = no feature
            masks.mkdir(exist_ok=True)
            for name, frame in zip(names, frames):
                keep = np.ones((height, width), bool) if mask is None else mask.copy()
                if settings.mask_highlights:
                    keep &= ~highlights(frame)
                cv2.imwrite(str(masks / f"{name}.png"), np.where(keep, 255, 0).astype(np.uint8))
            reader.mask_path = str(masks)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.sift.max_num_features = settings.max_features
        extraction.sift.peak_threshold = settings.peak_threshold
        extraction.num_threads = 1
        set_colmap_options("extraction", extraction, settings.colmap)
        chunk = 16  # images per call, for the progress; every call after the first adds to the first's camera
        for start in range(0, len(names), chunk):
            pycolmap.extract_features(database, images, image_names=names[start:start + chunk],
                                      camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
            if start == 0:
                with pycolmap.Database.open(database) as opened:
                    reader.existing_camera_id = opened.read_all_cameras()[0].camera_id
            report("features", min(start + chunk, len(names)), len(names))
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = settings.overlap
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = 1
        set_colmap_options("matching", matching, settings.colmap)
        verification = pycolmap.TwoViewGeometryOptions()
        set_colmap_options("verification", verification, settings.colmap)
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
        report("matching", len(names), len(names))
        (root / "sparse").mkdir(exist_ok=True)
        if settings.mapper == "global":
            options = pycolmap.GlobalPipelineOptions()
            options.random_seed = options.mapper.random_seed = settings.seed
            options.num_threads = options.mapper.num_threads = 1
            options.min_num_matches = 10
            ba = options.mapper.bundle_adjustment
            ba.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, MAPPER_LOSS)
            if K is not None and not settings.refine_intrinsics:
                ba.refine_focal_length = ba.refine_extra_params = ba.refine_principal_point = False
            set_colmap_options("mapping", options, settings.colmap)
            models = pycolmap.global_mapping(database, images, root / "sparse", options=options)
        else:
            options = pycolmap.IncrementalPipelineOptions()
            options.random_seed = options.mapper.random_seed = options.triangulation.random_seed = settings.seed
            options.min_num_matches = 10
            options.num_threads = 1
            options.mapper.init_min_num_inliers = settings.min_inliers
            options.mapper.abs_pose_min_num_inliers = max(settings.min_inliers // 2, 6)
            options.mapper.abs_pose_min_inlier_ratio = 0.1
            options.mapper.init_min_tri_angle = 4.0
            if K is not None and not settings.refine_intrinsics:
                options.ba_refine_focal_length = options.ba_refine_extra_params = False
                options.ba_refine_principal_point = False
                options.mapper.abs_pose_refine_focal_length = options.mapper.abs_pose_refine_extra_params = False
            set_colmap_options("mapping", options, settings.colmap)
            registered = [0]

            def next_image():
                registered[0] += 1
                report("mapping", min(registered[0], len(names)), len(names))

            models = pycolmap.incremental_mapping(database, images, root / "sparse", options=options,
                                                  next_image_callback=next_image)
        report("mapping", len(names), len(names))
        if not models:
            raise SfmError(f"COLMAP registered no pair of the {len(frames)} frames: too little texture, overlap or "
                           "parallax between them")
        best = max(models.values(), key=lambda model: model.num_reg_images())
        motions = two_view_motions(database, best, names)
    direction = two_view_direction_deg(motions, best)
    restarted = None
    if settings.restart and direction is not None and direction > TWO_VIEW_DISAGREEMENT_DEG:
        report("restart", 0, 1)
        restart = two_view_restart(best, motions, names, K is None or settings.refine_intrinsics)
        again = None if restart is None else two_view_direction_deg(motions, restart)
        restarted = {"before_deg": direction, "after_deg": again,  # kept where the two views no longer contradict it
                     "kept": again is not None and again <= TWO_VIEW_DISAGREEMENT_DEG}
        if restarted["kept"]:
            best, direction = restart, again
        report("restart", 1, 1)
    model = sfm_model(best, names, settings)
    model.stats["two_view_direction_deg"] = direction
    model.stats["two_view_restart"] = restarted
    return model


# ---------------------------------------------------------------------------------------------- writing
def write_sfm_bag(model: SfmModel, frames: list[np.ndarray], stamps_ns: list[int], output: str | Path,
                  storage: str = "mcap", progress: Callable[[int], None] | None = None) -> Path:
    """The recording with its SfM truth as a new bag (`monopcc.data.bag` layout): every frame (undistorted where
    the camera has distortion) with CameraInfo of the pinhole K, and for registered frames the sparse 32FC1 depth
    (`SfmModel.sparse_depth`, 0 where no point) and the pose on /ground_truth/odom (`SfmModel.odom_T_cam`). Its
    metadata says the scale is SfM's (`DEPTH_SCALE_KEY`) and holds the model's `stats` (`SFM_STATS_KEY`)."""
    from .bag import DEPTH_SCALE_KEY, RecordingWriter

    if len(frames) != len(model.views) or len(stamps_ns) != len(frames):
        raise SfmError(f"{len(frames)} frames and {len(stamps_ns)} stamps for a model of {len(model.views)} frames")
    odom_T_cam = model.odom_T_cam()
    with RecordingWriter(output, storage, compress=True) as writer:
        writer.describe(DEPTH_SCALE_KEY, SCALE_NOTE)
        writer.describe(SFM_STATS_KEY, json.dumps(model.stats, sort_keys=True))
        for index, (frame, stamp) in enumerate(zip(frames, stamps_ns)):
            if frame.shape[:2] != (model.height, model.width):
                raise SfmError(f"frame {index} is {frame.shape[1]}×{frame.shape[0]}, the model's camera "
                               f"{model.width}×{model.height}")
            image = model.undistort(frame) if model.undistort is not None else frame
            writer.write_frame(int(stamp), image, model.K, model.sparse_depth(index), odom_T_cam[index])
            if progress is not None:
                progress(index + 1)
    return Path(output)
