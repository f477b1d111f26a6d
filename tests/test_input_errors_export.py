"""Bad input to `annmpc export --onnx`, `annmpc firmware --model` and `--dask-scheduler`: one line
on stderr naming what is wrong (the layer, the tensor, the element, a plain number), exit
status 2, nothing written, and (the scheduler) found before any work."""
import subprocess
import sys

import numpy as np
import pytest

from annmpc.errors import ConfigError
from conftest import ROOT, one_line_error, run_cli
from gen_probe import random_model


def _one_line_error(p, *needles):
    """conftest.one_line_error, and no warning (numpy's) on the way."""
    line = one_line_error(p, *needles)
    assert "Warning" not in p.stderr and "np.float" not in p.stderr, p.stderr
    return line


def _model_file(path, *, layer=0, W=None, b=None, model=None):
    """A valid model with one weight W=((i, j), v) or bias b=(i, v) of ``layer`` (0-based) set."""
    model = model or random_model(3)
    if W is not None:
        model.layers[layer].W[W[0]] = W[1]
    if b is not None:
        model.layers[layer].b[b[0]] = b[1]
    model.save(path)
    return path


# ---------------------------------------------------------------- export --onnx
@pytest.fixture
def onnx():
    return pytest.importorskip("onnx", reason="onnx not installed (pip install 'annmpc[onnx]')")


@pytest.mark.parametrize("where,needle", [
    (dict(layer=0, W=((0, 0), 1e300)), "layer 1 weights W1[0][0] = 1e+300"),
    (dict(layer=1, b=(3, -1e39)), "layer 2 bias b2[3] = -1e+39"),
])
def test_onnx_float32_refuses_a_weight_float32_cannot_hold(tmp_path, onnx, where, needle):
    mpath = _model_file(tmp_path / "huge.json", **where)
    out = tmp_path / "m.onnx"
    p = run_cli("export", "--onnx", out, "--model", mpath, check=False)
    line = _one_line_error(p, "--dtype float32", needle, "float32's range", "--dtype float64")
    assert "RuntimeWarning" not in p.stderr and "a bug" not in line
    assert not out.exists() and list(tmp_path.iterdir()) == [mpath]      # nothing (temporary) left either
    # float64 holds it: the export the message suggests works
    run_cli("export", "--onnx", out, "--model", mpath, "--dtype", "float64")
    assert out.stat().st_size > 1000


def test_onnx_refuses_a_scaling_float32_cannot_hold(tmp_path, onnx):
    model = random_model(3)
    model.x_min[2], model.x_max[2] = 0.0, 1e-300        # gain 2 / (x_max - x_min) = 2e300
    mpath = _model_file(tmp_path / "narrow.json", model=model)
    p = run_cli("export", "--onnx", tmp_path / "m.onnx", "--model", mpath, check=False)
    _one_line_error(p, "the input scaling's gain x_gain[2] = 2e+300", "--dtype float64")
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_onnx_build_refuses_nonfinite_weights(onnx, dtype):
    from annmpc.codegen import onnx_export as ox
    model = random_model(3)                            # as a library caller may build one (no check())
    model.layers[1].W[4, 2] = np.nan
    with pytest.raises(ConfigError, match=r"^layer 2 weights W2\[4\]\[2\] = nan is not a finite number"):
        ox.build(model, dtype=dtype)


# ---------------------------------------------------------------- firmware --model
@pytest.mark.parametrize("where,needle", [
    (dict(layer=0, W=((0, 5), 1e300)), "layer 1 weights W[0][5] = 1e+300 ("),
    (dict(layer=1, b=(3, 1.41e299)), "layer 2 bias b[3] = 1.41e+299 is not representable as float32"),
    (dict(layer=1, W=((6, 1), -4e38)), "layer 2 weights W[6][1] = -4e+38"),
])
def test_firmware_names_the_constant_float32_cannot_hold(tmp_path, where, needle):
    mpath = _model_file(tmp_path / "hugeW.json", **where)
    out = tmp_path / "fw"
    p = run_cli("firmware", "--model", mpath, "--out", out, "--cache", tmp_path / "cache", check=False)
    line = _one_line_error(p, f"model {mpath}: ", needle, "float C")
    assert "code generation failed" not in line                       # found before code generation
    assert not out.exists()


def test_firmware_float32_check_follows_the_c_constants():
    """The check computes what the float C stores: layer 1 with the scaling folded in and x32 for
    the tanh table (not with libm's tanhf); a valid network passes, with either tanh."""
    from annmpc.codegen import ann_gen
    model = random_model(3)
    for tanh in ("table", "libm"):
        ann_gen.check_float32(model, tanh)
    g = 2.0 / (model.x_max[0] - model.x_min[0])                        # layer 1's gain on input 0
    model.layers[0].W[2, 0] = 3e38 / g / 32 * 1.5                     # fits float32 before x32, not after
    ann_gen.check_float32(model, "libm")
    with pytest.raises(ConfigError, match=r"^m\.json: layer 1 weights W\[2\]\[0\] = .* \(4\.5e\+38 in the float C: "
                                          r"the input scaling folded in, x32 for the tanh table\) is not"):
        ann_gen.check_float32(model, "table", where="m.json")


def test_firmware_names_the_applied_bias_row():
    """A network with the applied vector's switch states: their weights become one bias row per
    vector in the float C, checked (and named) too."""
    from annmpc.codegen import ann_gen
    from annmpc.control import features as feat
    feats = tuple(feat.PAPER_8) + ("sa_applied", "sb_applied", "sc_applied")
    model = random_model(3, features=feats)
    # switch inputs map 0..1 to -1..1: the folded bias b - W_sa - W_sb is b, the vectors' rows are not
    model.layers[0].W[1, feats.index("sa_applied")] = 2e37
    model.layers[0].W[1, feats.index("sb_applied")] = -2e37
    with pytest.raises(ConfigError, match=r"^model: layer 1 bias b\[1\] with vector \d \(\d{3}\) applied = "
                                          r".*\(-?1\.28e\+39 in the float C: the input scaling folded in, the "
                                          r"switch states' weights added, x32 for the tanh table\)"):
        ann_gen.check_float32(model)


def test_firmware_says_when_the_float_c_logits_overflow(tmp_path):
    """Every constant fits float32 but the sums do not (the golden vectors' logits): a plain
    number and the controller, not numpy's repr."""
    model = random_model(3)
    model.layers[1].W[2, :] = 3e38                    # the last layer: 15 x 3e38 overflows
    model.layers[1].W[5, :] = -3e38
    mpath = _model_file(tmp_path / "sums.json", model=model)
    out = tmp_path / "fw"
    p = run_cli("firmware", "--model", mpath, "--out", out, "--cache", tmp_path / "cache", check=False)
    _one_line_error(p, "annmpc_ann_f32", "beyond float32's range", "too large for float32")
    assert not out.exists()


def test_c_float_message_has_no_numpy_repr():
    from annmpc.codegen.qformat import c_float
    with pytest.raises(ValueError, match=r"^constant 1\.5e\+39 is not representable as float32$"):
        c_float(np.float64(1.5e39))


# ---------------------------------------------------------------- --dask-scheduler
def test_reproduce_finds_an_unreachable_scheduler_before_training(tmp_path):
    pytest.importorskip("distributed", reason="dask.distributed not installed (pip install 'annmpc[dask]')")
    cache, out = tmp_path / "cache", tmp_path / "out"
    p = run_cli("reproduce", "--cases", "S1", "--dask-scheduler", "tcp://127.0.0.1:1", "--cache", cache,
                "--out", out, check=False, timeout=60)
    _one_line_error(p, "--dask-scheduler tcp://127.0.0.1:1: nothing listens there (connection refused)")
    assert not cache.exists() and not out.exists()          # no dataset, no model, no C


def test_sweep_finds_an_unreachable_scheduler_before_running(tmp_path):
    pytest.importorskip("distributed", reason="dask.distributed not installed (pip install 'annmpc[dask]')")
    conds = tmp_path / "c.toml"
    conds.write_text('[[conditions]]\nname = "a"\nt_end = 0.11\nload = { kind = "open" }\n')
    p = run_cli("sweep", "--conditions", conds, "--dask-scheduler", "nope://x:1", "--out", tmp_path / "r.json",
                check=False, timeout=60)
    _one_line_error(p, "--dask-scheduler nope://x:1: not a Dask address", "tcp://host:8786")
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("address,needle", [
    ("tcp://127.0.0.1:1", r"nothing listens there \(connection refused\)"),
    ("tcp://127.0.0.1:port", "not a Dask address"),
    ("tcp://127.0.0.1", "not a Dask address"),
    ("foo://127.0.0.1:1", "not a Dask address"),
])
def test_check_scheduler_errors(address, needle):
    pytest.importorskip("distributed", reason="dask.distributed not installed (pip install 'annmpc[dask]')")
    from annmpc.report.sweep import check_scheduler
    with pytest.raises(ConfigError, match=f"^--dask-scheduler {address}: {needle}") as e:
        check_scheduler(address, timeout=0.3)
    assert "\n" not in str(e.value)


def test_check_scheduler_accepts_a_scheduler_and_refuses_a_worker():
    distributed = pytest.importorskip("distributed", reason="dask.distributed not installed")
    from annmpc.report.sweep import check_scheduler
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                                  protocol="tcp://") as cl:
        assert cl.scheduler_address.startswith("tcp://")
        check_scheduler(cl.scheduler_address, timeout=5)
        worker = next(iter(cl.workers.values())).address
        with pytest.raises(ConfigError, match="answers as a Dask Worker, not a scheduler"):
            check_scheduler(worker, timeout=5)


def test_check_scheduler_keeps_its_timeout_when_the_name_lookup_hangs(monkeypatch):
    """A host name whose lookup hangs (a slow DNS server) costs the stated timeout, not the lookup's."""
    pytest.importorskip("distributed", reason="dask.distributed not installed")
    import socket
    import time
    from annmpc.report.sweep import check_scheduler
    real = socket.getaddrinfo

    def slow(host, *args, **kw):
        if host == "slowdns.invalid":
            time.sleep(8)
        return real(host, *args, **kw)
    monkeypatch.setattr(socket, "getaddrinfo", slow)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="no Dask scheduler answered within 0.5 s"):
        check_scheduler("tcp://slowdns.invalid:8786", timeout=0.5)
    assert time.perf_counter() - t0 < 3.0


def test_without_dask_the_scheduler_option_says_what_to_install(tmp_path):
    """dask.distributed missing (simulated): the same one-line error as before, now before any work."""
    cache, out = tmp_path / "cache", tmp_path / "out"
    code = ("import sys; sys.modules['distributed'] = None; from annmpc.cli import main; "
            f"sys.exit(main(['reproduce', '--cases', 'S1', '--dask-scheduler', 'tcp://127.0.0.1:1', "
            f"'--cache', {str(cache)!r}, '--out', {str(out)!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    _one_line_error(p, "--dask-scheduler needs dask.distributed: pip install 'annmpc[dask]'")
    assert not cache.exists() and not out.exists()


def test_onnx_float32_says_when_the_sums_overflow(tmp_path, onnx):
    """Every weight fits float32, the logits do not: the reason and the remedy, not 'a bug'."""
    mpath = tmp_path / "sums.json"
    model = random_model(3)
    model.layers[-1].W[2, :] = 3e38
    model.save(mpath)
    out = tmp_path / "s.onnx"
    p = run_cli("export", "--onnx", out, "--model", mpath, check=False)
    line = _one_line_error(p, "the graph's sums overflow it", "--dtype float64")
    assert "RuntimeWarning" not in p.stderr and "a bug" not in line and not out.exists()


def test_firmware_float32_refusal_prints_no_numpy_warning(tmp_path):
    mpath = _model_file(tmp_path / "b.json", b=(1, 1.5e308))
    p = run_cli("firmware", "--model", mpath, "--out", tmp_path / "fw", "--cache", tmp_path / "cache", check=False)
    _one_line_error(p, "not representable as float32")
    assert "RuntimeWarning" not in p.stderr
