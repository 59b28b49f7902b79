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
