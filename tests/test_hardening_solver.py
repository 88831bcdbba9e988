"""Solver faults: whatever goes wrong in the MPC, the LQR command goes out in the same tick, every time.

Faults come through the supervisor's fault-injection hook (a seeded FaultInjector: exception, time_limit,
nonfinite, infeasible), through OSQP itself (a real time limit far below one iteration), and through a
solve path that raises arbitrary exception types or lies (``ok=True`` with non-finite or absurd output).
The loop is closed on the in-process SITL plant so the states are those of a real flight.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections import Counter

import numpy as np
import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_controllers, build_rate_model, build_rotor_estimator
from vtol_companion.control.faults import FAULTS, FaultInjector
from vtol_companion.control.types import Reference, SolveResult, VehicleState

RATE_HZ = 250.0
PERIOD_NS = int(1e9 / RATE_HZ)
N_FAULTS = int(os.environ.get("VTOL_SOLVER_FAULTS", "1000"))  # 10000 for the full run (~15-40 s)


@pytest.fixture(scope="module")
def airframe():
    return load_airframe("f450")


@pytest.fixture(scope="module")
def rate_model(airframe):
    return build_rate_model(airframe, RATE_HZ, ControllerConfig())


class ClosedLoop:
    """Supervisor + rotor estimator + in-process plant, one control period per tick."""

    def __init__(self, airframe, supervisor):
        from sitl_plant.dynamics import Plant, PlantConfig

        self.sup = supervisor
        self.est = build_rotor_estimator(airframe, RATE_HZ)
        self.plant = Plant(airframe, PlantConfig(seed=1))
        self.plant.reset_hover(altitude_m=50.0)

    def tick(self, ref: Reference):
        m = self.plant.measure()
        state = VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps,
                             np.array(self.est.omega_radps, dtype=float))
        cmd = self.sup.update(state, ref)
        self.est.update(cmd.u_radps2)
        self.plant.step(cmd.motor_cmd_norm, PERIOD_NS)
        return state, cmd


def _reference(k: int) -> Reference:
    # 0.5 rad/s rate steps around the axes, so faults land on transients as well as on holds
    phase = (k // 125) % 6
    val = 0.5 if phase % 2 == 0 else 0.0
    axis = ("roll_rate_radps", "pitch_rate_radps", "yaw_rate_radps")[(k // 250) % 3]
    return Reference(**{axis: val})


def _assert_lqr_this_tick(cmd, sup, fault: str) -> None:
    assert cmd.mode == "lqr", (fault, cmd.mode, cmd.reason)
    assert cmd.reason.startswith("mpc:"), cmd.reason
    assert cmd.extra.get("fault") == fault
    assert not cmd.extra["mpc"].ok  # the MPC's answer was there and was refused
    assert cmd.solve is not cmd.extra["mpc"]  # what went out is the LQR's solve of this tick
    u = np.asarray(cmd.u_radps2)
    assert u.shape == (4,) and np.all(np.isfinite(u))
    assert np.all(u >= 0.0) and np.all(u <= sup.u_max_radps2)
    np.testing.assert_allclose(u, np.clip(cmd.solve.u_radps2, 0.0, sup.u_max_radps2))


def test_injected_faults_each_fall_back_to_lqr_in_the_same_tick(airframe, rate_model):
    """Alternating fault / good ticks with recovery after one good solve: every fault is an MPC->LQR switch."""
    config = dataclasses.replace(ControllerConfig(), recovery_solves=1)
    rng = np.random.default_rng(2024)
    schedule = {2 * i: FAULTS[int(rng.integers(len(FAULTS)))] for i in range(N_FAULTS)}
    injector = FaultInjector(seed=7, schedule=schedule)
    sup = build_controllers(airframe, RATE_HZ, config, injector=injector, model=rate_model)
    loop = ClosedLoop(airframe, sup)
    in_tick_switches = 0
    max_rate = 0.0
    prev_mode = sup.mode
    for k in range(2 * N_FAULTS):
        state, cmd = loop.tick(_reference(k))
        max_rate = max(max_rate, abs(state.p_radps), abs(state.q_radps), abs(state.r_radps))
        fault = schedule.get(k)
        if fault is not None:
            _assert_lqr_this_tick(cmd, sup, fault)
            if prev_mode == "mpc":  # the MPC was in charge: the switch happened in this very tick
                assert cmd.extra.get("switch") == "mpc->lqr", (k, cmd.extra)
                in_tick_switches += 1
        elif cmd.extra["mpc"].ok:
            assert cmd.mode == "mpc" and cmd.reason == "recovered", cmd.reason
        prev_mode = cmd.mode
    assert sum(injector.injected.values()) == N_FAULTS
    # Counted: every injected fault shows up as a refused MPC solve with its reason. An injected time_limit
    # or nonfinite can be reported as a genuine solver status instead (the solver failed first), so those
    # two are checked together.
    c = sup.counters
    assert c["mpc:exception"] >= injector.injected.get("exception", 0)
    assert c["mpc:infeasible"] >= injector.injected.get("infeasible", 0)
    refused = sum(v for key, v in c.items() if key.startswith("mpc:"))
    assert refused >= N_FAULTS
    assert c["switch:mpc->lqr"] >= in_tick_switches > 0
    assert max_rate < 1.0, "the vehicle stayed under control through the fallbacks"
    print(f"\n{N_FAULTS} faults {injector.injected}; supervisor counters {dict(c)}; "
          f"in-tick MPC->LQR switches {in_tick_switches}; max |rate| {max_rate:.3f} rad/s")


def test_half_the_ticks_faulty_at_random_keeps_the_vehicle_flying_on_lqr(airframe, rate_model):
    injector = FaultInjector(seed=3, probabilities=dict.fromkeys(FAULTS, 0.125))
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), injector=injector, model=rate_model)
    loop = ClosedLoop(airframe, sup)
    for k in range(1500):
        _, cmd = loop.tick(_reference(k))
        if "fault" in cmd.extra:
            _assert_lqr_this_tick(cmd, sup, cmd.extra["fault"])
    s = loop.plant.state
    assert max(abs(v) for v in s.omega_body_radps) < 1.0  # (altitude is the runtime's altitude hold, not here)
    assert max(abs(a) for a in s.euler_zyx_rad[:2]) < 0.7


def test_real_osqp_time_limit_falls_back_in_the_same_tick(airframe, rate_model):
    """Not simulated: OSQP is given a time limit far below one iteration and reports it itself. (A warm
    started solve that converges at its first termination check still counts as solved, so the property
    is: every refused solve gives the LQR command in that tick, and the limit did bite.)"""
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), model=rate_model)
    loop = ClosedLoop(airframe, sup)
    for k in range(50):
        loop.tick(_reference(k))
    sup.mpc._solver.update_settings(time_limit=1e-9)
    statuses = Counter()
    for k in range(50, 550):
        _, cmd = loop.tick(Reference(roll_rate_radps=0.5 * (-1) ** (k // 10)))  # keep the QP busy
        mpc_res = cmd.extra["mpc"]
        statuses[mpc_res.status] += 1
        if not mpc_res.ok:
            assert cmd.mode == "lqr", (k, cmd.reason)
            assert cmd.solve is not mpc_res
        assert np.all(np.isfinite(cmd.u_radps2))
    assert statuses["time_limit"] > 100, statuses
    sup.mpc._solver.update_settings(time_limit=sup.mpc.time_limit_s)
    for _ in range(150):
        _, cmd = loop.tick(Reference())
    assert cmd.mode == "mpc", cmd.reason  # and back once the solver behaves


@pytest.mark.parametrize("exc", [ZeroDivisionError, MemoryError, KeyError, np.linalg.LinAlgError, RuntimeError,
                                 ValueError, TypeError, IndexError, FloatingPointError, OverflowError])
def test_any_exception_type_from_the_solve_path_falls_back_in_the_same_tick(airframe, rate_model, exc):
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), model=rate_model)
    loop = ClosedLoop(airframe, sup)
    loop.tick(Reference())

    def broken(*a, **kw):
        raise exc("boom")

    _replace_the_mpc_solve(sup, broken)
    for _ in range(20):
        _, cmd = loop.tick(Reference(roll_rate_radps=0.5))
        assert cmd.mode == "lqr" and cmd.reason == "mpc:exception"
        assert np.all(np.isfinite(cmd.u_radps2))
    assert exc.__name__ in sup.last_exception


def _replace_the_mpc_solve(sup, fake) -> None:
    """Both of the MPC's entries (``solve``, and ``solve_reference``, the compiled tick's: mpc_kernel = "c") give
    ``fake``'s answer, whichever the supervisor calls."""
    sup.mpc.solve = fake
    sup.mpc.solve_reference = fake


@pytest.mark.parametrize(
    ("u", "expect"),
    [
        (np.array([np.nan, 1.0, 1.0, 1.0]), "lqr"),
        (np.array([np.inf, 1.0, 1.0, 1.0]), "lqr"),
        (np.array([1e12, -1e12, 1e12, 0.0]), "clamped"),
    ],
    ids=["nan_but_ok", "inf_but_ok", "absurd_but_ok"],
)
def test_a_lying_solver_cannot_get_an_invalid_command_out(airframe, rate_model, u, expect):
    """The MPC claims success but returns garbage: non-finite goes to LQR, absurd finite values are clamped."""
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), model=rate_model)
    loop = ClosedLoop(airframe, sup)
    loop.tick(Reference())
    _replace_the_mpc_solve(sup, lambda *a, **kw: SolveResult(u_radps2=u.copy(), ok=True, status="solved"))
    _, cmd = loop.tick(Reference())
    out = np.asarray(cmd.u_radps2)
    assert np.all(np.isfinite(out)) and np.all(out >= 0) and np.all(out <= sup.u_max_radps2)
    assert np.all(np.isfinite(cmd.motor_cmd_norm)) and np.all(cmd.motor_cmd_norm <= 1.0)
    if expect == "lqr":
        assert cmd.mode == "lqr"
    else:
        assert cmd.clamped


BAD = [math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("bad", BAD)
def test_nonfinite_state_or_rate_reference_gives_the_failsafe_command_never_nan(airframe, rate_model, bad):
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), model=rate_model)
    hover = np.full(4, airframe.hover_omega_radps)
    for state, ref in (
        (VehicleState(bad, 0, 0, 0, 0, 0, hover), Reference()),
        (VehicleState(0, 0, 0, 0, bad, 0, hover), Reference()),
        (VehicleState(0, 0, 0, 0, 0, 0, np.array([bad, 1.0, 1.0, 1.0])), Reference()),
        (VehicleState(0, 0, 0, 0, 0, 0, hover), Reference(roll_rate_radps=bad)),
        (VehicleState(0, 0, 0, 0, 0, 0, hover), Reference(thrust_frac=bad)),
    ):
        cmd = sup.update(state, ref)
        assert cmd.mode == "failsafe", (state, ref, cmd.reason)
        assert np.all(np.isfinite(cmd.motor_cmd_norm)) and np.all((cmd.motor_cmd_norm >= 0) & (cmd.motor_cmd_norm <= 1))


@pytest.mark.parametrize("field", ["roll_rad", "pitch_rad", "yaw_rad"])
@pytest.mark.parametrize("bad", BAD)
def test_nonfinite_attitude_target_gives_the_failsafe_command(airframe, rate_model, bad, field):
    """Regression (found here): a NaN attitude target used to be clamped to the maximum rate reference."""
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), model=rate_model)
    state = VehicleState(0, 0, 0, 0, 0, 0, np.full(4, airframe.hover_omega_radps))
    cmd = sup.update(state, Reference(**{field: bad}))
    assert np.all(np.isfinite(cmd.motor_cmd_norm))
    assert cmd.mode == "failsafe", cmd.reason


@pytest.mark.e2e
@pytest.mark.realtime
def test_faults_through_the_runtime_fall_back_in_the_same_tick_and_are_in_the_log(tmp_path, airframe):
    """The real loop (open_session: adapter, core, recorder) against vtol-sitl over UDP, with the fault
    injector in the supervisor: every faulted tick's command is the LQR's, and the log says so per tick."""
    from test_hardening_harness import sitl

    from vtol_companion.recorder import open_log
    from vtol_companion.runtime.config import load_config, with_overrides
    from vtol_companion.runtime.session import open_session

    log = tmp_path / "faults.mcap"
    injector = FaultInjector(seed=5, probabilities=dict.fromkeys(FAULTS, 0.1))  # ~40 % of the ticks
    sup = build_controllers(airframe, RATE_HZ, ControllerConfig(), injector=injector)
    with sitl(initial="hover", altitude=20, command_timeout=0.5) as plant:
        cfg = with_overrides(load_config(None), link__connect=f"udpout:127.0.0.1:{plant.port}",
                             run__duration_s=4.0, recorder__path=str(log), loop__rate_hz=RATE_HZ,
                             handback__enabled=False)
        session = open_session(cfg, controller=sup)
        try:
            result = session.run()
        finally:
            final = session.close()
    faulted = wrong = 0
    reasons = Counter()
    for _topic, _log_ns, _pub_ns, p in open_log(final).messages(topics=["/ctrl/command"]):
        if "fault" in p:
            faulted += 1
            reasons[p["reason"]] += 1
            wrong += not (p["mode"] == "lqr" and p["reason"].startswith("mpc:"))
            assert all(0.0 <= c <= 1.0 for c in p["motor_cmd_norm"])
    injected = sum(injector.injected.values())
    print(f"\nthrough the runtime: {result.stats.ticks} ticks, {injected} faults injected {injector.injected}, "
          f"{faulted} faulted ticks in /ctrl/command, reasons {dict(reasons)}")
    assert injected > 300
    assert faulted == injected  # every fault is in the log, on its tick
    assert wrong == 0  # and each of those ticks flew the LQR
    assert plant.stats()["command_timeouts"] == 0
