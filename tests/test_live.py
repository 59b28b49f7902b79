"""The stream arithmetic the node delegates to (`monopcc.inference.live`) and the message helpers
(`monopcc.messages`) on both message families: rosbags' classes and rclpy's."""
import numpy as np
import pytest
from geometry_msgs.msg import Point, Pose, Quaternion
from nav_msgs.msg import Odometry
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo

from monopcc.data.bag import camera_info_msg, odometry_msg
from monopcc.inference.live import (OdometryChain, frame_intrinsics, mask_depth_range, points_from_depth,
                                    camera_rays, stamp_age, too_soon)
from monopcc.messages import (K_normalised_from_camera_info, K_pixels, intrinsics_from_camera_info, pose_fields,
                              pose_from_odometry, stamp_fields, stamp_to_ns)

MODEL_K = np.array([[0.8, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])


def _pose(rotvec, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = translation
    return T


def test_odometry_chain_composes_inverse_motions_and_gives_the_twist_in_the_camera_frame():
    chain = OdometryChain()
    first = chain.advance(None, 1_000_000_000)
    np.testing.assert_array_equal(first.odom_T_cam, np.eye(4))
    assert not first.linear.any() and not first.angular.any()
    # the camera moves 2 mm forward (+z) and turns 0.01 rad about y in each 0.1 s step
    odom_T_cam = [np.eye(4)]
    for i in range(1, 4):
        prev_T_curr = _pose([0, 0.01, 0], [0, 0, 0.002])
        step = chain.advance(np.linalg.inv(prev_T_curr), 1_000_000_000 + i * 100_000_000, pose_scale=1.0)
        odom_T_cam.append(odom_T_cam[-1] @ prev_T_curr)
        np.testing.assert_allclose(step.odom_T_cam, odom_T_cam[-1], atol=1e-12)
    np.testing.assert_allclose(step.angular, [0, 0.1, 0], atol=1e-9)  # rad/s
    # velocity of the camera in its own (current) frame: -t of T_prev_to_curr per second
    np.testing.assert_allclose(step.linear, -np.linalg.inv(prev_T_curr)[:3, 3] / 0.1, atol=1e-9)
    assert np.linalg.norm(step.linear) == pytest.approx(0.02, rel=1e-6)


def test_odometry_chain_scales_translations_and_restarts_on_stamps_that_do_not_advance():
    chain = OdometryChain()
    chain.advance(None, 10)
    step = chain.advance(np.linalg.inv(_pose([0, 0, 0], [0.1, 0, 0])), 20, pose_scale=0.5)
    np.testing.assert_allclose(step.odom_T_cam[:3, 3], [0.05, 0, 0])
    assert not chain.restarts_at(30) and chain.restarts_at(20) and chain.restarts_at(5)
    chain.reset()
    assert not chain.restarts_at(5)
    np.testing.assert_array_equal(chain.advance(None, 5).odom_T_cam, np.eye(4))


def test_frame_intrinsics_prefers_a_matching_camera_info_then_the_parameter_then_the_model():
    info_K = np.array([[0.6, 0, 0.4], [0, 0.7, 0.6], [0, 0, 1]])
    np.testing.assert_array_equal(frame_intrinsics(48, 64, MODEL_K, [0.0], (info_K, 64, 48)), info_K)
    with pytest.raises(ValueError, match="camera_info is 64×48 but the image is 80×48"):
        frame_intrinsics(48, 80, MODEL_K, [0.0], (info_K, 64, 48))
    np.testing.assert_allclose(frame_intrinsics(48, 64, MODEL_K, [0.9, 1.1, 0.45, 0.55]),
                               [[0.9, 0, 0.45], [0, 1.1, 0.55], [0, 0, 1]])
    np.testing.assert_array_equal(frame_intrinsics(48, 64, MODEL_K, [0.0]), MODEL_K)


def test_depth_range_masking_rate_limit_and_points():
    depth = np.array([[0.005, 0.02], [0.05, 0.3]], np.float32)
    masked = mask_depth_range(depth.copy(), 0.01, 0.1)
    np.testing.assert_array_equal(np.isnan(masked), [[True, False], [False, True]])
    np.testing.assert_array_equal(mask_depth_range(depth.copy(), 0.0, 0.0), depth)
    assert stamp_age(3_250_000_000, 3_000_000_000) == 0.25 and stamp_age(0, 500_000_000) == -0.5
    assert too_soon(1.05, 1.0, 10.0) and not too_soon(1.11, 1.0, 10.0) and not too_soon(1.0, 1.0, 0.0)
    points = points_from_depth(depth, camera_rays(MODEL_K, 2, 2))
    K = K_pixels(MODEL_K, 2, 2)
    u, v = 1, 0  # pixel (row 0, column 1)
    np.testing.assert_allclose(points[v, u], [(u - K[0, 2]) / K[0, 0] * 0.02, (v - K[1, 2]) / K[1, 1] * 0.02, 0.02],
                               rtol=1e-6)


def _rclpy_camera_info(K, width, height):
    msg = CameraInfo(width=width, height=height)
    msg.k = np.asarray(K, dtype=float).ravel().tolist()
    return msg


@pytest.mark.parametrize("family", ["rosbags", "rclpy"])
def test_message_helpers_read_both_message_families(family):
    T = _pose([0.1, -0.2, 0.3], [0.01, 0.02, -0.5])
    K = K_pixels(MODEL_K, 48, 64)
    if family == "rosbags":
        odometry = odometry_msg(T, 1_500_000_007)
        info = camera_info_msg(K, 64, 48, 1_500_000_007)
    else:
        (x, y, z), (qx, qy, qz, qw) = pose_fields(T)
        odometry = Odometry()
        odometry.header.stamp.sec, odometry.header.stamp.nanosec = stamp_fields(1_500_000_007)
        odometry.pose.pose = Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))
        info = _rclpy_camera_info(K, 64, 48)
    assert stamp_to_ns(odometry.header.stamp) == 1_500_000_007
    np.testing.assert_allclose(pose_from_odometry(odometry), T, atol=1e-12)
    got_K, width, height = intrinsics_from_camera_info(info)
    np.testing.assert_allclose(got_K, K)
    assert (width, height) == (64, 48)
    np.testing.assert_allclose(K_normalised_from_camera_info(info), MODEL_K)
