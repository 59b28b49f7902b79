"""bag_play and bag_record on a real rclpy graph on loopback, with bags written and read by rosbags."""
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image

from monopcc.data.bag import (CAMERA_INFO_TOPIC, IMAGE_TOPIC, ODOM_GT_TOPIC, BagReader, RecordingWriter,
                              header_stamp_ns)
from monopcc_ros.bag_play import BagPlayer, main as play_main, parse_remaps
from monopcc_ros.bag_record import BagRecorder, main as record_main
from ros_graph import wait_for

FRAMES, PERIOD_NS, T0 = 6, 50_000_000, 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "small"
    rng = np.random.default_rng(1)
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    with RecordingWriter(path, storage="sqlite3") as writer:
        for i in range(FRAMES):
            pose = np.eye(4)
            pose[2, 3] = 0.01 * i
            writer.write_frame(T0 + i * PERIOD_NS, rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), K,
                               odom_T_cam=pose)
    return path


@pytest.fixture
def context(ros_domain):
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _read(path):
    with BagReader(path) as reader:
        return [(topic, ts, bytes(raw)) for topic, ts, raw in reader.raw_messages(list(reader.topics))]


def _spin(context, node):
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    return executor, thread


def test_play_into_record_keeps_bytes_stamps_and_timing(context, small_bag, tmp_path):
    player_node = rclpy.create_node("player", context=context)
    recorder_node = rclpy.create_node("recorder", context=context)
    topics = [IMAGE_TOPIC, CAMERA_INFO_TOPIC, ODOM_GT_TOPIC]
    recorder = BagRecorder(recorder_node, tmp_path / "out", topics, storage="mcap",
                           types=BagReader(small_bag).topics)
    executor, thread = _spin(context, recorder_node)
    player = BagPlayer(player_node, small_bag, rate=1.0)
    assert player.wait_for_subscribers(10.0)
    start = time.monotonic()
    stats = player.play()
    elapsed = time.monotonic() - start
    assert wait_for(lambda: sum(recorder.counts.values()) == 3 * FRAMES, 5.0), recorder.counts
    recorder.close()
    executor.shutdown()
    player.close()

    assert stats.published == {t: FRAMES for t in topics}
    # the recording's own span is (FRAMES - 1) periods; playback waits for each message's due time
    assert elapsed >= (FRAMES - 1) * PERIOD_NS / 1e9 * 0.95
    original = {(t, raw) for t, _, raw in _read(small_bag)}
    recorded = _read(tmp_path / "out")
    assert {(t, raw) for t, _, raw in recorded} == original
    stamps = sorted(header_stamp_ns(raw) for t, _, raw in recorded if t == IMAGE_TOPIC)
    assert stamps == [T0 + i * PERIOD_NS for i in range(FRAMES)]


def test_topic_selection_remap_offset_and_loop(context, small_bag, tmp_path):
    player_node = rclpy.create_node("player", context=context)
    listener = rclpy.create_node("listener", context=context)
    received = []
    listener.create_subscription(Image, "/cam/image", lambda m: received.append(m.header.stamp), 10)
    executor, thread = _spin(context, listener)
    player = BagPlayer(player_node, small_bag, rate=5.0, start_offset=2.5 * PERIOD_NS / 1e9, loop=True,
                       topics=[IMAGE_TOPIC], remap=parse_remaps([f"{IMAGE_TOPIC}:=/cam/image"]))
    assert list(player.publishers.values())[0].topic_name == "/cam/image"
    assert player.wait_for_subscribers(10.0)
    stats = player.play(should_stop=lambda: len(received) >= 6)
    assert wait_for(lambda: len(received) >= 6, 5.0)
    executor.shutdown()
    player.close()
    assert stats.passes >= 2
    stamps = [s.sec * 1_000_000_000 + s.nanosec for s in received[:6]]
    later = [T0 + i * PERIOD_NS for i in range(3, FRAMES)]
    assert stamps == later + later  # frames before the offset are skipped, then it starts over


def test_delay_holds_the_clock_at_the_start_time_before_the_first_message(context, small_bag):
    from rosgraph_msgs.msg import Clock
    player_node = rclpy.create_node("player", context=context)
    listener = rclpy.create_node("listener", context=context)
    events = []  # (monotonic s, "clock" | "image", bag ns)
    listener.create_subscription(Clock, "/clock", lambda m: events.append(
        (time.monotonic(), "clock", m.clock.sec * 10**9 + m.clock.nanosec)), 10)
    listener.create_subscription(Image, IMAGE_TOPIC, lambda m: events.append(
        (time.monotonic(), "image", m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)), 10)
    executor, thread = _spin(context, listener)
    player = BagPlayer(player_node, small_bag, topics=[IMAGE_TOPIC], clock_hz=50.0, delay=0.6)
    assert player.wait_for_subscribers(10.0)
    start = time.monotonic()
    stats = player.play()
    assert wait_for(lambda: sum(kind == "image" for _, kind, _ in events) == FRAMES, 5.0), events
    executor.shutdown()
    player.close()
    first_image = next(i for i, (_, kind, _) in enumerate(events) if kind == "image")
    before = [ns for _, kind, ns in events[:first_image] if kind == "clock"]
    assert events[first_image][0] - start >= 0.6 * 0.95
    # the clock stood at the bag's start through the delay (the tick due with the first message may be a hair later)
    assert before.count(T0) >= 25 and all(T0 <= ns < T0 + 20_000_000 for ns in before), before
    assert events[first_image][2] == T0 and stats.published == {IMAGE_TOPIC: FRAMES}
    with pytest.raises(ValueError, match="delay"):
        BagPlayer(player_node, small_bag, delay=-1.0)


def test_player_rejects_bad_arguments(context, small_bag):
    node = rclpy.create_node("player", context=context)
    with pytest.raises(ValueError, match="rate"):
        BagPlayer(node, small_bag, rate=0.0)
    with pytest.raises(RuntimeError, match="no topic '/nope'"):
        BagPlayer(node, small_bag, topics=["/nope"])
    with pytest.raises(ValueError, match="OLD:=NEW"):
        parse_remaps(["/a=/b"])


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_record_cli_flushes_a_readable_bag_on_a_signal(context, small_bag, tmp_path, signum):
    out = tmp_path / "rec"
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "monopcc_ros.bag_record", str(out), "--storage", "sqlite3",
                             "--topics", "/cam/image", "--discovery-timeout", "20"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node = rclpy.create_node("publisher", context=context)
    publisher = node.create_publisher(Image, "/cam/image", 10)
    assert wait_for(lambda: publisher.get_subscription_count() > 0, 20.0), "bag_record never subscribed"
    for i in range(5):
        publisher.publish(Image(height=1, width=1, encoding="mono8", step=1, data=bytes([i])))
        time.sleep(0.02)
    time.sleep(0.3)
    proc.send_signal(signum)
    output, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, output
    messages = _read(out)
    assert len(messages) == 5 and {t for t, _, _ in messages} == {"/cam/image"}
    assert "wrote 5 messages" in output


def test_cli_errors_are_clear(small_bag, tmp_path, ros_domain, capsys):
    assert play_main([str(tmp_path / "missing")]) == 2
    assert record_main([str(small_bag), "--topics", "/x", "--discovery-timeout", "0"]) == 2
    with pytest.raises(SystemExit):
        play_main(["--help"])
    assert "--start-offset" in capsys.readouterr().out


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_play_cli_publishes_the_bags_clock_and_exits_0_on_a_signal(context, small_bag, signum):
    from rosgraph_msgs.msg import Clock
    proc = subprocess.Popen([sys.executable, "-m", "monopcc_ros.bag_play", str(small_bag), "--loop", "--clock", "100"],
                            env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node = rclpy.create_node("listener", context=context)
    ticks, images = [], []
    node.create_subscription(Clock, "/clock", lambda m: ticks.append(m.clock.sec * 10**9 + m.clock.nanosec), 10)
    node.create_subscription(Image, IMAGE_TOPIC, images.append, 10)
    executor, thread = _spin(context, node)
    try:
        assert wait_for(lambda: len(images) >= 2 * FRAMES and len(ticks) >= 20, 30.0), (len(images), len(ticks))
    finally:
        proc.send_signal(signum)
        output, _ = proc.communicate(timeout=20)
        executor.shutdown()
    assert proc.returncode == 0, output
    assert "[ERROR]" not in output and "Failed to publish" not in output and "Traceback" not in output, output
    assert "stopped: published" in output
    # bag time, from the first message's recorded time through each (looped) pass
    assert all(T0 <= t <= T0 + FRAMES * PERIOD_NS for t in ticks), (ticks[:3], T0)
    assert any(b < a for a, b in zip(ticks, ticks[1:]))  # the loop starts the clock over
