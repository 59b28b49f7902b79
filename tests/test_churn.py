"""Subscribers to `depth/colored` and `points` come and go while depth_node runs on a real graph.

The colour preview and the point cloud cost time per frame, so the node makes them only while someone
listens: each appearing subscriber must start receiving, each leaving one must stop the work, and none
of the churn (including subscribers that vanish at once) may produce an error.
"""
import threading

import numpy as np
import pytest
import rclpy
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, PointCloud2

from monopcc_ros.depth_node import DepthNode
from ros_graph import wait_for
from random_model import random_model_file

TOPICS = {"depth/colored": Image, "points": PointCloud2}


@pytest.fixture
def model(tmp_path):
    return random_model_file(tmp_path / "random_lite.pt", input_width=64)


def test_output_work_follows_subscribers_coming_and_going(ros_domain, model):
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = MultiThreadedExecutor(num_threads=3, context=context)
    node = DepthNode(context=context, parameter_overrides=[
        Parameter("model", value=str(model)), Parameter("backend", value="fp32"),
        Parameter("summary_period", value=0.0), Parameter("publish_odom", value=False)])
    camera = rclpy.create_node("camera", context=context)
    viewer = rclpy.create_node("viewer", context=context)
    for n in (node, camera, viewer):
        executor.add_node(n)
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8).tobytes()
    images = camera.create_publisher(Image, "image", 10)
    frame = [0]

    def publish_frame():
        frame[0] += 1
        msg = Image(height=48, width=64, encoding="rgb8", step=192, data=rgb)
        msg.header.stamp.sec, msg.header.frame_id = frame[0], "cam"
        images.publish(msg)

    camera.create_timer(0.05, publish_frame)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    stats = node.stats
    publishers = {"depth/colored": node.colored_pub, "points": node.points_pub}
    try:
        assert wait_for(lambda: stats.processed >= 3, 20.0), node.summary()
        assert sum(stats.published.values()) == 0, stats.published  # nobody listens yet

        cycles = [("depth/colored",), ("points",), ("depth/colored", "points"), ("points",), ("depth/colored",)]
        for wanted in cycles:
            received = {topic: [] for topic in wanted}
            subscriptions = [viewer.create_subscription(TOPICS[t], t, received[t].append, 5) for t in wanted]
            assert wait_for(lambda: all(publishers[t].get_subscription_count() == 1 for t in wanted), 10.0)
            assert wait_for(lambda: all(len(r) >= 2 for r in received.values()), 20.0), (wanted, node.summary())
            for subscription in subscriptions:
                viewer.destroy_subscription(subscription)
            assert wait_for(lambda: all(p.get_subscription_count() == 0 for p in publishers.values()), 10.0)
            # a frame already past the subscriber check may still publish; after that, none
            settled_at = stats.processed
            assert wait_for(lambda: stats.processed >= settled_at + 1, 10.0)
            idle = dict(stats.published)
            assert wait_for(lambda: stats.processed >= settled_at + 4, 20.0), node.summary()
            assert stats.published == idle, (wanted, stats.published, idle)

        # subscribers that appear and vanish at once, faster than discovery settles
        for _ in range(20):
            for topic, kind in TOPICS.items():
                viewer.destroy_subscription(viewer.create_subscription(kind, topic, lambda msg: None, 5))
        processed = stats.processed
        assert wait_for(lambda: stats.processed >= processed + 3, 20.0), node.summary()

        assert stats.errors == 0 and node.problems.total() == 0, node.summary()
        assert node._worker.is_alive()
        assert stats.published["depth/colored"] >= 6 and stats.published["points"] >= 6, stats.published
        print(f"after {len(cycles)} subscribe/unsubscribe cycles and 40 instant ones: {node.summary()}, "
              f"published {dict(stats.published)}")
    finally:
        node.stop()
        executor.shutdown()
        rclpy.try_shutdown(context=context)
