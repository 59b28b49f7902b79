"""Converters on tiny fabricated folders that mirror each dataset's layout, read back from the bags."""
import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC, DEPTH_GT_TOPIC, IMAGE_TOPIC,
                              ODOM_GT_TOPIC, BagReader, depth_from_msg, image_from_msg)
from monopcc.messages import intrinsics_from_camera_info, pose_from_odometry
from training import convert

W, H = 40, 32


def frame(i: int) -> np.ndarray:
    """RGB frame i: a left/right split so that the colour order and the frame order are both checkable."""
    image = np.zeros((H, W, 3), np.uint8)
    image[:, : W // 2] = (200, 10 * i, 30)
    image[:, W // 2:] = (20, 60, 10 * i)
    return image


def save_rgb(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def read_bag(path):
    with BagReader(path) as reader:
        topics = dict(reader.topics)
        out = {topic: [(t, m) for _, t, m in reader.messages([topic])] for topic in topics}
    return topics, out


def check_frames(messages, n):
    images = [image_from_msg(m) for _, m in messages[IMAGE_TOPIC]]
    assert len(images) == n
    for i, image in enumerate(images):
        assert np.array_equal(image, frame(i))
    stamps = [t for t, _ in messages[CAMERA_INFO_TOPIC]]
    assert np.allclose(np.diff(stamps), 1e9 / 30, atol=1)


def make_scared(root, layout):
    keyframe = root / "dataset_1" / "keyframe_1"
    folder = {"image_02": keyframe / "image_02" / "data", "finalpass": keyframe / "data" / "left_finalpass"}[layout]
    for i in range(3):
        save_rgb(folder / f"{i:010d}.png", frame(i))
        z = np.full((2 * H, W), 50.0 + 10 * i, np.float32)  # mm; left view over right
        z[0, 0] = 0.0  # invalid
        z[H:] = 999.0  # the right view must not be used
        xyz = np.dstack([np.ones_like(z), 2 * np.ones_like(z), z])
        (keyframe / "data" / "scene_points").mkdir(parents=True, exist_ok=True)
        # SCARED stores x, y, z in the file's channel order; OpenCV writes its BGR order reversed
        assert cv2.imwrite(str(keyframe / "data" / "scene_points" / f"scene_points{i:06d}.tiff"), xyz[:, :, ::-1])
    storage = cv2.FileStorage(str(keyframe / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    storage.write("M1", np.array([[33.0, 0, 20], [0, 32.0, 16], [0, 0, 1]]))
    storage.write("D1", np.zeros((1, 5)))
    storage.release()
    return keyframe


@pytest.mark.parametrize("layout", ["image_02", "finalpass"])
def test_scared(tmp_path, layout):
    keyframe = make_scared(tmp_path, layout)
    assert convert.main(["scared", str(keyframe), str(tmp_path / "bag")]) == 0
    topics, messages = read_bag(tmp_path / "bag")
    assert set(topics) == {IMAGE_TOPIC, CAMERA_INFO_TOPIC, DEPTH_GT_TOPIC}
    check_frames(messages, 3)
    K, width, height = intrinsics_from_camera_info(messages[CAMERA_INFO_TOPIC][0][1])
    assert np.allclose(K, [[33, 0, 20], [0, 32, 16], [0, 0, 1]]) and (width, height) == (W, H)
    for i, (_, msg) in enumerate(messages[DEPTH_GT_TOPIC]):
        depth = depth_from_msg(msg)
        assert depth.shape == (H, W) and np.isnan(depth[0, 0])
        assert np.allclose(depth.ravel()[1:], 0.05 + 0.01 * i)  # millimetres → metres


def test_scared_resized_and_compressed(tmp_path):
    keyframe = make_scared(tmp_path, "image_02")
    assert convert.main(["scared", str(keyframe), str(tmp_path / "bag"), "--size", "20", "16", "--compressed",
                         "--storage", "sqlite3"]) == 0
    topics, messages = read_bag(tmp_path / "bag")
    assert COMPRESSED_IMAGE_TOPIC in topics
    K, width, height = intrinsics_from_camera_info(messages[CAMERA_INFO_TOPIC][0][1])
    assert np.allclose(K, [[16.5, 0, 10], [0, 16, 8], [0, 0, 1]]) and (width, height) == (20, 16)
    assert depth_from_msg(messages[DEPTH_GT_TOPIC][0][1]).shape == (16, 20)


def test_scared_without_calibration_is_a_clear_error(tmp_path, capsys):
    keyframe = make_scared(tmp_path, "image_02")
    (keyframe / "endoscope_calibration.yaml").unlink()
    assert convert.main(["scared", str(keyframe), str(tmp_path / "bag")]) == 2
    assert "endoscope_calibration.yaml: no 3×3 left camera matrix M1" in capsys.readouterr().err
    assert not (tmp_path / "bag").exists()


def test_hamlyn(tmp_path):
    sequence = tmp_path / "rectified01"
    (sequence / "depth01").mkdir(parents=True)
    for i in range(4):
        save_rgb(sequence / "image01" / f"{i:010d}.png", frame(i))
        save_rgb(sequence / "image02" / f"{i:010d}.png", frame(0))  # right view: ignored
        depth = np.full((H, W), 40 + i, np.uint16)
        depth[1, 1] = 0
        assert cv2.imwrite(str(sequence / "depth01" / f"{i:010d}.png"), depth)
    (sequence / "intrinsics.txt").write_text("30.5 0 19.5\n0 30.5 15.5\n0 0 1\n")
    assert convert.main(["hamlyn", str(sequence), str(tmp_path / "bag")]) == 0
    topics, messages = read_bag(tmp_path / "bag")
    check_frames(messages, 4)
    depths = [depth_from_msg(m) for _, m in messages[DEPTH_GT_TOPIC]]
    assert [round(float(np.nanmedian(d)), 4) for d in depths] == [0.04, 0.041, 0.042, 0.043]
    assert all(np.isnan(d[1, 1]) for d in depths)
    assert np.allclose(intrinsics_from_camera_info(messages[CAMERA_INFO_TOPIC][0][1])[0][0], [30.5, 0, 19.5])


def test_simcol3d_poses_are_made_right_handed(tmp_path):
    colon = tmp_path / "SyntheticColon_I"
    frames = colon / "Frames_S1"
    positions, quaternions = [], []
    for i in range(3):
        save_rgb(frames / f"FrameBuffer_{i:04d}.png", frame(i))
        assert cv2.imwrite(str(frames / f"Depth_{i:04d}.png"), np.full((H, W), 256 * 255 // 4 * (i + 1), np.uint16))
        positions.append([0.0, 1.0 * i, 2.0 * i])  # cm, left-handed
        quaternions.append(Rotation.from_euler("z", 10 * i, degrees=True).as_quat())  # x y z w
    np.savetxt(colon / "SavedPosition_S1.txt", positions)
    np.savetxt(colon / "SavedRotationQuaternion_S1.txt", quaternions)
    (colon / "cam.txt").write_text("35.0 0 20.0 0 35.0 16.0 0 0 1\n")
    assert convert.main(["simcol3d", str(frames), str(tmp_path / "bag")]) == 0
    topics, messages = read_bag(tmp_path / "bag")
    assert set(topics) == {IMAGE_TOPIC, CAMERA_INFO_TOPIC, DEPTH_GT_TOPIC, ODOM_GT_TOPIC}
    check_frames(messages, 3)
    depths = [float(np.median(depth_from_msg(m))) for _, m in messages[DEPTH_GT_TOPIC]]
    assert np.allclose(depths, [0.05, 0.10, 0.15], atol=1e-4)  # quarter steps of 20 cm
    poses = [pose_from_odometry(m) for _, m in messages[ODOM_GT_TOPIC]]
    assert np.allclose(poses[0], np.eye(4))
    mirror = np.diag([1.0, -1.0, 1.0])
    R0 = mirror @ Rotation.from_quat(quaternions[0]).as_matrix() @ mirror
    R2 = mirror @ Rotation.from_quat(quaternions[2]).as_matrix() @ mirror
    expected_t = R0.T @ (mirror @ np.array([0.0, 0.02, 0.04]))
    assert np.allclose(poses[2][:3, 3], expected_t) and np.allclose(poses[2][:3, :3], R0.T @ R2)
    assert np.allclose(np.linalg.det(poses[2][:3, :3]), 1.0)


def test_folder_of_images(tmp_path):
    for i in range(3):
        save_rgb(tmp_path / "frames" / f"frame{i + 1}.png", frame(i))  # natural order: frame2 before frame10
    save_rgb(tmp_path / "frames" / "frame10.png", frame(3))
    assert convert.main(["folder", str(tmp_path / "frames"), str(tmp_path / "bag"),
                         "--intrinsics", "0.8", "1.0", "0.5", "0.5"]) == 0
    topics, messages = read_bag(tmp_path / "bag")
    assert set(topics) == {IMAGE_TOPIC, CAMERA_INFO_TOPIC}
    check_frames(messages, 4)
    assert np.allclose(intrinsics_from_camera_info(messages[CAMERA_INFO_TOPIC][0][1])[0],
                       [[32, 0, 20], [0, 32, 16], [0, 0, 1]])


def test_video_file(tmp_path):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H))
    assert writer.isOpened()
    for i in range(5):
        writer.write(cv2.cvtColor(frame(i), cv2.COLOR_RGB2BGR))
    writer.release()
    assert convert.main(["folder", str(video), str(tmp_path / "bag"), "--intrinsics", "0.8", "1.0", "0.5", "0.5",
                         "--fps", "25"]) == 0
    topics, messages = read_bag(tmp_path / "bag")
    images = [image_from_msg(m) for _, m in messages[IMAGE_TOPIC]]
    assert len(images) == 5
    assert all(np.abs(image.astype(int) - frame(i)).mean() < 12 for i, image in enumerate(images))
    assert np.allclose(np.diff([t for t, _ in messages[IMAGE_TOPIC]]), 4e7)


def test_folder_without_images_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert convert.main(["folder", str(tmp_path / "empty"), str(tmp_path / "bag"),
                         "--intrinsics", "0.8", "1.0", "0.5", "0.5"]) == 2
    assert "no images" in capsys.readouterr().err


def test_unreadable_frame_names_the_file(tmp_path, capsys):
    for i in range(3):
        save_rgb(tmp_path / "frames" / f"{i}.png", frame(i))
    (tmp_path / "frames" / "1.png").write_bytes(b"not a png")
    assert convert.main(["folder", str(tmp_path / "frames"), str(tmp_path / "bag"),
                         "--intrinsics", "0.8", "1.0", "0.5", "0.5"]) == 2
    assert f"{tmp_path / 'frames' / '1.png'}: not a readable image" in capsys.readouterr().err


def test_existing_output_is_refused(tmp_path, capsys):
    save_rgb(tmp_path / "frames" / "0.png", frame(0))
    (tmp_path / "bag").mkdir()
    assert convert.main(["folder", str(tmp_path / "frames"), str(tmp_path / "bag"),
                         "--intrinsics", "0.8", "1.0", "0.5", "0.5"]) == 2
    assert "already exists" in capsys.readouterr().err
