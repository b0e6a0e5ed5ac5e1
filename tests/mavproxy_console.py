"""MAVProxy's console over pipes, for tests that drive MAVProxy as a ground station (a client we did
not write): send a command line, wait for a line matching a pattern (bounded), stop it whatever happens."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import threading
import time
from pathlib import Path


class Console:
    """MAVProxy started with ``cmd`` in ``cwd``, in a session of its own; a reader thread keeps its lines."""

    def __init__(self, cmd: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.all.append(line.rstrip())
            self.lines.put(line.rstrip())

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout: float = 30.0) -> re.Match:
        """The match of the first line from now on that matches ``pattern``; AssertionError with the
        last lines when none comes within ``timeout`` [s]."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            m = rx.search(line)
            if m:
                return m
        tail = "\n".join(self.all[-40:])
        raise AssertionError(f"MAVProxy never printed /{pattern}/ within {timeout:g} s; last lines:\n{tail}")

    def close(self) -> None:
        """``exit``, then its process group killed if it is still there after 10 s."""
        if self.proc.poll() is None:
            try:
                self.send("exit")
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                pass
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except OSError:
                pass
            self.proc.wait(timeout=5)
