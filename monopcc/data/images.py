"""sensor_msgs/Image and CompressedImage payloads ↔ NumPy arrays.

Pure functions on the message fields (`encoding, height, width, step, data, is_bigendian`), which have the
same names in rosbags and rclpy messages, so that bag readers and ROS nodes share one decoder.
Colour images come out as `(H, W, 3)` uint8 RGB; depth images as `(H, W)` float32 metres with NaN where
invalid (REP 118).
"""
from __future__ import annotations

import re
import struct
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class ImageDecodeError(ValueError):
    """An image message whose fields do not describe a decodable image."""


# encoding → (channels, dtype, channel order as OpenCV names it)
_RAW_LAYOUTS = {
    "rgb8": (3, np.uint8, "rgb"),
    "bgr8": (3, np.uint8, "bgr"),
    "rgba8": (4, np.uint8, "rgba"),
    "bgra8": (4, np.uint8, "bgra"),
    "mono8": (1, np.uint8, "mono"),
    "8uc1": (1, np.uint8, "mono"),
    "8uc3": (3, np.uint8, "bgr"),
    "8uc4": (4, np.uint8, "bgra"),
    "rgb16": (3, np.uint16, "rgb"),
    "bgr16": (3, np.uint16, "bgr"),
    "rgba16": (4, np.uint16, "rgba"),
    "bgra16": (4, np.uint16, "bgra"),
    "mono16": (1, np.uint16, "mono"),
    "16uc1": (1, np.uint16, "mono"),
    "16uc3": (3, np.uint16, "bgr"),
    "bayer_rggb8": (1, np.uint8, "bayer_rggb"),
    "bayer_bggr8": (1, np.uint8, "bayer_bggr"),
    "bayer_gbrg8": (1, np.uint8, "bayer_gbrg"),
    "bayer_grbg8": (1, np.uint8, "bayer_grbg"),
    "uyvy": (2, np.uint8, "uyvy"),
    "yuv422": (2, np.uint8, "uyvy"),
    "yuyv": (2, np.uint8, "yuyv"),
    "yuv422_yuy2": (2, np.uint8, "yuyv"),
}

# OpenCV names a Bayer pattern by the 2×2 cell starting at the second row, second column.
_TO_RGB = {
    "rgb": None,
    "bgr": cv2.COLOR_BGR2RGB,
    "rgba": cv2.COLOR_RGBA2RGB,
    "bgra": cv2.COLOR_BGRA2RGB,
    "mono": cv2.COLOR_GRAY2RGB,
    "bayer_rggb": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg": cv2.COLOR_BayerGB2RGB,
    "uyvy": cv2.COLOR_YUV2RGB_UYVY,
    "yuyv": cv2.COLOR_YUV2RGB_YUYV,
}

SUPPORTED_ENCODINGS = tuple(sorted(_RAW_LAYOUTS))
DEPTH_ENCODINGS = ("32FC1", "16UC1", "mono16")
COMPRESSED_DEPTH_FORMAT = "32FC1; compressedDepth png"
_COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")  # compressed_depth_image_transport ConfigHeader
_INV_DEPTH = 0


def _raw_array(encoding: str, height: int, width: int, step: int, data, is_bigendian: int,
               channels: int, dtype) -> np.ndarray:
    """View `data` as `(height, width, channels)` of `dtype`, honouring `step` padding and byte order."""
    height, width, step = int(height), int(width), int(step)
    if height <= 0 or width <= 0:
        raise ImageDecodeError(f"{encoding} image has zero size ({width}×{height})")
    itemsize = np.dtype(dtype).itemsize
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise ImageDecodeError(
            f"{encoding} image {width}×{height}: step {step} is shorter than a row ({row_bytes} bytes)")
    buffer = np.frombuffer(memoryview(data), dtype=np.uint8)
    if buffer.size < step * height:
        raise ImageDecodeError(
            f"{encoding} image {width}×{height}: data has {buffer.size} bytes, step×height needs {step * height}")
    rows = buffer[: step * height].reshape(height, step)[:, :row_bytes]
    byte_order = ">" if is_bigendian else "<"
    typed = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(byte_order) if itemsize > 1 else dtype)
    return typed.reshape(height, width, channels)


def _to_uint8(array: np.ndarray) -> np.ndarray:
    """16-bit → 8-bit by the full-range ratio 255/65535 (rounded), 8-bit unchanged."""
    if array.dtype.itemsize == 1:
        return array
    return ((array.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)


def decode_image(encoding: str, height: int, width: int, step: int, data, is_bigendian: int = 0) -> np.ndarray:
    """A sensor_msgs/Image payload → `(H, W, 3)` uint8 RGB.

    Mono images are replicated to three channels, alpha is dropped, 16-bit images are scaled to 8 bits,
    Bayer and YUV 4:2:2 images are converted with OpenCV.
    """
    layout = _RAW_LAYOUTS.get(str(encoding).lower())
    if layout is None:
        raise ImageDecodeError(
            f"unsupported image encoding {encoding!r}; supported: {', '.join(SUPPORTED_ENCODINGS)}")
    channels, dtype, order = layout
    array = _raw_array(encoding, height, width, step, data, is_bigendian, channels, dtype)
    if order in ("uyvy", "yuyv"):
        if int(width) % 2:  # 4:2:2 shares one chroma pair between two pixels
            raise ImageDecodeError(f"{encoding} image {width}×{height}: a YUV 4:2:2 width must be even")
        return cv2.cvtColor(array, _TO_RGB[order])
    array = _to_uint8(array)
    if channels == 1:
        array = array[:, :, 0]
    code = _TO_RGB[order]
    return np.ascontiguousarray(array) if code is None else cv2.cvtColor(np.ascontiguousarray(array), code)


def decode_compressed(format: str, data) -> np.ndarray:
    """A sensor_msgs/CompressedImage payload (jpeg, png, …; any `format` string) → `(H, W, 3)` uint8 RGB.

    image_transport writes formats like "rgb8; jpeg compressed bgr8"; the codec itself tells OpenCV what
    it holds, and `imdecode` always returns BGR, so the format string is only used in error messages.
    """
    buffer = np.frombuffer(memoryview(data), dtype=np.uint8)
    if buffer.size == 0:
        raise ImageDecodeError(f"compressed image ({format!r}) has no data")
    if "compresseddepth" in str(format).lower():
        raise ImageDecodeError(f"compressed image format {format!r} is a depth image; use decode_compressed_depth")
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR)
    if image is None:
        raise ImageDecodeError(f"compressed image ({format!r}, {buffer.size} bytes) could not be decoded")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def encode_rgb8(image: np.ndarray) -> tuple[str, int, bytes]:
    """`(H, W, 3)` uint8 RGB → (`"rgb8"`, step, data bytes) for a sensor_msgs/Image."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"encode_rgb8 needs an (H, W, 3) uint8 array, got {image.shape} {image.dtype}")
    return "rgb8", image.shape[1] * 3, np.ascontiguousarray(image).tobytes()


def encode_compressed(image: np.ndarray, format: str = "jpeg", quality: int = 90) -> tuple[str, bytes]:
    """`(H, W, 3)` uint8 RGB → (format string, data bytes) for a sensor_msgs/CompressedImage (jpeg or png)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"encode_compressed needs an (H, W, 3) uint8 array, got {image.shape} {image.dtype}")
    codec = format.lower()
    if codec not in ("jpeg", "png"):
        raise ValueError(f"compressed format must be 'jpeg' or 'png', got {format!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if codec == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buffer = cv2.imencode("." + ("jpg" if codec == "jpeg" else "png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                              params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} image as {codec}")
    return f"rgb8; {codec} compressed bgr8", buffer.tobytes()


def decode_depth(encoding: str, height: int, width: int, step: int, data, is_bigendian: int = 0,
                 millimetres_per_unit: float = 1.0) -> np.ndarray:
    """A depth sensor_msgs/Image → `(H, W)` float32 metres, NaN where invalid (REP 118).

    32FC1 holds metres (non-finite and non-positive values are invalid); 16UC1/mono16 hold integer
    millimetres (× `millimetres_per_unit`), 0 meaning invalid.
    """
    name = str(encoding).upper()
    if name == "32FC1":
        depth = _raw_array(encoding, height, width, step, data, is_bigendian, 1, np.float32)[:, :, 0]
        depth = depth.astype(np.float32)
    elif name in ("16UC1", "MONO16"):
        raw = _raw_array(encoding, height, width, step, data, is_bigendian, 1, np.uint16)[:, :, 0]
        depth = raw.astype(np.float32) * np.float32(millimetres_per_unit * 1e-3)
    else:
        raise ImageDecodeError(f"unsupported depth encoding {encoding!r}; supported: {', '.join(DEPTH_ENCODINGS)}")
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return depth


def encode_depth_32fc1(depth: np.ndarray) -> tuple[str, int, bytes]:
    """`(H, W)` metres (NaN invalid) → (`"32FC1"`, step, little-endian float32 bytes) for a sensor_msgs/Image."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"encode_depth_32fc1 needs an (H, W) array, got shape {depth.shape}")
    return "32FC1", depth.shape[1] * 4, np.ascontiguousarray(depth, dtype="<f4").tobytes()


def encode_compressed_depth(depth: np.ndarray, depth_max: float = 0.2, quantization: float = 11.0
                            ) -> tuple[str, bytes]:
    """`(H, W)` metres (NaN invalid) → (format, data) for a CompressedImage in the compressed_depth_image_transport
    layout: a 12-byte header (format, A, B), then a 16-bit PNG of q = A/depth + B (0 = invalid).

    A = quantization·(quantization + 1), B = 1 − A/depth_max. Inverse-depth quantisation keeps the relative
    error ≈ depth/A (≈ 1.5e-4 at 2 cm with the defaults, which suit depths of 2 mm … `depth_max`).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"encode_compressed_depth needs an (H, W) array, got shape {depth.shape}")
    a = quantization * (quantization + 1.0)
    b = 1.0 - a / depth_max
    valid = np.isfinite(depth) & (depth > 0) & (depth < depth_max)
    q = np.zeros(depth.shape, np.float64)
    q[valid] = a / depth[valid] + b
    ok, png = cv2.imencode(".png", np.round(np.clip(q, 0, 65535)).astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {depth.shape} depth image as png")
    return COMPRESSED_DEPTH_FORMAT, _COMPRESSED_DEPTH_HEADER.pack(_INV_DEPTH, a, b) + png.tobytes()


def decode_compressed_depth(format: str, data) -> np.ndarray:
    """A compressedDepth CompressedImage (32FC1 inverse-depth png, or 16UC1 millimetre png) → `(H, W)` float32
    metres, NaN invalid."""
    raw = bytes(memoryview(data))
    if "compresseddepth" not in str(format).lower():
        raise ImageDecodeError(f"compressed image format {format!r} is not a compressedDepth image")
    if "png" not in str(format).lower():
        raise ImageDecodeError(f"compressedDepth format {format!r}: only png is supported")
    if len(raw) <= _COMPRESSED_DEPTH_HEADER.size:
        raise ImageDecodeError(f"compressedDepth image ({format!r}) has only {len(raw)} bytes")
    _, a, b = _COMPRESSED_DEPTH_HEADER.unpack_from(raw)
    q = cv2.imdecode(np.frombuffer(raw, np.uint8, offset=_COMPRESSED_DEPTH_HEADER.size), cv2.IMREAD_UNCHANGED)
    if q is None or q.ndim != 2 or q.dtype != np.uint16:
        raise ImageDecodeError(f"compressedDepth image ({format!r}, {len(raw)} bytes) is not a 16-bit png")
    if str(format).upper().startswith("16UC1"):
        depth = q.astype(np.float32) * np.float32(1e-3)
    else:
        depth = np.full(q.shape, np.nan, np.float32)
        valid = q > 0
        depth[valid] = a / (q[valid].astype(np.float32) - b)
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return depth


# ------------------------------------------------------------------------------------------------ files
def image_files(folder: str | Path, pattern: str = "*") -> list[Path]:
    """Image files in `folder` matching `pattern`, in natural name order (frame2 before frame10)."""
    def key(path: Path):
        return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", str(path))]

    return sorted((p for p in Path(folder).glob(pattern) if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                  key=key)


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file → (H, W, 3) uint8 RGB; a clear error when it is not an image."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
