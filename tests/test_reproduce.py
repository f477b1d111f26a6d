"""Sweep engine and the Table III reproduction on a 3-case subset."""
import json

import pytest

from annmpc.report.reproduce import run_reproduce
from annmpc.report.sweep import run_tasks
from conftest import run_cli
from gen_probe import random_model

CASES = ["S1", "S20", "S33"]


def _square(x):
    return x * x


def test_executors_agree_on_a_toy_task():
    items = list(range(7))
    assert run_tasks(_square, items, workers=1, progress=False) == [i * i for i in items]
    assert run_tasks(_square, items, workers=2, progress=False) == [i * i for i in items]


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("m") / "model.json"
    random_model(7).save(p)
    return p


def _strip(result):
    from annmpc.fileio import jsonable
    return json.dumps(jsonable([{k: v for k, v in r.items() if k != "wall_s"} for r in result["runs"]]))


def test_process_pool_and_dask_give_identical_rows(tmp_path, model_path):
    distributed = pytest.importorskip("distributed")
    models = {"ann70": model_path}
    ctl = ("mpc", "ann70", "c_mpc_q32")
    local = run_reproduce(CASES, ctl, models, tmp_path / "local", workers=2, t_end=0.11, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        dask = run_reproduce(CASES, ctl, models, tmp_path / "dask", scheduler=cl.scheduler_address, t_end=0.11,
                             progress=False)
    assert _strip(local) == _strip(dask)
    assert len(local["rows"]) == 3 and all(r["thd_mpc"] > 0 for r in local["rows"])
    for name in ("table3.md", "table3.csv", "table3.json", "fig15_thd.png"):
        assert (tmp_path / "local" / name).stat().st_size > 100
    md = (tmp_path / "local" / "table3.md").read_text()
    assert "Summary" in md and "S20" in md and "paper MPC" in md
    # the generated fixed-point MPC in the loop controls the linear cases like the Python one
    for r in local["rows"][:2]:
        assert abs(r["v1_c_mpc_q32"] - r["v1_mpc"]) < 0.02 * r["Vref"]


def test_reproduce_cli_bad_input():
    for args in (["--cases", "S99"], ["--cases", "T1"], ["--controllers", "mpc,foo"], ["--t-end", "0.05"],
                 ["--controllers", "ann_paper"]):
        p = run_cli("reproduce", *args, check=False)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, (args, p.stderr)


def test_sweep_monte_carlo(tmp_path):
    cond = tmp_path / "c.json"
    cond.write_text(json.dumps({"conditions": [
        {"name": "r10", "params": {"Ts": "30u", "L": "2m", "C": "40u"}, "load": {"kind": "resistive", "R": 10},
         "t_end": 0.11}]}))
    out = tmp_path / "sweep.json"
    run_cli("sweep", "--conditions", cond, "--monte-carlo", "3", "--mismatch-L", "0.2", "--mismatch-C", "0.2",
            "--workers", "1", "--out", out)
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 3 and len({r["model_L_factor"] for r in rows}) == 3
    assert all(r["thd_percent"] > 0 for r in rows)
    p = run_cli("sweep", "--conditions", tmp_path / "nope.toml", check=False)
    assert p.returncode == 2 and "cannot read" in p.stderr


# ------------------------------------------------------------------ the tables and the summary, on made-up rows
def _rows(cases, thd: dict) -> list:
    """Made-up runs: ``thd[controller]`` the THD of every case."""
    return [{"case": c, "controller": k, "thd_percent": v, "v1_peak_V": 200.0, "settling_time_s": 5e-3}
            for c in cases for k, v in thd.items()]


def _write(tmp_path, cases, thd: dict):
    from annmpc.report.reproduce import write_outputs
    controllers = tuple(thd)
    res = write_outputs(tmp_path, _rows(cases, thd), controllers, {"annmpc_version": "x", "rotation": "paper"})
    return res, (tmp_path / "table3.md").read_text()


def test_the_tables_give_the_loads_values(tmp_path):
    import csv
    res, md = _write(tmp_path, ["S1", "S30", "S31"], {"mpc": 2.0})
    rows = {r["case"]: r for r in res["rows"]}
    assert rows["S1"]["R_ohm"] == 10.0 and rows["S1"]["R_nl_ohm"] is None
    assert rows["S30"]["load"] == "open" and rows["S30"]["R_ohm"] is None
    assert rows["S31"]["R_nl_ohm"] == 10.0 and rows["S31"]["C_nl_uF"] == 3000.0 and rows["S31"]["R_ohm"] is None
    assert "| S1 | R 10 ohm |" in md and "| S30 | open circuit |" in md
    assert "| S31 | rectifier, R_nl 10 ohm, C_nl 3 mF |" in md
    with open(tmp_path / "table3.csv", newline="") as f:
        got = {r["case"]: r for r in csv.DictReader(f)}
    assert got["S31"]["R_nl_ohm"] == "10.0" and got["S31"]["C_nl_uF"] == "3000.0" and got["S1"]["R_ohm"] == "10.0"
    assert json.loads((tmp_path / "table3.json").read_text())["rows"][2]["C_nl_uF"] == 3000.0


def test_each_network_is_compared_with_the_papers_same_network(tmp_path):
    # S39: the paper's ANN-60 loses to its MPC, its ANN-70 wins; S31: both win
    res, md = _write(tmp_path, ["S31", "S39"], {"mpc": 2.0, "ann60": 1.0})
    line = next(x for x in res["summary"] if x.startswith("- ann60"))
    assert "**2 of 2**" in line and "the paper: ANN-60 beats MPC in 1 of 2" in line, line
    assert "ANN-70" not in line
    res, md = _write(tmp_path, ["S31", "S39"], {"mpc": 2.0, "ann70": 3.0, "c_ann_q16": 1.0})
    ann70, q16 = (next(x for x in res["summary"] if x.startswith(f"- {k}")) for k in ("ann70", "c_ann_q16"))
    assert "**0 of 2**" in ann70 and "ANN-70 beats MPC in 2 of 2" in ann70, ann70
    assert q16.startswith("- c_ann_q16 (ann70) ") and "**2 of 2**" in q16 and "ANN-70 beats MPC in 2 of 2" in q16
    assert "| mpc | ann70 | c_ann_q16 (ann70) |" in md and "running ann70's network" in md
    assert res["meta"]["networks"] == {"ann70": "ann70", "c_ann_q16": "ann70"}


@pytest.mark.parametrize("controllers, paper", [
    (("mpc", "ann60"), ["paper MPC", "paper ANN60"]),
    (("mpc", "ann70"), ["paper MPC", "paper ANN70"]),
    (("c_ann_q16",), ["paper MPC", "paper ANN70"]),
    (("mpc", "ann60", "ann70", "c_ann_q16", "c_mpc_q32"), ["paper MPC", "paper ANN60", "paper ANN70"]),
    (("mpc", "c_mpc_q32"), ["paper MPC"]),
])
def test_fig15_draws_the_papers_bars_of_the_networks_run(tmp_path, monkeypatch, controllers, paper):
    import matplotlib.axes
    drawn, bar = [], matplotlib.axes.Axes.bar

    def record(self, *a, **k):
        drawn.append(k.get("label"))
        return bar(self, *a, **k)
    monkeypatch.setattr(matplotlib.axes.Axes, "bar", record)
    _write(tmp_path, ["S1"], dict.fromkeys(controllers, 1.0))
    assert [d for d in drawn if d.startswith("paper")] == paper
    assert ("c_ann_q16 (ann70)" in drawn) == ("c_ann_q16" in controllers)


def test_the_summary_points_to_the_plant_model_in_the_readme(tmp_path):
    from conftest import ROOT
    res, md = _write(tmp_path, ["S1"], {"mpc": 2.0})
    assert "DESIGN.md" not in md and "DESIGN.md" not in " ".join(res["summary"])
    assert "README.md (section Conventions, Plant model)" in md
    readme = (ROOT / "README.md").read_text().splitlines()
    assert "### Plant model" in readme[readme.index("## Conventions"):][:20]

