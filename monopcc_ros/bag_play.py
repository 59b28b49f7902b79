"""`ros2 run monopcc_ros bag_play BAG`: publish a rosbag2 recording (sqlite3 or mcap) with rclpy.

Messages go out as the serialised bytes stored in the bag, so header stamps (and everything else) are
exactly as recorded; only the publishing time follows the recording's timing, scaled by `--rate`.
`--clock [HZ]` also publishes the bag's time on /clock (rosgraph_msgs/Clock, 40 Hz by default), as
`ros2 bag play --clock` does, for nodes started with `use_sim_time:=true`. `--delay SECONDS` waits before
each pass, as `ros2 bag play --delay` does, with /clock standing at the bag's start time meanwhile: every
subscriber has heard from the player before the first recorded message goes out. SIGINT and SIGTERM stop the
playback and exit with status 0.
"""
from __future__ import annotations

import argparse
import importlib
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from monopcc.data.bag import BagReader

NS = 1_000_000_000
PLAYER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)
DEFAULT_CLOCK_HZ = 40.0


def message_class(msgtype: str):
    """"sensor_msgs/msg/Image" → the rclpy class `sensor_msgs.msg.Image`; ValueError names what is missing."""
    package, kind, name = (msgtype.split("/") + ["", ""])[:3]
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError, ValueError) as error:
        raise ValueError(f"message type {msgtype!r} is not installed for rclpy ({error})") from error


def parse_remaps(remaps: list[str]) -> dict[str, str]:
    """["/a:=/b", …] → {"/a": "/b"}; ValueError for anything that is not OLD:=NEW."""
    mapping = {}
    for item in remaps:
        old, sep, new = item.partition(":=")
        if not sep or not old or not new:
            raise ValueError(f"remapping {item!r} is not OLD:=NEW")
        mapping[old] = new
    return mapping


@dataclass
class PlayStats:
    """What one `BagPlayer.play` call did: messages per output topic, passes over the bag, lateness."""

    published: dict[str, int] = field(default_factory=dict)
    passes: int = 0
    max_lateness_s: float = 0.0
    clock_ticks: int = 0
    interrupted: bool = False  # stopped by should_stop() or rclpy shutting down


class BagPlayer:
    """Publishers for a bag's topics on `node`; `play()` sends the messages with the recorded timing.

    rate: playback speed factor (2.0 = twice as fast); start_offset: seconds into the bag to begin;
    topics: which recorded topics to play (all when None); remap: recorded topic → published topic;
    clock_hz: publish the bag's time on /clock this often during playback (0: no /clock);
    delay: seconds to wait before each pass, /clock (if any) standing at the pass's start time meanwhile.
    """

    def __init__(self, node: Node, bag: str | Path, *, rate: float = 1.0, start_offset: float = 0.0,
                 loop: bool = False, topics: list[str] | None = None, remap: dict[str, str] | None = None,
                 qos: QoSProfile = PLAYER_QOS, clock_hz: float = 0.0, delay: float = 0.0):
        if not rate > 0:
            raise ValueError(f"rate must be positive, got {rate}")
        if start_offset < 0:
            raise ValueError(f"start offset must be ≥ 0 s, got {start_offset}")
        if not clock_hz >= 0:
            raise ValueError(f"clock rate must be ≥ 0 Hz, got {clock_hz}")
        if not delay >= 0:
            raise ValueError(f"delay must be ≥ 0 s, got {delay}")
        self.node, self.rate, self.loop, self.delay = node, float(rate), loop, float(delay)
        self.reader = BagReader(bag)
        self.topics = list(self.reader.topics) if not topics else [t for t in topics if self.reader.require(t)]
        self.remap = dict(remap or {})
        for old in self.remap:
            self.reader.require(old)
        messages = self.reader.raw_messages(self.topics)
        first = next(messages, None)
        messages.close()
        if first is None:
            raise ValueError(f"bag {self.reader.path} has no messages on {', '.join(self.topics)}")
        self.start_ns = first[1] + int(round(start_offset * NS))
        self.publishers = {topic: node.create_publisher(message_class(self.reader.topics[topic]),
                                                        self.remap.get(topic, topic), qos)
                           for topic in self.topics}
        self.clock_hz = float(clock_hz)
        self.clock_publisher = node.create_publisher(Clock, "/clock", CLOCK_QOS) if clock_hz > 0 else None
        # rclpy shuts the context down on SIGINT/SIGTERM: wake any wait at once
        self._shutdown = threading.Event()
        node.context.on_shutdown(self._shutdown.set)

    def close(self) -> None:
        """Release the bag (the publishers go with the node)."""
        self.reader.close()

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Block until every output topic has a subscriber (True), or `timeout` seconds pass (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and rclpy.ok(context=self.node.context):
            if all(p.get_subscription_count() > 0 for p in self.publishers.values()):
                return True
            time.sleep(0.01)
        return False

    def _running(self) -> bool:
        return not self._shutdown.is_set() and rclpy.ok(context=self.node.context)

    def _publish_clock(self, bag_ns: int, stats: PlayStats) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), NS)
        self.clock_publisher.publish(msg)
        stats.clock_ticks += 1

    def _wait_until(self, due: float, wall_start: float, stats: PlayStats) -> bool:
        """Sleep until the monotonic time `due`, publishing /clock on its own schedule meanwhile;
        False when rclpy shuts down."""
        while True:
            now = time.monotonic()
            wake = due
            if self.clock_publisher is not None:
                if now >= self._next_tick:
                    self._publish_clock(self.start_ns + max(now - wall_start, 0.0) * self.rate * NS, stats)
                    self._next_tick = max(self._next_tick + 1.0 / self.clock_hz, now)
                wake = min(due, self._next_tick)
            if now >= due:
                return self._running()
            if self._shutdown.wait(max(wake - now, 0.0)) or not self._running():
                return False

    def play(self, should_stop=lambda: False) -> PlayStats:
        """Publish until the bag ends (or forever with `loop`), `should_stop()` is true or rclpy shuts down
        (SIGINT, SIGTERM); the last two set `interrupted`."""
        stats = self.stats = PlayStats(published={self.publishers[t].topic_name: 0 for t in self.topics})
        while True:
            stats.passes += 1
            self._next_tick = time.monotonic()
            wall_start, played = self._next_tick + self.delay, 0
            for topic, timestamp, rawdata in self.reader.raw_messages(self.topics, start=self.start_ns):
                due = wall_start + (timestamp - self.start_ns) / NS / self.rate
                if should_stop() or not self._wait_until(due, wall_start, stats):
                    stats.interrupted = True
                    return stats
                stats.max_lateness_s = max(stats.max_lateness_s, time.monotonic() - due)
                publisher = self.publishers[topic]
                try:
                    publisher.publish(bytes(rawdata))
                except Exception:  # the context went away between the check and the publish
                    if self._running():
                        raise
                    stats.interrupted = True
                    return stats
                stats.published[publisher.topic_name] += 1
                played += 1
            if not self.loop or played == 0:
                return stats


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bag_play", description=__doc__.splitlines()[0])
    parser.add_argument("bag", help="rosbag2 directory (or its metadata.yaml / .mcap / .db3)")
    parser.add_argument("--rate", "-r", type=float, default=1.0, help="speed factor (default 1.0)")
    parser.add_argument("--start-offset", type=float, default=0.0, help="seconds into the bag to start")
    parser.add_argument("--loop", "-l", action="store_true", help="play again from the start offset when done")
    parser.add_argument("--topics", nargs="+", help="recorded topics to play (default: all)")
    parser.add_argument("--remap", "-m", nargs="+", default=[], metavar="OLD:=NEW",
                        help="publish a recorded topic under another name")
    parser.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="SECONDS",
                        help="first wait up to this long until every topic has a subscriber")
    parser.add_argument("--delay", "-d", type=float, default=0.0, metavar="SECONDS",
                        help="wait this long before each pass, /clock standing at the start time (default 0)")
    parser.add_argument("--clock", type=float, nargs="?", const=DEFAULT_CLOCK_HZ, default=0.0, metavar="HZ",
                        help=f"publish the bag's time on /clock, HZ times a second (default {DEFAULT_CLOCK_HZ:g}), "
                             "for nodes with use_sim_time:=true")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        remap = parse_remaps(args.remap)
    except ValueError as error:
        raise SystemExit(f"bag_play: {error}")
    rclpy.init()
    node = rclpy.create_node("bag_play")
    log = rclpy.logging.get_logger("bag_play")  # not the node's: its rosout publisher dies with a signal
    player, stats, status = None, None, 0
    try:
        player = BagPlayer(node, args.bag, rate=args.rate, start_offset=args.start_offset, loop=args.loop,
                           topics=args.topics, remap=remap, clock_hz=args.clock, delay=args.delay)
        if args.wait_for_subscribers > 0 and not player.wait_for_subscribers(args.wait_for_subscribers):
            if rclpy.ok():
                log.warning(f"not every topic has a subscriber after {args.wait_for_subscribers} s; playing anyway")
        stats = player.play()
    except (ValueError, RuntimeError) as error:  # BagError is a RuntimeError
        if rclpy.ok():
            log.error(str(error))
            status = 2
    except KeyboardInterrupt:  # SIGINT between rclpy's checks: as interrupted as a shutdown
        stats = getattr(player, "stats", None)
        if stats is not None:
            stats.interrupted = True
    finally:
        if player is not None:
            player.close()
        node.destroy_node()
        rclpy.try_shutdown()
    if stats is not None:
        log.info(("stopped: " if stats.interrupted else "")
                 + f"published {sum(stats.published.values())} messages in {stats.passes} pass(es): "
                 + ", ".join(f"{t} {n}" for t, n in stats.published.items())
                 + (f", /clock {stats.clock_ticks}" if player.clock_publisher is not None else "")
                 + f"; at most {stats.max_lateness_s * 1e3:.1f} ms late")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
