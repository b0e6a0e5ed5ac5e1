"""A tick's figures, out to both links every tick: NAMED_VALUE_FLOAT err_3d [m], solve_ms, sqp_it and
link_rtt, POSITION_TARGET_LOCAL_NED (the reference), the ``nmpc_tick`` record (companion/link/
telemetry.py), stamped on the vehicle's clock; and the hints that follow from them (the observer at
its bound, the measured delay against NMPC_DELAY). Called by the control loop only, except
:meth:`Telemetry.delay_hint` (the heartbeat thread), which reads one float the loop writes.
"""

from __future__ import annotations

import time

import numpy as np

from companion.app.ground import position_target_message
from companion.link.mavlink import mav
from companion.link.telemetry import tick_record

#: The input-delay hint (measured round trip + solve against NMPC_DELAY) at most this often [s].
DELAY_HINT_PERIOD_S = 60.0


class Telemetry:
    def __init__(self, ep, gcs, tlog, round_trip, texts, T: float) -> None:
        self.ep = ep  # the vehicle link's endpoint
        self.gcs = gcs  # the ground link, or None
        self.tlog = tlog
        self.round_trip = round_trip
        self.texts = texts
        self.T = T
        self.solve_s = 0.0  # a running mean of the solve time, for the input-delay hint
        self._delay_hint_at = -np.inf
        self._bound_told = 0  # axes whose disturbance estimate at its bound was announced (bits)

    def observer_bound(self, at_bound: int, bound) -> None:
        """Once per axis and run: the disturbance estimate sits at its bound (counted in the summary)."""
        new = at_bound & ~self._bound_told
        if not new:
            return
        self._bound_told |= new
        axes = [name for i, name in enumerate("XYZN") if new & (1 << i)]
        self.texts.statustext("disturbance estimate at its bound on " + ", ".join(
            f"{a} ({bound['XYZN'.index(a)]:.1f})" for a in axes) + ": trim/ballast or [observer] bounds",
            mav.MAV_SEVERITY_WARNING)

    def tick(self, sample, out, mode: int, phase: int, item: int, applied: np.ndarray, solve_ms: float) -> None:
        """A tick's figures; ``phase`` -1 and ``item`` -1 outside a mission, ``applied``: the command
        as the output will apply it (quantised), ``solve_ms``: from the sample's arrival to its command."""
        gcs = self.gcs
        # On the vehicle's clock: to the ground station we and the relayed telemetry are one system.
        t_ms = int(1e3 * sample.t) & 0xFFFFFFFF
        err = float(np.linalg.norm(sample.x[:3] - out.reference[:3]))
        self.solve_s += 0.1 * (1e-3 * solve_ms - self.solve_s)
        values = {b"solve_ms": solve_ms,
                  b"sqp_it": float(out.result.iterations if out.result is not None else 0)}
        rtt = self.round_trip.median_s
        if rtt is not None:
            values[b"link_rtt"] = rtt
        if np.isfinite(err):
            values[b"err_3d"] = err
        for name, value in values.items():
            msg = self.ep.encoder.named_value_float_encode(t_ms, name, float(value))
            self.ep.send(msg)
            if gcs is not None and not gcs.shared:  # shared: the router's one link already has it
                gcs.send(msg)
        if gcs is not None and np.all(np.isfinite(out.reference)):
            gcs.send(position_target_message(gcs.ep, t_ms, out.reference))
        res = out.result
        record = tick_record(gcs.ep if gcs is not None else self.ep, sample.t, phase, item, mode,
                             sample.x, out.reference, applied, out.d_hat, solve_ms,
                             res.iterations if res is not None else 0, res.status if res is not None else "none",
                             out.kind)
        if gcs is not None:
            gcs.send(record)
        elif self.tlog is not None:
            self.tlog.write(self.ep.pack(record))  # no ground station: the record still goes in the log

    def delay_hint(self, configured: float) -> None:
        """Say so (once a minute) when the measured delay and NMPC_DELAY (``configured``) disagree by much.

        A command acts about one round trip plus the solve after its sample was taken
        (companion/link/timesync.py); a gap of more than 0.1 T (at least 50 ms) is worth a word.
        """
        rtt = self.round_trip.median_s
        if rtt is None or self.round_trip.count < 5:
            return
        measured = rtt + self.solve_s
        now = time.monotonic()
        if abs(measured - configured) > max(0.05, 0.1 * self.T) and now >= self._delay_hint_at:
            self._delay_hint_at = now + DELAY_HINT_PERIOD_S  # the figures change: limited by time, not text
            self.texts.statustext(f"link: round trip {rtt:.2f} s + solve {1e3 * self.solve_s:.0f} ms; "
                                  f"NMPC_DELAY {configured:.2f} s, {measured:.2f} would match",
                                  mav.MAV_SEVERITY_NOTICE)
