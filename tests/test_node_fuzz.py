"""Property-based fuzzing of depth_node's image and camera_info handling (hypothesis).

Over 10,000 generated messages go through the real node's subscription callbacks (a real rclpy node, its
real worker thread): raw images with valid and invalid encodings, sizes from 0 to 2³²−1, step, height and
data-length mismatches; CompressedImages that are valid, truncated, bit-flipped or garbage; CameraInfos
with zero sizes, NaN and non-positive focal lengths. Every message must be either processed or counted
under a kind of bad input, never an internal error; the log gets at most one line per kind per interval;
and a valid frame afterwards gives the depth an engine of the same model gives. A short check on a real
graph closes it.
"""
import functools
import math
import time
from collections import Counter

import cv2
import numpy as np
import pytest
import rclpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from monopcc.data.images import SUPPORTED_ENCODINGS
from monopcc.inference.engine import Engine
from monopcc.inference.model_file import load_model
from monopcc_ros import conversions as cv
from monopcc_ros.depth_node import LOG_THROTTLE_S, DepthNode
from ros_graph import spinning_graph, wait_for
from random_model import K_NORM, random_model_file

INPUT = dict(input_height=64, input_width=64)  # a small network input: fuzzing is about the handlers
MESSAGES_WANTED = 10_000
# bytes per pixel of each supported encoding, for the oracle below
BYTES_PER_PIXEL = {**{e: 3 for e in ("rgb8", "bgr8", "8uc3")}, **{e: 4 for e in ("rgba8", "bgra8", "8uc4")},
                   **{e: 1 for e in ("mono8", "8uc1", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8")},
                   **{e: 6 for e in ("rgb16", "bgr16", "16uc3")}, **{e: 8 for e in ("rgba16", "bgra16")},
                   **{e: 2 for e in ("mono16", "16uc1", "uyvy", "yuv422", "yuyv", "yuv422_yuy2")}}
UINT32_MAX = 2 ** 32 - 1


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return random_model_file(tmp_path_factory.mktemp("model") / "random_lite.pt", **INPUT)


@pytest.fixture
def graph(ros_domain):
    """A context and an executor spinning in the background; nodes are added with `add`."""
    with spinning_graph(lambda context: SingleThreadedExecutor(context=context)) as graph:
        yield graph


def _node(context, model, **parameters):
    parameters = {"backend": "fp32", "summary_period": 0.0, **INPUT, **parameters}
    overrides = [Parameter("model", value=str(model))] + [Parameter(k, value=v) for k, v in parameters.items()]
    return DepthNode(context=context, parameter_overrides=overrides)


_wait = functools.partial(wait_for, poll=0.0005)  # the fuzzed callbacks are quick


# ------------------------------------------------------------------------------------------- strategies
def _header(stamp):
    return Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="cam")


sizes = st.one_of(st.integers(0, 12), st.sampled_from([0, 1, 2, 3, 2**16, 2**31 - 1, UINT32_MAX]))


@st.composite
def raw_images(draw):
    """sensor_msgs/Image: mostly well-formed small images with one field broken, sometimes none."""
    encoding = draw(st.one_of(st.sampled_from(SUPPORTED_ENCODINGS), st.sampled_from(SUPPORTED_ENCODINGS).map(str.upper),
                              st.sampled_from(["32FC1", "16SC1", "64FC3", "jpeg", "", "rgb9"]), st.text(max_size=8)))
    height, width = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    row = width * BYTES_PER_PIXEL.get(encoding.lower(), 3)
    step = row + draw(st.sampled_from([0, 0, 0, 1, 7]))
    size = step * height
    fault = draw(st.sampled_from(["none", "size", "step", "short", "long", "empty", "huge_claim"]))
    if fault == "size":
        height, width = draw(sizes), draw(sizes)
    elif fault == "step":
        step = draw(st.one_of(st.integers(0, max(row - 1, 0)), st.just(UINT32_MAX)))
    elif fault == "short":
        size = draw(st.integers(0, max(size - 1, 0)))
    elif fault == "long":
        size += draw(st.integers(1, 64))
    elif fault == "empty":
        size = 0
    elif fault == "huge_claim":
        height = draw(st.sampled_from([2**16, 2**31 - 1, UINT32_MAX]))
    data = draw(st.binary(min_size=size, max_size=size)) if size <= 64 else np.random.default_rng(size).bytes(size)
    return Image(height=height, width=width, encoding=encoding, step=step, data=data,
                 is_bigendian=draw(st.integers(0, 1)))


@st.composite
def compressed_images(draw):
    """sensor_msgs/CompressedImage: valid jpeg/png, truncated, bit-flipped, garbage, empty, depth formats."""
    codec = draw(st.sampled_from([".jpg", ".png"]))
    height, width = draw(st.integers(1, 16)), draw(st.integers(1, 16))
    rgb = np.random.default_rng(height * 17 + width).integers(0, 256, (height, width, 3), dtype=np.uint8)
    ok, encoded = cv2.imencode(codec, rgb)
    assert ok
    data = encoded.tobytes()
    fault = draw(st.sampled_from(["none", "truncated", "truncated", "flipped", "garbage", "empty"]))
    if fault == "truncated":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif fault == "flipped":
        at = draw(st.integers(0, len(data) - 1))
        data = data[:at] + bytes([data[at] ^ draw(st.integers(1, 255))]) + data[at + 1:]
    elif fault == "garbage":
        data = draw(st.binary(max_size=200))
    elif fault == "empty":
        data = b""
    format = draw(st.sampled_from(["jpeg", "png", "rgb8; jpeg compressed bgr8", "32FC1; compressedDepth png", "",
                                   "\x00\xff"]))
    return CompressedImage(format=format, data=data)


floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -1.0, 50.0, math.nan]))


@st.composite
def camera_infos(draw):
    """sensor_msgs/CameraInfo: sizes with zeros, K with NaN, inf, zero or negative focal lengths."""
    size = st.one_of(st.integers(0, 12), st.just(UINT32_MAX))
    msg = CameraInfo(height=draw(size), width=draw(size))
    msg.k = [draw(floats), 0.0, draw(floats), 0.0, draw(floats), draw(floats), 0.0, 0.0, 1.0]
    msg.d = draw(st.lists(floats, max_size=5))
    msg.distortion_model = draw(st.sampled_from(["plumb_bob", "", "equidistant"]))
    return msg


messages = st.lists(st.one_of(raw_images(), raw_images(), compressed_images(), camera_infos()), min_size=1,
                    max_size=10)


def _raw_is_decodable(msg: Image) -> bool:
    """The oracle: what sensor_msgs/Image says an image must satisfy to be readable."""
    per_pixel = BYTES_PER_PIXEL.get(msg.encoding.lower())
    if per_pixel is None or msg.height == 0 or msg.width == 0:
        return False
    if msg.encoding.lower() in ("uyvy", "yuv422", "yuyv", "yuv422_yuy2") and msg.width % 2:
        return False  # one chroma pair per two pixels
    return msg.step >= msg.width * per_pixel and len(msg.data) >= msg.step * msg.height


def _camera_info_is_usable(msg: CameraInfo) -> bool:
    fx, fy = msg.k[0], msg.k[4]
    return msg.width > 0 and msg.height > 0 and all(math.isfinite(v) for v in msg.k) and fx > 0 and fy > 0


# ---------------------------------------------------------------------------------------------- tests
def test_fuzzed_messages_are_counted_logged_per_kind_and_never_crash(graph, model, capfd):
    context, add = graph
    node = add(_node(context, model, publish_odom=False))  # PoseNet would only double the time of valid frames
    stats, problems = node.stats, node.problems
    sent = Counter()
    stamp = [10**9]

    def settled():
        return stats.received == stats.processed + stats.dropped + stats.rate_skipped + stats.errors

    def feed_image(msg):
        stamp[0] += 1000
        msg.header = _header(stamp[0])
        before = (stats.processed, stats.errors, Counter(problems.counts))
        node._on_image(msg)
        assert _wait(settled, 30.0), stats.summary()
        processed, errors = stats.processed - before[0], stats.errors - before[1]
        assert processed + errors == 1 and stats.dropped == 0, stats.summary()
        assert problems.counts["internal"] == 0, (msg, problems.summary())
        if isinstance(msg, Image):
            decodable = _raw_is_decodable(msg)
            kind = "ok" if processed else next(k for k in problems.counts if problems.counts[k] > before[2][k])
            expected = "image" if not decodable else "ok"  # a camera_info of another size never drops a frame
            assert kind == expected, (msg.encoding, msg.height, msg.width, msg.step, len(msg.data), kind)
        else:
            assert processed or problems.counts["image"] + problems.counts["frame"] > before[2]["image"] + before[2]["frame"]

    def feed_camera_info(msg):
        rejected = problems.counts["camera_info"]
        node._on_camera_info(msg)
        usable = _camera_info_is_usable(msg)
        assert (problems.counts["camera_info"] == rejected + 1) != usable
        if usable:
            assert node._camera_info[0] is msg
        elif node._camera_info is not None and node._camera_info[0] is msg:
            pytest.fail(f"unusable camera_info kept: {msg.width}×{msg.height} K {list(msg.k)}")

    @settings(max_examples=MESSAGES_WANTED // 5 + 200, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(messages, st.sampled_from([True, True, True, False]))
    def run(batch, use_camera_info):
        # without camera_info the model's intrinsics apply, so that valid frames of any size get processed
        assert node.set_parameters([Parameter("use_camera_info", value=use_camera_info)])[0].successful
        for msg in batch:
            sent[type(msg).__name__] += 1
            (feed_camera_info if isinstance(msg, CameraInfo) else feed_image)(msg)

    started = time.monotonic()
    run()
    elapsed = time.monotonic() - started
    total = sum(sent.values())
    assert total >= MESSAGES_WANTED
    assert problems.counts["image"] > 100 and problems.counts["camera_info"] > 100 and stats.processed > 50
    # rate limit: at most one line per kind per LOG_THROTTLE_S (plus the first)
    for kind, count in problems.counts.items():
        assert 1 <= problems.lines[kind] <= elapsed / LOG_THROTTLE_S + 1, (kind, count, problems.lines)
    log = capfd.readouterr().err
    print(f"fuzzed {total} messages ({dict(sent)}) in {elapsed:.1f} s: processed {stats.processed}, "
          f"problems {problems.summary()}, log lines {dict(problems.lines)}")
    for kind in problems.counts:
        assert log.count(f"]: {kind}: ") == problems.lines[kind], (kind, [l for l in log.splitlines() if kind in l][:3])
    assert "more image problems since the last report" in log

    # a valid frame afterwards gives what a fresh engine of the same model gives
    node._on_camera_info(cv.camera_info(np.array(K_NORM), 24, 40, _header(0)))
    rgb = np.random.default_rng(7).integers(0, 256, (24, 40, 3), dtype=np.uint8)
    viewer = add(rclpy.create_node("viewer", context=context))
    published = []
    viewer.create_subscription(Image, "depth/image_rect", published.append, 10)
    assert _wait(lambda: node.depth_pub.get_subscription_count() > 0, 10.0)
    feed_image(Image(height=24, width=40, encoding="rgb8", step=120, data=rgb.tobytes()))
    assert _wait(lambda: published, 10.0) and node._worker.is_alive()
    assert published[-1].header.stamp == _header(stamp[0]).stamp
    depth = np.frombuffer(published[-1].data, "<f4").reshape(24, 40)
    engine = Engine.from_model(load_model(model, "cpu"), backend="fp32", **INPUT)
    np.testing.assert_allclose(depth, engine.infer(rgb, output_size=(24, 40), pose=False).depth, rtol=1e-5)


def test_bad_and_good_messages_on_a_real_graph(graph, model):
    context, add = graph
    node = add(_node(context, model, image_transport="compressed"))
    client = add(rclpy.create_node("camera", context=context))
    images = client.create_publisher(CompressedImage, "image/compressed", 10)
    infos = client.create_publisher(CameraInfo, "camera_info", 10)
    depth = []
    client.create_subscription(Image, "depth/image_rect", depth.append, 10)
    assert _wait(lambda: images.get_subscription_count() and infos.get_subscription_count()
                 and node.depth_pub.get_subscription_count(), 10.0)
    ok, jpeg = cv2.imencode(".jpg", np.full((20, 30, 3), 120, np.uint8))
    bad_info = CameraInfo(height=20, width=30)
    bad_info.k = [math.nan] * 9
    infos.publish(bad_info)
    assert _wait(lambda: node.problems.counts["camera_info"] == 1, 10.0)
    for n, data in enumerate([b"", b"\xff\xd8garbage", jpeg.tobytes()[:40]]):
        msg = CompressedImage(format="jpeg", data=data)
        msg.header = _header(10**9 + n)
        images.publish(msg)
        assert _wait(lambda: node.stats.errors == n + 1, 10.0), node.stats.summary()
    good = CompressedImage(format="jpeg", data=jpeg.tobytes())
    good.header = _header(2 * 10**9)
    images.publish(good)
    assert _wait(lambda: len(depth) == 1, 10.0), node.stats.summary()
    assert (depth[0].width, depth[0].height, depth[0].header.stamp.sec) == (30, 20, 2)
    assert node.problems.counts == Counter(camera_info=1, image=3)
