"""Cycle warping t→s→t (paper Eq. 4–5): the target image comes back to its own view, so the
photometric comparison sees the target's own brightness on both sides. Eq. 4 (with STM) is
`warp_target_to_source`; Eq. 5, the warp back with (D_t, T_t→s), is the same back-warp as forward
warping's (`monopcc.geometry.reproject`, run per scale and source by `monopcc.method.steps.warped_photometric`)."""
import torch
import torch.nn.functional as F

from monopcc.geometry import reproject, sample
from monopcc.method.stm import structure_transplant


def warp_target_to_source(target, source, depth_source, T_source_to_target, K, inv_K, stm: bool = True,
                          amplitude_mix: float = 1.0, all_axes: bool = False, zero_out_of_range: bool = False):
    """First half of the cycle: I_t→s = I_t sampled with (D_s, T_s→t), then STM with I_s (its settings as
    `monopcc.method.stm.structure_transplant`).

    target, source (B,3,H,W); depth_source (B,1,H,W); T_source_to_target, K, inv_K (B,4,4).
    Returns (target_in_source, transplanted), each (B,3,H,W).
    """
    target_in_source = reproject(target, depth_source, T_source_to_target, K, inv_K)
    transplanted = (structure_transplant(target_in_source, source, amplitude_mix, all_axes, zero_out_of_range)
                    if stm else target_in_source)
    return target_in_source, transplanted


def grid_at_resolution(grid: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """A full-resolution sampling grid (B,H,W,2) for a map of (height, width) = (H/r, W/r).

    Each coarse pixel takes the mean sampling position of the r×r pixels it covers, converted from
    the fine to the coarse pixel lattice (both with align_corners=True normalisation); an identity
    grid stays an identity grid.
    """
    fine_height, fine_width = grid.shape[1:3]
    ratio = fine_height // height
    if ratio * height != fine_height or ratio * width != fine_width:
        raise ValueError(f"grid {fine_height}x{fine_width} is not an integer multiple of {height}x{width}")
    if ratio == 1:
        return grid
    fine_size = grid.new_tensor([fine_width - 1, fine_height - 1])
    pixels = F.avg_pool2d(((grid + 1) / 2 * fine_size).permute(0, 3, 1, 2), ratio).permute(0, 2, 3, 1)
    coarse = (pixels + 0.5) / ratio - 0.5
    return coarse / grid.new_tensor([width - 1, height - 1]) * 2 - 1


def warp_features(features: list, grid: torch.Tensor) -> list:
    """Send feature maps [(B,C_l,H/r_l,W/r_l)] along the warp that `grid` (B,H,W,2) describes."""
    return [sample(feature, grid_at_resolution(grid, *feature.shape[-2:])) for feature in features]
