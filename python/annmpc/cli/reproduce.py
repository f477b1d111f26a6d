"""``annmpc reproduce`` (Table III) and ``annmpc sweep`` (user condition files, Monte-Carlo
studies of controller-model mismatch), both on the sweep engine."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from .. import __version__
from ..errors import ConfigError
from .common import DEFAULT_CACHE, UsageError, comma_list, int_in, print_json, si_value

DEFAULT_OUT = Path("build") / "reproduce"


DEFAULT_FIGURES = "S1,S20,S33,S49"          # drawn for those of them that are run


def _add_engine_args(p) -> None:
    g = p.add_argument_group("sweep engine")
    g.add_argument("--workers", type=int_in(0, 64), default=2,
                   help="worker processes, 0..64 (default 2; 0 or 1: in this process, as for annmpc dataset)")
    g.add_argument("--dask-scheduler", metavar="ADDRESS",
                   help="run the tasks on a Dask distributed cluster (tcp://host:8786) instead")


def _check_scheduler(a) -> None:
    """With --dask-scheduler: the scheduler answers, checked before any work (training, C).
    --workers 0 means in this process, as 1 does (annmpc dataset's convention)."""
    a.workers = max(1, a.workers)
    if a.dask_scheduler:
        from ..report.sweep import check_scheduler
        check_scheduler(a.dask_scheduler)


REPRODUCE_CASES = "reproduce takes S1..S50: e.g. S1,S20, S1-S10 or all"


def _repeated(items) -> list:
    """The items that occur more than once, in order of their first repetition."""
    seen, out = set(), []
    for x in items:
        if x in seen and x not in out:
            out.append(x)
        seen.add(x)
    return out


def parse_table3_cases(text: str, flag: str = "--cases") -> list:
    """--cases (--figures): Table III case names, each once (a one-line UsageError saying what is
    taken: the training conditions T1..T70 that other commands take are not Table III cases)."""
    from ..physics.conditions import TEST_CASES, parse_case_list
    if str(text).strip().lower() == "all":
        return list(TEST_CASES)
    parts = comma_list(text)
    if not parts:
        raise UsageError(f"{flag} is empty ({REPRODUCE_CASES})")
    cases = []
    for part in parts:
        try:
            got = parse_case_list(part)
        except ConfigError:
            got = []
        if not got or any(c not in TEST_CASES for c in got):
            raise UsageError(f"{flag}: {part} is not a Table III case{' range' if '-' in part else ''} "
                             f"({REPRODUCE_CASES})")
        cases += got
    twice = _repeated(cases)
    if twice:
        raise UsageError(f"{flag} {text}: {', '.join(twice)} given more than once")
    return cases


def cmd_reproduce(a) -> int:
    from ..learn.pipeline import ensure_model
    from ..report.reproduce import ALL_CONTROLLERS, check_outputs, networks_needed, run_reproduce
    cases = parse_table3_cases(a.cases)
    controllers = tuple(comma_list(a.controllers))
    if not controllers:
        raise UsageError(f"--controllers is empty (choose from {', '.join(ALL_CONTROLLERS)})")
    bad = [c for c in controllers if c not in ALL_CONTROLLERS]
    if bad:
        raise UsageError(f"unknown controller(s) {', '.join(bad)} (choose from {', '.join(ALL_CONTROLLERS)})")
    twice = _repeated(controllers)
    if twice:
        raise UsageError(f"--controllers {a.controllers}: {', '.join(twice)} given more than once")
    if "ann_paper" in controllers and not a.paper_dataset:
        raise UsageError("controller ann_paper needs --paper-dataset DIR")
    if a.paper_dataset and "ann_paper" not in controllers:
        raise UsageError("--paper-dataset trains the network of controller ann_paper: add ann_paper to "
                         "--controllers (without it the dataset would not be read)")
    asked = parse_table3_cases(a.figures, "--figures") if a.figures else []
    if a.figures != DEFAULT_FIGURES and any(c not in cases for c in asked):     # the default: those run of it
        raise UsageError(f"--figures {', '.join(c for c in asked if c not in cases)}: not among the cases run "
                         "(add them to --cases)")
    waveforms = [c for c in asked if c in cases]
    check_outputs(Path(a.out), cases, controllers, waveforms)
    from ..fileio import check_out_dir
    check_out_dir(a.cache, "--cache")
    _check_scheduler(a)
    quiet = a.json
    models = {}
    cache = Path(a.cache)
    need = networks_needed(controllers)          # FS-MPC, in Python or in C, runs no network
    if "ann60" in need:
        models["ann60"], _ = ensure_model(cache, 60, quiet=quiet, workers=a.workers)
    if "ann70" in need:
        models["ann70"], _ = ensure_model(cache, 70, quiet=quiet, workers=a.workers)
    if "ann_paper" in need:
        models["ann_paper"] = _paper_model(cache, a.paper_dataset, quiet)
    out = Path(a.out)
    result = run_reproduce(cases, controllers, models, out, workers=a.workers, scheduler=a.dask_scheduler,
                           waveforms=waveforms, t_end=a.t_end, progress=not quiet)
    if a.json:
        print_json({"summary": result["summary"], "rows": result["rows"], "outputs": result["meta"]["outputs"]})
    else:
        print("\n".join(result["summary"]))
        print(f"wrote {out}/table3.md, table3.csv, table3.json, fig15_thd.png"
              + (f" and {len(waveforms)} waveform figure(s)" if waveforms else ""))
    return 0


def _paper_model(cache: Path, directory, quiet: bool):
    import hashlib

    from ..control.ann import load_model
    from ..fileio import read_cached
    from ..learn.dataset import import_paper_dataset
    from ..learn.pipeline import log
    from ..learn.train import TrainConfig, train
    ds = import_paper_dataset(directory)
    path = cache / f"model-paper-{hashlib.sha256(ds.sha256.encode()).hexdigest()[:16]}.json"
    if read_cached(path, load_model) is None:
        log("train: the paper's published dataset ...", quiet)
        train(ds, TrainConfig(), progress=not quiet).model.save(path)
    return path


def cmd_sweep(a) -> int:
    import numpy as np

    from ..fileio import check_out_file, write_json
    from ..physics.conditions import load_conditions_file
    from ..report.sweep import run_tasks
    if a.controller == "ann" and not a.model:
        raise UsageError("--controller ann needs --model model.json")
    if a.model and a.controller != "ann":
        raise UsageError(f"--model applies to --controller ann (this sweep runs --controller {a.controller}, "
                         "which has no network)")
    if a.seed is not None and not a.monte_carlo:
        raise UsageError("--seed seeds the Monte-Carlo draws: it needs --monte-carlo N (without it nothing is drawn)")
    if a.out:
        check_out_file(a.out, "--out", suffix=".json", inputs=[("--conditions", a.conditions), ("--model", a.model)])
    if (a.mismatch_L or a.mismatch_C) and a.controller != "mpc":
        raise UsageError("model mismatch applies to --controller mpc (the ANN has no model)")
    if (a.mismatch_L or a.mismatch_C) and not a.monte_carlo:
        raise UsageError("--mismatch-L and --mismatch-C are the spreads of the Monte-Carlo samples: they need "
                         "--monte-carlo N (N samples per condition)")
    if a.monte_carlo and not (a.mismatch_L or a.mismatch_C):
        raise UsageError(f"--monte-carlo {a.monte_carlo} draws the controller model's mismatch: give its spread, "
                         "--mismatch-L and/or --mismatch-C (without one every sample is the nominal run)")
    model = None
    if a.controller == "ann":
        from ..control.ann import check_use, load_model_file
        if not Path(a.model).is_file():
            raise UsageError(f"model {a.model} not found")
        model, _sha = load_model_file(Path(a.model))
        if model.computation_delay:
            raise UsageError("the network was trained for a DSP that applies each decision one period late, and "
                             "sweep applies them at once: use `annmpc simulate --computation-delay` or `annmpc sil`")
    # an ANN runs with the rotation of its training data unless a condition's params say otherwise
    conds = load_conditions_file(a.conditions, default_rotation=model.rotation if model is not None else None)
    for c in conds:
        window_end = 0.07 + 2.0 / c.params.f
        if c.t_end < window_end - 1e-12:
            raise UsageError(f"condition {c.name}: t_end = {c.t_end:g} s is shorter than the THD window "
                             f"(0.07 s + 2 cycles = {window_end:g} s)")
        if model is not None:
            check_use(model, c.params, where=f"condition {c.name}")
            if c.params.rotation != model.rotation:
                print(f"warning: condition {c.name}: rotation {c.params.rotation} is not the one the network was "
                      f"trained on ({model.rotation})", file=sys.stderr)
    _check_scheduler(a)
    seed = (0 if a.seed is None else a.seed) if a.monte_carlo else None
    rng = np.random.default_rng(seed)
    tasks = []
    for c in conds:
        n = max(1, a.monte_carlo)
        for i in range(n):
            fl = float(np.exp(rng.normal(0, a.mismatch_L))) if a.monte_carlo else 1.0
            fc = float(np.exp(rng.normal(0, a.mismatch_C))) if a.monte_carlo else 1.0
            tasks.append({"condition": c, "controller": a.controller, "model": a.model, "sample": i,
                          "model_L_factor": fl, "model_C_factor": fc})
    from ..report.reproduce import sweep_task
    t0 = time.perf_counter()
    rows = run_tasks(sweep_task, tasks, workers=a.workers, scheduler=a.dask_scheduler, progress=not a.json,
                     desc="sweep")
    out = {"annmpc_version": __version__, "conditions_file": str(a.conditions), "controller": a.controller,
           "monte_carlo": a.monte_carlo, "mismatch_sigma": {"L": a.mismatch_L, "C": a.mismatch_C}, "seed": seed,
           "wall_s": time.perf_counter() - t0, "rows": rows}
    if a.out:
        write_json(a.out, out)
    if a.json:
        print_json(out)
    else:
        thd = np.array([r["thd_percent"] for r in rows])
        for c in conds:
            sub = np.array([r["thd_percent"] for r in rows if r["condition"] == c.name])
            print(f"{c.name}: THD mean {sub.mean():.3f} %, min {sub.min():.3f}, max {sub.max():.3f} "
                  f"({len(sub)} run{'s' if len(sub) > 1 else ''})")
        print(f"{len(rows)} runs, overall THD median {np.median(thd):.3f} %" + (f"; wrote {a.out}" if a.out else ""))
    return 0


def register(sub) -> None:
    from ..report.reproduce import ALL_CONTROLLERS, DEFAULT_CONTROLLERS
    p = sub.add_parser("reproduce", help="the paper's Table III: 50 cases x controllers, with the paper's figures",
                       description="Simulate the 50 unseen test cases of Table III with FS-MPC, the ANN trained "
                                   "on 60 and 70 conditions, and the generated fixed-point C in the loop; "
                                   "write Markdown, CSV, JSON and figures side by side with the paper's numbers.")
    p.add_argument("--cases", default="all", help="Table III cases, each once: e.g. S1,S20 or S1-S10 (default all 50)")
    p.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS),
                   help=f"comma list from {', '.join(ALL_CONTROLLERS)}, each once (default "
                        f"{','.join(DEFAULT_CONTROLLERS)}); c_ann_q16 runs ann70's network, the FS-MPCs none")
    p.add_argument("--paper-dataset", metavar="DIR",
                   help="the published dataset, to train the network of controller ann_paper (with ann_paper "
                        "among --controllers)")
    p.add_argument("--figures", default=DEFAULT_FIGURES, help="cases to draw waveforms of, among those run (default S1,S20,S33,S49)")
    p.add_argument("--t-end", type=si_value("s", 0.11, 10.0, lo_open=False), default=0.14,
                   help="simulated time per case [s], in [0.11, 10] (the THD window ends at 0.11 s; default 0.14)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"dataset/model cache (default {DEFAULT_CACHE})")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    _add_engine_args(p)
    p.set_defaults(func=cmd_reproduce)

    s = sub.add_parser("sweep", help="run a condition file (optionally Monte-Carlo over L/C mismatch)",
                       description="Simulate every condition of a TOML/JSON file (format of `annmpc dataset "
                                   "--conditions`), optionally N times with the MPC's model L and C drawn "
                                   "log-normally around the plant's (controller-model mismatch). Each run lasts at least "
                                   "0.11 s, so that the 2-cycle THD window from 0.07 s fits.")
    s.add_argument("--conditions", required=True, type=Path, help="condition file (.toml or .json)")
    s.add_argument("--controller", choices=("mpc", "ann"), default="mpc",
                   help="mpc: the paper's FS-MPC (default; the Monte-Carlo mismatch applies to it); "
                        "ann: the network of --model")
    s.add_argument("--model", help="model.json for --controller ann (only with it)")
    s.add_argument("--monte-carlo", type=int_in(0, 100_000), default=0, metavar="N", help="N mismatch samples per condition")
    s.add_argument("--mismatch-L", type=si_value(lo=0.0, hi=2.0, lo_open=False), default=0.0,
                   help="with --monte-carlo: log-normal sigma of the model's L / plant L")
    s.add_argument("--mismatch-C", type=si_value(lo=0.0, hi=2.0, lo_open=False), default=0.0,
                   help="with --monte-carlo: log-normal sigma of the model's C / plant C")
    s.add_argument("--seed", type=int_in(0, 2**63 - 1),
                   help="with --monte-carlo: seed of the draws (default 0)")
    s.add_argument("--out", type=Path, help="write the rows as JSON (not over an input file)")
    s.add_argument("--json", action="store_true",
                   help="print the result (settings and every run's row) as JSON instead of the per-condition summary")
    _add_engine_args(s)
    s.set_defaults(func=cmd_sweep)
