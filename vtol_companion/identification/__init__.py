"""System identification: the airframe's parameters from its own flight logs (docs/identification.md).

* :mod:`.excitation` designs the excitation flight (``vtol-companion run --excite AXES``);
* :mod:`.data` reads what identification needs from an MCAP log;
* :mod:`.estimator` fits the parameters with uncertainties (``vtol-log identify``), :mod:`.result` what it returns;
* :mod:`.writer` writes the identified airframe TOML (validated by the airframe loader);
* :mod:`.simulate` flies an excitation in process against the SITL plant (tests, checks).
"""

from vtol_companion.identification.data import FlightData, load_flight_data
from vtol_companion.identification.estimator import IdentificationError, IdentificationResult, Quantity, identify
from vtol_companion.identification.excitation import ExcitationSchedule, design_excitation, parse_axes

__all__ = [
    "ExcitationSchedule",
    "FlightData",
    "IdentificationError",
    "IdentificationResult",
    "Quantity",
    "design_excitation",
    "identify",
    "load_flight_data",
    "parse_axes",
]
