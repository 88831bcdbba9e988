"""The compiled MPC tick (control/mpc_kernel.py) against the numpy path it replaces: the same decision (shortcut
or OSQP, status, iterations) every tick and commands within 1e-12 relative on shortcut ticks (1e-9 on OSQP
ticks, whose ADMM iterations amplify the vectors' last-bit differences) over random and closed-loop sequences, in both
layouts; results that outlive the next tick; the fallbacks (numpy by choice, no compiler, a kernel that differs,
a library without the symbol) and replay's rule."""

from __future__ import annotations

import ctypes
import math
from dataclasses import replace

import numpy as np
import pytest

import vtol_companion.native as native
from sitl_plant.dynamics import Plant, PlantConfig
from vtol_companion.airframe import load_airframe
from vtol_companion.control import factory, mpc_kernel
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_controllers, build_rotor_estimator
from vtol_companion.control.mpc import MpcController
from vtol_companion.control.types import Reference, VehicleState
from vtol_companion.errors import ConfigError, ControllerError

pytestmark = pytest.mark.timeout(300)

RATE_HZ = 500.0
BOUND = 1e-12  # a shortcut tick's command, relative to max(1, max |u|) of the numpy one
# An OSQP tick's: its vectors differ from numpy's in the last bits (row-order sums, not BLAS's) and ADMM's 50-200
# iterations amplify that (the same iterations and status every tick; measured up to 9e-11 on the random sequence)
OSQP_BOUND = 1e-9


def _library():
    try:
        lib, _ = factory.mpc_library(ControllerConfig(mpc_kernel="c"))
    except ConfigError as exc:
        pytest.skip(f"no compiled MPC tick here: {exc}")
    return lib


def _pair(cfg: ControllerConfig):
    """A numpy MpcController and a compiled one on the same model and config."""
    sup = build_controllers(load_airframe("f450"), RATE_HZ, replace(cfg, mpc_kernel="numpy"))
    ref = sup.mpc
    c = MpcController(ref.model, replace(cfg, mpc_kernel="c"), ref.design, library=_library())
    assert ref.kernel == "numpy" and c.kernel == "c"
    for mpc in (ref, c):
        mpc.set_time_limit(None)  # (a loaded machine's clock must not end one solve and not the other)
    return ref, c


def _same(a, b) -> float:
    """Asserts the two results make the same decision; returns the commands' relative gap."""
    assert (a.status, a.ok, a.iterations == 0) == (b.status, b.ok, b.iterations == 0), (a, b)
    ua, ub = np.asarray(a.u_radps2), np.asarray(b.u_radps2)
    assert np.array_equal(np.isnan(ua), np.isnan(ub)), (ua, ub)
    if np.isnan(ua).all():
        return 0.0
    scale = max(1.0, float(np.nanmax(np.abs(ua))))
    return float(np.nanmax(np.abs(ub - ua))) / scale


def _check_guard(mpc, res) -> bool:
    """The compiled shortcut's guard numbers for ``res`` against Supervisor._guard's Python floats (bit for bit);
    returns whether it clamped."""
    _, u_c, c, clamped = mpc.guarded
    u = res.u_radps2.tolist()
    hi, w_max = mpc.model.omega_max_radps**2, mpc.model.omega_max_radps
    ref_c = [hi if v > hi else v for v in (v if v > 0.0 else 0.0 if v <= 0.0 else v for v in u)]
    assert np.array_equal(u_c, ref_c, equal_nan=True), (u_c, ref_c)
    assert np.array_equal(c, [math.sqrt(v) / w_max for v in ref_c], equal_nan=True)
    assert clamped == any(a != b for a, b in zip(ref_c, u, strict=True))
    return clamped


@pytest.mark.filterwarnings("ignore:overflow encountered")  # (the numpy path's dot of the 1e160 state)
@pytest.mark.parametrize("formulation", ["blocked", "sparse"])
def test_the_compiled_tick_is_the_numpy_one_over_a_random_sequence(formulation):
    """3000 ticks: states and references near hover (the shortcut) and far from it (OSQP, the bounds shifted and
    the warm start from the last shortcut), offsets absent, zero, small, large and NaN, non-finite and huge
    states (OSQP's infinity clip); through solve and solve_reference, the two layouts' box rows."""
    ref, c = _pair(ControllerConfig(formulation=formulation))
    rng = np.random.default_rng(7)
    n, m = ref.model.n, ref.model.m
    worst, worst_osqp, shortcut, osqp, clamped = 0.0, 0.0, 0, 0, 0
    y_trim = ref.model.y_trim.tolist()
    for t in range(3000):
        size = (0.003, 0.3, 2.0, 0.02)[(t // 50) % 4]
        x_s = size * rng.standard_normal(n)
        refs = (ref.model.y_trim + size * rng.standard_normal(4)).tolist()
        kind = t % 5
        gain = 0.3 if kind < 4 else 3.0
        off = None if kind == 0 else np.zeros(m) if kind == 1 else size * gain * rng.standard_normal(m)
        if t % 997 == 500:
            x_s[t % n] = math.nan
        if t % 991 == 300:
            x_s[0] = 1e160  # finite but its square overflows: decided element by element, bounds clipped
        if t % 613 == 100 and off is not None:
            off[1] = math.nan
        r_dev = np.array([v - y for v, y in zip(refs, y_trim, strict=True)])
        a = ref.solve(x_s.copy(), r_dev.copy(), None if off is None else off.copy())
        if t % 2:
            b = c.solve(x_s.copy(), r_dev.copy(), None if off is None else off.copy())
        else:
            b = c.solve_reference(x_s.copy(), *refs, None if off is None else off.copy())
        assert a.iterations == b.iterations, t
        if c.guarded is not None and c.guarded[0] is b:  # a shortcut's guard in C: Supervisor._guard's floats exactly
            clamped += _check_guard(c, b)
        if a.iterations == 0:
            worst = max(worst, _same(a, b))
        else:
            worst_osqp = max(worst_osqp, _same(a, b))
        if a.status == "solved":
            shortcut += a.iterations == 0
            osqp += a.iterations > 0
    assert shortcut > 300 and osqp > 300 and clamped > 20, (shortcut, osqp, clamped)
    assert worst < BOUND and worst_osqp < OSQP_BOUND, (worst, worst_osqp)


def test_a_result_outlives_the_next_tick():
    """The compiled tick writes its command into one buffer; each result must hold its own copy (the loop's
    TickOutputs, replay and the tests keep them)."""
    _, c = _pair(ControllerConfig())
    x = np.zeros(c.model.n)
    first = c.solve_reference(x, 0.0, 0.0, 0.0, 1.0)
    kept = first.u_radps2.copy()
    second = c.solve_reference(x + 0.002, 0.01, 0.0, 0.0, 1.0, np.full(c.model.m, 0.002))
    assert second.iterations == 0 and first.iterations == 0
    assert np.array_equal(first.u_radps2, kept) and not np.array_equal(second.u_radps2, kept)
    assert not np.shares_memory(first.u_radps2, second.u_radps2)


def test_the_compiled_tick_follows_the_numpy_one_in_closed_loop():
    """The nonlinear plant in closed loop under the numpy supervisor (rate steps, gyro noise, a round trip of
    2 ticks, the compiled estimate when there is one); a supervisor with the compiled MPC tick sees the same
    samples and must take the same mode, decision and iterations every tick, with the same command (1e-12 on a
    shortcut tick, 1e-9 on an OSQP one)."""
    _library()
    af = load_airframe("f450")
    cfg = ControllerConfig(delay_ticks=2.0)
    ref = build_controllers(af, 250.0, replace(cfg, mpc_kernel="numpy"))
    c = build_controllers(af, 250.0, replace(cfg, mpc_kernel="c"), model=ref.model)
    assert ref.mpc_kernel == "numpy" and c.mpc_kernel == "c" and c._mpc_fast
    for sup in (ref, c):
        sup.mpc.set_time_limit(None)
    rot = build_rotor_estimator(af, 250.0)
    plant = Plant(af, PlantConfig(seed=4, gyro_noise_std_radps=0.02, attitude_noise_std_rad=0.002))
    plant.reset_hover(50.0)
    worst, worst_osqp, shortcut, osqp = 0.0, 0.0, 0, 0
    for k in range(2500):
        m = plant.measure()
        st = VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps, rot.omega_radps,
                          age_s=0.004)
        phase = (k // 80) % 4
        r = Reference(roll_rate_radps=(1.5, 0.0, -1.5, 0.0)[phase], pitch_rate_radps=(0.0, 0.4, 0.0, -0.4)[phase])
        a, b = ref.update(st, r), c.update(st, r)
        assert (a.mode, a.reason, a.clamped) == (b.mode, b.reason, b.clamped), k
        scale = max(1.0, float(np.max(a.motor_cmd_norm)))
        assert float(np.max(np.abs(b.motor_cmd_norm - a.motor_cmd_norm))) <= OSQP_BOUND * scale, k
        assert a.solve.iterations == b.solve.iterations, k
        gap = max(_same(a.solve, b.solve),
                  float(np.max(np.abs(b.u_radps2 - a.u_radps2))) / max(1.0, float(np.max(np.abs(a.u_radps2)))))
        if a.solve.iterations == 0:
            worst, shortcut = max(worst, gap), shortcut + 1
        else:
            worst_osqp, osqp = max(worst_osqp, gap), osqp + 1
        rot.update(a.u_radps2)
        plant.step(a.motor_cmd_norm, 4_000_000)
    assert shortcut > 200 and osqp > 50, (shortcut, osqp)
    assert worst < BOUND and worst_osqp < OSQP_BOUND, (worst, worst_osqp)


def test_numpy_by_choice_and_without_a_compiler(monkeypatch, tmp_path):
    """``mpc_kernel = "numpy"`` never loads the library; with no compiler on PATH and nothing cached "auto" runs
    numpy's tick and says why once, "c" is a ConfigError; an unknown value is refused."""
    af = load_airframe("f450")
    sup = build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="numpy"))
    assert sup.mpc_kernel == "numpy" and sup.mpc._kernel is None and not sup._mpc_fast
    assert build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="c"), primary="lqr").mpc_kernel == "off"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setattr(factory, "_MPC_LIBRARY", [])
    monkeypatch.setattr(factory, "_LIBRARY", [])
    said: list[str] = []
    model = sup.model  # (the rate model is not under test: not derived again in the empty cache)
    auto = build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="auto", estimator_kernel="numpy"),
                             model=model, log=said.append)
    assert auto.mpc_kernel == "numpy" and auto.mpc._kernel is None
    assert len(said) == 1 and said[0].startswith("MPC kernel: numpy") and "no C compiler" in said[0]
    with pytest.raises(ConfigError, match='mpc_kernel = "c": no C compiler'):
        build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="c"), model=model)
    with pytest.raises(ConfigError, match=r"controller\.mpc_kernel"):
        ControllerConfig(mpc_kernel="fortran")
    assert native.COMPILERS  # (the names the search tried)


def test_a_kernel_that_differs_is_refused(monkeypatch):
    """The start-up check: a compiled tick whose commands are 1e-8 off is refused ("auto": numpy's, said; "c":
    an error)."""
    _library()
    real = mpc_kernel.MpcKernel.tick

    def skewed(self, x_s, offset):
        code = real(self, x_s, offset)
        self.u[0] *= 1.0 + 1e-8
        return code

    monkeypatch.setattr(mpc_kernel.MpcKernel, "tick", skewed)
    monkeypatch.setattr(mpc_kernel, "CHECKED", {})
    af = load_airframe("f450")
    said: list[str] = []
    sup = build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="auto"), log=said.append)
    assert sup.mpc_kernel == "numpy" and not sup._mpc_fast
    assert any("differs from the numpy MPC" in s for s in said), said
    with pytest.raises(ControllerError, match='mpc_kernel = "c": the compiled MPC tick differs'):
        build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="c"))


# a wrong line each in the C source (a reviewer's mutants the first check accepted at 250 Hz or at both rates)
_MUTANTS = {
    "the reference's subtraction": ("xro[n + i] = in[i] - yt[i];", "xro[n + i] = in[i] + yt[i];"),
    "the guard's upper clamp": (
        "v = v > K[D_U_MAX] ? K[D_U_MAX] : v;", "v = v > 2.0 * K[D_U_MAX] ? 2.0 * K[D_U_MAX] : v;"),
    "the guard's clamp flag": ("if (v != u[i]) clamped = 1;", ";"),
    "the largest slack": ("out[OUT_slack_max] = smax;", "out[OUT_slack_max] = 0.0;"),
    "a NaN offset": ("if (off[i] != 0.0) has_off = 1;", "if (off[i] != 0.0 && off[i] == off[i]) has_off = 1;"),
    "the shortcut's trim": ("for (long i = 0; i < m; i++) u[i] = ut[i] + u_s[i] * us[i];",
                            "for (long i = 0; i < m; i++) u[i] = 1.01 * ut[i] + u_s[i] * us[i];"),
}


@pytest.mark.parametrize("rate_hz", [250.0, 500.0])
def test_the_start_up_check_refuses_a_wrong_line_in_the_kernel(rate_hz, monkeypatch, tmp_path):
    """Each mutant built into a temporary cache through the same build path is refused by the start-up check (the
    unmutated source is accepted: the check reaches the supervisor's entry, the guard, a clamp, the shortcut and
    OSQP, or it refuses for lack of coverage)."""
    _library()
    af = load_airframe("f450")
    base = build_controllers(af, rate_hz, ControllerConfig(mpc_kernel="numpy")).mpc  # (its model from the usual cache)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    src = mpc_kernel.c_source()
    good = native.load_library(mpc_kernel.LIBRARY_KIND, "mpc", (src,), lambda: src)
    monkeypatch.setattr(mpc_kernel, "CHECKED", {})
    assert MpcController(base.model, ControllerConfig(mpc_kernel="auto"), base.design, library=good).kernel == "c"
    for name, (line, wrong) in _MUTANTS.items():
        assert src.count(line) == 1, name
        bad = src.replace(line, wrong)
        lib = native.load_library(mpc_kernel.LIBRARY_KIND, "mpc", (bad,), lambda bad=bad: bad)
        monkeypatch.setattr(mpc_kernel, "CHECKED", {})
        mpc = MpcController(base.model, ControllerConfig(mpc_kernel="auto"), base.design, library=lib)
        assert mpc.kernel == "numpy" and "differs" in mpc.kernel_note, (name, mpc.kernel_note)


def test_a_library_without_the_kernel_is_refused(monkeypatch):
    """A cached library that loads but has no mpc_tick: "auto" is numpy's and says why, "c" an error."""
    monkeypatch.setattr(factory, "_MPC_LIBRARY", [ctypes.CDLL(None)])
    af = load_airframe("f450")
    said: list[str] = []
    sup = build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="auto"), log=said.append)
    assert sup.mpc_kernel == "numpy"
    assert any("cannot be bound here" in s and "mpc_tick" in s for s in said), said
    with pytest.raises(ControllerError, match="cannot be bound here"):
        build_controllers(af, RATE_HZ, ControllerConfig(mpc_kernel="c"))


def test_a_replay_runs_the_mpc_tick_the_flight_ran():
    """Replay resolves ``mpc_kernel = "auto"`` to what the log's metadata says flew (a log without the key:
    numpy's); an explicit kernel is kept; the estimator's rule is independent of it."""
    from vtol_companion.logtools.replay import _recorded_estimate
    from vtol_companion.recorder import METADATA_NAME

    class Log:
        def __init__(self, meta):
            self.metadata = {METADATA_NAME: meta}

    auto = ControllerConfig(mpc_kernel="auto")
    assert _recorded_estimate(Log({"mpc_kernel": "c"}), auto).mpc_kernel == "auto"
    assert _recorded_estimate(Log({"mpc_kernel": "numpy"}), auto).mpc_kernel == "numpy"
    assert _recorded_estimate(Log({"estimator_kernel": "c"}), auto).mpc_kernel == "numpy"
    both = _recorded_estimate(Log({"estimator_kernel": "c", "mpc_kernel": "c"}), auto)
    assert (both.estimator_kernel, both.mpc_kernel) == ("auto", "auto")
    forced = ControllerConfig(mpc_kernel="c", estimator_kernel="numpy")
    assert _recorded_estimate(Log({}), forced) is forced


def test_a_fault_campaign_flies_the_compiled_tick_as_the_flight_does():
    """build_controllers(injector=...) wraps the MPC in FaultyMpc; the supervisor still flies the compiled tick's
    path (solve_reference, the kernel's guard) as an unwrapped flight does, so the evaluation's fault campaigns
    test the path that flies (they flew the numpy-guard path). A faulted tick falls back to the LQR as before."""
    _library()
    from vtol_companion.control.faults import FaultInjector

    af = load_airframe("f450")
    cfg = ControllerConfig(mpc_kernel="c", recovery_solves=1)
    plain = build_controllers(af, 250.0, cfg)
    faulty = build_controllers(af, 250.0, cfg, model=plain.model, injector=FaultInjector(schedule={2: "nonfinite"}))
    assert plain._mpc_fast and faulty._mpc_fast and type(faulty.mpc).__name__ == "FaultyMpc"
    entries = []
    solve_reference = faulty.mpc.mpc.solve_reference
    faulty.mpc.mpc.solve_reference = lambda *a, **k: entries.append(1) or solve_reference(*a, **k)
    for sup in (plain, faulty):
        sup.mpc.set_time_limit(None)
    state = VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.sqrt(plain.model.u_trim))
    modes = []
    for _ in range(5):
        a, b = plain.update(state, Reference()), faulty.update(state, Reference())
        modes.append(b.mode)
        if b.mode == "mpc":
            assert np.array_equal(a.u_radps2, b.u_radps2)
    assert modes == ["mpc", "mpc", "lqr", "mpc", "mpc"] and len(entries) == 5


def test_bound_inputs_of_the_wrong_length_are_refused():
    """The compiled tick reads a bound state and offset in place, n and m doubles: a shorter array would be read
    past its end, so binding one raises (and the right shapes bind)."""
    _, c = _pair(ControllerConfig())
    n, m = c.model.n, c.model.m
    with pytest.raises(ValueError, match="bound state"):
        c.bind_inputs(np.zeros(n - 1), np.zeros(m))
    with pytest.raises(ValueError, match="bound state"):
        c.bind_inputs(np.zeros(n), np.zeros(m + 1))
    with pytest.raises(ValueError, match="bound state"):  # (an int64 array would be read as doubles)
        c.bind_inputs(np.zeros(n, dtype=np.int64), np.zeros(m))
    x, o = np.zeros(n), np.zeros(m)
    c.bind_inputs(x, o)
    assert c.solve_reference(x, 0.0, 0.0, 0.0, 1.0, input_offset_s=o).ok


def test_the_start_up_check_prints_no_warning(monkeypatch):
    """The check's 1e160 state overflows on the numpy path on purpose; that must not print a RuntimeWarning on
    the stderr of every run, demo and evaluation (it did)."""
    _library()
    import warnings

    monkeypatch.setattr(mpc_kernel, "CHECKED", {})  # (the check runs once per process: make it run here)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sup = build_controllers(load_airframe("f450"), 250.0, ControllerConfig(mpc_kernel="c"))
    assert sup.mpc_kernel == "c" and mpc_kernel.CHECKED
