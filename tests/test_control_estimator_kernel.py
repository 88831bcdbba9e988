"""The compiled estimator (control/estimator_kernel.py) against the numpy one it replaces: states, outputs and
the delay estimate within 1e-12 relative over long random and closed-loop sequences, the delay bank's discrete
decisions identical, and the fallbacks (numpy by choice, no compiler, a kernel that differs)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace

import numpy as np
import pytest

import vtol_companion.native as native
from sitl_plant.dynamics import Plant, PlantConfig
from vtol_companion.airframe import load_airframe
from vtol_companion.control import factory
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_controllers, build_rotor_estimator
from vtol_companion.control.types import Reference, VehicleState
from vtol_companion.errors import ConfigError, ControllerError

pytestmark = pytest.mark.timeout(300)

RATE_HZ = 500.0
PERIOD_NS = 2_000_000
BOUND = 1e-12  # relative: |c - numpy| <= BOUND * max(1, max |numpy|) per quantity and tick


def _pair(cfg: ControllerConfig | None = None, rate_hz: float = RATE_HZ):
    """A numpy supervisor and a compiled one, same config otherwise (skips where no compiler builds it)."""
    cfg = cfg or ControllerConfig()
    af = load_airframe("f450")
    ref = build_controllers(af, rate_hz, replace(cfg, estimator_kernel="numpy"))
    try:
        c = build_controllers(af, rate_hz, replace(cfg, estimator_kernel="c"), model=ref.model)
    except ConfigError as exc:
        pytest.skip(f"no compiled estimator here: {exc}")
    assert ref.estimator_kernel == "numpy" and c.estimator_kernel == "c"
    return ref, c


def _compiled_or_skip() -> None:
    """Skips where no compiler builds the compiled estimator (the guard of the tests that build their own)."""
    try:
        factory.estimator_library(ControllerConfig(estimator_kernel="c"))
    except ConfigError as exc:
        pytest.skip(f"no compiled estimator here: {exc}")


class _Compare:
    """Runs the same ticks through both supervisors' estimate and settle, and records how far apart they are."""

    def __init__(self, ref, c):
        self.ref, self.c = ref, c
        self.worst = 0.0  # the largest relative difference seen
        self.changed = ([], [])  # (numpy, c) per tick: did the bank's latency change (a decision taken)
        self.decisions = 0  # ticks where the numpy bank's latency changed
        self._last = (math.nan, math.nan)

    def _quantities(self, sup, out):
        est, d = sup._estimator, sup.delay
        q = {
            "x_s": out[0], "offset": out[1], "delay_ticks": [sup.delay_ticks], "z": est.z, "history": est.history,
            "innovation": est.innovation, "fast": [est.fast], "energy": [est.energy, est.baseline],
        }
        if d is not None:
            q.update(Z=d.Z, score=d.score, delay=[d.latency_ticks, d.age_ticks, d.prior, d.bias, d.in_use or 0.0])
        return q

    def tick(self, state: VehicleState, u: np.ndarray | None, ref_out: tuple | None = None) -> None:
        """Both estimates of ``state`` (``ref_out``: the numpy one's, already computed by its own ``update``, which
        also settles its command), compared; then ``u`` settled into the filters' input histories."""
        outs = [self.ref._estimate(state) if ref_out is None else ref_out, self.c._estimate(state)]
        qa, qb = (self._quantities(sup, out) for sup, out in zip((self.ref, self.c), outs, strict=True))
        for key, a in qa.items():
            a, b = np.asarray(a, dtype=float), np.asarray(qb[key], dtype=float)
            fin = np.isfinite(a)
            scale = max(1.0, float(np.max(np.abs(a[fin])))) if fin.any() else 1.0
            with np.errstate(invalid="ignore"):  # (the same infinity on both sides agrees)
                diff = np.where(a == b, 0.0, np.abs(a - b))
            gap = float(np.max(diff)) / scale if a.size else 0.0
            assert gap <= BOUND, (key, gap, a, b)
            self.worst = max(self.worst, gap)
        # the discrete state: the same exactly
        for attr in ("started", "_samples"):
            assert getattr(self.ref._estimator, attr) == getattr(self.c._estimator, attr), attr
        d, e = self.ref.delay, self.c.delay
        if d is not None:
            for attr in ("_cur", "fresh_samples", "_ages", "_prior_seen", "_slewing"):
                assert getattr(d, attr) == getattr(e, attr), attr
            for bank, changed, last in ((d, self.changed[0], self._last[0]), (e, self.changed[1], self._last[1])):
                changed.append(bank.latency_ticks != last)  # (the first tick counts as a change)
            self._last = (d.latency_ticks, e.latency_ticks)
            self.decisions += self.changed[0][-1]
        # the round trip's quantisation picks the matrices of both filters' products: the same in every tick
        em = self.ref._estimator.em
        assert em.quantise(self.ref.delay_ticks) == em.quantise(self.c.delay_ticks)
        if u is not None:
            for sup in (self.ref, self.c) if ref_out is None else (self.c,):
                sup._unsettled_u = u
                sup.settle()


def _random_states(rng, ticks, dt):
    for t in range(ticks):
        jump = (0.15, 0.0, -0.2, 0.05)[(t // 150) % 4]  # steps the filter's model does not expect: the fast gain
        v = (0.04 * rng.standard_normal(5) + jump).tolist()
        age = None if t % 17 == 4 else float(rng.uniform(0.0, 4.0)) * dt
        latency = None if t % 11 == 3 or t < 40 else (1.5 + 1.2 * math.sin(t / 200)) * dt
        yield VehicleState(v[0], v[1], 0.0, v[2], v[3], v[4], (), age_s=age, command_latency_s=latency,
                           fresh=t % 9 != 5)


@pytest.mark.parametrize("delay_ticks", ["auto", 3.4])
def test_the_compiled_estimate_is_the_numpy_one_over_a_long_random_sequence(delay_ticks):
    """4000 ticks of noisy samples with steps (the adaptive gain blends), ages and TIMESYNC latencies given or
    not, predict-only ticks and commands that saturate both ways; stalled loops (skip_ticks) and a restarted
    estimate (restart_estimate, the numpy method on the kernel's state) on the way."""
    ref, c = _pair(ControllerConfig(delay_ticks=delay_ticks))
    cmp = _Compare(ref, c)
    rng = np.random.default_rng(21)
    hi, hover = ref.u_max_radps2, ref.hover_u_radps2
    fast_ticks = restarts = 0
    for t, st in enumerate(_random_states(rng, 4000, ref.model.dt_s)):
        u = np.clip(hover * (1.0 + 0.3 * rng.standard_normal(ref.model.m)), -0.05 * hi, 1.05 * hi)
        cmp.tick(st, u)
        fast_ticks += ref._estimator.fast > 0.0
        if t in (1200, 3300):  # a finite but absurd rate: the scores overflow (the bank restarts, the filter too)
            bank = [] if ref.delay is None else [ref.delay, c.delay]
            assert all(d.fresh_samples > 25 for d in bank)
            with np.errstate(over="ignore", invalid="ignore"):
                cmp.tick(replace(st, p_radps=1e306), None)
            assert all(d.fresh_samples == 0 for d in bank)
            assert not ref._estimator.started and not c._estimator.started
            restarts += 1
        if t % 500 == 250:  # a stalled loop: 1 to 57 ticks held (the bank and the filter predict only)
            for sup in (ref, c):
                sup.skip_ticks(1 + 8 * (t // 500))
        if t == 2500:
            for sup in (ref, c):
                sup.restart_estimate()
    assert fast_ticks > 50  # the sequence drove the fast gain
    assert restarts == 2
    if delay_ticks == "auto":
        assert cmp.changed[0] == cmp.changed[1]  # every decision taken in the same tick (values: within BOUND)
        assert cmp.decisions >= 3, cmp.decisions
    assert cmp.worst < BOUND


def test_the_compiled_estimate_follows_the_numpy_one_in_closed_loop():
    """The nonlinear plant in closed loop under the numpy supervisor (rate steps, gyro noise, a round trip that
    changes 1 -> 4 -> 2 ticks, the age measured and the command latency identified); the compiled one sees the
    same samples and commands and must give the same estimates and delay decisions at every tick (1e-12)."""
    ref, c = _pair(rate_hz=250.0)
    cmp = _Compare(ref, c)
    seen: list[tuple] = []
    estimate = ref._estimate
    ref._estimate = lambda state: seen.append(estimate(state)) or seen[-1]  # what its update estimated
    af = load_airframe("f450")
    rot = build_rotor_estimator(af, 250.0)
    plant = Plant(af, PlantConfig(seed=4, gyro_noise_std_radps=0.02, attitude_noise_std_rad=0.002))
    plant.reset_hover(50.0)
    meas, cmds = deque(maxlen=20), deque(maxlen=20)
    schedule = [(0, (0, 1)), (1000, (1, 3)), (2000, (2, 1))]
    for k in range(3000):
        d_meas, d_cmd = [d for start, d in schedule if k >= start][-1]
        meas.append(plant.measure())
        m = meas[-1 - d_meas] if len(meas) > d_meas else meas[0]
        st = VehicleState(m.roll_rad, m.pitch_rad, m.yaw_rad, m.p_radps, m.q_radps, m.r_radps, rot.omega_radps,
                          age_s=d_meas / 250.0)
        phase = (k // 60) % 4
        r = Reference(roll_rate_radps=(0.4, 0.0, -0.4, 0.0)[phase], pitch_rate_radps=(0.0, 0.3, 0.0, -0.3)[phase])
        cmd = ref.update(st, r)  # flies, on its own (numpy) estimate
        cmp.tick(st, cmd.u_radps2, ref_out=seen[-1])
        rot.update(cmd.u_radps2)
        cmds.append(cmd.motor_cmd_norm)
        plant.step(cmds[-1 - d_cmd] if len(cmds) > d_cmd else plant.hover_command(), 4_000_000)
    assert cmp.changed[0] == cmp.changed[1] and cmp.decisions >= 3, cmp.decisions
    assert cmp.worst < BOUND


def test_numpy_by_choice_and_without_a_compiler(monkeypatch, tmp_path):
    """``estimator_kernel = "numpy"`` never loads the library; with no compiler on PATH and nothing cached "auto"
    estimates with numpy and says so once, and "c" is a ConfigError naming the field."""
    af = load_airframe("f450")
    sup = build_controllers(af, RATE_HZ, ControllerConfig(estimator_kernel="numpy"))
    assert sup.estimator_kernel == "numpy" and sup._kernel is None and sup.estimator_kernel_note == ""
    off = build_controllers(af, RATE_HZ, ControllerConfig(estimator=False, delay_ticks=0, estimator_kernel="c"))
    assert off.estimator_kernel == "off"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # nothing built there (a cached library needs no compiler)
    monkeypatch.setattr(native, "COMPILERS", ("no-such-compiler-vtol",))
    monkeypatch.setattr(factory, "_LIBRARY", [])
    said: list[str] = []
    model = sup.model  # (the rate model is not under test: not derived again in the empty cache)
    auto = build_controllers(af, RATE_HZ, ControllerConfig(estimator_kernel="auto"), model=model, log=said.append)
    assert auto.estimator_kernel == "numpy" and auto._kernel is None
    assert len(said) == 1 and "no C compiler" in said[0] and auto.estimator_kernel_note == said[0]
    with pytest.raises(ConfigError, match='estimator_kernel = "c": no C compiler'):
        build_controllers(af, RATE_HZ, ControllerConfig(estimator_kernel="c"), model=model)
    with pytest.raises(ConfigError, match=r"controller\.estimator_kernel"):
        ControllerConfig(estimator_kernel="fortran")


def test_a_kernel_that_differs_is_refused(monkeypatch):
    """The start-up check is what stands between a miscompiled kernel (or a binding that drifted from the numpy
    classes) and a wrong estimate: a kernel one part in 1e8 off is refused; "auto" then estimates with numpy."""
    from vtol_companion.control import estimator_kernel, supervisor

    _compiled_or_skip()
    real = estimator_kernel.EstimatorKernel.tick

    def skewed(self, state, delay_ticks):
        d = real(self, state, delay_ticks)
        self.x_s[0] *= 1.0 + 1e-8
        return d

    monkeypatch.setattr(estimator_kernel.EstimatorKernel, "tick", skewed)
    monkeypatch.setattr(supervisor, "CHECKED", {})  # no verdict from an earlier supervisor in this process
    af = load_airframe("f450")
    said: list[str] = []
    sup = build_controllers(af, RATE_HZ, ControllerConfig(estimator_kernel="auto"), log=said.append)
    assert sup.estimator_kernel == "numpy" and sup._kernel is None
    assert said and "differs from the numpy estimate" in said[0]
    with pytest.raises(ControllerError, match="differs from the numpy estimate"):
        build_controllers(af, RATE_HZ, ControllerConfig(estimator_kernel="c"))


def test_a_replay_runs_the_estimate_the_flight_ran():
    """The compiled and the numpy estimate agree to ~1e-13, not bit for bit, and a replay must be identical: it
    resolves "auto" to what the log's metadata says flew (a log from before the compiled one existed: numpy's);
    a kernel named explicitly (a --config) is kept."""
    from vtol_companion.logtools.replay import _recorded_estimate
    from vtol_companion.recorder import METADATA_NAME

    class Log:
        def __init__(self, meta):
            self.metadata = {METADATA_NAME: meta}

    auto = ControllerConfig()
    assert auto.estimator_kernel == "auto"
    assert _recorded_estimate(Log({"estimator_kernel": "c"}), auto).estimator_kernel == "auto"
    assert _recorded_estimate(Log({"estimator_kernel": "numpy"}), auto).estimator_kernel == "numpy"
    assert _recorded_estimate(Log({}), auto).estimator_kernel == "numpy"
    forced = ControllerConfig(estimator_kernel="c", mpc_kernel="numpy")
    assert _recorded_estimate(Log({"estimator_kernel": "numpy"}), forced) is forced


def test_a_library_without_the_kernel_is_refused(monkeypatch):
    """A cached library that loads but is not this kernel (symbols missing: a foreign or truncated build) must not
    stop the controller: "auto" estimates with numpy and says why, "c" is an error."""
    import ctypes

    monkeypatch.setattr(factory, "_LIBRARY", [ctypes.CDLL(None)])  # this process's own symbols: no est_tick
    af = load_airframe("f450")
    said: list[str] = []
    sup = build_controllers(af, RATE_HZ, ControllerConfig(estimator_kernel="auto"), log=said.append)
    assert sup.estimator_kernel == "numpy" and sup._kernel is None
    assert said and "cannot be bound here" in said[0] and "est_tick" in said[0]
    with pytest.raises(ControllerError, match="cannot be bound here"):
        build_controllers(af, RATE_HZ, ControllerConfig(estimator_kernel="c"))


# (name, original C, mutant): each a bug the start-up check must refuse, at the live rates
MUTANTS = [
    ("fast gain sign", "z[i] = scr[i] + fast * tmp[i];", "z[i] = scr[i] - fast * tmp[i];"),
    ("fast view sign", "out[i] = view[i] + fast * tmp[i];", "out[i] = view[i] - fast * tmp[i];"),
    ("parabola fraction 0", "py_max((double)best + frac, 0.0)", "py_max((double)best + 0.0 * frac, 0.0)"),
    ("switch without bias", "    L[L_bias] = L[L_latency] - L[L_prior];\n", "\n"),
    ("rest rows", "(i < rows ? whole + i : last)", "(whole + i)"),
    ("restart keeps samples", "    L[L_fresh_samples] = 0.0;\n}", "    L[L_fresh_samples] = 1.0;\n}"),
    ("restart keeps scores", "    memset(b0, 0, (size_t)(k * wd) * sizeof(double));\n", "\n"),
    ("filter restart skipped", "if (!isfinite(energy)) {", "if (0) {"),
]


@pytest.mark.parametrize("rate_hz", [500.0, 250.0])
@pytest.mark.parametrize("name,original,mutant", MUTANTS, ids=[m[0] for m in MUTANTS])
def test_the_start_up_check_refuses_a_mutated_kernel(monkeypatch, tmp_path, rate_hz, name, original, mutant):
    """Guards the start-up check's coverage: each mutant is built into a temporary cache by the same build path
    and must be refused (with "c" an error naming the difference) -- a branch the check's sequence never takes
    (at 500 Hz the fast gain, the bank's switch and restart were once never reached) would let it fly."""
    from vtol_companion.control import estimator_kernel, supervisor

    _compiled_or_skip()
    src = estimator_kernel.c_source()
    assert src.count(original) == 1, name
    bad = src.replace(original, mutant)
    with monkeypatch.context() as env:  # the mutant in a temporary cache (the model stays in the usual one)
        env.setenv("XDG_CACHE_HOME", str(tmp_path))
        lib = native.load_library(estimator_kernel.LIBRARY_KIND, "estimator", (bad,), lambda: bad)
    assert str(tmp_path) in lib._name  # (built there, not taken from the user's cache)
    monkeypatch.setattr(factory, "_LIBRARY", [lib])
    monkeypatch.setattr(supervisor, "CHECKED", {})
    with pytest.raises(ControllerError, match="differs from the numpy estimate"):
        build_controllers(load_airframe("f450"), rate_hz, ControllerConfig(estimator_kernel="c"))


@pytest.mark.parametrize("rate_hz", [500.0, 250.0])
def test_the_start_up_check_accepts_the_kernel_and_covers_every_branch(monkeypatch, rate_hz):
    """The unmutated kernel passes the check at the live rates, and the numpy run of the check's sequence takes
    every branch the check asserts (the check itself refuses a kernel otherwise)."""
    from vtol_companion.control import estimator_kernel, supervisor

    ref, _ = _pair(rate_hz=rate_hz)
    monkeypatch.setattr(supervisor, "CHECKED", {})
    c = build_controllers(load_airframe("f450"), rate_hz, ControllerConfig(estimator_kernel="c"))
    assert c.estimator_kernel == "c"
    with np.errstate(over="ignore", invalid="ignore"):
        sequence = estimator_kernel._check_sequence(ref, estimator_kernel.CHECK_STEPS[0])
        _, seen = estimator_kernel._check_run(ref, None, *sequence)
    assert seen >= {"fast gain", "predict", "filter restart", "candidate switch", "parabola fraction", "rest rows",
                    "bank restart"}, seen


def test_a_kernel_is_refused_when_the_check_cannot_cover_it(monkeypatch):
    """A sequence that never restarts the filters (no absurd sample in it) checks nothing there: refused."""
    from vtol_companion.control import estimator_kernel, supervisor

    _compiled_or_skip()
    monkeypatch.setattr(estimator_kernel, "CHECK_POISON_AT", 10 * estimator_kernel.CHECK_TICKS)
    monkeypatch.setattr(supervisor, "CHECKED", {})
    with pytest.raises(ControllerError, match="did not reach bank restart, filter restart"):
        build_controllers(load_airframe("f450"), RATE_HZ, ControllerConfig(estimator_kernel="c"))


@pytest.mark.parametrize("delay_ticks", ["auto", 2.0])
def test_bad_direct_inputs_fail_as_the_numpy_path_does(delay_ticks):
    """A direct caller (the supervisor fails safe on non-finite samples first): a roll of 1e306 rad (finite; it
    scales to infinity) or inf raises ValueError on both paths (math.sin's domain; C's sin gave NaN and a filter
    NaN for good) and leaves the same state on both, still usable; a NaN fixed round trip raises on both (C's
    quantise of NaN was undefined); a kernel for other than 5 measurements is refused."""
    ref, c = _pair(ControllerConfig(delay_ticks=delay_ticks))
    cmp = _Compare(ref, c)
    good = VehicleState(0.01, 0.0, 0.0, 0.1, 0.0, 0.0, (), age_s=0.002, command_latency_s=0.002)
    for _ in range(40):
        cmp.tick(good, np.full(ref.model.m, ref.hover_u_radps2))
    for roll in (1e306, math.inf):
        for sup in (ref, c):
            with pytest.raises(ValueError), np.errstate(over="ignore", invalid="ignore"):
                sup._estimate(replace(good, roll_rad=roll))
        for _ in range(30):  # (the bank restarted: past its warm-up again before the next)
            cmp.tick(good, np.full(ref.model.m, ref.hover_u_radps2))
    if delay_ticks != "auto":
        for sup in (ref, c):
            sup.delay_ticks = math.nan
            with pytest.raises(ValueError):
                sup._estimate(good)
            sup.delay_ticks = delay_ticks
    for _ in range(5):
        cmp.tick(good, np.full(ref.model.m, ref.hover_u_radps2))
    assert np.isfinite(c._estimator.z).all()
    with pytest.raises(ValueError, match="5"):
        from vtol_companion.control.estimator_kernel import EstimatorKernel

        est = c._estimator
        monkey = type("EM", (), {"n": est.em.n, "m": est.em.m, "nz": est.em.nz, "p": 4})
        object.__setattr__(est, "em", monkey)
        try:
            EstimatorKernel(c._kernel._lib, est, None, 1.0, [1.0] * est.em.m, [1.0] * est.em.m)
        finally:
            object.__setattr__(est, "em", ref._estimator.em)
