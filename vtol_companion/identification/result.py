"""What identification returns: quantities with their uncertainty, fit residuals, the loop delay."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from vtol_companion.errors import VtolError


class IdentificationError(VtolError):
    """The log cannot give the parameters (too little data, an axis never excited); the message says which."""


@dataclass(frozen=True)
class Quantity:
    """One identified quantity with its 1-sigma uncertainty."""

    name: str
    value: float
    sigma: float
    unit: str
    identified: bool
    note: str = ""

    @property
    def rel_sigma(self) -> float:
        return abs(self.sigma / self.value) if self.value else math.inf

    def to_dict(self) -> dict:
        return {"name": self.name, "value": self.value, "sigma": self.sigma, "unit": self.unit,
                "rel_sigma": self.rel_sigma, "identified": self.identified, "note": self.note}


@dataclass(frozen=True)
class Fit:
    """Residual of one equation: RMS per window and the variance accounted for (VAF, %)."""

    equation: str
    rms: float
    unit: str
    vaf_percent: float
    windows: int


@dataclass
class IdentificationResult:
    source: str
    quantities: dict[str, Quantity]
    fits: list[Fit]
    delay_s: float
    delay_sigma_s: float
    rate_hz: float
    duration_s: float
    elapsed_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def delay_ticks(self) -> int:
        return max(0, round(self.delay_s * self.rate_hz))

    def to_dict(self) -> dict:
        return {
            "source": self.source,
            "duration_s": self.duration_s,
            "rate_hz": self.rate_hz,
            "delay_s": self.delay_s,
            "delay_sigma_s": self.delay_sigma_s,
            "delay_ticks": self.delay_ticks,
            "quantities": {k: q.to_dict() for k, q in self.quantities.items()},
            "fits": [f.__dict__ for f in self.fits],
            "notes": list(self.notes),
            "elapsed_s": self.elapsed_s,
        }
