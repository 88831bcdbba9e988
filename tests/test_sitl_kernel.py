"""The plant's RK4 kernels: the compiled one (sitl_plant.ckernel) is the generated Python, float for float, and
both still fly the trajectories recorded from the plant before the compiled kernel existed.

The reference ``tests/data/sitl_trajectories_7e75341.json`` was recorded at commit 7e75341 (the generated
Python only) by this module's ``_record``, with a checkout of that commit first on ``sys.path``::

    python -c "import sys, runpy; sys.path.insert(0, CHECKOUT); sys.argv[1:] = ['--record', FILE];
               runpy.run_path('tests/test_sitl_kernel.py', run_name='__main__')"

(the module imports nothing of the kernels at the top, so it runs against that commit's ``sitl_plant``): three
3 s flights with rotor commands that vary every 4 ms tick (an altitude and attitude hold on the plant's own
state plus sines per rotor), one with process noise, gyro noise and disturbances (the per-step path with
ext), the state recorded every 100 ms.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

from sitl_plant.dynamics import Plant, PlantConfig
from vtol_companion import native
from vtol_companion.airframe import load_airframe
from vtol_companion.errors import ConfigError

REFERENCE = Path(__file__).parent / "data" / "sitl_trajectories_7e75341.json"
CASES = {  # name: (airframe, PlantConfig keywords)
    "f450_plain": ("f450", {}),
    "f450x_noise_disturbance": (
        "f450-x",
        {
            "process_noise_std": 0.2,
            "gyro_noise_std_radps": 0.05,
            "seed": 3,
            "disturbances": "torque_roll=0.05@0.5,gust_north=3@1.0~1.0",
        },
    ),
    "sih_plain": ("px4-sih-quadx", {}),
}
PERIOD_NS = 4_000_000
TICKS = 750  # 3 s
RECORD_EVERY = 25  # ticks: 100 ms


def _command(k: int, c_hover: float, rotors: list[tuple[float, float]], x: list[float]) -> list[float]:
    """Hover with an altitude hold at 10 m and a crude attitude hold (rotor positions (x, y) FRD), plus a slow
    and a fast sine per rotor: the commands change every tick and the vehicle stays airborne and moves."""
    hold = 0.05 * (x[2] + 10.0) + 0.08 * x[5]  # NED: below 10 m or sinking -> more thrust
    roll = 2.0 * x[7] + 0.3 * x[10]  # ~ roll angle + damping on p
    pitch = 2.0 * x[8] + 0.3 * x[11]
    return [
        c_hover
        * (
            1.0
            + hold
            + 0.5 * (roll * ry - pitch * rx)
            + 0.02 * math.sin(0.013 * k * (i + 1) + i)
            + 0.01 * math.sin(0.7 * k + 2 * i)
        )
        for i, (rx, ry) in enumerate(rotors)
    ]


def _fly(case: str, **plant_kwargs) -> list[list[float]]:
    af_name, cfg = CASES[case]
    af = load_airframe(af_name)
    plant = Plant(af, PlantConfig(**cfg), **plant_kwargs)
    plant.reset_hover(10.0)
    c_hover = af.hover_omega_radps / af.omega_max_radps
    rotors = [(float(r.position_m_frd[0]), float(r.position_m_frd[1])) for r in af.rotors]
    out = []
    for k in range(1, TICKS + 1):
        plant.advance(_command(k, c_hover, rotors, plant.state_vector()), PERIOD_NS)
        if k % RECORD_EVERY == 0:
            out.append(plant.state_vector())
    return out


def _ck():
    from sitl_plant import ckernel

    return ckernel


def _c_factory():
    """The compiled kernel's factory, or a skip where this machine cannot build it."""
    ckernel = _ck()
    try:
        ckernel.load_c_kernel(load_airframe("f450"), 0.0)
    except ckernel.KernelUnavailableError as exc:
        pytest.skip(f"no compiled kernel here: {exc}")
    return ckernel.kernel_factory("c")


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_generated_python_still_flies_the_recorded_trajectories(case):
    # Guards the plant's physics against any change of the generated steps: 1e-9 relative over 3 s.
    want = json.loads(REFERENCE.read_text())["cases"][case]
    got = _fly(case)
    assert len(got) == len(want) == TICKS // RECORD_EVERY
    for g, w in zip(got, want, strict=True):
        assert g == pytest.approx(w, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_compiled_kernel_flies_the_recorded_trajectories_bit_for_bit(case):
    # The compiled kernel is the generated Python compiled: the same floats, not merely close ones.
    want = json.loads(REFERENCE.read_text())["cases"][case]
    plant = Plant(load_airframe(CASES[case][0]), PlantConfig(**CASES[case][1]), _c_factory())
    assert plant.kernel_name == "c"
    got = _fly(case, kernel_factory=_c_factory())
    assert got == _fly(case)  # float for float the generated Python's trajectory
    for g, w in zip(got, want, strict=True):
        assert g == pytest.approx(w, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("airframe_name", ["f450", "f450-x", "px4-sih-quadx"])
@pytest.mark.parametrize("drag", [0.0, 0.3])
def test_the_compiled_steps_equal_the_generated_python_on_random_states(airframe_name, drag):
    import random

    from sitl_plant.codegen import make_python_kernel

    factory = _c_factory()
    af = load_airframe(airframe_name)
    c, py = factory(af, drag), make_python_kernel(af, drag)

    rnd = random.Random(11)
    for _ in range(50):
        q = [rnd.gauss(0, 1) for _ in range(4)]
        n = math.sqrt(sum(v * v for v in q))
        x = [rnd.gauss(0, 3) for _ in range(5)] + [rnd.gauss(0, 3)] + [v / n for v in q]
        x += [rnd.gauss(0, 2) for _ in range(3)] + [rnd.uniform(-5, 590) for _ in range(4)]
        x[2] = -abs(x[2]) - 0.01
        w_sp = [rnd.uniform(0, 580) for _ in range(4)]
        ext = tuple(rnd.gauss(0, 1) for _ in range(15))
        assert c.step(x, w_sp, ext, 1e-3) == py.step(x, w_sp, ext, 1e-3)
        assert c.step_no_ext(x, w_sp, ext, 1e-3) == py.step_no_ext(x, w_sp, ext, 1e-3)
        assert c.steps(x, w_sp, 1e-3, 9) == py.steps(x, w_sp, 1e-3, 9)  # stopping at the ground alike


def test_auto_falls_back_to_the_generated_python_without_a_compiler(monkeypatch, tmp_path):
    ckernel = _ck()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # nothing built yet (a cached kernel needs no compiler)
    monkeypatch.setattr(native, "COMPILERS", ("no-such-compiler-vtol",))
    said: list[str] = []
    plant = Plant(load_airframe("f450"), PlantConfig(), ckernel.kernel_factory("auto", said.append))
    assert plant.kernel_name == "python"
    assert said and "no C compiler" in said[0]
    with pytest.raises(ConfigError, match="--physics-kernel c: no C compiler"):
        Plant(load_airframe("f450"), PlantConfig(), ckernel.kernel_factory("c"))
    with pytest.raises(ConfigError, match="--physics-kernel 'fast'"):
        ckernel.kernel_factory("fast")


def test_a_kernel_that_differs_is_refused(monkeypatch):
    # The load-time check is what stands between a miscompiling toolchain and a wrong plant.
    ckernel = _ck()
    _c_factory()
    real = ckernel._bind

    def skewed(lib, n_state, n_rotors):
        k = real(lib, n_state, n_rotors)

        def step(x, w_sp, ext, h):
            y = k.step(x, w_sp, ext, h)
            y[3] = math.nextafter(y[3], math.inf)  # one ulp off in one component
            return y

        return ckernel.RK4Kernel(step=step, step_no_ext=k.step_no_ext, steps=k.steps, name="c")

    monkeypatch.setattr(ckernel, "_bind", skewed)
    with pytest.raises(ckernel.KernelUnavailableError, match="differs"):
        ckernel.load_c_kernel(load_airframe("f450"), 0.0)


def test_the_cache_builds_once_and_survives_an_unwritable_directory(tmp_path, monkeypatch):
    ckernel = _ck()
    _c_factory()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    af = load_airframe("f450")
    ckernel.load_c_kernel(af, 0.1)
    built = sorted(ckernel.cache_dir().iterdir())
    assert len(built) == 1 and built[0].suffix == ".so"  # no temporary file or C source left behind
    ckernel.load_c_kernel(af, 0.1)
    assert sorted(ckernel.cache_dir().iterdir()) == built  # loaded, not rebuilt
    # a cache directory this process may not write: built in a temporary directory, nothing left in the cache
    elsewhere, real_access = tmp_path / "elsewhere", native.os.access
    monkeypatch.setenv("XDG_CACHE_HOME", str(elsewhere))
    monkeypatch.setattr(
        native.os, "access", lambda p, m: False if str(p).startswith(str(elsewhere)) else real_access(p, m)
    )
    assert ckernel.load_c_kernel(af, 0.1).name == "c"
    assert list(ckernel.cache_dir().iterdir()) == []


def test_a_broken_cache_is_rebuilt_and_an_unusable_one_never_escapes_as_anything_but_unavailable(tmp_path, monkeypatch):
    import ctypes

    _c_factory()  # (a compiler is needed; skips without one)
    src = "int probe(void) { return 7; }\n"

    def load(kind: str):
        return native.load_library(kind, "probe", (src, kind), lambda: src)

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    # a cached file that does not load (truncated, foreign; never loaded by this process, whose dlopen would
    # hand back the mapping it has): built again in its place, then loaded
    path = native.cache_dir("probe-broken") / f"probe-{native.cache_key((src, 'probe-broken'))}.so"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not an ELF file")
    assert load("probe-broken").probe() == 7 and path.read_bytes()[:4] == b"\x7fELF"
    # a read-only way to the cache (mkdir raises EROFS, not PermissionError): a temporary directory instead
    real_mkdir = Path.mkdir

    def refuse(self, *a, **k):
        if str(self).startswith(str(tmp_path / "ro")):
            raise OSError(30, "Read-only file system", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "ro"))
    monkeypatch.setattr(Path, "mkdir", refuse)
    assert load("probe-ro").probe() == 7
    # ... and a temporary directory whose files cannot be mapped (a noexec /tmp): unavailable, not an OSError
    real_cdll = ctypes.CDLL

    def noexec(name, *a, **k):
        if str(name).startswith(native.tempfile.gettempdir()):
            raise OSError(f"{name}: failed to map segment from shared object")
        return real_cdll(name, *a, **k)

    monkeypatch.setattr(ctypes, "CDLL", noexec)
    with pytest.raises(native.NativeUnavailableError, match="failed to map segment"):
        load("probe-noexec")


def _record(path: str) -> None:
    cases = {name: _fly(name) for name in CASES}
    meta = {"period_ns": PERIOD_NS, "ticks": TICKS, "record_every": RECORD_EVERY}
    Path(path).write_text(json.dumps({**meta, "cases": cases}) + "\n")


if __name__ == "__main__":  # python tests/test_sitl_kernel.py --record FILE (see the module docstring)
    if sys.argv[1:2] != ["--record"] or len(sys.argv) != 3:
        sys.exit("usage: python tests/test_sitl_kernel.py --record FILE")
    _record(sys.argv[2])


def test_the_shared_kernel_is_one_per_airframe_and_thread():
    # in-process users (evaluate's runners, the identification simulation) build a plant per run: one kernel is
    # loaded and checked per airframe and thread, never shared across threads (its buffers serve one call)
    import threading

    from sitl_plant.ckernel import shared_kernel

    af = load_airframe("f450")
    here = shared_kernel(af, af.linear_drag_N_per_mps)
    assert shared_kernel(af, af.linear_drag_N_per_mps) is here
    other: list = []
    t = threading.Thread(target=lambda: other.append(shared_kernel(af, af.linear_drag_N_per_mps)))
    t.start()
    t.join(timeout=30)
    assert other and other[0] is not here and other[0].name == here.name
    # and a plant flying it gives the floats of one flying the generated Python
    plants = [Plant(af, PlantConfig(process_noise_std=0.2, seed=5), k) for k in (shared_kernel, None)]
    for p in plants:
        p.reset_hover()
    for k in range(200):
        cmd = plants[0].hover_command() * (1.0 + 0.01 * math.sin(k / 10))
        for p in plants:
            p.advance(cmd, 4_000_000)
    a, b = plants[0].state, plants[1].state
    assert list(a.position_ned_m) == list(b.position_ned_m) and list(a.quat_wxyz) == list(b.quat_wxyz)
    assert list(a.rotor_omega_radps) == list(b.rotor_omega_radps)
