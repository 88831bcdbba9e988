"""Layering rules of docs/architecture.md, checked on the source so a violation fails CI."""

from __future__ import annotations

import ast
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
    # The SITL may share the airframe loader, the error root and the signing-key helpers, never the
    # equations or the controllers.
    allowed = {"vtol_companion.airframe", "vtol_companion.errors", "vtol_companion.security"}
    bad = []
    for p in _modules("sitl_plant"):
        for n in _imports(p):
            if (n == "vtol_companion" or n.startswith("vtol_companion.")) and n not in allowed:
                bad.append(f"{p.relative_to(ROOT)} imports {n}")
    assert bad == []


PURE_FILES = [  # docs/architecture.md: "pure computation has no clock, socket or logger", besides the packages
    "vtol_companion/metrics.py",
    "vtol_companion/telemetry.py",
    "vtol_companion/topics.py",
    "vtol_companion/runtime/core.py",
    "sitl_plant/dynamics.py",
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
