"""Real PX4 SITL (SIH physics) for the tests: find it, start N instances, wait until they are ready, stop them.

PX4 is not part of the project. It is looked for in ``$COVPHOTO_PX4_SITL``, else in ``../shared/px4-sitl`` from
the project root; where it is absent the tests that need it skip with that reason.

PX4 takes a lock per instance number, so only one fleet can run on a machine at a time. ``Px4Sitl`` takes an
exclusive ``flock`` on a machine-wide lock file before it starts anything, so two test runs on one machine wait
for each other instead of failing. Its ports are moved off PX4's defaults with ``PORT_SHIFT`` to a range below
Linux's ephemeral ports (32768-60999), so no socket a test opens on a free port can collide with them.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Added to every UDP port PX4 opens (13030 ... 19450 + i by default): with 8000 they all stay below 32768.
PORT_SHIFT = 8000

#: How long to wait for another run's PX4 fleet to finish before giving up.
LOCK_WAIT_S = 1800.0


def px4_dir() -> Path | None:
    """The PX4 SITL folder, or None where it is absent."""
    env = os.environ.get("COVPHOTO_PX4_SITL")
    p = Path(env) if env else ROOT.parent / "shared" / "px4-sitl"
    return p if (p / "start.sh").is_file() and (p / "bin" / "px4").exists() else None


def skip_reason() -> str:
    env = os.environ.get("COVPHOTO_PX4_SITL")
    where = env if env else str(Path("..") / "shared" / "px4-sitl")
    return f"PX4 SITL not found at {where} (set COVPHOTO_PX4_SITL to its folder)"


@dataclass(frozen=True)
class Px4Instance:
    """One running PX4 instance as a companion computer sees it."""

    index: int
    sysid: int
    #: UDP port PX4's offboard link sends to (connect with ``udpin://0.0.0.0:<port>``).
    offboard_port: int
    #: UDP port PX4 listens on for that link.
    px4_port: int

    @property
    def url(self) -> str:
        return f"udpin://127.0.0.1:{self.offboard_port}"


class Px4Sitl:
    """Start ``n`` PX4 SIH instances with ``start.sh``, wait for them to be ready, stop exactly them.

    Parameters
    ----------
    n
        Number of vehicles (system ids 1..n).
    spacing, offset_e, offset_n, per_row, origin
        start.sh's home grid: ``spacing`` m apart, the first at (offset_e, offset_n) m east/north of
        ``origin`` = (lat, lon, alt), ``per_row`` per row along east.
    ready_timeout
        Seconds to wait for every instance's heartbeat and its pre-arm checks to pass.

    Examples
    --------
    >>> with Px4Sitl(3) as px4:                                  # doctest: +SKIP
    ...     urls = [i.url for i in px4.instances]
    """

    def __init__(self, n: int, *, spacing: float = 2.0, offset_e: float = 1.5, offset_n: float = 1.5,
                 per_row: int = 3, origin: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
                 ready_timeout: float = 90.0, port_shift: int = PORT_SHIFT) -> None:
        home = px4_dir()
        if home is None:
            raise RuntimeError(skip_reason())
        self.home = home
        self.n = int(n)
        self.origin = tuple(float(v) for v in origin)
        self.port_shift = int(port_shift)
        self.ready_timeout = float(ready_timeout)
        self._env = {
            "PORT_SHIFT": str(self.port_shift), "SPACING": str(spacing), "OFFSET_E": str(offset_e),
            "OFFSET_N": str(offset_n), "PER_ROW": str(per_row), "ORIGIN_LAT": str(self.origin[0]),
            "ORIGIN_LON": str(self.origin[1]), "ORIGIN_ALT": str(self.origin[2]),
        }
        self.instances = tuple(
            Px4Instance(i, i + 1, 14540 + self.port_shift + i, 14580 + self.port_shift + i) for i in range(self.n)
        )
        self.run_dir: Path | None = None
        self._lock = None
        self.pids: list[int] = []

    # -- lifecycle -------------------------------------------------------------------------------------

    def __enter__(self) -> "Px4Sitl":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self, wait: bool = True) -> None:
        """Start the instances; with ``wait`` (default) return once every one is ready to arm.

        ``wait=False`` returns as soon as the processes run (for an ARM right after boot).
        """
        self._acquire_lock()
        try:
            self.run_dir = Path(tempfile.mkdtemp(prefix="covphoto-px4-"))
            env = {**os.environ, **self._env, "RUN_DIR": str(self.run_dir)}
            out = subprocess.run(["bash", str(self.home / "start.sh"), str(self.n)], env=env,
                                 capture_output=True, text=True, timeout=60)
            self.pids = [int(p) for p in (self.run_dir / "pids").read_text().split()] if (
                self.run_dir / "pids").exists() else []
            if out.returncode != 0 or len(self.pids) != self.n:
                raise RuntimeError(f"PX4 start.sh failed ({out.returncode}): {out.stderr.strip() or out.stdout}")
            if wait:
                self.wait_ready()
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """Stop the instances this object started (by PID, through stop.sh), then release the lock."""
        try:
            if self.run_dir is not None and (self.run_dir / "pids").exists():
                env = {**os.environ, "RUN_DIR": str(self.run_dir)}
                subprocess.run(["bash", str(self.home / "stop.sh")], env=env, capture_output=True, timeout=30)
            for pid in self.pids:  # stop.sh waits 5 s then KILLs; make sure nothing of ours is left
                _kill_quietly(pid)
        finally:
            self.pids = []
            if self.run_dir is not None:
                keep = os.environ.get("COVPHOTO_PX4_KEEP_LOGS")  # a folder: each fleet's PX4 logs are copied there
                if keep:
                    shutil.copytree(self.run_dir, Path(keep) / self.run_dir.name, symlinks=True,
                                    ignore=shutil.ignore_patterns("bin"), dirs_exist_ok=True)
                shutil.rmtree(self.run_dir, ignore_errors=True)
                self.run_dir = None
            self._release_lock()

    def kill(self, index: int) -> None:
        """Kill instance ``index`` at once (SIGKILL), as a fault drill: the vehicle vanishes from the network."""
        pid = self.pids[index]
        try:
            os.kill(pid, 9)
        except ProcessLookupError:
            pass

    def alive(self, index: int) -> bool:
        try:
            os.kill(self.pids[index], 0)
            return True
        except (ProcessLookupError, IndexError):
            return False

    def log(self, index: int) -> str:
        """PX4's console output of instance ``index`` so far (for failure messages)."""
        if self.run_dir is None:
            return ""
        p = self.run_dir / str(index) / "out.log"
        return p.read_text(errors="replace") if p.exists() else ""

    # -- readiness -------------------------------------------------------------------------------------

    def wait_ready(self) -> None:
        """Block until every instance sends heartbeats and reports its pre-arm checks passed.

        The listening sockets are closed before returning, so the test can bind the same ports.
        """
        from pymavlink import mavutil

        prearm = mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK
        conns = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{i.offboard_port}", source_system=250,
                                            dialect="common") for i in self.instances]
        ready = [False] * self.n
        deadline = time.monotonic() + self.ready_timeout
        try:
            while not all(ready):
                if time.monotonic() > deadline:
                    late = [i.index for i, r in zip(self.instances, ready) if not r]
                    tail = self.log(late[0])[-1500:]
                    raise RuntimeError(f"PX4 instance(s) {late} not ready in {self.ready_timeout:.0f} s; log:\n{tail}")
                for k, c in enumerate(conns):
                    if ready[k]:
                        continue
                    if not self.alive(k):
                        raise RuntimeError(f"PX4 instance {k} exited; log:\n{self.log(k)[-1500:]}")
                    m = c.recv_match(type="SYS_STATUS", blocking=True, timeout=0.2)
                    # PX4 sets MAV_SYS_STATUS_PREARM_CHECK in ``health`` only (not in ``present``), and only
                    # once its sensors report: ``present`` is 0 for the first second or so.
                    if m is not None and m.get_srcComponent() == 1:
                        ready[k] = bool(m.onboard_control_sensors_present and m.onboard_control_sensors_health & prearm)
        finally:
            for c in conns:
                c.close()

    # -- the machine-wide lock -------------------------------------------------------------------------

    def _acquire_lock(self) -> None:
        path = Path(tempfile.gettempdir()) / "covphoto-px4-sitl.lock"
        self._lock = open(path, "w")
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self._lock.close()
                    self._lock = None
                    raise RuntimeError(f"another PX4 SITL fleet held {path} for {LOCK_WAIT_S:.0f} s")
                time.sleep(0.5)

    def _release_lock(self) -> None:
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None


def _kill_quietly(pid: int) -> None:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return
    try:
        os.kill(pid, 15)
        for _ in range(20):
            time.sleep(0.1)
            os.kill(pid, 0)
        os.kill(pid, 9)
    except ProcessLookupError:
        pass
