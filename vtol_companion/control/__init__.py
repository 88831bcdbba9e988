"""Rate controllers (LQR, constrained MPC) and the supervisor that picks between them. Pure code.

Entry points: :func:`build_controllers` (the factory, sympy at start-up only), :class:`ControllerConfig`,
:class:`Supervisor`, :class:`RotorEstimator`, :class:`FaultInjector` and the value types in ``types``.
"""

from vtol_companion.control.config import ControllerConfig
from vtol_companion.control.factory import build_controllers, build_rate_model, build_rotor_estimator
from vtol_companion.control.faults import FaultInjector
from vtol_companion.control.rotor_estimator import RotorEstimator
from vtol_companion.control.supervisor import Supervisor
from vtol_companion.control.types import Command, Reference, SolveResult, VehicleState

__all__ = [
    "Command",
    "ControllerConfig",
    "FaultInjector",
    "Reference",
    "RotorEstimator",
    "SolveResult",
    "Supervisor",
    "VehicleState",
    "build_controllers",
    "build_rate_model",
    "build_rotor_estimator",
]
