"""The pymavlink adapter over real loopback sockets, the generated ESC messages, the parameter protocol."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from companion.link import mavlink
from companion.link.mavlink import Endpoint, mav
from companion.link.params import ParamServer, ParamSpec, ParamTable


def _collect(ep: Endpoint, kind: str, n: int = 1, timeout: float = 2.0):
    out, end = [], time.monotonic() + timeout
    while time.monotonic() < end and len(out) < n:
        out += [rx for rx in ep.poll(0.05) if rx.msg.get_type() == kind]
    return out


def test_endpoints_exchange_and_learn_peers():
    a = Endpoint(system_id=1, component_id=1)
    b = Endpoint(peers=[a.address], system_id=255, component_id=191)
    try:
        b.send(b.encoder.heartbeat_encode(18, 8, 0, 0, 4))
        got = _collect(a, "HEARTBEAT")
        assert got and got[0].msg.get_srcSystem() == 255 and got[0].msg.get_srcComponent() == 191
        assert b.address in a.peers  # learned from the valid packet
        a.send(a.encoder.heartbeat_encode(12, 3, 0, 19, 3))
        got = _collect(b, "HEARTBEAT")
        assert got and got[0].msg.type == mav.MAV_TYPE_SUBMARINE and got[0].msg.custom_mode == 19
    finally:
        a.close(), b.close()


def test_garbage_is_counted_not_learned():
    a = Endpoint()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        frame = bytearray(Endpoint().pack(a.encoder.heartbeat_encode(18, 8, 0, 0, 4)))
        frame[-1] ^= 0xFF  # bad CRC
        for payload in (b"\xfd\x09garbage", bytes(frame), b"\x00" * 300):
            s.sendto(payload, a.address)
        time.sleep(0.1)
        assert a.poll(0.2) == []
        assert a.stats.rx_bad >= 1
        assert s.getsockname() not in a.peers
    finally:
        a.close(), s.close()


def test_esc_info_round_trip():
    a, b = Endpoint(), Endpoint()
    try:
        b.send(mavlink.esc_info(1_500_000, [0, mavlink.ESC_FAILURE_GENERIC, 0, 0], 0b1101, 7), to=a.address)
        got = _collect(a, "ESC_INFO")
        m = got[0].msg
        assert m.failure_flags == [0, mavlink.ESC_FAILURE_GENERIC, 0, 0]
        assert m.info == 0b1101 and m.time_usec == 1_500_000
    finally:
        a.close(), b.close()


def test_generated_esc_messages_match_their_definition():
    """The committed module is what mavgen makes of esc_messages.xml (ids, fields, CRC extra)."""
    from pymavlink.generator import mavparse

    from companion.link import esc_messages_gen as gen

    xml = mavparse.MAVXML(str(Path(gen.__file__).with_name("esc_messages.xml")), mavparse.PROTOCOL_2_0)
    by_name = {m.name: m for m in xml.message}
    for name, cls in (("ESC_INFO", gen.MAVLink_esc_info_message), ("ESC_STATUS", gen.MAVLink_esc_status_message)):
        assert cls.id == by_name[name].id and cls.crc_extra == by_name[name].crc_extra
        assert cls.fieldnames == [f.name for f in by_name[name].fields]
    # The CRC extra of upstream common.xml (MAVLink's published values).
    assert gen.MAVLink_esc_info_message.crc_extra == 251 and gen.MAVLink_esc_status_message.crc_extra == 10


def test_param_table_validates():
    seen = []
    table = ParamTable([ParamSpec("A", 1.0, 0.0, 10.0), ParamSpec("B", 2, 0, 3, True, choices=(0, 1, 2, 3)),
                        ParamSpec("C", 0.0, on_set=lambda v: seen.append(v))])
    assert table.set("A", 5.0) is None and table["A"] == 5.0
    assert "outside" in table.set("A", 11.0) and table["A"] == 5.0
    assert "finite" in table.set("A", float("nan"))
    assert "not an integer" in table.set("B", 2.6) and table["B"] != 2.6  # integers are never rounded
    assert table.set("B", 3.0) is None and table["B"] == 3.0
    assert "unknown" in table.set("ZZ", 1.0)
    assert table.set("C", 4.0) is None and seen == [4.0]
    with pytest.raises(ValueError):
        ParamSpec("X" * 17, 0.0)


def test_param_protocol_over_udp():
    server_ep = Endpoint(system_id=1, component_id=1)
    client = Endpoint(peers=[server_ep.address], system_id=255, component_id=190)
    notes = []
    table = ParamTable([ParamSpec("GAIN", 0.5, 0.0, 1.0), ParamSpec("COUNT", 3, 0, 10, True)])
    server = ParamServer(table, server_ep, lambda text, sev: notes.append(text))
    try:
        def pump(kind, n=1):
            out, end = [], time.monotonic() + 2.0
            while time.monotonic() < end and len(out) < n:
                for rx in server_ep.poll(0.02):
                    server.handle(rx)
                out += [rx.msg for rx in client.poll(0.02) if rx.msg.get_type() == kind]
            return out

        client.send(client.encoder.param_request_list_encode(1, 1))
        values = pump("PARAM_VALUE", 2)
        assert {mavlink.param_id(v) for v in values} == {"GAIN", "COUNT"}
        assert all(v.param_count == 2 for v in values)
        client.send(client.encoder.param_set_encode(1, 1, b"GAIN", 0.75, mav.MAV_PARAM_TYPE_REAL32))
        (v,) = pump("PARAM_VALUE")
        assert mavlink.param_id(v) == "GAIN" and v.param_value == pytest.approx(0.75)
        client.send(client.encoder.param_set_encode(1, 1, b"GAIN", 7.0, mav.MAV_PARAM_TYPE_REAL32))
        (v,) = pump("PARAM_VALUE")
        assert v.param_value == pytest.approx(0.75) and table["GAIN"] == 0.75  # refused: the value in force
        assert any("refused" in n for n in notes)
        client.send(client.encoder.param_request_read_encode(1, 1, b"", 1))
        (v,) = pump("PARAM_VALUE")
        assert mavlink.param_id(v) == "COUNT" and v.param_type == mav.MAV_PARAM_TYPE_INT32
    finally:
        server_ep.close(), client.close()
