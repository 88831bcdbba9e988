"""Who the controller listens to: only its vehicle (sysid of the vehicle, compid 1). Other senders'
telemetry (another vehicle, a ground station, a spoofer with a different id, the companion's own id echoed
back) is ignored and counted, through the same decoder and pure core the live loop uses."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.airframe import load_airframe
from vtol_companion.mavlink.codec import FrameDecoder
from vtol_companion.runtime.core import ControlCore
from vtol_companion.runtime.reference import ReferenceSchedule

RATE_HZ = 250.0
PERIOD_NS = 4_000_000


class Recording:
    """A stand-in controller that records the states it was given (the core is what is under test)."""

    def __init__(self, airframe):
        from vtol_companion.control.types import Command, SolveResult

        self._cmd = Command
        self._res = SolveResult
        self.u = np.full(airframe.n_rotors, airframe.hover_omega_radps**2)
        self.omega_max = airframe.omega_max_radps
        self.states = []

    def update(self, state, ref):
        self.states.append(state)
        solve = self._res(u_radps2=self.u, ok=True, status="solved")
        return self._cmd(u_radps2=self.u, motor_cmd_norm=np.sqrt(self.u) / self.omega_max, mode="lqr", reason="ok",
                         solve=solve)


def _frame(sysid: int, compid: int, roll: float) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(mav.attitude_encode(1000, roll, 0.0, 0.0, roll, 0.0, 0.0).pack(mav))


def _heartbeat(sysid: int, compid: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav))


@pytest.fixture
def core_and_controller():
    af = load_airframe("f450")
    ctl = Recording(af)
    core = ControlCore(af, RATE_HZ, ctl, ReferenceSchedule.from_spec(""), vehicle_sysid=1)
    return core, ctl


@pytest.mark.parametrize(
    ("sysid", "compid", "who"),
    [(2, 1, "another vehicle"), (255, 190, "a ground station"), (1, 191, "our own id"), (1, 0, "compid 0"),
     (66, 1, "a spoofer's autopilot id")],
)
def test_attitude_from_anyone_but_the_vehicle_is_ignored_and_counted(core_and_controller, sysid, compid, who):
    core, ctl = core_and_controller
    dec = FrameDecoder(datagrams=True)
    frames = dec.feed(_frame(1, 1, 0.1))
    core.tick(0, frames)
    assert ctl.states[-1].roll_rad == pytest.approx(0.1)
    foreign_before = core.counters["foreign_frames"]
    for k in range(1, 50):
        core.tick(k * PERIOD_NS, dec.feed(_frame(sysid, compid, 1.0)))  # 1 rad roll from the wrong sender
    assert all(s.roll_rad == pytest.approx(0.1) for s in ctl.states), who
    counter = "foreign_frames" if compid == 1 else "other_component_frames"
    before = foreign_before if compid == 1 else 0
    assert core.counters[counter] - before == 49, who
    # and the vehicle's own telemetry keeps being used: the foreign flood did not mask it
    core.tick(50 * PERIOD_NS, dec.feed(_frame(1, 1, 0.2)))
    assert ctl.states[-1].roll_rad == pytest.approx(0.2)


def test_only_foreign_telemetry_means_stale_and_failsafe(core_and_controller):
    core, _ = core_and_controller
    dec = FrameDecoder(datagrams=True)
    core.tick(0, dec.feed(_frame(1, 1, 0.0)))
    out = None
    for k in range(1, 60):  # 236 ms of ATTITUDE from sysid 2 only
        out = core.tick(k * PERIOD_NS, dec.feed(_frame(2, 1, 0.0)))
    assert out.mode == "failsafe" and out.reason.startswith("telemetry_stale"), out.reason


def test_with_a_configured_sysid_a_foreign_heartbeat_cannot_take_over():
    af = load_airframe("f450")
    ctl = Recording(af)
    core = ControlCore(af, RATE_HZ, ctl, ReferenceSchedule.from_spec(""), vehicle_sysid=1)
    dec = FrameDecoder(datagrams=True)
    core.tick(0, dec.feed(_heartbeat(9, 1)) + dec.feed(_frame(9, 1, 1.0)) + dec.feed(_frame(1, 1, 0.1)))
    assert core.vehicle_sysid == 1
    assert ctl.states[-1].roll_rad == pytest.approx(0.1)


def test_learning_the_sysid_takes_the_first_autopilot_heartbeat_so_configure_it_when_others_are_on_the_link():
    """Documents the rule (docs/safety.md): with sysid 0 (learn), the first HEARTBEAT from a compid-1 sender
    decides. A spoofer that speaks first wins identity -- set --sysid (and signing) on a shared link."""
    af = load_airframe("f450")
    core = ControlCore(af, RATE_HZ, Recording(af), ReferenceSchedule.from_spec(""), vehicle_sysid=0)
    dec = FrameDecoder(datagrams=True)
    core.tick(0, dec.feed(_heartbeat(9, 1)) + dec.feed(_heartbeat(1, 1)))
    assert core.vehicle_sysid == 9
