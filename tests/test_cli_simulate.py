import json

import pytest

from conftest import run_cli


def _sim(*args):
    p = run_cli("simulate", *args, "--json")
    return json.loads(p.stdout)


@pytest.mark.parametrize("args", [("--case", "S1"), ("--case", "S20"),
                                  ("--load", "rl", "--R", "100", "--L-load", "10m")])
def test_linear_cases_track_the_reference(args):
    out = _sim(*args)
    vref = out["params"]["Vref"]
    assert abs(out["v1_peak_V"] - vref) < 0.05 * vref
    assert 0 < out["thd_percent"] < 8 and out["td_percent"] >= out["thd_percent"]
    assert out["samples"] > 4000


def test_horizon_three_with_delay_and_switching_effort():
    base = _sim("--case", "S20", "--delay-comp", "--computation-delay", "--horizon", "3", "--t-end", "0.11")
    lam = _sim("--case", "S20", "--delay-comp", "--computation-delay", "--horizon", "3", "--lambda-u", "30",
               "--t-end", "0.11")
    assert base["controller"]["horizon"] == 3 and base["controller"]["delay_comp"]
    assert lam["controller"]["lambda_u"] == 30.0 and base["controller"]["lambda_u"] == 0.0
    for out in (base, lam):
        assert abs(out["v1_peak_V"] - out["params"]["Vref"]) < 0.05 * out["params"]["Vref"]
    assert lam["f_sw_avg_Hz"] < base["f_sw_avg_Hz"]


def test_rectifier_fig10(tmp_path):
    png, npz = tmp_path / "fig.png", tmp_path / "w.npz"
    out = _sim("--load", "rectifier", "--R-nl", "60", "--C-nl", "300u", "--vref", "150",
               "--plot", png, "--save", npz)
    assert out["load"]["kind"] == "rectifier" and out["thd_percent"] > 0
    assert png.stat().st_size > 10_000
    import numpy as np
    d = np.load(npz)
    assert d["vc_fine"].dtype.kind == "c" and len(d["t_fine"]) == 10 * 0 + len(d["vc_fine"])


@pytest.mark.parametrize("args", [("--L", "-1"), ("--Ts", "0"), ("--R", "nan"), ("--case", "S99"),
                                  ("--load", "rectifier"), ("--Ts", "abc"), ("--t-end", "0.05"),
                                  ("--controller", "ann"), ("--load", "open", "--R", "5"), ("--horizon", "4"),
                                  ("--lambda-u", "-1"), ("--lambda-u", "lots"), ("--thd-start", "-1"),
                                  ("--thd-start", "nan")])
def test_bad_input_one_line_exit_2(args, tmp_path):
    p = run_cli("simulate", *args, "--save", tmp_path / "x.npz", check=False)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) <= 2 and "Traceback" not in p.stderr
    assert not list(tmp_path.iterdir())         # nothing written


def test_help_is_useful():
    for cmd in ([], ["simulate"], ["verify-expert"]):
        p = run_cli(*cmd, "--help")
        assert "usage:" in p.stdout and len(p.stdout) > 300


def test_verify_expert_json(paper_dataset):
    out = json.loads(run_cli("verify-expert", "--paper-dataset", paper_dataset, "--json").stdout)
    assert out["agree"] == out["columns"] == 247820 and len(out["per_sample"]) == 70


def test_verify_expert_bad_dir(tmp_path):
    p = run_cli("verify-expert", "--paper-dataset", tmp_path, check=False)
    assert p.returncode == 2 and "not the paper dataset" in p.stderr


def test_verify_expert_names_columns_both_ways(paper_dataset):
    """A disagreement's column is given counting from 0 (as --json) and as MATLAB counts (from 1)."""
    args = ("verify-expert", "--paper-dataset", paper_dataset, "--lambda-u", "100")
    first = {r["sample"]: r["first_disagreement"] for r in json.loads(run_cli(*args, "--json").stdout)["per_sample"]}
    text = run_cli(*args).stdout
    k = first[70]
    assert k is not None and f"sample 70: " in text
    assert f"first difference at column {k}, counting from 0: MATLAB's column {k + 1})" in text
