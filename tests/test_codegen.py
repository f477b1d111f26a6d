"""Generated C: strict compiles, forbidden constructs, determinism, atomicity, C == Python."""
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from annmpc.codegen import ann_gen, mpc_gen
from annmpc.codegen.qformat import qmpy32
from annmpc.codegen.firmware import FirmwareOptions, contexts, generate
from annmpc.control import features as feat
from annmpc.control.mpc import FSMPC, MPCOptions
from annmpc.physics.conditions import get_condition
from annmpc.physics.params import SystemParams
from annmpc.physics.simulate import run
from annmpc.verify.cbuild import CController, build
from annmpc.verify.references import FixedANNReference
from conftest import run_cli
from gen_probe import EXPERT_13, MIXED, porting_firmware, random_model

STRICT = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Wsign-conversion",
          "-Wdouble-promotion", "-Wfloat-conversion", "-Wshadow", "-Werror", "-c"]
VARIANTS = {    # options, random_model arguments
    "h1": (FirmwareOptions(), dict(inputs=8)),
    "delay": (FirmwareOptions(mpc=MPCOptions(delay_comp=True)), dict(inputs=16)),
    "h2_libm": (FirmwareOptions(mpc=MPCOptions(horizon=2, measured_io=True), tanh="libm"), dict(inputs=8)),
    "h3_delay_lambda": (FirmwareOptions(mpc=MPCOptions(horizon=3, delay_comp=True, lambda_u=10.0)), dict(inputs=8)),
    "h3_io": (FirmwareOptions(mpc=MPCOptions(horizon=3, measured_io=True)), dict(inputs=8)),
    "hw19": (FirmwareOptions(mpc=MPCOptions(delay_comp=True)), dict(features=feat.HARDWARE_19, hidden=11)),
    "hw13": (FirmwareOptions(mpc=MPCOptions(delay_comp=True)), dict(features=EXPERT_13, hidden=11)),
    "mixed": (FirmwareOptions(), dict(features=MIXED, hidden=7)),
    "deep": (FirmwareOptions(fixed_tanh="interp"),                  # the default, auto: q16 direct
             dict(hidden=[12, 9, 6], activations=["tanh", "logsig", "linear"])),
    "hw13_interp": (FirmwareOptions(mpc=MPCOptions(delay_comp=True), fixed_tanh="interp"),
                    dict(features=EXPERT_13, hidden=11)),
    "deep_direct": (FirmwareOptions(fixed_tanh="direct"),           # the one-read fixed-point tanh
                    dict(hidden=[12, 9, 6], activations=["tanh", "logsig", "linear"], seed=2)),
    "no_tanh": (FirmwareOptions(), dict(hidden=[5], activations=["linear"], seed=3)),   # no table emitted
}


@pytest.fixture(scope="module")
def firmware(tmp_path_factory):
    """Every variant as `make firmware` writes it: the controllers and the porting kit."""
    out = {}
    for name, (opts, kw) in VARIANTS.items():
        d = tmp_path_factory.mktemp(name) / "gen"
        model = random_model(**kw)
        porting_firmware(d, model, opts, steps=40)
        out[name] = (d, model, opts)
    return out


# The porting kit's C also builds for a platform chosen by a macro: compile each of them too.
PLATFORMS = ([], ["-DANNMPC_CYCLES_DWT"], ["-DANNMPC_CYCLES_COUNTER=0x40000000UL"])
HOST_PLATFORMS = (["-DANNMPC_SELFTEST_MAIN", "-DANNMPC_PIL_HOST", "-DANNMPC_CYCLES_HOST",
                   "-D_POSIX_C_SOURCE=199309L"],)


def _compile(cmd, src, tmp_path):
    p = subprocess.run(cmd + [str(src), "-o", str(tmp_path / (src.stem + ".o"))], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def _sources(firmware):
    for name, (d, _m, _o) in firmware.items():
        for src in sorted(d.glob("*.c")):
            yield name, src


def test_gcc_strict(firmware, tmp_path):
    for _name, src in _sources(firmware):
        for plat in PLATFORMS + HOST_PLATFORMS:
            _compile(["gcc"] + STRICT + plat, src, tmp_path)


@pytest.mark.parametrize("target", [
    ["--target=msp430", "-ffreestanding"],
    ["--target=arm-none-eabi", "-mcpu=cortex-m4", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-ffreestanding"]])
def test_clang_cross(firmware, tmp_path, target):
    if shutil.which("clang") is None:
        pytest.skip("clang not installed (the README's prerequisites; .ci/run installs it)")
    for _name, src in _sources(firmware):
        for plat in PLATFORMS:
            _compile(["clang"] + target + STRICT + plat, src, tmp_path)


def _firmware_code(text: str) -> str:
    """The code a board compiles: comments and the hosted-only blocks (self-test main, PIL stdio
    hooks, chosen by ANNMPC_SELFTEST_MAIN / ANNMPC_PIL_HOST) removed."""
    code = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return re.sub(r"^#if defined\(ANNMPC_(?:SELFTEST_MAIN|PIL_HOST)\)\n.*?^#(?:elif|endif)", "", code,
                  flags=re.S | re.M)


def test_no_forbidden_constructs(firmware):
    assert {"annmpc_selftest.c", "annmpc_pil_target.c"} <= {s.name for _n, s in _sources(firmware)}
    for _name, src in _sources(firmware):
        text = src.read_text()
        code = _firmware_code(text)
        for bad in ("malloc", "free(", "printf", "double"):
            assert bad not in code, (src.name, bad)
        # no mutable file-scope variables: every file-scope declaration is const or a function
        for line in code.splitlines():
            if line.startswith("static ") and "(" not in line:
                assert line.startswith("static const "), (src.name, line)
        # no recursion: no function calls itself
        for fn in re.findall(r"^(?:static )?[a-z0-9_]+ \*?([a-z0-9_]+)\(", code, flags=re.M):
            body = code.split(fn + "(", 1)[1]
            body = body[body.index("{"):]
            depth, end = 0, 0
            for i, ch in enumerate(body):
                depth += ch == "{"
                depth -= ch == "}"
                if depth == 0:
                    end = i
                    break
            assert fn + "(" not in body[:end], (src.name, fn)
    # float literals are f-suffixed in the float path
    d = firmware["h1"][0]
    for name in ("annmpc_ann_f32.c", "annmpc_mpc_f32.c"):
        code = re.sub(r"/\*.*?\*/", "", (d / name).read_text(), flags=re.S)
        for lit in re.findall(r"(?<![\w.])(\d+\.\d*(?:e[-+]?\d+)?)(?![\w.])", code):
            pytest.fail(f"{name}: unsuffixed literal {lit}")


def test_a_network_of_switch_states_only_is_refused(tmp_path):
    """Switch states become layer 1's bias rows: with no measured input there is nothing left to
    multiply (the C would hold zero-length arrays), so generation stops with a clear error."""
    with pytest.raises(ValueError, match="no measured input"):
        generate(random_model(features=("sa_applied", "sb_applied"), hidden=5), SystemParams(), tmp_path / "g")
    assert not (tmp_path / "g").exists()


def test_deterministic_and_atomic(tmp_path):
    model = random_model(3)
    a, b = tmp_path / "a", tmp_path / "b"
    generate(model, SystemParams(), a)
    generate(model, SystemParams(), b)
    fa = {p.name: p.read_bytes() for p in a.iterdir()}
    assert fa == {p.name: p.read_bytes() for p in b.iterdir()}
    bad = random_model(3)
    bad.W1[0, 0] = 1e300                       # cannot be represented: generation must fail ...
    with pytest.raises(ValueError):
        generate(bad, SystemParams(), a)
    assert {p.name: p.read_bytes() for p in a.iterdir()} == fa   # ... leaving the old output intact
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_scaling_fold_is_exact():
    model = random_model(5)
    X = np.random.default_rng(1).normal(0, 100, (1000, 8))
    W1, b1 = ann_gen.fold_scaling(model)
    z_ref = model.scale(X) @ model.W1.T + model.b1
    assert np.allclose(X @ W1.T + b1, z_ref, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("features", [EXPERT_13, MIXED, feat.HARDWARE_19])
def test_applied_vector_fold_is_the_network(features):
    """Layer 1 multiplies the measured inputs and takes the applied vector's switch states as a
    bias row (ann_gen.applied_bias): the same function as the whole weight matrix times every
    input, in float (to rounding) and in fixed point (to its quantisation), for every vector."""
    from annmpc.verify.references import Q16_ONE
    model = random_model(seed=6, features=features, hidden=9)
    rng = np.random.default_rng(1)
    n = 2000
    X8 = rng.uniform(-1, 1, (n, 8)) * np.array([60, 60, 200, 200, 60, 60, 200, 200])
    applied = rng.integers(0, 7, n)
    X = feat.build(model.features, X8, applied)
    (W1, b1, act), *rest = ann_gen.folded_layers(model)
    z = ann_gen.tanh_interp_float(X @ W1.T + b1)               # every input through W1, no fold
    for W, b, act in rest:
        z = z @ W.T + b
    got = ann_gen.float_emulate(model, X)
    assert np.max(np.abs(got - z)) < 1e-9 * max(1.0, np.abs(z).max())
    for width in (16, 32):
        ctx = ann_gen.fixed_context(model, "p", width)
        Xi = feat.build(model.features, np.round(X8 * 2 ** 16).astype(np.int64), applied, one=Q16_ONE)
        zi = ann_gen.fixed_emulate(ctx, Xi) / 2.0 ** ctx["qa_out"]
        assert np.max(np.abs(zi - got)) < (0.05 if width == 16 else 1e-3) * max(1.0, np.abs(got).max()), width
        # the C's bias row of each vector is the network's own b + W_app S to half an LSB of the
        # layer's sum (one rounding, not a quantised weight per switch input: in q16 those weights
        # had only Q(qa - 14), up to 2^-5 off each)
        L1 = ctx["layers"][0]
        cont, app = ann_gen.split_inputs(model)
        S = feat.SWITCH_TABLE[:, ctx["applied_legs"]]
        rows = ann_gen.applied_bias(b1, W1[:, app], S)
        err = np.abs(np.asarray(L1["b_table_int"]) / 2.0 ** L1["qa"] - rows)
        assert err.max() <= 2.0 ** -(L1["qa"] + 1), (width, err.max())


def test_applied_bias_rows_alone_bound_the_sum(tmp_path):
    """The rows replace the plain bias, which is no vector's row (the switch table has no 000):
    a network whose switch weights cancel a large bias in every row generates (the plain bias
    is neither rounded nor stored), and its fixed C equals the emulation at the extremes of the
    declared input range."""
    model = random_model(seed=1, hidden=4, features=EXPERT_13)
    L1 = model.layers[0]
    L1.W[:, :10] *= 1e-3                 # small measured-input weights
    L1.W[:, 10:] = 5.0                   # switch-state weights, common mode
    L1.b[:] = -5.0
    d = tmp_path / "g"
    generate(model, SystemParams(), d, FirmwareOptions(mpc=MPCOptions(delay_comp=True)))
    ctx = {c["prefix"]: c for c in contexts(model, SystemParams(), FirmwareOptions(mpc=MPCOptions(delay_comp=True)))}
    built = build(d)
    rng = np.random.default_rng(5)
    for prefix in ("annmpc_ann_q16", "annmpc_ann_q32"):
        c = ctx[prefix]
        assert c["layers"][0]["b_int"] is None and c["layers"][0]["qa"] >= 24, prefix
        imax = [int(v.rstrip("L")) for v in c["in_max"]]
        lim = [0] * 8                                   # in[] slots the network does not read: 0
        for f in c["features"]:
            if f["src"] == "in":
                lim[f["index"]] = imax[f["x"]]
        cc, em = CController(built, prefix), FixedANNReference(c)
        for _ in range(200):
            x = [int(s * v) for s, v in zip(rng.choice([-1, 1], 8), lim)]
            assert cc.step_raw(x) == em.step(x) and cc.debug() == list(em.last_logits), prefix


def test_tanh_table_error_is_small_and_reported():
    err = ann_gen.tanh_table_error()
    assert 1e-6 < err < 1.5e-4


def test_tanh_lines_are_the_chords_and_the_float32_table_is_monotone_and_odd():
    """Segment i's line c + m u passes through tanh(i / 32) and tanh((i + 1) / 32), so the table
    is the linear interpolation it replaces; the last row is the clamp (tanh(8), slope 0). In
    float32 (the C's arithmetic) the table tanh is odd, nondecreasing up to one rounding where
    two segments meet (c and m are rounded separately: a step back of at most 1 ulp of 1.0 near
    saturation) and within the reported error of tanh on a grid that crosses every boundary."""
    lines = ann_gen.tanh_lines_float()
    n = ann_gen.TANH_SEGMENTS
    i = np.arange(n)
    assert lines.shape == (n + 1, 2)
    assert np.allclose(lines[:n, 0] + lines[:n, 1] * i, np.tanh(i / 32), rtol=0, atol=1e-15)
    assert np.allclose(lines[:n, 0] + lines[:n, 1] * (i + 1), np.tanh((i + 1) / 32), rtol=0, atol=1e-15)
    assert lines[n, 1] == 0 and lines[n, 0] == np.tanh(8.0)
    z = np.linspace(-9, 9, 2_000_001).astype(np.float32)
    y = ann_gen.tanh_interp_float(z, np.float32)
    assert y.dtype == np.float32
    assert np.min(np.diff(y)) >= -np.finfo(np.float32).eps
    assert np.array_equal(ann_gen.tanh_interp_float(-z, np.float32), -y)
    assert np.max(np.abs(y - np.tanh(z.astype(np.float64)))) < ann_gen.tanh_table_error() + 1e-6


def test_signed_float_table_is_the_odd_extension_bit_for_bit():
    """The float C indexes one table over both signs (no abs, no sign select): row n + i is
    segment i, row n - i = (-c_i, m_i). In float32 that is exactly sign(z) (c + m |u|) of the
    half table, NaN and infinities included (the clamp sends NaN to +tanh(8))."""
    n = ann_gen.TANH_SEGMENTS
    half = ann_gen.tanh_lines_float()
    signed = ann_gen.tanh_signed_lines_float()
    assert signed.shape == (2 * n + 1, 2)
    assert np.array_equal(signed[n:], half)
    assert np.array_equal(signed[:n][::-1], np.stack([-half[1:, 0], half[1:, 1]], axis=1))
    L = half.astype(np.float32)
    rng = np.random.default_rng(3)
    z = np.concatenate([np.linspace(-9, 9, 1_000_001), rng.normal(0, 3, 500_000), np.arange(-300, 301) / 32,
                        [np.nan, np.inf, -np.inf, -0.0, 0.0]]).astype(np.float32)
    with np.errstate(invalid="ignore"):
        u = np.abs(z) * np.float32(32)
        u = np.where(u < n, u, np.float32(n))
        i = u.astype(np.int64)
    y_half = L[i, 0] + u * L[i, 1]
    y_half = np.where(z < 0, -y_half, y_half)
    with np.errstate(invalid="ignore"):
        y = ann_gen.tanh_interp_float(z, np.float32)
    assert np.array_equal(y.view(np.int32), y_half.view(np.int32))


def _recorded_inputs(n=100_000):
    """Closed-loop inputs of FS-MPC on a few operating points, plus random spread around them."""
    xs = []
    for case in ("S1", "S12", "S20", "S33"):
        c = get_condition(case)
        xs.append(run(c.params, c.load, FSMPC(c.params), 0.05).inputs)
    X = np.concatenate(xs)
    rng = np.random.default_rng(0)
    reps = int(np.ceil(n / len(X)))
    X = np.concatenate([X * rng.uniform(0.8, 1.2, (len(X), 8)) for _ in range(reps)])[:n]
    return X


def test_ann_float_c_matches_python_on_100k_inputs(firmware):
    d, model, _o = firmware["h1"]
    built = build(d)
    cc = CController(built, "annmpc_ann_f32")
    X = _recorded_inputs()
    ref = ann_gen.float_emulate(model, X, "table")
    logits = np.empty_like(ref)
    dec = np.empty(len(X), dtype=int)
    for k in range(len(X)):
        dec[k] = cc.step(X[k])
        logits[k] = cc.debug()
    scale = np.maximum(1.0, np.abs(ref).max(axis=1, keepdims=True))
    assert np.max(np.abs(logits - ref) / scale) < 5e-5
    assert np.mean(dec == ref.argmax(axis=1)) >= 0.9999


def test_stateful_float_c_matches_python(firmware):
    """Networks with previous-sample and applied-vector inputs: the float C keeps the previous
    sample in its state (a copy at the end of each step) and folds the applied vector into a
    bias row of layer 1; its logits follow the Python twin stepped with its own state, in closed
    loop, and so do its decisions (both sides applying the C's decision: a near tie cannot
    make them drift apart)."""
    from annmpc.verify.references import FloatANNReference
    p = SystemParams()
    for name in ("hw19", "hw13", "mixed"):
        d, model, opts = firmware[name]
        cc = CController(build(d), "annmpc_ann_f32")
        ref = FloatANNReference(model)
        X = run(p, get_condition("S12").load, FSMPC(p, opts.mpc), 0.03, computation_delay=True).inputs
        same = 0
        for k in range(len(X)):
            u = cc.step(X[k])
            same += u == ref.step(X[k])
            ref.sync(u)
            z = np.asarray(ref.last_logits)
            assert np.max(np.abs(np.asarray(cc.debug()) - z)) <= 5e-5 * max(1.0, np.abs(z).max()), (name, k)
        assert same >= 0.999 * len(X), (name, same, len(X))


def test_float_c_and_python_decide_alike_on_nan_and_inf(firmware, tmp_path):
    """The float C's argmax: the first maximum wins and a NaN logit never replaces the best so far;
    control.ann.decide is the same rule in Python (np.argmax would pick the first NaN). Checked on
    a network with no hidden layer, whose logits follow NaN and infinite inputs, and on the h1
    network, through the C and the Python twin (FloatANNReference) step by step."""
    from annmpc.control.ann import decide
    from annmpc.verify.references import FloatANNReference
    z = np.array([[np.nan, 1, 2, 0, 0, 0, 0], [1, np.nan, 3, 3, 0, 0, 0], [0] * 7, [-np.inf, np.nan, -1, 5, 5, 0, 0]])
    assert decide(z).tolist() == [0, 2, 0, 3]
    rng = np.random.default_rng(5)
    finite = rng.normal(0, 1, (1000, 7))
    assert np.array_equal(decide(finite), finite.argmax(axis=1))
    lin = random_model(hidden=[], activations=[], seed=4)
    d = tmp_path / "lin"
    generate(lin, SystemParams(), d)
    X = []                                     # two infinite inputs: inf - inf makes some logits NaN
    for i in range(8):
        for j in range(i + 1, 8):
            for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                x = rng.normal(0, 100, 8)
                x[i], x[j] = si * np.inf, sj * np.inf
                X.append(x)
    X += [np.full(8, np.nan), np.full(8, 1e38), np.full(8, -1e38)]
    X = np.array(X)
    with np.errstate(invalid="ignore", over="ignore"):
        Z = FloatANNReference(lin).batch(X)
    assert np.any(decide(Z) != np.argmax(Z, axis=1))        # inputs where the two rules differ
    for model, folder in ((lin, d), (firmware["h1"][1], firmware["h1"][0])):
        cc = CController(build(folder), "annmpc_ann_f32")
        ref = FloatANNReference(model)
        with np.errstate(invalid="ignore", over="ignore"):
            for k in range(len(X)):
                assert cc.step(X[k]) == ref.step(X[k]), (k, X[k], cc.debug(), ref.last_logits)


def test_fixed_controllers_equal_their_emulation(firmware):
    for name, (d, model, opts) in firmware.items():
        built = build(d)
        ctx = {c["prefix"]: c for c in contexts(model, SystemParams(), opts)}
        c = get_condition("S12")
        p = SystemParams()
        X = run(p, c.load, FSMPC(p, opts.mpc), 0.03, computation_delay=opts.mpc.delay_comp).inputs
        for prefix in ("annmpc_ann_q32", "annmpc_ann_q16"):
            cc = CController(built, prefix)
            xi = np.array([cc.quantise(x) for x in X], dtype=np.int64)
            em = FixedANNReference(ctx[prefix])       # the emulation, stepped with its own state
            for k in range(len(X)):
                u = cc.step_raw(xi[k])
                assert u == em.step(xi[k]) and cc.debug() == list(em.last_logits), (name, prefix, k)
            # the same through the batch form, with the applied vector taken from the decisions
            cc.reset()
            dec = [cc.step_raw(x) for x in xi]
            Z = FixedANNReference(ctx[prefix]).batch(xi, feat.applied_from_decisions(dec))
            assert np.array_equal(Z.argmax(axis=1), dec), (name, prefix)
        cc = CController(built, "annmpc_mpc_q32")
        em = mpc_gen.FixedMPCEmulator(ctx["annmpc_mpc_q32"])
        for k in range(len(X)):
            xi = cc.quantise(X[k])
            assert cc.step_raw(xi) == em.step(xi) and cc.debug() == em.costs, (name, k)


def test_q16_inputs_round_to_nearest_and_saturate(firmware):
    """The 16-bit ANN takes each input to the nearest step of its Q (+ half an LSB, then the
    floor shift: no half-LSB bias), after the clamp to the declared range: on both sides of every
    half step and at the int32 and declared extremes, the C equals the emulation and the emulated
    inputs are round-half-up of the clamped value, within int16."""
    d, model, opts = firmware["h1"]
    ctx = {c["prefix"]: c for c in contexts(model, SystemParams(), opts)}["annmpc_ann_q16"]
    sh = np.asarray(ctx["in_shift"])
    imax = np.array([int(v.rstrip("L")) for v in ctx["in_max"]])
    assert np.all(sh > 0)
    k = np.arange(-40, 41)[:, None]
    half = (k << sh) + (1 << (sh - 1))                               # exactly half a step
    X = np.concatenate([half - 1, half, half + 1, k << sh, [imax, -imax, imax + 1, -imax - 1],
                        np.full((1, 8), 2**31 - 1), np.full((1, 8), -2**31)]).astype(np.int64)
    a = ann_gen.fixed_inputs(ctx, X)
    c = np.clip(X, -imax, imax)
    assert np.array_equal(a, np.floor(c / 2.0 ** sh + 0.5).astype(np.int64))
    assert np.array_equal(a[len(k):2 * len(k)], (k + 1) * np.ones((1, 8), dtype=np.int64))   # ties go up
    assert a.max() <= 32767 and a.min() >= -32768
    cc = CController(build(d), "annmpc_ann_q16")
    em = FixedANNReference(ctx)
    for x in X:
        assert cc.step_raw([int(v) for v in x]) == em.step(x) and cc.debug() == list(em.last_logits)


def _check_extremes(d, ctx, name):
    cc = CController(build(d), "annmpc_mpc_q32")
    em = mpc_gen.FixedMPCEmulator(ctx)
    vm, im = int(ctx["v_max"].rstrip("L")), int(ctx["i_max"].rstrip("L"))
    lim = [im, im, vm, vm, im, im, vm, vm]
    rng = np.random.default_rng(2)
    for k in range(400):
        x = [int(s * l) for s, l in zip(rng.choice([-1, 1], 8), lim)]
        assert cc.step_raw(x) == em.step(x)
        assert cc.debug() == em.costs and min(em.costs) >= 0, name


def test_fixed_mpc_extremes_do_not_overflow(firmware):
    """At the corners of the declared range every intermediate stays inside its format: the
    emulation (Python ints, no wrap) and the C agree, and the costs are non-negative."""
    for name, (d, model, opts) in firmware.items():
        ctx = {c["prefix"]: c for c in contexts(model, SystemParams(), opts)}["annmpc_mpc_q32"]
        _check_extremes(d, ctx, name)


def test_fixed_mpc_largest_switching_weight_fits(tmp_path):
    """lambda_u at its maximum (1e6 V^2): the cost format still holds three levels of errors and
    three switching terms at the corners of the range."""
    opts = FirmwareOptions(mpc=MPCOptions(horizon=3, delay_comp=True, lambda_u=1e6),
                           controllers=("annmpc_mpc_q32",))
    generate(random_model(), SystemParams(), tmp_path, opts)
    (ctx,) = contexts(random_model(), SystemParams(), opts)
    assert ctx["Q"]["J"] < 6 and max(max(r) for r in ctx["sw_q"]) < 2 ** 31 // 3
    _check_extremes(tmp_path, ctx, "lambda 1e6")


def test_float_mpc_c_matches_python(firmware):
    for name, (d, _m, opts) in firmware.items():
        c = get_condition("S2")
        res = run(c.params, c.load, FSMPC(SystemParams(), opts.mpc), 0.04, computation_delay=opts.mpc.delay_comp)
        cc = CController(build(d), "annmpc_mpc_f32")
        py = FSMPC(SystemParams(), opts.mpc)
        for k, x in enumerate(res.inputs):
            u_c, u_p = cc.step(x), py.step(x)
            if u_c != u_p:       # allowed only for a near-tie of the float32 cost
                J = np.asarray(py.last_costs).reshape(7, -1)             # best sequence per first vector
                pick = lambda u: J[u].min()
                assert abs(pick(u_c) - pick(u_p)) <= 1e-5 * max(1.0, abs(pick(u_p))), (name, k)
                py.applied = u_c


def test_horizon_three_debug_costs_and_manifest(firmware):
    """The 343 costs (l1*49 + l2*7 + l3) reach Python through the manifest's debug length, and
    equal the emulation's / agree with the Python expert's to float32 rounding."""
    d, _m, opts = firmware["h3_delay_lambda"]
    m = json.loads((d / "manifest.json").read_text())
    for e in m["controllers"]:
        if e["kind"] == "fsmpc":
            assert e["debug"] == {"field": "cost", "length": 343} and e["context"]["horizon"] == 3
            assert "cost[343]" in (d / e["header"]).read_text()
    cc = CController(build(d), "annmpc_mpc_f32")
    py = FSMPC(SystemParams(), opts.mpc)
    x = np.array([3.0, 1.0, 150.0, -20.0, 1.0, 0.0, 180.0, 60.0])
    for _ in range(3):
        u = cc.step(x)
        assert u == py.step(x)
        J = np.asarray(py.last_costs).ravel()
        assert len(cc.debug()) == 343 and np.allclose(cc.debug(), J, rtol=1e-4, atol=1e-3)


def test_mpc_headers_name_their_expert_as_the_tool_does(firmware):
    """The generated FS-MPC's title is MPCOptions.describe of its options (measured io included)."""
    for name in ("h2_libm", "h3_delay_lambda", "h3_io"):
        d, _m, opts = firmware[name]
        for h in ("annmpc_mpc_f32.h", "annmpc_mpc_q32.h"):
            assert f"FS-MPC {opts.mpc.describe()}," in (d / h).read_text(), (name, h)
    assert "measured io" in (firmware["h3_io"][0] / "annmpc_mpc_f32.h").read_text()


def test_manifest_lists_everything(firmware):
    d = firmware["h1"][0]
    m = json.loads((d / "manifest.json").read_text())
    assert {c["name"] for c in m["controllers"]} == {"annmpc_ann_f32", "annmpc_ann_q32", "annmpc_ann_q16",
                                                    "annmpc_mpc_f32", "annmpc_mpc_q32"}
    for c in m["controllers"]:
        assert set(c) >= {"name", "kind", "arithmetic", "header", "sources", "state_type", "init", "step",
                          "input_type", "inputs", "ops"}
        assert [i["name"] for i in c["inputs"]][0] == "if_alpha" and len(c["inputs"]) == 8
    assert set(m["files"]) == {p.name for p in d.iterdir() if p.name != "manifest.json"}


@pytest.mark.parametrize("content,msg", [("{not json", "not valid JSON"), ('{"schema": "x"}', "schema"),
                                         (None, "shape")])
def test_corrupt_model_one_line_error(tmp_path, content, msg):
    path = tmp_path / "model.json"
    if content is None:
        d = random_model().to_json()
        d["weights"]["layers"][0]["W"] = d["weights"]["layers"][0]["W"][:3]
        content = json.dumps(d)
    path.write_text(content)
    out = tmp_path / "gen"
    p = run_cli("firmware", "--model", path, "--out", out, check=False)
    assert p.returncode == 2 and msg in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("width", [16, 32])
def test_fixed_tanh_lines_give_the_interpolation_bits(width):
    """The fixed-point table as lines (c + (m a) >> shift) is bit for bit the interpolation
    T[i] + ((T[i + 1] - T[i]) frac) >> shift it replaced, over the whole input range and beyond
    (both clamp sides); c and m fit the table's type and m >= 0 (the q16 product is unsigned)."""
    ctx = ann_gen.fixed_context(random_model(3), "x", width, tanh="interp")
    sh, zmax = ctx["tanh_shift"], int(ctx["z_max"])
    t = np.asarray(ctx["tanh_int"], dtype=np.int64)
    z = np.arange(-2 * zmax, 2 * zmax, 1 if width == 16 else 4099, dtype=np.int64)
    a = np.minimum(np.abs(z), zmax)
    i, frac = a >> sh, a & ((1 << sh) - 1)
    d = t[i + 1] - t[i]
    y = t[i] + (qmpy32(d, frac, sh) if width == 32 else (d * frac) >> sh)
    assert np.array_equal(ann_gen._tanh_fixed(z, ctx), np.where(z < 0, -y, y))
    lines = np.asarray(ctx["tanh_lines_int"])
    assert lines.min() >= -2 ** (width - 1) and lines.max() < 2 ** (width - 1)
    assert lines[:, 1].min() >= 0


@pytest.mark.parametrize("width", [16, 32])
def test_fixed_direct_tanh_reads_the_cell_of_the_sum(width):
    """--fixed-tanh direct: a layer reads the table with its sum as it is, cell = min(|sum|, a_max)
    >> shift, which is exactly the table's float64 definition (trunc(|z| 256), z = sum / 2^qa,
    tanh(z / 2) for logsig) and odd (but at 0); no shift into the table's Q first (it rounded negative
    sums towards the next cell). A layer whose sums cannot reach the last cell clamps at INT32_MAX."""
    model = random_model(5, hidden=[6, 5], activations=["tanh", "logsig"])
    small = random_model(5, hidden=[6, 5], activations=["tanh", "logsig"])
    small.layers[1].W *= 1e-3                           # layer 2's sums stay far below tanh's clamp
    small.layers[1].b *= 1e-3
    for m, capped in ((model, False), (small, True)):
        ctx = ann_gen.fixed_context(m, "x", width, tanh="direct")
        t = np.asarray(ctx["tanh_table_int"], dtype=np.int64)
        hid = [L for L in ctx["layers"] if L["act"] in ("tanh", "logsig")]
        assert hid[0]["a_max"] < 2**31 - 1 and (hid[1]["a_max"] == 2**31 - 1 or not capped)
        for L in hid:
            assert L["a_max"] == min(ann_gen.DIRECT_CELLS << L["tanh_shift"], 2**31 - 1)
            q = L["qa"] + (1 if L["act"] == "logsig" else 0)
            assert L["tanh_shift"] == min(q - ann_gen.DIRECT_STEP_LOG2, 31)
            z = np.unique(np.concatenate([np.linspace(-(2**31 - 1), 2**31 - 1, 20001).astype(np.int64),
                                          np.arange(-70000, 70000, 3), [-(2**31 - 1), 2**31 - 1]]))
            y = ann_gen._tanh_fixed(z, ctx, L["tanh_shift"], L["a_max"])
            cell = np.minimum(np.trunc(np.abs(z) / 2.0 ** q * 2 ** ann_gen.DIRECT_STEP_LOG2), ann_gen.DIRECT_CELLS)
            ty = t[cell.astype(np.int64)]
            assert np.array_equal(y, np.where(z < 0, -ty, ty))        # tanh(0) reads cell 0: +T[0]
            nz = z != 0
            assert np.array_equal(ann_gen._tanh_fixed(-z[nz], ctx, L["tanh_shift"], L["a_max"]), -y[nz])
        X = np.random.default_rng(1).uniform(m.x_min, m.x_max, (256, len(m.x_min)))
        ann_gen.fixed_emulate(ctx, np.round(X * 65536).astype(np.int64))   # the bounds hold (no overflow)


@pytest.mark.parametrize("tie_wins", [True, False])
def test_fixed_argmax_first_maximum_wins_on_ties(tmp_path, tie_wins):
    """The fixed-point argmax is a chain of selects: on an exact tie the first maximum wins (as
    control.ann.decide). Logits 2 and 5 come from identical rows with the largest bias, so they
    tie at the top for every input; with logit 5's bias one step higher, 5 wins instead."""
    model = random_model(hidden=[], activations=[], seed=4)
    out = model.layers[-1]
    out.W[5] = out.W[2]
    out.b[2] = 40.0
    out.b[5] = 40.0 if tie_wins else 40.5
    d = tmp_path / "tie"
    generate(model, SystemParams(), d)
    rng = np.random.default_rng(3)
    X = rng.uniform(model.x_min, model.x_max, (64, len(model.x_min)))
    want = 2 if tie_wins else 5
    built = build(d)
    for prefix in ("annmpc_ann_q32", "annmpc_ann_q16"):
        cc = CController(built, prefix)
        assert [cc.step(x) for x in X] == [want] * len(X), prefix


@pytest.mark.parametrize("width", [16, 32])
def test_fixed_direct_tanh_is_one_read_within_half_a_cell(width):
    """--fixed-tanh direct: y = sign(z) T[min(|z|, z_max) >> shift], T = tanh at each cell's middle
    rounded to Q15 / Q30; its error against tanh is at most half a cell (2^-9, slope <= 1) plus
    the rounding, everywhere (beyond the range: 1 - tanh(5) < 2^-9); the table increases and
    fits its type. The emulation is checked against the C in test_fixed_controllers_equal_their_emulation."""
    ctx = ann_gen.fixed_context(random_model(3), "x", width, tanh="direct")
    qz, qh, sh, zmax = ctx["qz"], ctx["qh"], ctx["tanh_shift"], int(ctx["z_max"])
    assert sh == qz - ann_gen.DIRECT_STEP_LOG2 and zmax == ann_gen.DIRECT_CELLS << sh
    t = np.asarray(ctx["tanh_table_int"], dtype=np.int64)
    assert len(t) == ann_gen.DIRECT_CELLS + 1 and np.all(np.diff(t) >= 0)
    assert 0 <= t.min() and t.max() < 2 ** (width - 1)
    z = np.arange(-2 * zmax, 2 * zmax, 7 if width == 16 else 70001, dtype=np.int64)
    y = ann_gen._tanh_fixed(z, ctx)
    idx = np.minimum(np.abs(z), zmax) >> sh
    assert np.array_equal(y, np.sign(z) * t[idx])
    err = np.abs(y / 2.0 ** qh - np.tanh(z / 2.0 ** qz))
    assert err.max() <= 2.0 ** -9 + 2.0 ** -qh
    assert err.max() > 2.0 ** -10                    # a one-read table, not the interpolation
    assert ann_gen.tanh_direct_error() == pytest.approx(np.tanh(2.0 ** -9), rel=1e-3)
    with pytest.raises(ValueError, match="fixed-point tanh"):
        ann_gen.fixed_context(random_model(3), "x", width, tanh="cubic")
    # the interpolation leaves no trace in the context: manifests from before the option still match
    assert ctx["fixed_tanh"] == "direct" and "fixed_tanh" not in ann_gen.fixed_context(random_model(3), "x", width,
                                                                                      tanh="interp")
    # the default, auto: the direct table in q16, the interpolation in q32
    auto = ann_gen.fixed_context(random_model(3), "x", width)
    assert auto.get("fixed_tanh", "interp") == ("direct" if width == 16 else "interp")
