"""Build the controllers for an airframe at a loop rate. sympy runs here, once, at start-up."""

from __future__ import annotations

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
) -> Supervisor:
    """A :class:`Supervisor` running ``primary`` ("mpc": MPC with LQR fallback; "lqr": LQR alone).

    ``model`` may be passed to reuse an already-built rate model (e.g. many runs in one process);
    ``injector`` makes MPC solves fail on purpose (:class:`~vtol_companion.control.faults.FaultyMpc`).
    """
    config = config if config is not None else ControllerConfig()
    if primary not in PRIMARIES:
        raise ConfigError(f"controller: must be one of {', '.join(PRIMARIES)}, got {primary!r}")
    model = model if model is not None else build_rate_model(airframe, rate_hz, config)
    design = design_lqr(model, config)
    lqr = LqrController(model, config, design)
    mpc: Any = MpcController(model, config, design) if primary == "mpc" else None
    if mpc is not None and injector is not None:
        mpc = FaultyMpc(mpc, injector)
    return Supervisor(mpc, lqr, config)


def build_rotor_estimator(airframe: Airframe, rate_hz: float) -> RotorEstimator:
    """Rotor-speed estimator for the loop, starting at hover speed."""
    return RotorEstimator.for_airframe(airframe, rate_hz)
