"""The porting kit: golden vectors (from the Python references), the generated self-test on the
host and on the emulated Cortex-M4F, the M4 lockstep SIL, the F28335 example under a shim."""
import hashlib
import json
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from annmpc.codegen.firmware import FirmwareOptions  # noqa: E402
from annmpc.control.mpc import MPCOptions  # noqa: E402
from annmpc.verify import cases, cortex_m4, firmware, golden, lockstep, selftest  # noqa: E402
from annmpc.verify.cbuild import read_manifest  # noqa: E402
from annmpc.verify.targets import M4Backend  # noqa: E402
from conftest import ROOT, run_cli  # noqa: E402
from gen_probe import porting_firmware, random_model  # noqa: E402

needs_clang = pytest.mark.skipif(shutil.which("clang") is None or not cortex_m4.unicorn_available(),
                                 reason="clang and unicorn are needed for the Cortex-M4F target")
OPTIONS = FirmwareOptions(mpc=MPCOptions(delay_comp=True, horizon=2))      # 49 costs: hash / sum checks


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    return porting_firmware(tmp_path_factory.mktemp("kit") / "gen")


@pytest.fixture(scope="module")
def kit_options(tmp_path_factory):
    return porting_firmware(tmp_path_factory.mktemp("kit_opts") / "gen", random_model(inputs=16, seed=2), OPTIONS)


def _retamper(d: Path, name: str, old: str, new: str) -> None:
    """Change a controller source and its hash in manifest.json (as if it had been miscompiled)."""
    f = d / name
    text = f.read_text()
    assert old in text
    f.write_text(text.replace(old, new, 1))
    m = json.loads((d / "manifest.json").read_text())
    m["files"][name] = hashlib.sha256(f.read_bytes()).hexdigest()
    (d / "manifest.json").write_text(json.dumps(m))


# ------------------------------------------------------------------ golden vectors
def test_golden_vectors_cover_the_cases(kit):
    m = read_manifest(kit)
    st = m["porting_kit"]["selftest"]["controllers"]
    for e in m["controllers"]:
        g = st[e["name"]]
        assert g["steps"] == golden.STEPS
        assert [s["label"] for s in g["segments"]][:len(golden.LABELS)] == list(golden.LABELS) or g["ties_left_out"]
        assert g["mode"] == "full"
    # the limit segments reach the declared ranges (inside) and go beyond them (the clamps)
    fw = firmware.Firmware(kit)
    bundle_ctx = fw.context("annmpc_mpc_q32")
    e = fw.entry("annmpc_mpc_q32")
    rec = golden.recordings(fw.params, fw.model, fw.mpc_options, ["fsmpc"])["fsmpc"]
    segs = dict(golden.segments_for(rec, fw.params, e["input_range"]))
    r = np.asarray(e["input_range"])
    assert np.all(np.abs(segs["limits_inside"]).max(axis=0)[[0, 2, 6]] <= r[[0, 2, 6]])
    assert np.all(np.abs(segs["limits_beyond"]).max(axis=0)[[0, 2, 6]] > r[[0, 2, 6]])
    assert np.all(segs["startup"][0, :6] == 0)                      # the plant at rest
    gs = golden.golden_for(bundle_ctx, e, list(segs.items()), fw.model, fw.params, fw.mpc_options)
    assert gs.inputs.dtype == np.int64 and gs.debug.shape == (golden.STEPS, 7)


def test_golden_generation_is_deterministic(kit, tmp_path):
    again = porting_firmware(tmp_path / "gen")
    for f in ("annmpc_golden.h", "annmpc_selftest.c", "annmpc_pil_target.c", "annmpc_board.h"):
        assert (again / f).read_bytes() == (kit / f).read_bytes(), f


def test_long_debug_arrays_use_hash_and_sum(kit_options):
    st = read_manifest(kit_options)["porting_kit"]["selftest"]["controllers"]
    assert st["annmpc_mpc_q32"]["mode"] == "hash" and st["annmpc_mpc_f32"]["mode"] == "sum"
    assert st["annmpc_ann_q16"]["mode"] == "full"
    text = (kit_options / "annmpc_golden.h").read_text()
    assert "ANNMPC_MPC_Q32_HASH[" in text and "ANNMPC_MPC_F32_SUM_BOUND[" in text


def test_fnv1a_matches_the_reference_values():
    assert golden.fnv1a([]) == 0x811C9DC5
    # FNV-1a of the bytes 00 00 00 00, 01 00 00 00, computed by hand from the definition
    h = 0x811C9DC5
    for b in (0, 0, 0, 0, 1, 0, 0, 0):
        h = ((h ^ b) * 0x01000193) % 2**32
    assert golden.fnv1a([0, 1]) == h


def test_float32_near_ties_are_left_out():
    """A step whose best candidate has a rival within the float32 bounds is a tie."""
    dbg = np.array([[1.0, 1.0 + 1e-7, 5, 5, 5, 5, 5], [1.0, 2.0, 5, 5, 5, 5, 5]])
    bound = np.full_like(dbg, 1e-6)
    assert golden._ties("fsmpc", dbg, bound, np.array([0, 0])).tolist() == [True, False]


# ------------------------------------------------------------------ the self-test
@needs_clang
@pytest.mark.parametrize("which", ["default", "options"])
def test_selftest_zero_mismatches_on_host_and_cortex_m4(which, kit, kit_options):
    d = kit if which == "default" else kit_options
    rep = selftest.run_selftest(d, ("host", "cortex-m4"))
    assert rep["mismatches"] == 0 and rep["all_ran"]
    m = read_manifest(d)
    assert len(rep["results"]) == 2 * len(m["controllers"])
    for r in rep["results"]:
        assert r["steps"] == golden.STEPS and r["first_mismatch"] is None
        assert r["unit"] == ("ns" if r["target"] == "host" else "instructions")
        if r["target"] == "host":
            # a wall clock quantised to ~10 ns after subtracting the hook's own overhead: the
            # quickest MPC step (10-20 ns here) can read 0, so only the mean and max are > 0
            ps = r["per_step"]
            assert ps["min"] <= ps["mean"] <= ps["max"] and ps["mean"] > 0 and ps["max"] > 0
        else:
            assert r["per_step"]["min"] > 0             # instructions executed: exact, never 0
    assert rep["targets"]["cortex-m4"]["fused_multiply_adds"] in (0, None)


@needs_clang
def test_dwt_counter_counts_the_step_instructions(kit, tmp_path):
    """The emulator's DWT_CYCCNT gives, per step, the instructions the budget's per-call counter
    sees for PREFIX_step plus a constant call overhead."""
    m, d = selftest.kit(kit)
    mach = cortex_m4.M4Machine(cortex_m4.link_arm(selftest.m4_objects(m, d, tmp_path)), counting=True)
    i = [e["name"] for e in m["controllers"]].index("annmpc_mpc_f32")
    mach.call("annmpc_selftest_controller", i, selftest.WORK_ADDR, selftest.RESULT_ADDR)
    dwt = dict(zip(selftest.RESULT_FIELDS, struct.unpack("<7I", mach.read(selftest.RESULT_ADDR, 28))))
    e = m["controllers"][i]
    X = np.array([[0.0] * 7 + [200.0]] * 8)
    X[1:] = np.random.default_rng(0).uniform(-100, 100, (7, 8))
    per_call = cortex_m4.measure_m4(d, e, X, tmp_path)
    over = dwt["cycles_min"] - min(per_call.instructions)
    assert 0 <= over <= 12, (dwt, per_call.instructions)
    assert dwt["cycles_max"] - dwt["cycles_min"] <= max(per_call.instructions) - min(per_call.instructions) + 4


def test_selftest_detects_a_wrong_fixed_point_constant(kit, tmp_path):
    d = tmp_path / "bad"
    shutil.copytree(kit, d)
    src = (d / "annmpc_mpc_q32.c").read_text()
    lit = re.search(r"#define (\w+) (-?\d+)L", src)           # a coefficient of the prediction
    _retamper(d, "annmpc_mpc_q32.c", lit.group(0), f"#define {lit.group(1)} {int(lit.group(2)) + 1}L")
    rep = selftest.run_selftest(d, ("host",))
    bad = {r["controller"]: r["mismatches"] for r in rep["results"]}
    assert bad.pop("annmpc_mpc_q32") > 0
    assert set(bad.values()) == {0}


def test_selftest_detects_a_float_weight_out_of_bound(kit, tmp_path):
    d = tmp_path / "bad"
    shutil.copytree(kit, d)
    src = (d / "annmpc_ann_f32.c").read_text()
    w = re.search(r"static const float B2\[[^\]]*\] = \{ (-?[\d.e+-]+)f", src)
    old = w.group(0)
    # +1e-3 on a bias: beyond the logits' float32 rounding bounds (~1e-4 with inputs of 100s of V)
    _retamper(d, "annmpc_ann_f32.c", old, old.replace(w.group(1) + "f", f"{float(w.group(1)) + 1e-3!r}f"))
    rep = selftest.run_selftest(d, ("host",))
    r = next(r for r in rep["results"] if r["controller"] == "annmpc_ann_f32")
    assert r["mismatches"] > 0


def test_cli_selftest_json_and_errors(kit, tmp_path):
    out = tmp_path / "st.json"
    r = run_cli("selftest", "--firmware", kit, "--targets", "host", "--json", "--out", out)
    rep = json.loads(r.stdout)
    assert rep["schema"] == "annmpc.selftest/1" and rep["mismatches"] == 0
    assert json.loads(out.read_text())["results"] == rep["results"]
    for args, msg in ((["--targets", "vax"], "unknown target"), (["--targets", "pil"], "needs --port"),
                      (["--firmware", tmp_path], "no manifest.json")):
        r = run_cli("selftest", "--firmware", kit, *args, check=False)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# ------------------------------------------------------------------ the SIL on the emulated core
@needs_clang
def test_lockstep_on_the_emulated_cortex_m4(kit):
    fw = firmware.Firmware(kit)
    backend = M4Backend()
    c = cases.get_case("RL")
    for name, t_end in (("annmpc_mpc_q32", 0.03), ("annmpc_ann_q16", 0.03), ("annmpc_mpc_f32", 0.03)):
        kind = fw.entry(name)["kind"]
        params = firmware.case_params(fw, c, kind)
        pair = firmware.make_pair(fw, name, params, backend=backend)
        assert type(pair.c).__name__ == "M4Controller"
        lr = lockstep.lockstep(params, c.load, pair.reference, pair.c, t_end,
                               float_reference=pair.float_reference, exact_reference=pair.exact_reference)
        assert lr.stats["unexplained"] == 0 and lr.stats["steps"] == 1001
        if pair.arithmetic == "fixed":
            assert lr.stats["bit_exact"], lr.disagreements[:2]


@needs_clang
def test_cli_sil_target_cortex_m4(kit):
    r = run_cli("sil", "--firmware", kit, "--target", "cortex-m4", "--cases", "RL", "--controllers",
                "mpc_q32,ann_f32", "--t-end", "0.11", "--json", "--no-progress")
    rep = json.loads(r.stdout)
    assert rep["target"] == "cortex-m4" and {row["target"] for row in rep["rows"]} == {"cortex-m4"}
    assert not rep["acceptance"]["hard_failure"] and rep["acceptance"]["fixed_bit_exact"]
    for key in ("agree_ref", "arithmetic", "unexplained"):
        assert all(key in row for row in rep["rows"])


# ------------------------------------------------------------------ the F28335 example
SHIM = ROOT / "tests" / "f28335_shim"
F28335_FLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-DANNMPC_F28335_SHIM", "-DANNMPC_PIL_F28335_SCIA",
                "-DANNMPC_CYCLES_F28335", f"-I{SHIM}"]


def test_f28335_example_compiles_under_the_shim(kit, tmp_path):
    """The CCS project's C (main, ISR, PIL over SCI-A, cycle hook on CPU timer 1) compiles with
    gcc against a shim of TI's F2833x headers (register names as in C2000Ware's DSP2833x_*.h):
    what only cl2000 and a board can check is listed in firmware_c/f28335_example/README.md."""
    ex = ROOT / "firmware_c" / "f28335_example"
    srcs = [ex / "main.c", ex / "annmpc_isr.c", kit / "annmpc_pil_target.c", kit / "annmpc_selftest.c"]
    srcs += [kit / s for e in read_manifest(kit)["controllers"] for s in e["sources"]]
    flags = F28335_FLAGS + ["-DANNMPC_BOARD_ACCEPT_DELAY", f"-I{kit}", f"-I{ex}", "-c"]     # its paper network
    for s in srcs:
        p = subprocess.run(["gcc", *flags, str(s), "-o", str(tmp_path / (s.stem + ".o"))], capture_output=True,
                           text=True)
        assert p.returncode == 0, (s.name, p.stderr[-2000:])
    assert (ex / "F28335_annmpc.cmd").is_file() and "ramfuncs" in (ex / "F28335_annmpc.cmd").read_text()


def test_f28335_example_opens_sci_a_at_the_hosts_default_baud():
    """`annmpc sil --pil PORT` and `selftest --port PORT` without --baud talk at the rate the
    example's main.c opens SCI-A at (one constant on the host, codegen.pil_protocol.PIL_BAUD)."""
    from annmpc.codegen import pil_protocol
    from annmpc.verify.pil import PILLink
    import inspect
    main = (ROOT / "firmware_c" / "f28335_example" / "main.c").read_text()
    rates = re.findall(r"annmpc_pil_scia_init\(\s*\w+\s*,\s*(\d+)UL\s*\)", main)
    assert rates == [str(pil_protocol.PIL_BAUD)], rates
    assert inspect.signature(PILLink.open).parameters["baud"].default == pil_protocol.PIL_BAUD


def test_f28335_isr_warns_when_its_controller_is_not_built_for_the_one_period_delay(kit, kit_options, tmp_path):
    """The example ISR applies each decision at the start of the next period: annmpc_board.h says
    which controllers are built for that (the FS-MPC with --delay-comp, a network trained with the
    delay), and the ISR warns at compile time about one that is not."""
    import re
    isr = ROOT / "firmware_c" / "f28335_example" / "annmpc_isr.c"

    def compile_isr(d, *defines):
        return subprocess.run(["gcc", *F28335_FLAGS, *defines, f"-I{d}", f"-I{isr.parent}", "-c", str(isr), "-o",
                               str(tmp_path / "isr.o")], capture_output=True, text=True)

    def delay_flags(d):
        return dict(re.findall(r"#define (ANNMPC_\w+)_DELAY_COMPENSATED (\d)", (d / "annmpc_board.h").read_text()))

    assert delay_flags(kit) == {"ANNMPC_ANN_F32": "0", "ANNMPC_ANN_Q32": "0", "ANNMPC_ANN_Q16": "0",
                                "ANNMPC_MPC_F32": "0", "ANNMPC_MPC_Q32": "0"}
    assert delay_flags(kit_options)["ANNMPC_MPC_Q32"] == "1" and delay_flags(kit_options)["ANNMPC_ANN_Q32"] == "0"
    from annmpc.codegen import porting
    m = read_manifest(kit)
    m["model"]["computation_delay"] = True              # a network trained with the delay (hardware profile)
    assert {r["name"]: r["delay_comp"] for r in porting.board_context(m)["controllers"]} == {
        "annmpc_ann_f32": 1, "annmpc_ann_q32": 1, "annmpc_ann_q16": 1, "annmpc_mpc_f32": 0, "annmpc_mpc_q32": 0}
    p = compile_isr(kit)                                # the default: the paper network, no delay compensation
    assert p.returncode != 0 and "not built for a decision applied one period late" in p.stderr, p.stderr[-2000:]
    assert compile_isr(kit, "-DANNMPC_BOARD_ACCEPT_DELAY").returncode == 0
    mpc = [f"-DANNMPC_BOARD_CONTROLLER_{k}={v}" for k, v in (
        ("HEADER", "ANNMPC_MPC_Q32_HEADER"), ("STATE", "annmpc_mpc_q32_state"), ("INIT", "annmpc_mpc_q32_init"),
        ("STEP", "annmpc_mpc_q32_step"), ("FIXED", "1"), ("INPUT_SCALE", "ANNMPC_MPC_Q32_INPUT_SCALE"),
        ("ROTATION_PAPER", "ANNMPC_MPC_Q32_ROTATION_PAPER"))]
    p = compile_isr(kit_options, *mpc, "-DANNMPC_BOARD_CONTROLLER_DELAY_COMPENSATED=ANNMPC_MPC_Q32_DELAY_COMPENSATED")
    assert p.returncode == 0, p.stderr[-2000:]          # the delay-compensated FS-MPC: no warning
    p = compile_isr(kit_options, *mpc)                  # overridden without saying: warned
    assert p.returncode != 0 and "not built for a decision applied one period late" in p.stderr


def test_golden_tables_size_is_what_a_compiler_allocates_and_fits_the_example_flash_range(kit, tmp_path):
    """The manifest's C28x size of each controller's golden tables (16-bit words) equals the
    arrays a compiler allocates for annmpc_golden.h (host bytes / 2: uint16 is one word, int32
    and float two), and the default 256 steps fit the F28335 example's largest const range, the
    figure `annmpc firmware` checks against."""
    import re
    from annmpc.codegen import porting
    obj = tmp_path / "st.o"
    subprocess.run(["gcc", "-std=c99", "-O0", "-c", f"-I{kit}", str(kit / "annmpc_selftest.c"), "-o", str(obj)],
                   check=True)
    syms = subprocess.run(["nm", "-S", str(obj)], capture_output=True, text=True, check=True).stdout.split()
    st = read_manifest(kit)["porting_kit"]["selftest"]
    total = 0
    for name, g in st["controllers"].items():
        size = sum(int(syms[i + 1], 16) for i in range(len(syms) - 3)
                   if syms[i + 2] in "rR" and syms[i + 3].startswith(name.upper() + "_"))
        assert size > 0 and size == 2 * g["c28x_words"], (name, size, g["c28x_words"])
        total += g["c28x_words"]
    assert st["c28x_words"] == total
    cmd = re.sub(r"/\*.*?\*/", "", (ROOT / "firmware_c" / "f28335_example" / "F28335_annmpc.cmd").read_text(), flags=re.S)
    lengths = {m[0]: int(m[1], 16) for m in re.findall(r"(\w+)\s*:\s*origin\s*=\s*0x\w+,\s*length\s*=\s*(0x\w+)", cmd)}
    ranges = re.search(r"\.econst\s*:\s*>>?\s*([\w\s|]+),\s*PAGE", cmd).group(1).split("|")
    assert max(lengths[r.strip()] for r in ranges) == porting.F28335_EXAMPLE_CONST_WORDS
    assert total <= porting.F28335_EXAMPLE_CONST_WORDS


def test_f28335_linker_file_puts_the_isr_controller_and_initflash_in_ram(kit):
    """The linker command file copies to RAM the code and const tables of the controller
    annmpc_board.h makes the ISR's default, and C2000Ware's .TI.ramfunc functions (InitFlash must
    not run from the flash it reconfigures; TI's sources use that section from compiler 15.9 on)."""
    import re
    board = (kit / "annmpc_board.h").read_text()
    name = re.search(r"#define ANNMPC_BOARD_CONTROLLER_STEP (\w+)_step", board).group(1)
    assert name in {e["name"] for e in read_manifest(kit)["controllers"]}
    cmd = (ROOT / "firmware_c" / "f28335_example" / "F28335_annmpc.cmd").read_text()
    ram = re.search(r"ramfuncs\s*:\s*\{(.*?)\}", re.sub(r"/\*.*?\*/", "", cmd, flags=re.S), re.S).group(1).split()
    assert {"*(ramfuncs)", "*(.TI.ramfunc)", "*(annmpc_weights)"} <= set(ram), ram
    objs = [(ram[i], ram[i + 1]) for i in range(len(ram) - 1) if ram[i].endswith("obj")]
    assert objs == [(f"*{name}.*obj", "(.text)"), (f"*{name}.*obj", "(.econst)")], objs


# The F28335's single-access RAM blocks (SPRS439, memory map): M0, M1 of 1K words, L0-L7 of 4K.
F28335_RAM_BLOCKS = [("M0", 0x0000, 0x0400), ("M1", 0x0400, 0x0400)] + \
    [(f"L{k}", 0x8000 + 0x1000 * k, 0x1000) for k in range(8)]


def test_f28335_linker_file_keeps_weights_and_activations_in_different_ram_blocks():
    """The budget charges every repeated MAC at one cycle because its two operands lie in different
    RAM blocks (report.budget.GENERATED_PLACEMENT): the weights run from ramfuncs' RUN range, the
    activations are on the stack or in the state (.ebss). No RAM block may hold both."""
    import re

    from annmpc.report import budget
    assert budget.GENERATED_PLACEMENT == "split"
    cmd = re.sub(r"/\*.*?\*/", "", (ROOT / "firmware_c" / "f28335_example" / "F28335_annmpc.cmd").read_text(), flags=re.S)
    ranges = {m[0]: (int(m[1], 16), int(m[2], 16))
              for m in re.findall(r"(\w+)\s*:\s*origin\s*=\s*(0x\w+),\s*length\s*=\s*(0x\w+)", cmd)}

    def blocks(name):
        o, n = ranges[name]
        return {b for b, bo, bn in F28335_RAM_BLOCKS if o < bo + bn and bo < o + n}

    assert "*(annmpc_weights)" in re.search(r"ramfuncs\s*:\s*\{(.*?)\}", cmd, re.S).group(1)
    weights = blocks(re.search(r"RUN\s*=\s*(\w+)", cmd).group(1))
    activations = set().union(*(blocks(re.search(rf"{re.escape(sec)}\s*:\s*>\s*(\w+)", cmd).group(1))
                                for sec in (".stack", ".ebss")))
    assert weights and activations and not weights & activations, (weights, activations)


def _reply_frames(out: bytes) -> list:
    """(SEQ, TYPE) of each frame in a PIL target's output, every frame checked to parse: start
    byte, length, CRC."""
    from annmpc.codegen import porting as P
    frames = []
    while out:
        assert out[0] == P.PIL_SOF
        ln = struct.unpack_from("<H", out, 1)[0]
        assert struct.unpack_from("<H", out, 5 + ln)[0] == P.crc16(out[1:5 + ln])
        frames.append((out[3], out[4]))
        out = out[7 + ln:]
    return frames


# ------------------------------------------------------------------ sanitizers
def test_selftest_and_pil_target_under_sanitizers(kit_options, tmp_path):
    """ASan + UBSan: the self-test passes, and the PIL target's parser survives random bytes mixed
    with valid frames (every reply a well-formed frame)."""
    from test_sanitizers import SAN_FLAGS, _compiler, _env

    from annmpc.codegen import pil_protocol as P
    from annmpc.verify import pil
    cc = _compiler(tmp_path)
    if cc is None:
        pytest.skip("no C compiler with working AddressSanitizer + UBSan")
    m = read_manifest(kit_options)
    ctl = [str(kit_options / s) for e in m["controllers"] for s in e["sources"]]
    host = ["-DANNMPC_CYCLES_HOST", "-D_POSIX_C_SOURCE=199309L", f"-I{kit_options}"]
    st = tmp_path / "st"
    subprocess.run([cc, *SAN_FLAGS, *host, "-DANNMPC_SELFTEST_MAIN", str(kit_options / "annmpc_selftest.c"), *ctl,
                    "-o", str(st), "-lm"], check=True, capture_output=True, timeout=300)
    r = subprocess.run([str(st)], capture_output=True, text=True, timeout=300, env=_env())
    assert r.returncode == 0 and "runtime error" not in r.stderr, r.stderr[-2000:]
    assert all(json.loads(line)["mismatches"] == 0 for line in r.stdout.splitlines())
    tgt = tmp_path / "pil"
    subprocess.run([cc, *SAN_FLAGS, *host, "-DANNMPC_PIL_HOST", str(kit_options / "annmpc_pil_target.c"),
                    str(kit_options / "annmpc_selftest.c"), *ctl, "-o", str(tgt), "-lm"], check=True,
                   capture_output=True, timeout=300)
    rng = np.random.default_rng(3)
    ins = struct.pack("<8i", *rng.integers(-2**31, 2**31, 8))
    valid = [pil.frame(1, P.PIL_HELLO), pil.frame(2, P.PIL_RESET, bytes([4])), pil.frame(3, P.PIL_STEP, bytes([4]) + ins),
             pil.frame(4, P.PIL_STEP, bytes([9]) + ins), pil.frame(5, P.PIL_STEP, bytes([0]) + ins[:7])]
    stream = b"".join(rng.bytes(int(rng.integers(0, 200))) + bytes([P.PIL_SOF]) + rng.bytes(int(rng.integers(0, 60)))
                      + valid[k % len(valid)] for k in range(300))
    r = subprocess.run([str(tgt)], input=stream, capture_output=True, timeout=300, env=_env())
    assert r.returncode == 0 and b"runtime error" not in r.stderr, r.stderr[-2000:]
    assert len(_reply_frames(r.stdout)) >= 300


LINE_ERROR_HARNESS = r"""
#include <stdio.h>
#include "annmpc_pil_target.h"
/* A UART stand-in: stdin holds hex bytes, and 'E' where the receiver saw a line error
 * (framing / overrun / break), which the SCI-A hook reports as ANNMPC_PIL_LINE_ERROR. */
int16_t annmpc_pil_getc(void)
{
    char tok[8];
    unsigned v;
    if (scanf("%7s", tok) != 1) {
        return ANNMPC_PIL_EOF;
    }
    if (tok[0] == 'E') {
        return ANNMPC_PIL_LINE_ERROR;
    }
    if (sscanf(tok, "%x", &v) != 1) {
        return ANNMPC_PIL_EOF;
    }
    return (int16_t)(v & 0xFFu);
}
void annmpc_pil_putc(uint16_t byte) { (void)putchar((int)(byte & 0xFFu)); }
void annmpc_pil_flush(void) { (void)fflush(stdout); }
static annmpc_pil_target target;
int main(void)
{
    annmpc_pil_target_init(&target);
    annmpc_pil_target_serve(&target);
    annmpc_pil_flush();
    return 0;
}
"""


def _line_error_target(kit, tmp_path):
    """The PIL target built with LINE_ERROR_HARNESS as its byte I/O (strict gcc)."""
    m = read_manifest(kit)
    harness = tmp_path / "harness.c"
    harness.write_text(LINE_ERROR_HARNESS)
    exe = tmp_path / "pil_custom"
    srcs = [str(harness), str(kit / "annmpc_pil_target.c"), str(kit / "annmpc_selftest.c")]
    srcs += [str(kit / s) for e in m["controllers"] for s in e["sources"]]
    subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{kit}", *srcs, "-o", str(exe), "-lm"],
                   check=True, capture_output=True, timeout=300)
    return exe


def toks(b: bytes) -> list:
    """Bytes as LINE_ERROR_HARNESS reads them (hex tokens)."""
    return [f"{x:02x}" for x in b]


def test_pil_target_drops_a_frame_with_a_line_error_and_serves_the_next(kit, tmp_path):
    """A receive error (the SCI-A hook returns ANNMPC_PIL_LINE_ERROR after resetting the SCI)
    drops the frame in progress; the target then serves the next frame, so the link stays up
    (the host reports no reply for the lost one). Before, any negative byte ended serve() and the
    board's link was dead until a reset."""
    from annmpc.codegen import pil_protocol as P
    from annmpc.verify import pil
    exe = _line_error_target(kit, tmp_path)
    ins = struct.pack("<8i", *range(8))

    hello1, hello2, hello4 = (toks(pil.frame(s, P.PIL_HELLO)) for s in (1, 2, 4))
    step3 = toks(pil.frame(3, P.PIL_STEP, bytes([0]) + ins))
    stream = (["E"] + hello1[:3] + ["E"] + hello1[3:] + hello2 + step3[:12] + ["E"] + step3[12:] + ["E"]
              + hello4)
    r = subprocess.run([str(exe)], input=" ".join(stream).encode(), capture_output=True, timeout=60)
    assert r.returncode == 0, r.stderr
    seqs = _reply_frames(r.stdout)
    # the interrupted frames' remainders are searched for a start byte and yield at most NAKs;
    # both complete HELLOs are answered
    hello_replies = [s for s, t in seqs if t == P.PIL_HELLO | 0x80]
    assert hello_replies == [2, 4], seqs


def test_pil_target_naks_an_over_long_frame_and_stops_at_end_of_input_mid_frame(kit, tmp_path):
    """A header announcing more payload than any request has (PIL_MAX_IN) is NAKed "bad length"
    at once (its bytes are then searched for a start byte, as after any bad frame); the next frame
    is served; input that ends inside a frame ends serve() without a reply and without reading
    past it (the process exits 0)."""
    from annmpc.codegen import pil_protocol as P
    from annmpc.verify import pil
    exe = _line_error_target(kit, tmp_path)
    n = P.PIL_MAX_IN + 1
    too_long = [P.PIL_SOF, n & 0xFF, n >> 8, 5, P.PIL_STEP]
    hello6 = pil.frame(6, P.PIL_HELLO)
    step7 = pil.frame(7, P.PIL_STEP, bytes([0]) + bytes(32))
    for cut in (3, 20):                          # ends in the header, or in the payload
        stream = toks(bytes(too_long)) + toks(hello6) + toks(step7[:cut])
        r = subprocess.run([str(exe)], input=" ".join(stream).encode(), capture_output=True, timeout=60)
        assert r.returncode == 0, r.stderr
        frames = _reply_frames(r.stdout)
        assert frames == [(5, P.PIL_NAK), (6, P.PIL_HELLO | P.PIL_REPLY)], frames
        nak = r.stdout[:8]
        assert P.PIL_NAK_CODES[nak[5]] == "bad length"
