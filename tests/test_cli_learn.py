"""``annmpc dataset`` / ``annmpc train`` / ``annmpc simulate --controller ann`` as a user runs them."""
import json

import numpy as np
import pytest

from conftest import cli_in_process, one_line_error_rc, run_cli

SMALL_TOML = """
[[conditions]]
name = "a"
t_end = 0.03
params = { Ts = "30u", L = "3.5m", C = "50u", Vdc = 500, Vref = 200, rotation = "paper" }
load = { kind = "resistive", R = 10 }

[[conditions]]
name = "b"
t_end = 0.03
params = { Ts = "30u", L = "3.5m", C = "50u", Vdc = 500, Vref = 200, rotation = "paper" }
load = { kind = "resistive", R = 30 }
"""


def test_dataset_train_simulate_flow(tmp_path):
    """The whole flow through the console script: custom sweep -> dataset -> model -> closed loop."""
    conds = tmp_path / "sweep.toml"
    conds.write_text(SMALL_TOML)
    d = json.loads(run_cli("dataset", "--conditions", conds, "--out", tmp_path / "d.npz", "--json").stdout)
    assert d["samples"] == 2 * 1001 and d["conditions"] == 2 and d["features"] == 8
    assert json.loads((tmp_path / "d.json").read_text())["sha256"] == d["sha256"]
    m = json.loads(run_cli("train", "--dataset", tmp_path / "d.npz", "--hidden", "6", "--epochs", "30",
                           "--out", tmp_path / "m.json", "--plot", tmp_path / "c.png", "--json").stdout)
    assert m["dataset"]["sha256"] == d["sha256"] and m["rotation"] == "paper" and m["hidden"] == 6
    assert 0 < m["test_accuracy"] <= 1 and len(m["confusion_test"]) == 7
    assert (tmp_path / "c.png").stat().st_size > 5000
    model = json.loads((tmp_path / "m.json").read_text())
    assert model["schema"] == "annmpc.model/2" and model["training"]["metrics"]["best_epoch"] == m["best_epoch"]
    assert model["dataset"]["sha256"] == d["sha256"] and model["seed"] == 0 and model["annmpc_version"]
    s = json.loads(run_cli("simulate", "--controller", "ann", "--model", tmp_path / "m.json", "--case", "S1",
                           "--json").stdout)
    assert s["controller"]["name"] == "ann" and s["params"]["rotation"] == "paper"   # the model's rotation
    s = json.loads(run_cli("simulate", "--controller", "ann", "--model", tmp_path / "m.json", "--case", "S1",
                           "--rotation", "positive", "--json").stdout)
    assert s["params"]["rotation"] == "positive"


def test_dataset_paper_import(paper_dataset, tmp_path, capsys):
    rc, out, _ = cli_in_process(capsys, "dataset", "--paper-dataset", paper_dataset, "--only", "60",
                       "--out", tmp_path / "p.npz", "--json")
    s = json.loads(out)
    assert rc == 0 and s["samples"] == 217510 and s["source"] == "paper" and s["conditions"] == 60
    assert sum(s["class_counts"]) == 217510
    from annmpc.learn.dataset import load_dataset
    assert load_dataset(tmp_path / "p.npz").sha256 == s["sha256"]


def test_dataset_human_output(tmp_path, capsys):
    conds = tmp_path / "c.json"
    conds.write_text(json.dumps([{"name": "x", "t_end": 0.005, "load": {"kind": "open"}}]))
    rc, out, _ = cli_in_process(capsys, "dataset", "--conditions", conds, "--delay-features", "--out", tmp_path / "x.npz")
    assert rc == 0 and "x 16 features" in out and "class shares" in out and "sha256" in out
    assert " from 1 condition (annmpc)" in out, out


@pytest.mark.parametrize("args, message", [
    (("--paper-dataset", "DIR", "--delay-comp"), "--delay-comp"),
    (("--paper-dataset", "DIR", "--conditions", "FILE"), "exclude each other"),
    (("--conditions", "FILE", "--only", "60"), "--only"),
    (("--conditions", "MISSING"), "cannot read"),
    (("--out", "data.csv"), "must end in .npz"),
    (("--workers", "-1"), "--workers"),
    (("--paper-dataset", "NOWHERE"), "does not exist"),
    (("--paper-dataset", "DIR"), "is not the paper dataset"),
    (("--only", "50"), "invalid choice"),
])
def test_dataset_usage_errors(tmp_path, capsys, args, message):
    (tmp_path / "c.toml").write_text(SMALL_TOML)
    where = {"DIR": tmp_path, "FILE": tmp_path / "c.toml", "MISSING": tmp_path / "missing.toml",
             "NOWHERE": tmp_path / "nowhere"}
    args = [str(where.get(a, a)) for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "d.npz")]
    rc, _, err = cli_in_process(capsys, "dataset", *args)
    one_line_error_rc(rc, err)
    assert message in err
    assert not (tmp_path / "d.npz").exists() and not (tmp_path / "d.json").exists()


@pytest.mark.parametrize("args, message", [
    (("--hidden", "a,b"), "--hidden"),
    (("--hidden", "0"), "--hidden"),
    (("--hidden", "5,5"), "repeated"),
    (("--lr", "0.1"), "--lr applies"),
    (("--out", "model.txt"), "must end in .json"),
    (("--plot", "curves.txt"), "must end in .png, .pdf"),
    (("--only", "60"), "apply to --paper-dataset"),
    (("--optimizer", "sgd"), "invalid choice"),
    (("--epochs", "-3"), "epochs"),
    (("--batch-size", "64"), "--batch-size applies"),
    (("--sigma", "0"), "argument --sigma: must be finite and > 0"),
    (("--optimizer", "adam", "--lr", "0"), "argument --lr: must be finite and > 0"),
    (("--min-grad", "inf"), "argument --min-grad: must be finite and >= 0, got 'inf'"),
    (("--lambda", "0"), "argument --lambda: must be finite and > 0, got '0'"),
    (("--optimizer", "adam", "--sigma", "1e-4"), "--sigma applies to --optimizer scg, not adam"),
    (("--optimizer", "lbfgs", "--sigma", "1e-4"), "--sigma applies to --optimizer scg, not lbfgs"),
    (("--optimizer", "adam", "--lambda", "1e-6"), "--lambda applies to --optimizer scg, not adam"),
    (("--optimizer", "lbfgs", "--lambda", "1e-6"), "--lambda applies to --optimizer scg, not lbfgs"),
    (("--optimizer", "adam", "--min-grad", "0"), "--min-grad applies to --optimizer scg|lbfgs, not adam"),
])
def test_train_usage_errors(tmp_path, capsys, args, message):
    rc, _, err = cli_in_process(capsys, "train", "--dataset", tmp_path / "none.npz", *args)
    one_line_error_rc(rc, err)
    assert message in err


def test_train_needs_one_source(tmp_path, capsys):
    rc, _, err = cli_in_process(capsys, "train")
    one_line_error_rc(rc, err)
    rc, _, err = cli_in_process(capsys, "train", "--dataset", "a.npz", "--paper-dataset", "b")
    one_line_error_rc(rc, err)
    rc, _, err = cli_in_process(capsys, "train", "--dataset", tmp_path / "missing.npz", "--out", tmp_path / "m.json")
    one_line_error_rc(rc, err)
    assert "not found" in err and not (tmp_path / "m.json").exists()


def _good_model(tmp_path):
    from annmpc.control.ann import ANNModel
    rng = np.random.default_rng(0)
    m = ANNModel.mlp(rng.normal(size=(4, 8)), rng.normal(size=4), rng.normal(size=(7, 4)), rng.normal(size=7),
                 -np.ones(8) * 300, np.ones(8) * 300)
    return m.to_json()


def _bad(kind, d):
    if kind == "wrong schema":
        d["schema"] = "annmpc.model/0"
    elif kind == "wrong shape":
        d["weights"]["layers"][0]["W"] = d["weights"]["layers"][0]["W"][:3]
    elif kind == "nan weight":
        d["weights"]["layers"][1]["W"][2][1] = float("nan")
    elif kind == "inf scaling":
        d["scaling"]["x_max"][0] = float("inf")
    elif kind == "missing weights":
        del d["weights"]["layers"][1]["b"]
    elif kind == "bad rotation":
        d["rotation"] = "sideways"
    elif kind == "bad classes":
        d["classes"] = d["classes"][::-1]
    elif kind == "16 inputs but 8 weights":
        d["architecture"]["inputs"] = 16
    elif kind == "unknown activation":
        d["architecture"]["activations"][0] = "relu"
    elif kind == "unknown feature":
        d["features"][3] = "vc_gamma"
    return d


@pytest.mark.parametrize("kind", ["bad json", "not an object", "wrong schema", "wrong shape", "nan weight",
                                  "inf scaling", "missing weights", "bad rotation", "bad classes",
                                  "16 inputs but 8 weights", "unknown activation", "unknown feature", "missing file"])
def test_corrupt_model_one_line_exit_2(tmp_path, capsys, kind):
    path = tmp_path / "bad.json"
    if kind == "bad json":
        path.write_text('{"schema": "annmpc.model/2", "weights": [1, 2,')
    elif kind == "not an object":
        path.write_text("[1, 2, 3]")
    elif kind != "missing file":
        path.write_text(json.dumps(_bad(kind, _good_model(tmp_path))))   # json writes NaN/Infinity tokens
    rc, out, err = cli_in_process(capsys, "simulate", "--controller", "ann", "--model", path, "--case", "S1",
                         "--save", tmp_path / "w.npz")
    one_line_error_rc(rc, err)
    assert str(path) in err and not (tmp_path / "w.npz").exists()


def test_good_model_file_simulates(tmp_path, capsys):
    path = tmp_path / "ok.json"
    path.write_text(json.dumps(_good_model(tmp_path)))
    rc, out, err = cli_in_process(capsys, "simulate", "--controller", "ann", "--model", path, "--case", "S1",
                         "--t-end", "0.11", "--json")
    assert rc == 0, err
    assert json.loads(out)["params"]["rotation"] == "paper"


def test_help_mentions_the_options():
    for cmd, words in (("dataset", ("--paper-dataset", "--delay-features", "--delay-comp", "--conditions",
                                    "--only", "--workers")),
                       ("train", ("--hidden", "--optimizer", "--max-fail", "--plot", "--seed"))):
        p = run_cli(cmd, "--help")
        assert all(w in p.stdout for w in words)


def test_help_points_to_files_that_exist(capsys):
    """The dataset help names the README section that defines the feature order (there is no DESIGN.md)."""
    from conftest import ROOT
    rc, out, _ = cli_in_process(capsys, "dataset", "--help")
    flat = " ".join(out.split())
    assert rc == 0 and "DESIGN.md" not in flat and "README.md, section Conventions" in flat
    assert not (ROOT / "DESIGN.md").exists()
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    conventions = readme.split("\n## Conventions\n", 1)[1].split("\n## ", 1)[0]
    assert "if_alpha, if_beta, vc_alpha, vc_beta, io_alpha, io_beta, vref_alpha, vref_beta" in conventions


def test_train_help_gives_scg_ranges(capsys):
    rc, out, _ = cli_in_process(capsys, "train", "--help")
    flat = " ".join(out.split())
    assert "SCG lambda (> 0;" in flat and "SCG sigma (> 0;" in flat


@pytest.mark.parametrize("args", [("--optimizer", "adam", "--lr", "1e-3", "--batch-size", "64"),
                                  ("--optimizer", "lbfgs", "--lr", "0.5", "--min-grad", "1e-5"),
                                  ("--sigma", "1e-4", "--lambda", "1e-6", "--min-grad", "1e-5")])
def test_train_accepts_each_optimizers_own_options(tmp_path, capsys, args):
    """The refusals above stop exactly the options of other optimisers: these get to the dataset."""
    rc, _, err = cli_in_process(capsys, "train", "--dataset", tmp_path / "none.npz", *args, "--out", tmp_path / "m.json")
    one_line_error_rc(rc, err)
    assert "not found" in err


def test_train_on_the_paper_dataset_reaches_the_accuracy_goal(paper_dataset, tmp_path):
    """Issue 3's acceptance command, as a user types it (about 20 s): SCG with the trainscg
    defaults on whitened inputs; ``--precondition none`` (MATLAB, ~0.69) is checked by
    bench_learn, which runs both."""
    out = tmp_path / "m.json"
    p = run_cli("train", "--paper-dataset", paper_dataset, "--hidden", "15", "--seed", "0", "--json",
                "--out", out)
    m = json.loads(p.stdout)
    assert m["test_accuracy"] >= 0.725, m
    assert m["optimizer"]["name"] == "scg" and m["optimizer"]["epochs"] == 1000 and m["optimizer"]["max_fail"] == 6
    assert m["optimizer"]["precondition"] == "whiten" and m["epochs_run"] <= 1000
    model = json.loads(out.read_text())
    assert model["training"]["metrics"]["test_accuracy"] == m["test_accuracy"]


def test_schema_1_models_still_load(tmp_path):
    """model.json files written before multi-layer networks (schema 1) keep working."""
    from annmpc.control.ann import load_model
    m = ANNModelV1 = _good_model(tmp_path)
    L = m["weights"]["layers"]
    v1 = {**{k: v for k, v in m.items() if k not in ("profile", "expert", "plant", "computation_delay")},
          "schema": "annmpc.model/1",
          "architecture": {"inputs": 8, "hidden": 4, "outputs": 7, "activation": "tanh"},
          "weights": {"W1": L[0]["W"], "b1": L[0]["b"], "W2": L[1]["W"], "b2": L[1]["b"]}}
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(v1))
    back = load_model(path)
    assert back.shape_text == "8-4-7" and back.profile == "paper"
    X = np.random.default_rng(1).normal(0, 100, (50, 8))
    from annmpc.control.ann import model_from_json
    assert np.array_equal(back.logits(X), model_from_json(ANNModelV1).logits(X))



RECTIFIER_TOML = """
[[conditions]]
name = "short"
t_end = 0.2
params = { Ts = "30u", L = "3.5m", C = "50u", Vdc = 500, Vref = 200, rotation = "paper" }
load = { kind = "rectifier", R_nl = 60, C_nl = "300u" }

[[conditions]]
name = "long"
t_end = 4.0
params = { Ts = "30u", L = "3.5m", C = "50u", Vdc = 500, Vref = 200, rotation = "paper" }
load = { kind = "rectifier", R_nl = 30, C_nl = "300u" }
"""


@pytest.mark.parametrize("to", ["group", "parent"])
def test_ctrl_c_stops_a_dataset_and_its_workers_at_once(tmp_path, to):
    """Ctrl-C while one pool worker simulates a long rectifier run and the other is idle: SIGINT
    to the process group (a terminal) or to annmpc alone (timeout -s INT, kill): exit 130 at once,
    not after the run (about 20 s of it is left), one line and no traceback (the workers leave the
    signal to the parent, which terminates them), the previous output untouched."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path
    conds = tmp_path / "rect.toml"
    conds.write_text(RECTIFIER_TOML)
    out = tmp_path / "d.npz"
    out.write_bytes(b"previous")
    exe = Path(sys.executable).with_name("annmpc")
    p = subprocess.Popen([str(exe), "dataset", "--conditions", str(conds), "--out", str(out), "--workers", "2"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    time.sleep(3.0)                   # imports done, "short" done, "long" running
    if p.poll() is not None:
        pytest.skip("the dataset finished before the interrupt")
    t0 = time.monotonic()
    (os.killpg if to == "group" else os.kill)(p.pid, signal.SIGINT)
    try:
        _, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        raise AssertionError("annmpc dataset still running 60 s after Ctrl-C")
    waited = time.monotonic() - t0
    err = err.decode()
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "annmpc: interrupted", err
    assert waited < 8.0, f"exit {waited:.1f} s after Ctrl-C: the workers' runs were waited for"
    assert out.read_bytes() == b"previous" and sorted(f.name for f in tmp_path.iterdir()) == ["d.npz", "rect.toml"]
