"""Realism options of a SIL run: ADC quantisation of the measured phase quantities, a one-sample
computation delay and controller model mismatch (the MPC believes L/C values different from the
plant's; its C is then regenerated with them). All off by default."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError
from ..physics.params import RANGES as PARAM_RANGES
from ..physics.params import SystemParams

SQ3 = math.sqrt(3.0)


@dataclass(frozen=True)
class ADC:
    """Uniform mid-tread quantiser of the measured *phase* quantities (what a DSP's ADC sees).

    The alpha-beta measurements are turned into phases a, b, c (inverse Clarke), each phase is
    rounded to the nearest of 2^bits levels over [-fs, +fs) and clipped, and the result is
    transformed back. Channels: filter current and load current with full scale ``i_fs``,
    capacitor voltage with ``v_fs``; the reference is computed in the DSP and not quantised.
    """
    bits: int
    v_fs: float
    i_fs: float

    def __post_init__(self) -> None:
        if not (isinstance(self.bits, int) and 4 <= self.bits <= 24):
            raise ConfigError(f"ADC bits must be an integer in 4..24, got {self.bits!r}")
        for name, v in (("voltage full scale", self.v_fs), ("current full scale", self.i_fs)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ADC {name} must be > 0, got {v!r}")

    @classmethod
    def for_params(cls, params: SystemParams, bits: int = 12, v_fs: float | None = None,
                   i_fs: float | None = None) -> "ADC":
        """Defaults: voltages +-Vdc, currents +-I_range = 4 Vdc sqrt(C/L) (the fixed-point MPC's
        declared current range, mpc_gen.default_ranges)."""
        from ..codegen.mpc_gen import default_ranges
        vr, ir = default_ranges(params)
        return cls(int(bits), float(v_fs if v_fs is not None else vr), float(i_fs if i_fs is not None else ir))

    def _q(self, v, fs):
        lsb = 2.0 * fs / 2 ** self.bits
        n = min(max(round(v / lsb), -2 ** (self.bits - 1)), 2 ** (self.bits - 1) - 1)
        return n * lsb

    def _pair(self, a_, b_, fs):
        pa = a_
        pb = -0.5 * a_ + 0.5 * SQ3 * b_
        pc = -0.5 * a_ - 0.5 * SQ3 * b_
        qa, qb, qc = self._q(pa, fs), self._q(pb, fs), self._q(pc, fs)
        return (2.0 / 3.0) * (qa - 0.5 * qb - 0.5 * qc), (qb - qc) / SQ3

    def __call__(self, x):
        y = np.array(x, dtype=float)
        y[0], y[1] = self._pair(y[0], y[1], self.i_fs)
        y[2], y[3] = self._pair(y[2], y[3], self.v_fs)
        y[4], y[5] = self._pair(y[4], y[5], self.i_fs)
        return y

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Realism:
    """The realism options of a SIL run (all off by default)."""
    adc_bits: int | None = None
    adc_v_fs: float | None = None       # default +-Vdc
    adc_i_fs: float | None = None       # default +-4 Vdc sqrt(C/L)
    delay: bool = False                 # decisions applied one sample late (simulate computation_delay)
    model_L: float | None = None        # the MPC controllers believe this L [H] ...
    model_C: float | None = None        # ... and this C [F]

    def __post_init__(self) -> None:
        for name, v, field in (("--model-L", self.model_L, "L"), ("--model-C", self.model_C, "C")):
            lo, hi, _open, unit = PARAM_RANGES[field]          # the plant's own L and C ranges
            if v is not None and not (math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"{name} must be in [{lo:g}, {hi:g}] {unit} (the plant's range), got {v:g}")
        if self.adc_bits is None and (self.adc_v_fs is not None or self.adc_i_fs is not None):
            raise ConfigError("ADC full-scale options need --adc-bits")
        if self.adc_bits is not None:
            ADC(self.adc_bits, 1.0 if self.adc_v_fs is None else self.adc_v_fs,
                1.0 if self.adc_i_fs is None else self.adc_i_fs)        # validates

    def adc(self, params: SystemParams) -> ADC | None:
        if self.adc_bits is None:
            return None
        return ADC.for_params(params, self.adc_bits, self.adc_v_fs, self.adc_i_fs)

    @property
    def mismatch(self) -> dict | None:
        if self.model_L is None and self.model_C is None:
            return None
        return {"L": self.model_L, "C": self.model_C}

    def to_dict(self) -> dict:
        return asdict(self)


def _measure(adc):
    if adc is None or callable(adc):
        return adc
    raise ConfigError(f"adc must be None, an ADC or a callable, got {adc!r}")
