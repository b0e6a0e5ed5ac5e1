"""The signing checks, live: a companion with a key, and ground stations on loopback sockets that
send it every kind of command unsigned, signed with a wrong key, replayed, and properly signed.

:func:`signing_checks` returns the ``signing`` part of ``companion bench faults --json``::

    {"unsigned_refused": 6, "bad_sig_refused": 6, "replay_refused": 12, "signed_accepted": 6,
     "read_only_unsigned_accepted": 3, "tried": {"unsigned": 6, "bad_sig": 6, "replay": 12, "signed": 6,
     "read_only_unsigned": 3}, "ok": true, "wall_s": 2.1}

A command counts as refused when the companion counted it (the link's unsigned / bad-signature /
replay counter went up by one for it) and it had no effect: no answer came (no PARAM_VALUE,
COMMAND_ACK, MISSION_REQUEST_INT or MISSION_ACK) and the parameter kept its value. A signed one counts
as accepted when its answer came. ``ok``: everything refused that must be, everything signed accepted.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.link import mavlink
from companion.link.mavlink import Endpoint, Message, mav
from companion.protocol.enums import Mode

WAIT_S = 0.6  # how long an answer may take on loopback before a command counts as unanswered


def _commands(enc, target: tuple[int, int], value: float) -> list[tuple[str, Message, Callable[[Message], bool]]]:
    """(name, message, is-its-answer) for each kind of command that changes something."""
    mode = (mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.MANUAL)

    def ack(cmd: int) -> Callable[[Message], bool]:
        return lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd

    return [
        ("PARAM_SET", enc.param_set_encode(*target, b"MIS_SPEED", value, mav.MAV_PARAM_TYPE_REAL32),
         lambda m: m.get_type() == "PARAM_VALUE" and mavlink.param_id(m) == "MIS_SPEED"),
        ("COMMAND_LONG DO_SET_MODE", enc.command_long_encode(*target, mode[0], 0, mode[1], mode[2], 0, 0, 0, 0, 0),
         ack(mode[0])),
        ("COMMAND_INT DO_SET_MODE", enc.command_int_encode(*target, 0, mode[0], 0, 0, mode[1], mode[2], 0, 0, 0, 0,
                                                             0.0), ack(mode[0])),
        ("COMMAND_LONG ARM", enc.command_long_encode(*target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0,
                                                     0), ack(mav.MAV_CMD_COMPONENT_ARM_DISARM)),
        ("MISSION_COUNT", enc.mission_count_encode(*target, 3, 0),
         lambda m: m.get_type() == "MISSION_REQUEST_INT"),
        ("MISSION_CLEAR_ALL", enc.mission_clear_all_encode(*target, 0), lambda m: m.get_type() == "MISSION_ACK"),
    ]


def _read_only(enc, target: tuple[int, int]) -> list[tuple[str, Message, Callable[[Message], bool]]]:
    return [
        ("PARAM_REQUEST_READ", enc.param_request_read_encode(*target, b"MIS_SPEED", -1),
         lambda m: m.get_type() == "PARAM_VALUE" and mavlink.param_id(m) == "MIS_SPEED"),
        ("MISSION_REQUEST_LIST", enc.mission_request_list_encode(*target, 0),
         lambda m: m.get_type() == "MISSION_COUNT"),
        ("HEARTBEAT", enc.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4), None),
    ]


class _Station:
    """A ground station on its own socket (system 255, component 190 unless told)."""

    def __init__(self, to: tuple[str, int], key: bytes | None, component_id: int = 190) -> None:
        self.ep = Endpoint(peers=[to], system_id=255, component_id=component_id, learn_peers=False)
        if key is not None:
            self.ep.setup_signing(key)
        self.to = to
        self.inbox: list[Message] = []
        self.texts: list[str] = []
        self.ep.send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))

    def collect(self, seconds: float, until: Callable[[list[Message]], bool] | None = None) -> list[Message]:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            batch = [rx.msg for rx in self.ep.poll(0.02)]
            self.inbox.extend(batch)
            self.texts.extend(m.text for m in batch if m.get_type() == "STATUSTEXT")
            if until is not None and until(self.inbox):
                break
        return self.inbox

    def close(self) -> None:
        self.ep.close()


def _make_companion(state_dir: Path, key_file: Path):
    from companion.app.config import GcsConfig
    from companion.config import load_controller, load_mission, load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.runtime import Companion, CompanionConfig
    from companion.sim import load_dt_model

    params = load_vehicle()
    ctrl = load_controller("nn1")
    paper = load_mission("paper")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, paper, ctrl.observer_gain, ctrl.observer_bound)
    cfg = CompanionConfig(vehicle_address=("127.0.0.1", 9), state_dir=str(state_dir), gcs=GcsConfig(peers=()),
                          signing_key_file=str(key_file))
    comp = Companion(cfg, ap, params.full_scale_array, missions={"paper": paper})
    comp.start()
    return comp


def _close(comp) -> None:
    comp.stop()
    for th in comp._threads:
        th.join(timeout=2.0)
    if comp.gcs is not None:
        comp.gcs.close()
    comp.ep.close()


def signing_checks() -> dict[str, Any]:
    """Run the checks against a fresh in-process companion (random key); see the module docstring."""
    wall0 = time.monotonic()
    key = os.urandom(32)
    wrong = os.urandom(32)
    with tempfile.TemporaryDirectory() as tmp:
        key_file = Path(tmp) / "signing.key"
        fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(key)
        comp = _make_companion(Path(tmp) / "state", key_file)
        stations: list[_Station] = []
        try:
            gl = comp.gcs
            assert gl is not None
            to = gl.ep.address
            target = (gl.ep.system_id, gl.ep.component_id)
            stats = gl.ep.stats
            result: dict[str, Any] = {}
            tried: dict[str, int] = {}

            def refused(station: _Station, sends: list[tuple[str, Callable[[Message], bool] | None]],
                        counter: str, send: Callable[[], None]) -> int:
                before = getattr(stats, counter)
                station.inbox.clear()
                send()
                got = station.collect(WAIT_S)
                counted = getattr(stats, counter) - before
                answered = sum(1 for _, is_answer in sends if is_answer and any(is_answer(m) for m in got))
                return min(counted, len(sends) - answered)

            speed0 = comp.table.values["MIS_SPEED"]
            # 1. unsigned
            plain = _Station(to, None)
            stations.append(plain)
            cmds = _commands(plain.ep.encoder, target, 0.41)
            n = refused(plain, [(c[0], c[2]) for c in cmds], "rx_unsigned_refused",
                        lambda: [plain.ep.send(c[1]) for c in cmds])
            result["unsigned_refused"], tried["unsigned"] = n, len(cmds)
            # 2. signed with another key
            bad = _Station(to, wrong, component_id=191)
            stations.append(bad)
            cmds = _commands(bad.ep.encoder, target, 0.42)
            n = refused(bad, [(c[0], c[2]) for c in cmds], "rx_bad_signature",
                        lambda: [bad.ep.send(c[1]) for c in cmds])
            result["bad_sig_refused"], tried["bad_sig"] = n, len(cmds)
            unchanged = comp.table.values["MIS_SPEED"] == speed0
            # 3. signed: each answered; the packets kept for the replays
            good = _Station(to, key, component_id=192)
            stations.append(good)
            accepted = 0
            captured: list[tuple[bytes, Callable[[Message], bool]]] = []
            for _name, msg, is_answer in _commands(good.ep.encoder, target, 0.43):
                buf = good.ep.pack(msg)
                captured.append((buf, is_answer))
                good.inbox.clear()
                good.ep.send_raw(buf, [to])
                got = good.collect(2.0, lambda ms, f=is_answer: any(f(m) for m in ms))
                accepted += any(is_answer(m) for m in got)
            result["signed_accepted"], tried["signed"] = accepted, len(captured)
            changed = abs(comp.table.values["MIS_SPEED"] - 0.43) < 1e-6
            # 4. the same packets again: from the same socket, then from another one
            pairs = [(c[0].hex(), c[1]) for c in captured]
            n = refused(good, pairs, "rx_replay", lambda: [good.ep.send_raw(b, [to]) for b, _ in captured])
            other = _Station(to, None, component_id=193)
            stations.append(other)
            n += refused(other, pairs, "rx_replay", lambda: [other.ep.send_raw(b, [to]) for b, _ in captured])
            result["replay_refused"], tried["replay"] = n, 2 * len(captured)
            # 5. the read-only list, unsigned
            reads = _read_only(plain.ep.encoder, target)
            ok_reads = 0
            for _name, msg, is_answer in reads:
                before = stats.rx_messages
                plain.inbox.clear()
                plain.ep.send(msg)
                if is_answer is None:
                    got = plain.collect(WAIT_S, lambda _ms, b=before: stats.rx_messages > b)
                    ok_reads += stats.rx_messages > before
                else:
                    got = plain.collect(2.0, lambda ms, f=is_answer: any(f(m) for m in ms))
                    ok_reads += any(is_answer(m) for m in got)
            result["read_only_unsigned_accepted"], tried["read_only_unsigned"] = ok_reads, len(reads)
            result["refusal_reported"] = any(t.startswith("refused ") for t in plain.texts)
            result["tried"] = tried
            result["ok"] = all(result[k] == tried[t] for k, t in (
                ("unsigned_refused", "unsigned"), ("bad_sig_refused", "bad_sig"), ("replay_refused", "replay"),
                ("signed_accepted", "signed"), ("read_only_unsigned_accepted", "read_only_unsigned"))) \
                and unchanged and changed and result["refusal_reported"]
        finally:
            for st in stations:
                st.close()
            _close(comp)
    result["wall_s"] = round(time.monotonic() - wall0, 2)
    return result
