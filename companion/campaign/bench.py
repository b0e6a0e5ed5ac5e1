"""``companion campaign bench``: the campaign's speed, overhead, memory and kill/resume, as JSON.

Each measurement runs ``companion campaign`` as a separate process (as a user would), in a temporary
results folder (``--out DIR``: in DIR, kept), and reports what it saw together with the machine's load before and after:

- ``scaling SPEC [--workers N]``: first the machine's own scaling without Ray (the spec's first run
  as ``companion simulate``, alone, then N at once); then the same campaign with 1 worker, then N: the
  wall-time ratio of the whole commands (Ray's start-up included) and of their runs alone; Ray's
  overhead per run (time from handing a run to Ray to its row being written, less the run's own time
  on its worker); whether the per-run results are identical (they must be: runs are deterministic).
  Each campaign reports the CPU seconds other processes used meanwhile (``foreign_cpu_s``).
- ``memory [--runs 500]``: a campaign of that many short runs (smoke-line's first phase, one seed
  each); the driver's resident memory as the runs finish.
- ``kill-resume SPEC``: SIGKILL the driver once half the runs are recorded, then ``--resume``; checks
  that every run is present exactly once and that the rows written before the kill are unchanged.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from companion.campaign.spec import load_spec
from companion.campaign.store import JSONL, parse_lines, read_rows
from companion.campaign.worker import deterministic


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state first); None if it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _descendants(pid: int) -> set[tuple[int, str]]:
    """(pid, start time) of the processes below ``pid`` (from /proc; empty where there is none)."""
    children: dict[int, list[tuple[int, str]]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        fields = _proc_stat(int(stat.parent.name))
        if fields is not None and len(fields) > 19:
            children.setdefault(int(fields[1]), []).append((int(stat.parent.name), fields[19]))
    out: set[tuple[int, str]] = set()
    todo = [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c[0])
    return out


def _end(procs: set[tuple[int, str]]) -> list[str]:
    """SIGKILL those of ``procs`` still alive (Ray's agents ignore SIGTERM): the same pid *and* start
    time, so a pid reused by another process since is left alone. Returns their names."""
    names = []
    for pid, started in sorted(procs):
        fields = _proc_stat(pid)
        if fields is None or len(fields) <= 19 or fields[19] != started or fields[0] == "Z":
            continue  # gone, someone else's now, or dead and waiting to be reaped
        try:
            name = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
            os.kill(pid, signal.SIGKILL)
            names.append(name)
        except OSError:
            continue
    return names


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _cpu_table() -> dict[int, tuple[int, float]]:
    """pid -> (ppid, CPU seconds used so far) of every process (from /proc)."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        fields = _proc_stat(int(stat.parent.name))
        if fields is not None and len(fields) > 12:
            out[int(stat.parent.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / _TICK)
    return out


class _ForeignCpu(threading.Thread):
    """CPU seconds used, while a measurement runs, by processes that are not its own (another user's
    training, a test suite): sampled twice a second, so a timing taken on a busy machine says so."""

    def __init__(self, root_pid: int) -> None:
        super().__init__(daemon=True)
        self.root = root_pid
        self.foreign_s = 0.0
        self.peak: dict[str, float] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        me = os.getpid()
        last = _cpu_table()
        while not self._halt.wait(0.5):
            now = _cpu_table()
            ours, todo = {me, self.root}, [me, self.root]
            children: dict[int, list[int]] = {}
            for pid, (ppid, _) in now.items():
                children.setdefault(ppid, []).append(pid)
            while todo:
                for c in children.get(todo.pop(), []):
                    if c not in ours:
                        ours.add(c)
                        todo.append(c)
            for pid, (_, cpu) in now.items():
                if pid in ours or pid not in last:
                    continue
                d = cpu - last[pid][1]
                if d > 0:
                    self.foreign_s += d
                    try:
                        name = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:80]
                    except OSError:
                        name = str(pid)
                    self.peak[name] = self.peak.get(name, 0.0) + d
            last = now

    def stop(self) -> dict[str, Any]:
        self._halt.set()
        self.join()
        top = sorted(self.peak.items(), key=lambda kv: -kv[1])[:3]
        return {"foreign_cpu_s": round(self.foreign_s, 1), "foreign_top": [[n, round(c, 1)] for n, c in top if c >= 1]}


def _campaign(spec: str | Path, out: Path, *extra: str) -> tuple[float, dict[str, Any] | None, int, str]:
    """Run ``companion campaign`` in a fresh process: (wall s, its --json plus the CPU other processes
    used meanwhile, exit code, stderr tail)."""
    cmd = [sys.executable, "-m", "companion.cli", "campaign", str(spec), "--out", str(out), "--json", "--quiet",
           "--no-report", *extra]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watch = _ForeignCpu(proc.pid)
    watch.start()
    stdout, stderr = proc.communicate()
    wall = time.perf_counter() - t
    foreign = watch.stop()
    try:
        res = {**json.loads(stdout), **foreign}
    except ValueError:
        res = None
    return wall, res, proc.returncode, stderr[-2000:]


def _brief(res: dict[str, Any] | None) -> dict[str, Any] | None:
    if res is None:
        return None
    keep = ("runs", "ran", "ok", "failed", "timeout", "lost", "workers", "wall_s", "ray_init_s", "runs_wall_s",
            "own_s", "overhead_s", "write_s", "overhead_fraction", "foreign_cpu_s", "foreign_top")
    return {k: res.get(k) for k in keep}


def _folder(keep: str | Path | None):
    """A temporary folder, or ``keep`` (created, kept afterwards) when given."""
    if keep is None:
        return tempfile.TemporaryDirectory(prefix="campaign-bench-")
    Path(keep).mkdir(parents=True, exist_ok=True)
    return contextlib.nullcontext(str(keep))


def _machine_baseline(command: list[str], workers: int) -> dict[str, Any]:
    """The machine's own scaling, without Ray: one ``companion simulate`` alone, then ``workers`` at once
    (one BLAS thread each, as Ray's workers). Throughput gain = workers x alone / slowest of them."""
    cmd = [sys.executable, "-m", "companion.cli", *command[1:]]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def batch(k: int) -> list[float]:
        t = time.perf_counter()
        procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
                 for _ in range(k)]
        walls = []
        for p in procs:
            p.wait()
            walls.append(time.perf_counter() - t)
        return walls

    alone = batch(1)[0]
    together = batch(workers)
    return {"command": " ".join(command), "alone_s": alone, f"{workers}_at_once_s": together,
            "throughput_gain": workers * alone / max(together)}


def scaling(spec: str | Path, workers: int = 2, progress=print, keep: str | Path | None = None) -> dict[str, Any]:
    plan = load_spec(spec)
    n = len(plan.runs)
    out: dict[str, Any] = {"bench": "scaling", "spec": str(spec), "runs": n, "cpus": os.cpu_count(),
                           "load_before": _load(), "results": {}}
    progress(f"the machine without Ray: one run alone, then {workers} at once ...")
    out["machine_baseline"] = _machine_baseline(plan.runs[0].command_args(), workers)
    summaries = {}
    with _folder(keep) as tmp:
        for w in (1, workers):
            progress(f"{n} runs with {w} worker(s) ...")
            wall, res, rc, err = _campaign(spec, Path(tmp) / f"w{w}", "--workers", str(w))
            out["results"][str(w)] = {"command_wall_s": wall, "exit_code": rc, **(_brief(res) or {"stderr": err})}
            summaries[w] = {r["key"]: deterministic(r["summary"]) for r in read_rows(Path(tmp) / f"w{w}")}
    r1, rn = out["results"]["1"], out["results"][str(workers)]
    out["load_after"] = _load()
    out["ratio_command_wall"] = rn["command_wall_s"] / r1["command_wall_s"]
    if r1.get("runs_wall_s") and rn.get("runs_wall_s"):
        out["ratio_runs_wall"] = rn["runs_wall_s"] / r1["runs_wall_s"]
    out["identical_results"] = summaries[1] == summaries[workers] and len(summaries[1]) == n
    out["ok"] = out["identical_results"] and r1["exit_code"] == 0 and rn["exit_code"] == 0
    return out


MEMORY_SPEC = """\
name = "bench-memory"
description = "companion campaign bench memory: {runs} short runs (smoke-line's first phase, one seed each)"

[run]
max_wall_s = 120.0
phases = 1

[factors]
missions = ["smoke-line"]
models = ["nn1"]
scenarios = ["disturbed"]
seeds = {{ first = 0, count = {runs} }}
"""


def memory(runs: int = 500, workers: int = 2, progress=print, keep: str | Path | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"bench": "memory", "runs": runs, "load_before": _load()}
    with _folder(keep) as tmp:
        spec = Path(tmp) / "bench-memory.toml"
        spec.write_text(MEMORY_SPEC.format(runs=runs))
        progress(f"{runs} short runs with {workers} workers ...")
        wall, res, rc, err = _campaign(spec, Path(tmp) / "out", "--workers", str(workers))
    out["load_after"] = _load()
    out["spec"] = MEMORY_SPEC.format(runs=runs)
    out["command_wall_s"] = wall
    out["exit_code"] = rc
    if res is None:
        out.update(ok=False, stderr=err)
        return out
    out["campaign"] = _brief(res)
    rss = res["driver_rss_mb"]
    samples = rss["samples"]
    out["driver_rss_mb"] = rss
    # Growth after the first tenth of the runs (imports, Ray's first tasks), per 100 runs: a least-squares slope.
    tail = [(d, mb) for d, mb in samples if d >= runs / 10]
    if len(tail) >= 2:
        n = len(tail)
        mx = sum(d for d, _ in tail) / n
        my = sum(mb for _, mb in tail) / n
        var = sum((d - mx) ** 2 for d, _ in tail)
        out["rss_growth_mb_per_100_runs"] = 100 * sum((d - mx) * (mb - my) for d, mb in tail) / var if var else 0.0
        out["rss_range_after_first_tenth_mb"] = [min(mb for _, mb in tail), max(mb for _, mb in tail)]
    out["ok"] = rc == 0
    return out


def kill_resume(spec: str | Path, workers: int = 2, progress=print, keep: str | Path | None = None) -> dict[str, Any]:
    plan = load_spec(spec)
    keys = [r.key for r in plan.runs]
    out: dict[str, Any] = {"bench": "kill-resume", "spec": str(spec), "runs": len(keys), "load_before": _load()}
    with _folder(keep) as tmp:
        folder = Path(tmp) / "out"
        cmd = [sys.executable, "-m", "companion.cli", "campaign", str(spec), "--out", str(folder), "--quiet",
               "--no-report", "--workers", str(workers)]
        progress(f"{len(keys)} runs; SIGKILL the driver after {len(keys) // 2} ...")
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        jsonl = folder / JSONL
        family: set[tuple[int, str]] = set()
        while proc.poll() is None:
            family |= _descendants(proc.pid)
            if jsonl.exists() and jsonl.read_bytes().count(b"\n") >= len(keys) // 2:
                os.kill(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.02)
        proc.wait()
        # Ray's agents outlive a SIGKILLed driver (its raylet and workers do not): end the ones it started.
        time.sleep(2.0)
        out["orphans_after_kill"] = _end(family)
        out["killed"] = proc.returncode == -signal.SIGKILL
        out["first_wall_s"] = time.perf_counter() - t
        before = jsonl.read_bytes() if jsonl.exists() else b""
        good, bad = parse_lines(before)
        out["rows_at_kill"] = len(good)
        out["torn_line_at_kill"] = bool(bad)
        progress(f"killed with {len(good)} rows; resuming ...")
        wall, res, rc, err = _campaign(spec, folder, "--resume", "--workers", str(workers))
        out["resume"] = {"command_wall_s": wall, "exit_code": rc, **(_brief(res) or {"stderr": err})}
        after = jsonl.read_bytes()
        rows = [row for _, row in parse_lines(after)[0]]
        lines = after.split(b"\n")
        got = [r["key"] for r in rows]
        out["present_once"] = sorted(got) == sorted(keys) and len(set(got)) == len(got)
        out["missing"] = sorted(set(keys) - set(got))
        out["extra_or_duplicate"] = len(got) - len(set(got) & set(keys))
        out["rows_before_kill_unchanged"] = lines[:len(good)] == [raw for raw, _ in good]
        out["resumed_ran"] = (res or {}).get("ran")
    out["load_after"] = _load()
    out["ok"] = bool(out["killed"] and out["present_once"] and out["rows_before_kill_unchanged"]
                     and out["resume"]["exit_code"] == 0)
    return out
