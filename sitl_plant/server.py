"""The SITL loop: the plant plus its MAVLink face, paced by the wall clock or in lockstep.

- Real time: simulated time follows the monotonic clock; the physics is stepped up to "now" on its grid,
  telemetry goes out when due, and the loop sleeps in ``select`` until the next physics step or message.
- Lockstep: simulated time advances by ``lockstep_period_ns`` for every motor command received (any of the
  three profiles, armed or not), then the telemetry that became due is sent, stamped with simulated time.
  A client that waits for ATTITUDE before it sends its next command runs as fast as both sides can, and
  the run is deterministic (same seed, same commands: same telemetry). While such a client answers within
  ``lockstep_spin_ns`` the wait for its next command polls instead of sleeping (``sitl_plant.waiting``).

Initial state ``ground`` rests on the ground; ``hover`` holds the vehicle level at the altitude with its
rotors at hover speed, frozen as on a test stand (time runs, the physics does not) until it is armed, so a
controller can connect first. On arming from the stand the motors are told the hover command, which the
controller then replaces.
"""

from __future__ import annotations

import contextlib
import select
import time
from collections.abc import Callable
from dataclasses import dataclass

from sitl_plant.ckernel import KERNELS, kernel_factory
from sitl_plant.dynamics import Plant, PlantConfig
from sitl_plant.endpoint import Endpoint
from sitl_plant.face_outputs import AUTOPILOT_PERIOD_NS
from sitl_plant.mavlink_face import MavlinkFace
from sitl_plant.waiting import ReadableWait
from vtol_companion.airframe import Airframe
from vtol_companion.errors import ConfigError
from vtol_companion.security import AllowList, SigningKey

_IDLE_WAIT_S = 0.05  # longest select() sleep: bounds the reaction time to a stop request
_MAX_CATCH_UP_NS = 100_000_000  # after a longer stall of this process, telemetry resynchronises (drops)


@dataclass(frozen=True)
class ServerConfig:
    endpoint: Endpoint
    lockstep: bool = False
    lockstep_period_ns: int = 4_000_000
    # lockstep: how long to poll for the next command before sleeping, while the client answers that fast
    # (sitl_plant.waiting); 0: always sleep
    lockstep_spin_ns: int = 300_000
    command_timeout_ns: int = 0  # 0: none (PX4 keeps Actuator-Set values for ever)
    initial: str = "ground"
    altitude_m: float = 10.0
    profile: str = "any"
    signing_key: SigningKey | None = None  # docs/signing.md
    allow: AllowList | None = None  # who may command; None: everyone
    # simulated seconds per wall second in real time: PX4 SITL's simulator-driven clock ran at 0.987 here, so
    # its time_boot_ms and TIMESYNC drift 13 ms/s from the companion's clock (and its physics run as slow)
    clock_rate: float = 1.0
    # the RK4 the plant integrates with (sitl_plant.ckernel): 'auto' (compiled where a C compiler builds it
    # and it checks identical to the generated Python, else that Python), 'c' or 'python'
    physics_kernel: str = "auto"

    def __post_init__(self) -> None:
        if self.initial not in ("ground", "hover"):
            raise ConfigError(f"--initial {self.initial!r}: must be 'ground' or 'hover'")
        if self.lockstep_period_ns <= 0:
            raise ConfigError(f"--lockstep-period must be > 0 s, got {self.lockstep_period_ns / 1e9!r}")
        if not 0 <= self.lockstep_spin_ns <= 10_000_000:
            raise ConfigError(f"--lockstep-spin must be within 0 .. 0.01 s, got {self.lockstep_spin_ns / 1e9!r}")
        if self.command_timeout_ns < 0:
            raise ConfigError(f"--command-timeout must be >= 0 s (0: none), got {self.command_timeout_ns / 1e9!r}")
        if not 0.5 <= self.clock_rate <= 2.0:
            raise ConfigError(f"--clock-rate must be within 0.5 .. 2 (simulated s per wall s), got {self.clock_rate!r}")
        if self.physics_kernel not in KERNELS:
            raise ConfigError(f"--physics-kernel {self.physics_kernel!r}: must be one of {', '.join(KERNELS)}")
        if self.lockstep and self.clock_rate != 1.0:
            raise ConfigError("--clock-rate applies to real time only: lockstep time is set by the commands")


class SitlServer:
    """Owns the plant and the face; :meth:`run` loops until ``stop()`` returns True."""

    def __init__(
        self,
        airframe: Airframe,
        plant_config: PlantConfig,
        config: ServerConfig,
        *,
        wall_clock_ns: Callable[[], int] = time.monotonic_ns,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.config = config
        self.plant = Plant(airframe, plant_config, kernel_factory(config.physics_kernel, log))
        self.on_stand = config.initial == "hover"
        if self.on_stand:
            self.plant.reset_hover(config.altitude_m)
            arm_command = self.plant.hover_command().tolist()
        else:
            self.plant.reset_ground()
            arm_command = [0.0] * self.plant.n_rotors
        self.wall_clock_ns = wall_clock_ns
        self.log = log or (lambda _msg: None)
        self.waiter: ReadableWait | None = None  # lockstep's wait for commands (set by run)
        self.face = MavlinkFace(
            config.endpoint,
            self.plant,
            command_timeout_ns=config.command_timeout_ns,
            profile=config.profile,
            arm_command=arm_command,
            wall_clock_ns=wall_clock_ns,
            on_arm=self._on_arm,
            log=log,
            signing_key=config.signing_key,
            allow=config.allow,
        )

    @property
    def local_address(self) -> tuple[str, int]:
        return self.face.local_address

    def _on_arm(self, armed: bool) -> None:
        if armed and self.on_stand:
            self.on_stand = False  # released from the stand: the physics starts now

    def advance(self, duration_ns: int) -> None:
        if self.on_stand:
            self.plant.hold(duration_ns)
            return
        face, plant = self.face, self.plant
        if not face.autopilot_drives():
            face.update_outputs()
            plant.advance(face.motor_cmd, duration_ns)
            return
        # the autopilot flies: its command is renewed every AUTOPILOT_PERIOD_NS of simulated time
        h = plant.physics_step_ns
        chunk = max(h, AUTOPILOT_PERIOD_NS - AUTOPILOT_PERIOD_NS % h)
        while duration_ns > 0:
            d = min(chunk, duration_ns)
            face.update_outputs()
            plant.advance(face.motor_cmd, d)
            duration_ns -= d

    def run(self, stop: Callable[[], bool]) -> None:
        try:
            if self.config.lockstep:
                self._run_lockstep(stop)
            else:
                self._run_realtime(stop)
        finally:
            self.face.close()

    def _wait(self, timeout_s: float) -> None:
        # PEP 475 retries select() after a signal; suppress covers a handler that lands mid-call anyway
        with contextlib.suppress(InterruptedError):
            select.select([self.face], [], [], max(0.0, min(timeout_s, _IDLE_WAIT_S)))

    def _run_lockstep(self, stop: Callable[[], bool]) -> None:
        face, period = self.face, self.config.lockstep_period_ns
        self.waiter = ReadableWait(face.fileno(), self.config.lockstep_spin_ns)
        face.send_due()
        while not stop():
            self.waiter.wait(_IDLE_WAIT_S)
            ticked = False
            # one datagram per wait: a lockstep client's command is alone in the queue (it waits for the reply),
            # and anything behind it makes the next wait return at once, so no poll asks whether more is queued
            for _tick in face.poll(1):
                self.advance(period)
                face.check_timeout()
                face.send_due()  # what fell due, on both clocks
                ticked = True
            if not ticked:
                face.send_due()  # new clients get their first telemetry; HEARTBEAT on the wall clock

    def _run_realtime(self, stop: Callable[[], bool]) -> None:
        face, plant = self.face, self.plant
        h = plant.physics_step_ns
        rate = self.config.clock_rate
        w0, s0 = self.wall_clock_ns(), plant.t_ns

        def sim_now() -> int:
            return s0 + round((self.wall_clock_ns() - w0) * rate)

        warned = False
        while not stop():
            # integrate up to "now" with the command that held until now, then apply what arrived
            self._catch_up(sim_now())
            lag_ns = sim_now() - plant.t_ns
            if lag_ns > 1_000_000_000 and not warned:
                warned = True  # e.g. a physics rate this machine cannot integrate in real time
                self.log(f"cannot keep real time: simulated time is {lag_ns / 1e9:.1f} s behind the wall clock")
            for _tick in face.poll():
                pass
            face.check_timeout()
            face.send_due()
            # sleep until the next telemetry instant or the command-timeout deadline (or a datagram)
            nxt = plant.t_ns + 50 * h
            due = face.next_due_ns()
            if due is not None:
                nxt = min(nxt, due)
            if face.command_timeout_ns and face.armed and not face.timed_out:
                nxt = min(nxt, face.last_cmd_t_ns + face.command_timeout_ns + h)
            self._wait((max(nxt, plant.t_ns + h) - sim_now()) / rate / 1e9)

    def _catch_up(self, target_ns: int) -> None:
        """Advance on the physics grid to ``target_ns``, stopping at every telemetry instant on the way.

        When the operating system stalls this process for a few milliseconds, the samples that fell due
        meanwhile are still sent, late but each with its own simulated time and state, instead of being
        lost; the simulated vehicle itself never stalls. Longer stalls than ``_MAX_CATCH_UP_NS`` skip ahead.
        """
        plant, face, h = self.plant, self.face, self.plant.physics_step_ns
        end = target_ns - (target_ns - plant.t_ns) % h
        if end - plant.t_ns > _MAX_CATCH_UP_NS:
            # skip the telemetry in between; at most _MAX_CATCH_UP_NS per call, so that a plant slower than
            # real time still serves the socket and stop requests between chunks
            self.advance(_MAX_CATCH_UP_NS - _MAX_CATCH_UP_NS % h)
            return
        while plant.t_ns < end:
            stop_at = end
            due = face.next_due_ns()
            if due is not None and due < end:
                # the first grid point at or after the due instant
                stop_at = max(plant.t_ns + h, due + (-(due - plant.t_ns)) % h)
            self.advance(stop_at - plant.t_ns)
            if stop_at < end:
                face.send_due()
