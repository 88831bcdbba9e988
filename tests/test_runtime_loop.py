"""The fixed-rate loop on an injected clock and an in-memory vehicle: one command per tick, absolute
deadlines (no drift), skipping after a stall, arming/disarming, stop(), and the replay bookkeeping."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.airframe import load_airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_controllers, build_rate_model
from vtol_companion.errors import LinkError
from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
from vtol_companion.mavlink.codec import FrameDecoder
from vtol_companion.runtime.core import ControlCore
from vtol_companion.runtime.loop import ControlLoop
from vtol_companion.runtime.loop_types import LoopSettings
from vtol_companion.runtime.reference import ReferenceSchedule

RATE = 250.0
PERIOD = 4_000_000


class FakeClock:
    """Monotonic time that advances 1 µs per read (so spins end) and oversleeps by a fixed amount."""

    def __init__(self, oversleep_ns: int = 80_000) -> None:
        self.t = 1_000_000_000
        self.oversleep_ns = oversleep_ns

    def monotonic_ns(self) -> int:
        self.t += 1_000
        return self.t

    def unix_ns(self) -> int:
        return self.t + 1_700_000_000_000_000_000

    def sleep_ns(self, d: int) -> None:
        self.t += d + self.oversleep_ns


class FakeVehicle:
    """A Link behaving like the SITL: HEARTBEAT 1 Hz, ATTITUDE every 4 ms, ACKs every command."""

    url = "fake:"

    def __init__(self, clock: FakeClock, arm_result: int = 0, heartbeat: bool = True) -> None:
        self.clock = clock
        self.mav = mavlink2.MAVLink(None, 1, 1)
        self.dec = FrameDecoder()
        self.arm_result = arm_result
        self.heartbeat = heartbeat
        self.armed = False
        self.next_att = clock.t
        self.next_hb = clock.t
        self.motor_cmds: list[tuple[int, list[float]]] = []  # (time_usec, controls[:4])
        self.commands: list[tuple[int, float]] = []
        self.on_motor = None
        self.out: list[bytes] = []

    def _pack(self, msg) -> bytes:
        b = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return b

    def fileno(self) -> int:
        return -1

    def read_available(self):
        now = self.clock.t
        out = self.out
        self.out = []
        if self.heartbeat and now >= self.next_hb:
            base = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
            out.append(self._pack(self.mav.heartbeat_encode(2, 12, base, 0, 4)))
            self.next_hb += 1_000_000_000
        while now >= self.next_att:
            out.append(self._pack(self.mav.attitude_encode(self.next_att // 1_000_000, 0, 0, 0, 0, 0, 0)))
            self.next_att += PERIOD
        return [(b, None, None) for b in out]

    def write(self, data: bytes) -> bool:
        for f in self.dec.feed(data):
            if f.msg_name == "COMMAND_LONG":
                cmd = f.fields["command"]
                self.commands.append((cmd, f.fields["param1"]))
                result = self.arm_result if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM else 0
                if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and result == 0:
                    self.armed = f.fields["param1"] == 1.0
                self.out.append(self._pack(self.mav.command_ack_encode(cmd, result)))
            elif f.msg_name == "HIL_ACTUATOR_CONTROLS":
                self.motor_cmds.append((f.fields["time_usec"], f.fields["controls"][:4]))
                if self.on_motor:
                    self.on_motor(len(self.motor_cmds))
        return True

    def close(self) -> None:
        pass


class ListRecorder:
    def __init__(self) -> None:
        self.items: list[tuple] = []

    def raw(self, direction, frame, log_time_ns, publish_time_ns=None):
        self.items.append(("raw", direction, frame, log_time_ns))

    def decoded(self, sysid, compid, msg_name, message, seq, log_time_ns, publish_time_ns=None):
        self.items.append(("decoded", msg_name, message, log_time_ns))

    def record(self, topic, payload, log_time_ns, publish_time_ns=None):
        self.items.append(("record", topic, payload, log_time_ns, publish_time_ns))

    def stats(self):
        return {}

    def topic(self, name):
        return [i[2] for i in self.items if i[0] == "record" and i[1] == name]


@pytest.fixture(scope="module")
def f450():
    return load_airframe("f450")


@pytest.fixture(scope="module")
def model(f450):
    return build_rate_model(f450, RATE, ControllerConfig())


def make_loop(f450, model, clock, vehicle, duration_s=1.0, recorder=None, **settings):
    core = ControlCore(
        f450, RATE, build_controllers(f450, RATE, primary="lqr", model=model), ReferenceSchedule.from_spec("")
    )
    adapter = MavlinkAdapter(vehicle, f450, AdapterConfig(sysid=0, rate_hz=RATE, extra_streams_hz={}))
    s = LoopSettings(rate_hz=RATE, duration_ns=int(duration_s * 1e9), **settings)
    return ControlLoop(core, adapter, s, recorder=recorder, clock=clock)


def test_one_motor_command_per_tick_on_absolute_deadlines(f450, model):
    clock = FakeClock(oversleep_ns=80_000)  # below the 300 µs spin margin: the spin absorbs it
    veh = FakeVehicle(clock)
    rec = ListRecorder()
    loop = make_loop(f450, model, clock, veh, duration_s=1.0, recorder=rec)
    res = loop.run()
    assert res.stopped_by == "duration"
    st = res.stats
    assert st.ticks == 250 and st.motor_commands == 250 and st.deadline_misses == 0
    loops = rec.topic("/ctrl/loop")
    assert len(loops) == 250
    # exactly one HIL_ACTUATOR_CONTROLS per tick, stamped with that tick's instant
    assert [t for t, _ in veh.motor_cmds] == [lp["tick_ns"] // 1000 for lp in loops]
    assert all(0 <= j < 20_000 for j in st.jitter_ns)  # woke on the deadline (to the fake clock's 1 µs reads)
    wakes = np.cumsum([0, *st.period_ns])
    assert wakes[-1] == pytest.approx(249 * PERIOD, abs=20_000)  # no drift over 250 ticks
    assert (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) in veh.commands
    assert veh.commands[-1] == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)  # disarmed at the end


def test_rx_frames_total_counts_every_frame_handed_to_the_core(f450, model):
    clock = FakeClock()
    veh = FakeVehicle(clock)
    rec = ListRecorder()
    make_loop(f450, model, clock, veh, duration_s=0.3, recorder=rec).run()
    n_rx = 0
    for item in rec.items:
        if item[0] == "raw" and item[1] == "rx":
            n_rx += 1
        elif item[0] == "record" and item[1] == "/ctrl/loop":
            # the rx frames recorded before this tick's loop record are exactly those it consumed
            assert item[2]["rx_frames_total"] == n_rx
    assert n_rx > 70


def test_a_stall_skips_ticks_and_stays_on_the_grid(f450, model):
    clock = FakeClock()
    veh = FakeVehicle(clock)
    loop = make_loop(f450, model, clock, veh, duration_s=0.5, max_late_ticks=2)

    def stall(n: int) -> None:
        if n == 50:
            clock.t += 21_000_000  # the process stalls for 21 ms (5+ periods) after sending command 50

    veh.on_motor = stall
    st = loop.run().stats
    # tick 50 overran (1 miss); the next wake came 21 ms late: ticks 51-54 skipped (4 misses), 55 ran late
    assert st.skipped_ticks == 4 and st.deadline_misses == 5
    assert st.ticks + st.skipped_ticks == 125
    # the miss fraction is over the 125 periods that passed (the skipped ones are misses too), the same
    # figure in the run's summary, the bench and evaluate --live
    assert st.miss_fraction() == st.summary()["miss_fraction"] == pytest.approx(5 / 125)
    late = [j for j in st.jitter_ns if j > 20_000]
    assert len(late) == 1 and late[0] < PERIOD  # only the resuming tick was late: back on the grid


def test_stop_ends_control_and_disarms(f450, model):
    clock = FakeClock()
    veh = FakeVehicle(clock)
    loop = make_loop(f450, model, clock, veh, duration_s=0.0)  # 0: until stop()
    veh.on_motor = lambda n: loop.stop("test") if n == 40 else None
    res = loop.run()
    assert res.stopped_by == "test" and res.stats.motor_commands == 40
    assert veh.commands[-1] == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) and not veh.armed


def test_arming_refused_is_a_link_error(f450, model):
    clock = FakeClock()
    veh = FakeVehicle(clock, arm_result=mavlink2.MAV_RESULT_DENIED)
    with pytest.raises(LinkError, match="arming refused: MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_DENIED"):
        make_loop(f450, model, clock, veh).run()
    assert not veh.motor_cmds


def test_silent_vehicle_times_out_with_a_clear_error(f450, model):
    clock = FakeClock()
    veh = FakeVehicle(clock, heartbeat=False)
    with pytest.raises(LinkError, match="no HEARTBEAT from an autopilot"):
        make_loop(f450, model, clock, veh, connect_timeout_ns=2_000_000_000).run()


class ExplodingController:
    """A controller double that works for ``good`` ticks and then raises (a bug in the core's path)."""

    def __init__(self, inner, good: int) -> None:
        self.inner, self.good, self.calls = inner, good, 0

    def update(self, state, ref):
        self.calls += 1
        if self.calls > self.good:
            raise ZeroDivisionError("boom")
        return self.inner.update(state, ref)


def _fly_with(f450, double, duration_ns: int):
    """Fly the loop on a controller double (core errors end the run after a 0.2 s hold): result, vehicle, events."""
    clock = FakeClock()
    veh = FakeVehicle(clock)
    core = ControlCore(f450, RATE, double, ReferenceSchedule.from_spec(""))
    adapter = MavlinkAdapter(veh, f450, AdapterConfig(sysid=0, rate_hz=RATE, extra_streams_hz={}))
    events: list[str] = []
    s = LoopSettings(rate_hz=RATE, duration_ns=duration_ns, core_error_hold_ns=200_000_000)
    return ControlLoop(core, adapter, s, clock=clock, on_event=events.append).run(), veh, events


def test_a_raising_core_gets_the_hover_command_then_ends_the_run(f450, model):
    ctrl = ExplodingController(build_controllers(f450, RATE, primary="lqr", model=model), good=25)
    res, veh, events = _fly_with(f450, ctrl, duration_ns=0)
    assert res.stopped_by == "core_error"
    assert res.stats.core_errors == res.stats.ticks - 25 and 50 <= res.stats.core_errors <= 52
    c_hover = f450.hover_omega_radps / f450.omega_max_radps
    assert veh.motor_cmds[30][1] == pytest.approx([c_hover] * 4, abs=1e-6)  # never left uncommanded
    assert sum("control core raised ZeroDivisionError: boom" in e for e in events) == 1
    assert veh.commands[-1] == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)


class SettleExplodingController:
    """A controller double whose settle (run by the loop after the send) raises from the ``good``-th call on."""

    def __init__(self, inner, good: int) -> None:
        self.inner, self.good, self.calls = inner, good, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def update(self, state, ref):
        return self.inner.update(state, ref)

    def settle(self):
        self.calls += 1
        if self.calls > self.good:
            raise ZeroDivisionError("boom after the send")
        self.inner.settle()


def test_a_settle_that_raises_after_the_send_is_a_core_error_hover_then_the_end(f450, model):
    """The work moved after the send (the filter's input history) can raise too: that must end like a core
    error in the tick (level hover, then the run's end after the hold), not fly on a filter that never hears
    of the commands (regression: it was counted and forgotten, and the next tick flew on)."""
    ctrl = SettleExplodingController(build_controllers(f450, RATE, primary="lqr", model=model), good=25)
    res, veh, events = _fly_with(f450, ctrl, duration_ns=2_000_000_000)
    assert res.stopped_by == "core_error"
    assert 50 <= res.stats.core_errors <= 53 and res.stats.ticks <= 25 + 53
    c_hover = f450.hover_omega_radps / f450.omega_max_radps
    assert veh.motor_cmds[30][1] == pytest.approx([c_hover] * 4, abs=1e-6)  # the failsafe's level hover
    assert sum("control core raised ZeroDivisionError: boom after the send" in e for e in events) == 1
    assert veh.commands[-1] == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)


def test_a_failing_send_still_records_the_frames_of_its_tick(f450, model):
    """Recording waits until the command is out; when the send itself raises, the tick's rx frames must still
    reach the log (they are the ones that explain the failure)."""
    clock = FakeClock()
    veh = FakeVehicle(clock)
    rec = ListRecorder()
    loop = make_loop(f450, model, clock, veh, duration_s=1.0, recorder=rec)

    def boom(n):
        if n == 20:
            raise LinkError("fake: send failed")

    veh.on_motor = boom
    with pytest.raises(LinkError, match="send failed"):
        loop.run()
    assert len(rec.topic("/ctrl/loop")) == 19  # the 20th tick never finished...
    last_loop = max(i for i, item in enumerate(rec.items) if item[0] == "record" and item[1] == "/ctrl/loop")
    after = [item for item in rec.items[last_loop + 1 :] if item[0] in ("raw", "decoded")]
    # ...but its ATTITUDE is in the log, before anything of the disarm that follows (its COMMAND_LONG tx)
    assert after[0][:2] == ("raw", "rx") and after[1][:2] == ("decoded", "ATTITUDE")
