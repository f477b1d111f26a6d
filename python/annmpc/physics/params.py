"""Parameters of the inverter, its LC filter and the reference, with validation.

One source of truth: every module takes a :class:`SystemParams` from here (and a load spec from
:mod:`annmpc.physics.loads`). All values are SI (V, A, H, F, s, Hz, ohm).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

from ..errors import ConfigError
from .units import check_ranges

ROTATIONS = ("positive", "paper")
"""Reference rotation. ``positive``: vref = Vref*exp(+j w t) (alpha = cos, beta = sin).
``paper``: the published data's vref_alpha = Vref*sin(w t), vref_beta = Vref*cos(w t), which is a
negative-sequence rotation with phase-a reference Vref*sin(w t)."""

# The accepted range of every numeric field: name -> (lo, hi, lo_open, unit); the unit is also the
# one a typed value may carry ('25us', see units.parse_si).
RANGES = {
    "Vdc": (0.0, 1e5, True, "V"),
    "L": (1e-6, 1.0, False, "H"),
    "C": (1e-8, 0.1, False, "F"),
    "Ts": (1e-6, 1e-3, False, "s"),
    "Vref": (0.0, 1e5, True, "V"),          # > 0: a zero reference has no fundamental to regulate or measure
    "f": (0.0, 1e4, True, "Hz"),
    "R_f": (0.0, 1e3, False, "ohm"),
}


@dataclass(frozen=True)
class SystemParams:
    """Two-level inverter + LC filter + reference.

    Ranges accepted are wide but physical; they catch unit slips (e.g. L given in mH as 2 instead
    of 2e-3, Ts in us as 25) rather than limit research use: Ts 1 us .. 1 ms (a DSP control
    period), L 1 uH .. 1 H, C 10 nF .. 100 mF (filter components of inverters from watts to
    megawatts), Vdc and Vref up to 100 kV (see RANGES).
    """
    Vdc: float = 500.0          # DC-link voltage [V]
    L: float = 2e-3             # filter inductance [H]
    C: float = 40e-6            # filter capacitance [F]
    Ts: float = 30e-6           # controller sampling period [s]
    Vref: float = 200.0         # reference amplitude (peak, phase) [V]
    f: float = 50.0             # reference frequency [Hz]
    rotation: str = "positive"  # see ROTATIONS
    R_f: float = 0.0            # filter inductor series resistance [ohm] (0 = ideal, as in the paper)

    def __post_init__(self) -> None:
        check_ranges(self, RANGES)
        if self.rotation not in ROTATIONS:
            raise ConfigError(f"rotation must be one of {', '.join(ROTATIONS)}, got {self.rotation!r}")
        if self.Ts * self.f > 0.05:
            raise ConfigError(f"Ts = {self.Ts:g} s gives fewer than 20 samples per cycle at f = {self.f:g} Hz")
        if self.Vref > 2.0 / 3.0 * self.Vdc:
            # No inverter vector is longer than 2/3 Vdc: such a reference cannot be reached at all.
            # (Above Vdc/sqrt(3) it is reachable only part of the cycle; that is allowed, for studies.)
            raise ConfigError(f"Vref = {self.Vref:g} V exceeds the longest inverter vector 2/3*Vdc = "
                              f"{2 * self.Vdc / 3:.1f} V")

    @property
    def omega(self) -> float:
        return 2.0 * math.pi * self.f

    def with_(self, **kw) -> "SystemParams":
        return replace(self, **kw)

    def to_dict(self) -> dict:
        return asdict(self)
