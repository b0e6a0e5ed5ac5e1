"""The results folder of a campaign: rows written as runs finish, and read back after any interruption.

    DIR/runs.jsonl      one JSON object per run (the whole summary, error and traceback), appended and
                        fsynced as each run finishes: the record
    DIR/runs.csv        the same rows flattened, one column per figure (pandas.read_csv reads it);
                        rebuilt from runs.jsonl when the campaign starts or resumes
    DIR/campaign.json   the plan: the spec, its checksum and the keys of its runs in order
    DIR/spec.toml       a copy of the spec the campaign was (last) started with
    DIR/rejected.jsonl  lines set aside on recovery: a line half-written when the driver was killed,
                        a corrupt one, a second row of a key (each with why and the raw text)
    DIR/.lock           held while a driver writes here (two drivers on one folder are refused)

A run's row is never rewritten; ``--resume`` skips every key that has one.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import math
import os
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from companion.campaign.spec import FACTOR_NAMES, CampaignError, CampaignSpec

JSONL = "runs.jsonl"
CSV = "runs.csv"
PLAN = "campaign.json"
REJECTED = "rejected.jsonl"
BASE_COLUMNS = (["key", "index", "status", *FACTOR_NAMES, "completed", "sim_time_s", "worst_max_3d_err_m",
                 "input_violations", "velocity_violations", "max_velocity_excess", "sqp_iterations_max",
                 "own_s", "host", "error", "command"])


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def atomic_write(path: Path, text: str) -> None:
    """Write, fsync, rename: a reader (or a later run after a kill) sees the old file or the new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def worst_error(summary: dict[str, Any] | None) -> float | None:
    """The largest phase max 3D error of a run [m]; NaN (a non-finite error) counts as the worst."""
    if not summary:
        return None
    errs = [p.get("max_3d_err_m") for p in summary.get("phases", [])]
    errs = [e for e in errs if e is not None]
    if not errs:
        return None
    return math.inf if any(isinstance(e, float) and math.isnan(e) for e in errs) else max(errs)


def phase_column(name: str) -> str:
    return f"{name}.max_3d_err_m"


def flat_row(row: dict[str, Any], phases: list[str]) -> dict[str, Any]:
    """One row of runs.csv."""
    s = row.get("summary") or {}
    v = s.get("violations") or {}
    it = s.get("sqp_iterations") or {}
    out = {"key": row["key"], "index": row.get("index"), "status": row["status"], **row.get("factors", {}),
           "completed": s.get("completed"), "sim_time_s": s.get("sim_time_s"), "worst_max_3d_err_m": worst_error(s),
           "input_violations": v.get("input"), "velocity_violations": v.get("velocity"),
           "max_velocity_excess": v.get("max_velocity_excess"), "sqp_iterations_max": it.get("max"),
           "own_s": row.get("own_s"), "host": row.get("host"),
           "error": (row.get("error") or "").splitlines()[0] if row.get("error") else None,
           "command": row.get("command")}
    for p in s.get("phases", []):
        if p["name"] in phases:
            out[phase_column(p["name"])] = p.get("max_3d_err_m")
    return out


def _csv_text(rows: Iterable[dict[str, Any]], phases: list[str], header: bool) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=BASE_COLUMNS + [phase_column(p) for p in phases], extrasaction="ignore",
                       lineterminator="\n")
    if header:
        w.writeheader()
    for row in rows:
        w.writerow(flat_row(row, phases))
    return buf.getvalue()


def parse_lines(data: bytes) -> tuple[list[tuple[bytes, dict[str, Any]]], list[tuple[str, bytes]]]:
    """(good lines with their rows, rejected (why, raw) pairs) of a runs.jsonl's bytes.

    A last line without its newline was being written when the driver died: it is rejected even when it
    happens to parse. A second row for a key is rejected (the first stays)."""
    good: list[tuple[bytes, dict[str, Any]]] = []
    bad: list[tuple[str, bytes]] = []
    keys: set[str] = set()
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    for raw in lines:
        if not raw.strip():
            continue
        try:
            row = json.loads(raw)
            if not isinstance(row, dict) or not isinstance(row.get("key"), str) or "status" not in row:
                raise ValueError("not a run's row")
        except ValueError as exc:
            bad.append((f"unreadable: {exc}", raw))
            continue
        if row["key"] in keys:
            bad.append(("a second row for this key", raw))
            continue
        keys.add(row["key"])
        good.append((raw, row))
    if tail.strip():
        bad.append(("half-written (no end of line): the driver stopped while writing it", tail))
    return good, bad


def read_rows(out: str | Path) -> Iterator[dict[str, Any]]:
    """The rows of a results folder, read-only (a half-written last line is skipped, not moved)."""
    path = Path(out) / JSONL
    if not path.exists():
        raise CampaignError(f"{out}: no {JSONL} here: not a campaign's results folder")
    good, _ = parse_lines(path.read_bytes())
    for _, row in good:
        yield row


class ResultStore:
    """The writer of a results folder (one per folder at a time: it holds ``.lock``)."""

    def __init__(self, out: str | Path, spec: CampaignSpec, resume: bool) -> None:
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.out / ".lock", "a+")  # noqa: SIM115 - held for the store's life
        try:
            fcntl.flock(self._lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock.close()
            raise CampaignError(f"{self.out}: another campaign is writing to this folder") from None
        try:
            self._open(spec, resume)
        except BaseException:
            self.close()
            raise

    def _open(self, spec: CampaignSpec, resume: bool) -> None:
        path = self.out / JSONL
        data = path.read_bytes() if path.exists() else b""
        good, bad = parse_lines(data)
        if good and not resume:
            raise CampaignError(f"{self.out} already holds {len(good)} runs: pass --resume to finish that campaign "
                                "(runs already done are skipped), or choose another --out")
        self.rejected = len(bad)
        if bad:  # set aside (never dropped), then rewrite the record without them
            with open(self.out / REJECTED, "a", encoding="utf-8") as fh:
                for why, raw in bad:
                    fh.write(json.dumps({"why": why, "at": time.time(), "raw": raw.decode("utf-8", "replace")}) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            atomic_write(path, "".join(raw.decode() + "\n" for raw, _ in good))
        self.done: dict[str, dict[str, Any]] = {row["key"]: row for _, row in good}
        self.phases = list(spec.phase_names())
        for row in self.done.values():
            for p in (row.get("summary") or {}).get("phases", []):
                if p["name"] not in self.phases:
                    self.phases.append(p["name"])
        atomic_write(self.out / CSV, _csv_text(self.done.values(), self.phases, header=True))
        self.done_keys = set(self.done)
        self.not_ok = {k for k, row in self.done.items() if row["status"] != "ok"}  # failed or timed out
        self.codes: dict[str | None, int] = {}
        for row in self.done.values():
            self.codes[row.get("code_sha256")] = self.codes.get(row.get("code_sha256"), 0) + 1
        self.done = {}  # the rows themselves are not kept: the driver's memory stays flat
        plan = {"name": spec.name, "description": spec.description, "spec": spec.path, "spec_sha256": spec.sha256,
                "runs": [r.key for r in spec.runs], "phases": self.phases, "updated_at": time.time()}
        atomic_write(self.out / PLAN, json.dumps(plan, indent=1) + "\n")
        atomic_write(self.out / "spec.toml", Path(spec.path).read_text(encoding="utf-8"))
        self._jsonl = open(path, "a", encoding="utf-8")  # noqa: SIM115
        self._csv = open(self.out / CSV, "a", encoding="utf-8", newline="")  # noqa: SIM115

    def append(self, row: dict[str, Any]) -> None:
        """Record a finished run: one line in runs.jsonl and one in runs.csv, each fsynced."""
        if row["key"] in self.done_keys:
            raise CampaignError(f"run {row['key']} is already recorded")
        self._jsonl.write(json.dumps(row, separators=(",", ":")) + "\n")
        self._jsonl.flush()
        os.fsync(self._jsonl.fileno())
        self._csv.write(_csv_text([row], self.phases, header=False))
        self._csv.flush()
        os.fsync(self._csv.fileno())
        self.done_keys.add(row["key"])

    def close(self) -> None:
        for name in ("_jsonl", "_csv"):
            fh = getattr(self, name, None)
            if fh is not None and not fh.closed:
                fh.close()
        if not self._lock.closed:
            self._lock.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
