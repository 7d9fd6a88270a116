"""Real PX4 SITL instances (the SIH quadrotor, no Gazebo) from a prebuilt build folder.

A build folder holds ``bin/px4`` and ``etc/`` (PX4's ROMFS), like ``build/px4_sitl_default`` of a
PX4-Autopilot checkout or the prebuilt ``../shared/px4-sitl``. Instance N (0-9) of PX4 SITL sends
its offboard/API MAVLink link to UDP 127.0.0.1:14540+N with system id N+1 (MAVSDK:
``udpin://0.0.0.0:14540+N``) and takes the machine-wide lock ``/tmp/px4_lock-N``, so one N runs once
per machine: :func:`start` claims a free N with a lock file of its own per N (``fcntl.flock``, so
parallel test workers and demos never collide and a crashed owner frees it), runs ``px4 -i N -d
etc`` in a fresh working folder with the home and parameters given (``PX4_HOME_*``,
``PX4_PARAM_<NAME>``, read by PX4's rcS), and returns once PX4's startup script has finished; the
returned :class:`Px4Instance` stops exactly that process, by its PID.

PX4's shell commands (``px4-param``, ...) are links to ``px4`` in ``bin/``; a copy of the folder that
lost those links (plain files, no exec bit: PX4's rcS then fails with "px4-param: Permission
denied") is run through a shadow folder of links (:func:`usable_build`).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

API_PORT_BASE = 14540  # instance N sends its offboard/API link to 127.0.0.1:14540+N
INSTANCES = range(10)
#: UDP ports PX4 instance N binds (base + N): the GCS, onboard, API, gimbal and custom links
BOUND_PORT_BASES = (18570, 14580, 14280, 13030, 19450)
SIH_AIRFRAME = "10040"  # sihsim_quadx
STARTUP_OK = "Startup script returned successfully"
STARTUP_FAILED = "Startup script returned with return value"
ARMABLE_AFTER_S = 4.0  # s after start: "heading estimate not stable" before (measured ~3.5-4 s)
CAP_SYS_NICE = 23  # Linux capability bit: may set real-time scheduling (SCHED_FIFO)

_log = logging.getLogger("utm4d.px4sitl")
_warned_not_realtime = False


class Px4Error(RuntimeError):
    """A build folder that cannot run, no free instance, or a PX4 that did not start."""


def check_build(folder: str | os.PathLike) -> Path:
    """The build folder, resolved; :class:`Px4Error` naming what is missing otherwise."""
    build = Path(folder).expanduser().resolve()
    px4 = build / "bin" / "px4"
    if not (px4.is_file() and os.access(px4, os.X_OK)):
        raise Px4Error(f"{folder}: no PX4 SITL binary bin/px4 (a build folder has bin/px4 and etc/)")
    if not (build / "etc" / "init.d-posix" / "rcS").is_file():
        raise Px4Error(f"{folder}: no etc/init.d-posix/rcS (a build folder has bin/px4 and etc/)")
    return build


def usable_build(folder: str | os.PathLike) -> Path:
    """A build folder PX4 can run from: ``folder`` itself when its ``bin/px4-*`` commands are
    executable, else a shadow folder (in the temp dir, one per source folder, made once) whose
    ``bin/`` links ``px4`` and every ``px4-*`` command to the real binary and whose ``etc`` links
    to the real one."""
    build = check_build(folder)
    bin_dir = build / "bin"
    cmds = [p for p in bin_dir.iterdir() if p.name.startswith("px4-") and p.name != "px4-alias.sh"]
    if all(os.access(p, os.X_OK) for p in cmds):
        return build
    key = hashlib.sha1(str(build).encode()).hexdigest()[:12]
    shadow = Path(tempfile.gettempdir()) / f"utm4d-px4-build-{key}"
    if (shadow / "bin" / "px4").exists() and (shadow / "etc").exists():
        return shadow
    tmp = Path(tempfile.mkdtemp(prefix=f".utm4d-px4-build-{key}-", dir=tempfile.gettempdir()))
    (tmp / "bin").mkdir()
    (tmp / "bin" / "px4").symlink_to(bin_dir / "px4")
    for p in bin_dir.iterdir():
        if p.name.startswith("px4-"):
            (tmp / "bin" / p.name).symlink_to("px4" if p.name != "px4-alias.sh" else p)
    (tmp / "etc").symlink_to(build / "etc")
    try:
        tmp.rename(shadow)
    except OSError:  # another process made it first
        shutil.rmtree(tmp, ignore_errors=True)
    return shadow


def realtime_capable() -> bool:
    """Whether a PX4 started from this process can run its threads real-time.

    PX4 SITL asks for SCHED_FIFO (priority up to 99) for its simulator, estimator and controller
    threads; it gets it only with CAP_SYS_NICE (root on a normal machine, not in a container that
    drops it). Without it they share the CPU like any process, and a machine busy with other work
    starves the SIH simulator: "No valid data from Baro 0", then PX4's failsafe (seen on CI)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> CAP_SYS_NICE & 1)
    except OSError:
        pass
    return False


def _lock_dir() -> Path:
    return Path(os.environ.get("UTM4D_PX4_LOCK_DIR", tempfile.gettempdir()))


def _px4_lock_free(n: int) -> bool:
    """PX4's own machine-wide lock for instance n (/tmp/px4_lock-n, flock) is not held."""
    path = f"/tmp/px4_lock-{n}"
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return True
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _ports_free(n: int) -> bool:
    for base in BOUND_PORT_BASES:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", base + n))
            except OSError:
                return False
    return True


def claim_instance(wanted: int | None = None) -> tuple[int, int]:
    """Claim a PX4 instance number: (N, fd of its lock file, held until closed). ``wanted``: that
    N or :class:`Px4Error`; else the first free one."""
    lock_dir = _lock_dir()
    lock_dir.mkdir(parents=True, exist_ok=True)
    for n in ([wanted] if wanted is not None else INSTANCES):
        if n not in INSTANCES:
            raise Px4Error(f"PX4 instance {n}: expected 0-9")
        fd = os.open(lock_dir / f"utm4d-px4-{n}.lock", os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise
            continue
        if _px4_lock_free(n) and _ports_free(n):
            return n, fd
        os.close(fd)  # a PX4 not started by us holds it
    what = f"instance {wanted}" if wanted is not None else "instances 0-9"
    raise Px4Error(f"PX4 {what}: all in use on this machine (/tmp/px4_lock-N or their UDP ports)")


@dataclass
class Px4Instance:
    """One running PX4 SITL process; :meth:`stop` ends it (SIGTERM, SIGKILL after a timeout)."""

    instance: int
    process: subprocess.Popen
    run_dir: Path
    home: tuple[float, float, float]
    params: dict[str, float | int] = field(default_factory=dict)
    started_at: float = 0.0  # time.monotonic() at launch
    _lock_fd: int | None = None
    _remove: Path | None = None  # a temporary working folder removed on stop

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def sysid(self) -> int:
        return self.instance + 1

    @property
    def api_port(self) -> int:
        """UDP port PX4 sends its offboard/API link to (on 127.0.0.1)."""
        return API_PORT_BASE + self.instance

    @property
    def url(self) -> str:
        """MAVSDK connection URL for ``utm4d fly --connect``."""
        return f"udpin://127.0.0.1:{self.api_port}"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "px4.log"

    def ulogs(self) -> list[Path]:
        """PX4's own flight logs (.ulg) of this run, oldest first."""
        return sorted((self.run_dir / "log").glob("*/*.ulg"))

    def running(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """Stop this PX4 (by its PID: SIGTERM, PX4's clean shutdown; SIGKILL after ``timeout_s``)
        and free its instance number. Returns the exit code."""
        try:
            if self.process.poll() is None:
                self.process.send_signal(signal.SIGTERM)
                try:
                    self.process.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait(10.0)
        finally:
            if self._lock_fd is not None:
                os.close(self._lock_fd)
                self._lock_fd = None
            if self._remove is not None:
                shutil.rmtree(self._remove, ignore_errors=True)
                self._remove = None
        return self.process.returncode

    def __enter__(self) -> "Px4Instance":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start(build: str | os.PathLike, *, home: tuple[float, float, float] = (37.4110, -6.0010, 0.0),
          instance: int | None = None, params: Mapping[str, float | int] | None = None,
          run_root: str | os.PathLike | None = None, logger: bool = False,
          timeout_s: float = 60.0) -> Px4Instance:
    """Start one PX4 SITL SIH instance from ``build`` at ``home`` (lat deg, lon deg, ground alt m)
    and return once its startup script finished (it becomes armable ~4 s later).

    ``params``: PX4 parameters set at boot. ``logger``: keep PX4's .ulg flight logger on (about
    8 MB per 30 s of flight, in ``run_dir/log``; off by default). ``run_root``: where the working
    folder ``instN`` is made (default: a new temporary folder, removed by :meth:`Px4Instance.stop`).
    Each start begins from PX4's default parameters."""
    global _warned_not_realtime
    folder = usable_build(build)
    if not _warned_not_realtime and not realtime_capable():
        _warned_not_realtime = True
        _log.warning("PX4 runs without real-time priority here (no CAP_SYS_NICE): other work on this "
                    "machine can starve its simulator and trip PX4's failsafe")
    n, fd = claim_instance(instance)
    temp_root = None
    try:
        if run_root is None:
            root = temp_root = Path(tempfile.mkdtemp(prefix="utm4d-px4-"))
        else:
            root = Path(run_root)
        run_dir = root / f"inst{n}"
        if run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True)
        all_params = dict(params or {})
        if not logger:  # (SDLOG_MODE -1 does not do it: rc.logging starts the logger unless
            all_params.setdefault("SDLOG_BACKEND", 0)  # SDLOG_BACKEND is 0)
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}
        env.update(PX4_SYS_AUTOSTART=SIH_AIRFRAME, PX4_SIM_MODEL="sihsim_quadx",
                   PX4_HOME_LAT=f"{home[0]:.8f}", PX4_HOME_LON=f"{home[1]:.8f}", PX4_HOME_ALT=f"{home[2]:.3f}")
        env.update({f"PX4_PARAM_{k}": str(v) for k, v in all_params.items()})
        log = open(run_dir / "px4.log", "wb")
        try:
            proc = subprocess.Popen([str(folder / "bin" / "px4"), "-i", str(n), "-d", str(folder / "etc")],
                                    cwd=run_dir, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        finally:
            log.close()
        inst = Px4Instance(n, proc, run_dir, tuple(float(v) for v in home), all_params, time.monotonic(), fd,
                           temp_root)
    except BaseException:
        os.close(fd)
        if temp_root is not None:
            shutil.rmtree(temp_root, ignore_errors=True)
        raise
    try:
        _wait_started(inst, timeout_s)
    except BaseException:
        inst.stop()
        raise
    return inst


def _wait_started(inst: Px4Instance, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        text = inst.log_path.read_text(errors="replace") if inst.log_path.exists() else ""
        if STARTUP_OK in text:
            return
        if STARTUP_FAILED in text or inst.process.poll() is not None:
            tail = "\n".join(text.splitlines()[-8:])
            raise Px4Error(f"PX4 instance {inst.instance} did not start (log {inst.log_path}):\n{tail}")
        if time.monotonic() > deadline:
            raise Px4Error(f"PX4 instance {inst.instance}: startup not finished after {timeout_s:g} s "
                           f"(log {inst.log_path})")
        time.sleep(0.1)
