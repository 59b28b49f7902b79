"""The light's inverse-square falloff as a depth cue, on renders whose light is known."""
import dataclasses

import numpy as np
import pytest

from monopcc.data.synthetic import SyntheticConfig, make_scene, render_frame
from monopcc.evaluation.scoring import EvalSettings, read_sequence
from monopcc.method.light import irradiance_disparity
from monopcc.networks.efficientnet import falloff_log_disparity


def depth_correlation(image: np.ndarray, depth: np.ndarray) -> float:
    valid = np.isfinite(depth)
    return float(np.corrcoef(1.0 / irradiance_disparity(image)[valid], depth[valid])[0, 1])


def test_the_falloff_alone_gives_the_depth_of_a_uniform_wall():
    """A render of uniform albedo, no highlight, vignetting or noise: the light is all there is."""
    plain = SyntheticConfig(width=160, height=128, frames=1, vessel_strength=0.01, texture_contrast=0.01, specular=0.0,
                            vignetting=0.0, noise_std=0.0, exposure_variation=0.0)
    frame = render_frame(make_scene(plain), 0)
    assert depth_correlation(frame.image, frame.depth) > 0.9
    steeper = render_frame(make_scene(dataclasses.replace(plain, falloff=3.0)), 0)
    assert depth_correlation(steeper.image, steeper.depth) > 0.85  # the ranking survives another falloff
    assert irradiance_disparity(np.zeros((8, 8, 3), np.uint8)).min() >= 1e-3  # a black frame stays finite


def test_the_falloff_in_log_is_minus_the_log_depth_of_a_uniform_wall():
    """The DepthNet's prior (`falloff_prior`): on the light-only render, ½·log Ī against −log d, up to a constant."""
    import torch
    plain = SyntheticConfig(width=160, height=128, frames=1, vessel_strength=0.01, texture_contrast=0.01, specular=0.0,
                            vignetting=0.0, noise_std=0.0, exposure_variation=0.0, response_gamma=1.0)
    frame = render_frame(make_scene(plain), 0)
    grey = torch.from_numpy(frame.image.astype(np.float32) @ np.float32([0.299, 0.587, 0.114]) / 255)[None, None]
    prior = falloff_log_disparity(grey)[0, 0].numpy()
    valid = np.isfinite(frame.depth)
    log_depth = np.log(frame.depth[valid])
    assert np.corrcoef(prior[valid], log_depth)[0, 1] < -0.9
    slope = np.polyfit(log_depth, prior[valid], 1)[0]
    assert -1.2 < slope < -0.8  # disparity ∝ √I ∝ 1/d (a linear response), with the incidence in the spread
    lit = 0.1 + 0.8 * torch.rand(1, 1, 64, 96)
    assert float((falloff_log_disparity(0.3 * lit) - falloff_log_disparity(lit)).abs().max()) < 1e-5  # blind to a gain
    assert torch.isfinite(falloff_log_disparity(torch.zeros(1, 1, 16, 16))).all()  # a black frame


def test_the_falloff_follows_the_depth_of_the_sample_bag():
    for frame in read_sequence("bags/synthetic_colon", EvalSettings(max_frames=3)):
        assert depth_correlation(frame.image, frame.depth) > 0.8


def test_the_predicted_shading_is_the_render_s_light():
    """A render lit only by the light at the camera (uniform albedo, no highlight, lens vignetting, noise or
    exposure change): its linear image is the predicted shading of its true depth times one gain, and a model
    without the falloff, or without the incidence, explains it worse."""
    import torch

    from monopcc.geometry import scale_intrinsics
    from monopcc.method.light import falloff, predicted_shading, surface_points

    plain = SyntheticConfig(width=160, height=128, frames=1, vessel_strength=0.0, texture_contrast=0.0, specular=0.0,
                            vignetting=0.0, noise_std=0.0, exposure_variation=0.0, seed=5)
    frame = render_frame(make_scene(plain), 0)
    linear = (frame.image.astype(np.float64).mean(axis=2) / 255.0) ** 2.2
    depth = torch.from_numpy(np.nan_to_num(frame.depth, nan=1.0))[None, None].double()
    inv_K = torch.linalg.inv(scale_intrinsics(torch.tensor(plain.K_normalised), 128, 160)).double()
    near = np.isfinite(frame.depth) & (frame.depth < 0.6 * plain.max_depth)  # before the far lumen fades out
    near &= (linear > 0.01) & (linear < 0.95)
    inner = np.zeros_like(near)
    inner[2:-2, 2:-2] = True  # normals need neighbours

    def log_spread(shading: torch.Tensor) -> float:
        """The spread of log(image / shading): 0 where the model explains the image up to one gain."""
        ratio = np.log(linear[near & inner] / shading[0, 0].numpy()[near & inner].clip(1e-12))
        return float(np.median(np.abs(ratio - np.median(ratio))))

    full = log_spread(predicted_shading(depth, inv_K))
    without_falloff = log_spread(predicted_shading(depth, inv_K, exponent=0.0))
    falloff_alone = log_spread(falloff(surface_points(depth, inv_K)))
    assert full < 0.1, full  # within about 10 % of one gain at the median pixel
    assert without_falloff > 3 * full and falloff_alone > 1.5 * full, (full, without_falloff, falloff_alone)


def _render_batch(frames=3):
    """The sample bag's first frames as the losses see them: image (B,3,H,W), true depth, inv_K, field of view."""
    import torch

    from monopcc.geometry import scale_intrinsics

    images, depths, fovs, inv_Ks = [], [], [], []
    for frame in read_sequence("bags/synthetic_colon", EvalSettings(max_frames=frames)):
        height, width = frame.depth.shape
        valid = np.isfinite(frame.depth)
        images.append(torch.from_numpy(frame.image).permute(2, 0, 1).float() / 255)
        depths.append(torch.from_numpy(np.where(valid, frame.depth, np.nanmax(frame.depth)))[None].float())
        fovs.append(torch.from_numpy(valid)[None].float())
        inv_Ks.append(torch.linalg.inv(scale_intrinsics(torch.tensor(frame.K_normalised).float(), height, width))[0])
    return torch.stack(images), torch.stack(depths), torch.stack(inv_Ks), torch.stack(fovs)


def test_the_shading_loss_prefers_the_true_depth_and_ignores_gain_and_response():
    """On renders: the true depth's shading explains the image (loss near 0), a flat or inverted depth does not
    (near 1 or above); a gain leaves the loss unchanged, another response curve nearly; a field of view or an image
    with no cell that counts gives 0, and the loss has a gradient for the depth."""
    import torch

    from monopcc.method.light import shading_loss

    image, depth, inv_K, fov = _render_batch()
    true = float(shading_loss(depth, image, inv_K, fov))
    flat = depth.median() * (1 + 0.01 * torch.rand(depth.shape, generator=torch.Generator().manual_seed(0)))
    inverted = depth.median() ** 2 / depth
    assert true < 0.2, true
    assert float(shading_loss(flat, image, inv_K, fov)) > 0.8
    assert float(shading_loss(inverted, image, inv_K, fov)) > 1.0
    assert float(shading_loss(depth, 0.7 * image, inv_K, fov)) == pytest.approx(true, abs=1e-4)
    assert float(shading_loss(depth, image ** 1.5, inv_K, fov)) == pytest.approx(true, abs=0.05)
    assert float(shading_loss(depth, image, inv_K, torch.zeros_like(fov))) == 0.0
    assert float(shading_loss(depth, torch.ones_like(image), inv_K, fov)) == 0.0  # saturated everywhere
    bent = inverted.clone().requires_grad_()
    shading_loss(bent, image, inv_K, fov).backward()
    assert torch.isfinite(bent.grad).all() and bent.grad.abs().sum() > 0


def test_highlights_do_not_move_the_shading_loss():
    """A specular highlight (saturated pixels) pasted on the image is left out of the cells that count."""
    import torch

    from monopcc.method.light import shading_loss

    image, depth, inv_K, fov = _render_batch(1)
    spotted = image.clone()
    spotted[..., 100:116, 60:90] = 1.0
    assert float(shading_loss(depth, spotted, inv_K, fov)) == pytest.approx(float(shading_loss(depth, image, inv_K,
                                                                                                fov)), abs=0.01)


def test_training_with_the_shading_loss_logs_it_in_both_phases(tmp_path):
    """`--shading-weight` through the real CLI on the sample bag: the term is logged in warm-up and follow-up."""
    import json
    import subprocess
    import sys

    run = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "training.train", "bags/synthetic_colon", "--threads", "1", "--height", "64",
                    "--width", "64", "--depth-net", "lite", "--depth-net-kwargs", '{"width": 8}', "--pose-net-kwargs",
                    '{"width": 8}', "--batch-size", "2", "--warmup-steps", "1", "--followup-steps", "1",
                    "--log-every", "1", "--no-progress", "--shading-weight", "0.1", "--run-dir", str(run)],
                   check=True, capture_output=True, timeout=300)
    steps = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    steps = [row for row in steps if row["phase"] in ("warmup", "followup")]
    assert [row["phase"] for row in steps] == ["warmup", "followup"]
    assert all(0 < row["shading"] <= 0.2 for row in steps)  # the weight times a loss in [0, 2]
