"""Evaluation of trained networks on recordings with ground truth, in one place: reading a sequence,
per-frame depth errors (with the constant-depth floor and the correlation that reveal a collapse),
pose ATE/RE of snippets, trajectory alignment, paired t-tests, summaries, and the scores of the
robustness benchmark under the corruptions of `monopcc.evaluation.corruption`. The trainer's validation, `training/evaluate.py`,
the demo and the benchmarks call it; the metrics themselves are `monopcc.evaluation.metrics`.

Depth (per frame, then averaged): the prediction is resized to the ground truth's resolution, the
mask keeps ground truth in (gt_min_depth, gt_max_depth), the prediction is median-scaled per frame
(off for metric models) and clipped, as the official evaluation. Pose: ATE of 5-frame snippets with
one least-squares scale (SfMLearner convention) and RE, and the path ratio: the snippet's distance travelled
at the model's stored metric scale ÷ the true one (1 for metric odometry; ATE is blind to it).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_DEPTH_GT_TOPIC, COMPRESSED_IMAGE_TOPIC, DEPTH_GT_TOPIC,
                              IMAGE_TOPIC, ODOM_GT_TOPIC, BagReader, deserialize, depth_from_msg, header_stamp_ns,
                              image_from_msg)
from monopcc.data.fov import recording_mask, resized_mask
from monopcc.data.sfm import recorded_stats, uncertainty_warning
from monopcc.evaluation.corruption import corrupt
from monopcc.geometry import disp_to_depth
from monopcc.inference.live import SCALE_WINDOWS, OdometryScale, PairTracks
from monopcc.messages import K_normalised_from_camera_info, K_pixels, pose_from_odometry
from monopcc.evaluation.metrics import (DEPTH_ERROR_NAMES, accumulate_local_poses, collapse_diagnostics, evaluate_depth_image,
                                        evaluate_pose_snippets, local_motions, path_length_ratios, range_saturation)

DIAGNOSTIC_NAMES = ("floor_abs_rel", "correlation", "range_saturation_near", "range_saturation_far")
POSE_METRICS = ("ate", "re", "path_ratio")
from monopcc.networks import pose_target_to_source


@torch.no_grad()
def predict_disparity(depth_net: nn.Module, images: torch.Tensor, min_depth: float, max_depth: float) -> np.ndarray:
    """Scaled disparity at full network resolution: images (B,3,H,W) in [0,1] -> (B,H,W) float32.

    Depth in model units is 1/disparity (`disp_to_depth`); the net is put in eval mode and restored.
    """
    was_training = depth_net.training
    depth_net.eval()
    try:
        disp = depth_net(images)[0]
    finally:
        depth_net.train(was_training)
    scaled_disp, _ = disp_to_depth(disp.float(), min_depth, max_depth)
    return scaled_disp[:, 0].cpu().numpy()


@torch.no_grad()
def predict_local_poses(pose_net: nn.Module, frames: torch.Tensor) -> np.ndarray:
    """Motion between consecutive frames (N,3,H,W) -> (N−1,4,4) float64, entry i = T_{i+1→i}: the pose of
    frame i+1 in frame i's camera, as `metrics.local_motions` gives the ground truth (what
    `metrics.evaluate_pose_snippets` chains)."""
    was_training = pose_net.training
    pose_net.eval()
    try:
        T_target_to_source = pose_target_to_source(pose_net, frames[1:], frames[:-1], -1)
    finally:
        pose_net.train(was_training)
    return T_target_to_source.double().cpu().numpy()


def summarise(rows: list[dict]) -> dict:
    """Mean of each depth error (and collapse diagnostic) over frames, plus the frame count and the median
    median-scaling ratio."""
    out = {name: float(np.mean([r[name] for r in rows])) for name in DEPTH_ERROR_NAMES + DIAGNOSTIC_NAMES
           if all(name in r for r in rows)}
    out["frames"] = len(rows)
    if all("points" in r for r in rows):
        out["points_per_frame"] = float(np.mean([r["points"] for r in rows]))
    out["median_ratio"] = float(np.median([r["ratio"] for r in rows]))
    return out


def evaluate_depth(depth_net: nn.Module, dataset, min_depth: float, max_depth: float, gt_min_depth: float,
                   gt_max_depth: float, max_frames: int = 64, batch_size: int = 8,
                   device: str | torch.device = "cpu") -> dict | None:
    """Median-scaled depth errors on up to `max_frames` evenly spaced items of a dataset whose items carry
    `depth_gt` (1,H,W) metres; None when it has none. Returns `summarise` of the per-frame rows."""
    if len(dataset) == 0 or "depth_gt" not in dataset[0]:
        return None
    indices = np.unique(np.linspace(0, len(dataset) - 1, min(max_frames, len(dataset))).round().astype(int))
    rows = []
    for start in range(0, len(indices), batch_size):
        items = [dataset[int(i)] for i in indices[start:start + batch_size]]
        images = torch.stack([item["frames"][0] for item in items]).to(device)
        for item, disp in zip(items, predict_disparity(depth_net, images, min_depth, max_depth)):
            gt = item["depth_gt"][0].numpy()
            errors, ratio = evaluate_depth_image(gt, disp, gt_min_depth, gt_max_depth)
            rows.append({**errors, **collapse_diagnostics(gt, disp, gt_min_depth, gt_max_depth), "ratio": ratio,
                         **range_saturation(gt, disp, min_depth, max_depth, gt_min_depth, gt_max_depth)})
    return summarise(rows)


# -------------------------------------------------------------------------------------------- sequences
@dataclass
class EvalSettings:
    median_scaling: bool = True
    gt_min_depth: float = 1e-3
    gt_max_depth: float = float("inf")
    frame_step: int = 1
    max_frames: int | None = None
    batch_size: int = 8
    pictures: int = 6
    image_topic: str | None = None
    depth_topic: str | None = None
    pose_topic: str | None = None
    device: str = "cpu"
    scale_from_odometry: bool = False  # metric depth at the scale `OdometryScale` measures live from the poses
    scale_method: str = "triangulation"  # how it measures the path in model units (`SCALE_WINDOWS`)
    fov_mask: str | None = None  # field of view: None/"none" all pixels, "auto" (`recording_mask`) or a mask file


@dataclass
class SequenceFrame:
    stamp_ns: int
    image: np.ndarray                # (H,W,3) uint8 RGB
    depth: np.ndarray | None         # (H,W) metres, NaN invalid
    odom_T_cam: np.ndarray | None    # (4,4)
    K_normalised: np.ndarray | None = None  # (3,3), the bag's first CameraInfo


def _pick_topic(reader: BagReader, given: str | None, candidates: tuple, required: bool) -> str | None:
    if given is not None:
        reader.require(given)
        return given
    for topic in candidates:
        if topic in reader.topics:
            return topic
    if required:
        reader.require(candidates[0])  # raises, listing the bag's topics
    return None


def read_sequence(bag: str | Path, settings: EvalSettings) -> list[SequenceFrame]:
    """Every `frame_step`-th image of a bag (up to `max_frames`) with the ground truth of the same stamp.
    A bag whose depth is not in metres (structure from motion: `BagReader.depth_scale`) is refused unless
    `settings.median_scaling`."""
    with BagReader(bag) as reader:
        if reader.depth_scale is not None and not settings.median_scaling:
            raise ValueError(f"bag {reader.path}: its depth and poses are at a scale of their own ({reader.depth_scale}),"
                             " not metres: score it median-scaled (without --no-median-scaling or "
                             "--scale-from-odometry)")
        image_topic = _pick_topic(reader, settings.image_topic, (IMAGE_TOPIC, COMPRESSED_IMAGE_TOPIC), True)
        depth_topic = _pick_topic(reader, settings.depth_topic, (DEPTH_GT_TOPIC, COMPRESSED_DEPTH_GT_TOPIC), False)
        pose_topic = _pick_topic(reader, settings.pose_topic, (ODOM_GT_TOPIC,), False)
        info_topic = _pick_topic(reader, None, (CAMERA_INFO_TOPIC,), False)
        K_normalised = next((K_normalised_from_camera_info(m) for _, _, m in reader.messages([info_topic])), None) \
            if info_topic else None
        images, depths, poses = [], {}, {}
        for topic, _, raw in reader.raw_messages([t for t in (image_topic, depth_topic, pose_topic) if t]):
            stamp = header_stamp_ns(raw)
            if topic == image_topic:
                images.append((stamp, raw))
            elif topic == depth_topic:
                depths[stamp] = raw
            else:
                poses[stamp] = pose_from_odometry(deserialize(raw, reader.topics[topic]))
        images = sorted(images, key=lambda item: item[0])[::settings.frame_step][:settings.max_frames]
        return [SequenceFrame(stamp, image_from_msg(deserialize(raw, reader.topics[image_topic])),
                              depth_from_msg(deserialize(depths[stamp], reader.topics[depth_topic]))
                              if stamp in depths else None, poses.get(stamp), K_normalised)
                for stamp, raw in images]


# ------------------------------------------------------------------------------------------ evaluation
@dataclass
class Evaluation:
    """Per-frame depth rows, per-snippet pose errors and what the pictures need."""

    model: str
    rows: list = field(default_factory=list)             # one dict per frame: bag, stamp_ns, errors, ratio
    snippets: dict = field(default_factory=lambda: {name: [] for name in POSE_METRICS})
    trajectories: list = field(default_factory=list)     # per bag: (gt odom_T_cam (N,4,4), pred local (N−1,4,4) m)
    pictures: list = field(default_factory=list)         # (name, image, pred depth m, gt depth m)

    def summary(self) -> dict:
        out = {"model": self.model, "frames": len(self.rows)}
        out |= summarise(self.rows) if self.rows else {name: None for name in DEPTH_ERROR_NAMES + DIAGNOSTIC_NAMES}
        for name in POSE_METRICS:
            values = self.snippets[name]
            out[f"{name}_mean"] = float(np.mean(values)) if values else None
            out[f"{name}_std"] = float(np.std(values)) if values else None
        out["snippets"] = len(self.snippets["ate"])
        return out


def metres_per_model_unit(model) -> float:
    """Metres per depth unit of a `monopcc.inference.model_file.LoadedModel` (its calibrated metric scale)."""
    return model.metric_scale * (1e-3 if model.depth_unit == "mm" else 1.0)


def network_input(images: list, model, device) -> torch.Tensor:
    """(H,W,3) uint8 RGB images -> (B,3,h,w) float in [0,1] at the model's input size (area resampling)."""
    size = (model.input_width, model.input_height)
    batch = np.stack([cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in images])
    return torch.from_numpy(batch).permute(0, 3, 1, 2).float().div(255.0).to(device)


def odometry_scales(model, frames: list, settings: EvalSettings) -> list[tuple[float, str]]:
    """Per frame, the metric scale (metres per model unit) and its source that `OdometryScale` gives a node fed
    the bag's recorded poses and, by `settings.scale_method`, each frame's `PairTracks` at its depth or
    the model's PoseNet motion, up to that frame (causal: as live; depth_node computes the same)."""
    if any(f.odom_T_cam is None for f in frames):
        raise ValueError("scale_from_odometry needs a recorded pose for every frame (the bag's odometry topic)")
    if settings.scale_method not in SCALE_WINDOWS:
        raise ValueError(f"scale_method must be one of {', '.join(SCALE_WINDOWS)}, got {settings.scale_method!r}")
    images = torch.cat([network_input([f.image for f in frames[i:i + settings.batch_size]], model, "cpu")
                        for i in range(0, len(frames), settings.batch_size)])
    if settings.scale_method == "posenet":
        lengths = [None] + [float(np.linalg.norm(T[:3, 3])) for T in np.concatenate(
            [predict_local_poses(model.pose_net, images[i:i + settings.batch_size + 1].to(settings.device))
             for i in range(0, len(images) - 1, settings.batch_size)])] if len(frames) > 1 else [None]
    else:
        lengths = [None]
        for index in range(1, len(frames)):
            frame = frames[index]
            disparity = predict_disparity(model.depth_net, images[index:index + 1].to(settings.device),
                                          model.min_depth, model.max_depth)[0]
            depth = 1.0 / cv2.resize(disparity, frame.image.shape[1::-1], interpolation=cv2.INTER_LINEAR)
            K = frame.K_normalised if frame.K_normalised is not None else model.K_normalised
            lengths.append(PairTracks.of(frame.image, frames[index - 1].image, K_pixels(K, *frame.image.shape[:2]),
                                         depth).length)
    estimator = OdometryScale(metres_per_model_unit(model), window=SCALE_WINDOWS[settings.scale_method],
                              min_frames=min(5, SCALE_WINDOWS[settings.scale_method]))
    scales = []
    for index, frame in enumerate(frames):
        estimator.add_pose(frame.stamp_ns, frame.odom_T_cam)
        if lengths[index] is not None:
            estimator.add_length(frames[index - 1].stamp_ns, frame.stamp_ns, lengths[index])
        estimate = estimator.estimate(frame.stamp_ns)
        scales.append((estimate.value, estimate.source))
    return scales


def evaluate_model(model, bags: list, settings: EvalSettings, name: str | None = None,
                   corruption: tuple[str, int] | None = None, seed: int = 0) -> Evaluation:
    """Depth errors per frame and pose errors per snippet over all bags, for a `LoadedModel`; with
    `corruption` (kind, severity) the images are corrupted first (drawn from `seed` per bag and frame).
    With `settings.scale_from_odometry` each frame's depth is metric at `odometry_scales`' scale (rows then
    carry `frame_index`, `scale` and `scale_source`). Each row counts the ground-truth pixels scored (`points`:
    all valid pixels of dense truth, the points of sparse truth); with `settings.fov_mask` only those inside the
    field of view count. The path ratio is left out where the bag's poses are not in metres."""
    result = Evaluation(name or str(model.path))
    to_metres = metres_per_model_unit(model)
    if settings.scale_from_odometry and settings.median_scaling:
        raise ValueError("scale_from_odometry scores metric depth: switch median scaling off")
    for bag_index, bag in enumerate(bags):
        frames = read_sequence(bag, settings)
        with BagReader(bag) as reader:
            metric_poses = reader.depth_scale is None
            truth_warning = uncertainty_warning(recorded_stats(reader))
        if truth_warning:
            warnings.warn(f"bag {bag}: its structure-from-motion truth: {truth_warning}")
        mask = recording_mask(bag, [f.image for f in frames], settings.fov_mask) if frames else None
        if mask is not None:
            for frame in frames:
                if frame.depth is not None:
                    frame.depth = np.where(resized_mask(mask, *frame.depth.shape), frame.depth, np.nan)
        if corruption is not None:
            for i, frame in enumerate(frames):
                frame.image = corrupt(frame.image, *corruption, np.random.default_rng([seed, bag_index, i]))
        picture_at = set(np.linspace(0, len(frames) - 1, settings.pictures).round().astype(int).tolist()) \
            if settings.pictures and frames else set()
        scales = odometry_scales(model, frames, settings) if settings.scale_from_odometry else None
        inputs = []
        for start in range(0, len(frames), settings.batch_size):
            chunk = frames[start:start + settings.batch_size]
            images = network_input([f.image for f in chunk], model, settings.device)
            inputs.append(images.cpu())
            disparities = predict_disparity(model.depth_net, images, model.min_depth, model.max_depth)
            for offset, (frame, disp) in enumerate(zip(chunk, disparities)):
                if frame.depth is None:
                    continue
                scale = 1.0 if settings.median_scaling else to_metres
                extra = {}
                if scales is not None:
                    scale, source = scales[start + offset]
                    extra = {"frame_index": start + offset, "scale": scale, "scale_source": source}
                errors, ratio = evaluate_depth_image(frame.depth, disp, settings.gt_min_depth, settings.gt_max_depth,
                                                     settings.median_scaling, scale)
                with np.errstate(invalid="ignore"):
                    points = int(np.count_nonzero((frame.depth > settings.gt_min_depth)
                                                  & (frame.depth < settings.gt_max_depth)))
                result.rows.append({"bag": str(bag), "stamp_ns": frame.stamp_ns, **errors, "ratio": ratio, **extra,
                                    "points": points,
                                    **collapse_diagnostics(frame.depth, disp, settings.gt_min_depth,
                                                           settings.gt_max_depth),
                                    **range_saturation(frame.depth, disp, model.min_depth, model.max_depth,
                                                       settings.gt_min_depth, settings.gt_max_depth)})
                if start + offset in picture_at:
                    pred = cv2.resize(1.0 / disp, frame.depth.shape[::-1])
                    pred = pred * (ratio if settings.median_scaling else scale)
                    if mask is not None:  # depth where the scope sees, as depth_node publishes it
                        pred[~resized_mask(mask, *pred.shape)] = np.nan
                    result.pictures.append((f"{Path(bag).name}_{start + offset:05d}", frame.image, pred, frame.depth))
        if len(frames) >= 2 and all(f.odom_T_cam is not None for f in frames):
            images = torch.cat(inputs)
            pred_local = np.concatenate([predict_local_poses(model.pose_net, images[i:i + settings.batch_size + 1]
                                                             .to(settings.device))
                                         for i in range(0, len(images) - 1, settings.batch_size)])
            pred_local[:, :3, 3] *= to_metres
            gt = np.stack([f.odom_T_cam for f in frames])
            gt_local = local_motions(gt)
            ates, res = evaluate_pose_snippets(gt_local, pred_local)
            result.snippets["ate"] += ates.tolist()
            result.snippets["re"] += res.tolist()
            if metric_poses:
                result.snippets["path_ratio"] += path_length_ratios(gt_local, pred_local).tolist()
            result.trajectories.append((str(bag), gt, pred_local))
    if not result.rows and not result.snippets["ate"]:
        raise ValueError(f"no ground truth (depth or pose) in {', '.join(map(str, bags))}")
    return result


def paired_test(a: Evaluation, b: Evaluation) -> dict:
    """Per metric: means of both and the paired t-test p-value over the same frames (or snippets; the pose
    metrics only where both have them)."""
    from scipy.stats import ttest_rel

    keys_a = [(r["bag"], r["stamp_ns"]) for r in a.rows]
    if keys_a != [(r["bag"], r["stamp_ns"]) for r in b.rows]:
        raise ValueError("the two evaluations cover different frames")
    out = {}
    pairs = [(name, [r[name] for r in a.rows], [r[name] for r in b.rows])
             for name in DEPTH_ERROR_NAMES + ("correlation",)]
    pairs += [(name, a.snippets[name], b.snippets[name]) for name in POSE_METRICS if a.snippets[name] and b.snippets[name]]
    for name, values_a, values_b in pairs:
        if not values_a:
            continue
        test = ttest_rel(values_a, values_b)
        out[name] = {"a": float(np.mean(values_a)), "b": float(np.mean(values_b)),
                     "p_value": float(test.pvalue) if np.isfinite(test.pvalue) else None, "n": len(values_a)}
    return out


# ------------------------------------------------------------------------------------------ trajectories
def align_trajectory(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> np.ndarray:
    """pred (N,3) mapped onto gt (N,3) by the least-squares similarity (Umeyama: scale, rotation, translation)."""
    mu_gt, mu_pred = gt_xyz.mean(0), pred_xyz.mean(0)
    g, p = gt_xyz - mu_gt, pred_xyz - mu_pred
    U, S, Vt = np.linalg.svd(g.T @ p / len(g))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    variance = (p ** 2).sum() / len(p)
    scale = np.trace(np.diag(S) @ D) / variance if variance > 0 else 1.0
    return (scale * (R @ p.T)).T + mu_gt


def aligned_trajectory(odom_T_cam: np.ndarray, pred_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ground-truth positions (N,3) from the first frame, predicted positions (N,3) chained from the
    local motions (N−1,4,4) and Umeyama-aligned to them)."""
    gt_xyz = (np.linalg.inv(odom_T_cam[0]) @ odom_T_cam)[:, :3, 3]
    return gt_xyz, align_trajectory(gt_xyz, accumulate_local_poses(pred_local)[0])


def evaluate_corruptions(model, bags: list, settings: EvalSettings, corruptions: list, name: str | None = None
                         ) -> dict:
    """{(kind, severity): Evaluation} of `model` on `bags` under each corruption of `corruption_list`."""
    return {key: evaluate_model(model, bags, settings, name, corruption=key) for key in corruptions}


def degradation(clean: Evaluation, corrupted: Evaluation, metric: str = "abs_rel") -> np.ndarray:
    """Per frame, the corrupted minus the clean error (both evaluations cover the same frames)."""
    if [(r["bag"], r["stamp_ns"]) for r in clean.rows] != [(r["bag"], r["stamp_ns"]) for r in corrupted.rows]:
        raise ValueError("the clean and corrupted evaluations cover different frames")
    return np.array([c[metric] - r[metric] for r, c in zip(clean.rows, corrupted.rows)])


def degradation_test(clean_a: Evaluation, corrupted_a: Evaluation, clean_b: Evaluation, corrupted_b: Evaluation,
                     metric: str = "abs_rel") -> dict:
    """Whether model A degrades less than B from clean to corrupted: ratio of the mean degradations
    (A / B) and the paired t-test over frames of their per-frame degradations."""
    from scipy.stats import ttest_rel

    a, b = degradation(clean_a, corrupted_a, metric), degradation(clean_b, corrupted_b, metric)
    if len(a) != len(b):
        raise ValueError("the two models were evaluated on different frames")
    test = ttest_rel(a, b)
    return {"degradation_a": float(a.mean()), "degradation_b": float(b.mean()),
            "ratio": float(a.mean() / b.mean()) if b.mean() != 0 else None,
            "p_value": float(test.pvalue) if np.isfinite(test.pvalue) else None, "n": int(len(a))}


# ----------------------------------------------------------------------------------- structure from motion
def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle (degrees) of a rotation matrix (3, 3)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def sfm_agreement(model, odom_T_cam: list, depths: list, K: np.ndarray | None = None) -> dict:
    """How an `monopcc.data.sfm.SfmModel` agrees with a recording's truth: per frame the true pose (4, 4) in
    `odom` and the true depth (H, W) metres (NaN invalid) at the model's size, in the model's frame order. K: the
    true pixel intrinsics (3, 3) where the model found its own camera: each point is then looked up where its ray
    through the found camera meets the true image (a wrong camera scores as wrong), and focal_ratio is the found
    focal length ÷ the true one.

    registered: the share of frames registered; rotation_error_deg: median over consecutive registered pairs of
    the angle between their SfM and true relative rotations (true_rotation_deg: the true one's median);
    direction_error_deg: the same for the translation's direction; depth_abs_rel: the sparse depth's Abs Rel
    against the dense truth at its pixels after one scale for the whole sequence (the median ratio), with
    points_per_frame scored."""
    sfm = model.odom_T_cam()
    rotation, direction, truth_rotation = [], [], []
    for a, b in zip(range(len(sfm) - 1), range(1, len(sfm))):
        if sfm[a] is None or sfm[b] is None:
            continue
        estimated = np.linalg.inv(sfm[a]) @ sfm[b]
        true = np.linalg.inv(odom_T_cam[a]) @ odom_T_cam[b]
        rotation.append(rotation_angle_deg(estimated[:3, :3].T @ true[:3, :3]))
        truth_rotation.append(rotation_angle_deg(true[:3, :3]))
        t_e, t_t = estimated[:3, 3], true[:3, 3]
        if np.linalg.norm(t_e) > 0 and np.linalg.norm(t_t) > 0:
            cosine = t_e @ t_t / np.linalg.norm(t_e) / np.linalg.norm(t_t)
            direction.append(float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))))
    estimated_depth, true_depth, counts = [], [], []
    for index, depth in enumerate(depths):
        sparse = model.sparse_depth(index, K)
        if sparse is None:
            continue
        with np.errstate(invalid="ignore"):
            both = (sparse > 0) & np.isfinite(depth) & (depth > 0)
        estimated_depth.append(sparse[both])
        true_depth.append(depth[both])
        counts.append(int(both.sum()))
    estimated_depth, true_depth = np.concatenate(estimated_depth or [[]]), np.concatenate(true_depth or [[]])
    scale = float(np.median(true_depth / estimated_depth)) if true_depth.size else float("nan")
    return {"frames": len(sfm), "registered": float(np.mean([p is not None for p in sfm])),
            "rotation_error_deg": float(np.median(rotation)) if rotation else None,
            "true_rotation_deg": float(np.median(truth_rotation)) if truth_rotation else None,
            "direction_error_deg": float(np.median(direction)) if direction else None,
            "depth_abs_rel": float(np.mean(np.abs(estimated_depth * scale - true_depth) / true_depth))
            if true_depth.size else None,
            "points_per_frame": float(np.mean(counts)) if counts else 0.0,
            "focal_ratio": None if K is None else float(model.K[0, 0] / K[0, 0])}
