"""The paper's operating conditions as data: the 70 training runs (T1..T70) and the 50 unseen test
cases of Table III (S1..S50), addressable by name.

Training conditions come from the published dataset's own table (reference/README.md); the
labels there confirm Ts, L, C, Vdc. Test cases are Table III of the paper, including the published
THD figures (kept only to print beside ours, never used as targets).

User condition files (TOML or JSON lists of {name, params, load, t_end}) are read and validated
here too (:func:`load_conditions_file`), for datasets and sweeps alike.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from ..errors import ConfigError
from ..fileio import read_input
from .loads import Load, OpenCircuit, Rectifier, Resistive, load_from_dict, load_to_dict, load_type
from .params import RANGES, SystemParams
from .units import parse_si


@dataclass(frozen=True)
class Condition:
    name: str
    params: SystemParams
    load: Load
    t_end: float                       # simulated time [s]
    paper_thd_ann60: Optional[float] = None   # Table III, % (test cases only)
    paper_thd_ann70: Optional[float] = None
    paper_thd_mpc: Optional[float] = None
    paper_tss_mpc: Optional[float] = None     # s, S1..S10 only
    steps: tuple = ()                  # load steps: ((t [s], Load), ...) during the run


# --- training runs: blocks of ten resistive runs, then ten diode-bridge runs -----------------
_TRAIN_R = (1, 3, 5, 7, 10, 15, 20, 25, 30, 35)
#                (Ts [us], L [mH], C [uF], Vdc, Vref, cycles)
_TRAIN_BLOCKS = ((10, 3.5, 50, 500, 200, 3),
                 (20, 3.5, 50, 500, 200, 4),
                 (30, 3.5, 50, 500, 200, 5),
                 (33, 2.4, 40, 520, 150, 5),
                 (35, 3.5, 50, 500, 200, 5),
                 (40, 3.5, 50, 500, 200, 5))
_TRAIN_RECT = ((60, 3000), (30, 3000), (10, 3000), (200, 3000), (100, 3000),
               (900, 3000), (1000, 100), (60, 100), (100, 500), (100, 1000))
_TRAIN_RECT_PLANT = (33, 3.5, 40, 500, 200, 5)
# Known quirk of the published files: sample 51 holds 0.11 s instead of 5 cycles.
_TRAIN_T_END_OVERRIDE = {51: 0.11}


def _params(ts_us, l_mh, c_uf, vdc, vref, rotation) -> SystemParams:
    return SystemParams(Vdc=float(vdc), L=l_mh / 1e3, C=c_uf / 1e6, Ts=ts_us / 1e6,
                        Vref=float(vref), f=50.0, rotation=rotation)


def _training() -> dict:
    out = {}
    n = 1
    for ts, l, c, vdc, vref, cyc in _TRAIN_BLOCKS:
        for R in _TRAIN_R:
            p = _params(ts, l, c, vdc, vref, "paper")
            out[f"T{n}"] = Condition(f"T{n}", p, Resistive(float(R)),
                                     _TRAIN_T_END_OVERRIDE.get(n, cyc / 50.0))
            n += 1
    ts, l, c, vdc, vref, cyc = _TRAIN_RECT_PLANT
    for rnl, cnl in _TRAIN_RECT:
        p = _params(ts, l, c, vdc, vref, "paper")
        out[f"T{n}"] = Condition(f"T{n}", p, Rectifier(float(rnl), cnl / 1e6), cyc / 50.0)
        n += 1
    return out


# --- Table III: (R or None for open circuit, Ts us, L mH, C uF, Vdc, Vref, ANN60, ANN70, MPC, tss ms)
_OC = None
_TABLE3_R = (
    (10, 25, 2.5, 50, 550, 250, 0.49, 0.52, 1.16, 2),
    (30, 25, 2.5, 50, 520, 200, 0.55, 0.57, 1.46, 5),
    (50, 25, 2.5, 50, 500, 250, 0.65, 0.68, 1.59, 5),
    (80, 25, 2.5, 50, 500, 150, 0.66, 0.70, 1.58, 10),
    (300, 25, 2.0, 50, 450, 200, 0.63, 0.65, 2.32, 20),
    (500, 25, 2.0, 40, 550, 250, 0.95, 1.06, 2.84, 35),
    (1e3, 25, 3.5, 40, 520, 200, 0.72, 0.70, 1.51, 35),
    (2e6, 25, 4.0, 40, 500, 150, 0.76, 0.84, 1.31, 30),
    (10e6, 25, 2.0, 40, 500, 200, 0.99, 0.98, 2.61, 10),
    (_OC, 25, 3.5, 40, 450, 150, 0.79, 0.83, 1.15, 30),
    (15, 30, 2.5, 50, 550, 250, 0.72, 0.74, 1.75, None),
    (40, 30, 2.5, 50, 520, 200, 0.86, 0.83, 2.04, None),
    (100, 30, 2.5, 50, 500, 250, 0.88, 1.12, 2.36, None),
    (200, 30, 2.5, 50, 500, 150, 0.98, 0.95, 2.40, None),
    (300, 30, 2.0, 50, 450, 200, 0.96, 0.99, 3.33, None),
    (500, 30, 2.0, 40, 500, 200, 1.58, 1.82, 3.49, None),
    (2e3, 30, 3.5, 40, 520, 200, 1.15, 1.09, 2.36, None),
    (1e6, 30, 4.0, 40, 500, 150, 1.20, 1.27, 1.88, None),
    (5e6, 30, 2.0, 40, 500, 200, 1.61, 1.62, 3.91, None),
    (_OC, 30, 2.0, 40, 450, 250, 2.25, 2.25, 5.34, None),
    (20, 35, 2.5, 50, 550, 250, 1.11, 1.21, 2.67, None),
    (100, 35, 2.0, 50, 520, 200, 1.66, 1.66, 3.85, None),
    (250, 35, 3.5, 40, 500, 150, 2.10, 2.33, 2.92, None),
    (400, 40, 2.5, 50, 500, 200, 2.27, 2.48, 4.11, None),
    (500, 40, 4.0, 45, 450, 200, 1.50, 1.89, 2.91, None),
    (400, 40, 2.5, 40, 500, 200, 5.40, 4.87, 4.42, None),
    (3e3, 35, 2.0, 40, 550, 200, 4.23, 4.30, 4.19, None),
    (3e3, 40, 2.0, 40, 500, 150, 8.44, 8.87, 5.63, None),
    (1e6, 35, 3.0, 35, 500, 200, 4.66, 4.81, 3.61, None),
    (_OC, 40, 3.5, 40, 450, 150, 5.39, 5.15, 3.70, None),
)
# (R_nl ohm, C_nl uF, Ts us, L mH, C uF, Vdc, Vref, ANN60, ANN70, MPC)
_TABLE3_RECT = (
    (10, 3000, 25, 2.4, 50, 520, 200, 3.97, 3.97, 7.44),
    (30, 3000, 25, 3.5, 50, 500, 200, 1.99, 2.10, 3.80),
    (60, 3000, 25, 2.0, 50, 500, 250, 1.97, 1.98, 2.76),
    (1e3, 3000, 25, 2.4, 40, 550, 150, 0.97, 0.94, 2.11),
    (1e3, 200, 25, 3.5, 35, 520, 200, 0.80, 0.90, 1.40),
    (60, 100, 25, 4.0, 40, 450, 150, 1.36, 1.30, 1.64),
    (100, 1000, 25, 2.5, 30, 520, 250, 2.22, 2.47, 2.98),
    (20, 2000, 33, 3.0, 50, 520, 200, 2.94, 3.10, 4.57),
    (30, 2000, 33, 3.5, 40, 500, 200, 3.77, 3.32, 3.69),
    (60, 2000, 33, 2.0, 50, 500, 250, 3.15, 3.31, 4.08),
    (2e3, 3000, 33, 2.4, 40, 550, 150, 2.90, 2.89, 3.65),
    (2e3, 200, 33, 3.5, 35, 520, 200, 2.22, 2.19, 2.55),
    (60, 100, 33, 4.0, 40, 450, 150, 1.69, 1.74, 1.97),
    (80, 1000, 33, 4.0, 35, 520, 250, 3.47, 3.60, 3.66),
    (100, 3000, 40, 3.5, 50, 500, 200, 2.04, 2.22, 2.92),
    (900, 3000, 40, 3.0, 40, 520, 250, 4.32, 4.30, 4.65),
    (100, 1000, 40, 4.0, 50, 450, 200, 2.73, 2.70, 2.84),
    (100, 5000, 40, 4.0, 45, 520, 250, 3.71, 3.79, 3.63),
    (1e3, 3000, 40, 2.5, 35, 500, 150, 22.23, 21.50, 5.78),
    (1e3, 3000, 40, 2.5, 50, 500, 150, 2.41, 2.30, 4.76),
)
TEST_T_END = 0.14  # long enough for the 0.07 s + 2-cycle THD window and settling


def _tests(rotation: str = "positive") -> dict:
    out = {}
    for i, (R, ts, l, c, vdc, vref, a60, a70, mpc, tss) in enumerate(_TABLE3_R, start=1):
        load = OpenCircuit() if R is None else Resistive(float(R))
        out[f"S{i}"] = Condition(f"S{i}", _params(ts, l, c, vdc, vref, rotation), load, TEST_T_END,
                                 a60, a70, mpc, None if tss is None else tss * 1e-3)
    for i, (rnl, cnl, ts, l, c, vdc, vref, a60, a70, mpc) in enumerate(_TABLE3_RECT, start=31):
        out[f"S{i}"] = Condition(f"S{i}", _params(ts, l, c, vdc, vref, rotation),
                                 Rectifier(float(rnl), cnl / 1e6), TEST_T_END, a60, a70, mpc)
    return out


TRAINING: dict = _training()
TEST_CASES: dict = _tests()
TRAINING_60 = tuple(f"T{i}" for i in range(1, 61))
TRAINING_70 = tuple(f"T{i}" for i in range(1, 71))


def get_condition(name: str) -> Condition:
    """Look up ``T1..T70`` or ``S1..S50`` (case-insensitive)."""
    key = name.strip().upper()
    c = TRAINING.get(key) or TEST_CASES.get(key)
    if c is None:
        raise ConfigError(f"unknown case {name!r}: expected T1..T70 (training) or S1..S50 (Table III)")
    return c


def parse_case_list(text: str) -> list:
    """'S1,S20' or 'S1-S10' or 'all' -> list of condition names."""
    text = text.strip()
    if text.lower() == "all":
        return list(TEST_CASES)
    names = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = (x.strip().upper() for x in part.split("-", 1))
            if not (a[:1] == b[:1] and a[:1] in "ST" and a[1:].isdigit() and b[1:].isdigit()):
                raise ConfigError(f"bad case range {part!r}: use e.g. S1-S10")
            for i in range(int(a[1:]), int(b[1:]) + 1):
                names.append(get_condition(f"{a[0]}{i}").name)
        else:
            names.append(get_condition(part).name)
    if not names:
        raise ConfigError("empty case list")
    return names


T_END_MAX = 10.0        # longest run a condition may ask for [s]


# ----------------------------------------------------------------------------- conditions as data
_PARAM_FIELDS = ("Vdc", "L", "C", "Ts", "Vref", "f", "rotation", "R_f")
_ENTRY_FIELDS = ("name", "params", "load", "t_end", "steps")


def condition_to_dict(c: Condition) -> dict:
    d = {"name": c.name, "params": c.params.to_dict(), "load": load_to_dict(c.load), "t_end": c.t_end}
    if c.steps:
        d["steps"] = [{"t": t, "load": load_to_dict(ld)} for t, ld in c.steps]
    return d


def _number(v, what: str, unit: str) -> float:
    """A number of the file: a TOML/JSON number, or a string as on the command line ('25u', '25us')
    with ``unit`` the only unit it may carry."""
    if isinstance(v, bool):
        raise ConfigError(f"{what} must be a number, got {v!r}")
    if isinstance(v, str):
        return parse_si(v, unit, what)
    if isinstance(v, (int, float)):
        return float(v)
    raise ConfigError(f"{what} must be a number, got {v!r}")


def condition_from_dict(d, where: str = "condition", *, default_rotation: str | None = None) -> Condition:
    """Validate one entry {name, params: {SystemParams fields}, load: {kind, ...}, t_end} and
    optionally steps: [{t, load}, ...] (the load switched during the run).

    Numbers may be given as SI strings ("25u"). Every problem is a one-line ConfigError that
    names the entry."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a table/object, got {type(d).__name__}")
    unknown = sorted(set(d) - set(_ENTRY_FIELDS))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (expected {', '.join(_ENTRY_FIELDS)})")
    name = d.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{where}: needs a non-empty string 'name'")
    where = f"{where} ({name})"
    for key in ("load", "t_end"):
        if key not in d:
            raise ConfigError(f"{where}: missing {key!r}")
    params = d.get("params", {})
    if not isinstance(params, dict):
        raise ConfigError(f"{where}: 'params' must be a table/object of {', '.join(_PARAM_FIELDS)}")
    bad = sorted(set(params) - set(_PARAM_FIELDS))
    if bad:
        raise ConfigError(f"{where}: unknown plant parameter(s) {', '.join(bad)} (expected {', '.join(_PARAM_FIELDS)})")
    kw = {} if default_rotation is None else {"rotation": default_rotation}   # when params leave it out
    try:
        for k, v in params.items():
            kw[k] = v if k == "rotation" else _number(v, f"params.{k}", RANGES[k][3])
        p = SystemParams(**kw)
        load = _load(d["load"], "load")
        t_end = _number(d["t_end"], "t_end", "s")
        raw_steps = d.get("steps", [])
        if not isinstance(raw_steps, list):
            raise ConfigError("'steps' must be a list of {t, load}")
        steps = []
        for i, st in enumerate(raw_steps, start=1):
            if not isinstance(st, dict) or set(st) != {"t", "load"}:
                raise ConfigError(f"step {i} must be a table/object with exactly 't' and 'load'")
            steps.append((_number(st["t"], f"step {i} t", "s"), _load(st["load"], f"step {i} load")))
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    if not (math.isfinite(t_end) and 0 < t_end <= T_END_MAX):
        raise ConfigError(f"{where}: t_end = {t_end:g} s is outside (0, {T_END_MAX:g}] s")
    if t_end < 2 * p.Ts:
        raise ConfigError(f"{where}: t_end = {t_end:g} s is shorter than two sampling periods")
    times = [t for t, _ld in steps]
    if any(not (0 < t < t_end) for t in times) or times != sorted(times):
        raise ConfigError(f"{where}: step times must increase and lie inside (0, t_end)")
    return Condition(name.strip(), p, load, t_end, steps=tuple(steps))


def _load(load_d, what: str):
    if not isinstance(load_d, dict):
        raise ConfigError(f"'{what}' must be a table/object with a 'kind', got {load_d!r}")
    units = {k: r[3] for k, r in load_type(load_d.get("kind")).RANGES.items()}
    # a field the kind does not have is left as it is: load_from_dict names it with the accepted ones
    return load_from_dict({k: (_number(v, f"{what}.{k}", units[k]) if k in units else v) for k, v in load_d.items()})


def parse_conditions(obj, where: str = "conditions", *, default_rotation: str | None = None) -> list:
    """A list of entries, or {"conditions": [...]} / TOML ``[[conditions]]`` tables."""
    if isinstance(obj, dict):
        extra = sorted(set(obj) - {"conditions"})
        if "conditions" not in obj or extra:
            raise ConfigError(f"{where}: expected a top-level 'conditions' list"
                              + (f" (unknown key(s) {', '.join(extra)})" if extra else ""))
        obj = obj["conditions"]
    if not isinstance(obj, list) or not obj:
        raise ConfigError(f"{where}: 'conditions' must be a non-empty list")
    out, seen = [], set()
    for i, e in enumerate(obj, start=1):
        c = condition_from_dict(e, f"{where}: condition {i}", default_rotation=default_rotation)
        if c.name in seen:
            raise ConfigError(f"{where}: condition {i}: duplicate name {c.name!r}")
        seen.add(c.name)
        out.append(c)
    return out


def load_conditions_file(path, *, default_rotation: str | None = None) -> list:
    """Read a TOML (``.toml``) or JSON condition list; see :func:`condition_from_dict`.
    ``default_rotation``: the rotation of the entries whose params do not give one (an ANN's
    training rotation; default SystemParams')."""
    path = Path(path)
    raw = read_input(path, "condition file")
    if path.suffix.lower() == ".toml":
        import tomllib
        try:
            obj = tomllib.loads(raw.decode("utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{path} is not valid TOML: {str(e).splitlines()[0]}") from None
    elif path.suffix.lower() == ".json":
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            msg = f"line {e.lineno}: {e.msg}" if isinstance(e, json.JSONDecodeError) else str(e)
            raise ConfigError(f"{path} is not valid JSON ({msg})") from None
    else:
        raise ConfigError(f"condition file {path} must end in .toml or .json")
    return parse_conditions(obj, str(path), default_rotation=default_rotation)


def training_conditions(only: int = 70) -> list:
    if only not in (60, 70):
        raise ConfigError(f"--only must be 60 or 70, got {only}")
    return [TRAINING[n] for n in (TRAINING_60 if only == 60 else TRAINING_70)]
