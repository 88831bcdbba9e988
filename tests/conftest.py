"""Shared fixtures. ``sitl_process`` starts ``vtol-sitl`` on an ephemeral UDP port and always reaps it.

Use either the fixture (``def test_x(sitl_process): with sitl_process(lockstep=True) as (port, proc): ...``)
or import the context manager directly (``from conftest import start_sitl``). Options are the CLI's long
options with underscores: ``initial="hover"``, ``lockstep=True``, ``command_timeout=0.5``, ``seed=3``;
True adds a bare flag, False/None leaves it out. The SITL listens on ``udpin:127.0.0.1:0`` and the real
port is read from its ready line.
"""

from __future__ import annotations

import subprocess
import sys
from contextlib import AbstractContextManager

import pytest

from vtol_companion.runtime.demo import READY_RE, sitl_subprocess

__all__ = ["READY_RE", "sitl_command", "start_sitl"]  # READY_RE: for tests that read the ready line themselves


def sitl_command(**opts) -> list[str]:
    """The argv that starts the SITL with these options (``python -m sitl_plant``, the same code as vtol-sitl)."""
    argv = [sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0"]
    if "quiet" not in opts:
        opts["quiet"] = True
    for key, value in opts.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is False or value is None:
            continue
        else:
            argv += [flag, str(value)]
    return argv


def start_sitl(ready_timeout_s: float = 20.0, **opts) -> AbstractContextManager[tuple[int, subprocess.Popen]]:
    """Start ``vtol-sitl`` as a subprocess; yield (port, proc); always terminate and reap it.

    The product's own spawner (:func:`vtol_companion.runtime.demo.sitl_subprocess`), so the tests start the
    SITL exactly as the demo and the benchmarks do (LinkError with its last stderr line if it never gets ready).
    """
    return sitl_subprocess(sitl_command(**opts), ready_timeout_s)


@pytest.fixture
def sitl_process():
    """The :func:`start_sitl` context manager (each ``with`` block gets its own reaped subprocess)."""
    return start_sitl


# ---- PX4 SITL (PX4's own firmware with its SIH simulator) -------------------------------------------------
def _px4_build_or_skip():
    import os

    from vtol_companion.errors import ConfigError
    from vtol_companion.px4_sitl import ENV_BUILD, find_build

    path = os.environ.get(ENV_BUILD, "")
    if not path:
        pytest.skip(f"PX4 SITL: {ENV_BUILD} is not set (a PX4 build/px4_sitl_default folder; .ci/run sets it in CI)")
    try:
        return find_build(path)
    except ConfigError as exc:
        pytest.skip(f"PX4 SITL: {ENV_BUILD}={path!r} is not usable: {exc}")


@pytest.fixture
def px4_sitl(request, tmp_path):
    """Start PX4 SITL: ``with px4_sitl() as px4: ...`` gives a running, ready
    :class:`~vtol_companion.px4_sitl.Px4Sitl` on its own instance (fresh working folder under tmp_path, ports
    from its instance number), stopped and reaped by pid when the block ends, also on failure. Skips the test,
    saying why, when ``VTOL_PX4_SITL`` names no PX4 build. Tests using it carry ``@pytest.mark.px4_sitl``."""
    from vtol_companion.px4_sitl import px4_sitl as start

    if request.node.get_closest_marker("px4_sitl") is None:
        raise pytest.UsageError(f"{request.node.nodeid} uses the px4_sitl fixture without @pytest.mark.px4_sitl")
    build = _px4_build_or_skip()
    count = iter(range(1000))

    def factory(**kwargs):
        return start(build, workdir=tmp_path / f"px4-{next(count)}", **kwargs)

    return factory

