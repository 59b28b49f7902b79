"""A real rclpy graph for tests: its own context, an executor spinning in a background thread; waiting for a
condition that the graph makes true; and a small valid image message to publish into it."""
import contextlib
import threading
import time

import numpy as np
import rclpy
from sensor_msgs.msg import Image


@contextlib.contextmanager
def spinning_graph(make_executor):
    """Yields (context, add): `add(node)` puts a node on the executor and returns it. On exit every node
    that has a `stop()` (depth_node's worker) is stopped, then the executor shuts down, every node is destroyed and
    the context shuts down (a node left to the garbage collector after its context can crash the process)."""
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = make_executor(context)
    thread = threading.Thread(target=executor.spin, daemon=True)
    nodes = []

    def add(node):
        nodes.append(node)
        executor.add_node(node)
        return node

    thread.start()
    try:
        yield context, add
    finally:
        for node in nodes:
            if hasattr(node, "stop"):
                node.stop()
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def wait_for(condition, timeout: float, poll: float = 0.01) -> bool:
    """Poll `condition()` every `poll` seconds until it is true or `timeout` seconds pass; its last value."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(poll)
    return bool(condition())


def rgb8_image(stamp_sec: int = 1, height: int = 48, width: int = 64) -> Image:
    """A sensor_msgs/Image rgb8 of seeded noise (the seed is the stamp), frame "cam", stamped `stamp_sec` s."""
    rgb = np.random.default_rng(stamp_sec).integers(0, 256, (height, width, 3), dtype=np.uint8)
    msg = Image(height=height, width=width, encoding="rgb8", step=width * 3, data=rgb.tobytes())
    msg.header.stamp.sec, msg.header.frame_id = stamp_sec, "cam"
    return msg
