"""BagTripletDataset on real bags written with rosbags: triplets, gaps, bags, encodings, intrinsics, ground
truth, augmentation, DataLoader workers and bad input."""
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from monopcc.data.bag import (CAMERA_INFO_TOPIC, DEPTH_GT_TOPIC, IMAGE_TOPIC, ODOM_GT_TOPIC, TYPESTORE, BagError,
                              BagWriter, MissingTopicError, camera_info_msg, compressed_image_msg, depth_msg, header,
                              odometry_msg)
from monopcc.data.dataset import BagTripletDataset, collate_triplets, points_inside

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / "bags" / "synthetic_colon"
W, H = 32, 24
K_PIXELS = np.array([[30.0, 0, 16], [0, 24.0, 12], [0, 0, 1]])
PERIOD = 33_333_333
T0 = 1_000_000_000_000


def colour(i: int) -> np.ndarray:
    """Frame i's flat RGB colour, so that an item tells which frames it holds."""
    return np.array([8 * i % 256, 255 - 8 * i % 256, 100], np.uint8)


def image(i: int) -> np.ndarray:
    out = np.broadcast_to(colour(i), (H, W, 3)).copy()
    out[:, : W // 4] = 0  # an asymmetric mark to see flips
    return out


def frame_id(frames: torch.Tensor) -> list[int]:
    """Decode frame indices from the colours of an item's frames (N,3,h,w)."""
    red = (frames[:, 0, :, -1] * 255).round().mean(dim=1)
    return [int(round(r.item() / 8)) for r in red]


def raw_image_msg(i: int, stamp: int, encoding: str):
    rgb = image(i)
    pixels = {"rgb8": rgb, "bgr8": rgb[:, :, ::-1], "rgba8": np.dstack([rgb, np.full((H, W), 9, np.uint8)]),
              "mono8": rgb[:, :, 1], "rgb16": rgb.astype("<u2") * 257}[encoding]
    data = np.ascontiguousarray(pixels).view(np.uint8).reshape(H, -1)
    return TYPESTORE.types["sensor_msgs/msg/Image"](
        header=header(stamp, "endoscope_optical_frame"), height=H, width=W, encoding=encoding, is_bigendian=0,
        step=data.shape[1], data=data.ravel())


def pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [0.001 * i, 0.0, 0.002 * i]
    return T


def write_bag(path, n=10, storage="mcap", encoding="rgb8", stamps=None, camera_info=True, gt=True, bad=(),
              unposed=()):
    stamps = [T0 + i * PERIOD for i in range(n)] if stamps is None else stamps
    with BagWriter(path, storage) as writer:
        for i, stamp in enumerate(stamps):
            if encoding == "jpeg":
                msg = compressed_image_msg(image(i), stamp, format="png")
                topic = IMAGE_TOPIC + "/compressed"
            else:
                msg, topic = raw_image_msg(i, stamp, encoding), IMAGE_TOPIC
            if i in bad:
                msg.data = msg.data[: len(msg.data) // 2]
            writer.write(topic, msg)
            if camera_info:
                writer.write(CAMERA_INFO_TOPIC, camera_info_msg(K_PIXELS, W, H, stamp))
            if gt:
                writer.write(DEPTH_GT_TOPIC, depth_msg(np.full((H, W), 0.01 * (i + 1), np.float32), stamp))
                if i not in unposed:
                    writer.write(ODOM_GT_TOPIC, odometry_msg(pose(i), stamp))
    return path


def targets_and_sources(dataset):
    return [frame_id(dataset[i]["frames"]) for i in range(len(dataset))]


def test_triplets_in_offset_order(tmp_path):
    dataset = BagTripletDataset(write_bag(tmp_path / "bag"), frame_offsets=(-1, 1), height=H, width=W)
    assert targets_and_sources(dataset) == [[t, t - 1, t + 1] for t in range(1, 9)]


def test_any_offsets(tmp_path):
    dataset = BagTripletDataset(write_bag(tmp_path / "bag"), frame_offsets=(3, -2), height=H, width=W)
    assert targets_and_sources(dataset) == [[t, t + 3, t - 2] for t in range(2, 7)]


def test_no_triplet_across_a_time_gap(tmp_path):
    stamps = [T0 + i * PERIOD for i in range(5)] + [T0 + 2_000_000_000 + i * PERIOD for i in range(5)]
    bag = write_bag(tmp_path / "bag", stamps=stamps)
    assert targets_and_sources(BagTripletDataset(bag, height=H, width=W)) == \
        [[t, t - 1, t + 1] for t in (1, 2, 3, 6, 7, 8)]
    everything = BagTripletDataset(bag, height=H, width=W, max_gap=5.0)
    assert len(everything) == 8


def test_no_triplet_across_bags_and_globs(tmp_path):
    write_bag(tmp_path / "a", n=4, storage="mcap")
    write_bag(tmp_path / "b", n=5, storage="sqlite3")
    (tmp_path / "README.md").write_text("not a bag")
    dataset = BagTripletDataset(str(tmp_path / "*"), height=H, width=W)
    assert [b.path.name for b in dataset.bags] == ["a", "b"]
    assert targets_and_sources(dataset) == [[1, 0, 2], [2, 1, 3]] + [[t, t - 1, t + 1] for t in (1, 2, 3)]


@pytest.mark.parametrize("encoding", ["bgr8", "rgba8", "rgb16", "jpeg"])
def test_encodings_decode_to_the_same_rgb(tmp_path, encoding):
    reference = BagTripletDataset(write_bag(tmp_path / "ref"), height=H, width=W)[3]["frames"]
    other = BagTripletDataset(write_bag(tmp_path / "bag", encoding=encoding), height=H, width=W)[3]["frames"]
    assert torch.allclose(other, reference, atol=1 / 255)


def test_mono8_is_three_equal_channels(tmp_path):
    frames = BagTripletDataset(write_bag(tmp_path / "bag", encoding="mono8"), height=H, width=W)[0]["frames"]
    assert torch.equal(frames[:, 0], frames[:, 1]) and torch.equal(frames[:, 1], frames[:, 2])
    assert frames[0, 0, 0, -1].item() == pytest.approx(colour(1)[1] / 255)


def test_resize_and_intrinsics_scaled(tmp_path):
    item = BagTripletDataset(write_bag(tmp_path / "bag"), height=12, width=8)[0]
    assert item["frames"].shape == (3, 3, 12, 8) and item["frames_aug"] is item["frames"]
    expected = np.array([[30 / 32 * 8, 0, 16 / 32 * 8, 0], [0, 24 / 24 * 12, 12 / 24 * 12, 0], [0, 0, 1, 0],
                         [0, 0, 0, 1]])
    assert np.allclose(item["K"].numpy(), expected) and np.allclose(item["inv_K"].numpy(), np.linalg.inv(expected))


def test_intrinsics_from_the_nearest_camera_info(tmp_path):
    bag = tmp_path / "bag"
    with BagWriter(bag) as writer:
        for i in range(6):
            writer.write(IMAGE_TOPIC, raw_image_msg(i, T0 + i * PERIOD, "rgb8"))
        for i, fx in ((0, 30.0), (4, 60.0)):
            writer.write(CAMERA_INFO_TOPIC, camera_info_msg(np.diag([fx, 24.0, 1.0]), W, H, T0 + i * PERIOD))
    dataset = BagTripletDataset(bag, height=H, width=W)
    assert [dataset[i]["K"][0, 0].item() for i in range(len(dataset))] == [30.0, 30.0, 60.0, 60.0]


def test_given_K_when_the_bag_has_no_camera_info(tmp_path):
    bag = write_bag(tmp_path / "bag", camera_info=False)
    with pytest.raises(MissingTopicError, match=r"no camera info topic '/endoscope/camera_info'.*/endoscope/image_raw"):
        BagTripletDataset(bag, height=H, width=W)
    item = BagTripletDataset(bag, height=H, width=W, K=[[0.5, 0, 0.5], [0, 0.6, 0.5], [0, 0, 1]])[0]
    assert item["K"][0, 0].item() == 16.0 and item["K"][1, 1].item() == pytest.approx(14.4)


def test_ground_truth_depth_and_pose(tmp_path):
    dataset = BagTripletDataset(write_bag(tmp_path / "bag"), height=12, width=16, depth_topic=DEPTH_GT_TOPIC,
                                pose_topic=ODOM_GT_TOPIC)
    item = dataset[2]  # target frame 3
    assert item["depth_gt"].shape == (1, 12, 16) and torch.allclose(item["depth_gt"], torch.tensor(0.04))
    assert torch.allclose(item["pose_gt"], torch.as_tensor(pose(3), dtype=torch.float32))


def test_camera_motion_between_the_frames_of_an_item(tmp_path):
    """T_t→s = inv(P_s)·P_t per source; with `require_poses` targets whose frames lack a pose are no items."""
    bag = write_bag(tmp_path / "bag", unposed=(5,))
    item = BagTripletDataset(bag, height=H, width=W, pose_topic=ODOM_GT_TOPIC)[2]  # target 3, sources 2 and 4
    expected = [np.linalg.inv(pose(s)) @ pose(3) for s in (2, 4)]
    torch.testing.assert_close(item["T_target_to_sources"], torch.as_tensor(np.stack(expected), dtype=torch.float32))
    assert item["T_target_to_sources"][0, 0, 3].item() == pytest.approx(0.001)  # the earlier camera is behind
    posed = BagTripletDataset(bag, height=H, width=W, pose_topic=ODOM_GT_TOPIC, require_poses=True)
    assert [ids[0] for ids in targets_and_sources(posed)] == [1, 2, 3, 7, 8]
    assert all(torch.isfinite(posed[i]["T_target_to_sources"]).all() for i in range(len(posed)))
    with pytest.raises(ValueError, match="needs a pose_topic"):
        BagTripletDataset(bag, height=H, width=W, require_poses=True)
    with pytest.raises(ValueError, match=f"a {ODOM_GT_TOPIC} pose on each"):
        BagTripletDataset(write_bag(tmp_path / "few", n=4, unposed=(1, 2)), height=H, width=W,
                          pose_topic=ODOM_GT_TOPIC, require_poses=True)


def test_pose_stamped_ground_truth(tmp_path):
    types = TYPESTORE.types
    bag_with_poses = tmp_path / "bag2"
    with BagWriter(bag_with_poses) as writer:
        for i in range(4):
            stamp = T0 + i * PERIOD
            writer.write(IMAGE_TOPIC, raw_image_msg(i, stamp, "rgb8"))
            writer.write(CAMERA_INFO_TOPIC, camera_info_msg(K_PIXELS, W, H, stamp))
            odom = odometry_msg(pose(i), stamp)
            writer.write("/pose", types["geometry_msgs/msg/PoseStamped"](header=odom.header, pose=odom.pose.pose))
    item = BagTripletDataset(bag_with_poses, height=H, width=W, pose_topic="/pose")[1]
    assert torch.allclose(item["pose_gt"], torch.as_tensor(pose(2), dtype=torch.float32))
    with pytest.raises(BagError, match="poses must be one of"):
        BagTripletDataset(bag_with_poses, height=H, width=W, pose_topic=CAMERA_INFO_TOPIC)


def test_augmentation_flips_everything_and_jitters_only_frames_aug(tmp_path):
    bag = write_bag(tmp_path / "bag")
    options = dict(height=H, width=W, depth_topic=DEPTH_GT_TOPIC, pose_topic=ODOM_GT_TOPIC)
    plain = BagTripletDataset(bag, **options)[0]
    torch.manual_seed(0)
    flipped = BagTripletDataset(bag, augment=True, flip_probability=1.0, **options)[0]
    assert torch.equal(flipped["frames"], plain["frames"].flip(-1))
    assert not torch.allclose(flipped["frames_aug"], flipped["frames"], atol=1e-3)
    assert flipped["K"][0, 2].item() == pytest.approx(W - 1 - plain["K"][0, 2].item())
    assert torch.equal(flipped["depth_gt"], plain["depth_gt"].flip(-1))
    assert flipped["pose_gt"][0, 3].item() == pytest.approx(-plain["pose_gt"][0, 3].item())
    S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    flipped_poses = [S @ torch.as_tensor(pose(i), dtype=torch.float32) @ S for i in (0, 1, 2)]
    torch.testing.assert_close(flipped["T_target_to_sources"],  # the motion between the mirrored poses
                               torch.stack([torch.linalg.inv(flipped_poses[s]) @ flipped_poses[1] for s in (0, 2)]))
    unflipped = BagTripletDataset(bag, augment=True, flip_probability=0.0, jitter=dict(hue=0.0), **options)[0]
    assert torch.equal(unflipped["frames"], plain["frames"])


def test_drawn_field_of_view_blacks_out_the_inputs_and_keeps_the_losses_inside(tmp_path):
    bag = write_bag(tmp_path / "bag")
    plain = BagTripletDataset(bag, height=H, width=W)[0]
    torch.manual_seed(0)
    dataset = BagTripletDataset(bag, height=H, width=W, augment=True, flip_probability=0.0, fov_augment=1.0)
    masks = []
    for i in range(6):
        item = dataset[i % len(dataset)]
        inside = item["fov_mask"][0] > 0.5
        assert 0.2 < inside.float().mean() < 1.0
        assert (item["frames_aug"][:, :, ~inside] == 0).all()  # the networks see a black frame
        assert (item["frames_aug"][:, :, inside] > 0).any() and (item["frames"][:, :, ~inside] > 0).any()
        masks.append(inside)
    assert not all(torch.equal(masks[0], m) for m in masks[1:])  # one drawn view per item
    assert torch.equal(dataset[0]["frames"], plain["frames"])  # the losses' images unchanged
    assert "fov_mask" not in BagTripletDataset(bag, height=H, width=W, fov_augment=1.0)[0]  # no augmentation
    with pytest.raises(ValueError, match="fov_augment"):
        BagTripletDataset(bag, height=H, width=W, fov_augment=1.5)


def test_points_outside_a_drawn_field_of_view_are_left_out():
    mask = np.zeros((5, 9), bool)
    mask[1:4, 2:7] = True
    points = torch.tensor([[[0.5, 0.5, 2.0], [0.0, 0.0, 3.0], [float("nan")] * 3, [6 / 8, 3 / 4, 4.0]]])
    kept = points_inside(points, mask)
    assert torch.equal(kept[0, 0], points[0, 0]) and torch.equal(kept[0, 3], points[0, 3])
    assert kept[0, 1:3].isnan().all()


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_dataloader_with_workers_matches_serial(tmp_path, storage):
    dataset = BagTripletDataset(write_bag(tmp_path / "bag", n=12, storage=storage), height=H, width=W)
    serial = torch.stack([dataset[i]["frames"] for i in range(len(dataset))])
    dataset[0]  # the parent holds an open reader: workers must not reuse it
    loader = DataLoader(dataset, batch_size=3, num_workers=2, multiprocessing_context="fork",
                        collate_fn=collate_triplets)
    batches = list(loader)
    assert torch.equal(torch.cat([batch["frames"] for batch in batches]), serial)
    assert all(batch["frames_aug"] is batch["frames"] for batch in batches)  # stacked once without augmentation


def test_collate_triplets_keeps_augmented_frames_apart(tmp_path):
    dataset = BagTripletDataset(write_bag(tmp_path / "bag"), height=H, width=W, augment=True)
    batch = collate_triplets([dataset[0], dataset[1]])
    assert batch["frames"].shape == batch["frames_aug"].shape == (2, 3, 3, H, W)
    assert not torch.equal(batch["frames"], batch["frames_aug"])


def test_undecodable_frames_are_skipped_and_counted(tmp_path):
    dataset = BagTripletDataset(write_bag(tmp_path / "bag", bad=(4,)), height=H, width=W)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ids = targets_and_sources(dataset)
    assert dataset.skipped == 1  # one bad message; targets 3, 4 and 5 need it
    assert not any(4 in triplet for triplet in ids) and len(ids) == 8
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "skipped 1 undecodable message(s)" in messages[0]
    assert str(tmp_path) in messages[0] and f"stamp {T0 + 4 * PERIOD}" in messages[0]


def test_missing_image_topic_lists_the_topics(tmp_path):
    with pytest.raises(MissingTopicError, match=r"no topic '/camera/image'.*/endoscope/camera_info"):
        BagTripletDataset(write_bag(tmp_path / "bag"), image_topic="/camera/image")


def test_missing_depth_topic_lists_the_topics(tmp_path):
    with pytest.raises(MissingTopicError, match=r"no topic '/depth'.*/ground_truth/odom"):
        BagTripletDataset(write_bag(tmp_path / "bag"), depth_topic="/depth")


def test_truncated_bag_names_the_file(tmp_path):
    bag = write_bag(tmp_path / "bag", storage="sqlite3")
    db = bag / "bag.db3"
    db.write_bytes(db.read_bytes()[:3000])
    with pytest.raises(BagError, match=str(bag)):
        BagTripletDataset(bag)


def test_no_bag_matches(tmp_path):
    with pytest.raises(FileNotFoundError, match="no bag .* matches"):
        BagTripletDataset(str(tmp_path / "nothing*"))


def test_sample_bag_loads_with_ground_truth():
    dataset = BagTripletDataset(SAMPLE_BAG, height=128, width=160, depth_topic=DEPTH_GT_TOPIC,
                                pose_topic=ODOM_GT_TOPIC)
    assert len(dataset) == 98
    item = dataset[0]
    depth = item["depth_gt"][torch.isfinite(item["depth_gt"])]
    assert depth.numel() > 0.5 * 128 * 160 and 0.001 < depth.min() and depth.max() <= 0.15
    assert torch.allclose(item["pose_gt"][:3, 3], torch.zeros(3), atol=5e-3)
    assert item["K"][0, 0].item() == pytest.approx(0.82 * 160)
