"""depth_node's counters and latencies, its log summary and its /diagnostics status: pure, no node, no graph.

Two latencies are kept apart. *receive→publish* is wall-clock time inside the node, from the image callback
to the last output published; it means the same thing live and on a replayed bag. *stamp age* is the node's
clock (ROS time, or the bag's /clock under `use_sim_time`) minus the image's header stamp at publication;
it includes transport and the camera's own delay, and is only meaningful when the node's clock and the
stamps share a time base. When they plainly do not (a recording from another day played without /clock),
the summary says so instead of printing a figure.
"""
from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

WINDOW_S = 5.0            # diagnostics judge the last this many seconds
PLAUSIBLE_AGE_S = 60.0    # a stamp age beyond ±this means the stamps and the node's clock differ in time base
MODEL_ERROR_KINDS = ("model_output", "internal")
LEVEL_NAMES = {DiagnosticStatus.OK: "OK", DiagnosticStatus.WARN: "WARN", DiagnosticStatus.ERROR: "ERROR",
               DiagnosticStatus.STALE: "STALE"}


@dataclass
class Window:
    """What happened in the last `seconds` (or since activation, if that is shorter)."""

    seconds: float
    received: int
    processed: int
    dropped: int
    errors: Counter

    @property
    def input_rate(self) -> float:
        return self.received / self.seconds if self.seconds > 0 else 0.0

    @property
    def output_rate(self) -> float:
        return self.processed / self.seconds if self.seconds > 0 else 0.0

    @property
    def drop_share(self) -> float:
        return self.dropped / self.received if self.received else 0.0


@dataclass
class Stats:
    """Counters since start and recent latencies (seconds). Thread-safe through `record_*`; the counters
    are plain attributes for reading."""

    received: int = 0
    processed: int = 0
    dropped: int = 0          # replaced while the worker was busy
    rate_skipped: int = 0     # above max_rate
    errors: int = 0           # bad messages or model outputs, logged and dropped
    errors_by_kind: Counter = field(default_factory=Counter)
    published: Counter = field(default_factory=Counter)  # optional outputs, by topic
    receive_to_publish: deque = field(default_factory=lambda: deque(maxlen=1000))
    stamp_age: deque = field(default_factory=lambda: deque(maxlen=1000))
    forward: deque = field(default_factory=lambda: deque(maxlen=1000))
    overhead: deque = field(default_factory=lambda: deque(maxlen=1000))
    publish_times: deque = field(default_factory=lambda: deque(maxlen=1000))
    started: float = field(default_factory=time.monotonic)
    _events: deque = field(default_factory=deque, repr=False)  # (monotonic time, "received" | "processed" | "dropped" | kind)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def _event(self, now: float, what: str) -> None:
        self._events.append((now, what))
        while self._events and self._events[0][0] < now - WINDOW_S:
            self._events.popleft()

    def restart_window(self, now: float | None = None) -> None:
        """Start judging rates afresh (a managed node's activation)."""
        with self._lock:
            self.started = time.monotonic() if now is None else now
            self._events.clear()

    def record_received(self, now: float, replaced_pending: bool) -> None:
        with self._lock:
            self.received += 1
            self._event(now, "received")
            if replaced_pending:
                self.dropped += 1
                self._event(now, "dropped")

    def record_rate_skipped(self) -> None:
        with self._lock:
            self.rate_skipped += 1

    def record_error(self, now: float, kind: str) -> None:
        with self._lock:
            self.errors += 1
            self.errors_by_kind[kind] += 1
            self._event(now, kind)

    def record_processed(self, received: float, started: float, published: float, forward: float,
                         stamp_age: float) -> None:
        with self._lock:
            self.processed += 1
            self._event(published, "processed")
            self.publish_times.append(published)
            self.receive_to_publish.append(published - received)
            self.stamp_age.append(stamp_age)
            self.forward.append(forward)
            self.overhead.append(published - started - forward)

    def accounted(self) -> bool:
        """Every frame received was processed, dropped, skipped or failed (none in hand)."""
        return self.received == self.processed + self.dropped + self.rate_skipped + self.errors

    def window(self, now: float) -> Window:
        with self._lock:
            events = [what for t, what in self._events if t >= now - WINDOW_S]
        counts = Counter(events)
        errors = Counter({k: n for k, n in counts.items() if k not in ("received", "processed", "dropped")})
        seconds = min(WINDOW_S, max(now - self.started, 0.0))
        return Window(seconds, counts["received"], counts["processed"], counts["dropped"], errors)

    def output_rate(self) -> float:
        times = self.publish_times
        return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0

    def snapshot(self) -> dict:
        """Latency arrays (ms) and counters, copied under the lock."""
        with self._lock:
            return {"receive_to_publish": np.asarray(self.receive_to_publish) * 1e3,
                    "stamp_age": np.asarray(self.stamp_age) * 1e3,
                    "forward": np.asarray(self.forward) * 1e3, "overhead": np.asarray(self.overhead) * 1e3}

    def summary(self) -> str:
        s = self.snapshot()
        return (f"frames in {self.received}, out {self.processed}, dropped {self.dropped} (busy), "
                f"{self.rate_skipped} (max_rate), errors {self.errors}; output {self.output_rate():.1f} Hz; "
                f"median/p95 receive→publish (wall clock) {median_p95_text(s['receive_to_publish'])}, "
                f"stamp age {age_text(s['stamp_age'])}, network {median_p95_text(s['forward'])}, "
                f"node overhead {median_p95_text(s['overhead'])}")


def median_p95(values_ms) -> tuple[float, float] | None:
    values = np.asarray(values_ms, dtype=np.float64)
    if values.size == 0:
        return None
    median, p95 = np.percentile(values, (50, 95))
    return float(median), float(p95)


def median_p95_text(values_ms) -> str:
    figures = median_p95(values_ms)
    return "-" if figures is None else f"{figures[0]:.1f}/{figures[1]:.1f} ms"


def age_is_plausible(ages_ms) -> bool:
    figures = median_p95(ages_ms)
    return figures is not None and abs(figures[0]) <= PLAUSIBLE_AGE_S * 1e3


def age_text(ages_ms) -> str:
    """Median/p95 stamp age, or why there is none that means anything."""
    figures = median_p95(ages_ms)
    if figures is None:
        return "-"
    if not age_is_plausible(ages_ms):
        direction = "behind" if figures[0] > 0 else "ahead of"
        return (f"n/a (stamps are {abs(figures[0]) / 1e3:.3g} s {direction} the node's clock: a recorded bag? "
                "play it with --clock and set use_sim_time)")
    return f"{figures[0]:.1f}/{figures[1]:.1f} ms"


def assess(window: Window, expected_rate: float, max_drop_share: float,
           settings: Sequence[str] = ()) -> tuple[bytes, str]:
    """(level, message) of the node's health over `window`.

    ERROR: no frames received, nothing published from the frames received, or model errors (non-finite
    outputs, internal failures). WARN: output below `expected_rate` (when > 0), more than `max_drop_share`
    of the frames dropped while busy, bad input, or `settings`: problems with the node's parameters (such
    as depth limits that contradict each other), which the message names at any level. OK otherwise.
    """
    span = f"in the last {window.seconds:.0f} s"
    model_errors = sum(window.errors[k] for k in MODEL_ERROR_KINDS)
    error = None
    if window.received == 0:
        error = f"no frames received {span}"
    elif model_errors:
        kinds = ", ".join(f"{k} {window.errors[k]}" for k in MODEL_ERROR_KINDS if window.errors[k])
        error = f"{model_errors} frames failed in the model {span} ({kinds})"
    elif window.processed == 0:
        bad = ", ".join(f"{k} {n}" for k, n in sorted(window.errors.items())) or "none failed"
        error = f"{window.received} frames received but none published {span} ({bad})"
    if error is not None:
        return DiagnosticStatus.ERROR, "; ".join([error, *settings])
    warnings = list(settings)
    if expected_rate > 0 and window.output_rate < expected_rate:
        warnings.append(f"output {window.output_rate:.1f} Hz is below expected_rate {expected_rate:g} Hz")
    if window.drop_share > max_drop_share:
        warnings.append(f"{window.drop_share:.0%} of the frames dropped while busy "
                        f"(more than max_drop_share {max_drop_share:.0%})")
    if window.errors:
        warnings.append("bad input: " + ", ".join(f"{k} {n}" for k, n in sorted(window.errors.items())))
    if warnings:
        return DiagnosticStatus.WARN, "; ".join(warnings)
    return DiagnosticStatus.OK, f"publishing at {window.output_rate:.1f} Hz"


def _ms(value: float | None) -> str:
    return "" if value is None else f"{value:.2f}"


def diagnostic_status(name: str, stats: Stats, now: float, *, expected_rate: float, max_drop_share: float,
                      info: dict[str, str], settings: Sequence[str] = ()) -> DiagnosticStatus:
    """One DiagnosticStatus: the level from `assess` (`settings`: its problems with parameters), the counters,
    rates and latencies as values, and `info` (backend, device, model, sizes, …) appended as given."""
    window = stats.window(now)
    level, message = assess(window, expected_rate, max_drop_share, settings)
    s = stats.snapshot()
    latency, age = median_p95(s["receive_to_publish"]), median_p95(s["stamp_age"])
    plausible = age_is_plausible(s["stamp_age"])
    values = {
        "frames in": str(stats.received), "frames out": str(stats.processed),
        "dropped (busy)": str(stats.dropped), "skipped (max_rate)": str(stats.rate_skipped),
        "errors": str(stats.errors),
        **{f"errors: {kind}": str(n) for kind, n in sorted(stats.errors_by_kind.items())},
        "input rate (Hz)": f"{window.input_rate:.2f}", "output rate (Hz)": f"{window.output_rate:.2f}",
        "expected rate (Hz)": f"{expected_rate:g}", "drop share": f"{window.drop_share:.3f}",
        "window (s)": f"{window.seconds:.1f}",
        "receive→publish median (ms)": _ms(latency and latency[0]),
        "receive→publish p95 (ms)": _ms(latency and latency[1]),
        "stamp age median (ms)": _ms(age and age[0]) if plausible else "n/a",
        "stamp age p95 (ms)": _ms(age and age[1]) if plausible else "n/a",
        "network median (ms)": _ms((median_p95(s["forward"]) or (None,))[0]),
        **info,
    }
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=info.get("device", ""),
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])


def diagnostic_array(status: DiagnosticStatus, stamp) -> DiagnosticArray:
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = stamp
    return msg


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    """A DiagnosticStatus's values as a dict (for readers of /diagnostics: tests, the demo)."""
    return {kv.key: kv.value for kv in status.values}


def range_saturation(saturation, low: float, high: float, limit: float, info: dict) -> list[str]:
    """Adds the model's depth range (`low`–`high` m, at the current scale) and the newest frames' shares at its
    two ends (`saturation`: (near, far) per frame) to `info`; the warnings for shares above `limit` (the scene
    is out of the model's range)."""
    shares = np.mean(saturation, axis=0) if len(saturation) else np.zeros(2)
    info.update({"model depth range (m)": f"{low:.4g}–{high:.4g}",
                 "range saturation near": f"{shares[0]:.3f}", "range saturation far": f"{shares[1]:.3f}"})
    return [f"{share:.0%} of the depth at the model's {end} limit ({value * 1e3:.3g} mm) over the last "
            f"{len(saturation)} frames: the scene is {beyond} than the model can express"
            for share, end, value, beyond in ((shares[0], "near", low, "nearer"), (shares[1], "far", high, "farther"))
            if share > limit]


def engine_info(engine, model_path) -> dict[str, str]:
    """/diagnostics' values about the engine: backend, device, model file, network input, race, audit."""
    info = {"backend": str(engine.backend), "device": str(engine.device), "model": str(model_path),
            "network input": f"{engine.width}×{engine.height}", "backend race": str(engine.race or "none (backend named)")}
    if engine.audit is not None:
        info["backend audit"] = str(engine.audit)
    return info


def scale_info(estimate, topic: str | None, refused: int) -> dict[str, str]:
    """/diagnostics' values about the metric scale: a `ScaleEstimate`, the scale topic (None: none), poses refused."""
    return {"scale (m per model unit)": f"{estimate.value:.6g}", "scale source": estimate.source,
            "scale frames used": str(estimate.frames_used),
            "scale age (s)": "" if estimate.age_s is None else f"{estimate.age_s:.2f}",
            "scale topic": topic or "none (stored scale)", "refused scale poses": str(refused)}


def engine_summary(engine, depth_net_name: str) -> str:
    """The start-up log's line on the engine: DepthNet, network input, backend, device, start-up time, parity,
    `auto`'s race and the audit."""
    return (f"{depth_net_name} DepthNet, network input {engine.width}×{engine.height}, backend {engine.backend} on "
            f"{engine.device}, start-up {engine.startup_seconds:.1f} s"
            + (f" ({engine.parity})" if engine.parity else "") + (f"; {engine.race}" if engine.race else "")
            + (f"; its depth audited on real frames against {engine.audit.against}'s" if engine.audit else ""))


def scale_topic_types(topic: str, kind: str, type_names: dict[str, str], published: set[str]) -> list[str]:
    """One problem for each type other than `type_names[kind]` that `topic` is `published` as."""
    expected = type_names[kind]
    return [f"scale_topic {topic} is published as {other}, not {expected} (scale_topic_type {kind})"
            for other in sorted(published - {expected})]
