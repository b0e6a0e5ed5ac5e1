"""State that must survive a restart, written atomically: write a temporary file, fsync, rename.

A reader therefore sees the old file or the new one, never half of one, even if the process is
killed (SIGKILL) or the power fails mid-write. A file that cannot be parsed is reported and set
aside (renamed ``*.bad``), never silently overwritten with defaults.
"""

from __future__ import annotations

import json
import os
import sys
import threading
from pathlib import Path
from typing import Any

FORMAT_VERSION = 1


def atomic_write_json(path: str | Path, data: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # One temporary file per writer (process and thread): two threads saving at once never share one.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump({"version": FORMAT_VERSION, "data": data}, fh, indent=1, allow_nan=False)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass  # not every file system lets a directory be fsynced


def load_json(path: str | Path) -> Any | None:
    """The data saved at ``path``; None when there is none (or it was unreadable and set aside)."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
        if not isinstance(doc, dict) or doc.get("version") != FORMAT_VERSION or "data" not in doc:
            raise ValueError(f"not a version-{FORMAT_VERSION} state file")
        return doc["data"]
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        bad = path.with_suffix(path.suffix + ".bad")
        print(f"companion: {path}: {exc}; set aside as {bad.name}", file=sys.stderr, flush=True)
        try:
            os.replace(path, bad)
        except OSError:
            pass
        return None
