"""The mission download client (companion.link.mission_client): unit tests fed with messages a pymavlink
encoder built, then against ArduSub's own SITL (tests/ardusub_rig.py): a mission uploaded by MAVProxy's
``wp load`` on the ground-station router, downloaded by the client on the companion's router."""

from __future__ import annotations

import math
import struct
import sys
import time
from pathlib import Path

import pytest

from companion.link import mavlink
from companion.link.mavlink import Received, mav
from companion.link.mission_client import MissionDownload, MissionWatch, mission_id_of, opaque_id_of
from companion.link.missions import item_from_int
from tests import ardusub_rig
from tests.ardusub_rig import MAVPROXY, Console, write_wpl

AP = (1, 1)
US = (1, 191)
ADDR = ("127.0.0.1", 14555)
ardusub = ardusub_rig.ardusub  # the module-scoped fixture: one ArduSub start for this module


# ----- unit tests: messages from a pymavlink encoder, parsed back as the link would ----------------
class FakeLink:
    """Records what the download sends (the Endpoint's .encoder / .send)."""

    def __init__(self, system_id: int = 1, component_id: int = 191) -> None:
        self.encoder = mavlink.encoder(system_id, component_id)
        self.sent: list = []

    def send(self, msg, to=None) -> None:
        mavlink.pack(self.encoder, msg)
        self.sent.append(msg)

    def kinds(self) -> list[str]:
        out = []
        for m in self.sent:
            k = m.get_type()
            if k == "MISSION_REQUEST_INT":
                k += f"({m.seq})"
            elif k == "MISSION_ACK":
                k += f"({m.type})"
            out.append(k)
        return out


def parse(buf: bytes):
    parser = mav.MAVLink(None)
    (msg,) = parser.parse_buffer(buf)
    return msg


def received(msg, src=AP, t: float = 0.0) -> Received:
    """``msg`` as sent by ``src``: packed, then parsed as a receiver would (so its raw frame is there)."""
    buf = mavlink.pack(mavlink.encoder(*src), msg)
    return Received(parse(buf), ADDR, t, buf)


ENC = mavlink.encoder(*AP)


def count(n: int, to=US, mission_type: int = 0):
    return ENC.mission_count_encode(to[0], to[1], n, mission_type)


def item(seq: int, to=US, lat: float = 33.81, lon: float = -118.39, z: float = -5.0, frame: int = 3):
    return ENC.mission_item_int_encode(to[0], to[1], seq, frame, mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                       int(round((lat + seq * 1e-4) * 1e7)), int(round(lon * 1e7)), z, 0)


def test_count_zero_is_an_empty_mission():
    link = FakeLink()
    dl = MissionDownload(link)
    dl.start(0.0)
    assert link.kinds() == ["MISSION_REQUEST_LIST"]
    assert link.sent[0].target_system == 1 and link.sent[0].target_component == 1
    assert dl.on_message(received(count(0), t=0.1))
    assert dl.done and dl.items == [] and dl.mission_items == [] and dl.home is None
    assert link.kinds()[-1] == f"MISSION_ACK({mav.MAV_MISSION_ACCEPTED})"


def test_count_one_is_home_only():
    link = FakeLink()
    dl = MissionDownload(link)
    dl.start(0.0)
    dl.on_message(received(count(1)))
    dl.on_message(received(item(0)))
    assert dl.done and dl.home is not None and dl.mission_items == []


def test_a_normal_download_in_order():
    link = FakeLink()
    finished = []
    dl = MissionDownload(link, on_finished=finished.append)
    dl.start(0.0)
    dl.on_message(received(count(3), t=0.1))
    sent = [received(item(s), t=0.2 + s) for s in range(3)]
    for rx in sent:
        assert dl.on_message(rx)
    assert link.kinds() == ["MISSION_REQUEST_LIST", "MISSION_REQUEST_INT(0)", "MISSION_REQUEST_INT(1)",
                            "MISSION_REQUEST_INT(2)", f"MISSION_ACK({mav.MAV_MISSION_ACCEPTED})"]
    assert dl.done and finished == [dl]
    assert dl.items == [item_from_int(rx.msg) for rx in sent]
    assert [i.seq for i in dl.mission_items] == [1, 2]
    assert math.isclose(dl.items[2].x, 33.8102, abs_tol=1e-7) and dl.items[2].z == -5.0
    assert dl.stats.resends == 0


def test_a_lost_item_is_requested_again_after_the_timeout():
    link = FakeLink()
    dl = MissionDownload(link, timeout_s=1.5)
    dl.start(0.0)
    dl.on_message(received(count(3), t=0.1))
    dl.on_message(received(item(0), t=0.2))       # item 1 is asked for at 0.2 ... and lost
    dl.service(1.0)
    assert link.kinds()[-1] == "MISSION_REQUEST_INT(1)" and len(link.sent) == 3  # not yet
    dl.service(1.8)
    assert link.kinds()[-1] == "MISSION_REQUEST_INT(1)" and len(link.sent) == 4 and dl.stats.resends == 1
    dl.on_message(received(item(1), t=1.9))
    dl.on_message(received(item(1), t=1.95))      # a duplicate (both requests answered): ignored
    dl.on_message(received(item(2), t=2.0))
    assert dl.done and [i.seq for i in dl.items] == [0, 1, 2]


def test_messages_not_from_the_autopilot_or_not_for_us_are_ignored():
    link = FakeLink()
    dl = MissionDownload(link)
    dl.start(0.0)
    assert not dl.on_message(received(count(5), src=(255, 190)))        # another component's count
    assert not dl.on_message(received(count(5, to=(255, 190))))         # the autopilot's answer to a GCS
    assert not dl.on_message(received(count(5, to=(1, 192))))           # ... to another companion
    assert not dl.on_message(received(count(5, mission_type=1)))        # a fence download
    assert dl.state == "count" and dl.stats.ignored == 4
    dl.on_message(received(count(2)))
    assert not dl.on_message(received(item(0), src=(2, 1)))
    assert not dl.on_message(received(item(0, to=(255, 190))))
    assert dl.state == "items" and dl.items == []
    dl.on_message(received(item(0)))
    dl.on_message(received(item(1)))
    assert dl.done and len(dl.items) == 2


def test_items_out_of_order_are_refused():
    link = FakeLink()
    dl = MissionDownload(link)
    dl.start(0.0)
    dl.on_message(received(count(3)))
    dl.on_message(received(item(0)))
    assert dl.on_message(received(item(2)))      # 1 was asked for: refused, asked for again
    assert [i.seq for i in dl.items] == [0] and link.kinds()[-1] == "MISSION_REQUEST_INT(1)"
    assert dl.stats.out_of_order == 1
    dl.on_message(received(item(1)))
    dl.on_message(received(item(2)))
    assert dl.done and [i.seq for i in dl.items] == [0, 1, 2]


def test_it_gives_up_after_the_retries_with_a_reason():
    link = FakeLink()
    dl = MissionDownload(link, timeout_s=1.5, retries=3)
    dl.start(0.0)
    t = 0.0
    while not dl.finished and t < 60:
        t += 0.1
        dl.service(t)
    assert dl.failed and "no MISSION_COUNT from 1/1 after 4 MISSION_REQUEST_LIST" in dl.reason
    assert 4 * 1.5 <= t < 4 * 1.5 + 0.5  # four requests 1.5 s apart, then the last one's timeout
    assert link.kinds() == ["MISSION_REQUEST_LIST"] * 4 + [f"MISSION_ACK({mav.MAV_MISSION_OPERATION_CANCELLED})"]
    # The same while the items come: the count restores the retries, then item 1 never comes.
    link = FakeLink()
    dl = MissionDownload(link, timeout_s=1.5, retries=2)
    dl.start(0.0)
    dl.service(1.6)
    dl.on_message(received(count(4), t=1.7))
    dl.on_message(received(item(0), t=1.8))
    for k in range(1, 80):
        dl.service(1.8 + 0.1 * k)
    assert dl.failed and dl.reason.startswith("item 1 of 4 never came from 1/1 after 3 MISSION_REQUEST_INT")
    assert link.kinds().count("MISSION_REQUEST_INT(1)") == 3


def test_an_error_ack_fails_the_download():
    link = FakeLink()
    dl = MissionDownload(link)
    dl.start(0.0)
    dl.on_message(received(ENC.mission_ack_encode(1, 191, mav.MAV_MISSION_DENIED, 0)))
    assert dl.failed and "MAV_MISSION_DENIED" in dl.reason


def test_a_new_count_restarts_the_items():
    link = FakeLink()
    dl = MissionDownload(link)
    dl.start(0.0)
    dl.on_message(received(count(3)))
    dl.on_message(received(item(0)))
    assert not dl.on_message(received(count(3)))  # the answer to a resent request list: nothing new
    dl.on_message(received(count(2)))             # the mission changed
    assert link.kinds()[-1] == "MISSION_REQUEST_INT(0)" and dl.items == []
    dl.on_message(received(item(0)))
    dl.on_message(received(item(1)))
    assert dl.done and dl.count == 2


def frame_v2(msg_id: int, crc_extra: int, payload: bytes, src=AP) -> bytes:
    """A MAVLink 2 frame with ``payload`` (extension fields pymavlink's dialect may not define)."""
    payload = payload.rstrip(b"\0") or b"\0"  # MAVLink 2 trims trailing zeros
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, src[0], src[1], msg_id & 0xFFFF, msg_id >> 16)
    crc = mav.x25crc(header[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def test_mission_id_and_opaque_id_from_the_raw_frame():
    current = parse(frame_v2(42, mav.MAVLink_mission_current_message.crc_extra,
                             struct.pack("<HHBBIII", 2, 3, 2, 0, 0xDEADBEEF, 7, 9)))
    assert current.get_type() == "MISSION_CURRENT" and current.seq == 2
    assert mission_id_of(current) == 0xDEADBEEF
    short = parse(frame_v2(42, mav.MAVLink_mission_current_message.crc_extra, struct.pack("<HHBB", 2, 3, 2, 0)))
    assert mission_id_of(short) == 0  # an autopilot without mission ids
    cnt = parse(frame_v2(44, mav.MAVLink_mission_count_message.crc_extra, struct.pack("<HBBBI", 4, 1, 191, 0, 1234)))
    assert cnt.count == 4 and opaque_id_of(cnt) == 1234
    watch = MissionWatch()
    assert watch.update(current) and not watch.update(current) and watch.ids_supported
    assert watch.update(short)                   # id 0: a change too (the id went away)
    assert not watch.update(short)
    longer = parse(frame_v2(42, mav.MAVLink_mission_current_message.crc_extra, struct.pack("<HHBB", 2, 4, 2, 0)))
    assert watch.update(longer)                  # no ids: the item count still shows
    with pytest.raises(ValueError):
        mission_id_of(cnt)


# ----- against ArduSub ------------------------------------------------------------------------------
def _wait(pred, timeout_s: float, what: str, tick=None):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if tick is not None:
            tick()
        got = pred()
        if got:
            return got
    raise AssertionError(f"{what}: not within {timeout_s:g} s")


def test_rig_routes_between_its_routers(ardusub):
    """A client on router 0 (255/190) and one on router 1 (1/191) see each other through ArduSub."""
    gcs = ardusub.gcs_connection()
    comp = ardusub.companion_endpoint()
    try:
        t0 = time.monotonic()
        seen: dict[str, float] = {}
        last = [0.0]

        def tick():
            if time.monotonic() - last[0] > 0.5:
                gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
                comp.send(comp.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                        0, 0, mav.MAV_STATE_ACTIVE))
                last[0] = time.monotonic()
            for rx in comp.poll(0.02):
                m = rx.msg
                if m.get_type() == "PARAM_REQUEST_LIST" and (m.get_srcSystem(), m.get_srcComponent()) == (255, 190):
                    assert (m.target_system, m.target_component) == (1, 191)
                    seen.setdefault("param_request_list", time.monotonic() - t0)

        def gcs_sees_companion():
            m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
            return m is not None and (m.get_srcSystem(), m.get_srcComponent()) == (1, 191) and \
                m.type == mav.MAV_TYPE_ONBOARD_CONTROLLER

        _wait(gcs_sees_companion, 10, "router 0 sees the router-1 client's heartbeat", tick)
        seen["heartbeat"] = time.monotonic() - t0
        t1 = time.monotonic()
        for _ in range(3):  # once is enough; a lost datagram on loopback would not fail the rig check
            gcs.mav.param_request_list_send(1, 191)
            try:
                _wait(lambda: "param_request_list" in seen, 2, "PARAM_REQUEST_LIST", tick)
                break
            except AssertionError:
                continue
        assert "param_request_list" in seen, "PARAM_REQUEST_LIST(1, 191) from router 0 never reached router 1"
        print(f"\nrouting: heartbeat seen after {seen['heartbeat']:.2f} s, PARAM_REQUEST_LIST after "
              f"{seen['param_request_list'] - (t1 - t0):.3f} s; ArduSub ready after {ardusub.ready_s:.1f} s "
              f"({ardusub.milestones})")
    finally:
        gcs.close()
        comp.close()


FIRST = [(33.8104130, -118.3937670, -2.0), (33.8105130, -118.3935670, -5.0), (33.8103130, -118.3934670, 0.0)]
SECOND = [(33.8106130, -118.3938670, -3.5), (33.8102130, -118.3936670, -1.25)]            # one fewer
THIRD = [(33.8101130, -118.3939670, -4.0), (33.8107130, -118.3933670, -6.5)]              # as many
#: MISSION_ITEM_INT frames and their float-coordinate twins (ArduPilot sends back the latter).
SAME_FRAME = {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
              mav.MAV_FRAME_GLOBAL_INT: mav.MAV_FRAME_GLOBAL}


def _frame(f: int) -> int:
    return SAME_FRAME.get(f, f)


class Companion:
    """The client's side: an Endpoint on router 1 (1/191), heartbeating, watching MISSION_CURRENT."""

    def __init__(self, rig) -> None:
        self.ep = rig.companion_endpoint()
        self.watch = MissionWatch(source=AP)
        self.currents: list[tuple[float, object, bool]] = []  # (rx time, MISSION_CURRENT, watch said changed)
        self.last_hb = 0.0

    def pump(self, dl: MissionDownload | None = None, timeout: float = 0.05) -> None:
        now = time.monotonic()
        if now - self.last_hb > 1.0:
            self.ep.send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                          0, 0, mav.MAV_STATE_ACTIVE))
            self.last_hb = now
        for rx in self.ep.poll(timeout):
            m = rx.msg
            if m.get_type() == "MISSION_CURRENT" and (m.get_srcSystem(), m.get_srcComponent()) == AP:
                self.currents.append((rx.rx_time, m, self.watch.update(m)))
            if dl is not None:
                dl.on_message(rx)
        if dl is not None:
            dl.service(time.monotonic())

    def download(self, timeout_s: float = 30.0) -> MissionDownload:
        dl = MissionDownload(self.ep, target=AP)
        t0 = time.monotonic()
        dl.start(t0)
        while not dl.finished and time.monotonic() - t0 < timeout_s:
            self.pump(dl)
        assert dl.done, f"download: {dl.state} {dl.reason}"
        dl.elapsed_s = time.monotonic() - t0  # type: ignore[attr-defined]
        return dl

    def drain(self) -> int:
        """Take what has queued up (a message's rx_time is when it is polled); the count of MISSION_CURRENTs."""
        for _ in range(100):
            before = len(self.currents)
            self.pump(timeout=0.01)
            if len(self.currents) == before:
                break
        return len(self.currents)

    def current_after(self, since: int, timeout_s: float = 10.0) -> tuple[object, bool]:
        """A MISSION_CURRENT sent after now (the second one polled after draining the queue: they come
        about 1 Hz), and whether the watch said "changed" for any of those from index ``since`` on."""
        after = time.monotonic()
        end = after + timeout_s
        while time.monotonic() < end:
            self.pump()
            fresh = [m for t, m, _ in self.currents if t > after]
            if len(fresh) >= 2:
                return fresh[-1], any(c for _, _, c in self.currents[since:])
        raise AssertionError(f"no MISSION_CURRENT from 1/1 on the companion's router within {timeout_s:g} s")

    def close(self) -> None:
        self.ep.close()


def _upload(console: Console, path: Path, n: int) -> None:
    console.send(f"wp load {path}")
    console.expect(rf"Sent all {n} waypoints", 30)


def _check(dl: MissionDownload, uploaded: list[tuple[float, float, float]], rig) -> None:
    assert dl.count == 1 + len(uploaded), f"MISSION_COUNT {dl.count}: home + {len(uploaded)} expected"
    home = dl.home
    assert home is not None and home.seq == 0 and home.command == mav.MAV_CMD_NAV_WAYPOINT
    assert abs(home.x - rig.home[0]) < 1e-3 and abs(home.y - rig.home[1]) < 1e-3, home  # ArduSub's own home
    got = dl.mission_items
    assert [i.seq for i in got] == list(range(1, len(uploaded) + 1))
    for it, (lat, lon, alt) in zip(got, uploaded):
        assert it.command == mav.MAV_CMD_NAV_WAYPOINT
        assert _frame(it.frame) == _frame(mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT), it
        # MAVProxy sends int(lat * 1e7) (truncated); ArduPilot keeps 1e-7 deg and cm.
        assert abs(it.x - lat) <= 1.5e-7 and abs(it.y - lon) <= 1.5e-7, (it, lat, lon)
        assert abs(it.z - alt) <= 0.005, (it, alt)


def test_download_what_mavproxy_uploaded_and_watch_the_mission_change(ardusub, tmp_path):
    """MAVProxy's ``wp load`` (router 0) uploads home + 3 waypoints, then home + 2, then home + 2 others;
    the client (router 1, 1/191) downloads each and MISSION_CURRENT tells (or not) that it changed."""
    comp = Companion(ardusub)
    console = None
    try:
        empty = comp.download()  # before any upload: ArduSub's mission is home only
        cur_empty, _ = comp.current_after(comp.drain())
        gcs_dir = tmp_path / "gcs"
        gcs_dir.mkdir()
        host, port = ardusub.gcs_address
        console = Console([sys.executable, str(MAVPROXY), f"--master=udpout:{host}:{port}", "--source-system", "255",
                           "--source-component", "190", "--target-system", "1", "--target-component", "1",
                           "--default-modules", "wp", "--streamrate", "-1", "--state-basedir", str(gcs_dir)], gcs_dir)
        console.expect(r"Detected vehicle 1:1", 30)
        runs = []
        for name, wps in (("first", FIRST), ("second", SECOND), ("third", THIRD)):
            since = comp.drain()
            _upload(console, write_wpl(tmp_path / f"{name}.waypoints", wps), 1 + len(wps))
            comp.drain()
            current, changed = comp.current_after(since)
            dl = comp.download()
            _check(dl, wps, ardusub)
            runs.append((name, dl, current, changed))
        report = [f"empty: count {empty.count}, opaque_id {empty.opaque_id}, mission_id {mission_id_of(cur_empty)}, "
                  f"total {cur_empty.total}, home {empty.home}"]
        for name, dl, current, changed in runs:
            report.append(f"{name}: count {dl.count}, opaque_id {dl.opaque_id}, mission_id {mission_id_of(current)}, "
                          f"total {current.total}, watch changed {changed}, download {dl.elapsed_s * 1e3:.0f} ms")
        report.append(f"first items: {runs[0][1].items}")
        print("\n" + "\n".join(report))

        assert empty.done and empty.mission_items == [] and empty.count in (0, 1)
        ids = [mission_id_of(cur_empty)] + [mission_id_of(c) for _, _, c, _ in runs]
        totals = [cur_empty.total] + [c.total for _, _, c, _ in runs]
        assert totals == [0, 3, 2, 2]  # MISSION_CURRENT.total excludes home
        if comp.watch.ids_supported:  # an ArduPilot that sends mission ids: every upload changes it
            assert len(set(ids)) == len(ids), ids
            assert all(changed for *_, changed in runs)
            assert [dl.opaque_id for _, dl, _, _ in runs] == ids[1:]
        else:  # this ArduSub: mission_id 0 throughout; only a change of the item count shows
            assert ids == [0, 0, 0, 0]
            assert [changed for *_, changed in runs] == [True, True, False]
    finally:
        if console is not None:
            console.close()
        comp.close()
