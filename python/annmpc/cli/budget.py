"""``annmpc budget``: op counts, memory and C28x cycle estimates of the generated controllers
against the 25-40 us sampling period -> report.md, budget.json and budget.png (``--out``)."""
from __future__ import annotations

import json
from pathlib import Path

from ..fileio import jsonable
from .common import DEFAULT_FIRMWARE, UsageError, add_firmware_arg

DEFAULT_OUT = Path("build") / "budget"
OUTPUT_FILES = ("budget.json", "report.md", "budget.png")


def register(sub) -> None:
    b = sub.add_parser("budget", help="op counts, memory and C28x cycle estimates vs Ts",
                       description="Per controller of the generated firmware: operation counts (checked against an "
                                   "instrumented host build), TMS320F28335 cycle estimates [best, worst] from the "
                                   "cost model with code in RAM and in flash, share of Ts = 25..40 us, flash/RAM/"
                                   "stack bytes, FS-MPC horizon 1-3 beside the ANN, instructions executed on an "
                                   "emulated Cortex-M4F, and the cost model's calibration against TI kernels. "
                                   "Writes report.md, budget.json and budget.png.")
    add_firmware_arg(b, "folder with manifest.json", type=Path, default=DEFAULT_FIRMWARE)
    b.add_argument("--out", type=Path, metavar="DIR",
                   help=f"output folder (default {DEFAULT_OUT} for the default firmware, {DEFAULT_OUT}/NAME-HASH for "
                        f"--firmware .../NAME, HASH from its absolute path, so one firmware's report does not "
                        f"replace another's)")
    b.add_argument("--target", default="f28335", help="cost model: a name in codegen/targets/ or a .toml path")
    b.add_argument("--measured", type=Path, metavar="FILE.json",
                   help="cycles measured on the target (the self-test's JSON: `annmpc selftest --targets pil "
                        "--port PORT --out FILE.json`) beside the estimates, with the cost model's error")
    b.add_argument("--json", action="store_true", help="print the budget as JSON on stdout")
    b.add_argument("--no-m4", dest="m4", action="store_false", help="skip the Cortex-M4 emulation and cross builds")
    b.add_argument("--no-measure", dest="measure", action="store_false",
                   help="skip the instrumented host build (op counts are then not checked)")
    b.set_defaults(func=cmd_budget)


def default_out(firmware) -> Path:
    """Where the report goes without --out: build/budget for the default firmware folder, else
    build/budget/NAME-HASH, NAME the folder's and HASH 8 hex digits of its absolute path (two
    folders of one name elsewhere do not share a report)."""
    import hashlib
    fw = Path(firmware).resolve()
    if fw == DEFAULT_FIRMWARE.resolve():
        return DEFAULT_OUT
    return DEFAULT_OUT / f"{fw.name or 'root'}-{hashlib.sha256(str(fw).encode()).hexdigest()[:8]}"


def cmd_budget(a) -> int:
    from ..fileio import check_out_dir, check_out_file, write_json, write_text
    from ..report import budget
    from ..report import measured as meas
    from ..report.budget_report import chart, check_mark, label, render_markdown
    out = check_out_dir(a.out if a.out is not None else default_out(a.firmware),
                        "--out" if a.out is not None else "the default --out (relative to this directory)")
    inputs = [("--measured", a.measured), ("--target", budget.target_path(a.target))]
    for name in OUTPUT_FILES:
        check_out_file(out / name, inputs=inputs)
    budget.load_target(a.target)                 # a bad cost model fails before the work, naming the field
    from ..verify.cbuild import read_manifest
    read_manifest(a.firmware, check_files=False)  # a missing folder, a file, a bad manifest: one line, before the work
    measured = meas.load_measured(a.measured) if a.measured else None        # a bad file fails before the work
    data = jsonable(budget.collect(a.firmware, target=a.target, measure=a.measure, m4=a.m4))
    if measured is not None:
        meas.merge_measured(data, measured, str(a.measured), data["manifest"]["firmware_sha256"])
    report = render_markdown(data) + meas.measured_markdown(data)    # everything formatted before a file is replaced
    chart(data, out / "budget.png")
    write_text(out / "report.md", report)
    write_json(out / "budget.json", data)
    if a.json:
        print(json.dumps(data, indent=2))
        return 0
    g = data["goal"]
    print(f"{data['target']['cpu']}: cycle ESTIMATES per control step (cost model {Path(data['target']['cost_model']).name}); "
          f"goal worst <= {g['limit_cycles']:,} cycles ({100 * g['fraction']:.0f} % of {g['period_us']:g} us; "
          f"the 16-bit ANN {g['q16_ann_limit_cycles']:,}, {100 * g['q16_ann_fraction']:.0f} %)")
    ts_us = 1e6 * float(data["manifest"]["plant"]["Ts"])
    own = abs(ts_us - g["period_us"]) > 1e-9           # the firmware's own period, beside the goal's
    print(f"  code and tables in RAM (ramfuncs); the firmware's Ts = {ts_us:g} us"
          + ("" if not own else " (its share in the last column)"))
    for r in data["controllers"]:
        e = r["estimate"]
        ok = ("meets" if e["goal"]["meets"] else "MISSES") + f" goal {e['goal']['limit_cycles']:,}"
        extra = "" if r["variant"] == "default" else "  (comparison: not in this firmware)"
        share = f"  {100 * e['us']['ram']['worst'] / ts_us:5.1f} % of Ts" if own else ""
        print(f"  {label(r):<22} best {e['ram']['best']:>7,.0f}  worst {e['ram']['worst']:>7,.0f} cycles  "
              f"{e['us']['ram']['worst']:6.2f} us = {e['periods'][0]['ram']['percent_worst']:6.1f} % of 25 us  "
              f"[{ok}]{check_mark(r)}{share}{extra}")
        if r.get("measured"):
            m = r["measured"]
            print(f"  {'':<22} measured {m['cycles_max']:>7,} cycles max on {m['target']}: cost model error "
                  f"{m['error_percent']['mean']:+.1f} % (mean), {m['error_percent']['worst']:+.1f} % (worst)"
                  + ("" if m["selftest_passed"] else f"; SELF-TEST FAILED ({m['mismatches']} mismatches)"))
    flash = max((r for r in data["controllers"] if r["variant"] == "default"),
                key=lambda r: r["estimate"]["us"]["flash"]["worst"])
    fe = flash["estimate"]
    print(f"  from flash instead (code not copied to RAM): worst up to {fe['flash']['worst']:,.0f} cycles, "
          f"{100 * fe['us']['flash']['worst'] / ts_us:.0f} % of Ts ({label(flash)}): report.md, column flash")
    for o in (data.get("measured") or {}).get("not_compared", []):
        print(f"  measured {o['controller']} on {o['target']} not compared: {o['reason']}")
    print(f"wrote {out / 'report.md'}, {out / 'budget.json'}, {out / 'budget.png'}")
    return 0
