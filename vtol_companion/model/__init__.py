"""The VTOL model: symbolic derivation (sympy, start-up only), generated numeric code, linearisation.

Public API::

    build_model(airframe, rotor_lag=True, paper_form=False) -> VtolModel
    control_model(airframe, rate_hz, rotor_lag=True) -> ControlModel
    discretize_zoh(A, B, dt_s) -> (Ad, Bd)

Importing this package does not import sympy (the generated code is cached on disk).
"""

from vtol_companion.model.control_model import ControlModel, control_model
from vtol_companion.model.numeric import LinearModel, VtolModel, build_model, discretize_zoh, wrench_map

__all__ = ["ControlModel", "LinearModel", "VtolModel", "build_model", "control_model", "discretize_zoh", "wrench_map"]
