"""The loads the plant can drive: resistive, open circuit, RL and the diode-bridge rectifier, as
validated specs (their dynamics live in :mod:`annmpc.physics.plant`)."""
from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import ClassVar, Union

from ..errors import ConfigError
from .units import check_ranges, fmt_si


class _Checked:
    """A load spec whose fields are checked against its RANGES: field -> (lo, hi, lo_open, unit)
    (the unit is also the one a typed value may carry, see units.parse_si)."""
    RANGES: ClassVar[dict] = {}

    def __post_init__(self) -> None:
        check_ranges(self, self.RANGES)


@dataclass(frozen=True)
class Resistive(_Checked):
    R: float
    kind: str = field(default="resistive", init=False)
    RANGES: ClassVar[dict] = {"R": (0.0, 1e12, True, "ohm")}


@dataclass(frozen=True)
class OpenCircuit(_Checked):
    kind: str = field(default="open", init=False)


@dataclass(frozen=True)
class RL(_Checked):
    R: float
    L_load: float
    kind: str = field(default="rl", init=False)
    RANGES: ClassVar[dict] = {"R": (0.0, 1e12, False, "ohm"), "L_load": (0.0, 10.0, True, "H")}


# Defaults of the rectifier's AC-side series impedance: the paper's Simulink bridge had none, but an
# ideal bridge fed straight from the filter capacitors has unbounded current spikes. 100 uH and
# 0.1 ohm per phase (a short cable and a small line reactor) keep the model well posed and barely
# load the 2-4 mH filter; both are settable.
RECT_RS_DEFAULT = 0.1
RECT_LS_DEFAULT = 100e-6


@dataclass(frozen=True)
class Rectifier(_Checked):
    """Three-phase diode bridge with R_nl || C_nl on its DC side and R_s + L_s per AC phase."""
    R_nl: float
    C_nl: float
    R_s: float = RECT_RS_DEFAULT
    L_s: float = RECT_LS_DEFAULT
    kind: str = field(default="rectifier", init=False)
    RANGES: ClassVar[dict] = {"R_nl": (0.0, 1e12, True, "ohm"), "C_nl": (0.0, 10.0, True, "F"),
                              "R_s": (0.0, 1e3, False, "ohm"), "L_s": (0.0, 1.0, True, "H")}


Load = Union[Resistive, OpenCircuit, RL, Rectifier]
LOAD_TYPES = {"resistive": Resistive, "open": OpenCircuit, "rl": RL, "rectifier": Rectifier}
LOAD_KINDS = tuple(LOAD_TYPES)


def load_to_dict(load: Load) -> dict:
    return asdict(load)


def load_type(kind):
    """The load class of ``kind`` (its RANGES name its fields and their units), or a ConfigError."""
    if kind not in LOAD_TYPES:
        raise ConfigError(f"unknown load kind {kind!r} (expected one of {', '.join(LOAD_KINDS)})")
    return LOAD_TYPES[kind]


def load_from_dict(d: dict) -> Load:
    d = dict(d)
    kind = d.pop("kind", None)
    cls = load_type(kind)
    takes = f"accepted {kind} load fields: {', '.join(cls.RANGES) or 'none'}"
    unknown = sorted(set(d) - set(cls.RANGES))
    missing = [f.name for f in fields(cls) if f.init and f.default is MISSING and f.name not in d]
    if unknown or missing:
        raise ConfigError(f"bad {kind} load fields: " + "; ".join(
            ([f"unknown field{'s' * (len(unknown) > 1)} {', '.join(unknown)}"] if unknown else [])
            + ([f"missing {', '.join(missing)}"] if missing else [])) + f" ({takes})")
    return cls(**d)


def describe_load(load: Load) -> str:
    if isinstance(load, Resistive):
        return f"R = {fmt_si(load.R, 'ohm')}"
    if isinstance(load, OpenCircuit):
        return "open circuit"
    if isinstance(load, RL):
        return f"R = {fmt_si(load.R, 'ohm')}, L = {fmt_si(load.L_load, 'H')}"
    return (f"diode bridge R_nl = {fmt_si(load.R_nl, 'ohm')}, C_nl = {fmt_si(load.C_nl, 'F')}, "
            f"R_s = {fmt_si(load.R_s, 'ohm')}, L_s = {fmt_si(load.L_s, 'H')}")
