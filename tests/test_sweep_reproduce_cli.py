"""`annmpc sweep` and `annmpc reproduce` on the command line: outputs that are inputs, options that
would be ignored, repeated names, the networks trained, help texts. All fast: errors before any
work, training monkeypatched, at most one tiny FS-MPC-in-C run."""
import json
from pathlib import Path

import pytest

from annmpc.cli import main
from conftest import main_in_process, one_line_error_rc, run_cli
from gen_probe import random_model

COND = {"conditions": [{"name": "r10", "params": {"Ts": "30u", "L": "2m", "C": "40u"},
                        "load": {"kind": "resistive", "R": 10}, "t_end": 0.11}]}




@pytest.fixture
def files(tmp_path, monkeypatch):
    """A condition file and a model in the current folder: (condition file, model file)."""
    monkeypatch.chdir(tmp_path)
    cond, model = Path("swc.json"), Path("m.json")
    cond.write_text(json.dumps(COND))
    random_model(7).save(model)
    return cond, model


# ------------------------------------------------------------------ 1. sweep --out is not an input
@pytest.mark.parametrize("args, flag", [
    (("--conditions", "swc.json", "--out", "swc.json"), "--conditions"),
    (("--conditions", "swc.json", "--out", "./swc.json"), "--conditions"),
    (("--conditions", "./swc.json", "--out", "{abs}/swc.json"), "--conditions"),
    (("--conditions", "swc.json", "--controller", "ann", "--model", "m.json", "--out", "m.json"), "--model"),
    (("--conditions", "swc.json", "--controller", "ann", "--model", "m.json", "--out", "./m.json"), "--model"),
])
def test_sweep_refuses_an_out_that_is_an_input(files, tmp_path, capsys, args, flag):
    before = {p: p.read_bytes() for p in files}
    rc, err = main_in_process(capsys, "sweep", *(a.format(abs=tmp_path) for a in args), "--workers", "1")
    one_line_error_rc(rc, err, "--out", f"the file {flag} reads")
    assert {p: p.read_bytes() for p in files} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "swc.json"]


# ------------------------------------------------------------------ 3. options that would be ignored
@pytest.mark.parametrize("args, needles", [
    (("--model", "m.json"), ("--model applies to --controller ann",)),
    (("--controller", "mpc", "--model", "m.json"), ("--model applies to --controller ann",)),
    (("--seed", "3"), ("--seed", "--monte-carlo N")),
    (("--seed", "0"), ("--seed", "--monte-carlo N")),
])
def test_sweep_refuses_options_it_would_ignore(files, tmp_path, capsys, args, needles):
    rc, err = main_in_process(capsys, "sweep", "--conditions", "swc.json", *args, "--workers", "1", "--out", "rows.json")
    one_line_error_rc(rc, err, *needles)
    assert not (tmp_path / "rows.json").exists()


def test_sweep_seed_with_monte_carlo_still_runs(files, tmp_path, capsys):
    rc = main(["sweep", "--conditions", "swc.json", "--monte-carlo", "1", "--mismatch-L", "0.1", "--seed", "5",
               "--workers", "1", "--out", "rows.json"])
    assert rc == 0
    out = json.loads((tmp_path / "rows.json").read_text())
    assert out["seed"] == 5 and len(out["rows"]) == 1


def test_reproduce_refuses_paper_dataset_without_ann_paper(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    rc, err = main_in_process(capsys, "reproduce", "--paper-dataset", data, "--controllers", "mpc,ann70", "--cases", "S1",
                    "--cache", tmp_path / "cache", "--out", tmp_path / "out")
    one_line_error_rc(rc, err, "--paper-dataset", "ann_paper", "--controllers")
    assert not (tmp_path / "cache").exists() and not (tmp_path / "out").exists()


# ------------------------------------------------------------------ 4. / 8. names, each once; what --cases takes
@pytest.mark.parametrize("args, needles", [
    (("--controllers", "mpc,mpc"), ("--controllers", "mpc given more than once")),
    (("--controllers", "mpc,ann70,mpc"), ("mpc given more than once",)),
    (("--cases", "S1,S1"), ("--cases", "S1 given more than once")),
    (("--cases", "S1-S3,S2"), ("S2 given more than once",)),
    (("--cases", "S0"), ("--cases", "S0", "S1..S50")),
    (("--cases", "T1"), ("--cases", "T1", "S1..S50")),
    (("--cases", "T1-T3"), ("T1-T3", "S1..S50")),
    (("--cases", "S49-S51"), ("S49-S51", "S1..S50")),
])
def test_reproduce_case_and_controller_lists(tmp_path, capsys, args, needles):
    rc, err = main_in_process(capsys, "reproduce", *args, "--cache", tmp_path / "cache", "--out", tmp_path / "out")
    line = one_line_error_rc(rc, err, *needles)
    assert "T1..T70" not in line            # what reproduce takes, not what other commands do
    assert not (tmp_path / "cache").exists() and not (tmp_path / "out").exists()


# ------------------------------------------------------------------ 2. a network only for the controllers that run one
@pytest.fixture
def no_training(monkeypatch, tmp_path):
    """ensure_model recorded and answered with a random model; run_reproduce recorded (not run)."""
    from annmpc.learn import pipeline
    from annmpc.report import reproduce
    calls = {"ensure_model": [], "run_reproduce": []}

    def ensure_model(cache, only=70, **kw):
        calls["ensure_model"].append(only)
        p = tmp_path / f"model{only}.json"
        random_model(only).save(p)
        return p, None

    def run_reproduce(cases, controllers, models, out, **kw):
        calls["run_reproduce"].append(dict(models))
        return {"summary": [], "rows": [], "meta": {"outputs": []}}
    monkeypatch.setattr(pipeline, "ensure_model", ensure_model)
    monkeypatch.setattr(reproduce, "run_reproduce", run_reproduce)
    return calls


@pytest.mark.parametrize("controllers, trained", [
    ("c_mpc_q32", []), ("mpc", []), ("mpc,c_mpc_q32", []), ("ann60", [60]), ("c_ann_q16", [70]),
    ("ann70,c_ann_q16,c_mpc_q32", [70]), ("mpc,ann60,ann70,c_ann_q16,c_mpc_q32", [60, 70]),
])
def test_reproduce_trains_only_the_networks_its_controllers_run(tmp_path, capsys, no_training, controllers, trained):
    rc = main(["reproduce", "--controllers", controllers, "--cases", "S1", "--workers", "1", "--json",
               "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")])
    assert rc == 0, capsys.readouterr().err
    assert no_training["ensure_model"] == trained
    assert sorted(no_training["run_reproduce"][0]) == sorted(f"ann{n}" for n in trained)


def test_reproduce_runs_the_c_mpc_without_a_network(tmp_path, capsys, monkeypatch):
    """The fixed-point FS-MPC in the loop on a cold cache: no dataset, no training, no model."""
    from annmpc.learn import pipeline

    def refuse(*_a, **_k):
        raise AssertionError("c_mpc_q32 trained a network")
    monkeypatch.setattr(pipeline, "ensure_model", refuse)
    cache, out = tmp_path / "cache", tmp_path / "out"
    rc = main(["reproduce", "--controllers", "c_mpc_q32", "--cases", "S1", "--t-end", "0.11", "--workers", "1",
               "--json", "--cache", str(cache), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    res = json.loads(capsys.readouterr().out)
    assert res["rows"][0]["thd_c_mpc_q32"] > 0 and not cache.exists()
    assert json.loads((out / "table3.json").read_text())["meta"]["models"] == {}


# ------------------------------------------------------------------ 9. help
@pytest.mark.parametrize("command", ["sweep", "reproduce"])
def test_every_option_of_sweep_and_reproduce_has_help(command):
    import argparse

    from annmpc.cli import build_parser
    sub = next(a for a in build_parser(command)._actions if isinstance(a, argparse._SubParsersAction))
    actions = {a.option_strings[0]: a for a in sub.choices[command]._actions if a.option_strings}
    assert [o for o, a in actions.items() if not a.help] == []
    assert "0..64" in actions["--workers"].help         # the range --workers takes (0 and 1: in this process)
    text = " ".join(run_cli(command, "--help").stdout.split())
    assert "worker processes, 0..64" in text


def test_workers_0_runs_in_this_process_as_for_dataset(files, capsys):
    """`--workers 0` is annmpc dataset's in-process run; sweep takes it the same way (as 1)."""
    rc = main(["sweep", "--conditions", "swc.json", "--workers", "0", "--out", "o0.json"])
    assert rc == 0 and len(json.loads(Path("o0.json").read_text())["rows"]) == 1
