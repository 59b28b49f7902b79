"""What do a publisher's first messages to a process it has not sent to before cost, per Fast DDS transport?
Answer: benchmarks/RESULTS.md, "The ~330 ms stalls, caught".

How long `publish()` blocks, and the longest gap between the messages the subscriber receives.

    .venv/bin/python -m benchmarks.probes.first_contact                          # 20 trials per transport
    .venv/bin/python -m benchmarks.probes.first_contact --trials 40 --transports DEFAULT,UDPv4

Each trial starts two fresh processes on this machine: a subscriber (reliable, depth 5, as bag_record
subscribes to depth_node's outputs) and a publisher, which waits until it is matched, then publishes
`--messages` 256×320 32FC1 images (depth_node's depth at that size, 328 kB) at `--rate` Hz. The publisher
reports each `publish()` call's duration, the subscriber the times its messages arrive, and each whether its
process mapped a Fast DDS shared-memory file. Transports (`FASTDDS_BUILTIN_TRANSPORTS`, for both processes):
DEFAULT (Fast DDS's shared memory, and UDPv4 for what shared memory cannot reach) and UDPv4. rmw_fastrtps
ignores that variable under `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST` (it then sets shared memory and UDP up
itself), so the UDPv4 trials run with the range SUBNET; the DEFAULT ones keep the caller's range. Trials
alternate between the transports.

Why: with shared memory, the first message from a process to another participant opens that participant's
port, and Fast DDS then checks the port's listeners; when a waiting listener has not yet renewed its sign
of life since the port's watchdog last read it, the sending thread sleeps a third of the port's
`healthy_check_timeout_ms` (1000 ms by default: 333 ms) before it checks again. In depth_node, bag_play and
bag_record that thread is the one that publishes or the one that receives (benchmarks/RESULTS.md, "The ~330 ms
stalls, caught").
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

TOPIC = "/first_contact/depth"
HEIGHT, WIDTH = 256, 320
TRANSPORTS = ("DEFAULT", "UDPv4")
STALL_MS = 100.0  # a publish() or a reception gap this long counts as a stall (the frame period is 33 ms)
MATCH_TIMEOUT_S = 20.0
QUIET_S = 1.0  # the subscriber stops this long after its last message


def _uses_shared_memory() -> bool:
    """Whether this process has a Fast DDS shared-memory file mapped (its own port or another's)."""
    with open("/proc/self/maps") as maps:
        return any("/dev/shm/fastrtps_" in line for line in maps)


def _environment(transport: str) -> dict:
    """The environment of a trial's processes for `transport` (see the module docstring)."""
    env = dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS=transport)
    if transport != "DEFAULT":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    return env


def _qos():
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)


def subscriber(seconds: float, messages: int) -> None:
    """Receive until `messages` have arrived, 1 s has passed since the last one or `seconds` are up, then
    print the arrival times (monotonic s) as one JSON line."""
    import rclpy
    from sensor_msgs.msg import Image
    rclpy.init()
    node = rclpy.create_node("first_contact_subscriber")
    arrivals: list[float] = []
    node.create_subscription(Image, TOPIC, lambda _: arrivals.append(time.monotonic()), _qos())
    print("ready", flush=True)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and len(arrivals) < messages and not (
            arrivals and time.monotonic() - arrivals[-1] > QUIET_S):
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({"arrivals": arrivals, "shared_memory": _uses_shared_memory()}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def publisher(messages: int, rate: float) -> None:
    """Wait for a matched subscriber, publish `messages` depth images at `rate` Hz, print each publish()
    call's duration (ms) as one JSON line."""
    import rclpy
    from sensor_msgs.msg import Image
    rclpy.init()
    node = rclpy.create_node("first_contact_publisher")
    pub = node.create_publisher(Image, TOPIC, _qos())
    deadline = time.monotonic() + MATCH_TIMEOUT_S
    while pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            raise SystemExit("no subscriber matched")
        time.sleep(0.01)
    msg = Image(height=HEIGHT, width=WIDTH, encoding="32FC1", step=4 * WIDTH)
    msg.data = bytes(4 * HEIGHT * WIDTH)
    durations, start = [], time.monotonic()
    for i in range(messages):
        time.sleep(max(0.0, start + i / rate - time.monotonic()))
        begun = time.monotonic()
        pub.publish(msg)
        durations.append(1e3 * (time.monotonic() - begun))
    print(json.dumps({"publish_ms": durations, "shared_memory": _uses_shared_memory()}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def trial(transport: str, messages: int, rate: float) -> dict:
    """One subscriber and one publisher, fresh processes, over `transport`: the longest publish() and the
    longest gap between received messages, in ms, how many arrived, whether either used shared memory; or
    only `hung` when the publisher did not finish."""
    env = _environment(transport)
    me = [sys.executable, "-m", "benchmarks.probes.first_contact"]
    listen_s = MATCH_TIMEOUT_S + messages / rate + 1.0
    sub = subprocess.Popen(me + ["--role", "subscriber", "--seconds", str(listen_s), "--messages", str(messages)],
                           env=env, stdout=subprocess.PIPE, text=True)
    try:
        if sub.stdout.readline().strip() != "ready":
            raise RuntimeError("the subscriber did not start")
        try:
            pub = subprocess.run(me + ["--role", "publisher", "--messages", str(messages), "--rate", str(rate)],
                                 env=env, capture_output=True, text=True, timeout=listen_s + 30)
        except subprocess.TimeoutExpired:  # counted, not fatal: a hung pair is a finding too
            return {"transport": transport, "hung": True}
        if pub.returncode != 0:
            raise RuntimeError(f"the publisher failed: {pub.stderr[-2000:]}")
        published = json.loads(pub.stdout.strip().splitlines()[-1])
        received = json.loads(sub.communicate(timeout=listen_s + 30)[0].strip().splitlines()[-1])
    finally:
        sub.kill()
        sub.wait()
    arrivals, publish_ms = received["arrivals"], published["publish_ms"]
    gaps = [1e3 * (b - a) for a, b in zip(arrivals, arrivals[1:])]
    return {"transport": transport, "publish_ms_max": max(publish_ms), "gap_ms_max": max(gaps, default=0.0),
            "received": len(arrivals), "sent": len(publish_ms), "hung": False,
            "shared_memory": published["shared_memory"] or received["shared_memory"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20, help="trials per transport (default 20)")
    parser.add_argument("--transports", default=",".join(TRANSPORTS),
                        help=f"FASTDDS_BUILTIN_TRANSPORTS values, comma-separated (default {','.join(TRANSPORTS)})")
    parser.add_argument("--messages", type=int, default=30, help="messages per trial (default 30)")
    parser.add_argument("--rate", type=float, default=30.0, help="publishing rate, Hz (default 30)")
    parser.add_argument("--role", choices=("subscriber", "publisher"), help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "subscriber":
        subscriber(args.seconds, args.messages)
        return 0
    if args.role == "publisher":
        publisher(args.messages, args.rate)
        return 0
    from benchmarks.common import machine
    transports = [t for t in args.transports.split(",") if t]
    print(f"# {machine()}; {args.trials} trials per transport, alternating; {args.messages} messages of "
          f"{4 * HEIGHT * WIDTH / 1e3:.0f} kB at {args.rate:g} Hz each; a stall: ≥ {STALL_MS:g} ms", flush=True)
    results = {t: [] for t in transports}
    for i in range(args.trials):
        for transport in transports:
            results[transport].append(result := trial(transport, args.messages, args.rate))
            if result["hung"]:
                print(f"trial {i + 1:3d} {transport:8s} the publisher did not finish", flush=True)
                continue
            print(f"trial {i + 1:3d} {transport:8s} longest publish() {result['publish_ms_max']:7.1f} ms, "
                  f"longest reception gap {result['gap_ms_max']:7.1f} ms, received {result['received']}/"
                  f"{result['sent']}, shared memory {'yes' if result['shared_memory'] else 'no'}", flush=True)
    print("| transport | trials | shared memory used | publish() stalls | reception stalls | trials with a stall | "
          "pairs that hung | longest publish() median / max | messages lost |")
    print("|---|---|---|---|---|---|---|---|---|")
    for transport, rows in results.items():
        finished = [r for r in rows if not r["hung"]]
        publish_stalls = sum(r["publish_ms_max"] >= STALL_MS for r in finished)
        gap_stalls = sum(r["gap_ms_max"] >= STALL_MS for r in finished)
        any_stall = sum(r["publish_ms_max"] >= STALL_MS or r["gap_ms_max"] >= STALL_MS for r in finished)
        longest = [r["publish_ms_max"] for r in finished] or [math.nan]
        print(f"| {transport} | {len(rows)} | {sum(r['shared_memory'] for r in finished)} | {publish_stalls} | "
              f"{gap_stalls} | {any_stall} | {len(rows) - len(finished)} | "
              f"{statistics.median(longest):.1f} / {max(longest):.1f} ms | "
              f"{sum(r['sent'] - r['received'] for r in finished)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
