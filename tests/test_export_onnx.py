"""``annmpc export --onnx``: the graph computes the model's function (scaling included);
onnxruntime agrees with the Python controller on 10,000 inputs; metadata, opset, IR version,
determinism; a one-line error without the onnx package."""
import json
import subprocess
import sys

import numpy as np
import pytest

from annmpc.control import features as feat
from annmpc.control.ann import ANNController, load_model
from conftest import ROOT, run_cli
from gen_probe import random_model
from matlab_writer import random_spec, write_genfunction

onnx = pytest.importorskip("onnx", reason="onnx not installed (pip install 'annmpc[onnx]'; in the dev extra)")
ort = pytest.importorskip("onnxruntime", reason="onnxruntime not installed (in the dev extra)")

N = 10_000


def _inputs(model, n=N, seed=0):
    """Feature vectors over the training range and beyond (switch states 0/1 for applied ones)."""
    rng = np.random.default_rng(seed)
    c, h = (model.x_min + model.x_max) / 2, (model.x_max - model.x_min) / 2
    X = rng.uniform(c - 1.5 * h, c + 1.5 * h, (n, model.inputs))
    for j, f in enumerate(model.features):
        if feat.source(f)[0] == "applied":
            X[:, j] = rng.integers(0, 2, n)
    return X


def _session(path, dtype):
    so = ort.SessionOptions()
    if dtype == "float64":   # older onnxruntime fuses Gemm+Tanh into a float-only kernel (research note)
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx")
    spec = random_spec((8, 12, 10, 7), ("tansig", "logsig", "softmax"), seed=4)
    run_cli("import", "--matlab", write_genfunction(d / "net.m", spec, crlf=True), "--out", d / "model.json")
    return d, d / "model.json"


@pytest.mark.parametrize("dtype,tol", [("float32", 1e-4), ("float64", 1e-12)])
def test_onnxruntime_matches_the_python_controller(imported, dtype, tol):
    d, mpath = imported
    out = d / f"m_{dtype}.onnx"
    p = run_cli("export", "--onnx", out, "--model", mpath, "--dtype", dtype, "--outputs",
                "logits,probabilities,decision", "--json")
    assert json.loads(p.stdout)["check"]["decisions_equal"] == 1000
    model = load_model(mpath)
    X = _inputs(model)
    ctl = ANNController(model)                   # the Python controller, stepped sample by sample
    ref = np.empty((N, 7))
    for k, x in enumerate(X):
        ctl.step(x)
        ref[k] = ctl.last_logits
    z, prob, dec = _session(out, dtype).run(None, {"x": X.astype(dtype)})
    assert z.dtype == np.dtype(dtype) and dec.dtype == np.int64 and z.shape == (N, 7)
    rel = np.abs(z - ref) / np.maximum(1.0, np.abs(ref).max(axis=1, keepdims=True))
    agree = np.mean(dec == ref.argmax(1))
    print(f"{dtype}: decisions equal on {100 * agree:.3f} %, max relative logit difference {rel.max():.2e}")
    assert agree >= 0.9999 and rel.max() <= tol
    assert np.array_equal(dec, z.argmax(1)) and np.allclose(prob.sum(1), 1, atol=1e-6)


def test_graph_metadata_opset_and_determinism(imported, tmp_path):
    _d, mpath = imported
    a, b = tmp_path / "a.onnx", tmp_path / "b.onnx"
    run_cli("export", "--onnx", a, "--model", mpath)
    run_cli("export", "--onnx", b, "--model", mpath)
    assert a.read_bytes() == b.read_bytes()
    m = onnx.load(str(a))
    assert m.ir_version == 8 and [(o.domain, o.version) for o in m.opset_import] == [("", 17)]
    meta = {p.key: p.value for p in m.metadata_props}
    model = load_model(mpath)
    assert json.loads(meta["features"]) == list(model.features)
    assert json.loads(meta["classes"]) == ["100", "110", "010", "011", "001", "101", "111"]
    assert json.loads(meta["outputs"]) == ["logits", "decision"] and meta["dtype"] == "float32"
    assert meta["profile"] == "imported" and meta["rotation"] == "paper" and "stateless" in meta["state"]
    assert meta["units"].startswith("SI (A, V); the 8 features") and json.loads(meta["plant"]) is None
    assert [o.name for o in m.graph.output] == ["logits", "decision"]
    assert [n.op_type for n in m.graph.node] == ["Mul", "Add", "Gemm", "Tanh", "Gemm", "Sigmoid", "Gemm", "ArgMax"]
    assert "logits" in m.graph.doc_string and "first maximum" in m.graph.doc_string


def test_stateful_features_are_the_callers(tmp_path):
    """A model whose inputs hold the previous sample and the applied vector: the graph takes the
    feature vector, the metadata says which entries are state."""
    model = random_model(seed=2, features=feat.HARDWARE_19, hidden=[9, 6], activations=["tanh", "logsig"])
    model.save(tmp_path / "hw.json")
    run_cli("export", "--onnx", tmp_path / "hw.onnx", "--model", tmp_path / "hw.json")
    m = onnx.load(str(tmp_path / "hw.onnx"))
    meta = {p.key: p.value for p in m.metadata_props}
    assert "caller keeps the state" in meta["state"] and "_prev" in meta["state"] and "applied" in meta["state"]
    assert json.loads(meta["feature_sources"]).count("applied") == 3
    X = _inputs(model, 2000, seed=1)
    z, dec = _session(tmp_path / "hw.onnx", "float32").run(None, {"x": X.astype(np.float32)})
    ref = model.logits(X)
    assert np.mean(dec == ref.argmax(1)) >= 0.999
    assert np.max(np.abs(z - ref) / np.maximum(1.0, np.abs(ref).max(axis=1, keepdims=True))) <= 1e-4


def test_without_onnx_a_one_line_error(imported, tmp_path):
    _d, mpath = imported
    out = tmp_path / "x.onnx"
    code = ("import sys; sys.modules['onnx'] = None; from annmpc.cli import main; "
            f"sys.exit(main(['export', '--onnx', {str(out)!r}, '--model', {str(mpath)!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "annmpc[onnx]" in p.stderr and not out.exists()


def test_bad_options_one_line_errors(imported, tmp_path):
    _d, mpath = imported
    for args, msg in ((("--outputs", "logits,argmax"), "unknown output(s) argmax"),
                      (("--outputs", "decision,decision"), "at most once"),
                      (("--model", tmp_path / "none.json"), "not found")):
        kw = dict(zip(args[::2], args[1::2]))
        p = run_cli("export", "--onnx", tmp_path / "x.onnx", "--model", kw.pop("--model", mpath), *sum(kw.items(), ()),
                    check=False)
        assert p.returncode == 2 and msg in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (tmp_path / "x.onnx").exists()
    # logits is always an output: added when --outputs leaves it out
    p = run_cli("export", "--onnx", tmp_path / "y.onnx", "--model", mpath, "--outputs", "decision", "--json")
    assert json.loads(p.stdout)["outputs"] == ["logits", "decision"]


# ---------------------------------------------------------------- what the metadata says about the network
def _unit(name):
    """The unit a feature's value has, from its name (independent of the exporter's table)."""
    kind, i = feat.source(name)
    return "0/1" if kind == "applied" else {"i": "A", "v": "V"}[feat.INPUT_NAMES[i][0]]


def _exported_meta(model, path):
    model.save(path.with_suffix(".json"))
    run_cli("export", "--onnx", path, "--model", path.with_suffix(".json"))
    m = onnx.load(str(path))
    return {p.key: p.value for p in m.metadata_props}, m.graph.doc_string, load_model(path.with_suffix(".json"))


def _check_inputs(meta, model):
    assert json.loads(meta["features"]) == list(model.features)
    assert json.loads(meta["feature_units"]) == [_unit(f) for f in model.features]
    inputs = json.loads(meta["inputs"])
    assert [(e["index"], e["name"], e["unit"]) for e in inputs] == [(j, f, _unit(f)) for j, f in
                                                                   enumerate(model.features)]
    for e in inputs:
        kind, i = feat.source(e["name"])
        assert e["source"] == kind and e["sample"] == {"in": "k", "prev": "k-1", "applied": "applied"}[kind]
        assert e["measurement"] == (None if kind == "applied" else feat.INPUT_NAMES[i])
        assert e["meaning"]
    units = meta["units"]
    assert f"the {model.inputs} features" in units and "the 8 measurements" not in units
    assert units.endswith(", ".join(f"{f} {_unit(f)}" for f in model.features))


def test_paper_network_metadata(tmp_path):
    meta, doc, model = _exported_meta(random_model(seed=3), tmp_path / "paper.onnx")
    assert model.profile == "paper" and model.plant is None and model.expert is None
    _check_inputs(meta, model)
    assert meta["units"].startswith("SI (A, V); the 8 features") and "0/1" not in meta["units"]
    assert meta["profile"] == "paper"
    assert json.loads(meta["plant"]) is None and json.loads(meta["plant_units"]) == {}
    assert json.loads(meta["computation_delay"]) is False and json.loads(meta["expert"]) is None
    assert "declares no plant" in meta["use"] and "applied at once" in meta["use"]
    assert meta["use"] in doc and "SI (A, V)" in doc


def test_hardware_network_metadata_declares_its_plant_delay_and_expert(tmp_path):
    """A 13-input network (measurements at k without io, if/vc at k-1, the applied vector) trained
    for one plant with a one-period delay: the metadata says so, from the model's own fields."""
    from annmpc.physics.params import RANGES, SystemParams
    from gen_probe import EXPERT_13
    m = random_model(seed=6, features=EXPERT_13)
    m.rotation = "positive"
    m.profile, m.computation_delay = "hardware", True
    m.plant = SystemParams(Ts=28e-6, L=3e-3, C=45e-6, Vdc=510.0, Vref=220.0, f=50.0, R_f=0.05).to_dict()
    m.expert = {"kind": "fsmpc", "horizon": 2, "lambda_u": 10.0}     # delay_comp not recorded: on, as annmpc runs it
    meta, doc, model = _exported_meta(m.check(), tmp_path / "hw.onnx")
    assert model.inputs == 13
    _check_inputs(meta, model)
    assert meta["units"].startswith("SI (A, V); switch states 0/1; the 13 features")
    assert json.loads(meta["feature_units"]).count("0/1") == 3
    assert meta["profile"] == "hardware" == model.profile
    plant = json.loads(meta["plant"])
    assert plant == model.plant and plant["Ts"] == 28e-6 and plant["Vref"] == 220.0     # exact (JSON floats)
    assert json.loads(meta["plant_units"]) == {k: RANGES[k][3] for k in model.plant if k in RANGES}
    assert "rotation" not in json.loads(meta["plant_units"])
    assert json.loads(meta["computation_delay"]) is True is model.computation_delay
    expert = json.loads(meta["expert"])
    assert expert == model.expert and expert["horizon"] == 2
    for text in ("hardware network", "one plant only", "Ts = 28 us", "L = 3 mH", "C = 45 uF", "Vdc = 510 V",
                 "Vref = 220 V", "f = 50 Hz", "one period late",
                 "labelled by FS-MPC horizon 2, delay compensation, switching effort 10"):
        assert text in meta["use"], text
    assert meta["use"] in doc and "switch states 0/1" in doc
