"""Build the controllers for an airframe at a loop rate. sympy runs here, once, at start-up, and so does the C
compiler of the compiled estimator (``estimator_kernel``; cached on disk, so usually only loaded)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from vtol_companion.airframe import Airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.faults import FaultInjector, FaultyMpc
from vtol_companion.control.linear import RateModel
from vtol_companion.control.lqr import LqrController, design_lqr
from vtol_companion.control.mpc import MpcController
from vtol_companion.control.rotor_estimator import RotorEstimator
from vtol_companion.control.supervisor import Supervisor
from vtol_companion.errors import ConfigError

PRIMARIES = ("mpc", "lqr")


def build_rate_model(airframe: Airframe, rate_hz: float, config: ControllerConfig) -> RateModel:
    from vtol_companion.model.control_model import control_model  # sympy-backed; import only when needed

    return RateModel.from_control_model(control_model(airframe, rate_hz, rotor_lag=config.rotor_lag))


def build_controllers(
    airframe: Airframe,
    rate_hz: float,
    config: ControllerConfig | None = None,
    *,
    primary: str = "mpc",
    injector: FaultInjector | None = None,
    model: RateModel | None = None,
    log: Callable[[str], None] | None = None,
) -> Supervisor:
    """A :class:`Supervisor` running ``primary`` ("mpc": MPC with LQR fallback; "lqr": LQR alone).

    ``model`` may be passed to reuse an already-built rate model (e.g. many runs in one process);
    ``injector`` makes MPC solves fail on purpose (:class:`~vtol_companion.control.faults.FaultyMpc`);
    ``log`` is told why the estimate is numpy's when ``estimator_kernel = "auto"`` could not compile it.
    """
    config = config if config is not None else ControllerConfig()
    if primary not in PRIMARIES:
        raise ConfigError(f"controller: must be one of {', '.join(PRIMARIES)}, got {primary!r}")
    model = model if model is not None else build_rate_model(airframe, rate_hz, config)
    design = design_lqr(model, config)
    lqr = LqrController(model, config, design)
    mpc: Any = None
    mpc_note = ""
    if primary == "mpc":
        mpc_lib, mpc_note = mpc_library(config)
        mpc = MpcController(model, config, design, library=mpc_lib)
        mpc_note = mpc.kernel_note or mpc_note
    if mpc is not None and injector is not None:
        mpc = FaultyMpc(mpc, injector)
    library, note = estimator_library(config) if config.estimator else (None, "")
    sup = Supervisor(mpc, lqr, config, estimator_library=library)
    sup.estimator_kernel_note = sup.estimator_kernel_note or note
    if log is not None and sup.estimator_kernel_note:
        log(sup.estimator_kernel_note)
    if log is not None and mpc_note:
        log(mpc_note)
    return sup


_LIBRARY: list[Any] = []  # the compiled estimator, loaded once per process
_MPC_LIBRARY: list[Any] = []  # the compiled MPC tick, loaded once per process


def _library(choice: str, key: str, cache: list[Any], stem: str, label: str, module: Any) -> tuple[Any, str]:
    """(the library of ``module`` (its ``c_source``, ``LIBRARY_KIND``) or None, why None) for the config's
    ``key`` = ``choice``: "numpy" never loads it, "c" raises a ConfigError where it cannot be built or loaded,
    "auto" falls back to numpy with the reason (``label``: what the reason names)."""
    if choice == "numpy":
        return None, ""
    import vtol_companion.native as native  # the compiler, at start-up only (a cached library is only loaded)

    if not cache:
        try:
            src = module.c_source()
            cache.append(native.load_library(module.LIBRARY_KIND, stem, (src,), lambda: src))
        except native.NativeUnavailableError as exc:
            if choice == "c":
                raise ConfigError(f'controller.{key} = "c": {exc}') from None
            return None, f"{label}: numpy ({exc})"
    return cache[0], ""


def estimator_library(config: ControllerConfig) -> tuple[Any, str]:
    """(the compiled estimator's library or None, why None) for ``config.estimator_kernel`` (see :func:`_library`)."""
    from vtol_companion.control import estimator_kernel

    return _library(config.estimator_kernel, "estimator_kernel", _LIBRARY, "estimator", "estimator kernel",
                    estimator_kernel)


def mpc_library(config: ControllerConfig) -> tuple[Any, str]:
    """(the compiled MPC tick's library or None, why None) for ``config.mpc_kernel``, as :func:`estimator_library`."""
    from vtol_companion.control import mpc_kernel

    return _library(config.mpc_kernel, "mpc_kernel", _MPC_LIBRARY, "mpc", "MPC kernel", mpc_kernel)


def build_rotor_estimator(airframe: Airframe, rate_hz: float) -> RotorEstimator:
    """Rotor-speed estimator for the loop, starting at hover speed."""
    return RotorEstimator.for_airframe(airframe, rate_hz)
