"""Measured cycles beside the budget's estimates: ``annmpc budget --measured FILE.json``.

FILE.json is the self-test's report (schema ``annmpc.selftest/1``, what ``annmpc selftest
--json`` / ``--out`` writes; on a board: ``annmpc selftest --targets pil --port PORT``, whose
target is "pil:" and the name the PIL target reports, "pil:f28335" for the SCI-A build; a file
written before 25 Dec 2026 says "f28335"). Its ``results`` rows
hold, per controller and target, the ``steps`` run, the ``mismatches`` against the golden
vectors, the ``unit`` of the cycle hook (``cycles``, ``ns``, ``instructions``, ``ticks``) and
``per_step`` {min, mean, max}. Only rows of the budget's own target measured in ``cycles`` can be
compared with the cost model; the comparison is with the *step* estimate (ISR entry/exit not
included, code and tables in RAM), against the measured maximum, since the estimate is of the
worst-case path: error = (estimate - measured max) / measured max, for the best, mean and worst
columns, and whether the measurement lies within [best, worst].
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from ..errors import ConfigError

SCHEMA = "annmpc.selftest/1"
UNITS = ("cycles", "ns", "instructions", "ticks", "none")


def load_measured(path) -> dict:
    """The measurement file, validated (a malformed file is a one-line ConfigError)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"--measured: {p} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"--measured: cannot read {p}: {e}") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"--measured: {p} is not valid JSON (line {e.lineno}: {e.msg})") from None
    if not isinstance(d, dict) or d.get("schema") != SCHEMA:
        raise ConfigError(f"--measured: {p} is not a self-test report (schema {SCHEMA!r} expected; "
                          f"write one with `annmpc selftest --out FILE.json`)")
    rows = d.get("results")
    if not isinstance(rows, list) or not rows:
        raise ConfigError(f"--measured: {p} has no results")
    seen = {}                                   # (controller, target) -> its row
    for i, r in enumerate(rows):
        where = f"--measured: {p} results[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{where} is not an object")
        for k in ("controller", "target", "unit"):
            if not isinstance(r.get(k), str) or not r[k]:
                raise ConfigError(f"{where}: {k!r} must be a non-empty string")
        if r["unit"] not in UNITS:
            raise ConfigError(f"{where}: unknown unit {r['unit']!r} (have: {', '.join(UNITS)})")
        for k in ("steps", "mismatches"):
            if not _count(r.get(k)):
                raise ConfigError(f"{where}: {k!r} must be a non-negative integer")
        s = r.get("per_step")
        if not isinstance(s, dict):
            raise ConfigError(f"{where}: 'per_step' must be an object with min, mean, max")
        for k in ("min", "max"):
            if not _count(s.get(k)):
                raise ConfigError(f"{where}: per_step.{k} must be a non-negative integer")
        m = s.get("mean")
        if m is not None and not (isinstance(m, (int, float)) and not isinstance(m, bool) and math.isfinite(m)
                                  and m >= 0):
            raise ConfigError(f"{where}: per_step.mean must be a non-negative number or null")
        if r["steps"] and not s["min"] <= s["max"]:
            raise ConfigError(f"{where}: per_step.min > per_step.max")
        if r["steps"] and m is not None and not s["min"] <= m <= s["max"]:
            raise ConfigError(f"{where}: per_step.mean {m:g} lies outside [min, max] = [{s['min']}, {s['max']}]")
        if r["steps"] and r["unit"] == "cycles" and s["max"] == 0:
            raise ConfigError(f"{where}: per_step.max is 0 cycles, which no step takes (is the cycle hook counting?)")
        key = (r["controller"], r["target"].lower())
        if key in seen:
            raise ConfigError(f"{where} measures {r['controller']} on {r['target']} again (results[{seen[key]}]): "
                              "keep one row per controller and target")
        seen[key] = i
    return d


def device(target: str) -> str:
    """The device a row was measured on: its target without the ``pil:`` of a PIL link
    (selftest's ``pil:f28335`` since 25 Dec 2026, ``f28335`` before), lower case."""
    return str(target).lower().removeprefix("pil:")


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def merge_measured(data: dict, measured: dict, source: str = "", firmware_sha256: str | None = None) -> dict:
    """Put the measurements of ``measured`` (load_measured) beside the estimates of the budget
    ``data`` (report.budget.collect): ``row["measured"]`` for each comparable controller and
    ``data["measured"]`` with the summary and the rows that could not be compared (and why)."""
    target = str(data["target"]["name"]).lower()
    by_name = {r["name"]: r for r in data["controllers"] if r["variant"] == "default"}
    want = firmware_sha256
    compared, other = [], []
    for m in measured["results"]:
        r = by_name.get(m["controller"])
        why = None
        if r is None:
            why = "not a controller of this firmware"
        elif device(m["target"]) != target:                  # a board's rows: pil:<its name>
            why = f"measured on {m['target']} ({m['unit']}), not the budget's target {target}"
        elif m["unit"] != "cycles":
            why = f"unit {m['unit']}, not CPU cycles"
        elif not m["steps"]:
            why = "not run (steps = 0)"
        elif m["controller"] in compared:               # e.g. 'f28335' (older files) beside 'pil:f28335'
            why = f"a second measurement on the budget's target (the first row of {m['controller']} is compared)"
        if why:
            other.append({"controller": m["controller"], "target": m["target"], "reason": why})
            continue
        step = r["estimate"]["step"]
        meas = m["per_step"]["max"]
        err = {k: (100.0 * (step[k] - meas) / meas if meas else None) for k in ("best", "mean", "worst")}
        r["measured"] = {"target": m["target"], "cycles_max": meas, "cycles_mean": m["per_step"]["mean"],
                         "cycles_min": m["per_step"]["min"], "steps": m["steps"], "mismatches": m["mismatches"],
                         "estimate_step": dict(step), "error_percent": err,
                         "within_best_worst": step["best"] <= meas <= step["worst"],
                         "selftest_passed": m["mismatches"] == 0}
        compared.append(m["controller"])
    data["measured"] = {"file": source, "firmware_sha256": measured.get("firmware_sha256"),
                        "same_firmware": (None if not want else measured.get("firmware_sha256") == want),
                        "compared": compared, "not_compared": other}
    return data


def measured_markdown(data: dict) -> str:
    """The report.md section of the measurements (empty without ``--measured``)."""
    meas = data.get("measured")
    if not meas:
        return ""
    L = ["", "## Measured on the target (`--measured`)", "",
         f"From `{meas['file']}`" + ("" if meas["same_firmware"] is not False else
                                     " -- **measured on another firmware** (sha256 differs): the comparison "
                                     "is of different code") + ". Compared: the step estimate (ISR entry/exit "
         "not included, RAM) against the measured maximum over the golden vectors; error = (estimate - "
         "measured) / measured.", "",
         "| controller | measured max | mean | estimate best / mean / worst | error best / mean / worst | "
         "within [best, worst] | self-test |", "|---|---|---|---|---|---|---|"]
    for r in data["controllers"]:
        m = r.get("measured")
        if not m:
            continue
        e, er = m["estimate_step"], m["error_percent"]
        st = "passed" if m["selftest_passed"] else f"FAILED ({m['mismatches']} mismatches)"
        L.append(f"| {r['name']} | {m['cycles_max']:,} | {m['cycles_mean'] or 0:,.0f} | {e['best']:,.0f} / "
                 f"{e['mean']:,.0f} / {e['worst']:,.0f} | {er['best']:+.1f} / {er['mean']:+.1f} / {er['worst']:+.1f} % | "
                 f"{'yes' if m['within_best_worst'] else 'no'} | {st} |")
    if not meas["compared"]:
        L.append("| (none comparable) | | | | | | |")
    for o in meas["not_compared"]:
        L.append(f"- not compared: {o['controller']} on {o['target']}: {o['reason']}")
    return "\n".join(L) + "\n"
