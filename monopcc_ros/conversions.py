"""rclpy messages ↔ NumPy arrays: pure functions, no node, no graph. The arithmetic lives in
`monopcc.messages` (stamps, poses, intrinsics) and `monopcc.inference.live` (rays, points); this module
only fills and reads rclpy messages.

Every array that goes into a message goes in as `bytes` (assigning NumPy arrays to `data` fields is slow
and copies element by element). Output messages carry the header they are given unchanged: same stamp,
same frame_id as the image they were computed from.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion, Transform, TransformStamped, Twist, Vector3
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header

from monopcc.data.images import decode_compressed, decode_image, encode_depth_32fc1
from monopcc.inference.live import points_from_depth
from monopcc.messages import K_pixels, pose_fields, projection_matrix


def rgb_from_image(msg: Image) -> np.ndarray:
    """sensor_msgs/Image → `(H, W, 3)` uint8 RGB; `ImageDecodeError` names the problem."""
    return decode_image(msg.encoding, msg.height, msg.width, msg.step, msg.data, msg.is_bigendian)


def rgb_from_compressed(msg: CompressedImage) -> np.ndarray:
    """sensor_msgs/CompressedImage → `(H, W, 3)` uint8 RGB; `ImageDecodeError` names the problem."""
    return decode_compressed(msg.format, msg.data)


def depth_image(depth: np.ndarray, header: Header) -> Image:
    """`(H, W)` float metres, NaN invalid → sensor_msgs/Image 32FC1 (REP 118)."""
    encoding, step, data = encode_depth_32fc1(depth)
    return Image(header=header, height=depth.shape[0], width=depth.shape[1], encoding=encoding,
                 is_bigendian=0, step=step, data=data)


def bgr8_image(bgr: np.ndarray, header: Header) -> Image:
    """`(H, W, 3)` uint8 BGR (an OpenCV colour preview) → sensor_msgs/Image bgr8."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"bgr8_image needs an (H, W, 3) uint8 array, got {bgr.shape} {bgr.dtype}")
    return Image(header=header, height=bgr.shape[0], width=bgr.shape[1], encoding="bgr8", is_bigendian=0,
                 step=bgr.shape[1] * 3, data=np.ascontiguousarray(bgr).tobytes())


def camera_info(K_normalised: np.ndarray, height: int, width: int, header: Header,
                like: CameraInfo | None = None) -> CameraInfo:
    """CameraInfo at (height, width) from a normalised K.

    With `like` (the input camera's CameraInfo) its distortion model, coefficients (which live in normalised
    image coordinates and so do not change with resolution) and rectification are kept; otherwise the
    image is described as undistorted (plumb_bob, zero coefficients).
    """
    K = K_pixels(K_normalised, height, width)
    P = projection_matrix(K)
    msg = CameraInfo(header=header, height=int(height), width=int(width))
    msg.k = K.reshape(-1).tolist()
    msg.p = P.reshape(-1).tolist()
    if like is not None:
        msg.distortion_model = like.distortion_model
        msg.d = list(like.d)
        msg.r = list(like.r)
    else:
        msg.distortion_model = "plumb_bob"
        msg.d = [0.0] * 5
        msg.r = np.eye(3).reshape(-1).tolist()
    return msg


_XYZ_FIELDS = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, n in enumerate("xyz")]
_RGB_FIELD = PointField(name="rgb", offset=12, datatype=PointField.FLOAT32, count=1)


def point_cloud(depth: np.ndarray, rays: np.ndarray, header: Header, rgb: np.ndarray | None = None) -> PointCloud2:
    """Organised PointCloud2 (H×W, NaN where depth is invalid) of x, y, z metres (+ packed rgb).

    depth (H, W) metres; rays (H, W, 2) from `camera_rays`; rgb (H, W, 3) uint8 RGB at the same size.
    """
    height, width = depth.shape
    channels = 4 if rgb is not None else 3
    cloud = points_from_depth(depth, rays, channels)
    fields = list(_XYZ_FIELDS)
    if rgb is not None:
        if rgb.shape != (height, width, 3):
            raise ValueError(f"rgb {rgb.shape} does not match depth {depth.shape}")
        packed = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
        cloud[..., 3] = packed.view(np.float32)
        fields.append(_RGB_FIELD)
    return PointCloud2(header=header, height=height, width=width, fields=fields, is_bigendian=False,
                       point_step=4 * channels, row_step=4 * channels * width, is_dense=False,
                       data=cloud.tobytes())


def odometry(odom_T_cam: np.ndarray, header: Header, odom_frame: str, child_frame: str,
             twist_linear: np.ndarray | None = None, twist_angular: np.ndarray | None = None) -> Odometry:
    """nav_msgs/Odometry: pose of the camera in `odom_frame`, twist in `child_frame`.

    Both covariances are left all zero, which ROS messages read as "covariance unknown" (the convention
    sensor_msgs/Imu spells out): a monocular network gives no calibrated uncertainty.
    """
    (x, y, z), (qx, qy, qz, qw) = pose_fields(odom_T_cam)
    msg = Odometry(header=Header(stamp=header.stamp, frame_id=odom_frame), child_frame_id=child_frame)
    msg.pose.pose = Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))
    linear = np.zeros(3) if twist_linear is None else np.asarray(twist_linear, dtype=np.float64)
    angular = np.zeros(3) if twist_angular is None else np.asarray(twist_angular, dtype=np.float64)
    msg.twist.twist = Twist(linear=Vector3(x=float(linear[0]), y=float(linear[1]), z=float(linear[2])),
                            angular=Vector3(x=float(angular[0]), y=float(angular[1]), z=float(angular[2])))
    return msg


def transform(odom_T_cam: np.ndarray, header: Header, odom_frame: str, child_frame: str) -> TransformStamped:
    """geometry_msgs/TransformStamped `odom_frame` → `child_frame` of the pose (4, 4), at the header's stamp:
    the /tf twin of `odometry`'s pose."""
    (x, y, z), (qx, qy, qz, qw) = pose_fields(odom_T_cam)
    return TransformStamped(header=Header(stamp=header.stamp, frame_id=odom_frame), child_frame_id=child_frame,
                            transform=Transform(translation=Vector3(x=x, y=y, z=z),
                                                rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))


def camera_info_topic(image_topic: str) -> str:
    """The CameraInfo topic an image_transport camera subscriber pairs with `image_topic`: `camera_info`
    in the image topic's namespace (`/a/depth/image_rect` → `/a/depth/camera_info`)."""
    parent = image_topic.rsplit("/", 1)[0] if "/" in image_topic else ""
    return f"{parent}/camera_info" if parent or image_topic.startswith("/") else "camera_info"
