"""monopcc_ros.conversions on real rclpy message classes, without a graph."""
import numpy as np
import pytest
from builtin_interfaces.msg import Time
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from monopcc.data.images import ImageDecodeError, encode_compressed
from monopcc.geometry import SCARED_K_NORMALISED
from monopcc.inference.live import camera_rays
from monopcc.messages import K_normalised_from_camera_info, K_pixels, pose_from_odometry, stamp_to_ns
from monopcc_ros import conversions as cv

HEADER = Header(stamp=Time(sec=12, nanosec=345), frame_id="endoscope_optical")
K_NORM = np.array(SCARED_K_NORMALISED)


def _rgb(h=6, w=8):
    return np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_rgb_from_image_honours_encoding_and_step_padding():
    rgb = _rgb()
    bgr = rgb[:, :, ::-1]
    padded = np.zeros((6, 8 * 3 + 4), np.uint8)
    padded[:, :24] = bgr.reshape(6, 24)
    msg = Image(height=6, width=8, encoding="bgr8", step=28, data=padded.tobytes())
    np.testing.assert_array_equal(cv.rgb_from_image(msg), rgb)


@pytest.mark.parametrize("fields, problem", [
    (dict(height=6, width=8, encoding="weird", step=24), "unsupported"),
    (dict(height=0, width=8, encoding="rgb8", step=24), "zero size"),
    (dict(height=6, width=8, encoding="rgb8", step=24, data=bytes(24 * 5)), "step×height"),
])
def test_rgb_from_image_rejects_bad_messages_with_a_reason(fields, problem):
    fields.setdefault("data", bytes(6 * 24))
    with pytest.raises(ImageDecodeError, match=problem):
        cv.rgb_from_image(Image(**fields))


def test_rgb_from_compressed_round_trip_png():
    rgb = _rgb(16, 20)
    fmt, data = encode_compressed(rgb, "png")
    np.testing.assert_array_equal(cv.rgb_from_compressed(CompressedImage(format=fmt, data=data)), rgb)
    with pytest.raises(ImageDecodeError):
        cv.rgb_from_compressed(CompressedImage(format="jpeg", data=b"not an image"))


def test_depth_image_is_32fc1_metres_with_nan_and_same_header():
    depth = np.array([[1.5, np.nan, 0.25], [2.0, 3.0, 4.0]], np.float32)
    msg = cv.depth_image(depth, HEADER)
    assert (msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian) == ("32FC1", 2, 3, 12, 0)
    assert msg.header.stamp == HEADER.stamp and msg.header.frame_id == HEADER.frame_id
    back = np.frombuffer(bytes(msg.data), "<f4").reshape(2, 3)
    np.testing.assert_array_equal(back, depth)


def test_bgr8_image_layout():
    bgr = _rgb(4, 5)
    msg = cv.bgr8_image(bgr, HEADER)
    assert (msg.encoding, msg.step) == ("bgr8", 15)
    np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), np.uint8).reshape(4, 5, 3), bgr)
    with pytest.raises(ValueError):
        cv.bgr8_image(bgr[..., 0], HEADER)


def test_camera_info_scaling_round_trips_normalised_K_and_keeps_distortion():
    source = cv.camera_info(K_NORM, 480, 640, HEADER)
    source.distortion_model, source.d = "plumb_bob", [0.1, -0.05, 0.0, 0.0, 0.01]
    np.testing.assert_allclose(K_normalised_from_camera_info(source), K_NORM)
    scaled = cv.camera_info(K_normalised_from_camera_info(source), 256, 320, HEADER, like=source)
    K = np.asarray(scaled.k).reshape(3, 3)
    np.testing.assert_allclose(K, [[262.4, 0, 160], [0, 261.12, 128], [0, 0, 1]])
    np.testing.assert_allclose(np.asarray(scaled.p).reshape(3, 4)[:, :3], K)
    assert (scaled.height, scaled.width) == (256, 320)
    assert list(scaled.d) == list(source.d)


def test_K_normalised_from_camera_info_rejects_empty_info():
    with pytest.raises(ValueError, match="zero size"):
        K_normalised_from_camera_info(CameraInfo())
    bad = cv.camera_info(K_NORM, 4, 4, HEADER)
    bad.k = [0.0] * 9
    with pytest.raises(ValueError, match="positive fx"):
        K_normalised_from_camera_info(bad)


def test_point_cloud_backprojects_through_K_and_packs_rgb():
    h, w = 4, 6
    depth = np.full((h, w), 2.0, np.float32)
    depth[0, 0] = np.nan
    rgb = _rgb(h, w)
    msg = cv.point_cloud(depth, camera_rays(K_NORM, h, w), HEADER, rgb=rgb)
    assert (msg.height, msg.width, msg.point_step, msg.is_dense) == (h, w, 16, False)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "rgb"]
    cloud = np.frombuffer(bytes(msg.data), np.float32).reshape(h, w, 4)
    K = K_pixels(K_NORM, h, w)
    v, u = 3, 5
    projected = K @ cloud[v, u, :3]
    np.testing.assert_allclose(projected[:2] / projected[2], [u, v], atol=1e-5)
    assert np.isnan(cloud[0, 0, :3]).all()
    packed = cloud[v, u, 3:].view(np.uint32)[0]
    assert ((packed >> 16) & 255, (packed >> 8) & 255, packed & 255) == tuple(rgb[v, u])
    assert len(cv.point_cloud(depth, camera_rays(K_NORM, h, w), HEADER).fields) == 3


def test_odometry_round_trip_and_unknown_covariance():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [0.01, 0.02, -0.5]
    msg = cv.odometry(T, HEADER, "odom", "endoscope_optical", twist_linear=[1.0, 0, 0])
    assert msg.header.frame_id == "odom" and msg.child_frame_id == "endoscope_optical"
    assert msg.header.stamp == HEADER.stamp
    np.testing.assert_allclose(pose_from_odometry(msg), T, atol=1e-12)
    assert not np.any(msg.pose.covariance) and not np.any(msg.twist.covariance)
    assert msg.twist.twist.linear.x == 1.0


def test_stamp_ns():
    assert stamp_to_ns(HEADER.stamp) == 12_000_000_345
