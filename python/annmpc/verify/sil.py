"""Software-in-the-loop (SIL): the generated C controllers (loaded through cffi, see
:mod:`annmpc.verify.cbuild`) run inside the Python plant simulation, in lockstep with the Python
references they must reproduce (:mod:`annmpc.verify.lockstep`, :mod:`annmpc.verify.references`),
on a list of cases, with the THD of the C in the loop compared with the Python float reference
a user simulates.

The pieces: :mod:`realism` (ADC, delay, model mismatch), :mod:`references` (the Python twins),
:mod:`roundoff` (float32 near-tie bounds), :mod:`lockstep` (the harness and its analysis),
:mod:`firmware` (a generated folder and its pairs), :mod:`cases` (what a run can name); this
module runs them over cases and controllers and judges the result.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError
from ..physics.conditions import Condition
from ..physics.loads import describe_load, load_to_dict
from ..physics.params import SystemParams
from ..physics.simulate import SimResult, n_samples, run, switching_frequency_hz
from ..physics.simulate import thd_windows as _thd_windows
from .firmware import Firmware, case_params, make_pair, python_reference
from .lockstep import lockstep
from .realism import Realism


def _rel(a: float, b: float) -> float:
    return (a - b) / b if b else float("nan")


DEFAULT_THD_WINDOWS = 20


def windows_that_fit(params: SystemParams, t_end: float, thd_start: float, cycles: int = 2) -> int:
    return int(math.floor((t_end - thd_start) * params.f / cycles + 1e-9))


def _f_sw(res: SimResult) -> float:
    """``summary``'s average switching frequency, without the rest of the summary."""
    return switching_frequency_hz(res.applied, res.t[-1] + res.params.Ts)


def _thd_stats(v: list) -> dict:
    a = np.asarray(v, dtype=float)
    sd = float(a.std(ddof=1)) if len(a) > 1 else float("nan")
    return {"mean": float(a.mean()), "sd": sd, "first": float(a[0]), "windows": a.tolist()}


def run_length(case: Condition, t_end: float | None, thd_windows: int | None, thd_start: float = 0.07):
    """(simulated time, THD windows) of one case: by default long enough for
    ``DEFAULT_THD_WINDOWS`` windows; with ``t_end`` the windows that fit (or exactly
    ``thd_windows``, which must fit)."""
    f = case.params.f
    if thd_windows is not None and not (isinstance(thd_windows, int) and 1 <= thd_windows <= 500):
        raise ConfigError(f"--thd-windows must be an integer in 1..500, got {thd_windows!r}")
    if t_end is None:
        W = thd_windows or DEFAULT_THD_WINDOWS
        return max(case.t_end, thd_start + 2.0 * W / f), W
    T = float(t_end)
    fit = windows_that_fit(case.params, T, thd_start)
    if fit < 1:
        raise ConfigError(f"--t-end {T:g} s is shorter than the THD window ({thd_start:g} s + 2 cycles)")
    if thd_windows is not None and thd_windows > fit:
        raise ConfigError(f"--t-end {T:g} s holds {fit} THD window(s) of 2 cycles after {thd_start:g} s, "
                          f"not --thd-windows {thd_windows}")
    return T, thd_windows or fit


def check_run(fw: Firmware, cases: list, controllers: list, realism: Realism, *, t_end: float | None = None,
              thd_windows: int | None = None, thd_start: float = 0.07) -> list:
    """Every error of a SIL run before any of it runs (one-line ConfigErrors): each case's run
    length, and the network's use on each case's plant with the realism's delay. Returns the
    (T, windows) plan of each case."""
    plan = [run_length(case, t_end, thd_windows, thd_start) for case in cases]
    if any(fw.entry(n)["kind"] == "ann" for n in controllers):
        from ..control.ann import check_use
        for case in cases:
            check_use(fw.model, case_params(fw, case, "ann"), computation_delay=realism.delay, delay_flag="--delay",
                      where=f"case {case.name}")
    return plan


def check_apply(fw: Firmware, controllers: list, apply: str, target: str) -> None:
    """--apply python tells a controller's state the vector really applied, which only the host
    build can be told: refused for a controller with such a state on any other target."""
    if apply != "c" and target != "host" and any(fw.entry(n).get("applied_field") for n in controllers):
        raise ConfigError(f"--apply {apply} needs the host build: on the {target} target the controller's state "
                          "cannot be told the vector that was really applied (use --apply c)")


def run_sil(fw: Firmware, cases: list, controllers: list, *, t_end: float | None = None, apply: str = "c",
            realism: Realism = Realism(), thd_windows: int | None = None, thd_start: float = 0.07,
            progress=None, keep_sims: bool = False, backend=None) -> dict:
    """Every controller on every case; see :func:`lockstep`.

    Per row: lockstep agreement numbers, and THD with the C in the loop against the Python float
    reference a user simulates (FSMPC / ANNController) under the same realism options.

    Which THD. FS-MPC's loop (and an ANN imitating it) is chaotic: one changed decision -- a
    near tie resolved the other way, one LSB of a fixed-point cost -- reorders the switching
    from then on, and the THD of one 2-cycle window (the paper's powergui setting) is one draw
    of a random quantity: on S1-S10 consecutive windows of the *same* Python run scatter by
    4-15 % (relative sd). Two trajectories that have parted therefore differ by ~14 % on
    average in a single window however good the C is. The compared THD is the mean of the
    paper's 2-cycle THD over ``thd_windows`` consecutive windows from ``thd_start`` (default
    20 windows, 0.07-0.87 s at 50 Hz): the steady-state THD, whose sampling error shrinks as
    1/sqrt(windows) and is reported with it (``thd_rel_se``, from the window-to-window scatter
    of both runs). The first window alone, the paper's number, is in the row as well.
    ``progress(n)`` is called with the number of plant steps just done. ``backend(built, name)``
    makes the C controllers (verify.targets: the host build by default, the emulated Cortex-M4F,
    a PIL link); its ``target`` names it in the report. Returns a JSON-able report (plus
    ``sims`` {(controller, case): (C run, Python run)} if asked)."""
    rows, sims = [], {}
    L_, C_ = realism.model_L, realism.model_C
    target = getattr(backend, "target", "host")
    check_apply(fw, controllers, apply, target)

    def tick(k, N):
        if progress is not None and (k % 256 == 255 or k == N - 1):
            progress(256 if k % 256 == 255 else (k % 256) + 1)

    kinds = sorted({fw.entry(n)["kind"] for n in controllers})
    plan = check_run(fw, cases, controllers, realism, t_end=t_end, thd_windows=thd_windows, thd_start=thd_start)
    for case, (T, W) in zip(cases, plan):
        P = {kind: case_params(fw, case, kind) for kind in kinds}
        adc = realism.adc(case.params)
        sim_args = dict(computation_delay=realism.delay, progress=tick)
        base = {}
        for kind in kinds:
            params = P[kind]
            r = run(params, case.load, python_reference(fw, kind, params, L_, C_), T, measure=adc, **sim_args)
            base[kind] = (r, _thd_stats(_thd_windows(r, thd_start=thd_start, windows=W)))
        if "ann" in kinds:            # the network's expert on the same plant: what the network imitates
            if not _own_expert_run(fw, case, kinds, realism):
                base["expert"] = base["fsmpc"]                   # that very run
            else:
                r = run(P["ann"], case.load, python_reference(fw, "fsmpc", P["ann"]), T, measure=adc, **sim_args)
                base["expert"] = (r, _thd_stats(_thd_windows(r, thd_start=thd_start, windows=W)))
        for name in controllers:
            kind = fw.entry(name)["kind"]
            params = P[kind]
            mm = (L_, C_) if kind == "fsmpc" else (None, None)
            pair = make_pair(fw, name, params, *mm, backend=backend)
            lr = lockstep(params, case.load, pair.reference, pair.c, T, apply=apply, adc=adc, delay=realism.delay,
                          model_mismatch=realism.mismatch if kind == "fsmpc" else None,
                          float_reference=pair.float_reference, exact_reference=pair.exact_reference,
                          progress=tick)
            sim_c = lr.sim if apply == "c" else run(params, case.load, pair.c, T, measure=adc, **sim_args)
            tc = _thd_stats(_thd_windows(sim_c, thd_start=thd_start, windows=W))
            r_py, tp = base[kind]
            row = lr.to_dict()
            if hasattr(pair.c, "measurements"):
                row["target_measurements"] = pair.c.measurements()
            row.update({"target": target, "case": case.name, "load": describe_load(case.load),
                        "load_spec": load_to_dict(case.load),
                        "params": params.to_dict(), "t_end_s": T, "c_source": pair.c_source,
                        "python_reference": "FSMPC" if kind == "fsmpc" else "ANNController",
                        "thd_windows": W, "thd_c": tc["mean"], "thd_python": tp["mean"],
                        "thd_rel_diff": _rel(tc["mean"], tp["mean"]),
                        "thd_rel_se": (math.sqrt((tc["sd"] ** 2 + tp["sd"] ** 2) / W) / tp["mean"]
                                       if W > 1 and tp["mean"] else float("nan")),
                        "thd_window_rel_sd_python": tp["sd"] / tp["mean"] if tp["mean"] else float("nan"),
                        "thd_c_first_window": tc["first"], "thd_python_first_window": tp["first"],
                        "thd_c_windows": tc["windows"], "thd_python_windows": tp["windows"],
                        "f_sw_c_Hz": _f_sw(sim_c), "f_sw_python_Hz": _f_sw(r_py),
                        "v1_c_ratio": _v1(sim_c, thd_start, W) / params.Vref if params.Vref else float("nan")})
            if kind == "ann":
                te = base["expert"][1]
                row.update({"thd_expert": te["mean"], "thd_c_over_expert": tc["mean"] / te["mean"] if te["mean"]
                            else float("nan"), "expert": {"kind": "fsmpc", **fw.mpc_options.to_dict()}})
            rows.append(row)
            if keep_sims:
                sims[(name, case.name)] = (sim_c, r_py)
    report = {"firmware": str(fw.dir), "target": target, "plant_of_firmware": fw.params.to_dict(),
              "mpc_options": fw.mpc_options.to_dict(), "apply": apply, "realism": realism.to_dict(),
              "thd_start_s": thd_start, "thd_window_cycles": 2, "rows": rows, "acceptance": acceptance(rows)}
    if keep_sims:
        report["sims"] = sims
    return report


def _v1(res: SimResult, thd_start: float, windows: int) -> float:
    """Peak of the phase-a fundamental over the THD windows (their whole span)."""
    from ..physics import metrics
    from ..physics.simulate import cycle_grid
    tu, va = cycle_grid(res.t_fine, res.vc_fine.real, res.params.f)
    return metrics.fundamental_peak(tu, va, res.params.f, thd_start, 2 * windows)


def acceptance(rows: list) -> dict:
    """The issue's acceptance numbers over the rows given. THD: |THD_C - THD_py| <= 10 % of
    THD_py, both the steady-state THD of :func:`run_sil` (mean over the row's windows)."""
    f = [r for r in rows if r["arithmetic"] == "float32"]
    q = [r for r in rows if r["arithmetic"] == "fixed"]
    n_f = sum(r["steps"] for r in f)
    out = {
        "float32_agree": (sum(r["steps"] * r["agree_ref"] for r in f) / n_f) if n_f else None,
        "float32_disagreements": sum(r["disagreements"] for r in f),
        "float32_unexplained": sum(r["unexplained"] for r in f),
        "fixed_bit_exact": all(r.get("bit_exact", False) for r in q) if q else None,
        "fixed_vs_float_min": min((r["agree_float"] for r in q), default=None),
        "thd_fixed_within_10pct": {f"{r['controller']}@{r['case']}": bool(abs(r["thd_rel_diff"]) <= 0.10) for r in q},
        # for information: the same test on the first window alone (one draw of a chaotic loop)
        "thd_fixed_first_window_within_10pct": {
            f"{r['controller']}@{r['case']}": bool(abs(_rel(r["thd_c_first_window"], r["thd_python_first_window"]))
                                                   <= 0.10) for r in q},
    }
    ann = [r for r in rows if r["kind"] == "ann" and "thd_expert" in r]
    if ann:      # the network against the FS-MPC it imitates (steady-state THD, fundamental)
        out["ann_thd_within_1_1x_expert"] = {f"{r['controller']}@{r['case']}": bool(r["thd_c"] <= 1.1 * r["thd_expert"])
                                             for r in ann}
        out["ann_v1_within_3pct"] = {f"{r['controller']}@{r['case']}": bool(abs(r["v1_c_ratio"] - 1) <= 0.03)
                                     for r in ann}
    out["float32_ok"] = (out["float32_agree"] is None or out["float32_agree"] >= 0.9999) and out["float32_unexplained"] == 0
    out["hard_failure"] = bool(out["float32_unexplained"] or (q and not out["fixed_bit_exact"]))
    return out


def _own_expert_run(fw: Firmware, case: Condition, kinds, realism: Realism) -> bool:
    """Whether the ANN's expert needs a run of its own on ``case`` (run_sil reuses the FS-MPC
    reference run when it is that very run: same plant, no model mismatch)."""
    if "ann" not in kinds:
        return False
    return not ("fsmpc" in kinds and case_params(fw, case, "fsmpc") == case_params(fw, case, "ann")
                and realism.model_L is None and realism.model_C is None)


def total_steps(fw: Firmware, cases: list, controllers: list, *, t_end: float | None = None, apply: str = "c",
                thd_windows: int | None = None, thd_start: float = 0.07, realism: Realism = Realism()) -> int:
    """Plant steps :func:`run_sil` will simulate (for a progress bar): per case a reference run per
    kind, the ANN's expert when it needs its own run, and each controller's lockstep (plus a closed
    loop of the C when the Python decision drives the lockstep)."""
    kinds = {fw.entry(n)["kind"] for n in controllers}
    tot = 0
    for c in cases:
        N = n_samples(c.params, run_length(c, t_end, thd_windows, thd_start)[0])
        runs = len(kinds) + _own_expert_run(fw, c, kinds, realism) + len(controllers) * (1 if apply == "c" else 2)
        tot += N * runs
    return tot
