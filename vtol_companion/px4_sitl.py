"""Start PX4's own firmware (SITL with its built-in SIH simulator) from a build folder, and stop it.

A build folder is PX4's ``build/px4_sitl_default`` (or an extracted copy of one): ``bin/px4`` is the daemon,
``bin/px4-*`` its client commands, ``etc/`` the start-up scripts. Each :func:`start_px4_sitl` runs its own
PX4 instance ``-i N`` in a fresh working directory (so it starts from default parameters), on ports derived
from N, and :meth:`Px4Sitl.stop` ends it by its pid (SIGTERM, then SIGKILL).

Instances 10-99 are used (below 10 is what users run by hand). PX4's onboard link sends to a fixed remote
port (14540 + N, one shared 14549 from N = 10) and keeps the first partner that writes to it for good, so a
second client from another port would hear nothing; each instance here therefore gets a free port of its own
as the onboard link's remote (a copy of PX4's ``px4-rc.mavlink`` found first on PATH sets it), and every
companion, ``px4-setup`` and ``run`` alike, listens there: ``udpin:127.0.0.1:PORT``.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import re
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from vtol_companion.errors import ConfigError, LinkError

ENV_BUILD = "VTOL_PX4_SITL"  # a PX4 build folder (bin/px4 and etc/), e.g. build/px4_sitl_default
READY_TEXT = "Ready for takeoff!"  # commander's line once the estimator has converged (arming allowed)
ALREADY_RUNNING_TEXT = "PX4 server already running"
INSTANCES = range(10, 100)
PARAM_NAME = re.compile(r"[A-Z][A-Z0-9_]{0,15}")  # PX4 parameter names: at most 16 characters
# UDP ports PX4 binds for instance N (etc/init.d-posix/px4-rc.mavlink): GCS, onboard, payload, gimbal, SIH display
_PORT_BASES = (18570, 14580, 14280, 13030, 19450)


def onboard_port(instance: int) -> int:
    """The port of PX4's onboard (offboard API) MAVLink link for instance N; it listens there."""
    return 14580 + instance


def find_build(path: str | os.PathLike | None) -> Path:
    """The build folder at ``path`` after checking it holds ``bin/px4`` and ``etc/``; ConfigError otherwise."""
    if not path:
        raise ConfigError(f"PX4 SITL: no build folder given (set {ENV_BUILD} to a PX4 build/px4_sitl_default)")
    p = Path(path)
    if (p / "px4-sitl" / "bin" / "px4").is_file():  # the folder an archive was extracted into
        p = p / "px4-sitl"
    if not (p / "bin" / "px4").is_file():
        raise ConfigError(f"PX4 SITL {str(path)!r}: no bin/px4 in it (expected a PX4 build/px4_sitl_default)")
    if not (p / "etc" / "init.d-posix").is_dir():
        raise ConfigError(f"PX4 SITL {str(path)!r}: no etc/init.d-posix start-up scripts in it")
    return p


def _ports_free(instance: int) -> bool:
    for base in _PORT_BASES:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("0.0.0.0", base + instance))
            except OSError:
                return False
    return True


@dataclass
class Px4Sitl:
    """A running PX4 SITL instance."""

    build: Path
    instance: int
    workdir: Path
    proc: subprocess.Popen
    companion_port: int  # where the instance's onboard link sends (the companion listens here)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def sysid(self) -> int:
        return self.instance + 1  # rcS: MAV_SYS_ID = instance + 1

    @property
    def connect_url(self) -> str:
        """What a companion passes to ``--connect`` to reach this instance's onboard link."""
        return f"udpin:127.0.0.1:{self.companion_port}"

    @property
    def log_path(self) -> Path:
        return self.workdir / "px4.log"

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def command(self, name: str, *args: str, timeout_s: float = 10.0) -> str:
        """Run a PX4 client command (``bin/px4-NAME --instance N ARGS``) against this instance; its output."""
        argv = [str(self.build / "bin" / f"px4-{name}"), "--instance", str(self.instance), *args]
        done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=self.workdir, check=False)
        return done.stdout + done.stderr

    def stream(self, msg_name: str, rate_hz: float) -> str:
        """Make PX4 stream ``msg_name`` on the onboard link (e.g. HIL_STATE_QUATERNION, SIH's true state)."""
        port = str(onboard_port(self.instance))
        return self.command("mavlink", "stream", "-u", port, "-s", msg_name, "-r", f"{rate_hz:g}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM by pid, SIGKILL after ``timeout_s``; always waits for the process (no zombie). Exit code."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mavlink_rc(build: Path, folder: Path, companion_port: int) -> None:
    """``folder/px4-rc.mavlink``: PX4's own, with the onboard link's remote port set to ``companion_port``."""
    text = (build / "etc" / "init.d-posix" / "px4-rc.mavlink").read_text()
    lines = text.splitlines()
    first = next((i for i, line in enumerate(lines) if line.lstrip().startswith("mavlink start")), None)
    if first is None or "udp_offboard_port_remote" not in text:
        raise ConfigError(f"PX4 SITL {build}: px4-rc.mavlink has no onboard link to redirect (no offboard port)")
    lines.insert(first, f"udp_offboard_port_remote={companion_port}  # vtol_companion.px4_sitl: the companion's port")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "px4-rc.mavlink").write_text("\n".join(lines) + "\n")


def boot_params_env(params: Mapping[str, float] | None) -> dict[str, str]:
    """PX4 parameters to set at boot, as PX4 SITL's rcS reads them: ``PX4_PARAM_<NAME>=<value>`` environment
    variables, applied before the simulator and the controllers start (SIH reads its step rate,
    ``min(IMU_GYRO_RATEMAX, IMU_INTEG_RATE)``, only then). ConfigError names a bad name or value."""
    env: dict[str, str] = {}
    for name, value in (params or {}).items():
        if not PARAM_NAME.fullmatch(name):
            raise ConfigError(f"PX4 boot parameter {name!r}: not a PX4 parameter name (A-Z, 0-9, _, at most 16)")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"PX4 boot parameter {name}: value must be a finite number, got {value!r}")
        env[f"PX4_PARAM_{name}"] = repr(float(value)) if isinstance(value, float) else str(value)
    return env


def parse_boot_param(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` (a command line's ``--px4-param``) -> (NAME, value): an int when it reads as one."""
    name, sep, raw = text.partition("=")
    if not sep:
        raise ConfigError(f"PX4 parameter {text!r}: expected NAME=VALUE, e.g. IMU_GYRO_RATEMAX=1000")
    try:
        value: float = int(raw)
    except ValueError:
        try:
            value = float(raw)
        except ValueError:
            raise ConfigError(f"PX4 parameter {name}: value {raw!r} is not a number") from None
    boot_params_env({name: value})  # the same checks as at start
    return name, value


def _launch(
    build: Path, instance: int, workdir: Path, model: str, companion_port: int, boot_env: dict[str, str]
) -> subprocess.Popen:
    rc = workdir / "rc"
    _mavlink_rc(build, rc, companion_port)
    # rcS appends etc/init.d-posix to PATH, so this folder's px4-rc.mavlink is found first
    env = dict(os.environ, PX4_SIM_MODEL=model, PX4_SIMULATOR="sihsim", PATH=f"{rc}:{os.environ.get('PATH', '')}")
    env.update(boot_env)
    argv = [str(build / "bin" / "px4"), "-d", "-i", str(instance), "-w", str(workdir), str(build / "etc")]
    with open(workdir / "px4.log", "wb") as log:
        return subprocess.Popen(
            argv, cwd=workdir, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT
        )


def start_px4_sitl(
    build: str | os.PathLike,
    *,
    workdir: str | os.PathLike | None = None,
    instance: int | None = None,
    model: str = "sihsim_quadx",
    ready_timeout_s: float = 60.0,
    rng: random.Random | None = None,
    params: Mapping[str, float] | None = None,
) -> Px4Sitl:
    """Start PX4 SITL and wait for commander's ``Ready for takeoff!``.

    ``workdir``: where the instance's fresh working folder ``px4-iN`` (parameters, logs, dataman) is made;
    a temporary folder when None.
    ``instance``: N, or None for a free one in 10-99 (ports free and no PX4 already running as N).
    ``params``: PX4 parameters set at boot (:func:`boot_params_env`), e.g. ``{"IMU_GYRO_RATEMAX": 1000,
    "IMU_INTEG_RATE": 1000}`` for a 1 kHz SIH.
    Raises LinkError with the end of PX4's log when it exits or is not ready in time (and stops it).
    """
    boot_env = boot_params_env(params)  # a bad name or value fails before anything starts
    root = find_build(build)
    base = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="px4-sitl-"))
    base.mkdir(parents=True, exist_ok=True)
    rng = rng or random.Random()
    candidates = [instance] if instance is not None else rng.sample(list(INSTANCES), len(INSTANCES))
    for n in candidates:
        if instance is None and not _ports_free(n):
            continue
        wd = base / f"px4-i{n}"
        wd.mkdir(parents=True, exist_ok=True)
        port = _free_udp_port()
        sitl = Px4Sitl(root, n, wd, _launch(root, n, wd, model, port, boot_env), port)
        try:
            if _wait_ready(sitl, ready_timeout_s):
                _check_boot_params(sitl, params)
                return sitl
        except BaseException:
            sitl.stop()
            raise
        sitl.stop()  # "already running" for this N: try the next one
        if instance is not None:
            break
    raise LinkError(f"PX4 SITL: no free instance (tried {len(candidates)}) in {base}")


def _check_boot_params(sitl: Px4Sitl, params: Mapping[str, float] | None) -> None:
    """Each boot parameter reads back as set: PX4's rcS sets them with ``param set`` and goes on past a name
    it does not know, so a misspelt name would otherwise leave the default (a "1 kHz" run at 250 Hz)."""
    for name, value in (params or {}).items():
        text = sitl.command("param", "show", name)
        m = re.search(rf"{re.escape(name)}\s*\[[^\]]*\]\s*:\s*(\S+)", text)
        if m is None:
            raise LinkError(f"PX4 SITL: boot parameter {name} is not a parameter of this build (param show: "
                            f"{text.strip()[-120:]!r})")
        try:
            got = float(m.group(1))
        except ValueError:
            raise LinkError(f"PX4 SITL: boot parameter {name} reads back {m.group(1)!r}") from None
        if not math.isclose(got, float(value), rel_tol=1e-4, abs_tol=1e-4):
            raise LinkError(f"PX4 SITL: boot parameter {name} = {value!r} reads back {got!r}")


def _wait_ready(sitl: Px4Sitl, timeout_s: float) -> bool:
    """True once ready; False if another PX4 holds the instance; LinkError when PX4 fails or is too slow."""
    t_end = time.monotonic() + timeout_s
    while True:
        text = sitl.log_text()
        if READY_TEXT in text:
            return True
        if ALREADY_RUNNING_TEXT in text:
            return False
        if not sitl.alive() or time.monotonic() > t_end:
            what = f"exited with code {sitl.proc.returncode}" if not sitl.alive() else f"not ready in {timeout_s:g} s"
            tail = " | ".join(line.strip() for line in text.strip().splitlines()[-5:])
            sitl.stop()
            raise LinkError(f"PX4 SITL instance {sitl.instance} {what} (log {sitl.log_path}: {tail})")
        time.sleep(0.1)


@contextlib.contextmanager
def px4_sitl(build: str | os.PathLike, **kwargs) -> Iterator[Px4Sitl]:
    """:func:`start_px4_sitl` as a context manager that always stops and reaps the instance."""
    sitl = start_px4_sitl(build, **kwargs)
    try:
        yield sitl
    finally:
        sitl.stop()
