"""The hardware profile: a network for the firmware's own plant on the delay-compensated expert."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from annmpc.control import features as feat
from annmpc.control.ann import check_use, load_model
from annmpc.control.mpc import FSMPC, MPCModel, MPCOptions, decide, io_estimate
from annmpc.errors import ConfigError
from annmpc.learn.dataset import build_dataset
from annmpc.learn.hardware import FEATURE_SETS, HardwareSpec, envelope, relabel, train_hardware
from annmpc.learn.pipeline import hardware_keys
from annmpc.physics.conditions import Condition
from annmpc.physics.loads import OpenCircuit, Rectifier, Resistive
from annmpc.physics.params import SystemParams
from annmpc.physics.simulate import run
from annmpc.physics.vectors import SWITCH_STATES
from annmpc.verify.cases import parse_loads
from conftest import run_cli

P = SystemParams()


@pytest.mark.parametrize("horizon", [1, 3])
def test_the_network_inputs_are_all_the_expert_decides_on(horizon):
    """On the expert's own closed loop (one-period delay), its decision recomputed from the 13
    network inputs alone (if, vc, vref at k; if, vc at k-1; the applied vector's switch states)
    equals the decision it took: nothing the expert uses is missing from them."""
    opts = MPCOptions(delay_comp=True, horizon=horizon)
    conds = [Condition("r", P, Resistive(12.0), 0.02), Condition("d", P, Rectifier(40.0, 300e-6), 0.02)]
    names = FEATURE_SETS["expert"]
    ds = build_dataset(conds, features=names, options=opts, workers=0, progress=False)
    col = {n: ds.X[:, names.index(n)] for n in names}
    c = lambda a, b: col[a] + 1j * col[b]                                           # noqa: E731
    S = np.stack([col["sa_applied"], col["sb_applied"], col["sc_applied"]], axis=1).astype(int)
    applied = np.array([SWITCH_STATES.index(tuple(s)) for s in S])
    model = MPCModel.from_params(P)
    io = io_estimate(model, c("if_alpha_prev", "if_beta_prev"), c("vc_alpha_prev", "vc_beta_prev"),
                     c("vc_alpha", "vc_beta"))
    y = decide(model, opts, c("if_alpha", "if_beta"), c("vc_alpha", "vc_beta"), io, c("vref_alpha", "vref_beta"),
               applied)
    assert np.array_equal(y, ds.y)


def test_relabel_reproduces_the_expert_on_its_own_trajectory():
    spec = HardwareSpec(P, horizon=2)
    res = run(P, Resistive(20.0), FSMPC(P, spec.expert()), 0.03, computation_delay=True)
    assert np.array_equal(res.applied[1:], res.decisions[:-1]) and res.applied[0] == 6    # k decided, k+1 applied
    applied = feat.applied_from_decisions(res.decisions)
    assert np.array_equal(applied, res.applied)
    assert np.array_equal(relabel(spec, P, res.inputs, applied), res.decisions)


def test_cache_keys_follow_what_the_network_depends_on():
    base = HardwareSpec(P)
    d0, m0 = hardware_keys(base)
    assert hardware_keys(HardwareSpec(P)) == (d0, m0)
    for other in (HardwareSpec(P.with_(Ts=28e-6)), HardwareSpec(P.with_(L=3e-3)), HardwareSpec(P.with_(Vref=220.0)),
                  HardwareSpec(P, horizon=3), HardwareSpec(P, lambda_u=5.0), HardwareSpec(P, rated_R=20.0)):
        d, m = hardware_keys(other)
        assert d != d0 and m != m0
    d, m = hardware_keys(HardwareSpec(P, hidden=9))            # the data stays, the model changes
    assert d == d0 and m != m0
    d, m = hardware_keys(HardwareSpec(P, dagger_rounds=2))
    assert d == d0 and m != m0
    d, m = hardware_keys(HardwareSpec(P, max_fail=30))
    assert d == d0 and m != m0
    d, m = hardware_keys(HardwareSpec(P, epochs=4000))
    assert d == d0 and m != m0
    d, m = hardware_keys(HardwareSpec(P, targets="soft"))
    assert d == d0 and m != m0


def test_cache_keys_follow_the_code(monkeypatch, tmp_path):
    """A change of the code that computes datasets and models (the expert, the plant, training)
    changes every key, so a cache built by another version of it is never reused; the
    fingerprint reads the physics, control and learn sources."""
    from annmpc.learn import pipeline
    d0, m0 = hardware_keys(HardwareSpec(P))
    monkeypatch.setattr(pipeline, "code_fingerprint", lambda: "0" * 16)
    d1, m1 = hardware_keys(HardwareSpec(P))
    assert d1 != d0 and m1 != m0
    monkeypatch.undo()
    fp = pipeline.code_fingerprint()
    for pkg in pipeline.FINGERPRINTED:                       # each fingerprinted folder holds sources
        assert list((Path(pipeline.__file__).parents[1] / pkg).glob("*.py")), pkg
    src = tmp_path / "annmpc"                                # an edited copy gives another fingerprint
    shutil.copytree(Path(pipeline.__file__).parents[1], src, ignore=shutil.ignore_patterns("__pycache__"))
    (src / "learn" / ".#pipeline.py").symlink_to("nobody@host.1234:1")   # an editor's lock: ignored
    (src / "control" / "mpc.py").write_text((src / "control" / "mpc.py").read_text() + "\n# edited\n")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import annmpc; "
            "assert annmpc.__file__.startswith(sys.argv[1]); "
            "from annmpc.learn.pipeline import code_fingerprint; print(code_fingerprint())")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() != fp and len(out.stdout.strip()) == 16


def test_envelope_spans_the_plant():
    conds = envelope(HardwareSpec(P))
    kinds = {c.load.kind for c in conds} | {ld.kind for c in conds for _t, ld in c.steps}
    assert kinds == {"open", "resistive", "rl", "rectifier"}
    assert {c.params.Vref for c in conds} == {50.0, 100.0, 150.0, 200.0}
    assert all((c.params.Ts, c.params.L, c.params.C, c.params.Vdc) == (P.Ts, P.L, P.C, P.Vdc) for c in conds)
    assert any(c.steps for c in conds)


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    spec = HardwareSpec(P, hidden=6, dagger_rounds=1, small=True, t_run=0.04)
    model, report = train_hardware(spec, workers=0)
    path = tmp_path_factory.mktemp("hw") / "model.json"
    model.save(path)
    return path, report


def test_small_envelope_end_to_end(small_model, tmp_path):
    """Train on a small envelope, generate the firmware, and run it in the loop on the plant with
    the delay: the MPC generated is the network's expert, fixed point bit-exact, the ANN close to
    its expert."""
    path, report = small_model
    model = load_model(path)
    assert model.profile == "hardware" and model.computation_delay and model.plant["Ts"] == P.Ts
    assert model.expert["delay_comp"] and model.features == FEATURE_SETS["expert"]
    assert len(report["rounds"]) == 2 and report["test_accuracy"] > 0.9
    fw = tmp_path / "fw"
    out = json.loads(run_cli("firmware", "--model", path, "--out", fw, "--golden-steps", "20", "--json").stdout)
    assert out["profile"] == "hardware" and out["model_file"] == str(path)
    man = json.loads((fw / "manifest.json").read_text())
    assert man["mpc_options"]["delay_comp"] is True and man["model"]["profile"] == "hardware"
    # no --delay: the firmware's network was trained for the delay, so sil applies it by default
    p = run_cli("sil", "--firmware", fw, "--loads", "R=10", "--adc-bits", "12",
                "--t-end", "0.11", "--controllers", "ann_q16,ann_f32", "--json")
    rep = json.loads(p.stdout)
    assert rep["realism"]["delay"] is True and "--delay on" in p.stderr
    refused = run_cli("sil", "--firmware", fw, "--no-delay", "--t-end", "0.11", check=False)
    assert refused.returncode == 2 and "one period late: add --delay" in refused.stderr
    a = rep["acceptance"]
    assert a["fixed_bit_exact"] and a["float32_unexplained"] == 0
    row = next(r for r in rep["rows"] if r["controller"] == "annmpc_ann_q16")
    assert row["case"] == "R=10" and row["thd_expert"] > 0 and abs(row["v1_c_ratio"] - 1) < 0.05


def test_mismatched_use_is_refused(small_model, tmp_path):
    path, _ = small_model
    model = load_model(path)
    with pytest.raises(ConfigError, match="one period late: add --computation-delay"):
        check_use(model, P, computation_delay=False)
    with pytest.raises(ConfigError, match="trained for Ts = 30 us, not 25 us"):
        check_use(model, P.with_(Ts=25e-6), computation_delay=True)
    with pytest.raises(ConfigError, match="above the rated"):
        check_use(model, P.with_(Vref=250.0), computation_delay=True)
    check_use(model, P.with_(Vref=100.0), computation_delay=True)             # inside the envelope
    cond = tmp_path / "c.json"                  # sweep applies decisions at once: refused
    cond.write_text(json.dumps({"conditions": [{"name": "r", "load": {"kind": "resistive", "R": 10},
                                                "t_end": 0.11}]}))
    for args in (["simulate", "--controller", "ann", "--model", path, "--Ts", "25u"],
                 ["simulate", "--controller", "ann", "--model", path, "--computation-delay", "--L", "3m"],
                 ["firmware", "--model", path, "--Ts", "25u", "--out", tmp_path / "x"],
                 ["sweep", "--controller", "ann", "--model", path, "--conditions", cond]):
        p = run_cli(*args, check=False)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr, args
    assert not (tmp_path / "x").exists()
    ok = json.loads(run_cli("simulate", "--controller", "ann", "--model", path, "--computation-delay",
                            "--load", "open", "--json").stdout)
    assert abs(ok["v1_peak_V"] / ok["vref_peak_V"] - 1) < 0.05
    # without --computation-delay simulate applies the delay the network was trained for
    taken = json.loads(run_cli("simulate", "--model", path, "--load", "open", "--json").stdout)
    assert taken["computation_delay"] is True and taken["from_model"]["computation_delay"] is True
    assert taken["thd_percent"] == ok["thd_percent"]


def test_hardware_options_are_checked_before_any_work(tmp_path):
    cache = tmp_path / "cache"
    for args, msg in ((["--profile", "hardware", "--measured-io"], "--measured-io"),
                      (["--profile", "hardware", "--delay-comp"], "implied"),
                      (["--rated-R", "5"], "apply to --profile hardware"),
                      (["--max-fail", "30"], "apply to --profile hardware"),
                      (["--profile", "hardware", "--max-fail", "0"], "--max-fail"),
                      (["--epochs", "4000"], "apply to --profile hardware"),
                      (["--profile", "hardware", "--epochs", "0"], "--epochs"),
                      (["--targets", "soft"], "apply to --profile hardware"),
                      (["--profile", "hardware", "--targets", "fuzzy"], "--targets"),
                      (["--profile", "hardware", "--horizon", "4"], "--horizon"),
                      (["--profile", "hardware", "--rated-R", "-1"], "--rated-R"),
                      # options that shape the trained network contradict --model (they were ignored)
                      (["--profile", "hardware", "--model", "m.json", "--max-fail", "30"], "--max-fail shapes"),
                      (["--model", "m.json", "--hidden", "12"], "--hidden shapes"),
                      (["--profile", "hardware", "--model", "m.json", "--hidden", "9", "--dagger-rounds", "2"],
                       "--hidden, --dagger-rounds shape")):
        p = run_cli("firmware", *args, "--cache", cache, "--out", tmp_path / "fw", check=False)
        assert p.returncode == 2 and msg in p.stderr and len(p.stderr.strip().splitlines()) == 1, (args, p.stderr)
    assert not cache.exists()


def test_parse_loads():
    cs = parse_loads("R=10 open rl=100,10m;rectifier=60,300u", P)
    assert [c.load.kind for c in cs] == ["resistive", "open", "rl", "rectifier"]
    assert cs[2].load.L_load == pytest.approx(0.01) and cs[3].load.C_nl == pytest.approx(300e-6)
    for bad in ("", "R=", "rl=100", "cap=3", "R=10 R=10", "rectifier=60"):
        with pytest.raises(ConfigError):
            parse_loads(bad, P)
    assert isinstance(parse_loads("open", P)[0].load, OpenCircuit)


def test_default_training_follows_the_horizon():
    from annmpc.learn.hardware import DEFAULT_TRAINING, hardware_spec_from
    for h in (1, 2, 3):
        spec = hardware_spec_from(P, horizon=h, hidden=None)
        assert spec.training["hidden"] == DEFAULT_TRAINING[h]["hidden"]
        assert spec.training == DEFAULT_TRAINING[h]
        # the defaults given explicitly are the same network (same cache keys)
        assert hardware_keys(HardwareSpec(P, horizon=h, **DEFAULT_TRAINING[h])) == hardware_keys(spec)
    assert hardware_spec_from(P, horizon=3, hidden=5).training["hidden"] == 5
    assert hardware_spec_from(P, horizon=3, targets="hard", max_fail=6).training["targets"] == "hard"


def test_replacing_the_horizon_takes_the_new_horizons_defaults():
    """A spec derived with dataclasses.replace: the settings left out follow the new horizon
    (before, the old horizon's defaults were filled into the fields and carried over)."""
    import dataclasses

    from annmpc.learn.hardware import DEFAULT_TRAINING
    h3 = dataclasses.replace(HardwareSpec(P, horizon=1), horizon=3)
    assert h3.training == DEFAULT_TRAINING[3] != DEFAULT_TRAINING[1]
    assert hardware_keys(h3) == hardware_keys(HardwareSpec(P, horizon=3))
    given = dataclasses.replace(HardwareSpec(P, horizon=1, hidden=9), horizon=3)   # given values stay
    assert given.training == {**DEFAULT_TRAINING[3], "hidden": 9}
    with pytest.raises(ConfigError, match="--hidden"):
        dataclasses.replace(h3, hidden=0)


def test_cached_hardware_inputs_are_the_networks_features_of_its_dataset(tmp_path):
    # what `annmpc firmware --profile hardware` measures the tanh tables' decision agreement on
    from annmpc.learn import pipeline
    from annmpc.learn.dataset import Dataset
    spec = HardwareSpec(P, horizon=3)
    assert pipeline.cached_hardware_inputs(tmp_path, spec) is None           # nothing cached: no figure
    full = FEATURE_SETS["full"]
    X = np.arange(5.0 * len(full)).reshape(5, len(full))
    Dataset(X, np.zeros(5, np.int64), np.zeros(5, np.int32), np.arange(5) * P.Ts, envelope(spec)[:1], full,
            "annmpc-hardware", {}).save(pipeline._hardware_paths(tmp_path, spec)[1])
    got = pipeline.cached_hardware_inputs(tmp_path, spec)
    assert len(spec.feature_names) == 13 < len(full)
    np.testing.assert_array_equal(got, X[:, [full.index(f) for f in spec.feature_names]])


class _Stop(Exception):
    pass


def test_training_options_reach_the_trainer(monkeypatch):
    # --hidden, --seed, --max-fail and --epochs of the hardware profile are what SCG runs with
    from annmpc.learn import train as T
    from annmpc.learn.hardware import expert_dataset
    seen = []

    def fake(ds, cfg, **_k):
        seen.append(cfg)
        raise _Stop
    spec = HardwareSpec(P, small=True, t_run=0.04, hidden=5, seed=3, max_fail=30, epochs=4000, dagger_rounds=0)
    ds = expert_dataset(spec, workers=1)
    monkeypatch.setattr(T, "train", fake)
    with pytest.raises(_Stop):
        train_hardware(spec, dataset=ds, workers=1)
    assert [(c.hidden, c.seed, c.max_fail, c.epochs, c.optimizer, c.soft_alpha) for c in seen] == \
        [(5, 3, 30, 4000, "scg", 0.0)]


def test_soft_targets_train_a_hardware_network():
    # --targets soft end to end on a tiny envelope with a DAgger round (costs of the visited states too)
    from annmpc.learn.hardware import SOFT_ALPHA, expert_dataset
    spec = HardwareSpec(P, horizon=2, small=True, t_run=0.04, hidden=6, epochs=40, dagger_rounds=1, targets="soft")
    model, report = train_hardware(spec, dataset=expert_dataset(spec, workers=1), workers=1)
    rounds = report["rounds"]
    assert len(rounds) == 2 and all(r["soft_temperature"] > 0 for r in rounds)
    assert rounds[0]["test_accuracy"] > 0.5
    assert model.meta["training"]["optimizer"]["soft_alpha"] == SOFT_ALPHA
    assert model.meta["hardware"]["spec"]["targets"] == "soft"


@pytest.mark.parametrize("horizon", [1, 3])
def test_first_costs_rank_the_experts_label_first(horizon):
    # the soft targets' costs: argmin over the 7 first vectors (first minimum) is the label
    from annmpc.learn.hardware import expert_dataset, first_costs, soft_targets
    spec = HardwareSpec(P, horizon=horizon, small=True, t_run=0.04)
    ds = expert_dataset(spec, workers=1).select(spec.feature_names)
    J1 = first_costs(spec, ds.conditions, spec.feature_names, ds.X, ds.cond_id)
    assert J1.shape == (ds.n_samples, 7) and np.array_equal(np.argmin(J1, axis=1), ds.y)
    q, T = soft_targets(J1, np.arange(ds.n_samples))
    assert T > 0 and np.allclose(q.sum(axis=1), 1) and np.array_equal(np.argmax(q, axis=1), ds.y)
    if horizon == 3:
        # DAgger-style rows: vectors the expert did not choose, relabelled; another column order,
        # conditions interleaved, more than one 4096-row chunk per condition
        full = expert_dataset(spec, workers=1)
        rng = np.random.default_rng(5)
        Xs, ys, cs = [], [], []
        for i, c in enumerate(full.conditions[:2]):
            X8 = full.X[full.cond_id == i][:, :8]
            X8 = np.concatenate([X8] * 4)[:5000]
            applied = rng.integers(0, 7, len(X8))
            Xs.append(feat.build(FEATURE_SETS["full"], X8, applied))
            ys.append(relabel(spec, c.params, X8, applied))
            cs.append(np.full(len(X8), i))
        X, y, cid = np.concatenate(Xs), np.concatenate(ys), np.concatenate(cs)
        order, cols = rng.permutation(len(y)), rng.permutation(len(FEATURE_SETS["full"]))
        names = [FEATURE_SETS["full"][j] for j in cols]
        J = first_costs(spec, full.conditions, names, X[order][:, cols], cid[order])
        assert np.array_equal(np.argmin(J, axis=1), y[order])
        with pytest.raises(ConfigError, match="vref_beta"):
            first_costs(spec, full.conditions, [n for n in names if n != "vref_beta"], X[:, :-1], cid)
