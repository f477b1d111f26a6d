"""The __TMS320C28XX__ branch of the generated C, compiled on the host against tests/c28x_shim.h
(TI's intrinsics with their documented semantics) and with the q32 layers' generated assembly
translated into C (tests/c28x_asm.py), and run: fixed point bit-exact with the emulation, float32
within the rounding bound, the TI pragmas where cl2000 needs them, the assembly's instructions what
the cost model charges."""
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from annmpc.codegen.firmware import FirmwareOptions, contexts, generate
from annmpc.control import features as feat
from annmpc.control.mpc import FSMPC, MPCOptions
from annmpc.physics.conditions import get_condition
from annmpc.physics.params import SystemParams
from annmpc.physics.simulate import run
from annmpc.verify.cbuild import CController, build
from annmpc.verify.references import FixedANNReference, FixedMPCReference, FloatANNReference
from annmpc.verify.roundoff import ann_logit_bounds
import c28x_asm
from gen_probe import random_model

SHIM = Path(__file__).with_name("c28x_shim.h")
TI_DEFS = ("-D__TMS320C28XX__", "-include", str(SHIM), "-Wno-unknown-pragmas", "-fno-strict-aliasing")
TI_FLAGS = ("-std=c99", "-O2", *TI_DEFS)
STRICT = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Wsign-conversion",
          "-Wdouble-promotion", "-Wshadow", "-Werror", "-c")
MODELS = {"paper": dict(inputs=8), "hw19": dict(features=feat.HARDWARE_19, hidden=11),
          "deep": dict(hidden=[12, 9, 6], activations=["tanh", "logsig", "linear"])}


@pytest.fixture(scope="module", params=sorted(MODELS))
def ti_build(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"ti_{request.param}")
    model = random_model(seed=4, **MODELS[request.param])
    # the deep network with the interpolating tanh in q16 too (the default, auto: q16 direct)
    opts = FirmwareOptions(mpc=MPCOptions(delay_comp=True), fixed_tanh="interp" if request.param == "deep" else "auto")
    generate(model, SystemParams(), d, opts)
    # the q32 layers' routines: the generated assembly, translated instruction by instruction
    asm = tmp_path_factory.mktemp("asm") / "q32_layers.c"
    asm.write_text(c28x_asm.translate((d / "annmpc_ann_q32_layers.asm").read_text(),
                                      (d / "annmpc_ann_q32.c").read_text()))
    built = build(d, cflags=TI_FLAGS, build_root=tmp_path_factory.mktemp("cffi"), extra_sources=[asm])
    return d, model, opts, built


def _inputs():
    c = get_condition("S12")
    p = SystemParams()
    X = run(p, c.load, FSMPC(p, MPCOptions(delay_comp=True)), 0.03, computation_delay=True).inputs
    rng = np.random.default_rng(3)
    return np.concatenate([X, X[:200] * rng.uniform(0.5, 3.0, (200, 8))])     # beyond the range too


def test_ti_branch_fixed_point_is_bit_exact(ti_build):
    d, model, opts, built = ti_build
    ctx = {c["prefix"]: c for c in contexts(model, SystemParams(), opts)}
    X = _inputs()
    for name in ("annmpc_ann_q16", "annmpc_ann_q32", "annmpc_mpc_q32"):
        cc = CController(built, name)
        ann = ctx[name]["kind"] == "ann"
        ref = FixedANNReference(ctx[name]) if ann else FixedMPCReference(ctx[name])
        for k, x in enumerate(X):
            xi = cc.quantise(x)
            u = cc.step_raw(xi)
            assert u == ref.step(xi), (name, k)
            dbg = ref.last_logits if ann else ref.last_costs
            assert cc.debug() == [int(v) for v in np.ravel(dbg)], (name, k)


def test_ti_branch_float_is_within_the_rounding_bound(ti_build):
    d, model, _opts, built = ti_build
    X = _inputs()
    cc = CController(built, "annmpc_ann_f32")
    ref = FloatANNReference(model)
    dec = []
    Z = np.empty((len(X), 7))
    for k, x in enumerate(X):
        dec.append(cc.step(x))
        Z[k] = cc.debug()
    applied = feat.applied_from_decisions(dec)
    Zr = ref.batch(X, applied)
    bound = ann_logit_bounds(model, feat.build(model.features, X, applied))
    assert np.all(np.abs(Z - Zr) <= bound)


def test_ti_branch_compiles_strict(ti_build, tmp_path):
    """gcc on the host, and clang for a 16-bit-int target (msp430) as on the C28x, where int is 16
    bits and long 32: the TI branch's integer promotions and constants are checked at that width."""
    import shutil
    import subprocess
    d = ti_build[0]
    compilers = [["gcc"]] + ([["clang", "--target=msp430", "-ffreestanding"]] if shutil.which("clang") else [])
    for cc in compilers:
        for src in sorted(d.glob("*.c")):
            p = subprocess.run([*cc, *STRICT, *TI_DEFS, f"-I{d}", str(src), "-o", str(tmp_path / (src.stem + ".o"))],
                               capture_output=True, text=True)
            assert p.returncode == 0, (cc[0], src.name, p.stderr)


def test_ti_pragmas_sit_where_cl2000_needs_them(ti_build):
    d = ti_build[0]
    q16 = (d / "annmpc_ann_q16.c").read_text()
    for k in re.findall(r"static const int16_t (W\d+)\[", q16):
        assert f"#pragma DATA_ALIGN({k}, 2)" in q16 and f'#pragma DATA_SECTION({k}, "annmpc_weights")' in q16
    dense = (d / "annmpc_dense.h").read_text()
    assert "#pragma MUST_ITERATE(2, 1024, 2)\n#endif\n    for (i = 0u; i < n; i++)" in dense   # no statement between
    assert "__dmac(wp[i], xp[i], acc_hi, acc_lo, 0);" in dense
    for rows in re.findall(r"static const \w+ W\d+\[\d+\]\[(\d+)\]", q16 + (d / "annmpc_ann_f32.c").read_text()):
        assert int(rows) % 2 == 0                                                       # padded to even


def test_ti_branch_tanh_clamps_with_fsat_and_survives_nan(ti_build):
    """The float table tanh clamps with __fsat (MAXF32 + MINF32, what the cost model charges) on
    the C28x; with the FPU's NaN-as-infinity compares (the shim) a NaN position lands on the table's
    end of its sign, never outside the table, and the step still returns a vector index."""
    d, model, _opts, built = ti_build
    f32 = (d / "annmpc_ann_f32.c").read_text()
    tanh = f32[f32.index("static float table_tanh"):]
    tanh = tanh[:tanh.index("\n}\n")]
    assert "#if defined(__TMS320C28XX__)\n" in tanh and "u = __fsat(u, (float)TANH_SEGMENTS, -(float)TANH_SEGMENTS);" in tanh
    assert "f32_minmax*2" in tanh
    cc = CController(built, "annmpc_ann_f32")
    for x in (np.full(8, np.nan), np.array([np.nan, -np.nan] * 4), np.full(8, 1e30), np.full(8, -1e30)):
        cc.reset()
        assert 0 <= cc.step(x) < 7
        assert np.all(np.isfinite(cc.debug())), x          # every tanh landed on a table row


def test_q32_layer_routines_execute_what_the_budget_charges(ti_build):
    """The instructions of each generated q32 layer routine, counted as cost-model operations, are the
    generator's charge for it (the budget's q32 layer figures rest on this count), and no XARn is used
    as an address within three instructions of its load (no pipeline-protection stall)."""
    from annmpc.codegen import ann_gen
    d, model, opts, _built = ti_build
    ctx = {c["prefix"]: c for c in contexts(model, SystemParams(), opts)}["annmpc_ann_q32"]
    asm = (d / "annmpc_ann_q32_layers.asm").read_text()
    counted = c28x_asm.count_ops(asm)
    assert sorted(counted) == sorted(L["asm"] for L in ctx["layers"])
    for L in ctx["layers"]:
        assert counted[L["asm"]] == Counter(ann_gen.q32_routine_ops(L)), L["asm"]
    assert c28x_asm.stall_free(asm) == []


def test_asm_translation_rejects_what_it_does_not_model(ti_build):
    d = ti_build[0]
    asm = (d / "annmpc_ann_q32_layers.asm").read_text()
    c = (d / "annmpc_ann_q32.c").read_text()
    rpt = re.search(r"^        RPT     #\d+", asm, re.M).group(0)
    for old, new in (("        ADDL    ACC, P", "        SUBL    ACC, P"), (rpt, "        RPT     AR0"),
                     ("QMACL   P, *XAR6++, *XAR7++", "QMACL   P, *XAR6++, *XAR5++"),
                     ("        LRETR", "        LRETR\n        ZAPA")):
        assert old in asm
        with pytest.raises(ValueError):
            c28x_asm.translate(asm.replace(old, new, 1), c)
    moved = asm.replace("        MOVL    XAR7, XAR5              ; x\n        ZAPA", "        ZAPA\n        MOVL    XAR7, XAR5", 1)
    assert moved != asm and c28x_asm.stall_free(moved)
