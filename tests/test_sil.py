"""Software in the loop: the generated C (built with cffi from a freshly generated firmware
folder) in the plant simulation, in lockstep with its Python references."""
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from annmpc.codegen import ann_gen  # noqa: E402
from annmpc.codegen.firmware import FirmwareOptions, generate  # noqa: E402
from annmpc.control.mpc import FSMPC, MPCOptions  # noqa: E402
from annmpc.errors import ConfigError  # noqa: E402
from annmpc.physics.loads import Resistive  # noqa: E402
from annmpc.physics.params import SystemParams  # noqa: E402
from annmpc.physics.simulate import run, summary  # noqa: E402
from annmpc.verify import cases, firmware, lockstep, realism, roundoff, sil  # noqa: E402
from annmpc.verify.cbuild import CController  # noqa: E402
from conftest import run_cli  # noqa: E402
from gen_probe import random_model  # noqa: E402

TRAIN_CONDITIONS = ("T21", "T23", "T24", "T25", "T27", "T29")    # Ts 30 us, resistive


def _have_cc() -> bool:
    return any(shutil.which(c) for c in (os.environ.get("CC", "cc"), "gcc", "clang"))


pytestmark = pytest.mark.skipif(not _have_cc(), reason="no C compiler (cc, gcc or clang) for the cffi build")


def _tiny_model():
    """A small trained model if training is available (torch), else a random one."""
    try:
        import torch  # noqa: F401

        from annmpc.learn.dataset import build_dataset
        from annmpc.learn.train import TrainConfig, train
    except ImportError:
        return random_model(), "random"
    ds = build_dataset(list(TRAIN_CONDITIONS), progress=False, workers=0)
    return train(ds, TrainConfig(hidden=15, epochs=300, seed=0)).model, "trained"


def _firmware(d: Path, model, opts=FirmwareOptions(), params=SystemParams()) -> Path:
    mpath = d.with_suffix(".model.json")
    model.save(mpath)
    generate(model, params, d, opts, model_sha256=hashlib.sha256(mpath.read_bytes()).hexdigest(),
             extra={"model_file": str(mpath)})
    return d


@pytest.fixture(scope="module")
def tiny_model():
    return _tiny_model()


@pytest.fixture(scope="module")
def fw_dir(tmp_path_factory, tiny_model):
    return _firmware(tmp_path_factory.mktemp("sil") / "gen", tiny_model[0])


@pytest.fixture(scope="module")
def fw(fw_dir):
    return firmware.Firmware(fw_dir)


@pytest.fixture(scope="module")
def fw_options(tmp_path_factory):
    """Delayed-input ANN (16 inputs) and FS-MPC with delay compensation and horizon 2."""
    d = tmp_path_factory.mktemp("sil_opts") / "gen"
    return firmware.Firmware(_firmware(d, random_model(inputs=16, seed=2),
                                  FirmwareOptions(mpc=MPCOptions(delay_comp=True, horizon=2))))


@pytest.fixture(scope="module")
def fw_h3(tmp_path_factory):
    """FS-MPC at horizon 3 with delay compensation and a switching term (the ANN is not used)."""
    d = tmp_path_factory.mktemp("sil_h3") / "gen"
    return firmware.Firmware(_firmware(d, random_model(seed=4),
                                       FirmwareOptions(mpc=MPCOptions(horizon=3, delay_comp=True, lambda_u=5.0))))


def _lockstep(fw, name, case, t_end, apply="c", adc=None, delay=False, model_L=None, model_C=None):
    c = cases.get_case(case)
    kind = fw.entry(name)["kind"]
    params = firmware.case_params(fw, c, kind)
    pair = firmware.make_pair(fw, name, params, model_L, model_C)
    return lockstep.lockstep(params, c.load, pair.reference, pair.c, t_end, apply=apply,
                        adc=adc(params) if callable(adc) and not isinstance(adc, realism.ADC) else adc, delay=delay,
                        float_reference=pair.float_reference, exact_reference=pair.exact_reference), pair


# ------------------------------------------------------------------ fixed point == emulation
@pytest.mark.parametrize("name,case,t_end,apply,with_realism", [
    ("annmpc_ann_q32", "S1", 0.04, "c", None),
    ("annmpc_ann_q16", "S33", 0.03, "python", None),
    ("annmpc_mpc_q32", "RL", 0.04, "c", "adc+delay"),
    ("annmpc_mpc_q32", "S20", 0.03, "python", None),
])
def test_fixed_point_c_equals_emulation(fw, name, case, t_end, apply, with_realism):
    adc = (lambda p: realism.ADC.for_params(p, 12)) if with_realism else None
    lr, _ = _lockstep(fw, name, case, t_end, apply=apply, adc=adc, delay=bool(with_realism))
    st = lr.stats
    assert st["bit_exact"], lr.disagreements[:3]
    assert st["identical_steps"] == st["steps"] == len(lr.u_c)
    assert np.array_equal(lr.dbg_c, lr.dbg_ref)              # every integer logit / cost, every step
    assert st["agree_float"] >= 0.99


def test_fixed_point_options_equal_emulation(fw_options):
    for name, case, t_end in (("annmpc_ann_q32", "S1", 0.03), ("annmpc_ann_q16", "S20", 0.03),
                              ("annmpc_mpc_q32", "RL", 0.008)):
        lr, _ = _lockstep(fw_options, name, case, t_end, delay=name.startswith("annmpc_mpc"))
        assert lr.stats["bit_exact"], (name, lr.disagreements[:2])
        assert lr.dbg_c.shape[1] == (49 if "_mpc_" in name else 7)


# ------------------------------------------------------------------ float32 == Python
def test_float_mpc_agrees_except_near_ties(fw):
    for case, t_end in (("S1", 0.14), ("S33", 0.04)):
        lr, _ = _lockstep(fw, "annmpc_mpc_f32", case, t_end)
        st = lr.stats
        assert st["unexplained"] == 0, lr.disagreements
        assert st["near_ties"] == st["disagreements"]
        assert st["agree_ref"] >= 0.999
        for d in lr.disagreements:
            assert abs(d["margin"]) <= d["tolerance"]


def test_float_mpc_options_agree_except_near_ties(fw_options):
    lr, _ = _lockstep(fw_options, "annmpc_mpc_f32", "RL", 0.03, delay=True)
    assert lr.stats["unexplained"] == 0 and lr.stats["agree_ref"] >= 0.999


@pytest.mark.parametrize("which", ["default", "options", "h3"])
def test_mpc_cost_bound_covers_the_c(which, fw, fw_options, fw_h3):
    """The float32 rounding bound used to call a disagreement a near tie holds for every
    candidate's cost on random input sequences, and is not vacuous."""
    f = {"default": fw, "options": fw_options, "h3": fw_h3}[which]
    params = f.params
    c = CController(*f.mpc_build(params)[:1], "annmpc_mpc_f32")
    model = FSMPC(params, f.mpc_options).model
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (400, 8)) * np.array([60, 60, 400, 400, 40, 40, 300, 300])
    ratio = []
    prev, applied = np.zeros(8), 6
    c.reset()
    for x in X:
        u = c.step(x)
        J, beta = roundoff.mpc_cost_bounds(model, f.mpc_options, x, prev, applied)
        err = np.abs(np.asarray(c.debug()) - J)
        assert np.all(err <= beta), (err / beta).max()
        ratio.append((err / beta).max())
        prev, applied = x, u
    assert max(ratio) > 0.05          # tight enough to mean something (typically ~0.4)


def test_horizon_three_firmware_in_the_loop(fw_h3):
    """Horizon 3 (343 sequences), delay compensation, switching term, the computation delay:
    float32 C vs the Python expert decision for decision (near ties aside), fixed point bit-exact
    with its emulation under a 12-bit ADC, and close to the float design."""
    lr, _ = _lockstep(fw_h3, "annmpc_mpc_f32", "S1", 0.06, delay=True)
    st = lr.stats
    assert lr.dbg_c.shape == (st["steps"], 343) and np.allclose(lr.dbg_c, lr.dbg_ref, rtol=1e-3, atol=1e-2)
    assert st["agree_ref"] >= 0.9999 and st["unexplained"] == 0, lr.disagreements[:3]
    lr, _ = _lockstep(fw_h3, "annmpc_mpc_q32", "S20", 0.03, adc=lambda p: realism.ADC.for_params(p, 12), delay=True)
    assert lr.stats["bit_exact"] and np.array_equal(lr.dbg_c, lr.dbg_ref), lr.disagreements[:2]
    assert lr.stats["agree_float"] >= 0.99


def test_near_tie_margins_at_horizon_three():
    """The margin of a disagreement compares the best sequence of each first vector."""
    J = np.full((2, 343), 10.0)
    J[0, 2 * 49 + 13], J[0, 5 * 49 + 6] = 1.0, 1.5       # best of l1 = 2 and of l1 = 5
    J[1, 0], J[1, 6 * 49 + 48] = 2.0, 2.25
    m, ref = lockstep._margins_mpc(J, np.array([5, 6]), np.array([2, 0]), 3)
    assert np.allclose(m, [0.5, 0.25]) and np.allclose(ref, [1.0, 2.0])


def test_cli_sil_horizon_three(fw_h3):
    r = run_cli("sil", "--firmware", fw_h3.dir, "--cases", "S20", "--controllers", "mpc_f32,mpc_q32",
                "--t-end", "0.11", "--delay", "--json", "--no-progress")
    rep = json.loads(r.stdout)
    assert rep["mpc_options"]["horizon"] == 3 and rep["mpc_options"]["lambda_u"] == 5.0
    acc = rep["acceptance"]
    assert acc["float32_unexplained"] == 0 and acc["fixed_bit_exact"] and not acc["hard_failure"]
    for row in rep["rows"]:
        assert row["agree_ref"] >= 0.9999 and row["thd_c"] > 0


def test_float_ann_logits_within_float32_bound(fw):
    lr, _ = _lockstep(fw, "annmpc_ann_f32", "S1", 0.14)
    st = lr.stats
    assert st["logits_within_bound"], st["logit_bound_ratio_max"]
    assert st["unexplained"] == 0 and st["agree_ref"] >= 0.9999
    assert st["agree_exact"] >= 0.99          # table tanh vs the model's true tanh
    # wide random inputs too (saturated tanh, large logits)
    c = CController(fw.built, "annmpc_ann_f32")
    X = np.random.default_rng(2).uniform(-1, 1, (2000, 8)) * 1500.0
    Z = np.array([(c.step(x), c.debug())[1] for x in X])
    ref = ann_gen.float_emulate(fw.model, X, fw.tanh)
    assert np.all(np.abs(Z - ref) <= roundoff.ann_logit_bounds(fw.model, X, fw.tanh))


# ------------------------------------------------------------------ closed loop
@pytest.mark.parametrize("name", ["annmpc_mpc_q32", "annmpc_ann_q16"])
def test_closed_loop_thd_fixed_point_s1(fw, tiny_model, name):
    """Steady-state THD with a fixed-point C in the loop vs the Python float reference
    (FSMPC / ANNController) on S1, as ``annmpc sil`` measures it: the mean 2-cycle THD over 20
    consecutive windows (0.07-0.87 s), within 10 % relative. The windows of one run scatter
    (the loop is chaotic), which is why a single window is not the criterion."""
    kind = fw.entry(name)["kind"]
    if kind == "ann" and tiny_model[1] != "trained":
        pytest.skip("the ANN closed loop needs a trained model (torch not installed)")
    rep = sil.run_sil(fw, [cases.get_case("S1")], [name])
    (row,) = rep["rows"]
    assert row["thd_windows"] == 20 and row["t_end_s"] == pytest.approx(0.87)
    assert row["bit_exact"] and row["agree_float"] >= 0.99
    print(f"{name} S1: steady-state dTHD {100 * row['thd_rel_diff']:+.1f} % (2 se {200 * row['thd_rel_se']:.1f} %), "
          f"first window {row['thd_c_first_window']:.4f} vs {row['thd_python_first_window']:.4f}, "
          f"window-to-window sd {100 * row['thd_window_rel_sd_python']:.1f} %")
    assert row["thd_window_rel_sd_python"] > 0.01          # the windows do scatter
    assert abs(row["thd_rel_diff"]) <= 0.10
    assert rep["acceptance"]["thd_fixed_within_10pct"] == {f"{name}@S1": True}


def test_thd_windows_are_the_papers_window_repeated():
    from annmpc.physics import metrics
    from annmpc.physics.simulate import cycle_grid, thd_windows
    p = SystemParams()
    r = run(p, Resistive(10.0), FSMPC(p), 0.16)
    w = thd_windows(r, windows=2)
    assert w[0] == summary(r)["thd_percent"]
    tu, va = cycle_grid(r.t_fine, r.vc_fine.real, p.f)
    assert w[1] == metrics.thd_percent(tu, va, p.f, 0.11, 2) and w[0] != w[1]


def test_run_length_follows_the_windows():
    case = cases.get_case("S1")
    assert sil.run_length(case, None, None) == (pytest.approx(0.87), 20)
    assert sil.run_length(case, None, 5) == (pytest.approx(0.27), 5)
    assert sil.run_length(case, 0.2, None) == (0.2, 3)
    with pytest.raises(ConfigError, match="holds 3 THD window"):
        sil.run_length(case, 0.2, 4)
    with pytest.raises(ConfigError, match="shorter than the THD window"):
        sil.run_length(case, 0.1, None)


# ------------------------------------------------------------------ realism, regeneration
def test_model_mismatch_regenerates_the_mpc_c(fw):
    p = firmware.case_params(fw, cases.get_case("RL"), "fsmpc")
    assert fw.mpc_build(p)[2] == "firmware"
    built, ctxs, src = fw.mpc_build(p, model_L=1.3 * p.L, model_C=0.8 * p.C)
    assert src == "regenerated"
    assert ctxs["annmpc_mpc_f32"]["a21"] != fw.entry("annmpc_mpc_f32")["context"]["a21"]
    lr, pair = _lockstep(fw, "annmpc_mpc_f32", "RL", 0.06, model_L=1.3 * p.L, model_C=0.8 * p.C)
    assert lr.stats["unexplained"] == 0 and lr.stats["agree_ref"] >= 0.999
    assert pair.reference.model.a21 != FSMPC(p).model.a21
    lr, _ = _lockstep(fw, "annmpc_mpc_q32", "RL", 0.02, model_L=1.3 * p.L, model_C=0.8 * p.C)
    assert lr.stats["bit_exact"]


def test_regenerated_mpc_is_the_generators_output(fw, fw_dir, tmp_path):
    """The SIL's per-case MPC sources are byte-identical to what `annmpc firmware` writes for
    that plant with the same options."""
    p = firmware.case_params(fw, cases.get_case("S1"), "fsmpc")
    built, _, src = fw.mpc_build(p)
    assert src == "regenerated"
    m = generate(fw.model, p, tmp_path / "g", FirmwareOptions())
    for e in built.manifest["controllers"]:
        for f in [e["header"], *e["sources"]]:
            assert built.manifest["files"][f] == m["files"][f]
        assert e["context"] == next(c for c in m["controllers"] if c["name"] == e["name"])["context"]


def test_adc_quantiser():
    adc = realism.ADC(12, v_fs=500.0, i_fs=100.0)
    x = np.array([10.0, -3.0, 230.0, -120.0, 5.0, 7.0, 123.456, -78.9])
    y = adc(x)
    assert y[6] == x[6] and y[7] == x[7]                  # the reference is not measured
    a, b = y[2], y[3]
    lsb = 1000.0 / 4096
    for ph in (a, -0.5 * a + 0.5 * 3 ** 0.5 * b, -0.5 * a - 0.5 * 3 ** 0.5 * b):
        assert abs(ph / lsb - round(ph / lsb)) < 1e-9      # each phase on the ADC grid
    assert np.all(np.abs(y[:6] - x[:6]) <= lsb)
    big = adc(np.array([1e4, 0, 0, 0, 0, 0, 0, 0]))        # phases a, b, c = 1e4, -5e3, -5e3 clip
    top, bottom = 2047 * 200.0 / 4096, -100.0
    assert big[0] == pytest.approx(2.0 / 3.0 * (top - bottom))   # Clarke of the clipped phases
    assert big[1] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ConfigError):
        realism.ADC(2, 1.0, 1.0)


def test_stale_model_is_refused(fw_dir, tmp_path):
    other = tmp_path / "other.json"
    random_model(seed=9).save(other)
    with pytest.raises(ConfigError, match="not the model"):
        _ = firmware.Firmware(fw_dir, model_path=other).model


def test_fast_loop_reproduces_simulate_run(fw):
    from annmpc.bench.sil import fast_loop
    p = fw.params
    c = CController(fw.built, "annmpc_mpc_f32")
    ref = run(p, Resistive(10.0), c, 0.03)
    fl = fast_loop(p, Resistive(10.0), c, 0.03)
    assert np.array_equal(fl["decisions"], ref.decisions)


# ------------------------------------------------------------------ CLI
def test_cli_sil_json_and_plot(fw_dir, tmp_path):
    png = tmp_path / "w.png"
    r = run_cli("sil", "--firmware", fw_dir, "--cases", "RL", "--controllers", "mpc_f32,ann_q16",
                "--t-end", "0.11", "--json", "--plot", png, "--no-progress")
    rep = json.loads(r.stdout)
    assert [row["controller"] for row in rep["rows"]] == ["annmpc_mpc_f32", "annmpc_ann_q16"]
    acc = rep["acceptance"]
    assert acc["float32_unexplained"] == 0 and acc["fixed_bit_exact"] and not acc["hard_failure"]
    for row in rep["rows"]:
        assert row["thd_c"] > 0 and row["thd_python"] > 0 and row["c_steps_per_s"] > 0
    assert sorted(Path(p).name for p in rep["plots"]) == ["w-ann_q16-RL.png", "w-mpc_f32-RL.png"]
    assert all(Path(p).stat().st_size > 10_000 for p in rep["plots"])


def test_cli_sil_table(fw_dir):
    r = run_cli("sil", "--firmware", fw_dir, "--cases", "S20", "--controllers", "mpc_q32", "--t-end", "0.11",
                "--no-progress")
    assert "mpc_q32" in r.stdout and "bit-exact on every step" in r.stdout
    assert "C src: fw = the firmware's own C, regen = " in r.stdout          # the columns explained
    assert r.stdout.strip().splitlines()[-1].startswith("verdict: PASS (exit status 0)") and r.returncode == 0


@pytest.mark.parametrize("args,msg", [
    (["--firmware", "/nonexistent/dir"], "run `annmpc firmware --out /nonexistent/dir` first"),
    (["--cases", "S99"], "unknown case"),
    (["--controllers", "nope"], "unknown controller"),
    (["--controllers", "ann_f32", "--model-L", "2m"], "MPC controllers only"),
    (["--adc-bits", "2"], "--adc-bits: must be an integer in 4..24"),
    (["--controllers", "ann_f32", "--model", "/nonexistent/model.json"], "not found"),
    (["--t-end", "0.05", "--controllers", "mpc_f32", "--cases", "RL"], "THD window"),
    (["--t-end", "0.2", "--thd-windows", "9", "--controllers", "mpc_f32", "--cases", "RL"], "holds 3 THD window"),
    (["--thd-windows", "0", "--controllers", "mpc_f32"], "--thd-windows"),
])
def test_cli_sil_usage_errors(fw_dir, args, msg):
    full = args if args[0] == "--firmware" else ["--firmware", str(fw_dir), *args]
    r = run_cli("sil", *full, check=False)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], r.stderr


def test_sil_delay_applies_the_decision_of_k_at_k_plus_1(fw_options):
    """With --delay the C's decision of sample k drives the plant during [k+1, k+2)."""
    lr, _ = _lockstep(fw_options, "annmpc_mpc_f32", "RL", 0.02, delay=True)
    assert lr.sim.applied[0] == 6 and np.array_equal(lr.sim.applied[1:], lr.u_c[:-1])
    lr, _ = _lockstep(fw_options, "annmpc_mpc_f32", "RL", 0.02)
    assert np.array_equal(lr.sim.applied, lr.u_c)


@pytest.mark.parametrize("names", [["annmpc_ann_f32"], ["annmpc_ann_q16", "annmpc_mpc_q32"]])
def test_progress_total_is_the_steps_run(fw, names):
    """The progress bar's total is every plant step run_sil simulates: with the ANN alone its
    expert needs a run of its own (it was left out: `make sil` showed 109 %)."""
    case = cases.get_case("S1")
    done = []
    sil.run_sil(fw, [case], names, t_end=0.11, progress=done.append)
    assert sum(done) == sil.total_steps(fw, [case], names, t_end=0.11)
