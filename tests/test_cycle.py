"""Cycle warping on an analytic scene: with exact geometry I_t⇄s reproduces I_t, and the cycle loss
ignores the source's brightness while the ordinary forward loss does not (the paper's claim)."""
import pytest
import torch

from typing import NamedTuple

from monopcc.geometry import backproject, project, reproject, sample, valid_projection
from monopcc.method.cycle import grid_at_resolution, warp_features, warp_target_to_source
from monopcc.method.losses import photometric_error
from plane_scene import HEIGHT, WIDTH, make_plane_scene


@pytest.fixture(scope="module")
def scene():
    return make_plane_scene()


def _cycle_valid_region(scene) -> torch.Tensor:
    """Target pixels whose both warps land well inside the images (1-pixel margin, as SSIM sees 3×3)."""
    grid_source = project(backproject(scene.depth_source, scene.inv_K), scene.K, scene.T_source_to_target, HEIGHT, WIDTH)
    grid_target = project(backproject(scene.depth_target, scene.inv_K), scene.K, scene.T_target_to_source, HEIGHT, WIDTH)
    margin = torch.tensor([1 - 2 / (WIDTH - 1), 1 - 2 / (HEIGHT - 1)])
    inside_source = (grid_source.abs() <= margin).all(-1).unsqueeze(1).float()
    inside_target = (grid_target.abs() <= margin).all(-1).unsqueeze(1)
    return inside_target & (sample(inside_source, grid_target) > 0.999)


class Cycle(NamedTuple):
    target_in_source: torch.Tensor     # I_t→s (Eq. 4)
    transplanted: torch.Tensor         # after STM
    cycle_warped_target: torch.Tensor  # I_t⇄s (Eq. 5)


def _cycle(scene, source, depth_source=None, depth_target=None, stm=True) -> Cycle:
    """Eq. 4 with STM as training runs it, then Eq. 5, the back-warp training shares with forward warping."""
    target_in_source, transplanted = warp_target_to_source(
        scene.target, source, scene.depth_source if depth_source is None else depth_source,
        scene.T_source_to_target, scene.K, scene.inv_K, stm=stm)
    back = reproject(transplanted, scene.depth_target if depth_target is None else depth_target,
                     scene.T_target_to_source, scene.K, scene.inv_K)
    return Cycle(target_in_source, transplanted, back)


def _cycle_error(result, scene, valid):
    return (result.cycle_warped_target - scene.target).abs().mean(1, keepdim=True)[valid].mean().item()


def test_scene_is_consistent(scene):
    """The true geometry maps the source onto the target: the forward warp already matches."""
    valid = _cycle_valid_region(scene)
    assert valid.float().mean() > 0.6
    warped = reproject(scene.source, scene.depth_target, scene.T_target_to_source, scene.K, scene.inv_K)
    assert (warped - scene.target).abs().mean(1, keepdim=True)[valid].max() < 0.02


@pytest.mark.parametrize("stm", [False, True])
def test_exact_geometry_cycle_reproduces_target(scene, stm):
    valid = _cycle_valid_region(scene)
    result = _cycle(scene, scene.source, stm=stm)
    error = _cycle_error(result, scene, valid)
    assert error < (0.006 if not stm else 0.01)  # two bilinear resamplings; STM also sees the out-of-view parts
    # The intermediate image is the target seen from the source view.
    inside = valid_projection(project(backproject(scene.depth_source, scene.inv_K), scene.K,
                                      scene.T_source_to_target, HEIGHT, WIDTH))
    assert (result.target_in_source - scene.source).abs().mean(1, keepdim=True)[inside].mean() < 0.01
    # A wrong target depth (what the live DepthNet learns) breaks the reproduction.
    wrong = _cycle(scene, scene.source, depth_target=1.4 * scene.depth_target, stm=stm)
    assert _cycle_error(wrong, scene, valid) > 3 * error


def test_stm_repairs_structure_lost_by_a_wrong_first_warp(scene):
    """With a wrong D_s the plain cycle misaligns; the source's phase puts the structure back."""
    valid = _cycle_valid_region(scene)
    wrong_depth_source = 1.4 * scene.depth_source
    plain = _cycle_error(_cycle(scene, scene.source, depth_source=wrong_depth_source, stm=False), scene, valid)
    transplanted = _cycle_error(_cycle(scene, scene.source, depth_source=wrong_depth_source, stm=True), scene, valid)
    assert transplanted < 0.5 * plain


def test_without_stm_transplanted_is_the_warped_image(scene):
    result = _cycle(scene, scene.source, stm=False)
    assert result.transplanted is result.target_in_source


def test_brightness_change_of_source_moves_forward_loss_not_cycle_loss(scene):
    valid = _cycle_valid_region(scene)
    forward, cycle = {}, {}
    for k in (0.8, 0.9, 1.0, 1.1, 1.2):
        source = k * scene.source
        warped = reproject(source, scene.depth_target, scene.T_target_to_source, scene.K, scene.inv_K)
        forward[k] = photometric_error(warped, scene.target)[valid].mean().item()
        cycle[k] = photometric_error(_cycle(scene, source).cycle_warped_target, scene.target)[valid].mean().item()
    assert forward[1.0] < forward[0.9] < forward[0.8]
    assert forward[1.0] < forward[1.1] < forward[1.2]
    assert forward[0.8] - forward[1.0] > 0.02
    for k in (0.8, 0.9, 1.1, 1.2):
        assert abs(cycle[k] - cycle[1.0]) < 1e-4, (k, cycle)
        assert abs(forward[k] - forward[1.0]) > 50 * abs(cycle[k] - cycle[1.0])


def test_grid_at_resolution_keeps_identity_and_shift(scene):
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, 32), torch.linspace(-1, 1, 48), indexing="ij")
    identity = torch.stack([xs, ys], -1).unsqueeze(0)
    for factor in (1, 2, 4):
        coarse = grid_at_resolution(identity, 32 // factor, 48 // factor)
        ys_c, xs_c = torch.meshgrid(torch.linspace(-1, 1, 32 // factor), torch.linspace(-1, 1, 48 // factor),
                                    indexing="ij")
        torch.testing.assert_close(coarse, torch.stack([xs_c, ys_c], -1).unsqueeze(0), atol=1e-6, rtol=0)
    # Shifting by 4 fine pixels is a shift by 1 coarse pixel at a quarter of the resolution.
    shifted = identity.clone()
    shifted[..., 0] += 4 * 2 / 47
    coarse = grid_at_resolution(shifted, 8, 12)
    torch.testing.assert_close((coarse[..., 0] + 1) / 2 * 11 - (torch.arange(12.0)), torch.ones(1, 8, 12),
                               atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="integer multiple"):
        grid_at_resolution(identity, 10, 12)


def test_features_follow_the_image_warp(scene):
    """Feature maps that are box-downsampled images warp like the images themselves."""
    grid = project(backproject(scene.depth_target, scene.inv_K), scene.K, scene.T_target_to_source, HEIGHT, WIDTH)
    features_source = [torch.nn.functional.avg_pool2d(scene.source, r) for r in (2, 4)]
    features_target = [torch.nn.functional.avg_pool2d(scene.target, r) for r in (2, 4)]
    valid = _cycle_valid_region(scene).float()
    for warped, expected, r in zip(warp_features(features_source, grid), features_target, (2, 4)):
        inside = torch.nn.functional.avg_pool2d(valid, r) == 1
        assert (warped - expected).abs().mean(1, keepdim=True)[inside].mean() < 0.01 * r
