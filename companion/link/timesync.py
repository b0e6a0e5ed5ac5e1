"""MAVLink TIMESYNC round trips on one link: what a slow link costs, measured.

The protocol (as ArduPilot implements it): a request is TIMESYNC with tc1 = 0 and ts1 = the sender's
clock [ns]; the answer carries the responder's clock in tc1 and the request's ts1 unchanged. The time
from request to answer is the round trip: the way up, the way down, and the responder's turnaround.

For the NMPC that is most of the input delay: a state sample takes the way up, the solve takes its
time, the command takes the way down, so the command acts about round trip + solve after the sample
was taken (whatever the split between the two ways). ``input_delay_s`` / NMPC_DELAY is set from it.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import OrderedDict, deque


class RoundTrip:
    """Requests sent and their answers matched by ts1; an answer to no request of ours is ignored.

    Thread-safe: the companion requests from its heartbeat thread, takes answers on its reader thread
    and reads the median on its control thread.

    Args:
        window: round trips kept for the median.
        max_pending: requests kept waiting for an answer (older ones are taken as lost).
        timeout_s: an answer later than this is taken as lost too.
    """

    def __init__(self, window: int = 16, max_pending: int = 8, timeout_s: float = 10.0) -> None:
        self._pending: OrderedDict[int, int] = OrderedDict()  # ts1 [ns] -> when sent [monotonic ns]
        self._rtts: deque[float] = deque(maxlen=window)
        self.max_pending = max_pending
        self.timeout_ns = int(timeout_s * 1e9)
        self.sent = 0
        self.answered = 0
        self.unmatched = 0
        self.max_s = 0.0
        self._lock = threading.Lock()

    def request(self, now_ns: int | None = None) -> int:
        """A new request's ts1 (our clock, ns; unique and > 0)."""
        now = time.monotonic_ns() if now_ns is None else int(now_ns)
        with self._lock:
            ts1 = max(now, next(reversed(self._pending), 0) + 1, 1)
            self._pending[ts1] = now
            while len(self._pending) > self.max_pending:
                self._pending.popitem(last=False)
            self.sent += 1
        return ts1

    def answer(self, tc1: int, ts1: int, now_ns: int | None = None) -> float | None:
        """Take a TIMESYNC; returns the round trip [s] when it answers a request of ours, else None."""
        if tc1 == 0:
            return None  # somebody's request, not an answer
        now = time.monotonic_ns() if now_ns is None else int(now_ns)
        with self._lock:
            sent = self._pending.pop(int(ts1), None)
            if sent is None or not 0 <= now - sent <= self.timeout_ns:
                self.unmatched += 1  # not ours, answered twice, or too late
                return None
            rtt = (now - sent) * 1e-9
            self._rtts.append(rtt)
            self.answered += 1
            self.max_s = max(self.max_s, rtt)
        return rtt

    @property
    def count(self) -> int:
        return len(self._rtts)

    @property
    def median_s(self) -> float | None:
        """The median of the recent round trips [s] (None before the first)."""
        with self._lock:
            rtts = list(self._rtts)
        return statistics.median(rtts) if rtts else None

    def summary(self) -> dict[str, float | int | None]:
        median = self.median_s
        with self._lock:
            return {"median": median, "max": self.max_s if self.answered else None, "sent": self.sent,
                    "answered": self.answered, "unmatched": self.unmatched}
