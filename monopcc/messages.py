"""Stamps, poses and intrinsics read from and written into ROS messages, duck-typed: the same functions
serve rosbags' message classes (`monopcc.data.bag`) and rclpy's (`monopcc_ros.conversions`), since both
have the same field names. No ROS or rosbags import.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

NS_PER_S = 1_000_000_000


# ----------------------------------------------------------------------------------------------- stamps
def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time → integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def stamp_fields(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds → builtin_interfaces/Time's (sec, nanosec)."""
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    return sec, nanosec


# ------------------------------------------------------------------------------------------------ poses
def pose_matrix(pose) -> np.ndarray:
    """geometry_msgs/Pose → (4, 4) float64 matrix."""
    p, q = pose.position, pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = (p.x, p.y, p.z)
    return T


def pose_from_odometry(msg) -> np.ndarray:
    """nav_msgs/Odometry → (4, 4) pose of `child_frame_id` in `header.frame_id`."""
    return pose_matrix(msg.pose.pose)


def pose_fields(T: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """(4, 4) pose → geometry_msgs/Pose's position (x, y, z) and orientation quaternion (x, y, z, w)."""
    T = np.asarray(T, dtype=np.float64)
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return (float(T[0, 3]), float(T[1, 3]), float(T[2, 3])), (float(x), float(y), float(z), float(w))


# ------------------------------------------------------------------------------------------- intrinsics
def intrinsics_from_camera_info(msg) -> tuple[np.ndarray, int, int]:
    """sensor_msgs/CameraInfo → (pixel K (3, 3), width, height)."""
    return np.asarray(msg.k, dtype=np.float64).reshape(3, 3), int(msg.width), int(msg.height)


def K_normalised_from_camera_info(msg) -> np.ndarray:
    """sensor_msgs/CameraInfo → (3, 3) K normalised by the image size (fx/W, fy/H, cx/W, cy/H).

    ValueError names what is wrong: a zero size, or a K that is not finite with positive focal lengths.
    """
    K, width, height = intrinsics_from_camera_info(msg)
    if width <= 0 or height <= 0:
        raise ValueError(f"CameraInfo has zero size ({width}×{height})")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"CameraInfo K must be finite with positive fx, fy, got {K.tolist()}")
    K_normalised = K.copy()
    K_normalised[0, :] /= width
    K_normalised[1, :] /= height
    K_normalised[2, :] = (0.0, 0.0, 1.0)
    return K_normalised


def K_pixels(K_normalised: np.ndarray, height: int, width: int) -> np.ndarray:
    """(3, 3) normalised K → (3, 3) pixel K at (height, width)."""
    K = np.array(K_normalised, dtype=np.float64).reshape(3, 3)
    K[0, :] *= width
    K[1, :] *= height
    K[2, :] = (0.0, 0.0, 1.0)
    return K


def projection_matrix(K: np.ndarray) -> np.ndarray:
    """Pixel K (3, 3) → CameraInfo's P = [K | 0] (3, 4) of a monocular, rectified camera."""
    return np.hstack([np.asarray(K, dtype=np.float64).reshape(3, 3), np.zeros((3, 1))])
