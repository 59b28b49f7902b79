"""rosbag2 recordings (sqlite3 and mcap) read and written with `rosbags`, without a ROS install.

The endoscope recording layout shared by the synthetic renderer, the converters and the training dataset:

| topic | type | holds |
|---|---|---|
| `/endoscope/image_raw` | sensor_msgs/Image rgb8 | the frame (`endoscope_optical_frame`) |
| `/endoscope/image_raw/compressed` | sensor_msgs/CompressedImage | the frame as jpeg/png, instead of the above |
| `/endoscope/camera_info` | sensor_msgs/CameraInfo | K, P, plumb_bob, same stamp as the frame |
| `/ground_truth/depth` | sensor_msgs/Image 32FC1 | z-depth in metres, NaN invalid (optional) |
| `/ground_truth/depth/compressedDepth` | sensor_msgs/CompressedImage | inverse-depth png, instead of the above |
| `/ground_truth/odom` | nav_msgs/Odometry | pose `odom` → `endoscope_optical_frame` (optional) |

Depth and poses are in metres unless the bag's metadata says otherwise under `DEPTH_SCALE_KEY` (custom_data):
structure from motion writes its own scale there (`monopcc.data.sfm`), and such depth is scored median-scaled only.
"""
from __future__ import annotations

import hashlib
import struct
from pathlib import Path
from typing import Iterator

import numpy as np
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from monopcc.messages import pose_fields, projection_matrix, stamp_fields, stamp_to_ns

from .images import (decode_compressed, decode_compressed_depth, decode_depth, decode_image, encode_compressed,
                     encode_compressed_depth, encode_depth_32fc1, encode_rgb8)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}

IMAGE_TOPIC = "/endoscope/image_raw"
COMPRESSED_IMAGE_TOPIC = IMAGE_TOPIC + "/compressed"
CAMERA_INFO_TOPIC = "/endoscope/camera_info"
DEPTH_GT_TOPIC = "/ground_truth/depth"
COMPRESSED_DEPTH_GT_TOPIC = DEPTH_GT_TOPIC + "/compressedDepth"
ODOM_GT_TOPIC = "/ground_truth/odom"
CAMERA_FRAME = "endoscope_optical_frame"
DEPTH_SCALE_KEY = "monopcc.depth_scale"  # custom_data: the scale of depth and poses where it is not metres
ODOM_FRAME = "odom"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"

_T = TYPESTORE.types


class BagError(RuntimeError):
    """A bag that cannot be opened or read; the message names the file."""


class MissingTopicError(BagError):
    """A topic the bag does not have; the message lists the topics it does have."""


def bag_directory(path: str | Path) -> Path:
    """The rosbag2 directory for `path`, which may also name its metadata.yaml, .mcap or .db3 file."""
    path = Path(path)
    if path.is_file() and path.suffix in (".yaml", ".mcap", ".db3"):
        return path.parent
    return path



def bag_digest(path: str | Path) -> str:
    """SHA-256 of a bag's content: every file of its directory (metadata and storage), in name order."""
    digest = hashlib.sha256()
    for file in sorted(p for p in bag_directory(path).rglob("*") if p.is_file()):
        digest.update(file.name.encode() + b"\0")
        with open(file, "rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()

# ----------------------------------------------------------------------------------------------- stamps
def header(stamp_ns: int, frame_id: str):
    """A std_msgs/Header at `stamp_ns` nanoseconds."""
    sec, nanosec = stamp_fields(stamp_ns)
    return _T["std_msgs/msg/Header"](stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                     frame_id=frame_id)


def header_stamp_ns(rawdata) -> int:
    """The header stamp of a serialised message whose first field is a std_msgs/Header, read in place.

    CDR puts `header.stamp.sec` (int32) and `.nanosec` (uint32) right after the 4-byte encapsulation
    header, so indexing a bag never needs to deserialise its images.
    """
    raw = bytes(rawdata[:12])
    if len(raw) < 12:
        raise ValueError(f"serialised message of {len(raw)} bytes is too short to hold a header")
    sec, nanosec = struct.unpack("<iI" if raw[1] == 1 else ">iI", raw[4:12])
    return sec * 1_000_000_000 + nanosec


# --------------------------------------------------------------------------------------------- builders
def image_msg(image: np.ndarray, stamp_ns: int, frame_id: str = CAMERA_FRAME):
    """`(H, W, 3)` uint8 RGB → sensor_msgs/Image rgb8."""
    encoding, step, data = encode_rgb8(image)
    return _T[IMAGE_TYPE](header=header(stamp_ns, frame_id), height=image.shape[0], width=image.shape[1],
                          encoding=encoding, is_bigendian=0, step=step, data=np.frombuffer(data, np.uint8))


def compressed_image_msg(image: np.ndarray, stamp_ns: int, frame_id: str = CAMERA_FRAME,
                         format: str = "jpeg", quality: int = 90):
    """`(H, W, 3)` uint8 RGB → sensor_msgs/CompressedImage (jpeg or png)."""
    format_string, data = encode_compressed(image, format, quality)
    return _T[COMPRESSED_IMAGE_TYPE](header=header(stamp_ns, frame_id), format=format_string,
                                     data=np.frombuffer(data, np.uint8))


def depth_msg(depth: np.ndarray, stamp_ns: int, frame_id: str = CAMERA_FRAME):
    """`(H, W)` metres, NaN invalid → sensor_msgs/Image 32FC1."""
    encoding, step, data = encode_depth_32fc1(depth)
    return _T[IMAGE_TYPE](header=header(stamp_ns, frame_id), height=depth.shape[0], width=depth.shape[1],
                          encoding=encoding, is_bigendian=0, step=step, data=np.frombuffer(data, np.uint8))


def compressed_depth_msg(depth: np.ndarray, stamp_ns: int, frame_id: str = CAMERA_FRAME, depth_max: float = 0.2):
    """`(H, W)` metres, NaN invalid → sensor_msgs/CompressedImage "32FC1; compressedDepth png"."""
    format_string, data = encode_compressed_depth(depth, depth_max)
    return _T[COMPRESSED_IMAGE_TYPE](header=header(stamp_ns, frame_id), format=format_string,
                                     data=np.frombuffer(data, np.uint8))


def camera_info_msg(K: np.ndarray, width: int, height: int, stamp_ns: int, frame_id: str = CAMERA_FRAME,
                    distortion: np.ndarray | None = None):
    """Pixel intrinsics `K (3, 3)` → sensor_msgs/CameraInfo (plumb_bob, R = I, P = [K | 0])."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    d = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=np.float64).ravel()
    P = projection_matrix(K)
    roi = _T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _T[CAMERA_INFO_TYPE](header=header(stamp_ns, frame_id), height=int(height), width=int(width),
                                distortion_model="plumb_bob", d=d, k=K.ravel(), r=np.eye(3).ravel(),
                                p=P.ravel(), binning_x=0, binning_y=0, roi=roi)


def odometry_msg(odom_T_cam: np.ndarray, stamp_ns: int, frame_id: str = ODOM_FRAME,
                 child_frame_id: str = CAMERA_FRAME):
    """A 4×4 pose of the camera in `odom` → nav_msgs/Odometry (zero twist and covariances)."""
    (px, py, pz), (x, y, z, w) = pose_fields(odom_T_cam)
    g = "geometry_msgs/msg/"
    pose = _T[g + "Pose"](position=_T[g + "Point"](x=px, y=py, z=pz),
                          orientation=_T[g + "Quaternion"](x=x, y=y, z=z, w=w))
    zero = _T[g + "Vector3"](x=0.0, y=0.0, z=0.0)
    return _T[ODOMETRY_TYPE](header=header(stamp_ns, frame_id), child_frame_id=child_frame_id,
                             pose=_T[g + "PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                             twist=_T[g + "TwistWithCovariance"](twist=_T[g + "Twist"](linear=zero, angular=zero),
                                                                 covariance=np.zeros(36)))


# ---------------------------------------------------------------------------------------------- readers
def image_from_msg(msg) -> np.ndarray:
    """sensor_msgs/Image or CompressedImage → `(H, W, 3)` uint8 RGB."""
    if msg.__msgtype__ == COMPRESSED_IMAGE_TYPE:
        return decode_compressed(msg.format, msg.data)
    return decode_image(msg.encoding, msg.height, msg.width, msg.step, msg.data, msg.is_bigendian)


def depth_from_msg(msg) -> np.ndarray:
    """A depth sensor_msgs/Image (32FC1 metres or 16UC1 millimetres) or compressedDepth CompressedImage →
    `(H, W)` float32 metres, NaN invalid."""
    if msg.__msgtype__ == COMPRESSED_IMAGE_TYPE:
        return decode_compressed_depth(msg.format, msg.data)
    return decode_depth(msg.encoding, msg.height, msg.width, msg.step, msg.data, msg.is_bigendian)


def deserialize(rawdata, msgtype: str):
    """Serialised CDR bytes → a rosbags message of `msgtype`; ValueError when the bytes are damaged."""
    try:
        return TYPESTORE.deserialize_cdr(rawdata, msgtype)
    except SerdeError as error:  # not a ValueError: callers that skip bad messages would miss it
        raise ValueError(str(error)) from error


class _Closing:
    """`with` support: `close()` on leaving the block, whatever happened in it."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class BagReader(_Closing):
    """An open rosbag2 bag; every failure is a `BagError` naming the bag.

    `topics` maps topic → message type. Use as a context manager, or call `close()`.
    """

    def __init__(self, path: str | Path):
        self.path = bag_directory(path)
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as error:  # rosbags raises ReaderError, FileNotFoundError, sqlite3 and struct errors
            raise BagError(f"cannot open bag {self.path}: {error}") from error
        self.topics = {topic: info.msgtype for topic, info in self._reader.topics.items()}
        self.custom_data = dict(getattr(getattr(self._reader.storage, "metadata", None), "custom", None) or {})

    @property
    def depth_scale(self) -> str | None:
        """What the bag's depth and poses are scaled by where not metres (its `DEPTH_SCALE_KEY`), else None."""
        return self.custom_data.get(DEPTH_SCALE_KEY)

    def close(self) -> None:
        """Release the storage handles."""
        self._reader.close()

    def require(self, topic: str) -> str:
        """The message type of `topic`, or a `MissingTopicError` listing the bag's topics."""
        if topic not in self.topics:
            listing = ", ".join(f"{name} ({kind})" for name, kind in sorted(self.topics.items())) or "none"
            raise MissingTopicError(f"bag {self.path} has no topic {topic!r}; its topics: {listing}")
        return self.topics[topic]

    def message_count(self, topic: str) -> int:
        """How many messages `topic` holds."""
        self.require(topic)
        return sum(c.msgcount for c in self._reader.connections if c.topic == topic)

    def raw_messages(self, topics, start: int | None = None, stop: int | None = None
                     ) -> Iterator[tuple[str, int, memoryview]]:
        """(topic, bag timestamp ns, serialised data) in time order, for `topics` in [start, stop)."""
        wanted = {topic for topic in topics if self.require(topic)}
        connections = [c for c in self._reader.connections if c.topic in wanted]
        return self._iterate(connections, start, stop)

    def _iterate(self, connections, start, stop):
        try:
            for connection, timestamp, rawdata in self._reader.messages(connections, start=start, stop=stop):
                yield connection.topic, timestamp, rawdata
        except Exception as error:
            raise BagError(f"cannot read bag {self.path} (truncated or corrupt?): {error}") from error

    def messages(self, topics, start: int | None = None, stop: int | None = None):
        """(topic, bag timestamp ns, deserialised message) in time order."""
        for topic, timestamp, rawdata in self.raw_messages(topics, start, stop):
            yield topic, timestamp, deserialize(rawdata, self.topics[topic])


# ---------------------------------------------------------------------------------------------- writers
class BagWriter(_Closing):
    """A new rosbag2 bag (`storage` "mcap" or "sqlite3"); topics are added on first write.

    `compress=True` zstd-compresses mcap chunks, or each message in sqlite3.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", compress: bool = False):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag {self.path} already exists")
        self._writer = Writer(self.path, version=9, storage_plugin=STORAGES[storage])
        if compress:
            mode = CompressionMode.STORAGE if storage == "mcap" else CompressionMode.MESSAGE
            self._writer.set_compression(mode, CompressionFormat.ZSTD)
        self._writer.open()
        self._connections = {}

    def close(self) -> None:
        """Write the index and metadata.yaml."""
        self._writer.close()

    def describe(self, key: str, value: str) -> None:
        """One entry of metadata.yaml's custom_data (written on `close`)."""
        self._writer.set_custom_data(key, value)

    def write(self, topic: str, msg, timestamp_ns: int | None = None) -> None:
        """Serialise `msg` onto `topic` at `timestamp_ns` (its header stamp when not given)."""
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(topic, msg.__msgtype__, typestore=TYPESTORE)
        stamp = stamp_to_ns(msg.header.stamp) if timestamp_ns is None else timestamp_ns
        self._writer.write(self._connections[topic], stamp, TYPESTORE.serialize_cdr(msg, msg.__msgtype__))


class RecordingWriter(BagWriter):
    """A bag in the endoscope recording layout (see the module docstring), one `write_frame` per frame."""

    def __init__(self, path: str | Path, storage: str = "mcap", compressed_images: bool = False,
                 compressed_depth: bool = False, compress: bool = False, jpeg_quality: int = 90,
                 depth_max: float = 0.2):
        super().__init__(path, storage, compress)
        self.compressed_images = compressed_images
        self.compressed_depth = compressed_depth
        self.jpeg_quality = jpeg_quality
        self.depth_max = depth_max

    def write_frame(self, stamp_ns: int, image: np.ndarray, K: np.ndarray, depth: np.ndarray | None = None,
                    odom_T_cam: np.ndarray | None = None) -> None:
        """One frame: `image (H, W, 3)` uint8 RGB, pixel `K (3, 3)`, optional depth metres and pose."""
        if self.compressed_images:
            self.write(COMPRESSED_IMAGE_TOPIC, compressed_image_msg(image, stamp_ns, quality=self.jpeg_quality))
        else:
            self.write(IMAGE_TOPIC, image_msg(image, stamp_ns))
        self.write(CAMERA_INFO_TOPIC, camera_info_msg(K, image.shape[1], image.shape[0], stamp_ns))
        if depth is not None and self.compressed_depth:
            self.write(COMPRESSED_DEPTH_GT_TOPIC, compressed_depth_msg(depth, stamp_ns, depth_max=self.depth_max))
        elif depth is not None:
            self.write(DEPTH_GT_TOPIC, depth_msg(depth, stamp_ns))
        if odom_T_cam is not None:
            self.write(ODOM_GT_TOPIC, odometry_msg(odom_T_cam, stamp_ns))
