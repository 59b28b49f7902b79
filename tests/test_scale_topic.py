"""depth_node's `scale_topic` on a real rclpy graph on loopback: the metric scale measured from the sample
bag's odometry, the fallbacks when the poses fall silent or stop moving, and poses that are refused."""
import numpy as np
import pytest
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, PointCloud2

from monopcc.data.bag import CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC, ODOM_GT_TOPIC
from monopcc.evaluation.metrics import evaluate_depth_map
from monopcc.inference.model_file import atomic_torch_save, bundled_model_path, read_model_file
from monopcc.messages import pose_from_odometry, stamp_to_ns
from monopcc_ros import diagnostics
from monopcc_ros.bag_play import BagPlayer
from random_model import random_model_file
from ros_graph import rgb8_image, wait_for
from test_depth_node import SAMPLE_BAG, _depth_node, _settled, sample_bag_truth

MISCALIBRATION = 3.0  # the bundled model stored at this many times its calibrated scale


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
    return random_model_file(tmp_path_factory.mktemp("model") / "random_lite.pt", weights_dtype=torch.float16)


def _odometry(second: int, z: float, frame: str = "odom", child: str = "cam") -> Odometry:
    msg = Odometry(child_frame_id=child)
    msg.header.stamp.sec, msg.header.frame_id = second, frame
    msg.pose.pose.position.z, msg.pose.pose.orientation.w = z, 1.0
    return msg


def _statuses(client):
    statuses = []
    client.create_subscription(DiagnosticArray, "/diagnostics",
                               lambda m: statuses.extend(diagnostics.status_values(s) | {"message": s.message,
                                                                                        "level": diagnostics.LEVEL_NAMES[s.level]}
                                                         for s in m.status), 10)
    return statuses


def _robot(graph, model):
    """depth_node on `model` with scale_topic /robot/camera_odom, and a robot node publishing images and those
    poses: (node, robot node, the diagnostics it receives, image publisher, pose publisher)."""
    context, add = graph
    node = add(_depth_node(context, model, scale_topic="/robot/camera_odom", scale_method="posenet",
                           diagnostics_period=0.2))
    client = add(rclpy.create_node("robot", context=context))
    statuses = _statuses(client)
    images = client.create_publisher(Image, "image", 10)
    poses = client.create_publisher(Odometry, "/robot/camera_odom", 10)
    assert wait_for(lambda: images.get_subscription_count() and poses.get_subscription_count(), 10.0)
    return node, client, statuses, images, poses


def _miscalibrated_bundled_model(path):
    """The bundled model's file with its stored scale (and the limits in metres that go with it) × MISCALIBRATION."""
    payload = read_model_file(bundled_model_path())
    for key in ("metric_scale", "min_depth_m", "max_depth_m"):
        if key in payload:
            payload[key] *= MISCALIBRATION
    atomic_torch_save(payload, path)
    return path, payload["metric_scale"]


@pytest.mark.parametrize("method, window, depth_bound, odom_bounds", [
    ("triangulation", 3, 1.15, (0.7, 1.25)), ("posenet", 20, 1.5, (0.9, 1.1))])
def test_scale_from_the_bag_s_odometry_makes_depth_points_and_odom_metric(graph, tmp_path, method, window,
                                                                         depth_bound, odom_bounds):
    """The bundled model stored at 3× its scale, the sample bag played with its ground-truth odometry on
    scale_topic: from frame 30 on, the published depth's median ratio to the ground truth and the published
    odometry's path length ÷ the true one lie within the bounds (at the stored scale both are about 3 or 1/3).
    With triangulation the scale follows the depth's own, frame by frame (its bound is tight; the odometry
    then carries the PoseNet's own path error, which grows when a loaded CPU drops frames and the PoseNet
    sees longer steps: 0.87 and 0.74 in two runs on 2 cores beside two training runs); with posenet it
    follows the PoseNet's path over 30 frames (its odometry's bound is tight; the depth's scale drifts from
    the PoseNet's, see benchmarks/metric_scale.py).
    The points are the depth's."""
    context, add = graph
    model, stored = _miscalibrated_bundled_model(tmp_path / "miscalibrated.pt")
    node = add(_depth_node(context, model, remap=[("image", "/endoscope/image_raw"),
                                                  ("camera_info", CAMERA_INFO_TOPIC)],
                           image_transport="compressed", scale_topic=ODOM_GT_TOPIC, scale_method=method,
                           diagnostics_period=0.5))
    client = add(rclpy.create_node("viewer", context=context))
    statuses = _statuses(client)
    depth, odom, points = {}, {}, {}
    client.create_subscription(Image, "/depth/image_rect", lambda m: depth.update({stamp_to_ns(m.header.stamp): m}), 200)
    client.create_subscription(Odometry, "/odom", lambda m: odom.update({stamp_to_ns(m.header.stamp): m}), 200)
    client.create_subscription(PointCloud2, "/points", lambda m: points.update({stamp_to_ns(m.header.stamp): m}), 200)
    player = BagPlayer(rclpy.create_node("player", context=context), SAMPLE_BAG, rate=0.15,
                       topics=[COMPRESSED_IMAGE_TOPIC, CAMERA_INFO_TOPIC, ODOM_GT_TOPIC])
    assert player.wait_for_subscribers(10.0)
    assert wait_for(lambda: all(p.get_subscription_count() for p in (node.depth_pub, node.odom_pub, node.points_pub)),
                    10.0)
    player.play()
    stats = node.stats
    assert _settled(lambda: (stats.received, len(depth), len(odom)) if stats.accounted() else None, 1.0, 30.0)
    player.close()

    stamps, gt_depth, gt_pose = sample_bag_truth()
    late = [s for s in sorted(depth) if s >= stamps[30]]
    assert len(late) >= 20, stats.summary()
    ratios = [evaluate_depth_map(gt_depth[s], np.frombuffer(depth[s].data, "<f4").reshape(depth[s].height, -1))[1]
              for s in late]
    depth_ratio = float(np.median(ratios))

    def path(poses):
        return sum(np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(poses, poses[1:]))
    odom_ratio = path([pose_from_odometry(odom[s]) for s in late]) / path([gt_pose[s] for s in late])
    last = statuses[-1]
    print(f"stored {stored:.4g} m per unit, measured {last['scale (m per model unit)']}; from frame 30: true/published "
          f"depth (median) {depth_ratio:.3f}, published/true path length {odom_ratio:.3f}; {stats.summary()}")
    assert last["scale source"] == "estimated" and int(last["scale frames used"]) >= window, last
    assert odom_bounds[0] < odom_ratio < odom_bounds[1] and 1 / depth_bound < depth_ratio < depth_bound
    stamp = max(set(points) & set(depth))
    cloud = np.frombuffer(points[stamp].data, "<f4").reshape(-1, points[stamp].point_step // 4)
    np.testing.assert_array_equal(cloud[:, 2], np.frombuffer(depth[stamp].data, "<f4"))  # z


def test_a_still_or_silent_scale_topic_falls_back_to_the_last_good_then_the_stored_scale(graph, random_model, capfd):
    """Stored before any pose; estimated once 5 moving frames match; the last good one while the camera stands
    and while the topic is silent; stored again when a new sequence starts. /diagnostics reports each, the log
    each change once."""
    node, client, statuses, images, poses = _robot(graph, random_model)

    def frame(second, z=None):
        if z is not None:
            accepted = len(node.scale.estimator.pose_stamps)
            poses.publish(_odometry(second, z))
            assert wait_for(lambda: len(node.scale.estimator.pose_stamps) > accepted, 10.0)
        processed = node.stats.processed
        images.publish(rgb8_image(stamp_sec=second))
        assert wait_for(lambda: node.stats.processed > processed, 10.0)
        return node.scale_estimate

    def reported(source, values=()):
        values = {"scale source": source, **dict(values)}
        return wait_for(lambda: statuses and all(statuses[-1][k] == v for k, v in values.items()), 10.0)

    stored = frame(1)
    assert stored.source == "stored" and stored.value == node.engine.metres_per_depth
    assert reported("stored", {"scale topic": "/robot/camera_odom"})
    for second in range(2, 10):  # 1 mm a frame
        estimate = frame(second, z=1e-3 * second)
    assert (estimate.source, estimate.frames_used) == ("estimated", 7)  # motions 2→3 … 8→9
    assert reported("estimated", {"scale frames used": "7"})
    assert float(statuses[-1]["scale (m per model unit)"]) == pytest.approx(estimate.value, rel=1e-5)
    for second in range(10, 14):  # the camera stands: no ratio after 9, older than scale_max_age (2 s) at 12
        still = frame(second, z=9e-3)
    assert (still.source, still.value, still.age_s) == ("last good", estimate.value, 4.0)
    assert reported("last good", {"scale age (s)": "4.00"})
    for second in range(14, 17):  # the topic falls silent
        silent = frame(second)
    assert (silent.source, silent.value) == ("last good", estimate.value)
    assert frame(1).source == "stored"  # the stamps start again: a new sequence
    assert reported("stored")
    log = capfd.readouterr().err
    assert log.count("estimated, ") == 1 and log.count("holding the last good") == 1, log
    assert log.count("none measured yet") == 1, log


def test_poses_in_another_frame_or_with_bad_stamps_are_refused_and_the_node_runs_on(graph, random_model, capfd):
    node, client, statuses, images, poses = _robot(graph, random_model)
    images.publish(rgb8_image(stamp_sec=1))
    assert wait_for(lambda: node.stats.processed == 1, 10.0)

    def send(msg):
        """Why the node refused `msg`, or None when it took it."""
        before = node.problems.counts["scale_pose"], len(node.scale.estimator.pose_stamps)
        poses.publish(msg)
        assert wait_for(lambda: (node.problems.counts["scale_pose"], len(node.scale.estimator.pose_stamps)) != before, 10.0)
        return node.scale.refusal

    def warned(text):
        return wait_for(lambda: statuses and text in statuses[-1]["message"], 10.0) and statuses[-1]["level"] != "OK"

    refusal = send(_odometry(2, 0.0, child="tool0"))
    assert refusal.startswith("child_frame_id 'tool0' is not the camera's frame 'cam'")
    assert warned(f"scale_topic /robot/camera_odom: poses refused ({refusal})")
    assert send(_odometry(0, 0.0)).startswith("zero stamp")
    assert send(_odometry(3, 0.0)) is None  # taken: "odom" is the fixed frame from now on
    assert wait_for(lambda: "poses refused" not in statuses[-1]["message"], 10.0)
    assert "changed from 'odom' to 'world'" in send(_odometry(4, 0.0, frame="world"))
    assert "increasing stamps" in send(_odometry(2, 0.0))
    nan = _odometry(5, 0.0)
    nan.pose.pose.position.x = float("nan")
    assert "finite" in send(nan)
    zero = _odometry(6, 0.0)
    zero.pose.pose.orientation.w = 0.0
    assert "quaternion" in send(zero)
    assert wait_for(lambda: statuses[-1]["refused scale poses"] == "6", 10.0) and statuses[-1]["scale source"] == "stored"
    images.publish(rgb8_image(stamp_sec=7))
    assert wait_for(lambda: node.stats.processed == 2, 10.0) and node._worker.is_alive()
    log = capfd.readouterr().err
    assert "scale_pose: refused a pose on /robot/camera_odom: child_frame_id 'tool0'" in log
    assert log.count("scale_pose: refused") < 6  # rate-limited

    # the type comes from scale_topic_type: Odometry published (by another process) where PoseStamped is expected
    other = rclpy.Context()
    rclpy.init(context=other)
    robot = rclpy.create_node("other_robot", context=other)
    try:
        robot.create_publisher(Odometry, "/robot/camera_odometry", 10)
        assert node.set_parameters_atomically([Parameter("scale_topic", value="/robot/camera_odometry"),
                                               Parameter("scale_topic_type", value="pose_stamped")]).successful
        assert wait_for(lambda: "is published as nav_msgs/msg/Odometry, not geometry_msgs/msg/PoseStamped"
                        in statuses[-1]["message"], 10.0), statuses[-1]
    finally:
        robot.destroy_node()
        rclpy.try_shutdown(context=other)
    stamped = client.create_publisher(PoseStamped, "/robot/camera_pose", 10)
    assert node.set_parameters([Parameter("scale_topic", value="/robot/camera_pose")])[0].successful
    assert wait_for(lambda: stamped.get_subscription_count() == 1, 10.0)
    pose = PoseStamped()
    pose.header.stamp.sec, pose.header.frame_id, pose.pose.orientation.w = 8, "world", 1.0
    stamped.publish(pose)
    assert wait_for(lambda: node.scale.estimator.pose_stamps == [8 * 10**9], 10.0)
    for name, value, reason in (("scale_topic_type", "twist", "scale_topic_type must be one of odometry, pose_stamped"),
                                ("scale_topic", "bad topic", "scale_topic: Invalid topic name"),
                                ("scale_method", "imu", "scale_method must be one of triangulation, posenet"),
                                ("scale_window", -1, "")):
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and reason in result.reason, result.reason
