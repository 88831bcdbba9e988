"""The generated-code cache: keyed, reused without sympy, self-healing, safe under concurrent builds."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vtol_companion.model import codegen, symbolic

# One rotor and no lag: the cheapest structure to generate (~1 s), enough to exercise the cache.
OPTS = dict(n_rotors=1, rotor_lag=False, paper_form=False, full_inertia=False)
X = np.array([0.0, 0.0, 0.0, 0.1, 0.2, -0.1, 1.0, 0.5, 0.2, 0.3, -0.2, 0.1])
U = np.array([4.0e4])
# m, g, I_xx, I_yy, I_zz, k_T, k_Q, k_H, I_r, tau, c_d, c_w, then the rotor's r_x, r_y, r_z and spin
P = np.array([1.0, 9.80665, 0.01, 0.02, 0.03, 2e-5, 3e-7, 8e-5, 1e-5, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


@pytest.fixture
def cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    return tmp_path / "vtol-companion"


def test_cache_dir_follows_xdg_cache_home(cache_home):
    assert codegen.cache_dir() == cache_home


def test_key_depends_on_every_structural_option():
    keys = {
        codegen.cache_key(1, False, False, False),
        codegen.cache_key(2, False, False, False),
        codegen.cache_key(1, True, False, False),
        codegen.cache_key(1, False, True, False),
        codegen.cache_key(1, False, False, True),
    }
    assert len(keys) == 5


def test_key_changes_with_the_parameter_order_source(monkeypatch):
    # names.py orders the parameter vector the generated code unpacks: a cached module from another order
    # would silently mis-assign every parameter, so its source must be part of the key.
    before = codegen.cache_key(1, False, False, False)
    real = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes", lambda self: real(self) + (b"#" if self.name == "names.py" else b""))
    assert codegen.cache_key(1, False, False, False) != before


def test_second_load_comes_from_disk_without_sympy(cache_home, monkeypatch):
    first = codegen.load_functions(**OPTS)
    files = list(cache_home.glob("model_*.py"))
    assert len(files) == 1 and not list(cache_home.glob("*.tmp"))

    def no_derive(*a, **k):
        raise AssertionError("derive() must not run when the cache is warm")

    monkeypatch.setattr(symbolic, "derive", no_derive)
    second = codegen.load_functions(**OPTS)
    assert np.array_equal(first.f(X, U, P)[0], second.f(X, U, P)[0])
    A1, B1 = first.jac_f(X, U, P)
    A2, B2 = second.jac_f(X, U, P)
    assert np.array_equal(A1, A2) and np.array_equal(B1, B2)


def test_a_damaged_cache_entry_is_regenerated(cache_home):
    good = codegen.load_functions(**OPTS)
    (path,) = cache_home.glob("model_*.py")
    path.write_text("def f(:\n")  # truncated / corrupt
    again = codegen.load_functions(**OPTS)
    assert np.array_equal(good.f(X, U, P)[0], again.f(X, U, P)[0])
    compile(path.read_text(), str(path), "exec")  # rewritten whole


def test_two_processes_building_at_once_both_succeed(cache_home, tmp_path):
    """...and only one of them derives the model (the build lock): the other loads what the first wrote."""
    code = (
        "from vtol_companion.model import symbolic\n"
        "from vtol_companion.model.codegen import load_functions\n"
        "import sys\n"
        "import numpy as np\n"
        "real = symbolic.derive\n"
        "symbolic.derive = lambda *a: sys.stderr.write('derived\\n') and real(*a)\n"
        "fn = load_functions(1, False, False, False)\n"
        "print(fn.f(np.zeros(12), np.array([1.0]), np.ones(16))[0].sum())\n"
    )
    env = {"XDG_CACHE_HOME": str(tmp_path), "PATH": "/usr/bin:/bin"}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        outs = [p.communicate(timeout=90) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert [p.returncode for p in procs] == [0, 0], outs
    assert outs[0][0] == outs[1][0]
    assert sum(err.count("derived") for _, err in outs) == 1, outs
    assert len(list(cache_home.glob("model_*.py"))) == 1
    assert not list(cache_home.glob("*.tmp"))


def test_an_unusable_cache_directory_only_costs_time(tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    fn = codegen.load_functions(**OPTS)
    assert fn.f(X, U, P)[0].shape == (12,)
