"""The companion beside an autopilot (the onboard profile): ArduSub's rules read at connection, the
engage check, and the autopilot's mission downloaded to fly.

The companion is the vehicle's onboard computer here (its system id, component 191): ArduSub is the
autopilot the ground station talks to, plans and uploads missions to, and arms. The companion takes
control only when engaged (MISSION_START or DO_SET_MODE addressed to component 191) while ArduSub is
armed in MANUAL, and gives it back (app/supervisor.Release) at the pilot's first stick, on ArduSub's
mode or armed state changing, on its own failsafes and when told. docs/ardusub.md.

Threads: :meth:`Beside.on_vehicle_message` is called by the vehicle link's reader (every message
from the autopilot); :meth:`connect` by the control loop's thread at start; :meth:`fetch_mission` by
whoever needs the mission (the connection, the ground link's command worker before engaging), never
by the reader (it waits for the reader to feed the download). The download is under ``_lock``.
"""

from __future__ import annotations

import threading
import time
from collections import deque

from companion.app.handover import ARDUSUB_MANUAL, RULE_PARAMS, AutopilotRules, mode_name
from companion.link.mavlink import Received, mav
from companion.link.mission_client import MissionDownload, MissionWatch
from companion.link.missions import item_to_json

#: How long a mission download may take before it is given up [s] (ArduPilot answers at once).
DOWNLOAD_TIMEOUT_S = 10.0
#: How long an engage waits for a just-armed vehicle's armed state to be believed [s].
ARM_SETTLE_S = 3.0


class Beside:
    def __init__(self, comp, link, alias, autopilot: tuple[int, int]) -> None:
        self.comp = comp  # the process: statustext, note, gcs (the mission store), output, cfg
        self.link = link  # the vehicle link: read_params, vehicle_armed, vehicle_mode
        self.alias = alias  # the identity thrust goes out with (ArduSub's MAV_GCS_SYSID, our component)
        self.autopilot = autopilot
        self.rules = AutopilotRules()
        self._lock = threading.Lock()
        self._download: MissionDownload | None = None
        self._done = threading.Event()
        self.texts: deque[tuple[float, str]] = deque(maxlen=8)  # the autopilot's last STATUSTEXTs (when, text)
        self.watch = MissionWatch(autopilot)  # its MISSION_CURRENT: a new item count is a new mission
        self.watch_primed = False
        self._fetching = threading.Lock()  # one download at a time (a change and an engage may meet)
        self._present: tuple[str, ...] | None = None  # the rule parameters the autopilot has

    # ----- the reader thread ----------------------------------------------------------------------
    def on_vehicle_message(self, rx: Received) -> None:
        kind = rx.msg.get_type()
        if kind == "STATUSTEXT":
            self.texts.append((rx.rx_time, str(rx.msg.text)))
            return
        if kind == "MISSION_CURRENT":
            if self.watch.update(rx.msg) and self.watch_primed:
                self._refetch_in_background()
            self.watch_primed = True  # the first one is the mission connect() reads
            return
        if kind not in MissionDownload.MESSAGES:
            return
        with self._lock:
            dl = self._download
            if dl is not None:
                dl.on_message(rx)
                if dl.finished:
                    self._done.set()

    def _refetch_in_background(self, what: str = "changed, not read") -> None:
        """Read the autopilot's mission on a thread of its own (at connection; when its MISSION_CURRENT
        says it changed, from the reader's thread, which must not wait for the download)."""
        def run() -> None:
            why = self.fetch_mission()
            if why is not None:
                self.comp.note(f"the autopilot's mission {what}: {why}")
        threading.Thread(target=run, name="mission-fetch", daemon=True).start()

    # ----- connection -------------------------------------------------------------------------------
    def connect(self) -> None:
        """Read ArduSub's rules, adopt its GCS id for thrust, say what it will do; fetch its mission."""
        comp = self.comp
        self.read_rules()
        comp.statustext(self.rules.describe(), mav.MAV_SEVERITY_INFO)
        why = self.rules.refusal(comp.tunables.transport, comp.cfg.refresh_s)
        if why is not None:
            comp.statustext(why, mav.MAV_SEVERITY_ERROR)
        self._refetch_in_background("not read")  # the companion is ready meanwhile; engaging reads it again

    def read_rules(self) -> None:
        """ArduSub's parameters that decide whether our thrust acts (at connection and each engage).

        At connection every name is asked for (a firmware has MAV_GCS_SYSID or SYSID_MYGCS, not both,
        and an absent one costs the whole timeout); at an engage only those it answered then."""
        names = self._present or RULE_PARAMS
        values = self.link.read_params(names, 3.0 if self._present is None else 1.0)
        if self._present is None:
            self._present = tuple(n for n in RULE_PARAMS if n in values) or None
        elif set(values) != set(self._present):
            return  # not all answered now: keep what was read before
        self.rules = AutopilotRules.from_params(values)
        self.alias.set_identity(self.rules.thrust_sysid(), self.alias.component_id)
        self.adapt(self.comp.output)

    def adapt(self, output) -> None:
        """An output to ArduSub's rules: MANUAL_CONTROL divided by its joystick gain (said once when
        full thrust is then out of reach)."""
        gain = self.rules.js_gain
        if gain is not None and hasattr(output, "set_gain"):
            try:
                notice = output.set_gain(gain)
            except ValueError as exc:  # a gain of 0 or less: refused at engage (AutopilotRules.refusal)
                self.comp.note(f"JS_GAIN_DEFAULT {gain!r}: {exc}")
                return
            if notice:
                self.comp.statustext(notice, mav.MAV_SEVERITY_WARNING)

    def thrust_refusal(self) -> str | None:
        return self.rules.refusal(self.comp.tunables.transport, self.comp.cfg.refresh_s)

    # ----- engaging ---------------------------------------------------------------------------------
    def engage_refusal(self) -> str | None:
        """Why the companion may not take control now (None: it may)."""
        # Just armed (a ground station's ARM, then MISSION_START at once): the armed state is believed
        # after two heartbeats (app/vehicle.py), so wait for them, unless a heartbeat that came after
        # this request says disarmed.
        t0 = time.monotonic()
        while not self.link.vehicle_armed and time.monotonic() < t0 + ARM_SETTLE_S:
            fresh = self.link.vehicle_heartbeat is not None and self.link.vehicle_heartbeat > t0
            if fresh and not self.link.heartbeat_says_armed:
                break
            time.sleep(0.05)
        if not self.link.vehicle_armed:
            return "arm ArduSub in MANUAL first"
        if self.link.vehicle_mode != ARDUSUB_MANUAL:
            return f"ArduSub is in {mode_name(self.link.vehicle_mode)}: the companion flies in MANUAL"
        gcs = self.comp.gcs
        if gcs is not None and gcs.pilot_streaming():
            return "a ground station streams MANUAL_CONTROL (a joystick), which ArduSub would mix with ours: " \
                   "disable it, then engage"
        self.read_rules()  # a parameter changed in the ground station since the connection counts
        return self.thrust_refusal()

    def fetch_mission(self, timeout_s: float = DOWNLOAD_TIMEOUT_S) -> str | None:
        """Download the autopilot's mission into the mission store (what AUTO flies); why not, or None."""
        comp = self.comp
        if comp.gcs is None:
            return "no ground link ([gcs] enabled = false)"
        with self._fetching:
            return self._fetch(timeout_s)

    def _fetch(self, timeout_s: float) -> str | None:
        comp = self.comp
        ep = self.link.ep
        with self._lock:
            self._done.clear()
            self._download = dl = MissionDownload(ep, self.autopilot)
            dl.start(time.monotonic())
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self._done.wait(0.1):
                break
            with self._lock:
                dl.service(time.monotonic())
                if dl.finished:
                    break
        with self._lock:
            self._download = None
        if not dl.done:
            return dl.reason or f"no answer from {self.autopilot[0]}/{self.autopilot[1]} in {timeout_s:g} s"
        items = list(dl.items)
        if [item_to_json(i) for i in items] != [item_to_json(i) for i in comp.gcs.missions.items]:  # NaN-exact
            try:
                comp.store_mission(items)  # saved; a mission being flown gives way (hold; engage flies the new)
            except (OSError, ValueError) as exc:
                comp.note(f"the autopilot's mission not saved: {exc}")
        comp.gcs.missions.set_items(items, 1 if len(items) > 1 else 0)
        n = max(0, len(items) - 1)
        comp.statustext(f"the autopilot's mission: {n} item{'s' if n != 1 else ''}", mav.MAV_SEVERITY_INFO)
        return None

    def last_texts(self, since: float) -> list[str]:
        """The autopilot's STATUSTEXTs since ``since`` (monotonic) [s]."""
        return [text for t, text in list(self.texts) if t >= since]
