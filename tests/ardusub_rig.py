"""ArduSub's own SITL beside two MAVProxy routers, as a user runs it on a routed network (a test helper).

Topology (every address on 127.0.0.1)::

    ground station --udpout--> Q0 [router 0] P0 <--udpclient-- ArduSub serial0
    companion      --udpout--> Q1 [router 1] P1 <--udpclient-- ArduSub serial1

Each router is MAVProxy from PyPI used as a plain router (``--master udpin:P --out udpin:Q
--streamrate -1 --daemon --non-interactive --default-modules "" --cmd "set heartbeat 0"``). MAVProxy
forwards what its master (ArduSub) sends to its outputs and what an output sends to its master only,
so a ground station on router 0 and a companion on router 1 see each other only through ArduSub's
own routing between its serial ports (ArduPilot forwards broadcasts and heartbeats to all its other
ports, and a targeted message to the port where that target was seen). A ``udpin`` output answers
the client that spoke last: a client must send first (a heartbeat) before its router sends it
anything, and one client per router at a time (two would take the replies from each other).

Use::

    from tests import ardusub_rig
    ardusub = ardusub_rig.ardusub                  # the module-scoped fixture (one start per module);
                                                   # `from tests.ardusub_rig import ardusub` works too
                                                   # (ruff then wants `# noqa: F811` on the tests)

    def test_x(ardusub):                           # an ArduSubRig, ready
        gcs = ardusub.gcs_connection()             # pymavlink mavutil, 255/190, udpout to router 0
        ep = ardusub.companion_endpoint()          # companion.link.mavlink.Endpoint, 1/191, to router 1

or ``with ArduSubRig() as rig:`` outside pytest. Attributes: ``gcs_address`` / ``companion_address``
(the routers' client-side addresses), ``ports`` (every port chosen), ``instance`` (``-I N``),
``ardusub`` / ``routers`` / ``processes`` (the Popen handles), ``workdir``, ``ready_s`` (start to
ready, s), ``home``. The rig starts no companion: the tests start (and stop) their own.

The ArduSub binary is ``../shared/ardusub/ardusub`` beside the repository (``$ARDUSUB_DIR`` overrides
the folder); the fixture skips when it or MAVProxy is missing. ArduSub runs in a folder of its own
(it writes eeprom.bin and logs/ there) with ``--model vectored --speedup 1 -w --home
33.810313,-118.393867,0,185 --defaults sub.parm,extra.parm``, ``--serial0 udpclient:P0 --serial1
udpclient:P1 --serial2 none`` and an explicit ``--rc-in-port``. extra.parm holds ``SIM_RC_FAIL 1``
(no simulated RC receiver: the pilot input is MAVLink only, as on a vehicle driven by a companion;
with the receiver ArduSub's pilot-input failsafe never fires) and nothing else: nothing more was
needed (pass ``extra_params`` to add some).

Ports (measured with ``ss`` against this binary): with the three serial ports given as above,
ArduSub opens one listening socket only, the RC-input UDP port (on 0.0.0.0: ``--rc-in-port``, else
5501+10N), plus the two connected UDP clients; its TCP serial ports (5760+10N...) are not opened
for serials given another device. It prints "Using Irlock at port : 9005+10N" but binds nothing
there. ``-I N`` is still chosen so that all its default ports (TCP 5760..5769+10N, UDP
5501..5503+10N and 9005+10N) are free, and every port it is told is a free one.

Ready: ArduSub counts as ready when (i) LOCAL_POSITION_NED arrives (asked for on the ground-station
link with MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED), (ii) its EKF_STATUS_REPORT flags hold attitude,
horizontal and vertical velocity, absolute horizontal and vertical position and neither
CONST_POS_MODE nor UNINITIALIZED, and (iii) SYS_STATUS's pre-arm health bit
(MAV_SYS_STATUS_PREARM_CHECK) is set. All three are passive (no arming, which would start a log and
the pilot-input failsafe). Measured on this machine (2 cores): heartbeat after about 1 s; pre-arm
bit set after about 3 s (ArduSub arms in MANUAL without a position: an ARM sent at 4 s is
accepted, so the pre-arm bit alone says nothing about position); "EKF3 IMU0 origin set" at 19 s;
"EKF3 IMU0 is using GPS", the EKF flags 0x33f and the first LOCAL_POSITION_NED together at about
41 s. LOCAL_POSITION_NED is then streamed on both links (serial1's default stream rates include
it too). ``ready_timeout_s`` (120 s) ends in :class:`RigError` with the tails of ArduSub's and the
routers' output.

Routing, measured through this rig (see tests/test_mission_client.py,
``test_rig_routes_between_its_routers``): a pymavlink client on router 0 (255/190) receives the
HEARTBEAT that a client on router 1 sends as 1/191, and a PARAM_REQUEST_LIST sent from router 0
with target (1, 191) arrives at the router-1 client (ArduSub forwards it unanswered: it is not
addressed to ArduSub's component). Measured: the heartbeat within 0.02 s of the first one sent, the
PARAM_REQUEST_LIST 4-6 ms after it was sent.

Stopping: every process is started in a session of its own (with PR_SET_PDEATHSIG, so it dies with
the test process even if that is killed); :meth:`ArduSubRig.stop` sends SIGTERM to each process
group, waits at most 5 s, then SIGKILLs the group and any member left, and is called on every way
out (``with``, the fixture's teardown, a failed start, interpreter exit). Waits are bounded
everywhere.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.link.mavlink import Address, Endpoint, mav
from tests.mavproxy_console import Console  # noqa: F401 - the ArduSub tests' ground station

ENV_DIR = "ARDUSUB_DIR"
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "shared" / "ardusub"
MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
#: ArduSub's autotest location, at sea level (see the README beside the binary): lat, lon, alt, heading.
HOME = (33.810313, -118.393867, 0.0, 185.0)
#: extra.parm (see the module doc for why).
EXTRA_PARAMS: dict[str, float] = {"SIM_RC_FAIL": 1}
READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 5.0
HOST = "127.0.0.1"


class RigError(RuntimeError):
    """ArduSub or a router did not start, died, or never became ready (the message has their output)."""


def ardusub_dir() -> Path:
    return Path(os.environ.get(ENV_DIR) or DEFAULT_DIR)


def missing_reason() -> str | None:
    """Why the rig cannot run here, or None."""
    binary = ardusub_dir() / "ardusub"
    if not binary.is_file() or not os.access(binary, os.X_OK):
        return f"ArduSub SITL not available: {binary} is absent or not executable (set ${ENV_DIR})"
    if not (ardusub_dir() / "sub.parm").is_file():
        return f"ArduSub SITL not available: no sub.parm beside {binary}"
    if not MAVPROXY.is_file():
        return f"MAVProxy not installed: no {MAVPROXY}"
    return None


def require_ardusub() -> Path:
    """The ArduSub folder, or pytest.skip with the reason."""
    why = missing_reason()
    if why is not None:
        pytest.skip(why)
    return ardusub_dir()


# ----- ports ---------------------------------------------------------------------------------------
def _free(kind: int, port: int, host: str = "0.0.0.0") -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports free a moment ago (held together while chosen, so never the same)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("0.0.0.0", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def default_ports(instance: int) -> tuple[list[int], list[int]]:
    """ArduSub SITL's default (TCP, UDP) ports for ``-I instance``."""
    off = 10 * instance
    return [5760 + off + i for i in range(10)], [5501 + off, 5502 + off, 5503 + off, 9005 + off]


def choose_instance(rng: random.Random | None = None, tries: int = 50) -> int:
    """An ``-I N`` (1..99) whose default ports are all free now."""
    rng = rng or random.Random()
    for _ in range(tries):
        n = rng.randint(1, 99)
        tcp, udp = default_ports(n)
        if all(_free(socket.SOCK_STREAM, p) for p in tcp) and all(_free(socket.SOCK_DGRAM, p) for p in udp):
            return n
    raise RigError("no ArduSub instance number with free default ports")


# ----- processes -----------------------------------------------------------------------------------
def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the test process dies (Linux), so nothing is orphaned."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: stop() and atexit still stop it
        pass


def _group_members(pgid: int) -> list[int]:
    """Live processes of process group ``pgid`` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()
        if len(fields) > 2 and int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def stop_group(proc: subprocess.Popen | None, timeout_s: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM ``proc``'s process group (it leads one: start_new_session), wait, then SIGKILL what is left."""
    if proc is None:
        return
    pgid = proc.pid
    members = _group_members(pgid) if proc.poll() is None else []
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pgid, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pgid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=timeout_s)
    # Members that outlived their leader (none expected): by pid, those seen before it was reaped.
    for pid in members:
        if pid != proc.pid and pid in _group_members(pgid):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)


def _tail(path: Path, lines: int) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        return f"({path}: {exc})"
    return "\n".join(text.splitlines()[-lines:])


_LIVE: set[ArduSubRig] = set()


@atexit.register
def _stop_all() -> None:
    for rig in list(_LIVE):
        rig.stop()


# ----- the rig -------------------------------------------------------------------------------------
class ArduSubRig:
    """ArduSub SITL + one MAVProxy router per serial port; :meth:`start` waits until ArduSub is ready.

    Args:
        workdir: a folder for ArduSub's and the routers' files (a fresh temporary one, removed at
            :meth:`stop`, when None).
        ready_timeout_s: how long :meth:`start` waits for ready.
        extra_params: more lines for extra.parm (over :data:`EXTRA_PARAMS`).
        home: (lat, lon, alt, heading); keep alt at sea level (README).
    """

    def __init__(self, workdir: str | Path | None = None, ready_timeout_s: float = READY_TIMEOUT_S,
                 extra_params: dict[str, float] | None = None, home: tuple[float, float, float, float] = HOME,
                 speedup: float = 1.0) -> None:
        self.folder = ardusub_dir()
        self.binary = self.folder / "ardusub"
        self._own_workdir = workdir is None
        self.workdir = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="ardusub-rig-"))
        self.ready_timeout_s = ready_timeout_s
        self.params = {**EXTRA_PARAMS, **(extra_params or {})}
        self.home = home
        self.speedup = speedup
        self.instance: int | None = None
        self.ports: dict[str, int] = {}
        self.ardusub: subprocess.Popen | None = None
        self.routers: list[subprocess.Popen] = []
        self.started_at: float | None = None
        self.ready_s: float | None = None
        #: What the readiness wait saw, in seconds from the start: first heartbeat, pre-arm bit, EKF ok, ...
        self.milestones: dict[str, float] = {}

    # ----- addresses and clients -------------------------------------------------------------------
    @property
    def gcs_address(self) -> Address:
        """Where a ground-station client sends (``udpout:127.0.0.1:Q0``): router 0, ArduSub's serial0."""
        return (HOST, self.ports["gcs"])

    @property
    def companion_address(self) -> Address:
        """Where the companion sends: router 1, ArduSub's serial1."""
        return (HOST, self.ports["companion"])

    @property
    def processes(self) -> list[subprocess.Popen]:
        return [p for p in [self.ardusub, *self.routers] if p is not None]

    def gcs_connection(self, source_system: int = 255, source_component: int = 190, **kwargs):
        """A pymavlink (mavutil) connection to router 0 as a ground station (MAVLink 2, ardupilotmega).

        mavutil picks its wire version from ``$MAVLINK20`` process-wide and switches itself (and sets
        that variable) on the first MAVLink 2 packet anyway; it is set here before mavutil is imported,
        so the connection speaks MAVLink 2 from its first packet. Send something (a heartbeat) first:
        the router answers whoever spoke last."""
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        return mavutil.mavlink_connection(f"udpout:{HOST}:{self.ports['gcs']}", source_system=source_system,
                                          source_component=source_component, dialect="ardupilotmega", **kwargs)

    def companion_endpoint(self, system_id: int = 1, component_id: int = 191) -> Endpoint:
        """The project's Endpoint as the companion (1/191), sending to router 1 only."""
        return Endpoint(peers=[self.companion_address], system_id=system_id, component_id=component_id,
                        learn_peers=False)

    # ----- logs --------------------------------------------------------------------------------------
    def log_paths(self) -> dict[str, Path]:
        return {"ardusub": self.workdir / "ardusub" / "ardusub.log",
                "router0": self.workdir / "router0" / "mavproxy.log",
                "router1": self.workdir / "router1" / "mavproxy.log"}

    def logs_tail(self, lines: int = 30) -> str:
        return "\n".join(f"--- {name} ({path}), last {lines} lines:\n{_tail(path, lines)}"
                         for name, path in self.log_paths().items())

    def check_alive(self) -> None:
        """RigError (with the output tails) if ArduSub or a router has exited."""
        named = [("ardusub", self.ardusub)] + [(f"router{i}", p) for i, p in enumerate(self.routers)]
        for name, proc in named:
            if proc is not None and proc.poll() is not None:
                raise RigError(f"{name} exited with {proc.returncode}\n{self.logs_tail()}")

    # ----- start / stop -------------------------------------------------------------------------------
    def __enter__(self) -> ArduSubRig:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _popen(self, cmd: list[str], cwd: Path, log: Path) -> subprocess.Popen:
        cwd.mkdir(parents=True, exist_ok=True)
        with open(log, "wb") as out:  # the child keeps its own descriptor
            return subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, preexec_fn=_die_with_parent)

    def start(self) -> ArduSubRig:
        why = missing_reason()
        if why is not None:
            raise RigError(why)
        _LIVE.add(self)
        try:
            self._start()
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        self.instance = choose_instance()
        p0, q0, p1, q1, rc = free_udp_ports(5)
        self.ports = {"serial0": p0, "gcs": q0, "serial1": p1, "companion": q1, "rc_in": rc}
        logs = self.log_paths()
        # The routers first, so ArduSub's first packets find a listener.
        for i, (master, out) in enumerate([(p0, q0), (p1, q1)]):
            cwd = self.workdir / f"router{i}"
            cmd = [sys.executable, str(MAVPROXY), f"--master=udpin:{HOST}:{master}", f"--out=udpin:{HOST}:{out}",
                   "--streamrate", "-1", "--daemon", "--non-interactive", "--default-modules", "",
                   "--cmd", "set heartbeat 0", "--state-basedir", str(cwd)]
            self.routers.append(self._popen(cmd, cwd, logs[f"router{i}"]))
        cwd = self.workdir / "ardusub"
        cwd.mkdir(parents=True, exist_ok=True)
        extra = cwd / "extra.parm"
        extra.write_text("".join(f"{k} {v:g}\n" for k, v in self.params.items()))
        home = ",".join(f"{v:.7f}".rstrip("0").rstrip(".") for v in self.home)
        cmd = [str(self.binary), "--model", "vectored", "--speedup", f"{self.speedup:g}", "-w", "--home", home,
               "--defaults", f"{self.folder / 'sub.parm'},{extra}", "-I", str(self.instance),
               "--rc-in-port", str(rc), "--serial0", f"udpclient:{HOST}:{p0}", "--serial1",
               f"udpclient:{HOST}:{p1}", "--serial2", "none"]
        self.started_at = time.monotonic()
        self.ardusub = self._popen(cmd, cwd, logs["ardusub"])

    def _wait_ready(self) -> None:
        assert self.started_at is not None
        t0 = self.started_at
        deadline = t0 + self.ready_timeout_s
        ep = Endpoint(peers=[self.gcs_address], system_id=255, component_id=190, learn_peers=False)
        enc = ep.encoder
        want = (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT | mav.EKF_POS_HORIZ_ABS
                | mav.EKF_POS_VERT_ABS)
        bad = mav.EKF_CONST_POS_MODE | mav.EKF_UNINITIALIZED
        seen = self.milestones
        last_hb = last_ask = -1e9
        try:
            while True:
                now = time.monotonic()
                if now > deadline:
                    raise RigError(f"ArduSub not ready within {self.ready_timeout_s:g} s (saw {seen})\n"
                                   f"{self.logs_tail()}")
                self.check_alive()
                if now - last_hb >= 1.0:
                    ep.send(enc.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 mav.MAV_STATE_ACTIVE))
                    last_hb = now
                if "heartbeat" in seen and "interval_accepted" not in seen and now - last_ask >= 2.0:
                    ep.send(enc.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 200_000, 0, 0, 0, 0, 0))
                    last_ask = now
                for rx in ep.poll(0.2):
                    m = rx.msg
                    if (m.get_srcSystem(), m.get_srcComponent()) != (1, 1):
                        continue
                    t = rx.rx_time - t0
                    kind = m.get_type()
                    if kind == "HEARTBEAT":
                        seen.setdefault("heartbeat", t)
                    elif kind == "COMMAND_ACK" and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                        if m.result != mav.MAV_RESULT_ACCEPTED:
                            raise RigError(f"SET_MESSAGE_INTERVAL(LOCAL_POSITION_NED) answered {m.result}")
                        seen.setdefault("interval_accepted", t)
                    elif kind == "SYS_STATUS" and m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK:
                        seen.setdefault("prearm_ok", t)
                    elif kind == "EKF_STATUS_REPORT" and m.flags & want == want and not m.flags & bad:
                        seen.setdefault("ekf_ok", t)
                    elif kind == "LOCAL_POSITION_NED":
                        seen.setdefault("local_position", t)
                if all(k in seen for k in ("prearm_ok", "ekf_ok", "local_position")):
                    self.ready_s = time.monotonic() - t0
                    return
        finally:
            ep.close()

    def stop(self) -> None:
        """Stop everything this rig started (idempotent, bounded)."""
        for proc in [self.ardusub, *self.routers]:
            stop_group(proc)
        _LIVE.discard(self)
        if self._own_workdir:
            import shutil

            shutil.rmtree(self.workdir, ignore_errors=True)


HOME_LINE = "0\t1\t0\t16\t0\t0\t0\t0\t33.810313\t-118.393867\t0.000000\t1"


def write_wpl(path: Path, waypoints: list[tuple[float, float, float]]) -> Path:
    """A QGC WPL 110 file: home, then NAV_WAYPOINTs in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT (6)."""
    lines = ["QGC WPL 110", HOME_LINE]
    for i, (lat, lon, alt) in enumerate(waypoints, start=1):
        lines.append(f"{i}\t0\t{mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}\t{mav.MAV_CMD_NAV_WAYPOINT}\t0\t0\t0\t0\t"
                     f"{lat:.7f}\t{lon:.7f}\t{alt:.6f}\t1")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def ardusub(tmp_path_factory) -> Iterator[ArduSubRig]:
    """One ready ArduSub (+ routers) per test module; skips where the binary or MAVProxy is missing."""
    require_ardusub()
    rig = ArduSubRig(workdir=tmp_path_factory.mktemp("ardusub"))
    with rig:
        yield rig
