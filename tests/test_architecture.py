"""Layering rules of docs/architecture.md, checked on the source so a violation fails CI."""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _importers(package: str, prefix: str) -> list[str]:
    return [
        str(p.relative_to(ROOT))
        for p in _modules(package)
        if any(n == prefix or n.startswith(prefix + ".") for n in _imports(p))
    ]


def test_only_the_mavlink_codec_imports_pymavlink_in_vtol_companion():
    assert _importers("vtol_companion", "pymavlink") == ["vtol_companion/mavlink/codec.py"]


def test_only_the_wire_module_imports_pymavlink_in_sitl_plant():
    assert _importers("sitl_plant", "pymavlink") == ["sitl_plant/wire.py"]


def test_plant_is_independent_of_the_controller_model():
    # The SITL may share the airframe loader, the error root, the signing-key helpers and the C-kernel
    # build (vtol_companion.native: compile, cache, load), never the equations or the controllers.
    allowed = {"vtol_companion.airframe", "vtol_companion.errors", "vtol_companion.security", "vtol_companion.native"}
    bad = []
    for p in _modules("sitl_plant"):
        for n in _imports(p):
            if (n == "vtol_companion" or n.startswith("vtol_companion.")) and n not in allowed:
                bad.append(f"{p.relative_to(ROOT)} imports {n}")
    assert bad == []


PURE_FILES = [  # docs/architecture.md: "pure computation has no clock, socket or logger", besides the packages
    "vtol_companion/metrics.py",
    "vtol_companion/fastinit.py",
    "vtol_companion/telemetry.py",
    "vtol_companion/topics.py",
    "vtol_companion/runtime/core.py",
    "vtol_companion/runtime/phases.py",
    "vtol_companion/runtime/vehicle_clock.py",
    "sitl_plant/dynamics.py",
    "sitl_plant/plant_config.py",
    "sitl_plant/attitude_drift.py",
    "sitl_plant/equations.py",
    "sitl_plant/codegen.py",
    "sitl_plant/rotation.py",
    "sitl_plant/disturbance.py",
]


def test_pure_packages_touch_no_sockets_or_clocks():
    # Controllers, model and metrics are pure: clock and link are injected by the runtime.
    forbidden = {"socket", "select", "threading", "pymavlink", "logging", "subprocess", "time"}
    paths = [p for pkg in ("vtol_companion/control", "vtol_companion/model") for p in _modules(pkg)]
    paths += [ROOT / f for f in PURE_FILES]
    bad = []
    for p in paths:
        hits = {n for n in _imports(p) if n.split(".")[0] in forbidden}
        if hits:
            bad.append(f"{p.relative_to(ROOT)}: {sorted(hits)}")
    assert bad == []


def test_sympy_stays_out_of_the_control_loop():
    loop_modules = ["vtol_companion/control", "vtol_companion/runtime", "vtol_companion/recorder"]
    bad = []
    for pkg in loop_modules:
        for p in _modules(pkg):
            if "factory" in p.name:
                continue  # builds the controllers at start-up: the one place the model (and sympy) is used
            if any(n.split(".")[0] == "sympy" for n in _imports(p)):
                bad.append(str(p.relative_to(ROOT)))
    assert bad == []


def test_the_core_sees_neither_the_mavlink_package_nor_the_recorder():
    names = _imports(ROOT / "vtol_companion/runtime/core.py")
    io_layers = (["vtol_companion", "mavlink"], ["vtol_companion", "recorder"])
    bad = sorted(n for n in names if n.split(".")[:2] in io_layers)
    assert bad == []


# The pure modules of docs/architecture.md ("Pure computation has no clock, socket or logger") as imported,
# and the loaders they may use (airframe and run-config files are read and validated at the edge, once).
PURE_PACKAGES = ("vtol_companion/control", "vtol_companion/model")
SUPPORT_MODULES = {
    "vtol_companion",
    "vtol_companion.errors",
    "vtol_companion.airframe",
    "vtol_companion.motor_output",
    "vtol_companion.runtime",
    "vtol_companion.runtime.config",
    "vtol_companion.runtime.reference",
    "sitl_plant",
}
IO_THIRD_PARTY = ("pymavlink", "mcap", "zstandard", "matplotlib", "termios", "tqdm")


def _dotted(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _pure_modules() -> list[str]:
    names = [_dotted(p) for pkg in PURE_PACKAGES for p in _modules(pkg)]
    return sorted(set(names) | {_dotted(ROOT / f) for f in PURE_FILES})


# One interpreter loads the heavy third-party libraries the pure code uses (numpy, scipy, osqp; never an I/O
# library), then forks a child per module: each child starts without any project module, imports one and
# reports sys.modules. Same answer as a fresh interpreter per module, for a fraction of the start-up cost.
_FORK_PROBE = """
import importlib, json, os, sys
import numpy, scipy.linalg, scipy.signal, osqp
assert not [m for m in sys.modules if m.split('.')[0] in ('vtol_companion', 'sitl_plant')]
out = {}
for name in sys.argv[1:]:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        importlib.import_module(name)
        os.write(w, ' '.join(sorted(sys.modules)).encode())
        os._exit(0)
    os.close(w)
    with os.fdopen(r) as f:
        out[name] = f.read().split()
    _, status = os.waitpid(pid, 0)
    assert status == 0, f'import {name} failed'
print(json.dumps(out))
"""


def _loaded_by(modules: list[str]) -> dict[str, set[str]]:
    """sys.modules after importing each module alone (see _FORK_PROBE)."""
    proc = subprocess.run(
        [sys.executable, "-c", _FORK_PROBE, *modules], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return {m: set(v) for m, v in json.loads(proc.stdout).items()}


def test_every_pure_module_named_in_the_architecture_doc_is_checked():
    doc = (ROOT / "docs/architecture.md").read_text(encoding="utf-8")
    rule = doc[doc.index("- **Pure computation") :]
    rule = rule[: rule.index("\n- **", 1)]
    named = [n for n in re.findall(r"`([\w/.]+)`", rule) if not n.startswith("tests/")]
    checked = set(_pure_modules())
    missing = []
    for name in named:
        path = ROOT / name if name.startswith("sitl_plant/") else ROOT / "vtol_companion" / name
        assert path.exists(), f"docs/architecture.md names {name}, which does not exist"
        mods = [_dotted(q) for q in _modules(str(path.relative_to(ROOT)))] if path.is_dir() else [_dotted(path)]
        missing += [m for m in mods if m not in checked]
    assert len(named) >= 7 and missing == []


def test_pure_modules_are_pure_transitively():
    """Import each pure module alone and look at everything it loaded: only pure project modules (and the
    edge loaders), no MAVLink, recorder or other I/O library, and none of those project modules imports a
    socket, thread, clock or logger itself (so no chain of imports reaches one)."""
    pure = _pure_modules()
    allowed = set(pure) | SUPPORT_MODULES
    loaded = _loaded_by(pure)
    forbidden_std = {"socket", "select", "threading", "logging", "subprocess", "time"}
    bad = []
    for m, mods in loaded.items():
        ours = {n for n in mods if n.split(".")[0] in ("vtol_companion", "sitl_plant")}
        bad += [f"{m} loads {n}" for n in sorted(ours - allowed)]
        bad += [f"{m} loads {lib}" for lib in IO_THIRD_PARTY if lib in mods]
        if m.startswith("sitl_plant"):
            model = ("vtol_companion.model", "vtol_companion.control")
            bad += [f"{m} loads {n}" for n in sorted(ours) if n.startswith(model)]
        if not m.startswith("vtol_companion.model") and "sympy" in mods:
            bad.append(f"{m} loads sympy")  # sympy runs at start-up only, through model/
        for n in ours - SUPPORT_MODULES:
            path = ROOT / Path(*n.split("."))
            path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
            hits = {i for i in _imports(path) if i.split(".")[0] in forbidden_std}
            bad += [f"{m} loads {n}, which imports {sorted(hits)}"] if hits else []
    assert sorted(set(bad)) == []


def _project_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (anywhere in its body, function-level imports included)."""
    paths = {_dotted(p): p for pkg in ("vtol_companion", "sitl_plant") for p in _modules(pkg)}
    graph: dict[str, set[str]] = {}
    for mod, path in paths.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        deps: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)  # from pkg import submodule
        graph[mod] = {d for d in deps if d in paths and d != mod}
    return graph


def test_no_import_cycles():
    # A package's __init__ re-exporting its modules is not a cycle of design: only module -> module edges count.
    graph = {
        m: {d for d in deps if not (m.startswith(d + ".") or d.startswith(m + "."))}
        for m, deps in _project_graph().items()
    }
    cycles, stack, state = [], [], {}

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(" -> ".join([*stack[stack.index(d) :], d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert cycles == []
