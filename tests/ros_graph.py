"""A real rclpy graph for tests: its own context, an executor spinning in a background thread; and waiting
for a condition that the graph makes true."""
import contextlib
import threading
import time

import rclpy


@contextlib.contextmanager
def spinning_graph(make_executor):
    """Yields (context, add): `add(node)` puts a node on the executor and returns it. On exit every node
    that has a `stop()` (depth_node's worker) is stopped, then the executor and the context shut down."""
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
        rclpy.try_shutdown(context=context)


def wait_for(condition, timeout: float, poll: float = 0.01) -> bool:
    """Poll `condition()` every `poll` seconds until it is true or `timeout` seconds pass; its last value."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(poll)
    return bool(condition())
