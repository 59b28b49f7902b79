"""depth_node on a real rclpy graph on loopback: bag_play → depth_node → bag_record, bad input, parameters."""
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC, ODOM_GT_TOPIC, BagReader)
from monopcc.data.fov import shape_mask, write_mask
from monopcc.data.images import decode_compressed_depth
from monopcc.evaluation.metrics import compute_ate, evaluate_depth_map
from monopcc.inference.model_file import bundled_model_path
from monopcc.messages import K_pixels, pose_from_odometry, stamp_to_ns
from monopcc.networks import build_depth_net
from monopcc_ros import conversions as cv
from monopcc_ros import diagnostics
from monopcc_ros.bag_play import BagPlayer
from monopcc_ros.bag_record import BagRecorder
from monopcc_ros.depth_node import DepthNode
from random_model import random_model_file
from ros_graph import rgb8_image, wait_for

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / "bags" / "synthetic_colon"
GT_DEPTH_TOPIC = "/ground_truth/depth/compressedDepth"


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
    """A model file of randomly initialised lite networks, small input: for the tests that are not about accuracy."""
    return random_model_file(tmp_path_factory.mktemp("model") / "random_lite.pt", weights_dtype=torch.float16)


def _depth_node(context, model, remap=(), **parameters):
    parameters = {"backend": "fp32", "summary_period": 0.0, **parameters}  # fp32: no parity run at start-up
    overrides = [Parameter("model", value=str(model))] + [Parameter(k, value=v) for k, v in parameters.items()]
    args = ["--ros-args"] + [a for old, new in remap for a in ("-r", f"{old}:={new}")]
    return DepthNode(context=context, parameter_overrides=overrides, cli_args=args)


def sample_bag_truth():
    """The sample bag's image stamps (ns, in order), and its true depth (H, W) and camera pose (4×4) by stamp."""
    with BagReader(SAMPLE_BAG) as bag:
        stamps = [stamp_to_ns(m.header.stamp) for _, _, m in bag.messages([COMPRESSED_IMAGE_TOPIC])]
        depth = {stamp_to_ns(m.header.stamp): decode_compressed_depth(m.format, m.data)
                 for _, _, m in bag.messages([GT_DEPTH_TOPIC])}
        pose = {stamp_to_ns(m.header.stamp): pose_from_odometry(m) for _, _, m in bag.messages([ODOM_GT_TOPIC])}
    return stamps, depth, pose


def _settled(state, hold, timeout):
    """Wait until `state()` is not None and unchanged for `hold` seconds; returns whether it got there."""
    deadline = time.monotonic() + timeout
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        current = state()
        if current != last:
            last, since = current, time.monotonic()
        elif current is not None and time.monotonic() - since >= hold:
            return True
        time.sleep(0.02)
    return False


def _model_and_threshold():
    """The bundled model and the bound that models/README.md states for its Abs Rel through depth_node."""
    model = bundled_model_path()
    text = " ".join((REPO / "models" / "README.md").read_text().split())
    match = re.search(r"through depth_node[^.]*?Abs Rel stays below ([0-9]*\.[0-9]+)", text)
    assert match, "models/README.md states no Abs Rel bound for depth_node"
    return model, float(match.group(1))


def test_sample_bag_through_the_node_into_a_bag(graph, tmp_path):
    context, add = graph
    model, threshold = _model_and_threshold()
    node = add(_depth_node(context, model, remap=[("image", "/endoscope/image_raw"),
                                                  ("camera_info", CAMERA_INFO_TOPIC)],
                           image_transport="compressed", backend="auto"))
    recorder_node = add(rclpy.create_node("recorder", context=context))
    statuses = []
    recorder_node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.extend(m.status), 10)
    recorder = BagRecorder(recorder_node, tmp_path / "out", ["/depth/image_rect", "/odom", "/depth/camera_info"],
                           types={"/depth/image_rect": "sensor_msgs/msg/Image", "/odom": "nav_msgs/msg/Odometry",
                                  "/depth/camera_info": "sensor_msgs/msg/CameraInfo"})
    player = BagPlayer(rclpy.create_node("player", context=context), SAMPLE_BAG, rate=0.25,
                       topics=[COMPRESSED_IMAGE_TOPIC, CAMERA_INFO_TOPIC])
    assert player.wait_for_subscribers(10.0)
    assert wait_for(lambda: node.depth_pub.get_subscription_count() and node.odom_pub.get_subscription_count(), 10.0)
    player.play()
    stats = node.stats
    # settled: every frame received is accounted for, all outputs recorded, and no late frame arrives for 1 s
    def accounted():
        done = stats.received == stats.processed + stats.dropped + stats.rate_skipped + stats.errors
        if done and stats.received and sum(recorder.counts.values()) == 3 * stats.processed:
            return stats.received, stats.processed
        return None
    assert _settled(accounted, hold=1.0, timeout=20.0), (stats.summary(), recorder.counts)
    recorder.close()
    player.close()

    input_stamps, gt_depth, gt_pose = sample_bag_truth()
    # best-effort depth-1 input: a frame may also be replaced before the callback sees it
    assert stats.errors == 0 and stats.received >= 0.8 * len(input_stamps), stats.summary()
    assert stats.processed >= 0.5 * len(input_stamps), stats.summary()
    # what `auto` measured, and chose, in the parameter and in /diagnostics
    race = node.engine.race
    assert node.get_parameter("resolved_backend").value == node.engine.backend == race.choice
    assert statuses and diagnostics.status_values(statuses[-1])["backend race"] == str(race)

    with BagReader(tmp_path / "out") as out:
        depth = [m for _, _, m in out.messages(["/depth/image_rect"])]
        odom = [m for _, _, m in out.messages(["/odom"])]
    stamps = [stamp_to_ns(m.header.stamp) for m in depth]
    assert len(depth) == stats.processed and set(stamps) <= set(input_stamps) and stamps == sorted(stamps)
    abs_rels = []
    for msg in depth:
        assert msg.encoding == "32FC1" and msg.header.frame_id == "endoscope_optical_frame"
        pred = np.frombuffer(msg.data, "<f4").reshape(msg.height, msg.width)
        assert not np.isinf(pred).any()
        gt = gt_depth[stamp_to_ns(msg.header.stamp)]
        abs_rels.append(evaluate_depth_map(gt, pred)[0]["abs_rel"])
    abs_rel = float(np.mean(abs_rels))
    print(f"{model}: median-scaled Abs Rel over {len(depth)} recorded frames: {abs_rel:.4f} "
          f"(models/README.md: {threshold})")
    assert abs_rel < threshold

    assert [stamp_to_ns(m.header.stamp) for m in odom] == stamps
    assert all(m.header.frame_id == "odom" and m.child_frame_id == "endoscope_optical_frame" for m in odom)
    pred_xyz = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in odom])
    gt_xyz = np.array([gt_pose[s][:3, 3] for s in stamps])
    gt_xyz = np.array([np.linalg.inv(gt_pose[stamps[0]]) @ np.append(p, 1.0) for p in gt_xyz])[:, :3]
    assert np.isfinite(pred_xyz).all()
    ate = compute_ate(gt_xyz, pred_xyz)
    standing_still = float(np.sqrt(np.sum((gt_xyz - gt_xyz[0]) ** 2)) / len(gt_xyz))  # compute_ate of no motion
    print(f"odometry ATE after scale alignment: {ate:.5f} m (a camera standing still: {standing_still:.5f} m)")
    assert ate < 0.5 * standing_still


def test_bad_input_is_logged_and_dropped_and_the_next_frame_processed(graph, random_model):
    context, add = graph
    node = add(_depth_node(context, random_model))
    client = add(rclpy.create_node("camera", context=context))
    images = client.create_publisher(Image, "image", 10)
    depth = []
    client.create_subscription(Image, "depth/image_rect", depth.append, 10)
    assert wait_for(lambda: images.get_subscription_count() and node.depth_pub.get_subscription_count(), 10.0)

    def send(msg, expect_error):
        errors, processed = node.stats.errors, node.stats.processed
        images.publish(msg)
        assert wait_for(lambda: node.stats.errors > errors or node.stats.processed > processed, 10.0)
        assert (node.stats.errors > errors) == expect_error, node.stats.summary()

    unknown = rgb8_image(stamp_sec=2)
    unknown.encoding = "xyz"
    zero = Image(height=0, width=0, encoding="rgb8", step=0, data=b"")
    short = rgb8_image(stamp_sec=3)
    short.data = bytes(short.step * short.height - 1)
    wrong = rgb8_image(stamp_sec=4)
    wrong.encoding = "32FC1"
    for bad in (unknown, zero, short, wrong):
        send(bad, expect_error=True)
    send(rgb8_image(stamp_sec=5), expect_error=False)
    assert wait_for(lambda: [m.header.stamp.sec for m in depth] == [5], 10.0), [m.header.stamp.sec for m in depth]
    assert node._worker.is_alive()


@pytest.mark.parametrize("info_size, expected, said", [
    ((96, 128), "camera_info", "same aspect, a resized image: its K scaled to the image"),  # the sensor's, 2×
    ((96, 96), "model", "of another aspect (a crop?): its K does not fit the image; using the model's intrinsics")])
def test_a_camera_info_of_another_size_never_blocks_the_stream(graph, random_model, capfd, info_size, expected, said):
    """The images at 64×48, the camera_info at 2× that size (image_proc resized the images, not the info):
    every frame published, depth/camera_info its K at the image's size, said once (INFO). Of another aspect
    (a crop): every frame published with the model's intrinsics, one warning."""
    context, add = graph
    node = add(_depth_node(context, random_model))
    client = add(rclpy.create_node("camera", context=context))
    images = client.create_publisher(Image, "image", 10)
    infos = client.create_publisher(CameraInfo, "camera_info", 10)
    published = []
    client.create_subscription(CameraInfo, "depth/camera_info", published.append, 10)
    assert wait_for(lambda: images.get_subscription_count() and infos.get_subscription_count()
                    and node.info_pub.get_subscription_count(), 10.0)
    camera_K = np.array([[0.7, 0, 0.45], [0, 0.9, 0.52], [0, 0, 1]])  # normalised, not the model's
    infos.publish(cv.camera_info(camera_K, *info_size, rgb8_image().header))
    assert wait_for(lambda: node._camera_info is not None, 10.0)
    for second in (1, 2, 3):
        images.publish(rgb8_image(stamp_sec=second))
        assert wait_for(lambda: len(published) == second, 10.0), node.summary()
    assert node.stats.errors == 0
    K = {"camera_info": camera_K, "model": node.model.K_normalised}[expected]
    for info in published:
        assert (info.height, info.width) == (48, 64)
        np.testing.assert_allclose(np.asarray(info.k).reshape(3, 3), K_pixels(K, 48, 64), atol=1e-9)
    log = capfd.readouterr().err
    assert log.count(said) == 1 and f"camera_info is {info_size[1]}×{info_size[0]}, the image 64×48" in log, log
    level = "INFO" if expected == "camera_info" else "WARN"
    assert any(said in line and f"[{level}]" in line for line in log.splitlines()), log


def test_depth_outside_the_field_of_view_is_nan_and_the_mask_changes_live(graph, random_model, tmp_path):
    """fov_mask: a mask image, read when set (a bad one is refused with the file's name); the depth is NaN outside
    it, at the output's size; set to "" the whole frame counts again."""
    inside = shape_mask("circle", 48, 64, 0.8)
    write_mask(tmp_path / "circle.png", inside)
    context, add = graph
    node = add(_depth_node(context, random_model, fov_mask=str(tmp_path / "circle.png")))
    client = add(rclpy.create_node("camera", context=context))
    images = client.create_publisher(Image, "image", 10)
    depth = []
    client.create_subscription(Image, "depth/image_rect", depth.append, 10)
    assert wait_for(lambda: images.get_subscription_count() and node.depth_pub.get_subscription_count(), 10.0)
    for second, mask in ((1, inside), (2, np.ones_like(inside))):
        images.publish(rgb8_image(stamp_sec=second))
        assert wait_for(lambda: len(depth) == second, 10.0), node.summary()
        published = np.frombuffer(bytes(depth[-1].data), np.float32).reshape(48, 64)
        assert np.array_equal(np.isfinite(published), mask)
        result = node.set_parameters([Parameter("fov_mask", value="")])[0]
        assert result.successful
    refused = node.set_parameters([Parameter("fov_mask", value=str(tmp_path / "missing.png"))])[0]
    assert not refused.successful and "missing.png" in refused.reason


def test_nan_producing_model_is_dropped_frame_by_frame(graph, tmp_path):
    context, add = graph
    depth_net = build_depth_net("lite")
    with torch.no_grad():
        next(m for m in depth_net.modules() if isinstance(m, torch.nn.Conv2d)).weight.mul_(3e38)
    model = random_model_file(tmp_path / "overflowing.pt", depth_net=depth_net)
    node = add(_depth_node(context, model))
    client = add(rclpy.create_node("camera", context=context))
    images = client.create_publisher(Image, "image", 10)
    assert wait_for(lambda: images.get_subscription_count() > 0, 10.0)
    for second in (1, 2):
        images.publish(rgb8_image(stamp_sec=second))
        assert wait_for(lambda: node.stats.errors == second, 10.0), node.stats.summary()
    assert node.stats.processed == 0 and node._worker.is_alive()


@pytest.mark.parametrize("bias, end", [(60.0, "near"), (None, None)])
def test_diagnostics_warn_when_the_depth_sits_at_a_limit_of_the_model_s_range(graph, tmp_path, bias, end):
    """A DepthNet whose disparity saturates (all depth at min_depth) is reported out of its range, with the range
    in metres; an untouched one is not."""
    context, add = graph
    depth_net = build_depth_net("lite")
    if bias is not None:
        with torch.no_grad():
            depth_net.decoder.dispconv[0].conv.weight.zero_()
            depth_net.decoder.dispconv[0].conv.bias.fill_(bias)
    model = random_model_file(tmp_path / "m.pt", depth_net=depth_net, metric_scale=0.01)
    node = add(_depth_node(context, model, diagnostics_period=0.2))
    client = add(rclpy.create_node("camera", context=context))
    images = client.create_publisher(Image, "image", 10)
    statuses = []
    client.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.extend(m.status), 10)
    assert wait_for(lambda: images.get_subscription_count() > 0, 10.0)
    for second in (1, 2, 3):
        images.publish(rgb8_image(stamp_sec=second))
        assert wait_for(lambda: node.stats.processed == second, 10.0), node.stats.summary()
    assert wait_for(lambda: statuses and diagnostics.status_values(statuses[-1])["frames out"] == "3", 10.0)
    values = diagnostics.status_values(statuses[-1])
    assert values["model depth range (m)"] == "0.001–1"
    if end is None:
        assert values["range saturation near"] == values["range saturation far"] == "0.000"
        assert "limit" not in statuses[-1].message
    else:
        assert values["range saturation near"] == "1.000" and statuses[-1].level == DiagnosticStatus.WARN
        assert "100% of the depth at the model's near limit (1 mm) over the last 3 frames" in statuses[-1].message


def test_a_lossy_backend_s_audit_is_logged_and_a_refusal_replaces_it_while_the_node_runs(graph, monkeypatch, capfd):
    """openvino-int8 on the sample bag's frames: its audit accepts the first 8 (an INFO line). With a bound below
    its real departure and an audit every other frame, the next audited frame refuses it: the node goes on with
    openvino, says so in a WARN line, in resolved_backend and in /diagnostics, and keeps publishing."""
    from benchmarks.common import sample_frames
    from monopcc.inference import engine as engine_module
    context, add = graph
    node = add(_depth_node(context, bundled_model_path(), backend="openvino-int8", input_width=160,
                           input_height=128, diagnostics_period=0.2))
    assert node.get_parameter("resolved_backend").value == "openvino-int8" and node.engine.audit is not None
    client = add(rclpy.create_node("camera", context=context))
    images = client.create_publisher(Image, "image", 10)
    statuses, depth = [], []
    client.create_subscription(DiagnosticArray, "/diagnostics", lambda m: statuses.extend(m.status), 10)
    client.create_subscription(Image, "depth/image_rect", depth.append, 10)
    assert wait_for(lambda: images.get_subscription_count() and node.depth_pub.get_subscription_count(), 10.0)
    first = engine_module.AUDIT_FIRST_FRAMES
    frames = sample_frames(SAMPLE_BAG, first + 2)
    for second, rgb in enumerate(frames, start=1):
        if second == first + 1:
            assert node.engine.backend == "openvino-int8" and node.engine.audit.accepted, node.engine.audit
            assert re.search(r"INFO.*openvino-int8 audit against openvino.*of 8 audited \(accepted\)",
                             capfd.readouterr().err)
            monkeypatch.setattr(engine_module, "PARITY_MAX_ABS_REL", 1e-5)
            monkeypatch.setattr(engine_module, "AUDIT_EVERY", 2)
        msg = Image(height=rgb.shape[0], width=rgb.shape[1], encoding="rgb8", step=3 * rgb.shape[1],
                    data=rgb.tobytes())
        msg.header.stamp.sec, msg.header.frame_id = second, "cam"
        images.publish(msg)
        assert wait_for(lambda: node.stats.processed == second, 20.0), node.stats.summary()
    assert node.engine.backend == "openvino" == node.get_parameter("resolved_backend").value
    assert node.engine.audit.frames == first + 1 and node.engine.audit.fell_back_to == "openvino"
    assert wait_for(lambda: len(depth) == len(frames), 10.0)
    assert wait_for(lambda: statuses and "fell back to openvino" in
                    diagnostics.status_values(statuses[-1]).get("backend audit", ""), 10.0)
    assert diagnostics.status_values(statuses[-1])["backend"] == "openvino"
    assert re.search(r"WARN.*openvino-int8 audit against openvino.*fell back to openvino", capfd.readouterr().err)


def _transform_matrix(transform) -> np.ndarray:
    """geometry_msgs/Transform → (4, 4)."""
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    r, t = transform.rotation, transform.translation
    T[:3, :3], T[:3, 3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix(), (t.x, t.y, t.z)
    return T


def test_outputs_points_colored_odom_tf_and_reset(graph, random_model, tf2_msgs):
    """Points, the colour preview and camera_info at the output size; odometry, and on /tf the same pose
    odom → the image's frame at the image's stamps; ~/reset_odom restarts both at the identity."""
    context, add = graph
    node = add(_depth_node(context, random_model, output_width=32, output_height=24, pose_scale=2.0))
    client = add(rclpy.create_node("viewer", context=context))
    images = client.create_publisher(Image, "image", 10)
    got = {"points": [], "colored": [], "odom": [], "info": [], "tf": []}
    client.create_subscription(tf2_msgs, "/tf", lambda m: got["tf"].extend(m.transforms), 10)
    client.create_subscription(PointCloud2, "points", got["points"].append, 10)
    client.create_subscription(Image, "depth/colored", got["colored"].append, 10)
    client.create_subscription(CameraInfo, "depth/camera_info", got["info"].append, 10)
    from nav_msgs.msg import Odometry
    client.create_subscription(Odometry, "odom", got["odom"].append, 10)
    reset = client.create_client(Trigger, "/depth_node/reset_odom")  # the node's own: ~/reset_odom
    assert wait_for(lambda: images.get_subscription_count() and node.points_pub.get_subscription_count()
                 and node.colored_pub.get_subscription_count() and node.odom_pub.get_subscription_count(), 10.0)
    for second in (1, 2, 3):
        images.publish(rgb8_image(stamp_sec=second))
        assert wait_for(lambda: len(got["odom"]) == second, 10.0)
    assert wait_for(lambda: len(got["points"]) == 3 and len(got["colored"]) == 3, 5.0)
    cloud = got["points"][-1]
    assert (cloud.height, cloud.width, [f.name for f in cloud.fields]) == (24, 32, ["x", "y", "z", "rgb"])
    assert (got["colored"][-1].encoding, got["colored"][-1].width) == ("bgr8", 32)
    info = got["info"][-1]
    np.testing.assert_allclose(np.asarray(info.k).reshape(3, 3)[0], [0.82 * 32, 0, 16])
    assert pose_from_odometry(got["odom"][0]) == pytest.approx(np.eye(4))
    moved = pose_from_odometry(got["odom"][-1])
    assert not np.allclose(moved, np.eye(4))

    assert reset.wait_for_service(timeout_sec=10.0)
    future = reset.call_async(Trigger.Request())
    assert wait_for(future.done, 10.0) and future.result().success
    images.publish(rgb8_image(stamp_sec=4))
    assert wait_for(lambda: len(got["odom"]) == 4 and len(got["tf"]) == 4, 10.0)
    assert pose_from_odometry(got["odom"][-1]) == pytest.approx(np.eye(4))
    for odom, tf in zip(got["odom"], got["tf"]):
        assert (tf.header.stamp, tf.header.frame_id, tf.child_frame_id) == (odom.header.stamp, "odom", "cam")
        np.testing.assert_allclose(_transform_matrix(tf.transform), pose_from_odometry(odom), atol=1e-12)
    assert [tf.header.stamp.sec for tf in got["tf"]] == [1, 2, 3, 4]


def test_odometry_is_in_the_model_s_metres_times_pose_scale(graph, tmp_path):
    """The same networks stored with metric_scale 1 and 2.5: the second node's odometry moves 2.5 × 0.4 as far."""
    from nav_msgs.msg import Odometry
    from random_model import random_model_file
    context, add = graph
    client = add(rclpy.create_node("viewer", context=context))
    translations = []
    for name, metric_scale, pose_scale in (("unit", 1.0, 1.0), ("scaled", 2.5, 0.4)):
        model = random_model_file(tmp_path / f"{name}.pt", width=16, metric_scale=metric_scale)
        node = add(_depth_node(context, model, remap=[("image", f"{name}/image"), ("odom", f"{name}/odom")],
                               pose_scale=pose_scale))
        images = client.create_publisher(Image, f"{name}/image", 10)
        odom = []
        client.create_subscription(Odometry, f"{name}/odom", odom.append, 10)
        assert wait_for(lambda: images.get_subscription_count() and node.odom_pub.get_subscription_count(), 10.0)
        for second in (1, 2):
            images.publish(rgb8_image(stamp_sec=second))
            assert wait_for(lambda: len(odom) == second, 10.0)
        translations.append(pose_from_odometry(odom[-1])[:3, 3])
    assert np.linalg.norm(translations[0]) > 1e-6
    np.testing.assert_allclose(translations[1], translations[0] * 2.5 * 0.4, rtol=1e-4, atol=1e-9)


def test_parameters_are_validated_with_reasons(graph, random_model):
    context, add = graph
    node = add(_depth_node(context, random_model))
    results = node.set_parameters([Parameter("pose_scale", value=-1.0)])
    assert not results[0].successful
    # a pair set in one request is checked as a pair; one at a time (ros2 param set/load) never depends on order
    result = node.set_parameters_atomically([Parameter("min_depth", value=3.0), Parameter("max_depth", value=2.5)])
    assert not result.successful and "below max_depth" in result.reason and node.get_parameter("max_depth").value == 0.0
    first, second = node.set_parameters([Parameter("max_depth", value=1.0), Parameter("min_depth", value=2.0)])
    assert first.successful and second.successful
    result = node.set_parameters([Parameter("intrinsics", value=[0.8, 1.0, 0.5])])[0]
    assert not result.successful and "four positive numbers" in result.reason
    result = node.set_parameters([Parameter("model", value="/elsewhere.pt")])[0]
    assert not result.successful and "read-only" in result.reason
    assert node.set_parameters([Parameter("model", value=str(random_model))])[0].successful  # unchanged: accepted
    result = node.set_parameters([Parameter("resolved_backend", value="onnx")])[0]
    assert not result.successful and "read-only" in result.reason
    assert node.get_parameter("resolved_backend").value == "fp32" == node.engine.backend
    assert node.get_parameter("resolved_device").value == "cpu"
    assert node.set_parameters([Parameter("max_rate", value=15.0)])[0].successful
    assert node.get_parameter("max_rate").value == 15.0
    with pytest.raises(ValueError, match="input_width and input_height"):
        _depth_node(context, random_model, input_width=320)
    with pytest.raises(ValueError, match="backend must be one of"):
        _depth_node(context, random_model, backend="tpu")
    with pytest.raises(ValueError, match="model file not found"):
        _depth_node(context, "/nonexistent/model.pt")
    # a `ros2 param dump` used as a params file carries the reported ones: ignored, not an error
    dumped = add(_depth_node(context, random_model, resolved_device="cuda", resolved_backend="onnx"))
    assert (dumped.get_parameter("resolved_device").value, dumped.get_parameter("resolved_backend").value) == \
        ("cpu", "fp32")


def test_config_files_document_every_parameter_with_its_default():
    """depth_node_startup.yaml holds the start-up parameters, depth_node.yaml the live ones, which a running
    node takes (`ros2 param load`); together, every parameter with its default."""
    import yaml
    from monopcc_ros.depth_node import PARAMETERS, STARTUP

    def values(name):
        return yaml.safe_load((REPO / "config" / name).read_text())["/**"]["ros__parameters"]

    startup, live = values("depth_node_startup.yaml"), values("depth_node.yaml")
    assert list(startup) == list(STARTUP) and not set(live) & set(STARTUP)
    assert {**startup, **live} == {name: default for name, (default, _, _) in PARAMETERS.items()}


def test_node_process_stops_cleanly_on_sigterm(random_model, ros_domain):
    import os
    import subprocess
    import sys
    process = subprocess.Popen([sys.executable, "-m", "monopcc_ros.depth_node", "--ros-args", "-p",
                                f"model:={random_model}", "-p", "backend:=fp32"], cwd=REPO, env=dict(os.environ),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    probe = rclpy.create_node("probe", context=context)
    try:
        reset = probe.create_client(Trigger, "/depth_node/reset_odom")
        assert reset.wait_for_service(timeout_sec=60.0), "depth_node did not come up"
        signalled = time.monotonic()
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=15)
        stopped_in = time.monotonic() - signalled
    finally:
        probe.destroy_node()  # before its context goes: a node collected after rclpy's shutdown can crash the process
        rclpy.try_shutdown(context=context)
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output
    assert "frames in 0, out 0" in output
    print(f"depth_node stopped {stopped_in:.2f} s after SIGTERM")


@pytest.mark.parametrize("after_s", [0.3, 1.5, 4.0])
def test_ctrl_c_while_the_executable_starts_exits_0_without_a_traceback(random_model, ros_domain, after_s):
    """SIGINT at 0.3 s (Python and rclpy loading), 1.5 s (torch) and 4 s (the engine, or already spinning), to
    the executable that `ros2 run` starts: status 0, no traceback."""
    import subprocess
    from ament_index_python.packages import get_package_prefix
    executable = Path(get_package_prefix("monopcc_ros")) / "lib" / "monopcc_ros" / "depth_node"
    process = subprocess.Popen([str(executable), "--ros-args", "-p", f"model:={random_model}", "-p", "backend:=fp32"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(after_s)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 0 and "Traceback" not in output and "KeyboardInterrupt" not in output, output


def test_busy_node_exits_0_when_a_second_sigint_lands_while_it_stops(ros_domain, tmp_path):
    """Ctrl-C under `ros2 launch`: the node gets the terminal's SIGINT, then the one launch forwards, while it
    finishes the frame in hand (a large network input: about a second a frame). The installed node, fed by
    the installed player, exits 0 with the frame published and no traceback."""
    from monopcc_ros.demo import Process, executable
    model = random_model_file(tmp_path / "slow.pt", input_height=256, input_width=352)
    commands = {name: executable(name) for name in ("depth_node", "bag_play")}
    assert all(len(c) == 1 for c in commands.values()), commands  # the installed executables (make install)
    node = Process("depth_node", commands["depth_node"] + [
        "--ros-args", "-p", f"model:={model}", "-p", "backend:=fp32", "-p", "image_transport:=compressed",
        "-r", "image:=/endoscope/image_raw", "-r", f"camera_info:={CAMERA_INFO_TOPIC}"], tmp_path)
    player = Process("bag_play", commands["bag_play"] + [str(SAMPLE_BAG), "--loop"], tmp_path)
    context = rclpy.Context()
    rclpy.init(context=context)
    listener = rclpy.create_node("listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    try:
        arrivals = []
        listener.create_subscription(Image, "/depth/image_rect", lambda _: arrivals.append(time.monotonic()), 10)
        executor.add_node(listener)
        deadline = time.monotonic() + 120.0
        while len(arrivals) < 2 and time.monotonic() < deadline and node.running():
            executor.spin_once(timeout_sec=0.05)
        assert len(arrivals) == 2, node.tail()
        # frames keep coming (30 Hz against a frame time of a few hundred ms): the worker took the next one
        # as it published the second; a fifth of a frame time later it is surely in the middle of it
        fifth = 0.2 * (arrivals[1] - arrivals[0])
        time.sleep(fifth)
        node.popen.send_signal(signal.SIGINT)  # the terminal's
        time.sleep(min(0.1, fifth))
        assert node.running(), node.tail()  # still stopping: the frame in hand
        node.popen.send_signal(signal.SIGINT)  # launch's
        status = node.popen.wait(timeout=60.0)
    finally:
        node.stop()
        player.stop()
        executor.shutdown()
        listener.destroy_node()
        rclpy.try_shutdown(context=context)
    output = node.log_path.read_text()
    assert status == 0, output[-3000:]
    assert "Traceback" not in output and "terminate called" not in output, output[-3000:]
    assert "Failed to publish" not in output and "[ERROR]" not in output, output[-3000:]
    out = re.search(r"frames in \d+, out (\d+)", output)
    assert out and int(out.group(1)) >= 3, output[-3000:]  # the frame in hand was published


def test_demo_tells_a_steady_input_from_a_burst_after_the_player_fell_behind():
    from monopcc_ros.demo import _input_pace
    assert _input_pace(33.3, 40.0) == "steady input"
    assert "player fell behind" in _input_pace(33.3, 363.1)
    assert "no input frame" in _input_pace(None, None)


def test_demo_runs_player_node_and_recorder_as_processes_and_scores_the_recording(ros_domain, tmp_path, capsys):
    import json
    from monopcc_ros.demo import main as demo
    model = random_model_file(tmp_path / "random_lite16.pt", width=16)
    out = tmp_path / "demo"
    assert demo(["--out", str(out), "--model", str(model), "--rate", "1.0", "--backend", "fp32"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    with BagReader(out / "output_bag") as bag:
        assert bag.message_count("/depth/image_rect") == summary["frames_out"] > 0
        assert bag.message_count("/diagnostics") > 0
        arrivals = {topic: [t for _, t, _ in bag.raw_messages([topic])] for topic in ("/diagnostics", "/depth/image_rect")}
    # the pre-roll: the node's first messages to the recorder (its 1 Hz /diagnostics) went out seconds before
    # its first depth image, so their first exchanges fell outside the timed frames
    assert summary["preroll_s"] == 3.0
    assert arrivals["/depth/image_rect"][0] - arrivals["/diagnostics"][0] > 2e9, arrivals
    # three processes, each with its own log: the player, the node (its final summary) and the recorder
    logs = {name: (out / "logs" / f"{name}.log").read_text() for name in ("bag_play", "depth_node", "bag_record")}
    assert "published 200 messages" in logs["bag_play"] and "/clock" in logs["bag_play"]
    # the node's own final totals: at least what its last 1 Hz diagnostics reported and what was recorded
    totals = re.findall(r"frames in (\d+), out (\d+)", logs["depth_node"])
    assert totals, logs["depth_node"]
    frames_in, frames_out = (int(v) for v in totals[-1])
    assert frames_in >= summary["frames_in"] and summary["frames_out"] <= frames_out <= frames_in
    assert f"/depth/image_rect {summary['frames_out']}" in logs["bag_record"]
    assert len(list((out / "frames").glob("*.png"))) == summary["frames_out"]
    assert (out / "preview.mp4").stat().st_size > 0 and (out / "trajectory.png").stat().st_size > 0
    assert summary["frames_in_bag"] == 100 and summary["frames_in"] >= summary["frames_out"] + summary["dropped"]
    # the demo's own subscriber saw the player's pace: the bag's 30 Hz, and no gap shorter than the typical one
    assert 25 < summary["input_gap_ms_median"] < 45 and summary["input_gap_ms_max"] >= summary["input_gap_ms_median"]
    # a small model in its own process keeps up with most frames even on a loaded machine (in one
    # process with the player and the recorder, the bundled model's node lost 70 % of them)
    assert summary["processed_share"] >= 0.5, summary
    assert 0 < summary["abs_rel_median_scaled"] < 10 and summary["latency_ms_p95"] >= summary["latency_ms_median"]
    assert summary["stamp_age_ms_median"] is not None and abs(summary["stamp_age_ms_median"]) < 1000  # sim time
    printed = capsys.readouterr().out
    assert "frames processed" in printed and "receive→publish median / p95" in printed and "pictures:" in printed
    assert "gap between input frames, median / longest" in printed
    assert summary["odometry_path_ratio"] > 0 and "odometry path ÷ true path" in printed
    # what benchmarks/probes/demo_runs.py reads of a run; the images the recording lacks against the node's own total
    from benchmarks.probes.demo_runs import read_run
    row = read_run(out)
    assert row["preroll"] == 3.0 and row["processed"] == summary["processed_share"]
    assert row["met"] == (summary["processed_share"] >= 0.95 and summary["latency_ms_p95"] <= 60)
    assert row["player_late_ms"] >= 0 and row["never_reached_node"] == 100 - summary["frames_in"]
    assert row["recording_lacks"] == frames_out - summary["frames_out"]
