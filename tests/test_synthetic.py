"""The synthetic renderer: ground truth that agrees with itself and with the images, determinism, perturbations."""
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_DEPTH_GT_TOPIC, COMPRESSED_IMAGE_TOPIC,
                              DEPTH_GT_TOPIC, IMAGE_TOPIC, ODOM_GT_TOPIC, BagReader, depth_from_msg)
from monopcc.messages import pose_from_odometry
from monopcc.data.synthetic import (SyntheticConfig, TubeField, make_scene, make_tube, perturb_global,
                                    perturb_local, render_frame, render_sequence, write_synthetic_bag)
from training import make_synthetic

CONFIG = SyntheticConfig(width=160, height=128, frames=10, seed=3, noise_std=0.0)  # noise-free: photometric checks


@pytest.fixture(scope="module")
def frames():
    return list(render_sequence(CONFIG))


def reproject(source, target):
    """Frame `source`'s depth moved into `target`'s camera: (projected z, target depth sampled there)."""
    height, width = source.depth.shape
    v, u = np.mgrid[0:height, 0:width]
    valid = np.isfinite(source.depth)
    points = np.linalg.inv(source.K) @ np.stack([u[valid], v[valid], np.ones(valid.sum())]) * source.depth[valid]
    T_source_to_target = np.linalg.inv(target.odom_T_cam) @ source.odom_T_cam
    moved = T_source_to_target[:3, :3] @ points + T_source_to_target[:3, 3:]
    pixels = target.K @ moved
    x, y = pixels[:2] / pixels[2]
    sampled = map_coordinates(target.depth, [y, x], order=1, mode="constant", cval=np.nan)
    return moved[2], sampled


@pytest.mark.parametrize("k", [1, 3, 8])
def test_depth_and_pose_agree_across_frames(frames, k):
    projected_z, sampled = reproject(frames[0], frames[k])
    seen = np.isfinite(sampled) & (projected_z > 0)
    assert seen.mean() > 0.4, "too little overlap to judge"
    relative_error = np.abs(sampled[seen] - projected_z[seen]) / projected_z[seen]
    assert np.median(relative_error) < 1e-3
    assert np.mean(relative_error < 0.01) > 0.9  # the rest are occlusion boundaries


def test_sample_bag_ground_truth_agrees_across_frames():
    """The shipped bag's compressed depth and odometry keep the reprojection consistency."""
    from pathlib import Path

    from monopcc.messages import intrinsics_from_camera_info
    from monopcc.data.synthetic import Frame

    bag = Path(__file__).resolve().parents[1] / "bags" / "synthetic_colon"
    with BagReader(bag) as reader:
        depths = [depth_from_msg(m) for _, _, m in reader.messages([COMPRESSED_DEPTH_GT_TOPIC])]
        poses = [pose_from_odometry(m) for _, _, m in reader.messages([ODOM_GT_TOPIC])]
        K = intrinsics_from_camera_info(next(m for _, _, m in reader.messages([CAMERA_INFO_TOPIC])))[0]
    assert len(depths) == len(poses) == 100 and depths[0].shape == (256, 320)
    source, target = (Frame(None, depths[i], poses[i], K, 0) for i in (10, 14))
    projected_z, sampled = reproject(source, target)
    seen = np.isfinite(sampled) & (projected_z > 0)
    assert seen.mean() > 0.4
    assert np.median(np.abs(sampled[seen] - projected_z[seen]) / projected_z[seen]) < 2e-3


def test_images_agree_with_ground_truth(frames):
    """Warping frame 2 into frame 1 with the true depth and pose matches frame 1 far better than frame 2 does."""
    target, source = frames[1], frames[2]
    height, width = target.depth.shape
    v, u = np.mgrid[0:height, 0:width]
    valid = np.isfinite(target.depth)
    points = np.linalg.inv(target.K) @ np.stack([u[valid], v[valid], np.ones(valid.sum())]) * target.depth[valid]
    T = np.linalg.inv(source.odom_T_cam) @ target.odom_T_cam
    pixels = source.K @ (T[:3, :3] @ points + T[:3, 3:])
    x, y = (pixels[:2] / pixels[2]).astype(np.float32)
    warped = cv2.remap(source.image, x[None], y[None], cv2.INTER_LINEAR)[0].astype(float)
    inside = (x > 1) & (x < width - 2) & (y > 1) & (y < height - 2)
    error_warped = np.abs(warped[inside] - target.image[valid][inside]).mean()
    error_identity = np.abs(source.image[valid][inside].astype(float) - target.image[valid][inside]).mean()
    assert error_warped < 0.5 * error_identity


def test_depth_is_metric_and_capped(frames):
    for frame in frames:
        finite = frame.depth[np.isfinite(frame.depth)]
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (128, 160)
        assert 0.3 < finite.size / frame.depth.size < 1.0  # the far lumen is NaN
        assert finite.min() > 1e-3 and finite.max() <= CONFIG.max_depth
    assert np.allclose(frames[0].odom_T_cam, np.eye(4))
    assert np.allclose(frames[0].K, [[0.82 * 160, 0, 80], [0, 1.02 * 128, 64], [0, 0, 1]])
    steps = np.linalg.norm(np.diff([f.odom_T_cam[:3, 3] for f in frames], axis=0), axis=1)
    assert (steps > 1e-4).all() and (steps < 3e-3).all()  # 0.6 mm per frame on average at 2 cm/s
    assert [f.stamp_ns - frames[0].stamp_ns for f in frames[:4]] == [0, 33_333_333, 66_666_667, 100_000_000]


def test_brightness_varies_between_frames(frames):
    means = [f.image.mean() for f in frames]
    assert max(means) - min(means) > 2


def test_tabulated_tube_matches_the_analytic_tube():
    rng = np.random.default_rng(0)
    tube = make_tube(rng, 0.018, 0.0, 0.05)
    field = TubeField.tabulate(tube)
    z = rng.uniform(0.001, 0.049, 5000)
    theta = rng.uniform(-np.pi, np.pi, 5000)
    error = np.abs(field.wall_radius(z, theta) - tube.wall_radius(z, theta))
    assert np.median(error) < 3e-6 and error.max() < 2e-5  # metres, on a radius of 18 mm
    cx, cy = tube.centreline(z)
    fx, fy = field.centreline(z)
    assert np.abs(fx - cx).max() < 1e-6 and np.abs(fy - cy).max() < 1e-6


def test_same_seed_same_frames_other_seed_others(frames):
    scene = make_scene(replace(CONFIG, frames=3))
    again = render_frame(scene, 2)
    assert np.array_equal(again.image, frames[2].image) and np.array_equal(again.depth, frames[2].depth, True)
    other = render_frame(make_scene(replace(CONFIG, frames=3, seed=4)), 2)
    assert not np.array_equal(other.image, frames[2].image)


def test_parallel_rendering_gives_the_same_frames(frames):
    parallel = list(render_sequence(replace(CONFIG, frames=4), workers=2))
    assert all(np.array_equal(a.image, b.image) for a, b in zip(parallel, frames))


def test_perturbation_changes_images_only(frames):
    perturbed = list(render_sequence(replace(CONFIG, frames=3, perturbation="global+local")))
    for plain, changed in zip(frames, perturbed):
        assert np.array_equal(plain.depth, changed.depth, equal_nan=True)
        assert np.array_equal(plain.odom_T_cam, changed.odom_T_cam)
        assert np.abs(plain.image.astype(int) - changed.image).mean() > 3


def value(image):
    return cv2.cvtColor(image, cv2.COLOR_RGB2HSV)[..., 2].astype(float)


@pytest.mark.parametrize("seed", range(6))
def test_global_perturbation_scales_v_by_a_factor_from_the_paper(frames, seed):
    image = frames[0].image
    out = perturb_global(image, np.random.default_rng(seed))
    v_in, v_out = value(image), value(out)
    mid = (v_in > 60) & (v_in < 200)
    ratio = np.median(v_out[mid] / v_in[mid])
    assert 0.79 < ratio < 0.91 or 1.09 < ratio < 1.21


def test_local_perturbation_is_spatially_varying(frames):
    image = frames[0].image
    ratios = []
    for seed in range(4):
        out = perturb_local(image, np.random.default_rng(seed))
        v_in, v_out = value(image), value(out)
        mid = (v_in > 60) & (v_in < 150)
        ratios.append(np.std(v_out[mid] / v_in[mid]))
    assert min(ratios) > 0.03


def test_unknown_perturbation_is_refused():
    with pytest.raises(ValueError, match="perturbation must be one of"):
        SyntheticConfig(perturbation="local")


@pytest.mark.parametrize("storage,compressed", [("sqlite3", False), ("mcap", True)])
def test_synthetic_bag_layout(tmp_path, storage, compressed):
    config = SyntheticConfig(width=64, height=48, frames=3, seed=1)
    bag = write_synthetic_bag(tmp_path / "bag", config, storage=storage, compressed=compressed)
    image_topic = COMPRESSED_IMAGE_TOPIC if compressed else IMAGE_TOPIC
    depth_topic = COMPRESSED_DEPTH_GT_TOPIC if compressed else DEPTH_GT_TOPIC
    expected = list(render_sequence(config))
    with BagReader(bag) as reader:
        assert set(reader.topics) == {image_topic, CAMERA_INFO_TOPIC, depth_topic, ODOM_GT_TOPIC}
        depths = [(t, depth_from_msg(m)) for _, t, m in reader.messages([depth_topic])]
        poses = [pose_from_odometry(m) for _, _, m in reader.messages([ODOM_GT_TOPIC])]
    for frame, (timestamp, depth), pose in zip(expected, depths, poses, strict=True):
        assert timestamp == frame.stamp_ns
        assert np.array_equal(np.isnan(depth), np.isnan(frame.depth))
        assert np.nanmax(np.abs(depth - frame.depth) / frame.depth) < (1e-3 if compressed else 1e-7)
        assert np.allclose(pose, frame.odom_T_cam, atol=1e-9)


def test_make_synthetic_command(tmp_path):
    assert make_synthetic.main([str(tmp_path / "bag"), "--frames", "2", "--width", "48", "--height", "32",
                                "--storage", "sqlite3", "--intrinsics", "0.9", "1.1", "0.5", "0.5"]) == 0
    with BagReader(tmp_path / "bag") as reader:
        assert reader.message_count(IMAGE_TOPIC) == 2
        info = next(m for _, _, m in reader.messages([CAMERA_INFO_TOPIC]))
    assert np.allclose(np.asarray(info.k).reshape(3, 3), [[43.2, 0, 24], [0, 35.2, 16], [0, 0, 1]])


def test_random_scenes_vary_within_their_ranges_and_repeat_per_seed():
    from monopcc.data.synthetic import IMAGE_SIZES, SCENE_RANGES, random_config
    configs = [random_config(seed) for seed in range(40)]
    assert random_config(3) == configs[3]
    for name, (low, high) in SCENE_RANGES.items():
        values = [getattr(c, name) for c in configs]
        assert all(low <= v <= high for v in values), name
        assert max(values) - min(values) > 0.3 * (high - low), name  # spread over the range, not one value
    assert {(c.width, c.height) for c in configs} == set(IMAGE_SIZES)
    assert len({c.texture_colour for c in configs}) == 40 and len({c.K_normalised[0][0] for c in configs}) == 40


def test_style_settings_change_the_image_and_not_the_geometry():
    base = SyntheticConfig(width=64, height=48, frames=2, seed=4, noise_std=0.0)
    frame = render_frame(make_scene(base), 1)
    for change in ({"light_power": 3.0}, {"texture_colour": (0.5, 0.5, 0.5)}, {"falloff": 2.3}, {"specular": 0.0},
                   {"vignetting": 0.1}, {"response_gamma": 1.8}, {"white_balance": (1.1, 1.0, 0.9)},
                   {"motion_blur": 30.0}, {"jpeg_quality": 40}, {"wetness": 1.0}, {"mucus": 0.5}):
        other = render_frame(make_scene(replace(base, **change)), 1)
        assert not np.array_equal(other.image, frame.image), change
        np.testing.assert_array_equal(other.depth, frame.depth)
    bent = render_frame(make_scene(replace(base, bend=2.0, fold_height=1.4)), 1)
    assert not np.allclose(np.nan_to_num(bent.depth), np.nan_to_num(frame.depth))


def test_synthetic_set_has_disjoint_splits_and_a_training_description(tmp_path):
    from monopcc.data.spec import DataSpec
    from training import make_synthetic_set
    out = tmp_path / "set"
    argv = [str(out), "--train", "2", "--val", "1", "--test", "1", "--frames", "3", "--eval-frames", "3",
            "--image-size", "64", "48"]
    assert make_synthetic_set.main(argv) == 0
    scenes = json.loads((out / "scenes.json").read_text())
    assert sorted(scenes) == ["test/seq_3000", "train/seq_1000", "train/seq_1001", "val/seq_2000"]
    assert len({s["seed"] for s in scenes.values()}) == 4
    spec = DataSpec.from_yaml(out / "data.yaml")
    assert [Path(s.path).name for s in spec.train] == ["seq_1000", "seq_1001"]
    assert [Path(s.path).name for s in spec.val] == ["seq_2000"]
    mtime = (out / "train" / "seq_1000" / "metadata.yaml").stat().st_mtime
    assert make_synthetic_set.main(argv) == 0  # a rerun keeps finished sequences
    assert (out / "train" / "seq_1000" / "metadata.yaml").stat().st_mtime == mtime


def test_the_narrow_family_draws_from_its_own_ranges():
    from monopcc.data.synthetic import SCENE_FAMILIES, random_config
    narrow = SCENE_FAMILIES["narrow"]
    configs = [random_config(seed, family="narrow") for seed in range(30)]
    for name, (low, high) in narrow.ranges.items():
        assert all(low <= getattr(c, name) <= high for c in configs), name
    assert max(c.radius for c in configs) < min(SCENE_FAMILIES["colon"].ranges["radius"][1], 0.0131)
    assert {(c.width, c.height) for c in configs} == set(narrow.image_sizes)
    assert all(narrow.focal_range[0] <= c.K_normalised[0][0] <= narrow.focal_range[1] for c in configs)
    assert random_config(1000, family="narrow") != random_config(1000)  # same seed, another scene
    assert random_config(1000, family="narrow") == random_config(1000, family="narrow")
    with pytest.raises(ValueError, match="scene family"):
        random_config(0, family="bladder")


def test_synthetic_set_of_another_family(tmp_path):
    from training import make_synthetic_set
    out = tmp_path / "narrow"
    assert make_synthetic_set.main([str(out), "--family", "narrow", "--train", "1", "--val", "0", "--test", "0",
                                    "--frames", "2", "--image-size", "64", "64"]) == 0
    scene = json.loads((out / "scenes.json").read_text())["train/seq_1000"]
    assert 0.008 <= scene["radius"] <= 0.013 and 2.4 <= scene["falloff"] <= 3.0


def test_the_cavity_families_draw_a_camera_and_wet_tissue_per_scene():
    """sinus and stomach draw every appearance setting within APPEARANCE_RANGES (JPEG on in most scenes, every
    field-of-view shape); the colon family draws none, so its seeds render the scenes they always did."""
    from monopcc.data.synthetic import APPEARANCE_RANGES, SCENE_FAMILIES, random_config
    for family in ("sinus", "stomach"):
        configs = [random_config(seed, family=family) for seed in range(40)]
        for name in ("wetness", "mucus", "response_gamma", "motion_blur"):
            low, high = APPEARANCE_RANGES[name]
            values = [getattr(c, name) for c in configs]
            assert all(low <= v <= high for v in values) and max(values) - min(values) > 0.5 * (high - low), name
        assert 20 <= sum(c.jpeg_quality > 0 for c in configs) < 40
        assert {c.fov_shape for c in configs} == set(APPEARANCE_RANGES["fov"][0])
        assert all(0.8 <= c.white_balance[0] <= 1.2 and c.white_balance[1] == 1.0 for c in configs)
        for name, (low, high) in SCENE_FAMILIES[family].ranges.items():
            assert all(low <= getattr(c, name) <= high for c in configs), (family, name)
    colon = random_config(1000)
    assert (colon.wetness, colon.mucus, colon.response_gamma, colon.motion_blur, colon.jpeg_quality,
            colon.white_balance, colon.fov_shape) == (0.0, 0.0, 2.2, 0.0, 0, (1.0, 1.0, 1.0), "full")


def test_a_sinus_scene_keeps_its_lumen_open_and_its_highlights_on_the_wet_patches():
    """The narrow, bulging sinus lumen never closes across the camera's path (finite images, depth beyond 1 mm),
    and wet patches add highlights to the same scene."""
    from monopcc.data.synthetic import random_config
    for seed in (1000, 1002, 1005):
        config = replace(random_config(seed, frames=40, family="sinus"), width=80, height=64)
        scene = make_scene(config)
        for index in (0, 20, 39):
            frame = render_frame(scene, index)
            assert np.nanmin(frame.depth) > 1e-3, (seed, index)
    config = replace(random_config(1001, frames=2, family="sinus"), width=96, height=80, jpeg_quality=0)
    wet = render_frame(make_scene(replace(config, wetness=1.5, mucus=0.0)), 1)
    dry = render_frame(make_scene(replace(config, wetness=0.0, mucus=0.0)), 1)
    np.testing.assert_array_equal(wet.depth, dry.depth)
    def brightest(frame):  # the mean of the brightest 2 % of the pixels
        grey = frame.image.mean(axis=2).ravel()
        return np.sort(grey)[-len(grey) // 50:].mean()

    assert brightest(wet) > brightest(dry) + 10 and np.abs(wet.image.astype(int) - dry.image).mean() > 1


def test_make_synthetic_set_keeps_the_family_s_field_of_view_unless_told(tmp_path):
    """docs/data.md's sinus line, as written but for its size: each scene keeps the field of view it drew."""
    import shlex

    from readme import readme_commands
    from training import make_synthetic_set
    line, = [c for c in readme_commands(".venv/bin/python -m training.make_synthetic_set ") if "--family sinus" in c]
    argv = shlex.split(line)[4:] + ["--train", "1", "--val", "0", "--test", "0", "--frames", "2", "--image-size", "48",
                                    "48"]
    assert make_synthetic_set.main([str(tmp_path / "drawn")] + argv) == 0
    drawn = json.loads((tmp_path / "drawn" / "scenes.json").read_text())
    from monopcc.data.synthetic import random_config
    assert [s["fov_shape"] for s in drawn.values()] == [random_config(1000, family="sinus").fov_shape]
    assert make_synthetic_set.main([str(tmp_path / "told")] + argv + ["--fov-shape", "octagon"]) == 0
    told = json.loads((tmp_path / "told" / "scenes.json").read_text())
    assert {s["fov_shape"] for s in told.values()} == {"octagon"} and {s["fov_extent"] for s in told.values()} == {0.95}
    with pytest.raises(SystemExit):
        make_synthetic_set.main([str(tmp_path / "bad")] + argv + ["--fov-extent", "0.9"])


def test_make_synthetic_set_draws_the_camera_response_and_keeps_the_scenes(tmp_path):
    """--response-gamma draws each scene's response from its range; every other setting is the scene's own, and a
    linear camera darkens the same frame's mid-tones without moving its depth."""
    from training import make_synthetic_set
    argv = ["--train", "3", "--val", "0", "--test", "0", "--frames", "2", "--image-size", "48", "40"]
    assert make_synthetic_set.main([str(tmp_path / "default")] + argv) == 0
    assert make_synthetic_set.main([str(tmp_path / "linear")] + argv + ["--response-gamma", "0.8", "1.25"]) == 0
    default = json.loads((tmp_path / "default" / "scenes.json").read_text())
    linear = json.loads((tmp_path / "linear" / "scenes.json").read_text())
    gammas = [s["response_gamma"] for s in linear.values()]
    assert all(0.8 <= g <= 1.25 for g in gammas) and len(set(gammas)) == 3
    assert {s["response_gamma"] for s in default.values()} == {2.2}
    for name in default:
        assert {**default[name], "response_gamma": None} == {**linear[name], "response_gamma": None}
    from monopcc.evaluation.scoring import EvalSettings, read_sequence
    srgb, lin = [read_sequence(tmp_path / name / "train" / "seq_1000", EvalSettings())[0] for name in ("default", "linear")]
    np.testing.assert_array_equal(srgb.depth, lin.depth)
    assert lin.image.mean() < srgb.image.mean() - 20
    with pytest.raises(SystemExit):
        make_synthetic_set.main([str(tmp_path / "bad")] + argv + ["--response-gamma", "2", "1"])
