"""MAVLink telemetry logs (.tlog): writing one (:class:`TlogWriter`) and reading one (:func:`read_tlog`)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

from companion.link.mavlink.dialect import Message, mav


class TlogWriter:
    """A MAVLink telemetry log (.tlog): each packet preceded by its 8-byte big-endian time in µs since
    the epoch, as MAVProxy writes it, so pymavlink's ``mavlogdump.py`` and MAVExplorer read it.
    Both directions go in; writes are serialised, and the file is flushed every second."""

    def __init__(self, path) -> None:
        import struct
        from pathlib import Path

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fh = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self._pack = struct.Struct(">Q").pack
        self._last_flush = time.monotonic()
        self.packets = 0

    def write(self, buf: bytes, time_s: float | None = None) -> None:
        """Append one packet, stamped now (or at ``time_s``, seconds since the epoch)."""
        with self._lock:
            if self._fh is None:
                return
            stamp = time.time() if time_s is None else time_s
            self._fh.write(self._pack(max(0, int(stamp * 1e6))) + bytes(buf))
            self.packets += 1
            now = time.monotonic()
            if now - self._last_flush > 1.0:
                self._fh.flush()
                self._last_flush = now

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None


def read_tlog(path) -> Iterator[tuple[float, Message]]:
    """The messages of a .tlog (:class:`TlogWriter`'s framing): ``(timestamp [s since the epoch], message)``.

    Each record is an 8-byte big-endian µs time and one MAVLink 1 or 2 packet, decoded by the dialect
    (CRC checked). A truncated tail ends the log; bad bytes (a corrupt record, or a file that is not
    all tlog) are skipped by moving on one byte at a time until a record decodes again. Messages the
    dialect does not know are passed over. Raises FileNotFoundError for a missing file.
    """
    import struct
    from pathlib import Path

    data = Path(path).read_bytes()
    dec = mav.MAVLink(None)
    unpack_time = struct.Struct(">Q").unpack_from
    n, i, synced = len(data), 0, True
    while i + 8 < n:
        j = i + 8
        magic = data[j]
        if magic == mav.PROTOCOL_MARKER_V2 and j + 3 <= n:
            size = 12 + data[j + 1] + (mav.MAVLINK_SIGNATURE_BLOCK_LEN if data[j + 2] & mav.MAVLINK_IFLAG_SIGNED else 0)
        elif magic == mav.PROTOCOL_MARKER_V1 and j + 2 <= n:
            size = 8 + data[j + 1]
        else:
            i, synced = i + 1, False
            continue
        if j + size > n:
            if synced:
                break  # a truncated last record
            i += 1
            continue
        try:
            msg = dec.decode(bytearray(data[j:j + size]))
        except Exception:  # noqa: BLE001 - pymavlink raises MAVError, struct.error and others on bad bytes
            i, synced = i + 1, False
            continue
        if msg.get_type().startswith("UNKNOWN"):
            if synced:
                i = j + size
            else:
                i += 1
            continue
        synced = True
        i = j + size
        yield unpack_time(data, j - 8)[0] * 1e-6, msg
