"""annmpc.dataset: layout, the lockstep batch against simulate.run, delay features, condition files."""
import json

import numpy as np
import pytest

from annmpc.control.ann import CLASSES
from annmpc.control.mpc import MPCOptions, label_features
from annmpc.errors import ConfigError
from annmpc.learn.dataset import (
    Dataset,
    build_dataset,
    compare_datasets,
    import_paper_dataset,
    load_dataset,
    run_linear_batch,
    run_sequential,
    with_delay,
)
from annmpc.learn.paperdata import load_sample
from annmpc.physics.conditions import (
    TRAINING,
    Condition,
    get_condition,
    load_conditions_file,
    parse_conditions,
    training_conditions,
)
from annmpc.physics.loads import RL, OpenCircuit, Rectifier, Resistive
from annmpc.physics.simulate import INPUT_NAMES, n_samples


def _short(name, t_end=0.012, **over):
    c = get_condition(name)
    load = over.pop("load", c.load)
    p = c.params.with_(**over) if over else c.params
    return Condition(f"{name}-short", p, load, t_end)


# ------------------------------------------------------------------ the paper's layout
def test_paper_import_layout(paper_dataset):
    ds = import_paper_dataset(paper_dataset)
    assert ds.X.shape == (247820, 8) and ds.X.dtype == np.float64
    assert ds.y.dtype == np.int64 and set(np.unique(ds.y)) <= set(range(7))
    assert ds.features == INPUT_NAMES and ds.source == "paper" and ds.rotation == "paper"
    assert [c.name for c in ds.conditions] == [f"T{i}" for i in range(1, 71)]
    for i in (1, 51, 61, 70):
        X, t, y = load_sample(paper_dataset, i)
        rows = ds.cond_id == i - 1
        assert np.array_equal(ds.X[rows], X.T) and np.array_equal(ds.y[rows], y) and np.array_equal(ds.t[rows], t)
    # the published column counts are N = floor(t_end / Ts) + 1 of our condition table
    counts = np.bincount(ds.cond_id)
    assert counts.tolist() == [n_samples(c.params, c.t_end) for c in ds.conditions]
    assert import_paper_dataset(paper_dataset, only=60).n_samples == 217510


def test_own_dataset_matches_paper_layout(paper_dataset):
    """Same conditions, column counts, time base and reference columns as the published files."""
    conds = [TRAINING["T11"], TRAINING["T51"], TRAINING["T64"]]
    ours = build_dataset(conds, workers=0, progress=False)
    for i, c in enumerate(conds):
        X, t, _y = load_sample(paper_dataset, int(c.name[1:]))
        rows = ours.cond_id == i
        assert rows.sum() == X.shape[1]
        assert np.allclose(ours.t[rows], t, rtol=0, atol=1e-12)
        assert np.allclose(ours.X[rows, 6:8], X[6:8].T, rtol=0, atol=1e-9)     # vref_alpha = Vref sin wt
        assert np.all(ours.X[rows][0, :6] == 0)                                 # the run starts at rest
        # and our labels are the paper's expert's on our own features (the expert is one mechanism)
        assert np.array_equal(label_features(ours.X[rows].T, c.params), ours.y[rows])


# ------------------------------------------------------------------ batch == sequential
BATCH_CASES = [_short("T2", 0.02), _short("T37", 0.02), _short("S10", 0.015),     # open circuit
               Condition("rl", get_condition("S3").params, RL(20.0, 5e-3), 0.01),
               _short("S14", 0.011)]                                              # another Vdc group


@pytest.mark.parametrize("opts", [MPCOptions(), MPCOptions(delay_comp=True), MPCOptions(horizon=2),
                                  MPCOptions(horizon=3, delay_comp=True), MPCOptions(lambda_u=20.0),
                                  MPCOptions(horizon=3, lambda_u=15.0, measured_io=True),
                                  MPCOptions(horizon=2, delay_comp=True, lambda_u=5.0)],
                         ids=["paper", "delay-comp", "h2", "h3-delay", "lambda", "h3-lambda-io", "h2-delay-lambda"])
def test_batch_equals_simulate_run(opts):
    batch = run_linear_batch(BATCH_CASES, opts)
    for c, (X, y, t) in zip(BATCH_CASES, batch):
        Xs, ys, ts = run_sequential(c, opts)
        assert np.array_equal(y, ys), c.name
        assert np.array_equal(X, Xs), c.name           # bit for bit
        assert np.array_equal(t, ts)


def test_build_dataset_order_pool_and_ids():
    conds = [_short("T61", 0.006), _short("T3", 0.01), _short("T67", 0.006), _short("T45", 0.008)]
    ds = build_dataset(conds, workers=2, progress=False)
    ds0 = build_dataset(conds, workers=0, progress=False)
    assert ds.sha256 == ds0.sha256                      # pool or not, same data
    assert np.array_equal(np.flatnonzero(np.diff(ds.cond_id)) + 1,
                          np.cumsum([n_samples(c.params, c.t_end) for c in conds])[:-1])
    X, y, _ = run_sequential(conds[2], MPCOptions())
    assert np.array_equal(ds.X[ds.cond_id == 2], X) and np.array_equal(ds.y[ds.cond_id == 2], y)
    s = ds.summary()
    assert s["samples"] == len(ds.y) and sum(s["class_counts"]) == len(ds.y)
    assert sum(s["class_shares"]) == pytest.approx(1.0) and s["classes"] == list(CLASSES)
    assert [p["name"] for p in s["per_condition"]] == [c.name for c in conds]


def test_build_dataset_takes_the_mpc_options():
    """options= runs any expert, through the batch (linear loads) and the process pool
    (rectifiers) alike; delay_comp= is shorthand and must agree with options."""
    opts = MPCOptions(horizon=3, delay_comp=True, lambda_u=10.0)
    conds = [_short("T25", 0.006), Condition("rect", get_condition("S31").params, Rectifier(60.0, 100e-6), 0.004),
             _short("S10", 0.005)]
    ds = build_dataset(conds, options=opts, workers=2, progress=False)
    assert ds.options["expert"] == opts.to_dict() and ds.options["computation_delay"]
    for i, c in enumerate(conds):
        X, y, _ = run_sequential(c, opts)
        assert np.array_equal(ds.X[ds.cond_id == i], X) and np.array_equal(ds.y[ds.cond_id == i], y), c.name
    assert build_dataset(conds, options=opts, delay_comp=True, workers=0, progress=False).sha256 == ds.sha256
    assert not np.array_equal(ds.y, build_dataset(conds, delay_comp=True, workers=0, progress=False).y)
    with pytest.raises(ConfigError, match="contradicts"):
        build_dataset(conds, options=opts, delay_comp=False, progress=False)
    with pytest.raises(ConfigError, match="MPCOptions"):
        build_dataset(conds, options={"horizon": 3}, progress=False)


def test_delay_comp_dataset_uses_late_plant():
    c = _short("T25", 0.01)
    ds = build_dataset([c], delay_comp=True, progress=False)
    X, y, _ = run_sequential(c, MPCOptions(delay_comp=True))
    assert np.array_equal(ds.X, X) and np.array_equal(ds.y, y)
    assert ds.options["expert"]["delay_comp"] and ds.options["computation_delay"]
    assert not np.array_equal(ds.y, build_dataset([c], progress=False).y)


# ------------------------------------------------------------------ delay features
def test_delay_features_layout():
    conds = [_short("T5", 0.004), _short("T15", 0.004)]
    d8 = build_dataset(conds, progress=False)
    d16 = build_dataset(conds, delay_features=True, progress=False)
    assert d16.X.shape == (len(d8.y), 16) and d16.features[8:] == tuple(f"{n}_prev" for n in INPUT_NAMES)
    assert np.array_equal(d16.X[:, :8], d8.X) and np.array_equal(d16.y, d8.y)
    for i in range(2):
        rows = np.flatnonzero(d16.cond_id == i)
        assert np.all(d16.X[rows[0], 8:] == 0)                          # zeros at k = 0, per condition
        assert np.array_equal(d16.X[rows[1:], 8:], d8.X[rows[:-1]])     # row k holds k-1
    assert np.array_equal(with_delay(np.arange(6.0).reshape(3, 2)), [[0, 1, 0, 0], [2, 3, 0, 1], [4, 5, 2, 3]])


def test_paper_delay_features(paper_dataset):
    d = import_paper_dataset(paper_dataset, only=60, delay_features=True)
    rows = np.flatnonzero(d.cond_id == 7)
    assert d.X.shape == (217510, 16) and np.all(d.X[rows[0], 8:] == 0)
    assert np.array_equal(d.X[rows[5], 8:], d.X[rows[4], :8])


# ------------------------------------------------------------------ save / load
def test_save_load_round_trip(tmp_path):
    ds = build_dataset([_short("T8", 0.004), Condition("rect", get_condition("S31").params,
                                                        Rectifier(60.0, 100e-6), 0.003)], progress=False)
    path = tmp_path / "d.npz"
    ds.save(path)
    back = load_dataset(path)
    assert back.sha256 == ds.sha256
    for k in ("X", "y", "cond_id", "t"):
        assert np.array_equal(getattr(back, k), getattr(ds, k))
    assert back.conditions == ds.conditions and back.features == ds.features and back.options == ds.options
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]            # atomic: no stray temporaries
    # an edited file is refused
    with np.load(path) as z:
        arrays = dict(z)
    arrays["X"][3, 2] += 1.0
    np.savez(tmp_path / "edited.npz", **arrays)
    with pytest.raises(ConfigError, match="sha256"):
        load_dataset(tmp_path / "edited.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="not an annmpc dataset"):
        load_dataset(tmp_path / "junk.npz")
    with pytest.raises(ConfigError, match="not found"):
        load_dataset(tmp_path / "missing.npz")


def test_sha_depends_on_content():
    a = Dataset(np.zeros((2, 8)), [0, 1], [0, 0], [0, 1e-5], [TRAINING["T1"]], INPUT_NAMES)
    b = Dataset(np.zeros((2, 8)), [0, 2], [0, 0], [0, 1e-5], [TRAINING["T1"]], INPUT_NAMES)
    c = Dataset(np.zeros((2, 8)), [0, 1], [0, 0], [0, 1e-5], [TRAINING["T2"]], INPUT_NAMES)
    assert len({a.sha256, b.sha256, c.sha256}) == 3
    assert a.sha256 == Dataset(np.zeros((2, 8)), [0, 1], [0, 0], [0, 1e-5], [TRAINING["T1"]], INPUT_NAMES).sha256


def test_compare_datasets_identity():
    ds = build_dataset([_short("T9", 0.003)], progress=False)
    cmp = compare_datasets(ds, ds)
    assert cmp["label_agreement"] == 1.0 and cmp["per_condition"][0]["first_label_difference"] is None


def test_training_conditions():
    assert len(training_conditions(60)) == 60 and len(training_conditions(70)) == 70
    assert all(isinstance(c.load, Resistive) for c in training_conditions(60))
    with pytest.raises(ConfigError):
        training_conditions(50)


# ------------------------------------------------------------------ condition files
GOOD_TOML = """
[[conditions]]
name = "lab-a"
t_end = 0.02
params = { Ts = "25u", L = 2.4e-3, C = "40u", Vdc = 520, Vref = 150, rotation = "paper" }
load = { kind = "resistive", R = 12 }

[[conditions]]
name = "lab-b"
t_end = "20m"
load = { kind = "rectifier", R_nl = 60, C_nl = "100u" }

[[conditions]]
name = "lab-c"
t_end = 0.01
load = { kind = "open" }
"""


def test_condition_file_toml_and_json(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(GOOD_TOML)
    conds = load_conditions_file(f)
    assert [c.name for c in conds] == ["lab-a", "lab-b", "lab-c"]
    a = conds[0]
    assert a.params.Ts == pytest.approx(25e-6) and a.params.C == pytest.approx(40e-6) and a.params.rotation == "paper"
    assert a.load == Resistive(12.0) and conds[1].t_end == pytest.approx(0.02)
    assert isinstance(conds[1].load, Rectifier) and conds[1].load.C_nl == pytest.approx(100e-6)
    assert isinstance(conds[2].load, OpenCircuit) and conds[2].params.rotation == "positive"
    j = tmp_path / "c.json"
    j.write_text(json.dumps([{"name": "x", "t_end": 0.01, "params": {"Ts": 3e-5}, "load": {"kind": "rl", "R": 5,
                                                                                             "L_load": 0.01}}]))
    (c,) = load_conditions_file(j)
    assert c.load == RL(5.0, 0.01) and c.params.Ts == 3e-5


@pytest.mark.parametrize("entry, message", [
    ({"t_end": 0.01, "load": {"kind": "open"}}, "non-empty string 'name'"),
    ({"name": "a", "load": {"kind": "open"}}, "missing 't_end'"),
    ({"name": "a", "t_end": 0.01}, "missing 'load'"),
    ({"name": "a", "t_end": 0.01, "load": {"kind": "open"}, "colour": 1}, "unknown key"),
    ({"name": "a", "t_end": 0.01, "load": {"kind": "resistor", "R": 3}}, "unknown load kind"),
    ({"name": "a", "t_end": 0.01, "load": {"kind": "resistive", "R": -3}}, "R = -3"),
    ({"name": "a", "t_end": 0.01, "load": {"kind": "resistive", "Q": 3}}, "bad resistive load fields"),
    ({"name": "a", "t_end": 0.01, "load": {"kind": "rl", "R": 3, "L": "1mH"}},
     r"unknown field L; missing L_load \(accepted rl load fields: R, L_load\)"),
    ({"name": "a", "t_end": 0.01, "load": {"kind": "rl", "R": 3}}, r"missing L_load"),
    ({"name": "a", "t_end": 0.01, "load": {"kind": "rl", "R": 3, "L_load": "1mF"}},
     r"load\.L_load: cannot read '1mF'"),
    ({"name": "a", "t_end": 0.01, "params": {"Vref": 0}, "load": {"kind": "open"}}, r"Vref = 0 V"),
    ({"name": "a", "t_end": "10ms", "params": {"Ts": "25q"}, "load": {"kind": "open"}},
     r"params\.Ts: cannot read '25q'"),
    ({"name": "a", "t_end": "11x", "load": {"kind": "open"}}, r"t_end: cannot read '11x'"),
    ({"name": "a", "t_end": 0.01, "params": {"L": 2}, "load": {"kind": "open"}}, "L = 2 H"),
    ({"name": "a", "t_end": 0.01, "params": {"Lf": 2e-3}, "load": {"kind": "open"}}, "unknown plant parameter"),
    ({"name": "a", "t_end": 0.01, "params": {"Ts": "fast"}, "load": {"kind": "open"}}, "cannot read 'fast'"),
    ({"name": "a", "t_end": 0.01, "params": {"rotation": "ccw"}, "load": {"kind": "open"}}, "rotation"),
    ({"name": "a", "t_end": -1, "load": {"kind": "open"}}, "t_end"),
    ({"name": "a", "t_end": 100, "load": {"kind": "open"}}, "t_end"),
    ({"name": "a", "t_end": True, "load": {"kind": "open"}}, "t_end must be a number"),
    ({"name": "a", "t_end": 0.01, "load": "open"}, "'load' must be"),
    ("T1", "expected a table"),
])
def test_condition_entry_errors_name_the_entry(entry, message):
    with pytest.raises(ConfigError, match=message) as e:
        parse_conditions([{"name": "ok", "t_end": 0.01, "load": {"kind": "open"}}, entry], "f.toml")
    assert "condition 2" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("name, text, message", [
    ("c.toml", "[[conditions]\nname = 1", "not valid TOML"),
    ("c.json", "[{]", "not valid JSON"),
    ("c.yaml", "- a", "must end in .toml or .json"),
    ("c.json", "[]", "non-empty list"),
    ("c.json", '{"cases": []}', "top-level 'conditions'"),
    ("c.json", json.dumps([{"name": "a", "t_end": 0.01, "load": {"kind": "open"}}] * 2), "duplicate name"),
])
def test_condition_file_errors(tmp_path, name, text, message):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_conditions_file(f)
    with pytest.raises(ConfigError, match="cannot read"):
        load_conditions_file(tmp_path / "absent.toml")
