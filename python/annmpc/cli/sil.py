"""``annmpc sil``: the generated C controllers in the loop, in lockstep with their Python
references (see annmpc.verify.sil). Exit status: 0 ok, 1 a hard failure (a fixed-point controller
differs from its bit-exact emulation, or a float32 disagreement is not a near tie), 2 usage."""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from ..errors import ConfigError
from ..fileio import jsonable
from .common import (UsageError, add_firmware_arg, add_pil_link_args, check_pil_link_args, int_in, print_json,
                     si_value)


def _pct(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{100.0 * v:.{digits}f}"


def _num(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, fmt)


def _short(name: str) -> str:
    return name[len("annmpc_"):] if name.startswith("annmpc_") else name


def print_table(report: dict, out=sys.stdout) -> None:
    rows = report["rows"]
    hdr = ("controller", "case", "C src", "steps", "agree ref %", "dis (tie)", "bit-exact", "agree float %",
           "agree exact %", "THD C %", "THD py %", "dTHD %", "+-2se %", "C steps/s")
    table = []
    for r in rows:
        fixed = r["arithmetic"] == "fixed"
        table.append((
            _short(r["controller"]), r["case"], "fw" if r["c_source"] == "firmware" else "regen", str(r["steps"]),
            _pct(r["agree_ref"]), f"{r['disagreements']} ({r['near_ties']})" if not fixed else str(r["disagreements"]),
            ("yes" if r.get("bit_exact") else "NO") if fixed else "-",
            _pct(r.get("agree_float")), _pct(r.get("agree_exact")),
            _num(r["thd_c"], ".3f"), _num(r["thd_python"], ".3f"), _num(100 * r["thd_rel_diff"], "+.1f"),
            _num(200 * r["thd_rel_se"], ".1f"), _num(r["c_steps_per_s"], ",.0f")))
    w = [max(len(h), *(len(t[i]) for t in table)) if table else len(h) for i, h in enumerate(hdr)]
    line = lambda cells: "  ".join(c.rjust(w[i]) if i >= 3 else c.ljust(w[i]) for i, c in enumerate(cells))
    if report.get("target", "host") != "host":
        print(f"C controllers executing on: {report['target']}", file=out)
    print(line(hdr), file=out)
    print("  ".join("-" * x for x in w), file=out)
    for t in table:
        print(line(t), file=out)
    print(LEGEND, file=out)
    measured = _measured(rows)
    if measured:
        print(f"step cost measured on the target ({report['target']}; its cycle hook, the hook's own cost "
              f"subtracted), per controller over its cases:", file=out)
        cells = [(_short(name), f"{hi:,}", f"{mean:,.1f}", f"{lo:,}", unit, f"{n:,}")
                 for name, unit, lo, mean, hi, n in measured]
        cw = [max(len(c[i]) for c in cells) for i in range(6)]
        for c in cells:
            print(f"  {c[0]:<{cw[0]}}  max {c[1]:>{cw[1]}} {c[4]}  mean {c[2]:>{cw[2]}} {c[4]}  "
                  f"min {c[3]:>{cw[3]}} {c[4]}  ({c[5]:>{cw[5]}} steps)", file=out)
    a = report["acceptance"]
    print("", file=out)
    if a["float32_agree"] is not None:
        print(f"float32 C vs Python reference: {_pct(a['float32_agree'], 4)} % identical decisions, "
              f"{a['float32_disagreements']} disagreement(s), {a['float32_unexplained']} not a near tie "
              f"(margin beyond the float32 rounding bound)", file=out)
    if a["fixed_bit_exact"] is not None:
        print(f"fixed-point C vs emulation: {'bit-exact on every step' if a['fixed_bit_exact'] else 'DIFFERENT'}"
              f"; agreement with the float design >= {_pct(a['fixed_vs_float_min'], 2)} %", file=out)
        miss = [k for k, ok in a["thd_fixed_within_10pct"].items() if not ok]
        print(f"THD with fixed-point C within 10 % of the Python float reference: "
              f"{len(a['thd_fixed_within_10pct']) - len(miss)}/{len(a['thd_fixed_within_10pct'])}"
              + (f" (outside: {', '.join(_short(m) for m in miss)})" if miss else ""), file=out)
    if a.get("ann_thd_within_1_1x_expert"):
        ann = [r for r in rows if "thd_expert" in r]
        ok = a["ann_thd_within_1_1x_expert"]
        v1 = a["ann_v1_within_3pct"]
        from ..control.mpc import MPCOptions
        print(f"ANN C against its expert (FS-MPC {MPCOptions.from_dict(report['mpc_options']).describe()}, the "
              f"same plant and realism): THD <= 1.1 x the expert's on {sum(ok.values())}/{len(ok)}, fundamental within 3 % of "
              f"Vref on {sum(v1.values())}/{len(v1)}", file=out)
        for r in ann:
            print(f"  {_short(r['controller']):<8} {r['case']:<22} THD C {r['thd_c']:.3f} %  expert "
                  f"{r['thd_expert']:.3f} %  ratio {r['thd_c_over_expert']:.3f}  V1/Vref {r['v1_c_ratio']:.3f}",
                  file=out)
    W = sorted({r["thd_windows"] for r in rows})
    first = a.get("thd_fixed_first_window_within_10pct") or {}
    if first and W != [1]:
        sd = [r["thd_window_rel_sd_python"] for r in rows if math.isfinite(r["thd_window_rel_sd_python"])]
        print(f"  (the first window alone, the paper's 2-cycle THD: {sum(first.values())}/{len(first)} within 10 %"
              + (f"; the windows of one Python run scatter by {100 * min(sd):.0f}-{100 * max(sd):.0f} % sd" if sd else "")
              + ")", file=out)
    if W:
        print(f"THD = mean of {'/'.join(map(str, W))} consecutive 2-cycle windows from {report['thd_start_s']:g} s "
              f"(steady state; +-2se: the sampling error of dTHD from the window-to-window scatter)", file=out)
    print(f"verdict: {'FAIL (exit status 1)' if a['hard_failure'] else 'PASS (exit status 0)'}: the exit status "
          f"checks that the C computes what its Python reference does (float32 disagreements only at near ties, "
          f"fixed point bit-exact with its emulation); the THD lines compare control quality and do not set it",
          file=out)


def _measured(rows) -> list:
    """(controller, unit, min, mean, max, steps) of the target's cycle counts (``target_measurements``,
    a PIL run), per controller over all its rows."""
    by: dict = {}
    for r in rows:
        m = r.get("target_measurements")
        if m and m.get("steps"):
            by.setdefault(r["controller"], []).append(m)
    out = []
    for name, ms in by.items():
        n = sum(m["steps"] for m in ms)
        out.append((name, ms[0]["unit"], min(m["min"] for m in ms), sum(m["mean"] * m["steps"] for m in ms) / n,
                    max(m["max"] for m in ms), n))
    return out


def _pil_estimate(cases: list, names: list, link, a, by_loads: bool) -> str:
    """The stderr line of a --pil run's link time: a STEP exchange per plant step of each
    controller's lockstep (and of its closed loop with --apply python), the run lengths of
    sil.total_steps; resets and the handshake left out (a lower bound)."""
    from ..physics.simulate import n_samples
    from ..verify import pil, sil
    steps = sum(n_samples(c.params, sil.run_length(c, a.t_end, a.thd_windows)[0]) for c in cases)
    steps *= 1 if a.apply == "c" else 2
    loads = [(steps, *pil.step_bytes(link.controllers[link.index(n)]["debug_length"])) for n in names]
    hint = (f"fewer {'--loads' if by_loads else '--cases'} or --controllers, a shorter --t-end, a higher --baud "
            "(the target's rate too)")
    detail = f"{steps:,} steps x {len(names)} controller{'s' if len(names) != 1 else ''}"
    return pil.estimate_line(pil.link_estimate(loads, a.baud), detail, hint)


LEGEND = ("  C src: fw = the firmware's own C, regen = its FS-MPC regenerated for this case's plant (the C "
          "baked for another Ts, L, C would not be comparable); agree ref: decisions equal to the Python "
          "reference stepped on the same inputs; dis (tie): disagreements (of which near ties, within the "
          "float32 rounding bound); agree float / exact: the C against the float design / the float64 "
          "network with exact tanh; THD C / py: the C in the loop / Python in the loop; dTHD: their relative "
          "difference")


def _progress(total: int, disable: bool):
    if disable:
        return None, None
    from ..progress import bar as progress_bar
    bar = progress_bar(total, "sil", "step", unit_scale=True, mininterval=0.5)
    return bar, bar.update


def cmd_sil(a) -> int:
    from ..verify import sil
    from ..verify.cases import DEFAULT_CASES, parse_cases
    from ..verify.cbuild import read_manifest
    from ..verify.firmware import Firmware, resolve_controllers
    from ..verify.realism import Realism
    from ..verify.toolchain import MeasureError
    if a.plot:
        from ..fileio import check_plot
        check_plot(a.plot)
    if a.t_end is not None and not (math.isfinite(a.t_end) and 0 < a.t_end <= 10.0):
        raise UsageError(f"--t-end must be in (0, 10] s, got {a.t_end:g}")
    if a.pil and a.target != "host":
        raise UsageError("--pil and --target cortex-m4 exclude each other")
    check_pil_link_args(a)
    # the realism options are checked before the firmware is read (the delay's default is the
    # firmware network's, set below)
    realism = Realism(adc_bits=a.adc_bits, adc_v_fs=a.adc_v_fs, adc_i_fs=a.adc_i_fs, delay=bool(a.delay),
                      model_L=a.model_L, model_C=a.model_C)
    fw_dir = Path(a.firmware)
    read_manifest(fw_dir)                       # one-line error if missing, a file, stale or corrupt
    fw = Firmware(fw_dir, model_path=a.model)
    # the firmware's own case by default: a network trained for decisions applied one period late
    # (the hardware profile) is verified with that delay, any other without it
    delay = bool(fw.model.computation_delay) if a.delay is None else a.delay
    realism = dataclasses.replace(realism, delay=delay)
    hardware = (fw.manifest.get("model") or {}).get("profile") == "hardware"
    if a.cases is not None and a.loads is not None:
        raise UsageError("--cases and --loads exclude each other")
    by_loads = a.loads is not None or (hardware and a.cases is None)
    if by_loads:
        from ..verify.cases import envelope_loads, parse_loads
        text = a.loads
        if text is None:
            from ..learn.hardware import DEFAULT_RATED_R
            rated = fw.model.meta.get("hardware", {}).get("spec", {}).get("rated_R", DEFAULT_RATED_R)
            text = envelope_loads(float(rated), fw.params.omega)
        cases = parse_loads(text, fw.params.with_(rotation=fw.model.rotation) if hardware else fw.params)
    else:
        cases = parse_cases(a.cases if a.cases is not None else ",".join(DEFAULT_CASES))
    names = resolve_controllers(fw, a.controllers)
    if (a.model_L is not None or a.model_C is not None) and not any(fw.entry(n)["kind"] == "fsmpc" for n in names):
        raise UsageError("--model-L/--model-C apply to the MPC controllers only")
    if any(fw.entry(n)["kind"] == "ann" for n in names):
        _ = fw.model                            # fail now, not after the MPC runs, if it is missing
    sil.check_run(fw, cases, names, realism, t_end=a.t_end, thd_windows=a.thd_windows)   # every error first
    total = sil.total_steps(fw, cases, names, t_end=a.t_end, apply=a.apply, thd_windows=a.thd_windows,
                            realism=realism)
    link = None
    if a.pil:                                   # the link opens (or fails in one line) before any note
        from ..verify.pil import PILBackend, PILLink, check_firmware_c
        check_firmware_c(fw, cases, names, a.model_L, a.model_C)
        sil.check_apply(fw, names, a.apply, "PIL")              # run_sil's check, before the link opens
        link = PILLink.open(a.pil, fw.manifest, baud=a.baud, timeout=a.pil_timeout)
        backend = PILBackend(link, fw)
    elif a.target == "cortex-m4":
        from ..verify.targets import M4Backend
        backend = M4Backend()
    else:
        backend = None
    if a.delay is None and delay:
        print("sil: --delay on: the network was trained for a DSP that applies each decision one period "
              "late (--no-delay to refuse)", file=sys.stderr)
    bar = None
    try:                                        # from here on the link is closed whatever happens
        if link is not None:
            print(f"sil: {_pil_estimate(cases, names, link, a, by_loads)}", file=sys.stderr)
        bar, cb = _progress(total, a.no_progress)
        report = sil.run_sil(fw, cases, names, t_end=a.t_end, apply=a.apply, realism=realism,
                             thd_windows=a.thd_windows,
                             progress=cb, keep_sims=bool(a.plot), backend=backend)
    except MeasureError as e:
        raise ConfigError(f"{a.pil or a.target}: {e}") from None
    finally:
        if bar is not None:
            bar.close()
        if link is not None:
            link.close()
    sims = report.pop("sims", {})
    plots = []
    if a.plot:
        from ..report.plots import waveforms
        base = Path(a.plot)
        for (name, case), (sim_c, sim_py) in sims.items():
            path = base if len(sims) == 1 else base.with_name(f"{base.stem}-{_short(name)}-{case}{base.suffix}")
            row = next(r for r in report["rows"] if r["controller"] == name and r["case"] == case)
            title = (f"SIL {_short(name)} | {case}: {row['load']} | THD C {row['thd_c']:.3f} %, "
                     f"Python {row['thd_python']:.3f} % ({row['thd_windows']} windows; dotted: Python v_ca)")
            waveforms(sim_c, path, title=title, overlay=sim_py, overlay_label=f"Python {row['python_reference']} v_ca",
                      thd_start=report["thd_start_s"])
            plots.append(str(path))
        report["plots"] = plots
    if a.json:
        print_json(jsonable(report))
    else:
        print_table(report)
        for p in plots:
            print(f"plot: {p}")
    return 1 if report["acceptance"]["hard_failure"] else 0


def register(sub) -> None:
    from ..verify.cases import DEFAULT_CASES, LOAD_SYNTAX
    p = sub.add_parser("sil", help="software in the loop: the generated C in the plant, in lockstep with Python",
                       description="Load the generated C controllers (cffi) into the plant simulation and run them "
                                   "in lockstep with their Python references: float32 C against the Python "
                                   "float model, fixed-point C against its bit-exact emulation (and against the "
                                   "float design). Prints agreement, THD with C in the loop vs Python, steps/s. "
                                   "Exit status 1 on a hard failure (fixed-point C not bit-exact, or a float32 "
                                   "disagreement that is not a near tie).")
    add_firmware_arg(p, "generated firmware folder with manifest.json")
    p.add_argument("--model", metavar="model.json",
                   help="the model the firmware was generated from (default: the one its manifest names)")
    p.add_argument("--cases",
                   help="comma-separated cases: S1..S50, T1..T70, ranges like S1-S10, and RL (100 ohm + 10 mH "
                        f"at Table II); default {','.join(DEFAULT_CASES)} (a hardware firmware: --loads)")
    p.add_argument("--loads", metavar="LIST",
                   help="loads on the firmware's own plant, separated by spaces or ';': " + LOAD_SYNTAX +
                        "; default for a hardware firmware: its envelope (no load, rated, 3x and 30x rated R, "
                        "RL at pf 0.9, a diode bridge) at the rated reference")
    p.add_argument("--controllers", help="comma-separated controller names, prefix optional "
                                         "(e.g. mpc_f32,ann_q16); default: all in the manifest")
    p.add_argument("--t-end", type=si_value("s"),
                   help="simulated time per run [s] (default: 0.07 s + the THD windows)")
    p.add_argument("--apply", choices=("c", "python"), default="c",
                   help="whose decision drives the plant in the lockstep (default c)")
    g = p.add_argument_group("realism (off by default; the delay: as the firmware's network was trained)")
    g.add_argument("--adc-bits", type=int_in(4, 24), help="quantise the measured phase currents/voltages with an ADC of "
                                                "this many bits (the F28335 has 12)")
    g.add_argument("--adc-v-fs", type=si_value("V"), help="ADC voltage full scale +-V (default Vdc)")
    g.add_argument("--adc-i-fs", type=si_value("A"), help="ADC current full scale +-A (default 4 Vdc sqrt(C/L))")
    g.add_argument("--delay", action=argparse.BooleanOptionalAction, default=None,
                   help="one-sample computation delay: decisions applied at k+1 (default: on when the firmware's "
                        "network was trained for it, the hardware profile; off otherwise)")
    g.add_argument("--model-L", dest="model_L", type=si_value("H"),
                   help="the MPC controllers' model believes this filter L [H] (the plant keeps the case's)")
    g.add_argument("--model-C", dest="model_C", type=si_value("F"),
                   help="the MPC controllers' model believes this C [F]")
    p.add_argument("--thd-windows", type=int_in(1, 500), metavar="N",
                   help="THD compared = mean of N consecutive 2-cycle windows from 0.07 s (default 20, i.e. "
                        "runs of 0.87 s at 50 Hz; with --t-end: as many as fit). FS-MPC's loop is chaotic, a "
                        "single window's THD scatters by 4-15 %% from window to window")
    p.add_argument("--plot", metavar="FILE.png", help="overlay C and Python waveforms (one file per controller "
                                                      "and case: FILE-<controller>-<case>.png when several)")
    t = p.add_argument_group("where the C runs (default: the host, through cffi)")
    t.add_argument("--target", choices=("host", "cortex-m4"), default="host",
                   help="host: the C built for this machine; cortex-m4: compiled by clang for the Cortex-M4F and "
                        "executed as ARM code in the unicorn emulator (PIL on an emulated core)")
    t.add_argument("--pil", metavar="PORT", help="processor in the loop: the firmware runs on a target behind this "
                                                "serial port (annmpc_pil_target.c; a board, or its host build on a pty)")
    add_pil_link_args(t)
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_sil)
