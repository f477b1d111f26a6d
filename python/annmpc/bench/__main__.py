"""``make bench``: the speed goals, measured and written as JSON (never asserted in unit tests).

Each entry: measured value, goal, and whether it was met, on this machine (noisy: small shared
machines; re-run before drawing conclusions).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from .. import __version__, single_threaded_blas


def _timed(fn, repeat: int = 1):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_simulate() -> dict:
    """0.14 s of closed-loop FS-MPC at Ts = 25 us: resistive (goal <= 2 s) and the rectifier."""
    from ..control.mpc import FSMPC
    from ..physics.loads import Rectifier, Resistive
    from ..physics.params import SystemParams
    from ..physics.simulate import run
    p = SystemParams(Ts=25e-6)
    wall_r, _ = _timed(lambda: run(p, Resistive(10.0), FSMPC(p), 0.14), repeat=3)
    wall_n, _ = _timed(lambda: run(p, Rectifier(60.0, 300e-6), FSMPC(p), 0.14), repeat=1)
    return {"simulate_resistive_0.14s_Ts25us": {"wall_s": wall_r, "goal_s": 2.0, "met": wall_r <= 2.0},
            "simulate_rectifier_0.14s_Ts25us": {"wall_s": wall_n, "note": "20 substeps per Ts, no goal set"}}


# Whole-process times measured on this project's machine at commit 036607a, before the package
# layout (issue 14), with hyperfine (10 runs, 2 warm-ups): `python -c "import numpy"` 130.4 ms,
# `annmpc --help` 469.8 ms, `annmpc simulate --case S1` 522.2 ms. Machines differ, so the goals
# are ratios to a bare numpy import measured in the same run; the simulate goal is also measured
# directly against that commit's code, run in the same way in the same session (see
# _baseline_runner).
STARTUP_BASELINE = {"numpy_import_s": 0.1304, "help_s": 0.4698, "simulate_s": 0.5222, "commit": "036607a"}
ROOT = Path(__file__).resolve().parents[3]


# Whether main() set OPENBLAS_NUM_THREADS itself: the start-up runs then get the user's
# environment back (the old code and a bare numpy import as a user runs them; annmpc sets it).
_BLAS_DEFAULTED = False


def _user_env() -> dict:
    env = dict(os.environ)
    if _BLAS_DEFAULTED:
        env.pop("OPENBLAS_NUM_THREADS", None)
    return env


def _process_time(cmd: list, repeat: int = 7) -> float:
    """Median wall time of a whole process (the best of repeats would hide the machine's noise
    less fairly than the median; both runs of a ratio use the same estimator)."""
    return _process_times({"x": cmd}, repeat)["x"]


def _process_times(cmds: dict, repeat: int = 7) -> dict:
    """Median wall time of each command, the commands interleaved round by round so that a slow
    spell of a noisy machine falls on all of them alike; the first round warms the file cache."""
    import statistics
    import subprocess
    times: dict = {k: [] for k in cmds}
    env = _user_env()
    for i in range(repeat + 1):
        for k, cmd in cmds.items():
            t0 = time.perf_counter()
            p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, check=False)
            if p.returncode:
                last = (p.stderr.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
                raise RuntimeError(f"{' '.join(map(str, cmd[-4:]))} failed (status {p.returncode}): {last}")
            if i:
                times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def _baseline_runner(tmp: Path):
    """A script running `annmpc` as it was at STARTUP_BASELINE's commit (its python/ tree from
    git, with this environment's interpreter and packages), or (None, why) without git history.
    Both trees get their bytecode compiled first, so neither run pays for compiling its sources
    (with PYTHONDONTWRITEBYTECODE set, as on this project's machines, nothing else would cache it)."""
    import subprocess
    commit = STARTUP_BASELINE["commit"]
    try:
        arch = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "python/annmpc"],
                              capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        return None, f"commit {commit} not available ({type(e).__name__}): a clone without history?"
    import io
    import tarfile
    with tarfile.open(fileobj=io.BytesIO(arch)) as tf:     # our own history, but filtered where possible
        tf.extractall(tmp, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    src = tmp / "python"
    script = tmp / "annmpc_baseline.py"
    script.write_text("import sys\n"
                      f"sys.path.insert(0, {str(src)!r})\n"
                      "import annmpc\n"
                      f"assert annmpc.__file__.startswith({str(src)!r}), annmpc.__file__\n"
                      "from annmpc.cli import main\n"
                      "sys.exit(main())\n")
    for tree in (src, ROOT / "python"):
        p = subprocess.run([sys.executable, "-m", "compileall", "-q", str(tree)], capture_output=True, check=False)
        if p.returncode:
            return None, f"could not compile the bytecode of {tree} (status {p.returncode})"
    return script, None


def bench_startup() -> dict:
    """Start-up cost as whole processes: `annmpc --help` <= 2 x a bare `python -c "import numpy"`;
    `annmpc simulate --case S1` (0.14 s of FS-MPC at 25 us) <= half its time before the layout,
    measured against that commit's code in the same session, and as a ratio to the numpy import
    (<= half the ratio recorded at that commit)."""
    import tempfile
    exe = str(Path(sys.executable).with_name("annmpc"))
    sim = [exe, "simulate", "--case", "S1"]
    with tempfile.TemporaryDirectory(prefix="annmpc-bench-") as tmp:
        script, why = _baseline_runner(Path(tmp))
        cmds = {"numpy": [sys.executable, "-c", "import numpy"], "help": [exe, "--help"], "simulate": sim}
        if script is not None:
            try:
                t = _process_times({**cmds, "baseline": [sys.executable, str(script), *sim[1:]]}, repeat=9)
            except RuntimeError as e:            # the old code no longer runs here: no direct ratio
                script, why = None, f"the baseline run failed: {e}"
        if script is None:
            t = _process_times(cmds, repeat=9)
    t_sci = _process_time([sys.executable, "-c", "import scipy.linalg"])
    t_np, t_help, t_sim = t["numpy"], t["help"], t["simulate"]
    base = STARTUP_BASELINE
    sim_ratio, sim_ratio0 = t_sim / t_np, base["simulate_s"] / base["numpy_import_s"]
    simulate = {"wall_s": t_sim, "numpy_import_s": t_np, "ratio_to_numpy_import": sim_ratio,
                "before_layout_ratio": sim_ratio0, "goal_ratio": sim_ratio0 / 2,
                "met_ratio_to_numpy_import": sim_ratio <= sim_ratio0 / 2}
    if script is not None:
        t_base = t["baseline"]
        simulate.update({"baseline_commit": base["commit"], "baseline_wall_s": t_base,
                         "baseline_ratio_to_numpy_import": t_base / t_np,
                         "ratio_to_baseline": t_sim / t_base, "goal_ratio_to_baseline": 0.5,
                         "met_ratio_to_baseline": t_sim / t_base <= 0.5})
    else:
        simulate["baseline_skipped"] = why
    # The criterion is half the old run's time: measured directly when the old code is
    # at hand; the ratio to the numpy import (against the ratio recorded at that commit) otherwise.
    simulate["met"] = simulate.get("met_ratio_to_baseline", simulate["met_ratio_to_numpy_import"])
    simulate.update({"scipy_linalg_import_s": t_sci,
                     "note": ("median of 9 interleaved runs, bytecode compiled for both trees, the environment as "
                              "the user has it (annmpc sets OPENBLAS_NUM_THREADS itself); scipy.linalg's "
                              "package import (scipy_linalg_import_s) is not part of the run: physics.discrete "
                              "loads only scipy's expm kernel")})
    return {
        "startup_help": {"wall_s": t_help, "numpy_import_s": t_np, "ratio_to_numpy_import": t_help / t_np,
                         "goal_ratio": 2.0, "met": t_help / t_np <= 2.0,
                         "before_layout_ratio": base["help_s"] / base["numpy_import_s"]},
        "startup_simulate_S1": simulate,
    }


# python/annmpc/bench/__main__.py -> the project root is parents[3]; shared/ sits beside it
REFERENCE = ROOT.parent / "shared" / "reference" / "ann-mpc-dataset"


def _entry(d: dict) -> dict:
    """Normalise a learn-benchmark record to the {value, goal, met} shape."""
    out = dict(d)
    if "meets_goal" in out:
        out["met"] = bool(out.pop("meets_goal")) and bool(out.get("meets_accuracy_goal", True))
    return out


def bench_learn() -> dict:
    """Dataset regeneration (<= 20 s on 2 cores) and SCG training on the paper's data (<= 90 s,
    test accuracy >= 0.725), plus the closed-loop check of a model trained on our own data."""
    from . import learn as bl
    out = {"dataset70_regeneration": _entry(bl.bench_dataset(workers=2))}
    if (REFERENCE / "Input_8Features").is_dir():
        out["train_scg_paper_dataset"] = _entry(bl.bench_train_paper(REFERENCE))
        base = bl.bench_train_paper(REFERENCE, precondition="none")
        out["train_scg_paper_dataset_matlab_baseline"] = {
            k: base[k] for k in ("wall_s", "test_accuracy", "best_epoch", "epochs_run", "stop_reason", "optimizer")}
    else:
        out["train_scg_paper_dataset"] = {"skipped": f"paper dataset not found at {REFERENCE}"}
    cl = bl.bench_closed_loop()
    out["ann_own70_closed_loop_S1_S11_S20_S31"] = {**cl, "met": cl["all_ok"]}
    return out


def bench_sil() -> dict:
    """>= 100,000 controller steps per second with C in the loop (resistive load)."""
    from .sil import bench_entries
    return bench_entries()


def bench_expert() -> dict:
    """FS-MPC expert per horizon 1-3 (delay compensation): FSMPC.step and the dataset batch."""
    from .expert import bench_expert as run_expert
    return run_expert()


def bench_reproduce() -> dict:
    """The full 50-case Table III reproduction (<= 5 min on 2 cores), models from the cache."""
    from ..learn.pipeline import ensure_model
    from ..physics.conditions import TEST_CASES
    from ..report.reproduce import DEFAULT_CONTROLLERS, run_reproduce
    cache = Path("build") / "cache"
    t0 = time.perf_counter()
    models = {"ann60": ensure_model(cache, 60, quiet=True)[0], "ann70": ensure_model(cache, 70, quiet=True)[0]}
    t_models = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = run_reproduce(list(TEST_CASES), DEFAULT_CONTROLLERS, models, Path("build") / "bench-reproduce",
                        workers=2, progress=False)
    wall = time.perf_counter() - t0
    return {"reproduce_table3_50_cases": {"wall_s": wall, "goal_s": 300.0, "met": wall <= 300.0,
                                          "controllers": list(DEFAULT_CONTROLLERS), "rows": len(res["rows"]),
                                          "model_preparation_s (not timed in the goal)": t_models}}


def bench_porting() -> dict:
    """The porting kit: golden vectors of every controller (part of `make firmware`, goal <= 3 s)
    and the lockstep with the controller as ARM code in the emulated Cortex-M4F (no goal)."""
    import tempfile

    from ..codegen.firmware import FirmwareOptions, build
    from ..physics.loads import Resistive
    from ..physics.params import SystemParams
    from ..control.ann import feature_names
    from ..report.budget import synthetic_model
    from ..verify import golden
    model = synthetic_model(feature_names(False), 15)     # a random network: its weights do not change the timing
    p = SystemParams()
    bundle = build(model, p, FirmwareOptions())
    wall_g, _ = _timed(lambda: golden.golden_sets(bundle, model, p, FirmwareOptions()), repeat=2)
    out = {"golden_vectors_5_controllers": {"wall_s": wall_g, "goal_s": 3.0, "met": wall_g <= 3.0,
                                            "steps_per_controller": golden.STEPS}}
    try:
        from ..verify import firmware as vf
        from ..verify.lockstep import lockstep
        from ..verify.targets import M4Backend
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp) / "gen"
            mpath = Path(tmp) / "model.json"
            model.save(mpath)
            golden.generate_firmware(model, p, d, extra={"model_file": str(mpath)})
            fw = vf.Firmware(d)
            pair = vf.make_pair(fw, "annmpc_mpc_q32", p, backend=M4Backend())
            t0 = time.perf_counter()
            lr = lockstep(p, Resistive(10.0), pair.reference, pair.c, 0.3)
            wall = time.perf_counter() - t0
        out["sil_cortex_m4_mpc_q32"] = {"steps": lr.stats["steps"], "wall_s": wall,
                                        "c_steps_per_s": lr.stats["c_steps_per_s"],
                                        "loop_steps_per_s": lr.stats["steps"] / wall, "bit_exact": lr.stats["bit_exact"]}
    except Exception as e:                   # no clang / unicorn on this machine
        out["sil_cortex_m4_mpc_q32"] = {"skipped": str(e).splitlines()[0] if str(e) else type(e).__name__}
    return out


HARDWARE_GOAL_S = 300.0                          # issue 11: <= 5 minutes cold on 2 cores
HARDWARE_ACCURACY_GOAL = {1: 0.99, 3: 0.97}


def bench_hardware() -> dict:
    """The hardware profile, cold, per horizon on the default plant: the expert's dataset over the
    envelope, each DAgger round's roll-out and training, test accuracy on held-out trajectories."""
    import tempfile

    from ..learn.hardware import hardware_spec_from
    from ..learn.pipeline import ensure_hardware_model
    from ..physics.params import SystemParams
    out = {}
    for h in (1, 2, 3):
        with tempfile.TemporaryDirectory() as tmp:
            spec = hardware_spec_from(SystemParams(), horizon=h)
            t0 = time.perf_counter()
            _path, rep = ensure_hardware_model(Path(tmp), spec, quiet=True)
            wall = time.perf_counter() - t0
        goal = HARDWARE_ACCURACY_GOAL.get(h)
        out[f"hardware_profile_h{h}_cold"] = {
            "wall_s": wall, "goal_s": HARDWARE_GOAL_S, "network": f"{len(spec.feature_names)}-{spec.training['hidden']}-7",
            "dataset_s": rep["dataset_s"], "dagger_rounds": spec.training["dagger_rounds"],
            "rounds": [{k: r[k] for k in ("round", "rows", "test_accuracy", "train_s", "rollout_s", "epochs_run")}
                       for r in rep["rounds"]],
            "test_accuracy": rep["test_accuracy"], "accuracy_goal": goal,
            "met": wall <= HARDWARE_GOAL_S and (goal is None or rep["test_accuracy"] >= goal)}
    return out


BENCHES = [bench_startup, bench_simulate, bench_expert, bench_sil, bench_porting, bench_learn, bench_hardware,
           bench_reproduce]


def main(argv=None) -> int:
    global _BLAS_DEFAULTED
    _BLAS_DEFAULTED = single_threaded_blas()  # as the commands run (before the benchmarks load numpy)
    ap = argparse.ArgumentParser(prog="python -m annmpc.bench", description=__doc__)
    ap.add_argument("--out", default="build/bench.json")
    ap.add_argument("--only", help="comma-separated benchmark function names")
    a = ap.parse_args(argv)
    from ..errors import ConfigError
    from ..fileio import check_out_file
    names = [fn.__name__ for fn in BENCHES]
    try:
        check_out_file(a.out, "--out")                     # before minutes of benchmarks
        unknown = [n for n in (a.only.split(",") if a.only else []) if n not in names]
        if unknown:
            raise ConfigError(f"--only: unknown benchmark(s) {', '.join(unknown)} (choose from {', '.join(names)})")
    except ConfigError as e:
        print(f"python -m annmpc.bench: error: {e}", file=sys.stderr)
        return 2
    results = {"annmpc_version": __version__, "python": platform.python_version(), "cpus": os.cpu_count(),
               "machine": platform.machine(), "results": {}}
    for fn in BENCHES:
        if a.only and fn.__name__ not in a.only.split(","):
            continue
        print(f"bench: {fn.__name__} ...", file=sys.stderr, flush=True)
        results["results"].update(fn())
    from ..fileio import write_json
    write_json(a.out, results)
    for k, v in results["results"].items():
        mark = "" if "met" not in v else ("  ok" if v["met"] else "  MISSED")
        val = {kk: vv for kk, vv in v.items() if kk not in ("met",)}
        print(f"{k}: {json.dumps(val)}{mark}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
