"""Bags written and read back with rosbags, in both storages; clear errors for bad bags and topics."""
import cv2
import numpy as np
import pytest

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_DEPTH_GT_TOPIC, COMPRESSED_IMAGE_TOPIC,
                              DEPTH_GT_TOPIC, IMAGE_TOPIC, ODOM_GT_TOPIC, BagError, BagReader,
                              MissingTopicError, RecordingWriter, depth_from_msg, header_stamp_ns,
                              image_from_msg)
from monopcc.messages import intrinsics_from_camera_info, pose_from_odometry

K = np.array([[100.0, 0, 40], [0, 90.0, 30], [0, 0, 1]])
STAMP0 = 1_600_000_000_123_456_789


def pose(i: int) -> np.ndarray:
    angle = 0.1 * i
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    T[:3, 3] = [0.001 * i, -0.002 * i, 0.003 * i]
    return T


def frames(n=5):
    rng = np.random.default_rng(1)
    for i in range(n):
        image = cv2.resize(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), (80, 60), interpolation=cv2.INTER_CUBIC)
        depth = rng.uniform(0.01, 0.1, (60, 80)).astype(np.float32)
        depth[0, i] = np.nan
        yield STAMP0 + i * 33_333_333, image, depth, pose(i)


def write(path, storage, compressed):
    with RecordingWriter(path, storage, compressed_images=compressed, compressed_depth=compressed,
                         compress=compressed) as writer:
        for stamp, image, depth, T in frames():
            writer.write_frame(stamp, image, K, depth, T)
    return path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("compressed", [False, True])
def test_recording_round_trip(tmp_path, storage, compressed):
    bag = write(tmp_path / "bag", storage, compressed)
    image_topic = COMPRESSED_IMAGE_TOPIC if compressed else IMAGE_TOPIC
    depth_topic = COMPRESSED_DEPTH_GT_TOPIC if compressed else DEPTH_GT_TOPIC
    with BagReader(bag) as reader:
        assert set(reader.topics) == {image_topic, CAMERA_INFO_TOPIC, depth_topic, ODOM_GT_TOPIC}
        assert reader.message_count(image_topic) == 5
        read = {topic: [] for topic in reader.topics}
        for topic, timestamp, msg in reader.messages(list(reader.topics)):
            read[topic].append((timestamp, msg))
    for i, (stamp, image, depth, T) in enumerate(frames()):
        timestamp, msg = read[image_topic][i]
        assert timestamp == stamp and msg.header.frame_id == "endoscope_optical_frame"
        decoded = image_from_msg(msg)
        if compressed:
            assert np.abs(decoded.astype(int) - image).mean() < 4  # jpeg: lossy but close
        else:
            assert np.array_equal(decoded, image)
        got_depth = depth_from_msg(read[depth_topic][i][1])
        assert np.isnan(got_depth[0, i]) and np.isnan(got_depth).sum() == 1
        tolerance = 1e-3 if compressed else 0.0
        assert np.nanmax(np.abs(got_depth - depth) / depth) <= tolerance
        info = read[CAMERA_INFO_TOPIC][i][1]
        got_K, width, height = intrinsics_from_camera_info(info)
        assert np.allclose(got_K, K) and (width, height) == (80, 60) and info.distortion_model == "plumb_bob"
        assert np.allclose(np.asarray(info.p).reshape(3, 4)[:, :3], K)
        odom = read[ODOM_GT_TOPIC][i][1]
        assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "endoscope_optical_frame")
        assert np.allclose(pose_from_odometry(odom), T, atol=1e-12)


def test_header_stamp_read_in_place_matches_deserialised(tmp_path):
    bag = write(tmp_path / "bag", "mcap", False)
    with BagReader(bag) as reader:
        stamps = [header_stamp_ns(raw) for _, _, raw in reader.raw_messages([IMAGE_TOPIC, ODOM_GT_TOPIC])]
    expected = sorted([stamp for stamp, *_ in frames()] * 2)
    assert stamps == expected


def test_reader_accepts_the_storage_file_path(tmp_path):
    bag = write(tmp_path / "bag", "sqlite3", False)
    with BagReader(bag / "bag.db3") as reader:
        assert reader.path == bag


def test_missing_topic_lists_the_topics(tmp_path):
    bag = write(tmp_path / "bag", "mcap", False)
    with BagReader(bag) as reader, pytest.raises(MissingTopicError) as error:
        reader.raw_messages(["/endoscope/nope"])
    message = str(error.value)
    assert str(bag) in message and "/endoscope/nope" in message
    assert "/endoscope/image_raw (sensor_msgs/msg/Image)" in message and ODOM_GT_TOPIC in message


@pytest.mark.parametrize("storage,suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_truncated_bag_error_names_the_file(tmp_path, storage, suffix):
    bag = write(tmp_path / "bag", storage, False)
    data_file = bag / f"bag{suffix}"
    data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 2])
    with pytest.raises(BagError, match=str(bag)):
        with BagReader(bag) as reader:
            for _ in reader.raw_messages([IMAGE_TOPIC]):
                pass


def test_not_a_bag_error_names_the_path(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match=str(tmp_path / "empty")):
        BagReader(tmp_path / "empty")


def test_writer_refuses_to_overwrite(tmp_path):
    bag = write(tmp_path / "bag", "mcap", False)
    with pytest.raises(FileExistsError, match=str(bag)):
        RecordingWriter(bag)
