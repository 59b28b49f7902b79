"""Training losses: photometric error (paper Eq. 3), edge-aware smoothness, auto-masking, the
perceptual loss on encoder features (Eq. 8), the affine brightness transform of the comparison
technique ABT (Endo-SfMLearner), the PoseNet's regression onto a known camera motion and the depth's scale anchor."""
import math

import torch
import torch.nn.functional as F

SSIM_WEIGHT = 0.85
_C1 = 0.01 ** 2
_C2 = 0.03 ** 2
# Added to the identity errors so that a tie (e.g. a textureless patch) keeps the pixel in the loss.
_IDENTITY_TIE_BREAK = 1e-5


def _local_mean(x: torch.Tensor) -> torch.Tensor:
    """3×3 box mean with reflection padding: (B,C,H,W) -> (B,C,H,W)."""
    return F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), kernel_size=3, stride=1)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Structural dissimilarity (1 − SSIM)/2 clamped to [0, 1], per pixel and channel.

    x, y (B,C,H,W) -> (B,C,H,W); 3×3 windows, reflection padding, C1 = 0.01², C2 = 0.03².
    """
    mu_x, mu_y = _local_mean(x), _local_mean(y)
    sigma_x = _local_mean(x * x) - mu_x ** 2
    sigma_y = _local_mean(y * y) - mu_y ** 2
    sigma_xy = _local_mean(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    denominator = (mu_x ** 2 + mu_y ** 2 + _C1) * (sigma_x + sigma_y + _C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def photometric_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_pht = α·(1 − SSIM)/2 + (1 − α)·|pred − target|, α = 0.85, averaged over channels.

    pred, target (B,C,H,W) -> (B,1,H,W).
    """
    l1 = (target - pred).abs().mean(1, keepdim=True)
    structure = ssim(pred, target).mean(1, keepdim=True)
    return SSIM_WEIGHT * structure + (1 - SSIM_WEIGHT) * l1


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness of the mean-normalised disparity.

    disp (B,1,H,W), image (B,3,H,W) at the same size -> scalar. Normalising by the mean
    disparity keeps the term from pulling the whole map towards zero (scale ambiguity).
    """
    disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    grad_disp_x = (disp[:, :, :, :-1] - disp[:, :, :, 1:]).abs()
    grad_disp_y = (disp[:, :, :-1, :] - disp[:, :, 1:, :]).abs()
    grad_image_x = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, keepdim=True)
    grad_image_y = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (grad_disp_x * torch.exp(-grad_image_x)).mean() + (grad_disp_y * torch.exp(-grad_image_y)).mean()


def min_reprojection(reprojection_errors, identity_errors=None, reduction: str = "min"):
    """Per-pixel minimum over sources, with auto-masking by the unwarped (identity) errors.

    reprojection_errors: list of (B,1,H,W), one per source; identity_errors: the same for the
    unwarped sources, or None to disable auto-masking. reduction "mean" averages the sources instead
    (the released trainer's cycle term; no auto-masking then).
    Returns (per-pixel loss (B,1,H,W), automask (B,1,H,W) bool: True where a warped source wins,
    i.e. where the pixel is not static relative to the camera).
    """
    reprojection = torch.cat(reprojection_errors, dim=1)
    if reduction == "mean":
        if identity_errors is not None:
            raise ValueError("auto-masking needs the per-pixel minimum over sources")
        loss = reprojection.mean(dim=1, keepdim=True)
        return loss, torch.ones_like(loss, dtype=torch.bool)
    if identity_errors is None:
        loss, _ = reprojection.min(dim=1, keepdim=True)
        return loss, torch.ones_like(loss, dtype=torch.bool)
    identity = torch.cat(identity_errors, dim=1) + _IDENTITY_TIE_BREAK
    loss, index = torch.cat([identity, reprojection], dim=1).min(dim=1, keepdim=True)
    return loss, index >= identity.shape[1]


def perceptual_loss(features_a, features_b, distance: str = "cosine") -> torch.Tensor:
    """L_pcp between two lists of feature maps (B,C_l,h_l,w_l), averaged over positions, then levels.

    "l1" is the paper's Eq. 8, the mean absolute difference |F_a − F_b|. "cosine" is 1 − cos(f_a, f_b)
    of the feature vectors at each position, in [0, 2]: comparing directions makes the term
    independent of each level's activation scale (raw L1 on the deepest levels outweighs L_pht
    several times) and of a brightness gain that scales activations.
    """
    if len(features_a) != len(features_b) or not features_a:
        raise ValueError(f"perceptual_loss needs two equal, non-empty feature lists, "
                         f"got {len(features_a)} and {len(features_b)}")
    if distance == "l1":
        terms = [(a - b).abs().mean() for a, b in zip(features_a, features_b)]
    elif distance == "cosine":
        terms = [(1 - F.cosine_similarity(a, b, dim=1, eps=1e-6)).mean() for a, b in zip(features_a, features_b)]
    else:
        raise ValueError(f"perceptual distance must be 'cosine' or 'l1', got {distance!r}")
    return torch.stack(terms).mean()


def affine_brightness_transform(warped: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """ABT: `warped` (B,C,H,W) with each image's per-channel mean and standard deviation set to the
    target's (statistics without gradient, so the transform corrects brightness and learns nothing)."""
    with torch.no_grad():
        mean_w, std_w = warped.mean(dim=(2, 3), keepdim=True), warped.std(dim=(2, 3), keepdim=True)
        mean_t, std_t = target.mean(dim=(2, 3), keepdim=True), target.std(dim=(2, 3), keepdim=True)
        gain = std_t / std_w.clamp_min(1e-6)
    return (warped - mean_w) * gain + mean_t


def scale_anchor_loss(depth: torch.Tensor, anchor: float) -> torch.Tensor:
    """(log of the batch's mean depth − log anchor)²: holds the depth's global scale where the warps leave it free
    (a triangulated translation length scales with the depth it is aligned to), and nothing else. Only the batch's
    mean is held, so frames keep their relative scale.

    depth (B,1,H,W) > 0; anchor > 0, in the same units -> scalar."""
    return (depth.mean(dim=(1, 2, 3)).log().mean() - math.log(anchor)) ** 2


def sparse_depth_loss(depth: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Scale-invariant agreement of the depth with sparse points (a reconstruction's, at a scale of their own): per
    image, r = log D(x, y) − log z at each point, and the mean |r − median(r)|; then the mean over the images that
    have points (0 where none has). Only the shape of the depth is pulled, never its scale.

    depth (B,1,H,W) > 0; points (B,N,3) rows (x, y in [0, 1] of the image, z > 0), NaN rows pad -> scalar."""
    grid = (points[:, :, None, :2] * 2 - 1).nan_to_num(0.0)  # align_corners: 0 and 1 are pixel centres
    sampled = F.grid_sample(depth, grid, mode="bilinear", align_corners=True)[:, 0, :, 0]  # (B,N)
    residual = sampled.clamp_min(1e-9).log() - points[..., 2].log()
    valid = torch.isfinite(residual)
    centre = torch.nanmedian(residual.masked_fill(~valid, float("nan")), dim=1, keepdim=True).values
    deviation = (residual - centre).abs().masked_fill(~valid, 0.0)
    counts = valid.sum(dim=1)
    has = counts > 0
    if not has.any():
        return depth.sum() * 0.0
    return (deviation.sum(dim=1)[has] / counts[has]).mean()


def pose_regression_loss(T_predicted: list, T_known: list, points: torch.Tensor) -> torch.Tensor:
    """How far the predicted motion moves the target's points from where the known motion puts them: the
    mean over sources and points of ‖(T_pred − T_known)·X‖, in the points' units. Rotation and translation
    are weighed by what they do to the scene, at its depth.

    T_predicted, T_known: one (B,4,4) T_t→s per source; points X (B,4,N) homogeneous, in the target camera.
    """
    return torch.stack([((predicted - known)[:, :3] @ points).norm(dim=1).mean()
                        for predicted, known in zip(T_predicted, T_known)]).mean()
