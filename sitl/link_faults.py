"""Link faults on the SITL's MAVLink UDP link: loss, duplication, reordering, latency (docs/reliability.md).

The faults sit between the vehicle and its UDP socket, so they apply to every datagram the SITL sends or
reads on it, whoever the peer (companion, ground station) and whatever the message (the parameter
protocol included), as on a real radio. The DroneCAN input is not faulted.

- Loss (``SIM_LINK_LOSS``): each datagram, in either direction, is dropped with this probability.
- Duplication (``SIM_LINK_DUP``): each datagram, in either direction, is delivered twice (back to back).
- Reordering (``SIM_LINK_REORD``): an outgoing datagram is held back and sent right after the next one
  (or after ``REORDER_MAX_HOLD_S`` of wall clock when nothing else goes out).
- Latency (``SIM_LINK_LAT_MS``): a one-way delay on the wall clock, each direction, through a delay
  queue that the SITL's loop services (never a sleep). In lockstep the vehicle applies it on its own
  clock instead (see ``sitl/vehicle.py``): a demand takes effect two latencies after the sample it
  answers.

Randomness: one stream per direction and message id, seeded by ``SIM_LINK_SEED``, and three draws per
datagram whatever is configured (loss, duplication, reordering), so that the fate of the n-th ODOMETRY
does not depend on how many heartbeats went out before it, and a higher loss drops a superset of what a
lower loss drops with the same seed.
"""

from __future__ import annotations

import random
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

from companion.link.mavlink import Address, Endpoint, Received, mav

#: A held-back (reordered) datagram goes out at the latest after this long [s, wall clock].
REORDER_MAX_HOLD_S = 1.0
OUT, IN = "out", "in"


@dataclass
class LinkCounters:
    """What the faults did (reported in ``sitl run``'s "stopped" line)."""

    out_dropped: int = 0
    in_dropped: int = 0
    out_duplicated: int = 0
    in_duplicated: int = 0
    reordered: int = 0
    out_delayed: int = 0
    in_delayed: int = 0
    outage_out: int = 0  # datagrams not sent during an outage
    outage_in: int = 0  # messages not taken during an outage
    lockstep_timeouts: int = 0  # lockstep samples passed with the last demand (no answer in time)
    lockstep_resends: int = 0  # the first sample said again while no controller had answered

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def datagram_msgid(buf: bytes) -> int:
    """The message id in a MAVLink 1 or 2 frame (-1 when it is not one)."""
    if len(buf) >= 10 and buf[0] == mav.PROTOCOL_MARKER_V2:
        return buf[7] | (buf[8] << 8) | (buf[9] << 16)
    if len(buf) >= 6 and buf[0] == mav.PROTOCOL_MARKER_V1:
        return buf[5]
    return -1


class LinkFaults:
    """The fault settings, the seeded random streams, the delay queues and the counters."""

    def __init__(self, loss: float = 0.0, dup: float = 0.0, reorder: float = 0.0, latency_s: float = 0.0,
                 seed: int = 0) -> None:
        self.loss = loss
        self.dup = dup
        self.reorder = reorder
        self.latency_s = latency_s
        self.wall_latency = True  # False in lockstep: the vehicle applies the latency on its clock
        self.seed = int(seed)
        self.counters = LinkCounters()
        self._rngs: dict[tuple[str, int], random.Random] = {}
        self._held: tuple[bytes, list[Address], int, float] | None = None  # (buf, targets, copies, since)
        self._out_q: deque[tuple[float, bytes, list[Address]]] = deque()
        self._in_q: deque[tuple[float, Received]] = deque()

    # ----- settings ----------------------------------------------------------------------------------
    def reseed(self, seed: int) -> None:
        self.seed = int(seed)
        self._rngs.clear()

    @property
    def active(self) -> bool:
        """Any fault configured, or anything still queued or held."""
        return bool(self.loss or self.dup or self.reorder or self.latency_s or self._held or self._out_q
                    or self._in_q)

    def _delay(self) -> float:
        return self.latency_s if self.wall_latency else 0.0

    def _draws(self, direction: str, msgid: int) -> tuple[float, float, float]:
        key = (direction, msgid)
        rng = self._rngs.get(key)
        if rng is None:
            rng = self._rngs[key] = random.Random(f"{self.seed}:{direction}:{msgid}")
        return rng.random(), rng.random(), rng.random()

    # ----- out ---------------------------------------------------------------------------------------
    def outgoing(self, buf: bytes, targets: list[Address], now: float, send: Callable) -> None:
        """One datagram to ``targets``: dropped, duplicated, held back or delayed; ``send(buf, targets)``
        puts it on the wire."""
        u_loss, u_dup, u_reord = self._draws(OUT, datagram_msgid(buf))
        if u_loss < self.loss:
            self.counters.out_dropped += 1
            return
        copies = 2 if u_dup < self.dup else 1
        if copies == 2:
            self.counters.out_duplicated += 1
        if self._held is None and u_reord < self.reorder:
            self.counters.reordered += 1
            self._held = (buf, targets, copies, now)
            return
        self._emit(buf, targets, copies, now, send)
        if self._held is not None:
            hb, ht, hc, _ = self._held
            self._held = None
            self._emit(hb, ht, hc, now, send)

    def _emit(self, buf: bytes, targets: list[Address], copies: int, now: float, send: Callable) -> None:
        delay = self._delay()
        for _ in range(copies):
            if delay > 0:
                self.counters.out_delayed += 1
                self._out_q.append((now + delay, buf, targets))
            else:
                send(buf, targets)

    def pump(self, now: float, send: Callable) -> None:
        """Send what is due: delayed datagrams, and a datagram held back too long."""
        if self._held is not None and now - self._held[3] >= REORDER_MAX_HOLD_S:
            hb, ht, hc, _ = self._held
            self._held = None
            self._emit(hb, ht, hc, now, send)
        while self._out_q and (self._out_q[0][0] <= now or not self.wall_latency):
            _, buf, targets = self._out_q.popleft()
            send(buf, targets)

    # ----- in ----------------------------------------------------------------------------------------
    def incoming(self, received: Iterable[Received], now: float) -> list[Received]:
        """What the vehicle takes now: the delayed messages now due, then the new ones that are not
        dropped (twice when duplicated) and not delayed."""
        delay = self._delay()
        out = self.release(now)
        for rx in received:
            u_loss, u_dup, _ = self._draws(IN, rx.msg.get_msgId())
            if u_loss < self.loss:
                self.counters.in_dropped += 1
                continue
            copies = 2 if u_dup < self.dup else 1
            if copies == 2:
                self.counters.in_duplicated += 1
            for _ in range(copies):
                if delay > 0:
                    self.counters.in_delayed += 1
                    self._in_q.append((now + delay, rx))
                else:
                    out.append(rx)
        return out

    def release(self, now: float) -> list[Received]:
        out = []
        while self._in_q and (self._in_q[0][0] <= now or not self.wall_latency):
            out.append(self._in_q.popleft()[1])
        return out

    def next_due(self) -> float | None:
        """The wall time [s, monotonic] of the next queued or held datagram, or None."""
        due = [q[0][0] for q in (self._out_q, self._in_q) if q]
        if self._held is not None:
            due.append(self._held[3] + REORDER_MAX_HOLD_S)
        return min(due) if due else None


class FaultyEndpoint(Endpoint):
    """The SITL's endpoint: every datagram out and every message in goes through ``faults``, and
    nothing passes while ``blocked()`` (a link outage)."""

    def __init__(self, *args, faults: LinkFaults, blocked: Callable[[], bool], **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.faults = faults
        self.blocked = blocked

    def _wire(self, buf: bytes, targets: list[Address]) -> None:
        Endpoint.send_raw(self, buf, targets)

    def send_raw(self, buf: bytes, targets: Iterable[Address]) -> None:
        targets = list(targets)
        if not targets:
            return
        if self.blocked():
            self.faults.counters.outage_out += 1
            return
        if not self.faults.active:
            self._wire(buf, targets)
            return
        self.faults.outgoing(buf, targets, time.monotonic(), self._wire)

    def poll(self, timeout: float = 0.0) -> list[Received]:
        f = self.faults
        if not f.active:
            return super().poll(timeout)
        now = time.monotonic()
        f.pump(now, self._wire)
        due = f.next_due()
        if due is not None:
            timeout = max(0.0, min(timeout, due - now))
        got = super().poll(timeout)
        now = time.monotonic()
        f.pump(now, self._wire)
        return f.incoming(got, now)
