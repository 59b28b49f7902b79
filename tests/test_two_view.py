"""Two-view motion from optical flow, on the sample bag's rendered frames and their exact camera motion."""
import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from conftest import REPO
from monopcc.data.augment import flip_pose
from monopcc.data.bag import ODOM_GT_TOPIC, BagReader, BagWriter
from monopcc.data.dataset import BagTripletDataset
from monopcc.data.synthetic import SyntheticConfig, render_sequence
from monopcc.data.two_view import TwoViewError, TwoViewSettings, estimate_motion, sequence_motions
from monopcc.evaluation.metrics import compute_re

SAMPLE_BAG = REPO / "bags" / "synthetic_colon"


def rotation_angle(R: np.ndarray) -> float:
    """Degrees of the rotation (3, 3)."""
    return float(np.degrees(compute_re(R[None], np.eye(3)[None])))


@pytest.fixture(scope="module")
def true_motion():
    """Neighbouring frames of the sample bag at its own 320×256 with their true T_t→s."""
    return BagTripletDataset(SAMPLE_BAG, (1,), 256, 320, pose_topic=ODOM_GT_TOPIC)


def _pair(dataset, index):
    item = dataset[index]
    frames = item["frames"].numpy().transpose(0, 2, 3, 1)
    return frames[0], frames[1], item["K"].numpy()[:3, :3].astype(np.float64), \
        item["T_target_to_sources"][0].numpy().astype(np.float64)


def usable_motions(dataset, indices):
    """(index, TwoViewMotion, true T_t→s (4, 4)) of the usable pairs among `indices`."""
    for index in indices:
        target, source, K, T_true = _pair(dataset, index)
        motion = estimate_motion(target, source, K)
        if motion.usable:
            yield index, motion, T_true


def test_known_motion_is_recovered_within_bounds(true_motion):
    """Rendered pairs (about 1° of true rotation a frame): median rotation error ≤ 0.3°, median direction
    error ≤ 12° over the usable pairs, and at least half of the pairs usable. Measured at this commit: 0.13°
    and 7° (benchmarks/RESULTS.md, "Training without camera pose")."""
    rotation, direction, usable = [], [], 0
    indices = range(0, len(true_motion), 4)
    for _, motion, T_true in usable_motions(true_motion, indices):
        usable += 1
        assert 0 < motion.inlier_share <= 1 and motion.parallax > 0
        rotation.append(rotation_angle(motion.T_target_to_source[:3, :3] @ T_true[:3, :3].T))
        heading = T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])
        np.testing.assert_allclose(np.linalg.norm(motion.T_target_to_source[:3, 3]), 1.0, rtol=1e-6)
        direction.append(float(np.degrees(np.arccos(np.clip(heading @ motion.T_target_to_source[:3, 3], -1, 1)))))
    assert usable >= len(indices) / 2
    assert np.median(rotation) <= 0.3 and np.median(direction) <= 12.0
    true_rotation = [rotation_angle(_pair(true_motion, i)[3][:3, :3]) for i in indices]
    assert np.median(true_rotation) > 3 * np.median(rotation)  # the motion itself is well above the error


def test_a_still_pair_and_a_pure_rotation_are_flagged_not_returned(true_motion):
    target, _, K, _ = _pair(true_motion, 10)
    still = estimate_motion(target, target.copy(), K)
    assert still.flag == "still" and not still.usable
    turn = cv2.Rodrigues(np.radians([0.6, -1.2, 0.4]))[0]
    H = K @ turn @ np.linalg.inv(K)  # what a camera turning on the spot sees: no parallax
    turned = cv2.warpPerspective(np.ascontiguousarray(target), H, target.shape[1::-1], flags=cv2.INTER_CUBIC,
                                 borderMode=cv2.BORDER_REFLECT)
    rotation = estimate_motion(target, turned, K)
    assert rotation.flag == "pure_rotation" and rotation.parallax < TwoViewSettings().min_parallax
    assert rotation.flow > 1.0  # the pair moved: it is flagged for its lack of parallax, not for standing still


def test_bad_input_is_a_clear_error(true_motion):
    target, source, K, _ = _pair(true_motion, 0)
    with pytest.raises(TwoViewError, match="source frame is blank"):
        estimate_motion(target, np.full_like(source, 0.5), K)
    with pytest.raises(TwoViewError, match="differ in size"):
        estimate_motion(target, source[:200], K)
    with pytest.raises(TwoViewError, match="K must be"):
        estimate_motion(target, source, np.zeros((3, 3)))


def _bag_without_poses(folder):
    """The sample bag without its odometry, as most endoscopy recordings are."""
    with BagReader(SAMPLE_BAG) as reader, BagWriter(folder) as writer:
        for topic, _, msg in reader.messages([t for t in reader.topics if t != ODOM_GT_TOPIC]):
            writer.write(topic, msg)
    return folder


def test_dataset_motion_is_cached_by_content_offsets_and_size_and_flips_with_the_images(tmp_path):
    bag = _bag_without_poses(tmp_path / "plain")
    cache = tmp_path / "cache"
    at_offsets = TwoViewSettings(max_gap=1)  # every source at its offset: one estimate per neighbouring pair
    first = BagTripletDataset(bag, (-1, 1), 64, 80, two_view=at_offsets, two_view_cache=cache, progress=False)
    files = sorted(cache.glob("*.npz"))
    assert len(files) == 1 and sum(first.two_view_flags.values()) == 99  # one estimate per neighbouring pair
    written = files[0].stat().st_mtime_ns
    again = BagTripletDataset(bag, (-1, 1), 64, 80, two_view=at_offsets, two_view_cache=cache, progress=False)
    assert files[0].stat().st_mtime_ns == written and again.two_view_flags == first.two_view_flags
    np.testing.assert_array_equal(again.bags[0].two_view[0], first.bags[0].two_view[0])
    T, usable, points = first.bags[0].two_view
    np.testing.assert_allclose(T[5, 0], np.linalg.inv(T[4, 1]), atol=1e-9)  # t→t−1 is the inverse of t−1→t
    assert not usable[0, 0] and np.isnan(T[0, 0]).all()  # the first frame has no earlier source
    assert np.isfinite(points[usable]).all(axis=-1).sum(axis=-1).min() >= 16  # every usable pair has points

    BagTripletDataset(bag, (1,), 64, 80, two_view=at_offsets, two_view_cache=cache, progress=False)
    BagTripletDataset(bag, (-1, 1), 64, 80, two_view=TwoViewSettings(max_gap=1, min_parallax=0.2), two_view_cache=cache,
                      progress=False)
    assert len(list(cache.glob("*.npz"))) == 3  # other offsets, other settings: other entries
    moved = tmp_path / "moved"
    shutil.copytree(bag, moved)  # the same content elsewhere is the same entry
    BagTripletDataset(moved, (-1, 1), 64, 80, two_view=at_offsets, two_view_cache=cache, progress=False)
    assert len(list(cache.glob("*.npz"))) == 3

    flipped = BagTripletDataset(bag, (-1, 1), 64, 80, two_view=at_offsets, two_view_cache=cache,
                                progress=False, augment=True, flip_probability=1.0)
    plain = BagTripletDataset(bag, (-1, 1), 64, 80, two_view=at_offsets, two_view_cache=cache, progress=False)
    torch.testing.assert_close(flipped[7]["T_target_to_sources"], flip_pose(plain[7]["T_target_to_sources"]))
    assert torch.equal(flipped[7]["motion_usable"], plain[7]["motion_usable"])
    torch.testing.assert_close(flipped[7]["two_view_points"][..., 0], 1 - plain[7]["two_view_points"][..., 0],
                               equal_nan=True)

    skipping = BagTripletDataset(bag, (-1, 1), 64, 80, two_view=at_offsets, two_view_cache=cache,
                                 progress=False, require_motion=True)
    assert len(skipping) == int(usable[1:-1].all(axis=1).sum()) < len(plain)
    assert all(bool(skipping[i]["motion_usable"].all()) for i in range(0, len(skipping), 10))
    with pytest.raises(ValueError, match="not both"):
        BagTripletDataset(SAMPLE_BAG, (-1, 1), 64, 80, pose_topic=ODOM_GT_TOPIC, two_view=at_offsets)


def test_monopcc_train_with_flow_motion_trains_on_a_bag_without_poses(tmp_path, monkeypatch):
    """`monopcc-train --motion flow` on a recording with no pose topic: it trains, validates, exports, and a
    second run reuses the cached motion."""
    from training.train import main
    monkeypatch.setenv("MONOPCC_CACHE_DIR", str(tmp_path / "cache"))
    bag = _bag_without_poses(tmp_path / "plain")
    with BagReader(bag) as reader:
        assert ODOM_GT_TOPIC not in reader.topics
    common = [str(bag), "--motion", "flow", "--warmup-steps", "2", "--followup-steps", "1", "--height", "64",
              "--width", "64", "--batch-size", "2", "--pose-net-kwargs", '{"width": 16}', "--depth-net-kwargs",
              '{"width": 16}', "--no-progress"]
    assert main(common + ["--run-dir", str(tmp_path / "run"), "--val", str(bag), "--validate-every", "1",
                          "--validate-frames", "4"]) == 0
    assert (tmp_path / "run" / "model.pt").is_file()
    import subprocess
    import sys
    curves = subprocess.run([sys.executable, "-m", "benchmarks.probes.training_curves", str(tmp_path / "run"), "--plot",
                             str(tmp_path / "curves.png"), "--json", str(tmp_path / "curves.json")], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert curves.returncode == 0, curves.stderr
    summary, = json.loads((tmp_path / "curves.json").read_text())
    assert summary["steps"] == [1, 2, 3] and summary["final_over_best"] >= 1.0
    assert (tmp_path / "curves.png").stat().st_size > 1000 and "| run |" in curves.stdout
    logged = [line for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines() if '"pose"' in line]
    assert logged  # the PoseNet's regression onto the flow's motion was trained
    cached = sorted((tmp_path / "cache" / "two_view").glob("*.npz"))
    assert len(cached) == 1
    written = cached[0].stat().st_mtime_ns
    assert main(common + ["--run-dir", str(tmp_path / "again"), "--flow-fallback", "posenet", "--validate-every", "0"]) == 0
    assert cached[0].stat().st_mtime_ns == written


def test_triangulated_inliers_give_the_translation_length_against_the_true_depth(true_motion):
    """median(D_true(x, y) / z) over a pair's triangulated inliers is the true length of its translation
    (metres, the true depth's unit), within 25 % at the median over pairs."""
    depth = BagTripletDataset(SAMPLE_BAG, (1,), 256, 320, pose_topic=ODOM_GT_TOPIC, depth_topic="/ground_truth/depth")
    ratios = []
    for index, motion, T_true in usable_motions(true_motion, range(2, len(depth), 6)):
        rows = motion.points_target[np.isfinite(motion.points_target).all(axis=1)]
        assert len(rows) >= 16 and (rows[:, :2] >= 0).all() and (rows[:, :2] <= 1).all() and (rows[:, 2] > 0).all()
        truth = depth[index]["depth_gt"][0].numpy()
        x, y = np.rint(rows[:, 0] * 319).astype(int), np.rint(rows[:, 1] * 255).astype(int)
        length = np.nanmedian(truth[y, x] / rows[:, 2])
        ratios.append(length / np.linalg.norm(T_true[:3, 3]))
    assert len(ratios) >= 5 and 0.75 < np.median(ratios) < 1.25


def test_two_view_probe_runs_as_a_user_would(tmp_path):
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "benchmarks.probes.two_view", str(SAMPLE_BAG), "--size", "160", "128",
                          "--json", str(tmp_path / "rows.json")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "| synthetic_colon | 160×128 | 99 |" in out.stdout
    row, = json.loads((tmp_path / "rows.json").read_text())
    assert row["pairs"] == 99 and 0 <= row["rotation_error_deg_median"] < row["true_rotation_deg_median"]
    assert 0 < row["re"] < np.radians(row["true_rotation_deg_median"])  # snippet RE below one frame's rotation


def test_slow_motion_takes_the_nearest_source_with_parallax(tmp_path):
    """A camera at a quarter of the sample scene's speed: at the offsets themselves most pairs lack parallax; the
    search out to `max_gap` finds a usable source for most, always the nearest one on the offset's side."""
    config = SyntheticConfig(width=160, height=128, frames=24, speed=0.005, seed=7)
    frames = [frame.image for frame in render_sequence(config)]
    K = np.broadcast_to(config.K, (len(frames), 3, 3))
    _, near, _, _, at = sequence_motions(frames, K, (-1, 1), TwoViewSettings(max_gap=1))
    T, usable, _, flags, chosen = sequence_motions(frames, K, (-1, 1), TwoViewSettings(max_gap=6))
    inner = slice(6, -6)  # targets with room for the whole search on both sides
    assert usable[inner].mean() > max(0.8, 2 * near[inner].mean()), (near[inner].mean(), usable[inner].mean())
    assert np.array_equal(at[1:-1], np.arange(1, 23)[:, None] + [[-1, 1]])
    for target in range(6, 18):
        for column, side in enumerate((-1, 1)):
            gap = abs(chosen[target, column] - target)
            assert 1 <= gap <= 6 and np.sign(chosen[target, column] - target) == side
            if usable[target, column]:  # every nearer source on that side was flagged
                assert all(not sequence_motions([frames[min(target, target + side * g)], frames[max(target, target + side * g)]],
                                                K[:2], (1,), TwoViewSettings(max_gap=1))[1][0, 0] for g in range(1, gap))
    assert sum(flags.values()) == len({tuple(sorted((t, int(s)))) for t, row in enumerate(chosen) for s in row if s >= 0})
