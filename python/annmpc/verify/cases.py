"""The operating points a SIL run can name: Table III (S1..S50), the training runs (T1..T70) and
an RL case. Imports nothing heavy, so the command line can show the defaults cheaply."""
from __future__ import annotations

from ..errors import ConfigError
from ..physics.conditions import Condition, get_condition, parse_case_list
from ..physics.loads import RL
from ..physics.params import SystemParams

DEFAULT_CASES = ("S1", "S20", "RL", "S33")


def rl_case() -> Condition:
    """RL load 100 ohm + 10 mH at the paper's Table II plant (Vdc 500 V, C 40 uF, L 2 mH, Ts 30 us)."""
    return Condition("RL", SystemParams(), RL(100.0, 10e-3), 0.14)


# the names a case may have (get_case, parse_cases; `simulate --case`, `sil --cases`)
CASE_NAMES = "S1..S50 (Table III), T1..T70 (training) or RL (100 ohm + 10 mH on the Table II plant)"


def get_case(name: str) -> Condition:
    if name.strip().upper() == "RL":
        return rl_case()
    try:
        return get_condition(name)
    except ConfigError:
        raise ConfigError(f"unknown case {name!r}: expected {CASE_NAMES}") from None


def parse_cases(text: str) -> list:
    """'S1,S20,RL' or ranges 'S1-S10' (conditions.parse_case_list, plus the RL case)."""
    out = []
    for item in (s.strip() for s in str(text).split(",")):
        if "-" in item or item.lower() == "all":          # a range of S or T cases
            out.extend(get_condition(n) for n in parse_case_list(item))
        elif item:
            out.append(get_case(item))
    if not out:
        raise ConfigError("no cases given")
    return out


# ------------------------------------------------------------------ loads on the firmware's own plant
LOAD_SYNTAX = "R=10, open, rl=100,10m (R, L), rectifier=60,300u (R_nl, C_nl)"


def parse_loads(text: str, params: SystemParams, t_end: float = 0.14) -> list:
    """'R=10;open;rl=100,10m;rectifier=60,300u' (';' or spaces between items, since rl and
    rectifier take a comma-separated pair) -> conditions on ``params``, named by the item."""
    from ..physics.loads import OpenCircuit, Rectifier, Resistive
    from ..physics.units import parse_si
    items = [s for s in str(text).replace(";", " ").split() if s]
    if not items:
        raise ConfigError(f"no loads given (items such as {LOAD_SYNTAX})")
    out = []
    for item in items:
        key, _, val = item.partition("=")
        cls = {"open": OpenCircuit, "r": Resistive, "rl": RL, "rectifier": Rectifier,
               "rect": Rectifier}.get(key.strip().lower())
        vals = [v for v in val.split(",") if v.strip()]
        names = list(cls.RANGES)[:2] if cls else []         # the values LOAD_SYNTAX gives each kind
        try:
            if cls is None or len(vals) != len(names):
                raise ConfigError(f"expected one of {LOAD_SYNTAX}")
            load = cls(*(parse_si(v, cls.RANGES[n][3], n) for v, n in zip(vals, names)))
        except ConfigError as e:
            raise ConfigError(f"--loads item {item!r}: {e}") from None
        out.append(Condition(item, params, load, t_end))
    if len({c.name for c in out}) != len(out):
        raise ConfigError("--loads lists the same load twice")
    return out


def envelope_loads(rated_R: float, omega: float) -> str:
    """The default --loads of a hardware firmware: across its training envelope (learn.hardware:
    no load, rated and light resistive loads, RL at its power factor, a diode bridge), at the
    rated reference; ``omega`` the plant's fundamental [rad/s]."""
    import math

    from ..learn.hardware import RL_PF
    x = math.tan(math.acos(RL_PF)) * rated_R / omega
    return (f"open R={rated_R:g} R={3 * rated_R:g} R={30 * rated_R:g} rl={rated_R:g},{x:.4g} "
            f"rectifier={4 * rated_R:g},300u")
