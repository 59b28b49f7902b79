"""The light's inverse-square falloff as a depth cue, on renders whose light is known."""
import dataclasses

import numpy as np

from monopcc.data.synthetic import SyntheticConfig, make_scene, render_frame
from monopcc.evaluation.scoring import EvalSettings, read_sequence
from monopcc.method.light import irradiance_disparity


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
