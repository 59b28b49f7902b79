"""Field-of-view masks: found in renders inside a circle, read from files, and kept to by the losses, the two-view
geometry and the evaluation."""
import dataclasses

import cv2
import numpy as np
import pytest
import torch

from monopcc.data.fov import (DARK_LEVEL, MASK_FILE, FieldOfViewError, detect_mask, read_mask, recording_mask, shape_mask,
                              write_mask)
from monopcc.data.synthetic import SyntheticConfig, make_scene, render_frame, write_synthetic_bag
from monopcc.data.two_view import TwoViewSettings, correspondences, grey_levels
from monopcc.evaluation.scoring import EvalSettings, evaluate_model, read_sequence
from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.method.steps import LossConfig, Views, warped_photometric

CIRCLE = SyntheticConfig(width=160, height=128, frames=6, fov_shape="circle", fov_extent=0.9, seed=3)


@pytest.fixture(scope="module")
def circle_frames():
    scene = make_scene(CIRCLE)
    return [render_frame(scene, i) for i in range(CIRCLE.frames)]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_renders_inside_a_circle_are_black_outside_with_no_depth(circle_frames):
    inside = shape_mask("circle", 128, 160, 0.9)
    assert 0.4 < inside.mean() < 0.7
    for frame in circle_frames:
        assert (frame.image[~inside] == 0).all() and np.isnan(frame.depth[~inside]).all()
        assert np.isfinite(frame.depth[inside]).mean() > 0.5


def test_the_field_of_view_is_found_from_the_frames(circle_frames):
    inside = shape_mask("circle", 128, 160, 0.9)
    images = [f.image for f in circle_frames]
    found = detect_mask(images)
    assert iou(found, inside) > 0.88 and not (found & ~inside).any()  # shrunk at the soft edge, never outside
    darkened = [image.copy() for image in images]
    for image in darkened:
        image[60:70, 75:85] = 0  # dark tissue inside the view (the far lumen) stays in
    assert found[60:70, 75:85].all() and detect_mask(darkened)[60:70, 75:85].all()
    assert detect_mask([np.full((20, 30, 3), 100, np.uint8)]).all()  # no border
    for shape in ("octagon", "rounded"):
        drawn = shape_mask(shape, 128, 160)
        assert iou(detect_mask([np.where(drawn, 120, 0).astype(np.uint8)]), drawn) > 0.88
    with pytest.raises(FieldOfViewError, match="no field of view"):
        detect_mask([np.zeros((20, 30, 3), np.uint8)])
    with pytest.raises(FieldOfViewError, match="different sizes"):
        detect_mask([images[0], images[0][:64]])


def test_masks_read_from_files_and_from_a_bag_folder(tmp_path, circle_frames):
    inside = shape_mask("circle", 128, 160, 0.9)
    write_mask(tmp_path / "mask.png", inside)
    assert np.array_equal(read_mask(tmp_path / "mask.png"), inside)
    assert read_mask(tmp_path / "mask.png", (80, 64)).shape == (64, 80)
    with pytest.raises(FieldOfViewError, match="not a readable mask"):
        read_mask(tmp_path / "missing.png")
    write_mask(tmp_path / "empty.png", np.zeros((4, 4), bool))
    with pytest.raises(FieldOfViewError, match="empty"):
        read_mask(tmp_path / "empty.png")
    images = [f.image for f in circle_frames]
    write_mask(tmp_path / MASK_FILE, shape_mask("octagon", 128, 160))  # a bag folder's own mask wins over detection
    assert np.array_equal(recording_mask(tmp_path, images, "auto"), shape_mask("octagon", 128, 160))
    assert recording_mask(tmp_path, images, None) is None and recording_mask(tmp_path, images, "none") is None
    assert np.array_equal(recording_mask(tmp_path, images, tmp_path / "mask.png"), inside)


def test_the_photometric_loss_ignores_what_lies_outside_the_field_of_view():
    """Whatever the black frame holds, in the target or in the sources, the loss is the same."""
    torch.manual_seed(0)
    height, width = 32, 40
    inside = torch.from_numpy(shape_mask("circle", height, width, 0.9)).float()[None, None]
    K = torch.tensor([[[30.0, 0, 19.5, 0], [0, 30.0, 15.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 0.05  # the warp moves pixels across the edge of the view

    def loss(target, sources):
        views = Views(target, sources, target, sources, K, torch.linalg.inv(K), inside)
        return warped_photometric(views, sources, [torch.full((1, 1, height, width), 1.0)], [T, T.clone()])[0]

    target, sources = torch.rand(1, 3, height, width), [torch.rand(1, 3, height, width) for _ in range(2)]
    outside = inside < 0.5
    noisy = [torch.where(outside, torch.rand_like(image), image) for image in [target] + sources]
    assert torch.isclose(loss(target, sources), loss(noisy[0], noisy[1:]), atol=1e-7)
    views = Views(target, sources, target, sources, K, torch.linalg.inv(K))  # without a mask the frame counts
    unmasked = [warped_photometric(dataclasses.replace(views, target=image[0], sources=image[1:]), image[1:],
                                   [torch.full((1, 1, height, width), 1.0)], [T, T.clone()])[0]
                for image in ([target] + sources, noisy)]
    assert not torch.isclose(*unmasked, atol=1e-4)
    LossConfig()  # the settings above are the defaults' own


def test_two_view_correspondences_stay_inside_the_field_of_view(circle_frames):
    inside = shape_mask("circle", 128, 160, 0.7)  # narrower than the rendered circle: only the mask can keep to it
    points_target, points_source, _ = correspondences(grey_levels(circle_frames[0].image),
                                                      grey_levels(circle_frames[2].image), TwoViewSettings(), inside)
    assert len(points_target) > 50
    assert inside[points_target[:, 1].astype(int), points_target[:, 0].astype(int)].all()
    assert inside[np.rint(points_source[:, 1]).astype(int), np.rint(points_source[:, 0]).astype(int)].mean() > 0.95


def test_the_evaluation_counts_only_the_field_of_view(tmp_path):
    bag = write_synthetic_bag(tmp_path / "bag", dataclasses.replace(CIRCLE, frames=3, fov_shape="full"))
    narrow = shape_mask("circle", 128, 160, 0.6)
    write_mask(tmp_path / "narrow.png", narrow)
    model = resolve_model(bundled_model_path(), "cpu")
    whole = evaluate_model(model, [bag], EvalSettings(pictures=0))
    kept = evaluate_model(model, [bag], EvalSettings(pictures=0, fov_mask=str(tmp_path / "narrow.png")))
    for a, b in zip(whole.rows, kept.rows):
        assert b["points"] < a["points"] and b["points"] <= narrow.sum()
    assert cv2.imread(str(tmp_path / "narrow.png")) is not None


def test_the_guide_s_slow_circular_renders(tmp_path):
    """docs/data.md's make_synthetic_set line, as written but for its frame count: sequences inside a circle, in
    a black frame with no depth there, at a quarter of the drawn speed."""
    import json
    import shlex

    from readme import readme_commands
    from training import make_synthetic_set

    line, = [c for c in readme_commands(".venv/bin/python -m training.make_synthetic_set ") if "--fov-shape" in c]
    argv = shlex.split(line, comments=True)[3:]
    argv[argv.index("--eval-frames") + 1] = "2"
    argv[0] = str(tmp_path / "slow_circle")
    assert make_synthetic_set.main(argv) == 0
    scenes = json.loads((tmp_path / "slow_circle" / "scenes.json").read_text())
    assert len(scenes) == 2 and all(s["fov_shape"] == "circle" for s in scenes.values())
    drawn = {name: make_synthetic_set.random_config(int(name[-4:]), frames=2).speed for name in scenes}
    assert all(abs(s["speed"] - 0.25 * drawn[name]) < 1e-12 for name, s in scenes.items())
    frames = read_sequence(tmp_path / "slow_circle" / "test" / "seq_3000", EvalSettings())
    inside = shape_mask("circle", *frames[0].image.shape[:2], 0.95)
    assert (frames[0].image[~inside].max(axis=1) <= DARK_LEVEL).mean() > 0.98  # black but for jpeg's ringing
    assert np.isnan(frames[0].depth[~inside]).all()
