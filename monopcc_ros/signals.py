"""SIGINT and SIGTERM as a request to stop that the process's own spin loop honours."""
from __future__ import annotations

import os
import signal


def exit_quietly_on_signal() -> None:
    """SIGINT or SIGTERM ends the process at once with status 0 and no traceback, until `StopRequest` takes
    over: for the seconds in which an executable imports torch and the node, when nothing needs stopping."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: os._exit(0))


class StopRequest:
    """SIGINT and SIGTERM as one request to stop, in place of rclpy's handlers (which shut the context down
    at once, under the frame in hand or the wait set being built). Before the loop spins, the first signal
    abandons the start-up (KeyboardInterrupt); while it spins, it sets `requested`, which the spin loop checks;
    any later signal changes nothing, so that a stop in progress is never broken off. Initialise rclpy with
    `signal_handler_options=SignalHandlerOptions.NO` beside it."""

    def __init__(self):
        self.requested = False
        self.spinning = False
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        first, self.requested = not self.requested, True
        if first and not self.spinning:
            raise KeyboardInterrupt
