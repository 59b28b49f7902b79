"""`ros2 run monopcc_ros bag_record OUT --topics …`: record ROS topics into a rosbag2 bag (sqlite3 or mcap).

Subscriptions take the serialised bytes as they arrive and write them unchanged with `rosbags`, stamped
with the receive time (as `ros2 bag record` does). SIGINT or SIGTERM stops recording and the bag is
closed properly (index and metadata.yaml written), so it is always readable afterwards.
"""
from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosbags.rosbag2 import Writer

from monopcc.data.bag import STORAGES, TYPESTORE
from monopcc_ros.bag_play import message_class
from monopcc_ros.signals import StopRequest


def subscriber_qos(node: Node, topic: str) -> QoSProfile:
    """Best effort when a known publisher offers only that (a reliable reader would not match it), else
    reliable, the ROS default, which is also what topics whose publishers are not discovered yet get."""
    publishers = node.get_publishers_info_by_topic(topic)
    reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)


class BagRecorder:
    """Subscribes on `node` to `topics` and writes every message into a new bag at `path`.

    `types` maps topic → "pkg/msg/Type"; topics without one are looked up on the graph (`discover`).
    Thread-safe: `close()` may be called from any thread, after which callbacks write nothing.
    """

    def __init__(self, node: Node, path: str | Path, topics: list[str], *, storage: str = "mcap",
                 types: dict[str, str] | None = None):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        if not topics:
            raise ValueError("no topics to record")
        self.node, self.path = node, Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag {self.path} already exists")
        self.topics = [node.resolve_topic_name(t) for t in topics]
        self.types = {node.resolve_topic_name(t): kind for t, kind in (types or {}).items()}
        self.counts = {t: 0 for t in self.topics}
        self._lock = threading.Lock()
        self._writer = Writer(self.path, version=9, storage_plugin=STORAGES[storage])
        self._writer.open()
        self._connections = {}
        self._subscriptions = []
        for topic in self.topics:
            if topic in self.types:
                self._subscribe(topic, self.types[topic])

    def discover(self, timeout: float) -> list[str]:
        """Wait up to `timeout` s for publishers of the topics without a known type; returns those still missing."""
        deadline = time.monotonic() + timeout
        while True:
            graph = dict(self.node.get_topic_names_and_types())
            for topic in self.missing():
                if graph.get(topic):
                    self._subscribe(topic, graph[topic][0])
            if not self.missing() or time.monotonic() >= deadline:
                return self.missing()
            time.sleep(0.02)

    def missing(self) -> list[str]:
        """Topics not yet subscribed (type unknown so far)."""
        return [t for t in self.topics if t not in self._connections]

    def _subscribe(self, topic: str, msgtype: str) -> None:
        with self._lock:
            self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE)
        qos = subscriber_qos(self.node, topic)
        self._subscriptions.append(self.node.create_subscription(
            message_class(msgtype), topic, lambda data, topic=topic: self._write(topic, data), qos, raw=True))

    def _write(self, topic: str, data: bytes) -> None:
        stamp = self.node.get_clock().now().nanoseconds
        with self._lock:
            if self._writer is None:
                return
            self._writer.write(self._connections[topic], stamp, data)
            self.counts[topic] += 1

    def close(self) -> None:
        """Stop writing and finish the bag (idempotent)."""
        with self._lock:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
        for subscription in self._subscriptions:
            self.node.destroy_subscription(subscription)
        self._subscriptions.clear()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bag_record", description=__doc__.splitlines()[0])
    parser.add_argument("output", help="bag directory to create (must not exist)")
    parser.add_argument("--topics", nargs="+", required=True, help="topics to record")
    parser.add_argument("--storage", "-s", choices=sorted(STORAGES), default="mcap", help="bag format (default mcap)")
    parser.add_argument("--discovery-timeout", type=float, default=10.0, metavar="SECONDS",
                        help="how long to wait for the topics' publishers before giving up on them (default 10)")
    parser.add_argument("--duration", "-d", type=float, default=0.0, metavar="SECONDS",
                        help="stop after this long (default: until SIGINT/SIGTERM)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop = StopRequest()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("bag_record")
    log = rclpy.logging.get_logger("bag_record")  # not the node's: the last line comes after the node is gone
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    recorder, status = None, 0
    try:
        recorder = BagRecorder(node, args.output, args.topics, storage=args.storage)
        missing = recorder.discover(args.discovery_timeout)
        if missing:
            log.warning(f"no publisher found for {', '.join(missing)} within {args.discovery_timeout} s; "
                        "not recording them")
        log.info(f"recording {', '.join(t for t in recorder.topics if t not in missing)} into {recorder.path}")
        deadline = time.monotonic() + args.duration if args.duration > 0 else None
        stop.spinning = True
        while not stop.requested and (deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:  # a signal before recording began
        pass
    except (ValueError, FileExistsError) as error:
        log.error(str(error))
        status = 2
    finally:
        if recorder is not None:
            recorder.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if recorder is not None:
        log.info(f"wrote {sum(recorder.counts.values())} messages to {recorder.path}: "
                 + ", ".join(f"{t} {n}" for t, n in recorder.counts.items()))
    return status


if __name__ == "__main__":
    raise SystemExit(main())
