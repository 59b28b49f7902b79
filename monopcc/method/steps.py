"""The losses of one training step, for each phase of MonoPCC.

Warm-up: the Monodepth2 objective (forward warping s→t, auto-masking, per-pixel minimum over sources,
edge-aware smoothness). Follow-up: the photometric-invariant cycle constraint. The first-warp nets
(the EMA copy) give D_s and T_s→t for the warp t→s, STM restores the source's structure, the live nets
give D_t and T_t→s for the warp back, and

    L = L_pht(I_t, I_t⇄s) + λ_pcp·L_pcp(F_t, F_s→t) + smoothness.

F are the features of the first-warp (EMA) depth encoder, computed without gradient: F_t = E(I_t)
and F_s→t = E(I_s) warped into the target view along the live (D_t, T_t→s) warp at the finest scale,
the same grid that brings I_t⇄s back (following the paper's arrow notation, s→t is "from the source
into the target view"). E(I_s) is the very feature pass that gives D_s, so it costs nothing extra.
Only that warp, the geometry being learnt, receives the L_pcp gradient: features that the loss could
also move would let it shrink by making them alike. Features compare structure rather than raw
intensity, so this term stays meaningful under the source's different brightness.

The cycle term takes the per-pixel minimum over sources without auto-masking: the identity
comparison L(I_t, I_s) that auto-masking needs is exactly the brightness-sensitive one the cycle
avoids.

With `motion = "odometry"` every warp (both of the cycle's) moves with the camera motion the batch carries
(the bags' pose topic, e.g. a robot's kinematics) instead of the nets', its translation in model depth units
(metres ÷ `odometry_scale`), so the depth learns that scale; the PoseNet then learns the known motion by
regression (`pose_regression_loss` on the target's points at the detached D_t), a term only it receives.
With `motion = "flow"` the warps take their rotation and translation direction from two-view geometry on
optical flow (`monopcc.data.two_view`, no sensor) and the translation's length from the PoseNet; the PoseNet
learns that rotation and direction by the same regression. `motion = "sfm"` is the same with the motion of a
structure-from-motion reconstruction of the recording (`monopcc.data.sfm`), whose sparse points may also pull
the depth's shape (`sparse_depth_loss`, weight `sparse_depth_weight`).

With `pcp_features = "imagenet"` F are the features of a frozen ImageNet EfficientNet-Lite0 on the
un-augmented I_t and I_s instead (the authors' later runs used a frozen pretrained network at λ ≈ 1e-3).

Batches are dicts as `monopcc.data.dataset.BagTripletDataset` yields them, collated:
`frames`, `frames_aug` (B,N,3,H,W) with index 0 the target and then the sources in
`config.frame_offsets` order, `K`, `inv_K` (B,4,4). Networks see `frames_aug`; losses compare `frames`.
"""
import contextlib
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from monopcc.geometry import backproject, disp_to_depth, invert_pose, project, sample, triangulation_scale
from monopcc.method.cycle import warp_features, warp_target_to_source
from monopcc.method.light import shading_loss
from monopcc.method.losses import (affine_brightness_transform, min_reprojection, perceptual_loss, photometric_error,
                                   pose_regression_loss, scale_anchor_loss, smoothness_loss, sparse_depth_loss)
from monopcc.networks.pose import poses_target_to_sources


SOURCE_REDUCTIONS = ("min", "mean")
PCP_DISTANCES = ("cosine", "l1")
PCP_FEATURES = ("ema", "imagenet")
MOTIONS = ("posenet", "odometry", "flow", "sfm")
TWO_VIEW_MOTIONS = ("flow", "sfm")  # the batch carries a rotation, a direction and points that give the length
FLOW_FALLBACKS = ("posenet", "skip")
FLOW_LENGTHS = ("posenet", "triangulation")


@dataclass(frozen=True)
class LossConfig:
    """The loss settings of both phases, the method switches of the paper's ablation and the points
    where the authors' released trainer differs (`monopcc.training.recipes` names both sets).

    cycle: follow-up compares I_t with the cycle-warped I_t⇄s (else with the forward-warped I_s→t,
    as in warm-up). stm: transplant the source's phase into I_t→s, with `stm_amplitude_mix`,
    `stm_all_axes` and `stm_zero_out_of_range` as `monopcc.method.stm.structure_transplant`. ema: the
    first-warp nets are an EMA copy, run without gradient (else the live nets, with gradient).
    source_reduction: the cycle term's per-pixel minimum over sources ("min") or their mean ("mean").
    abt: forward warping matches each warped source's per-channel mean and deviation to the target's
    (Endo-SfMLearner's affine brightness transform). pcp_weight: λ of L_pcp (0: no L_pcp), with
    `pcp_distance` (cosine, or Eq. 8's mean absolute difference), `pcp_features` (the first-warp
    EMA encoder, or a frozen ImageNet EfficientNet-Lite0) and `pcp_levels` (feature levels, 0 = stride 2).
    stm, ema and pcp act on the cycle only; with cycle off, follow-up is the warm-up objective.
    normalise_depth: every warp uses D / mean(D) per image (Wang et al., CVPR 2018, "DDVO"), so the depth
    scale cannot drift and the PoseNet's translation carries the scale.
    motion: the warps move with the nets' motion ("posenet", self-supervised), with the batch's known
    motion ("odometry"), whose translation is divided by `odometry_scale`, metres per model depth unit, or with
    the batch's two-view motion of optical flow ("flow": rotation and translation direction) or of structure from
    motion ("sfm": the same from the recording's reconstruction, the flow settings below apply alike). flow_length:
    the translation's length is the PoseNet's ("posenet"), or the scale that aligns the pair's triangulated
    inliers with the current D_t ("triangulation", as TrianFlow). flow_fallback: pairs that two-view geometry
    flagged are left out of the training set ("skip", applied by the dataset), or move with the PoseNet's motion
    ("posenet"). scale_anchor: with flow and a triangulated length, where the warps leave the depth's global
    scale free, the weight of `scale_anchor_loss` towards the middle of the range, √(min_depth · max_depth) (0:
    the scale drifts; measured in benchmarks/RESULTS.md). sparse_depth_weight: with "sfm", the weight of
    `sparse_depth_loss` on the reconstruction's points in the target (0: off). shading_weight: both phases add
    `monopcc.method.light.shading_loss` of D_t against I_t, with any motion (0: off).
    """

    frame_offsets: tuple = (-1, 1)
    min_depth: float = 0.1
    max_depth: float = 100.0
    smoothness_weight: float = 1e-3
    automask: bool = True
    cycle: bool = True
    stm: bool = True
    ema: bool = True
    stm_amplitude_mix: float = 1.0
    stm_all_axes: bool = False
    stm_zero_out_of_range: bool = False
    source_reduction: str = "min"
    abt: bool = False
    pcp_weight: float = 1e-3  # the authors' named weight; 1 inverted the depth here (benchmarks/RESULTS.md)
    pcp_distance: str = "cosine"
    pcp_features: str = "ema"
    pcp_levels: tuple = (0, 1, 2, 3, 4)
    normalise_depth: bool = False
    motion: str = "posenet"
    odometry_scale: float = 0.01
    flow_fallback: str = "skip"  # measured: trained better than the PoseNet's motion (benchmarks/RESULTS.md)
    flow_length: str = "triangulation"  # measured: far better than the PoseNet's length (benchmarks/RESULTS.md)
    scale_anchor: float = 0.1
    sparse_depth_weight: float = 0.0
    shading_weight: float = 0.0

    def __post_init__(self):
        checks = {
            "frame_offsets": (bool(self.frame_offsets) and len(set(self.frame_offsets)) == len(self.frame_offsets)
                              and all(isinstance(o, int) and not isinstance(o, bool) and o != 0
                                      for o in self.frame_offsets), "distinct non-zero integers"),
            "min_depth": (_number(self.min_depth) and 0 < self.min_depth < self.max_depth, "positive and below max_depth"),
            "smoothness_weight": (_number(self.smoothness_weight) and self.smoothness_weight >= 0, "zero or more"),
            "stm_amplitude_mix": (_number(self.stm_amplitude_mix) and 0 <= self.stm_amplitude_mix <= 1, "in [0, 1]"),
            "source_reduction": (self.source_reduction in SOURCE_REDUCTIONS, f"one of {SOURCE_REDUCTIONS}"),
            "pcp_weight": (_number(self.pcp_weight) and self.pcp_weight >= 0, "zero or more"),
            "scale_anchor": (_number(self.scale_anchor) and self.scale_anchor >= 0, "zero or more"),
            "shading_weight": (_number(self.shading_weight) and self.shading_weight >= 0, "zero or more"),
            "sparse_depth_weight": (_number(self.sparse_depth_weight) and self.sparse_depth_weight >= 0
                                    and (self.sparse_depth_weight == 0 or self.motion == "sfm"),
                                    "zero or more, and zero unless motion is sfm (the points are the reconstruction's)"),
            "pcp_distance": (self.pcp_distance in PCP_DISTANCES, f"one of {PCP_DISTANCES}"),
            "pcp_features": (self.pcp_features in PCP_FEATURES, f"one of {PCP_FEATURES}"),
            "motion": (self.motion in MOTIONS and not (self.motion == "odometry" and self.normalise_depth is True),
                       f"one of {MOTIONS} (odometry gives the depth its scale: not with normalise_depth)"),
            "odometry_scale": (_number(self.odometry_scale) and self.odometry_scale > 0, "positive (metres per unit)"),
            "flow_fallback": (self.flow_fallback in FLOW_FALLBACKS, f"one of {FLOW_FALLBACKS}"),
            "flow_length": (self.flow_length in FLOW_LENGTHS, f"one of {FLOW_LENGTHS}"),
            "pcp_levels": (bool(self.pcp_levels) and all(isinstance(v, int) and 0 <= v <= 4 for v in self.pcp_levels)
                           and len(set(self.pcp_levels)) == len(self.pcp_levels), "distinct levels in 0..4"),
        }
        for name in ("automask", "cycle", "stm", "ema", "stm_all_axes", "stm_zero_out_of_range", "abt",
                     "normalise_depth"):
            checks[name] = (isinstance(getattr(self, name), bool), "true or false")
        for name, (valid, must_be) in checks.items():
            if not valid:
                raise ValueError(f"loss setting {name} must be {must_be}, got {getattr(self, name)!r}")

    @property
    def anchors_scale(self) -> bool:
        """Whether both phases add `scale_anchor_loss` (the warps leave the depth's scale free)."""
        return self.motion in TWO_VIEW_MOTIONS and self.flow_length == "triangulation" and self.scale_anchor > 0

    @property
    def pcp(self) -> bool:
        """Whether the follow-up adds L_pcp."""
        return self.pcp_weight > 0


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass
class Views:
    """One batch of triplets as the losses see it."""

    target: torch.Tensor       # (B,3,H,W), for the losses
    sources: list              # [(B,3,H,W)] in frame_offsets order
    target_aug: torch.Tensor   # the same, colour-augmented, for the networks
    sources_aug: list
    K: torch.Tensor            # (B,4,4)
    inv_K: torch.Tensor
    fov: torch.Tensor | None = None  # (B,1,H,W) 1 inside the field of view, 0 in the black frame; None: everywhere


def views_from_batch(batch: dict, config: LossConfig) -> Views:
    """Split a collated batch ("frames"/"frames_aug" (B,1+S,3,H,W), "K"/"inv_K" (B,4,4), optionally "fov_mask"
    (B,1,H,W)) into target and sources."""
    frames, frames_aug = batch["frames"], batch["frames_aug"]
    if frames.dim() != 5 or frames.shape[1] != 1 + len(config.frame_offsets):
        raise ValueError(f"batch['frames'] must be (B, {1 + len(config.frame_offsets)}, 3, H, W) for frame "
                         f"offsets {config.frame_offsets}, got {tuple(frames.shape)}")
    return Views(frames[:, 0], list(frames[:, 1:].unbind(1)), frames_aug[:, 0], list(frames_aug[:, 1:].unbind(1)),
                  batch["K"], batch["inv_K"], batch.get("fov_mask"))


def warp_depth(disparity: torch.Tensor, config: LossConfig) -> torch.Tensor:
    """The depth (B,1,h,w) a warp uses for a sigmoid disparity (B,1,h,w): `disp_to_depth`'s, divided by its
    mean per image when `config.normalise_depth`."""
    depth = disp_to_depth(disparity, config.min_depth, config.max_depth)[1]
    return depth / depth.mean(dim=(1, 2, 3), keepdim=True) if config.normalise_depth else depth


def full_resolution_depths(disparities: list, height: int, width: int, config: LossConfig) -> list:
    """Each scale's disparity (B,1,H/2^s,W/2^s) upsampled to (H,W) and mapped to its warp depth (B,1,H,W)."""
    return [warp_depth(F.interpolate(disp, (height, width), mode="bilinear", align_corners=False), config)
            for disp in disparities]


def multiscale_smoothness(disparities: list, target: torch.Tensor) -> torch.Tensor:
    """Mean over scales of smoothness(disp_s, I_t at that scale) / 2^s (the Monodepth2 weighting)."""
    terms = [smoothness_loss(disp, F.interpolate(target, disp.shape[-2:], mode="area")) / 2 ** scale
             for scale, disp in enumerate(disparities)]
    return torch.stack(terms).mean()


def warped_photometric(views: Views, images: list, depths: list, T_target_to_sources: list, identity_errors=None,
                       reduction: str = "min", match_brightness: bool = False):
    """Per scale: each image (in its source's view) brought into the target view with (D_t, T_t→s),
    L_pht against I_t, per-pixel minimum (or mean, `reduction`) over sources, auto-masked when
    identity errors are given; then the mean over scales. All sources go through each operation as
    one batch. `match_brightness` applies ABT to each brought image before L_pht.

    images: one (B,3,H,W) per source; depths: D_t (B,1,H,W) per scale. With a field of view (`views.fov`) a
    source counts at a pixel only where the pixel lands inside the source's field of view, and the loss is the
    mean over the target's field of view where some source counts (`field_of_view_mean`). Returns (loss, fraction
    of pixels the auto-mask keeps at the finest scale, the finest scale's sampling grids per source).
    """
    count = len(images)
    height, width = views.target.shape[-2:]
    stacked, targets = torch.cat(images), views.target.repeat(count, 1, 1, 1)
    K, inv_K, T = views.K.repeat(count, 1, 1), views.inv_K, torch.cat(T_target_to_sources)
    losses, kept, finest = [], None, None
    for depth in depths:
        grid = project(backproject(depth, inv_K).repeat(count, 1, 1), K, T, height, width)
        warped = sample(stacked, grid)
        if match_brightness:
            warped = affine_brightness_transform(warped, targets)
        errors = photometric_error(warped, targets)
        seen = None
        if views.fov is not None:
            seen = ssim_support(sample(views.fov.repeat(count, 1, 1, 1), grid) > 0.999)  # inside the source's view
            # the minimum passes over an unseeing source; the mean leaves it out
            errors = errors.masked_fill(~seen, OUTSIDE_ERROR if reduction == "min" else 0.0)
        loss_map, mask = min_reprojection(list(errors.chunk(count)), identity_errors, reduction)
        if seen is not None and reduction == "mean":
            loss_map = torch.stack(errors.chunk(count)).sum(0) / torch.stack(seen.chunk(count)).sum(0).clamp_min(1)
        losses.append(loss_map.mean() if seen is None else field_of_view_mean(loss_map, views.fov, seen.chunk(count)))
        if finest is None:
            kept, finest = mask.float().mean(), list(grid.chunk(count))
    return torch.stack(losses).mean(), kept, finest


OUTSIDE_ERROR = 10.0  # the photometric error (at most ≈ 1) a source gets where its field of view does not see (min)


def ssim_support(mask: torch.Tensor) -> torch.Tensor:
    """(B,1,H,W) bool → the pixels whose whole 3×3 SSIM window lies in `mask`: the mask shrunk by one pixel."""
    return ~F.max_pool2d((~mask).float(), 3, stride=1, padding=1).bool()


def field_of_view_mean(loss_map: torch.Tensor, fov: torch.Tensor, seen: tuple) -> torch.Tensor:
    """The mean of a per-pixel loss (B,1,H,W) over the target's field of view `fov` (B,1,H,W) (where the SSIM
    window lies inside it, `ssim_support`), where at least one source sees the pixel (`seen`: (B,1,H,W) bool per
    source); 0 where no pixel qualifies."""
    counted = ssim_support(fov > 0.5) & torch.stack(seen).any(dim=0)
    return (loss_map * counted).sum() / counted.sum().clamp_min(1)


def forward_photometric(views: Views, depths: list, T_target_to_sources: list, config: LossConfig):
    """Monodepth2's term min_s L_pht(I_t, I_s→t), auto-masked (`config.automask`), with ABT when
    `config.abt`. Returns (loss, auto-mask kept fraction)."""
    count = len(views.sources)
    identity = None
    if config.automask:
        sources = torch.cat(views.sources)
        targets = views.target.repeat(count, 1, 1, 1)
        if config.abt:
            sources = affine_brightness_transform(sources, targets)
        identity = list(photometric_error(sources, targets).chunk(count))
    loss, kept, _ = warped_photometric(views, views.sources, depths, T_target_to_sources, identity,
                                       match_brightness=config.abt)
    return loss, kept


def _step_result(loss: torch.Tensor, **terms) -> dict:
    return {"loss": loss, **{name: float(value.detach()) if torch.is_tensor(value) else float(value)
                             for name, value in terms.items()}}


def known_motion(batch: dict, config: LossConfig) -> list:
    """The batch's known T_t→s, one (B,4,4) per source, translation in model depth units (÷ odometry_scale).

    batch["T_target_to_sources"] (B,S,4,4) metres, as `BagTripletDataset` gives it from a pose topic."""
    T = batch.get("T_target_to_sources")
    if T is None:
        raise ValueError("loss motion 'odometry' needs batches with T_target_to_sources: train on bags with a pose "
                         "topic (the training dataset built with motion=True)")
    if T.shape[1:] != (len(config.frame_offsets), 4, 4) or not torch.isfinite(T).all():
        raise ValueError(f"batch['T_target_to_sources'] must be finite, of shape (B, {len(config.frame_offsets)}, 4, 4);"
                         f" got shape {tuple(T.shape)} with {int((~torch.isfinite(T)).sum())} non-finite values")
    T = T.clone()
    T[..., :3, 3] /= config.odometry_scale
    return list(T.unbind(1))


def two_view_motion(T_predicted: list, batch: dict, depth: torch.Tensor, config: LossConfig) -> list:
    """The two-view T_t→s per source (B,4,4): its rotation and direction, with the translation's length the
    PoseNet's (with its gradient: the photometric loss sets the length) or, with `config.flow_length`
    "triangulation", `triangulation_scale` at the detached D_t (B,1,H,W); where the pair was flagged
    (batch["motion_usable"] False) or has no triangulated point, the PoseNet's prediction itself.

    T_predicted: one (B,4,4) per source; batch["T_target_to_sources"] (B,S,4,4), unit translations, and
    batch["two_view_points"] (B,S,N,3), as `BagTripletDataset(two_view=…)` gives them."""
    T, usable = batch.get("T_target_to_sources"), batch.get("motion_usable")
    if T is None or usable is None:
        raise ValueError(f"loss motion {config.motion!r} needs batches with T_target_to_sources and motion_usable: "
                         "build the training dataset with two_view settings")
    if T.shape[1:] != (len(T_predicted), 4, 4) or usable.shape[1:] != (len(T_predicted),):
        raise ValueError(f"batch two-view motion must be (B, {len(T_predicted)}, 4, 4) with motion_usable "
                         f"(B, {len(T_predicted)}), got {tuple(T.shape)} and {tuple(usable.shape)}")
    out = []
    for source, predicted in enumerate(T_predicted):
        flow = torch.nan_to_num(T[:, source])
        use = usable[:, source]
        if config.flow_length == "triangulation":
            length = triangulation_scale(depth.detach(), batch["two_view_points"][:, source])
            use = use & torch.isfinite(length)
            length = length.nan_to_num(0.0)[:, None, None]
        else:
            length = predicted[:, :3, 3:].norm(dim=1, keepdim=True)  # (B,1,1)
        flow = torch.cat([torch.cat([flow[:, :3, :3], flow[:, :3, 3:] * length], dim=2), flow[:, 3:]], dim=1)
        out.append(torch.where(use[:, None, None], flow, predicted))
    return out


def warp_motion(pose_net, views: Views, batch: dict, depth: torch.Tensor, config: LossConfig) -> tuple[list, dict]:
    """The T_t→s (B,4,4) per source that the warps use, and the extra loss terms (tensors) this adds: the live
    PoseNet's motion and none; or, with `config.motion` "odometry", the batch's known motion and the PoseNet's
    regression onto it ("pose"), on the target's points at D_t (B,1,H,W), detached; or, with "flow" or "sfm",
    the two-view motion (`two_view_motion`), the PoseNet's regression onto it, detached (zero where flagged), and,
    with a triangulated length, the depth's `scale_anchor_loss` ("scale_anchor"); with `sparse_depth_weight`,
    `sparse_depth_loss` on the usable pairs' points ("sparse_depth")."""
    T_target_to_sources = poses_target_to_sources(pose_net, views.target_aug, views.sources_aug, config.frame_offsets)
    if config.motion == "posenet":
        return T_target_to_sources, {}
    if config.motion == "odometry":
        T_warp = T_regression = known_motion(batch, config)
    else:
        T_warp = two_view_motion(T_target_to_sources, batch, depth, config)
        T_regression = [T.detach() for T in T_warp]
    terms = {"pose": pose_regression_loss(T_target_to_sources, T_regression, backproject(depth.detach(), views.inv_K))}
    if config.anchors_scale:
        terms["scale_anchor"] = config.scale_anchor * scale_anchor_loss(
            depth, math.sqrt(config.min_depth * config.max_depth))
    if config.sparse_depth_weight > 0:
        points = batch["two_view_points"].masked_fill(~batch["motion_usable"][..., None, None], float("nan"))
        terms["sparse_depth"] = config.sparse_depth_weight * sparse_depth_loss(
            depth.repeat_interleave(points.shape[1], dim=0), points.flatten(0, 1))
    return T_warp, terms


def depth_terms(views: Views, depth: torch.Tensor, config: LossConfig) -> dict:
    """The loss terms (tensors) on D_t (B,1,H,W) alone, whatever the motion: with `shading_weight`, the
    weighted `shading_loss` against the unaugmented I_t ("shading")."""
    if config.shading_weight == 0:
        return {}
    return {"shading": config.shading_weight * shading_loss(depth, views.target, views.inv_K, views.fov)}


def warmup_losses(depth_net, pose_net, batch: dict, config: LossConfig) -> dict:
    """One warm-up step's losses: {"loss": scalar tensor to back-propagate, plus float logs}."""
    views = views_from_batch(batch, config)
    height, width = views.target.shape[-2:]
    disparities = depth_net(views.target_aug)
    depths = full_resolution_depths(disparities, height, width, config)
    T_target_to_sources, terms = warp_motion(pose_net, views, batch, depths[0], config)
    terms |= depth_terms(views, depths[0], config)
    photometric, kept = forward_photometric(views, depths, T_target_to_sources, config)
    smoothness = config.smoothness_weight * multiscale_smoothness(disparities, views.target)
    return _step_result(photometric + smoothness + sum(terms.values()), photometric=photometric,
                        smoothness=smoothness, automask=kept, **terms)


@dataclass
class _FirstWarp:
    depth_sources: list        # D_s (B,1,H,W) per source
    T_source_to_targets: list  # T_s→t (B,4,4) per source
    source_features: list      # per source, the encoder features of I_s
    target_features: list      # encoder features of I_t (None unless asked)


def first_warp_predictions(depth_net, pose_net, views: Views, config: LossConfig, with_target_features: bool,
                           T_known: list | None = None):
    """D_s, T_s→t and encoder features from the first-warp nets, one batched encoder call.

    T_s→t is the inverse of the T_t→s these nets predict for the same (earlier, later) pair, or of `T_known`
    (one (B,4,4) T_t→s per source) when given.
    """
    batch = views.target.shape[0]
    first_source = batch if with_target_features else 0
    images = torch.cat(([views.target_aug] if with_target_features else []) + views.sources_aug)
    features = depth_net.encoder(images)
    sources_features = [feature[first_source:] for feature in features]
    disparities = depth_net.decode(sources_features, images[first_source:])
    depths = warp_depth(disparities[0], config).split(batch)
    per_source = [[feature[i:i + batch] for feature in sources_features]
                  for i in range(0, len(views.sources) * batch, batch)]
    target_features = [feature[:batch] for feature in features] if with_target_features else None
    T_target_to_sources = T_known if T_known is not None else \
        poses_target_to_sources(pose_net, views.target_aug, views.sources_aug, config.frame_offsets)
    return _FirstWarp(list(depths), [invert_pose(T) for T in T_target_to_sources], per_source, target_features)


def followup_losses(depth_net, pose_net, first_depth_net, first_pose_net, batch: dict, config: LossConfig,
                    perceptual_net=None) -> dict:
    """One follow-up step's losses: {"loss": scalar tensor, plus float logs}.

    `first_depth_net`/`first_pose_net` drive the first warp: the EMA copy when `config.ema` (run
    under no_grad), or the live nets themselves. `perceptual_net` (an encoder: images (B,3,H,W) ->
    5 features) is the frozen network of `pcp_features = "imagenet"`.
    """
    views = views_from_batch(batch, config)
    height, width = views.target.shape[-2:]
    target_features = depth_net.encoder(views.target_aug)
    disparities = depth_net.decode(target_features, views.target_aug)
    depths = full_resolution_depths(disparities, height, width, config)
    T_target_to_sources, motion_terms = warp_motion(pose_net, views, batch, depths[0], config)
    motion_terms |= depth_terms(views, depths[0], config)
    smoothness = config.smoothness_weight * multiscale_smoothness(disparities, views.target)
    if not config.cycle:
        photometric, _ = forward_photometric(views, depths, T_target_to_sources, config)
        return _step_result(photometric + smoothness + sum(motion_terms.values()), photometric=photometric,
                            smoothness=smoothness, **motion_terms)

    ema_features = config.pcp and config.pcp_features == "ema"
    no_grad = torch.no_grad() if config.ema else contextlib.nullcontext()
    with no_grad:
        first = first_warp_predictions(first_depth_net, first_pose_net, views, config,
                                       with_target_features=ema_features and config.ema,
                                       T_known=T_target_to_sources if config.motion != "posenet" else None)
        transplanted = [warp_target_to_source(views.target, source, depth, T, views.K, views.inv_K, config.stm,
                                              config.stm_amplitude_mix, config.stm_all_axes,
                                              config.stm_zero_out_of_range)[1]
                        for source, depth, T in zip(views.sources, first.depth_sources, first.T_source_to_targets)]
    photometric, _, grids = warped_photometric(views, transplanted, depths, T_target_to_sources,
                                               reduction=config.source_reduction)
    loss = photometric + smoothness + sum(motion_terms.values())
    terms = {"photometric": photometric, "smoothness": smoothness, **motion_terms}
    if config.pcp:
        features_target, features_sources = _perceptual_features(views, first, target_features, config,
                                                                 perceptual_net)
        levels = config.pcp_levels
        terms["pcp"] = torch.stack([
            perceptual_loss([features_target[i] for i in levels],
                            warp_features([features_source[i] for i in levels], grid), config.pcp_distance)
            for features_source, grid in zip(features_sources, grids)]).mean()
        loss = loss + config.pcp_weight * terms["pcp"]
    return _step_result(loss, **terms)


def _perceptual_features(views: Views, first: _FirstWarp, target_features: list, config: LossConfig,
                         perceptual_net) -> tuple[list, list]:
    """(F_t, [F_s per source]) for L_pcp, all without gradient: the first-warp encoder's (the EMA copy's,
    computed with the first warp; the live encoder's detached without EMA), or a frozen network's."""
    if config.pcp_features == "imagenet":
        if perceptual_net is None:
            raise ValueError("pcp_features 'imagenet' needs the frozen perceptual network")
        with torch.no_grad():
            features = perceptual_net(torch.cat([views.target] + views.sources))
        batch = views.target.shape[0]
        split = [feature.split(batch) for feature in features]
        return ([chunks[0] for chunks in split],
                [[chunks[1 + i] for chunks in split] for i in range(len(views.sources))])
    target = first.target_features if config.ema else [f.detach() for f in target_features]
    return target, [[f.detach() for f in source] for source in first.source_features]
