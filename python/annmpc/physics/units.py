"""Numbers as users type them (SI prefixes) and as reports print them, and the range check every
parameter goes through."""
from __future__ import annotations

import math
import re
import unicodedata

from ..errors import ConfigError


def check_range(name: str, value: float, lo: float, hi: float, *, lo_open: bool = True,
                unit: str = "") -> float:
    """``value`` as a float, or a ConfigError naming ``name`` and the accepted range."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    bad_lo = v <= lo if lo_open else v < lo
    if bad_lo or v > hi:
        left = "(" if lo_open else "["
        raise ConfigError(f"{name} = {_show(v, unit)} is outside the accepted range "
                          f"{left}{_show(lo, unit)}, {_show(hi, unit)}]")
    return v


def check_ranges(obj, ranges: dict) -> None:
    """Every field of ``obj`` named in ``ranges`` (name -> (lo, hi, lo_open, unit)) through
    :func:`check_range`: the parameter tables of SystemParams and of the load specs."""
    for name, (lo, hi, lo_open, unit) in ranges.items():
        check_range(name, getattr(obj, name), lo, hi, lo_open=lo_open, unit=unit)


def _show(v: float, unit: str) -> str:
    """A value with its unit for a message: SI-prefixed when there is a unit (25 us, 2 mH)."""
    return fmt_si(v, unit) if unit else f"{v:g}"


# (the text is NFKC-normalised first: the micro sign is read as Greek mu, the ohm sign as omega)
# (prefix -> power of ten: the number is read with the power added to its exponent, so '30u' is
# the float nearest 30e-6, as '30e-6' is; 30 * 1e-6 would be one unit in the last place off)
_SI = {"p": -12, "n": -9, "u": -6, "\u03bc": -6, "m": -3, "": 0, "k": 3, "M": 6,
       "meg": 6, "Meg": 6, "MEG": 6, "G": 9}
SI_PREFIXES = "p, n, u, m, k, M or meg, G"
# How a unit may be written after the number and its prefix (any other unit: its symbol alone).
_UNIT_SPELLINGS = {"ohm": ("ohm", "Ohm", "\u03a9"), "V^2": ("V^2", "V2")}
_NUMBER_RE = re.compile(r"\s*([-+]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|nan|inf))", re.IGNORECASE)


def _scaled(num: str, power: int) -> float:
    """float(num) x 10^power, rounded once (the power joins the number's own exponent)."""
    mantissa, _, exp = num.lower().partition("e")
    return float(f"{mantissa}e{int(exp or 0) + power}")


def parse_si(text, unit: str = "", what: str = "") -> float:
    """A number as users type it: '25u', '2.5m', '3k', '1e-3', '10M' or '10meg' (mega, as SPICE's
    meg; m is milli), optionally followed by ``unit``, the quantity's own symbol: '25us' for a
    time (unit 's'), '40uF' for a capacitance, '10kohm' or '10k\u03a9' for a resistance. Anything
    else (another unit, stray letters) is a one-line ConfigError naming ``what`` and the form."""
    s = unicodedata.normalize("NFKC", str(text))
    m = _NUMBER_RE.match(s)
    if m:
        num, rest = m.group(1), s[m.end():].strip()
        if num.lower().lstrip("+-") in ("nan", "inf"):
            if not rest:
                return float(num)
        else:
            for spelling in _UNIT_SPELLINGS.get(unit, (unit,)) if unit else ():
                prefix = rest[:-len(spelling)].rstrip()
                if rest.endswith(spelling) and prefix in _SI:
                    return _scaled(num, _SI[prefix])
            if rest in _SI:
                return _scaled(num, _SI[rest])
    spelled = "/".join(_UNIT_SPELLINGS.get(unit, (unit,)))
    raise ConfigError(f"{what + ': ' if what else ''}cannot read {text!r}: expected a number, an optional SI prefix "
                      f"({SI_PREFIXES}) and " + (f"optionally the unit {spelled}" if unit else "no unit")
                      + f" (e.g. 25u, 2.5m, 3k, 1e-3{f' or 25u{unit}' if unit else ''})")


def fmt_si(value: float, unit: str = "") -> str:
    if value == 0 or not math.isfinite(value):
        return f"{value:g} {unit}".strip()
    for p, s in (("G", 1e9), ("M", 1e6), ("k", 1e3), ("", 1.0), ("m", 1e-3), ("u", 1e-6), ("n", 1e-9),
                 ("p", 1e-12)):
        if abs(value) >= s * 0.9999:
            return f"{value / s:g} {p}{unit}".strip()
    return f"{value:g} {unit}".strip()
