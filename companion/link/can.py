"""DroneCAN over python-can: the one module that imports ``dronecan`` (and, through it, python-can).

Output (the companion): ``uavcan.equipment.actuator.ArrayCommand`` with one force command per axis
(actuator ids 0..3 = X, Y, Z, N; command_type 2 = force [N] / torque [N m], float16), or
``uavcan.equipment.esc.RawCommand`` with the normalised demand as int14 per axis.
Input (the SITL's plant): the same two messages, turned back into a normalised demand.
ESC telemetry: the SITL's plant publishes ``uavcan.equipment.esc.Status`` per motor (esc_index, rpm,
error_count, voltage, current, temperature, power_rating_pct) with :meth:`CanInput.publish_esc_status`;
the companion's :class:`CanOutput` hands each one received to ``on_esc_status(esc_index, rpm)``
(core/escstate.py decides from them).

The bus is python-can's: ``interface = "virtual"`` connects buses of the same channel inside one
process (tests); ``"socketcan"`` with ``channel = "can0"`` is the choice on hardware. A dronecan node
is single-threaded: its owner calls :meth:`spin` from the thread that uses it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from companion.link import thrust

KINDS = ("array", "raw")
FORCE = 2  # uavcan.equipment.actuator.Command.COMMAND_TYPE_FORCE


@dataclass(frozen=True)
class CanSettings:
    """Attributes:
    interface: python-can interface (``socketcan`` on hardware, ``virtual`` in tests).
    channel: bus channel (``can0``; any name for ``virtual``).
    bitrate: [bit/s].
    node_id: this node's DroneCAN id (1..127).
    kind: ``array`` (actuator.ArrayCommand, forces) or ``raw`` (esc.RawCommand, normalised).
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    node_id: int = 100
    kind: str = "array"

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"DroneCAN node_id must be 1..127, got {self.node_id}")
        if self.kind not in KINDS:
            raise ValueError(f"CAN command kind must be one of {', '.join(KINDS)}, got {self.kind!r}")


def _make_node(settings: CanSettings):
    """A dronecan node on a python-can bus we open ourselves.

    dronecan's own python-can driver sends from a writer thread and calls ``flush_tx_buffer()``,
    which the ``virtual`` interface does not implement; this driver sends synchronously instead
    (a frame is on the bus when ``broadcast`` returns) and works with any python-can interface.
    """
    from companion.extras import require

    can = require("can", "thrust over CAN")  # the 'can' extra: a missing one is named
    dronecan = require("dronecan", "thrust over CAN")
    from dronecan.driver.common import AbstractDriver, CANFrame

    class PythonCanDriver(AbstractDriver):
        def __init__(self, bus) -> None:
            super().__init__()
            self.bus = bus

        def send_frame(self, frame) -> None:
            self.bus.send(can.Message(arbitration_id=frame.id, is_extended_id=frame.extended,
                                      data=bytes(frame.data)))
            frame.ts_monotonic, frame.ts_real = time.monotonic(), time.time()
            self._tx_hook(frame)

        def receive(self, timeout=None):
            msg = self.bus.recv(timeout=timeout)
            if msg is None or msg.is_error_frame or msg.is_remote_frame:
                return None
            frame = CANFrame(msg.arbitration_id, msg.data, msg.is_extended_id, ts_monotonic=time.monotonic(),
                             ts_real=time.time())
            self._rx_hook(frame)
            return frame

        def close(self) -> None:
            self.bus.shutdown()

    try:
        bus = can.Bus(interface=settings.interface, channel=settings.channel, bitrate=settings.bitrate)
    except Exception as exc:  # python-can raises its own errors (no such interface, no device)
        raise OSError(f"cannot open CAN bus {settings.interface}:{settings.channel}: {exc}") from exc
    return dronecan.node.Node(PythonCanDriver(bus), node_id=settings.node_id)


class CanOutput:
    """Sends the thrust as DroneCAN commands."""

    def __init__(self, settings: CanSettings, full_scale: np.ndarray) -> None:
        from companion.extras import require

        dronecan = require("dronecan", "thrust over CAN")

        self.settings = settings
        self.full_scale = thrust.scale_of(full_scale)
        self._dc = dronecan
        self.node = _make_node(settings)
        self.sent = 0
        #: Called with (esc_index, rpm) for each esc.Status received (the vehicle's ESC telemetry), or None.
        self.on_esc_status = None
        self.esc_status_received = 0
        self.node.add_handler(dronecan.uavcan.equipment.esc.Status, self._on_esc_status)

    def _on_esc_status(self, event) -> None:
        m = event.message
        self.esc_status_received += 1
        if self.on_esc_status is not None:
            self.on_esc_status(int(m.esc_index), float(m.rpm))

    def send(self, tau: np.ndarray) -> None:
        n = thrust.normalise(tau, self.full_scale)
        dc = self._dc
        if self.settings.kind == "array":
            force = thrust.denormalise(n, self.full_scale)
            cmds = [dc.uavcan.equipment.actuator.Command(actuator_id=i, command_type=FORCE,
                                                         command_value=float(force[i])) for i in range(4)]
            self.node.broadcast(dc.uavcan.equipment.actuator.ArrayCommand(commands=cmds))
        else:
            self.node.broadcast(dc.uavcan.equipment.esc.RawCommand(cmd=thrust.to_raw_command(n)))
        self.sent += 1
        self.node.spin(0)

    def close(self) -> None:
        try:
            self.node.close()
        except Exception:  # noqa: BLE001 - closing a bus that is already gone
            pass


class CanInput:
    """Receives DroneCAN thrust commands (the SITL's side). :meth:`poll` returns new demands."""

    def __init__(self, settings: CanSettings, full_scale: np.ndarray) -> None:
        from companion.extras import require

        dronecan = require("dronecan", "thrust over CAN")

        self.settings = settings
        self.full_scale = thrust.scale_of(full_scale)
        self.node = _make_node(settings)
        self._pending: list[tuple[np.ndarray, int]] = []
        self.received = 0
        self.rejected = 0
        self.node.add_handler(dronecan.uavcan.equipment.actuator.ArrayCommand, self._on_array)
        self.node.add_handler(dronecan.uavcan.equipment.esc.RawCommand, self._on_raw)
        self._dc = dronecan
        self.esc_status_sent = 0

    def publish_esc_status(self, rpm: dict[int, int], error_count: dict[int, int] | None = None) -> None:
        """One ``uavcan.equipment.esc.Status`` per motor: ESC index -> rpm (signed, int18), as each ESC
        of a DroneCAN vehicle publishes its own."""
        status = self._dc.uavcan.equipment.esc.Status
        for esc, value in sorted(rpm.items()):
            if not 0 <= esc <= 31:
                continue  # esc_index is 5 bits
            self.node.broadcast(status(esc_index=esc, rpm=max(-(1 << 17), min(int(value), (1 << 17) - 1)),
                                       error_count=(error_count or {}).get(esc, 0), voltage=16.0, current=0.0,
                                       temperature=298.15, power_rating_pct=0))
            self.esc_status_sent += 1

    def _on_array(self, event) -> None:
        demand = np.full(4, np.nan)
        for c in event.message.commands:
            aid, value = int(c.actuator_id), float(c.command_value)
            if aid > 3:
                continue
            if not math.isfinite(value):
                self.rejected += 1
                return
            if int(c.command_type) == FORCE:
                demand[aid] = _axis_demand(value, aid, self.full_scale)
            elif int(c.command_type) == 0:  # unitless [-1, 1]
                demand[aid] = value
            else:
                self.rejected += 1
                return
        self._pending.append((np.clip(demand, -1.0, 1.0), int(event.transfer.source_node_id)))
        self.received += 1

    def _on_raw(self, event) -> None:
        cmd = [int(c) for c in event.message.cmd]
        if len(cmd) < 4:
            self.rejected += 1
            return
        self._pending.append((thrust.from_raw_command(cmd), int(event.transfer.source_node_id)))
        self.received += 1

    def poll(self, timeout: float = 0.0) -> list[tuple[np.ndarray, int]]:
        """Demands received since the last call (NaN: axis not commanded), with the sender's node id."""
        deadline = time.monotonic() + timeout
        while True:
            self.node.spin(0)
            if self._pending or time.monotonic() >= deadline:
                break
            time.sleep(0.0002)
        out, self._pending = self._pending, []
        return out

    def close(self) -> None:
        try:
            self.node.close()
        except Exception:  # noqa: BLE001
            pass


def _axis_demand(force: float, axis: int, full_scale) -> float:
    """The demand of one axis whose force is ``force`` (the vehicle's command map, inverted)."""
    tau = np.zeros(4)
    tau[axis] = force
    return float(thrust.normalise(tau, full_scale)[axis])
