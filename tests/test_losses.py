"""Losses against the official layers.py reference cases, and the behaviour auto-masking promises."""
import numpy as np
import pytest
import torch

from monopcc.method import losses


def test_ssim_matches_reference(reference_dir):
    ref = {k: torch.from_numpy(v) for k, v in np.load(reference_dir / "ref_ssim.npz").items()}
    out = losses.ssim(ref["x"], ref["y"])
    assert out.shape == ref["ssim"].shape
    torch.testing.assert_close(out, ref["ssim"], atol=1e-6, rtol=1e-5)


def test_smoothness_matches_reference_on_mean_normalised_disparity(reference_dir):
    ref = {k: torch.from_numpy(v) for k, v in np.load(reference_dir / "ref_smooth_loss.npz").items()}
    out = losses.smoothness_loss(ref["disp"], ref["img"])
    torch.testing.assert_close(out, ref["loss_on_mean_normalised_disp"], atol=1e-6, rtol=1e-6)


def test_photometric_error_weights_ssim_and_l1():
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(2, 3, 8, 8, generator=g), torch.rand(2, 3, 8, 8, generator=g)
    expected = 0.85 * losses.ssim(a, b).mean(1, keepdim=True) + 0.15 * (a - b).abs().mean(1, keepdim=True)
    torch.testing.assert_close(losses.photometric_error(a, b), expected)
    assert losses.photometric_error(a, a).abs().max() < 1e-6
    assert losses.photometric_error(a, b).mean() > 0.1


def test_min_reprojection_takes_per_pixel_minimum_and_masks_static_pixels():
    r1 = torch.tensor([[[[0.1, 0.5, 0.3]]]])
    r2 = torch.tensor([[[[0.4, 0.2, 0.3]]]])
    identity = [torch.tensor([[[[0.9, 0.9, 0.05]]]]), torch.tensor([[[[0.9, 0.9, 0.9]]]])]
    loss, automask = losses.min_reprojection([r1, r2], identity)
    torch.testing.assert_close(loss, torch.tensor([[[[0.1, 0.2, 0.05 + 1e-5]]]]))
    assert automask.tolist() == [[[[True, True, False]]]]
    loss, automask = losses.min_reprojection([r1, r2], None)
    torch.testing.assert_close(loss, torch.tensor([[[[0.1, 0.2, 0.3]]]]))
    assert automask.all()


def test_min_reprojection_tie_keeps_pixel():
    r = torch.full((1, 1, 2, 2), 0.3)
    _, automask = losses.min_reprojection([r], [r.clone()])
    assert automask.all()


def test_perceptual_loss_is_mean_cosine_distance_over_levels():
    # level 0: orthogonal vectors everywhere (distance 1); level 1: half the positions equal, half opposite.
    a = [torch.tensor([1.0, 0.0]).view(1, 2, 1, 1).expand(1, 2, 4, 4), torch.ones(1, 3, 2, 2)]
    b = [torch.tensor([0.0, 5.0]).view(1, 2, 1, 1).expand(1, 2, 4, 4),
         torch.cat([torch.full((1, 3, 1, 2), 7.0), torch.full((1, 3, 1, 2), -2.0)], dim=2)]
    assert losses.perceptual_loss(a, b).item() == pytest.approx((1.0 + (0.0 + 2.0) / 2) / 2)


def test_perceptual_loss_ignores_activation_scale():
    torch.manual_seed(0)
    a, b = [torch.rand(2, 8, 6, 6)], [torch.rand(2, 8, 6, 6)]
    assert losses.perceptual_loss(a, b).item() > 0.05
    assert losses.perceptual_loss([3.0 * a[0]], [0.4 * b[0]]).item() == pytest.approx(
        losses.perceptual_loss(a, b).item(), rel=1e-5)
    assert losses.perceptual_loss(a, [2.0 * a[0]]).item() == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="feature lists"):
        losses.perceptual_loss(a, a + b)
