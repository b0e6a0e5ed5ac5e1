"""Progress of a campaign: a tqdm bar on a terminal, a plain line per finished run otherwise (logs, CI)."""

from __future__ import annotations

import os
import sys
import time
from typing import Any, TextIO


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


def _columns(stream: TextIO) -> int:
    """The terminal's width (0 for a terminal that has none, e.g. a bare pty: plain lines there)."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (OSError, ValueError, AttributeError):
        return 0


class Progress:
    """Runs done / total (those found done on resume count as done), failures and the time left."""

    def __init__(self, total: int, done: int = 0, stream: TextIO | None = None, enabled: bool = True,
                 tty: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.total = total
        self.done = done
        self.failed = 0
        self._session_done = 0
        self._t0 = time.perf_counter()
        self.tty = self.stream.isatty() and _columns(self.stream) > 0 if tty is None else tty
        self._bar = None
        if enabled and self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit="run", file=self.stream, dynamic_ncols=True,
                             smoothing=0.05, desc="campaign")
            self._bar.set_postfix(failed=0)

    def eta_s(self) -> float | None:
        if not self._session_done:
            return None
        rate = (time.perf_counter() - self._t0) / self._session_done
        return rate * (self.total - self.done)

    def note(self, text: str) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        self._session_done += 1
        if row["status"] != "ok":
            self.failed += 1
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(failed=self.failed)
            if row["status"] != "ok":
                self._bar.write(f"  run {row['index']} {row['status']}: {(row.get('error') or '').splitlines()[0]}",
                                file=self.stream)
            return
        eta = self.eta_s()
        s = row.get("summary") or {}
        what = (f"completed={s.get('completed')}" if row["status"] == "ok" else
                (row.get("error") or "").splitlines()[0][:120])
        labels = " ".join(f"{k}={v}" for k, v in row["factors"].items() if v is not None)
        print(f"[{self.done}/{self.total}] {row['status']:<7} {row.get('own_s', 0.0):6.1f} s  {labels}  {what}  "
              f"| failed {self.failed}, ETA {'-' if eta is None else _duration(eta)}", file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
