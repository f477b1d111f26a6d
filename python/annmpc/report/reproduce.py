"""Table III of the paper: the 50 unseen cases x controllers, side by side with the published
figures, through the sweep engine.

Controllers (labels):
  mpc        the paper's FS-MPC in Python (the expert)
  ann60      the MLP trained on annmpc's own dataset of the 60 resistive training conditions
  ann70      ... of all 70 training conditions
  ann_paper  (with --paper-dataset) the MLP trained on the published dataset
  c_ann_q16  the generated fixed-point ANN (ann70's network, 16-bit) in the loop, through cffi
  c_mpc_q32  the generated fixed-point FS-MPC, regenerated for each case's Ts, L, C, Vdc (no
             network: the generator's ANN slots get a stand-in, which this controller never runs)
All run with the reference rotation of the training data (the paper's), so the ANN sees what it
learned and every controller faces the same reference.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

THD_LIMIT = 8.0          # IEC 62040-3 limit for the output voltage of a UPS
ALL_CONTROLLERS = ("mpc", "ann60", "ann70", "ann_paper", "c_ann_q16", "c_mpc_q32")
DEFAULT_CONTROLLERS = ("mpc", "ann60", "ann70", "c_ann_q16", "c_mpc_q32")
# The network each controller runs (a key of the ``models`` dict), for those that run one: the
# generated ANN is ann70's.
NETWORK = {"ann60": "ann60", "ann70": "ann70", "ann_paper": "ann_paper", "c_ann_q16": "ann70"}
# The paper's figure each network is compared with: its ANN-60 and ANN-70 (the published dataset
# holds the 70 training conditions, so a network trained on it is compared with ANN-70).
PAPER_COLUMN = {"ann60": ("paper_ann60", "ANN-60"), "ann70": ("paper_ann70", "ANN-70"),
                "ann_paper": ("paper_ann70", "ANN-70")}


def networks_needed(controllers) -> list:
    """The networks (keys of ``models``) the ``controllers`` run, in a fixed order; FS-MPC, in
    Python or in C, needs none."""
    need = {NETWORK[c] for c in controllers if c in NETWORK}
    return [n for n in ("ann60", "ann70", "ann_paper") if n in need]


def heading(controller: str) -> str:
    """A controller's column heading: a generated ANN says whose network it runs."""
    if controller in NETWORK and NETWORK[controller] != controller:
        return f"{controller} ({NETWORK[controller]})"
    return controller


def mpc_standin():
    """The network the generator's signature asks for when it writes an FS-MPC-only folder
    (controllers=("annmpc_mpc_q32",): no ANN C is rendered, so its weights reach no output; the
    folder's manifest still describes this 8-5-7 stand-in, with an empty sha256)."""
    from ..control.features import PAPER_8
    from .budget import synthetic_model
    return synthetic_model(PAPER_8, 5)


def case_task(spec: dict) -> dict:
    """One (case, controller) simulation; module-level so any executor can pickle it."""
    from ..control.mpc import FSMPC
    from ..physics.conditions import get_condition
    from ..physics.params import SystemParams
    from ..physics.simulate import run, summary
    c = get_condition(spec["case"])
    params = SystemParams(**{**c.params.to_dict(), "rotation": spec["rotation"]})
    kind = spec["kind"]
    if kind == "mpc":
        ctl = FSMPC(params)
    elif kind == "ann":
        from ..control.ann import ANNController, load_model
        ctl = ANNController(load_model(spec["model"]))
    elif kind == "c":
        from ..verify.cbuild import CController, build
        fw = Path(spec["firmware"])
        if spec.get("per_case"):
            from ..codegen.firmware import FirmwareOptions, generate
            fw = fw / spec["case"]
            generate(mpc_standin(), params, fw, FirmwareOptions(controllers=(spec["c_name"],)))
        ctl = CController(build(fw), spec["c_name"])
    else:
        raise ValueError(f"unknown controller kind {kind!r}")
    t0 = time.perf_counter()
    res = run(params, c.load, ctl, spec["t_end"])
    row = {"case": c.name, "controller": spec["label"], **summary(res), "wall_s": time.perf_counter() - t0}
    if spec.get("waveform"):
        keep = res.t_fine >= res.t_fine[-1] - 2.0 / params.f
        step = max(1, int(keep.sum() // 2000))
        row["waveform"] = {"t": res.t_fine[keep][::step].tolist(),
                           "vc": res.phase("vc")[:, keep][:, ::step].tolist(),
                           "vref": res.phase("vref")[:, keep][:, ::step].tolist(),
                           "io": res.phase("io")[:, keep][:, ::step].tolist()}
    return row


def specs(cases, controllers, models: dict, fw_root: Path, *, rotation="paper", t_end=0.14, waveforms=()) -> list:
    out = []
    for case in cases:
        for label in controllers:
            s = {"case": case, "label": label, "rotation": rotation, "t_end": t_end, "waveform": case in waveforms}
            if label == "mpc":
                s["kind"] = "mpc"
            elif label in ("ann60", "ann70", "ann_paper"):
                s.update(kind="ann", model=str(models[label]))
            elif label == "c_ann_q16":
                s.update(kind="c", firmware=str(fw_root / "ann"), c_name="annmpc_ann_q16")
            elif label == "c_mpc_q32":
                s.update(kind="c", firmware=str(fw_root / "mpc"), c_name="annmpc_mpc_q32", per_case=True)
            out.append(s)
    return out


OUTPUT_FILES = ("table3.md", "table3.csv", "table3.json", "fig15_thd.png")


def check_outputs(out: Path, cases, controllers, waveforms=()) -> None:
    """Every path :func:`run_reproduce` writes under ``out``, checked before the work (a one-line
    ConfigError): the folder, its tables and figures, the generated C folders it replaces."""
    from ..fileio import check_generated_dir, check_out_dir, check_out_file
    out = check_out_dir(out, "--out")
    for name in (*OUTPUT_FILES, *(f"waveforms_{c}.png" for c in waveforms)):
        check_out_file(out / name)
    fw_root = out / "firmware"
    if "c_ann_q16" in controllers:
        check_generated_dir(fw_root / "ann")
    if "c_mpc_q32" in controllers:
        for case in cases:
            check_generated_dir(fw_root / "mpc" / case)


def prepare_firmware(models: dict, fw_root: Path, controllers) -> None:
    """The ANN C does not depend on the plant: generate and compile it once, before the workers
    start (they then only load the cached extension)."""
    if "c_ann_q16" in controllers:
        from ..codegen.firmware import FirmwareOptions, generate
        from ..control.ann import load_model
        from ..physics.params import SystemParams
        from ..verify.cbuild import build
        generate(load_model(models[NETWORK["c_ann_q16"]]), SystemParams(), fw_root / "ann",
                 FirmwareOptions(controllers=("annmpc_ann_q16",)))
        build(fw_root / "ann")


# ------------------------------------------------------------------ tables and report
def load_values(load) -> dict:
    """The load's values as Table III gives them (R; R_NL, C_NL of the diode bridge), and the
    bridge's source impedance (ours: the paper's had none); None where they do not apply."""
    from ..physics.loads import load_to_dict
    d = load_to_dict(load)

    def micro(k):                               # F, H -> uF, uH
        return None if k not in d else round(d[k] * 1e6, 6)
    return {"R_ohm": d.get("R"), "R_nl_ohm": d.get("R_nl"), "C_nl_uF": micro("C_nl"), "R_s_ohm": d.get("R_s"),
            "L_s_uH": micro("L_s")}


def load_cell(r: dict) -> str:
    """The load of a table row, as the paper's Table III gives it."""
    from ..physics.units import fmt_si
    if r["R_nl_ohm"] is not None:
        return f"rectifier, R_nl {fmt_si(r['R_nl_ohm'], 'ohm')}, C_nl {fmt_si(r['C_nl_uF'] * 1e-6, 'F')}"
    if r["R_ohm"] is not None:
        return f"R {fmt_si(r['R_ohm'], 'ohm')}"
    return "open circuit" if r["load"] == "open" else r["load"]


def table(rows: list, controllers) -> list:
    from ..physics.conditions import TEST_CASES
    by = {}
    for r in rows:
        by.setdefault(r["case"], {})[r["controller"]] = r
    out = []
    for case, d in by.items():
        c = TEST_CASES[case]
        row = {"case": case, "load": c.load.kind, **load_values(c.load),
               "Ts_us": round(c.params.Ts * 1e6, 3), "L_mH": c.params.L * 1e3,
               "C_uF": round(c.params.C * 1e6, 3), "Vdc": c.params.Vdc, "Vref": c.params.Vref,
               "paper_ann60": c.paper_thd_ann60, "paper_ann70": c.paper_thd_ann70, "paper_mpc": c.paper_thd_mpc,
               "paper_mpc_tss_ms": None if c.paper_tss_mpc is None else c.paper_tss_mpc * 1e3}
        for k in controllers:
            if k in d:
                row[f"thd_{k}"] = d[k]["thd_percent"]
                row[f"v1_{k}"] = d[k]["v1_peak_V"]
                row[f"tss_ms_{k}"] = d[k]["settling_time_s"] * 1e3 if math.isfinite(d[k]["settling_time_s"]) else None
        out.append(row)
    out.sort(key=lambda r: int(r["case"][1:]))
    return out


def honest_summary(tab: list, controllers) -> list:
    import numpy as np
    lines = []
    if "mpc" in controllers:        # each network against our FS-MPC, beside the paper's same network
        for ann in (k for k in controllers if k in NETWORK):
            col, name = PAPER_COLUMN[NETWORK[ann]]
            wins = [r["case"] for r in tab if r.get(f"thd_{ann}") is not None and r.get("thd_mpc") is not None
                    and r[f"thd_{ann}"] < r["thd_mpc"]]
            paper_wins = sum(1 for r in tab if r[col] < r["paper_mpc"])
            lines.append(f"- {heading(ann)} has a lower THD than FS-MPC in **{len(wins)} of {len(tab)}** cases "
                         f"(the paper: {name} beats MPC in {paper_wins} of {len(tab)}).")
    for k in controllers:
        over = [f"{r['case']} ({r[f'thd_{k}']:.2f} %)" for r in tab if r.get(f"thd_{k}") is not None
                and r[f"thd_{k}"] > THD_LIMIT]
        lines.append(f"- {k}: {'no case above' if not over else ', '.join(over) + ' above'} the {THD_LIMIT:g} % "
                     f"IEC 62040-3 limit.")
    if "mpc" in controllers:
        ratio = [r["thd_mpc"] / r["paper_mpc"] for r in tab if r.get("thd_mpc")]
        lines.append(f"- Our FS-MPC THD is {np.median(ratio):.2f}x the paper's (median over the cases; range "
                     f"{min(ratio):.2f}-{max(ratio):.2f}x).")
    lines += [
        "- Why our figures differ from the paper's: their plant was a Simulink model (the published data's "
        "one-step transitions deviate from an ideal ZOH by ~0.4 V median, so it was not an ideal switched LC); "
        "ours is the ideal model of README.md (section Conventions, Plant model), integrated exactly. Their "
        "diode bridge had no line impedance; ours has R_s + L_s (0.1 ohm, 100 uH by default). Our ANN is trained "
        "on our expert's data, not theirs. "
        "And FS-MPC is chaotic: the THD of a 2-cycle window moves by several percent under any perturbation. "
        "We do not tune the plant to their numbers.",
    ]
    return lines


def write_outputs(out: Path, rows: list, controllers, meta: dict) -> dict:
    import csv
    import io

    from ..fileio import jsonable, write_json, write_text
    tab = table(rows, controllers)
    summary = honest_summary(tab, controllers)
    meta = {**meta, "networks": {k: NETWORK[k] for k in controllers if k in NETWORK}}   # whose network each runs
    # CSV
    buf = io.StringIO()
    cols = list(tab[0].keys()) if tab else []
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    for r in tab:
        w.writerow(r)
    write_text(out / "table3.csv", buf.getvalue())
    # JSON
    result = {"meta": meta, "summary": summary, "rows": tab,
              "runs": [{k: v for k, v in r.items() if k != "waveform"} for r in rows]}
    write_json(out / "table3.json", jsonable(result))
    # Markdown
    md = ["# Table III reproduction", "", f"annmpc {meta.get('annmpc_version')}, {len(tab)} cases, "
          f"controllers: {', '.join(controllers)}. Reference rotation: {meta.get('rotation')}.", "",
          "## Summary", ""] + summary + ["", "## THD [%] (ours vs the paper)", ""]
    hdr = ["case", "load", "Ts us", "L mH", "C uF", "Vdc", "Vref"] + [heading(k) for k in controllers] + \
          ["paper ANN60", "paper ANN70", "paper MPC"]
    md.append("| " + " | ".join(hdr) + " |")
    md.append("|" + "---|" * len(hdr))
    for r in tab:
        cells = [r["case"], load_cell(r), f"{r['Ts_us']:g}", f"{r['L_mH']:g}", f"{r['C_uF']:g}", f"{r['Vdc']:g}",
                 f"{r['Vref']:g}"]
        cells += [_fmt(r.get(f"thd_{k}")) for k in controllers]
        cells += [_fmt(r["paper_ann60"]), _fmt(r["paper_ann70"]), _fmt(r["paper_mpc"])]
        md.append("| " + " | ".join(cells) + " |")
    tss = [r for r in tab if r["paper_mpc_tss_ms"] is not None]
    if tss:
        md += ["", "## Settling time t_ss [ms] (S1-S10)", "",
               "| case | " + " | ".join(heading(k) for k in controllers) + " | paper MPC |",
               "|" + "---|" * (len(controllers) + 2)]
        for r in tss:
            md.append(f"| {r['case']} | " + " | ".join(_fmt(r.get(f'tss_ms_{k}'), 1) for k in controllers) +
                      f" | {r['paper_mpc_tss_ms']:g} |")
    notes = [f"- {heading(k)}: the generated fixed-point ANN (16-bit) running {NETWORK[k]}'s network."
             for k in controllers if k in NETWORK and NETWORK[k] != k]
    md += [""] + notes + ([""] if notes else [])
    md += ["Figures: `fig15_thd.png` (THD per case, like the paper's Fig. 15), `waveforms_<case>.png`.", ""]
    write_text(out / "table3.md", "\n".join(md))
    _plots(out, tab, rows, controllers)
    return result


def _fmt(v, nd=2):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def paper_series(controllers) -> list:
    """The paper's bars of Fig. 15 to draw beside ours: its MPC, and its figure for each network
    that was run (ANN-60 for ann60; ANN-70 for ann70, c_ann_q16, ann_paper)."""
    cols = {PAPER_COLUMN[NETWORK[k]][0] for k in controllers if k in NETWORK}
    return [("paper MPC", "paper_mpc")] + [(f"paper {name.replace('-', '')}", col) for col, name in
                                           (("paper_ann60", "ANN-60"), ("paper_ann70", "ANN-70")) if col in cols]


def _plots(out: Path, tab: list, rows: list, controllers) -> None:
    import numpy as np
    from ..fileio import atomic_path
    from .plots import _plt
    plt = _plt()
    series = [(heading(k), f"thd_{k}") for k in controllers] + paper_series(controllers)
    per_row = 25
    n_rows = max(1, -(-len(tab) // per_row))
    fig, axes = plt.subplots(n_rows, 1, figsize=(14, 3.6 * n_rows), squeeze=False)
    w = 0.8 / len(series)
    for r_i, ax in enumerate(axes[:, 0]):
        chunk = tab[r_i * per_row:(r_i + 1) * per_row]
        x = np.arange(len(chunk))
        for i, (lab, key) in enumerate(series):
            ax.bar(x + (i - len(series) / 2) * w + w / 2, [r.get(key) or 0.0 for r in chunk], w, label=lab,
                   hatch="//" if lab.startswith("paper") else None, alpha=0.9)
        ax.axhline(THD_LIMIT, color="r", ls="--", lw=0.8, label="8 % limit")
        ax.set_xticks(x)
        ax.set_xticklabels([r["case"] for r in chunk], fontsize=8)
        ax.set_ylabel("THD [%]")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0, 0].set_title("Output-voltage THD per test case (ours solid, the paper's hatched)")
    axes[0, 0].legend(fontsize=7, ncol=4)
    fig.tight_layout()
    with atomic_path(out / "fig15_thd.png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    by_case = {}
    for r in rows:
        if "waveform" in r:
            by_case.setdefault(r["case"], []).append(r)
    for case, rs in by_case.items():
        fig, axes = plt.subplots(len(rs), 1, figsize=(8, 2.2 * len(rs)), sharex=True, squeeze=False)
        for ax, r in zip(axes[:, 0], rs):
            wv = r["waveform"]
            t = np.asarray(wv["t"]) * 1e3
            for k, col in enumerate(("tab:red", "tab:green", "tab:blue")):
                ax.plot(t, wv["vc"][k], color=col, lw=0.9)
                ax.plot(t, wv["vref"][k], color="k", lw=0.6, ls="--")
            ax.set_ylabel("v_c [V]")
            ax.set_title(f"{case} {r['controller']}: THD {r['thd_percent']:.2f} %", fontsize=8)
            ax.grid(True, alpha=0.3)
        axes[-1, 0].set_xlabel("t [ms]")
        fig.tight_layout()
        with atomic_path(out / f"waveforms_{case}.png") as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)


def run_reproduce(cases, controllers, models: dict, out: Path, *, workers=2, scheduler=None, waveforms=(),
                  t_end=0.14, progress=True, rotation="paper") -> dict:
    from .sweep import run_tasks
    fw_root = Path(out) / "firmware"
    prepare_firmware(models, fw_root, controllers)
    tasks = specs(cases, controllers, models, fw_root, rotation=rotation, t_end=t_end, waveforms=waveforms)
    t0 = time.perf_counter()
    rows = run_tasks(case_task, tasks, workers=workers, scheduler=scheduler, progress=progress, desc="reproduce")
    from .. import __version__
    meta = {"annmpc_version": __version__, "rotation": rotation, "t_end_s": t_end, "workers": workers,
            "dask_scheduler": scheduler, "wall_s": time.perf_counter() - t0,
            "models": {k: str(v) for k, v in models.items()},
            "outputs": [str(Path(out) / n) for n in OUTPUT_FILES]}
    return write_outputs(Path(out), rows, controllers, meta)


def sweep_task(task: dict) -> dict:
    """One run of ``annmpc sweep``: a condition, a controller, optional model mismatch."""
    from ..control.mpc import FSMPC
    from ..physics.simulate import run, summary
    c = task["condition"]
    if task["controller"] == "mpc":
        ctl = FSMPC(c.params, model_L=c.params.L * task["model_L_factor"], model_C=c.params.C * task["model_C_factor"])
    else:
        from ..control.ann import ANNController, load_model
        ctl = ANNController(load_model(task["model"]))
    res = run(c.params, c.load, ctl, c.t_end, load_steps=c.steps)
    return {"condition": c.name, "sample": task["sample"], "model_L_factor": task["model_L_factor"],
            "model_C_factor": task["model_C_factor"], **summary(res)}
