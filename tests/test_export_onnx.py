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
