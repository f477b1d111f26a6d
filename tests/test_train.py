"""annmpc.train: split, initialisation, gradient, early stopping, determinism, model files."""
import json
import math

import numpy as np
import pytest

from annmpc.control.ann import ANNController, load_model
from annmpc.errors import ConfigError
from annmpc.learn.dataset import build_dataset
from annmpc.learn.train import (
    EarlyStopping,
    TrainConfig,
    _Net,
    confusion_matrix,
    grid_search,
    nguyen_widrow,
    split_indices,
    train,
    whitening,
)
from annmpc.physics.conditions import Condition, get_condition
from annmpc.report.plots import plot_history


@pytest.fixture(scope="module")
def tiny():
    """Two short closed-loop runs of the expert: about 1600 labelled samples."""
    conds = [Condition(f"{n}-short", get_condition(n).params, get_condition(n).load, 0.02) for n in ("T23", "T45")]
    return build_dataset(conds, progress=False)


def test_split_is_a_seeded_partition():
    tr, va, te = split_indices(1000, 0)
    assert (len(tr), len(va), len(te)) == (700, 150, 150)
    assert np.array_equal(np.sort(np.concatenate((tr, va, te))), np.arange(1000))
    again = split_indices(1000, 0)
    assert all(np.array_equal(a, b) for a, b in zip((tr, va, te), again))
    assert not np.array_equal(tr, split_indices(1000, 1)[0])
    with pytest.raises(ConfigError):
        split_indices(2, 0)


@pytest.mark.parametrize("n", [0, 1, 3, 4, 5])
def test_split_refuses_too_few_samples_and_says_how_many(n):
    """3..5 samples used to give an empty validation split (NaN metrics, NaN in model.json)."""
    with pytest.raises(ConfigError, match=f"has {n} sample.*need at least 6"):
        split_indices(n, 0)


def test_every_split_part_is_non_empty_from_6_samples():
    for n in range(6, 400):
        assert all(len(p) > 0 for p in split_indices(n, 0)), n


def test_train_refuses_an_explicit_split_with_an_empty_part(tiny):
    n = len(tiny.y)
    with pytest.raises(ConfigError, match="empty part"):
        train(tiny, TrainConfig(hidden=2, epochs=1), split=(np.arange(n - 1), np.array([], int), np.array([n - 1])))


def _model():
    from annmpc.control.ann import ANNModel
    rng = np.random.default_rng(0)
    m = ANNModel.mlp(rng.normal(size=(3, 8)), rng.normal(size=3), rng.normal(size=(7, 3)), rng.normal(size=7),
                     -np.ones(8), np.ones(8))
    m.meta = {"training": {"metrics": {"val_accuracy": 0.5, "scg": {"final_lambda": 0.0}}}}
    return m


@pytest.mark.parametrize("where", ["weights.layers[1].W[4][2]", "scaling.x_max[3]"])
def test_model_writer_refuses_a_non_finite_network(tmp_path, where):
    m = _model()
    if where.startswith("weights"):
        m.layers[1].W[4, 2] = np.inf
    else:
        m.x_max = m.x_max.copy()
        m.x_max[3] = np.nan
    with pytest.raises(ConfigError, match="non-finite") as e:
        m.save(tmp_path / "m.json")
    assert where in str(e.value)
    assert not (tmp_path / "m.json").exists()


def test_model_writer_writes_non_finite_diagnostics_as_null(tmp_path):
    """SCG's lambda may overflow in a long run that ends on max epochs: the network is fine, the
    diagnostic is written as null (standard JSON: json.loads with parse_constant would fail on NaN)."""
    m = _model()
    m.meta["training"]["metrics"]["scg"]["final_lambda"] = math.inf
    m.save(tmp_path / "m.json")
    text = (tmp_path / "m.json").read_text()
    d = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert d["training"]["metrics"]["scg"]["final_lambda"] is None


def test_nguyen_widrow_like_initnw():
    W1, b1, W2, b2 = nguyen_widrow(np.random.default_rng(3), 15, 8)
    mag = 2 * 0.7 * 15 ** (1 / 8)                   # 0.7 S^(1/R), scaled to tansig's [-2, 2]
    assert np.allclose(np.linalg.norm(W1, axis=1), mag)
    assert np.allclose(np.abs(b1), mag * np.abs(np.linspace(-1, 1, 15)))
    assert np.all(np.sign(b1[b1 != 0]) == np.sign(np.linspace(-1, 1, 15))[b1 != 0] * np.sign(W1[b1 != 0, 0]))
    assert W2.shape == (7, 15) and b2.shape == (7,) and np.all(np.abs(W2) <= 1) and np.all(np.abs(b2) <= 1)


def test_hand_written_gradient_equals_autograd():
    import torch
    import torch.nn.functional as F
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (300, 8))
    y = rng.integers(0, 7, 300)
    tr, va, te = np.arange(200), np.arange(200, 250), np.arange(250, 300)
    w = nguyen_widrow(rng, 5, 8)
    net = _Net(X, y, tr, va, te, w)
    loss = float(net.closure())
    ps = [torch.tensor(a, requires_grad=True) for a in w]
    z = torch.tanh(torch.from_numpy(X[tr]) @ ps[0].T + ps[1]) @ ps[2].T + ps[3]
    ref = F.cross_entropy(z, torch.from_numpy(y[tr])) / 7
    ref.backward()
    assert loss == pytest.approx(ref.item(), rel=1e-12)
    for p, q in zip(net.params, ps):
        assert torch.allclose(p.grad, q.grad, rtol=1e-10, atol=1e-14)
    m = net.metrics()
    assert m["train"][0] == pytest.approx(7 * loss, rel=1e-12)        # per-sample CE = MATLAB perf x 7
    assert m["train"][1] == pytest.approx(float((z.argmax(1) == torch.from_numpy(y[tr])).double().mean()))
    net._cache = None
    assert net.metrics()["train"] == pytest.approx(m["train"], rel=1e-12)
    # the minibatch closure (adam) on a subset of the training columns
    cols = torch.tensor([3, 17, 5, 199, 42])
    bl = net.batch_closure(cols)
    ps = [torch.tensor(a, requires_grad=True) for a in w]
    zb = torch.tanh(torch.from_numpy(X[tr][cols.numpy()]) @ ps[0].T + ps[1]) @ ps[2].T + ps[3]
    refb = F.cross_entropy(zb, torch.from_numpy(y[tr][cols.numpy()])) / 7
    refb.backward()
    assert bl == pytest.approx(refb.item(), rel=1e-12)
    for p, q in zip(net.params, ps):
        assert torch.allclose(p.grad, q.grad, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("chunk", [4096, 64])
def test_soft_target_gradient_equals_autograd(monkeypatch, chunk):
    # CE + alpha KL(q || softmax(z)): the closure, the minibatch closure and every split's loss
    import torch
    import torch.nn.functional as F
    monkeypatch.setattr(_Net, "CHUNK", chunk)
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (300, 8))
    y = rng.integers(0, 7, 300)
    q = rng.dirichlet(np.full(7, 0.3), 300)
    q[:10] = np.eye(7)[y[:10]]                       # exact zeros in q (0 log 0 = 0)
    tr, va, te = np.arange(200), np.arange(200, 250), np.arange(250, 300)
    w = nguyen_widrow(rng, 5, 8)
    alpha = 0.7
    net = _Net(X, y, tr, va, te, w, soft=q, alpha=alpha)

    def ref(idx, ps):
        z = torch.tanh(torch.from_numpy(X[idx]) @ ps[0].T + ps[1]) @ ps[2].T + ps[3]
        logp = F.log_softmax(z, dim=1)
        qt = torch.from_numpy(q[idx])
        kl = (qt * (torch.log(torch.where(qt > 0, qt, torch.ones_like(qt))) - logp)).sum(1)
        return (F.cross_entropy(z, torch.from_numpy(y[idx]), reduction="none") + alpha * kl).mean()
    loss = float(net.closure())
    ps = [torch.tensor(a, requires_grad=True) for a in w]
    r = ref(tr, ps) / 7
    r.backward()
    assert loss == pytest.approx(r.item(), rel=1e-12)
    for p, g in zip(net.params, ps):
        assert torch.allclose(p.grad, g.grad, rtol=1e-10, atol=1e-14)
    m = net.metrics()
    for part, idx in (("train", tr), ("val", va), ("test", te)):
        with torch.no_grad():
            assert m[part][0] == pytest.approx(ref(idx, [torch.tensor(a) for a in w]).item(), rel=1e-12), part
    net._cache = None
    assert net.metrics()["train"] == pytest.approx(m["train"], rel=1e-12)
    cols = torch.tensor([3, 17, 5, 199, 42])
    bl = net.batch_closure(cols)
    ps = [torch.tensor(a, requires_grad=True) for a in w]
    rb = ref(tr[cols.numpy()], ps) / 7
    rb.backward()
    assert bl == pytest.approx(rb.item(), rel=1e-12)
    for p, g in zip(net.params, ps):
        assert torch.allclose(p.grad, g.grad, rtol=1e-10, atol=1e-14)


def test_soft_targets_are_checked_and_train(tiny):
    n = tiny.n_samples
    q = np.full((n, 7), 1 / 7)
    for cfg, soft in ((TrainConfig(hidden=4, epochs=2, soft_alpha=1.0), None),
                      (TrainConfig(hidden=4, epochs=2), q),
                      (TrainConfig(hidden=4, epochs=2, soft_alpha=1.0), q[:-1]),
                      (TrainConfig(hidden=4, epochs=2, soft_alpha=1.0), q * 2)):
        with pytest.raises(ConfigError):
            train(tiny, cfg, soft=soft)
    with pytest.raises(ConfigError):
        TrainConfig(soft_alpha=-1.0)
    # targets that are the labels themselves: CE + alpha KL = (1 + alpha) CE, the same minimiser
    onehot = np.eye(7)[tiny.y]
    r = train(tiny, TrainConfig(hidden=8, epochs=60, max_fail=1000, soft_alpha=1.0), soft=onehot)
    assert r.metrics["test_accuracy"] > 0.8
    assert r.model.meta["training"]["optimizer"]["soft_alpha"] == 1.0
    assert "soft_alpha" not in train(tiny, TrainConfig(hidden=4, epochs=1)).model.meta["training"]["optimizer"]


def test_blocks_cover_every_column(monkeypatch):
    """The blocked pass equals the one-block pass (CHUNK smaller than the data)."""
    rng = np.random.default_rng(1)
    X, y = rng.uniform(-1, 1, (500, 8)), rng.integers(0, 7, 500)
    w = nguyen_widrow(rng, 4, 8)
    idx = (np.arange(400), np.arange(400, 450), np.arange(450, 500))
    big = _Net(X, y, *idx, w)
    loss_big = float(big.closure())
    g_big = [p.grad.clone() for p in big.params]
    monkeypatch.setattr(_Net, "CHUNK", 64)
    small = _Net(X, y, *idx, w)
    assert float(small.closure()) == pytest.approx(loss_big, rel=1e-12)
    for p, g in zip(small.params, g_big):
        assert np.allclose(p.grad.numpy(), g.numpy(), rtol=1e-10, atol=1e-15)
    small._cache = big._cache = None
    for k, v in small.metrics().items():
        assert v == pytest.approx(big.metrics()[k], rel=1e-12)


def test_early_stopping_counts_like_matlab():
    es = EarlyStopping(3)
    seq = [1.0, 0.8, 0.9, 0.8, 0.85, 0.7, 0.75, 0.7, 0.71, 0.72, 0.6]
    stops = []
    for e, v in enumerate(seq):
        es.update(e, v)
        stops.append((es.fails, es.stop))
    # a rise counts, an equal value (a rejected SCG step) neither counts nor resets, a new best resets
    assert [f for f, _ in stops] == [0, 0, 1, 1, 2, 0, 1, 1, 2, 3, 0]
    assert stops[9][1] and es.best_epoch == 10 and es.best == 0.6
    nan = EarlyStopping(1)
    nan.update(0, 1.0)
    nan.update(1, math.nan)
    assert nan.stop


def test_training_is_deterministic_for_a_seed(tiny, tmp_path):
    cfg = TrainConfig(hidden=6, epochs=25, seed=4)
    a, b = train(tiny, cfg), train(tiny, cfg)
    c = train(tiny, TrainConfig(hidden=6, epochs=25, seed=5))
    for k in ("W1", "b1", "W2", "b2", "x_min", "x_max"):
        assert np.array_equal(getattr(a.model, k), getattr(b.model, k))
    # the same weights give the same file (its sha256 names the model in manifests and ONNX)
    assert a.metrics["wall_s"] != b.metrics["wall_s"]
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    a.model.save(pa)
    b.model.save(pb)
    assert pa.read_bytes() == pb.read_bytes()
    assert a.metrics["test_accuracy"] == b.metrics["test_accuracy"] and a.history == b.history
    assert not np.array_equal(a.model.W1, c.model.W1)


@pytest.mark.parametrize("max_fail", [6, 1000])
def test_training_learns_and_keeps_the_best_epoch(tiny, max_fail):
    r = train(tiny, TrainConfig(hidden=8, epochs=150, max_fail=max_fail))
    m, h = r.metrics, r.history
    assert 0 <= m["best_epoch"] <= m["epochs_run"] <= 150 and len(h["val_loss"]) == m["epochs_run"] + 1
    assert m["best_epoch"] == int(np.argmin(h["val_loss"]))
    # the exported (numpy) model is the best-validation one
    assert m["val_cross_entropy"] == pytest.approx(min(h["val_loss"]), rel=1e-9)
    assert m["train_cross_entropy"] == pytest.approx(h["train_loss"][m["best_epoch"]], rel=1e-9)
    assert m["train_accuracy"] == pytest.approx(h["train_acc"][m["best_epoch"]])
    if max_fail == 6:    # on 1200 samples the validation loss wobbles early: MATLAB's rule stops
        assert m["stop_reason"] == "validation stop" and m["epochs_run"] - m["best_epoch"] == 6
        assert all(v > m["val_cross_entropy"] for v in h["val_loss"][m["best_epoch"] + 1:])
    else:
        assert m["stop_reason"] == "maximum epochs" and m["train_accuracy"] > 0.65
    assert m["split_counts"] == [len(x) for x in split_indices(len(tiny.y), 0)]
    cm = np.asarray(m["confusion_test"])
    assert cm.shape == (7, 7) and cm.sum() == m["split_counts"][2]
    assert np.trace(cm) / cm.sum() == pytest.approx(m["test_accuracy"])
    assert r.model.rotation == "paper" and r.model.meta["dataset"]["sha256"] == tiny.sha256


def test_zero_epochs_returns_the_initial_network(tiny):
    r = train(tiny, TrainConfig(hidden=4, epochs=0, seed=2, precondition="none"))
    W1, *_ = nguyen_widrow(np.random.default_rng([2, 1, 4]), 4, 8)
    assert np.array_equal(r.model.W1, W1) and r.metrics["epochs_run"] == 0
    # whitened: Nguyen-Widrow on the whitened inputs, folded back onto the min-max inputs
    r = train(tiny, TrainConfig(hidden=4, epochs=0, seed=2))
    tr, _, _ = split_indices(len(tiny.y), 2)
    pre = whitening(r.model.scale(tiny.X[tr]))
    W1z, b1z, W2, b2 = nguyen_widrow(np.random.default_rng([2, 1, 4]), 4, pre.T.shape[1])
    W1, b1 = pre.fold(W1z, b1z)
    assert np.allclose(r.model.W1, W1, rtol=1e-12, atol=0) and np.allclose(r.model.b1, b1, rtol=1e-12, atol=1e-12)
    assert np.array_equal(r.model.W2, W2) and r.model.meta["training"]["precondition"] == "whiten"


def test_whitening_decorrelates_and_folds_into_the_first_layer():
    rng = np.random.default_rng(5)
    s = rng.uniform(-1, 1, (4000, 1))
    X = np.hstack([s, 0.999 * s + 0.01 * rng.standard_normal((4000, 1)), rng.uniform(-1, 1, (4000, 2)),
                   np.full((4000, 1), 0.3)])                 # nearly collinear pair + a constant column
    pre = whitening(X)
    assert pre.T.shape == (5, 4)                             # the constant direction is dropped
    Z = pre.apply(X)
    assert np.allclose(Z.mean(axis=0), 0, atol=1e-12) and np.allclose(np.cov(Z, rowvar=False), np.eye(4), atol=1e-9)
    W1z, b1z = rng.standard_normal((3, 4)), rng.standard_normal(3)
    W1, b1 = pre.fold(W1z, b1z)
    assert np.allclose(X @ W1.T + b1, Z @ W1z.T + b1z, rtol=0, atol=1e-9)
    with pytest.raises(ConfigError, match="constant"):
        whitening(np.ones((10, 3)))


def test_whitening_speeds_up_scg_on_correlated_inputs():
    """The case whitening is for: the class is set by a small difference of two large, strongly
    correlated inputs (like vref - vc). Same data, split, initial draws and 60 SCG epochs."""
    from annmpc.learn.dataset import Dataset
    rng = np.random.default_rng(11)
    n = 3000
    s = rng.uniform(-1, 1, n)
    d = rng.uniform(-1, 1, n)
    X = np.zeros((n, 8))
    X[:, 0], X[:, 1] = s + 0.02 * d, s                      # the label depends on d = 50 (x0 - x1)
    X[:, 2:] = rng.uniform(-1, 1, (n, 6))
    y = np.digitize(d, np.linspace(-1, 1, 8)[1:-1])          # 7 bands of d
    ds = Dataset(X, y, np.zeros(n, np.int64), np.arange(n) * 1e-5, [get_condition("T1")],
                 tuple(f"x{i}" for i in range(8)), "test", {})
    acc = {p: train(ds, TrainConfig(hidden=8, epochs=60, max_fail=1000, precondition=p)).metrics["test_accuracy"]
           for p in ("none", "whiten")}
    assert acc["whiten"] > 0.9 and acc["whiten"] > acc["none"] + 0.1, acc


@pytest.mark.parametrize("opt", ["adam", "lbfgs"])
def test_alternative_optimisers_reduce_the_loss(tiny, opt):
    r = train(tiny, TrainConfig(hidden=6, epochs=30, optimizer=opt))
    assert min(r.history["train_loss"]) < 0.8 * r.history["train_loss"][0]
    assert r.model.meta["training"]["optimizer"]["name"] == opt


def test_grid_search_keeps_best_validation(tiny):
    best, rows = grid_search(tiny, [2, 8], TrainConfig(epochs=40))
    assert [r["hidden"] for r in rows] == [2, 8]
    top = max(rows, key=lambda r: (r["val_accuracy"], -r["val_cross_entropy"]))
    assert best.model.hidden == top["hidden"]
    assert best.model.meta["training"]["grid"]["results"] == [{k: v for k, v in r.items() if k != "wall_s"}
                                                             for r in rows]


def test_model_round_trip_and_controller(tiny, tmp_path):
    r = train(tiny, TrainConfig(hidden=5, epochs=10))
    path = tmp_path / "m.json"
    r.model.save(path)
    back = load_model(path)
    assert np.array_equal(back.predict(tiny.X), r.model.predict(tiny.X))
    assert back.meta["training"]["metrics"]["test_accuracy"] == r.metrics["test_accuracy"]
    assert back.meta["seed"] == 0 and "annmpc_version" in back.meta and back.rotation == "paper"
    ctl = ANNController(back)
    assert [ctl.step(x) for x in tiny.X[:50]] == back.predict(tiny.X[:50]).tolist()
    plot_history(r, tmp_path / "curves.png", "test")
    assert (tmp_path / "curves.png").stat().st_size > 5000


def test_confusion_matrix_rows_are_true_classes():
    assert confusion_matrix([0, 0, 6], [0, 1, 6])[0][:2] == [1, 1]
    assert confusion_matrix([0, 0, 6], [0, 1, 6])[6][6] == 1


@pytest.mark.parametrize("kw", [{"optimizer": "sgd"}, {"hidden": 0}, {"epochs": -1}, {"max_fail": 0},
                                {"lr": -1.0}, {"seed": -3}, {"threads": 0}, {"sigma": 0.0}, {"lambda_": 0.0},
                                {"min_grad": -1.0}])
def test_bad_config(kw):
    with pytest.raises(ConfigError):
        TrainConfig(**kw)


def test_model_trained_on_own_70_conditions_controls_table3_cases():
    """Acceptance: our expert's 70-condition data -> SCG -> ANN in the loop on S1, S11, S20, S31:
    THD < 8 % and fundamental within 5 % of Vref. 250 of the 1000 epochs keep this test short
    (~20 s); bench_learn.bench_closed_loop runs the full-length training."""
    from annmpc.bench.learn import closed_loop
    from annmpc.physics.conditions import training_conditions
    ds = build_dataset(training_conditions(70), workers=2, progress=False)
    assert ds.n_samples == 247820 and ds.rotation == "paper"
    r = train(ds, TrainConfig(epochs=250))
    rows = closed_loop(r.model)
    assert [x["case"] for x in rows] == ["S1", "S11", "S20", "S31"]
    for x in rows:
        assert x["thd_percent"] < 8.0, x
        assert abs(x["v1_peak_V"] - x["vref_V"]) <= 0.05 * x["vref_V"], x


def test_mixed_rotations_are_refused_before_training():
    c1 = Condition("p", get_condition("T3").params, get_condition("T3").load, 0.003)
    c2 = Condition("q", get_condition("T3").params.with_(rotation="positive"), get_condition("T3").load, 0.003)
    ds = build_dataset([c1, c2], progress=False)
    with pytest.raises(ConfigError, match="mixes reference rotations"):
        train(ds, TrainConfig(epochs=1))


def test_delay_feature_model_runs_in_the_loop():
    from annmpc.physics.simulate import run
    c = get_condition("T25")
    ds = build_dataset([Condition("d", c.params, c.load, 0.02)], delay_features=True, progress=False)
    r = train(ds, TrainConfig(hidden=5, epochs=5))
    assert r.model.inputs == 16 and r.model.needs_prev
    res = run(c.params, c.load, ANNController(r.model), 0.002)
    X16 = np.concatenate((res.inputs, np.vstack((np.zeros(8), res.inputs[:-1]))), axis=1)
    assert np.array_equal(res.decisions, r.model.predict(X16))


def test_rotation_override_of_a_model_is_warned(tiny, tmp_path):
    """An ANN model simulates with its training rotation; an explicit other --rotation is said."""
    from conftest import run_cli
    path = tmp_path / "m.json"
    train(tiny, TrainConfig(hidden=4, epochs=3)).model.save(path)
    base = ("simulate", "--controller", "ann", "--model", path, "--t-end", "0.11", "--json")
    assert "warning" not in run_cli(*base).stderr
    assert "warning" not in run_cli(*base, "--rotation", "paper").stderr
    p = run_cli(*base, "--rotation", "positive")
    assert "--rotation positive overrides the rotation the network was trained on (paper)" in p.stderr


def test_sweep_runs_an_ann_as_simulate_does(tiny, tmp_path):
    """sweep --controller ann: the model's training rotation unless a condition states one (said
    on stderr), a condition's load steps applied, a too-short t_end refused, not silently stretched."""
    import json

    from conftest import run_cli
    path = tmp_path / "m.json"
    train(tiny, TrainConfig(hidden=4, epochs=3)).model.save(path)

    def sweep(*entries, check=True):
        cond = tmp_path / "c.json"
        cond.write_text(json.dumps({"conditions": list(entries)}))
        return run_cli("sweep", "--conditions", cond, "--controller", "ann", "--model", path, "--workers", "1",
                       "--json", check=check)
    base = {"name": "r", "load": {"kind": "resistive", "R": 10}, "t_end": 0.11}
    stepped = {**base, "name": "s", "steps": [{"t": 0.05, "load": {"kind": "open"}}]}
    p = sweep(base, stepped)
    rows = {r["condition"]: r for r in json.loads(p.stdout)["rows"]}
    assert "warning" not in p.stderr and rows["r"]["thd_percent"] != rows["s"]["thd_percent"]
    same = run_cli("simulate", "--controller", "ann", "--model", path, "--R", "10", "--t-end", "0.11", "--json")
    assert json.loads(same.stdout)["thd_percent"] == rows["r"]["thd_percent"]        # the model's rotation
    p = sweep({**base, "params": {"rotation": "positive"}})
    assert "rotation positive is not the one the network was trained on (paper)" in p.stderr
    p = sweep({**base, "t_end": 0.05}, check=False)
    assert p.returncode == 2 and "shorter than the THD window" in p.stderr
