"""ASan + UBSan run of every generated controller on random and extreme inputs (NaN, +-Inf,
+-1e30, zeros, int32 limits, arbitrary bit patterns, random mixes, in sequences so that the
controllers' state sees them too): every result must be a vector index 0..6, with no sanitizer
report. GCC's -fsanitize=undefined leaves out float-cast-overflow and float-divide-by-zero, so
they are asked for explicitly (a float -> int conversion of NaN/Inf/huge values is UB)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jinja2
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from annmpc.codegen.firmware import FirmwareOptions, generate  # noqa: E402
from annmpc.control.mpc import MPCOptions  # noqa: E402
from annmpc.physics.params import SystemParams  # noqa: E402
from annmpc.verify.cbuild import read_manifest  # noqa: E402
from gen_probe import EXPERT_13, random_model  # noqa: E402

HERE = Path(__file__).parent
SAN_FLAGS = ["-fsanitize=address,undefined,float-cast-overflow,float-divide-by-zero",
             "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-g", "-O1", "-std=c99"]
VARIANTS = {
    "default": (dict(), FirmwareOptions()),
    # the hardware inputs: previous samples in the state, the applied vector's bias rows (B1[s->applied])
    "hw13_dc": (dict(seed=9, features=EXPERT_13, hidden=6), FirmwareOptions(mpc=MPCOptions(delay_comp=True))),
    "delay16_libm_dc_h2": (dict(inputs=16, seed=3), FirmwareOptions(tanh="libm", mpc=MPCOptions(delay_comp=True, horizon=2))),
    "measured_io_dc": (dict(seed=5, hidden=4), FirmwareOptions(mpc=MPCOptions(delay_comp=True, measured_io=True),
                                                                fixed_tanh="interp")),    # q16 interp too
    "h3_dc_lambda": (dict(seed=7), FirmwareOptions(mpc=MPCOptions(horizon=3, delay_comp=True, lambda_u=25.0),
                                                  controllers=("annmpc_mpc_f32", "annmpc_mpc_q32"))),
    "h3_lambda_io": (dict(seed=8), FirmwareOptions(mpc=MPCOptions(horizon=3, lambda_u=1e6, measured_io=True),
                                                  controllers=("annmpc_mpc_f32", "annmpc_mpc_q32"))),
}


def _compiler(tmp: Path):
    """The first of gcc, clang that builds and runs a sanitized program, or None."""
    src = tmp / "probe.c"
    src.write_text("#include <math.h>\nint main(void){volatile float f = 1.5f; return (int)f - 1;}\n")
    for cc in ("gcc", "clang"):
        exe = shutil.which(cc)
        if not exe:
            continue
        out = tmp / f"probe_{cc}"
        try:
            subprocess.run([exe, *SAN_FLAGS, str(src), "-o", str(out), "-lm"], check=True, capture_output=True,
                           timeout=60)
            subprocess.run([str(out)], check=True, capture_output=True, timeout=60, env=_env())
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError):
            continue
        return exe
    return None


def _env():
    env = dict(os.environ)
    # LeakSanitizer needs ptrace, unavailable in some containers; nothing here allocates anyway.
    env["ASAN_OPTIONS"] = "detect_leaks=0:abort_on_error=0:halt_on_error=1"
    env["UBSAN_OPTIONS"] = "print_stacktrace=1:halt_on_error=1"
    return env


@pytest.fixture(scope="module")
def cc(tmp_path_factory):
    exe = _compiler(tmp_path_factory.mktemp("cc"))
    if exe is None:
        pytest.skip("no C compiler with working AddressSanitizer + UBSan (gcc or clang)")
    return exe


def render_harness(manifest: dict) -> str:
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(HERE)), undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    ctls = [{"name": c["name"], "header": c["header"], "state_type": c["state_type"], "init": c["init"],
             "step": c["step"], "input_type": c["input_type"], "float": c["input_type"] == "float"}
            for c in manifest["controllers"]]
    return env.get_template("sanitize_harness.c.j2").render(controllers=ctls)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_controllers_under_sanitizers(variant, cc, tmp_path):
    mkw, opts = VARIANTS[variant]
    d = tmp_path / "gen"
    generate(random_model(**mkw), SystemParams(), d, opts)
    m = read_manifest(d)
    harness = tmp_path / "harness.c"
    harness.write_text(render_harness(m))
    sources = [str(d / s) for c in m["controllers"] for s in c["sources"]]
    exe = tmp_path / "harness"
    p = subprocess.run([cc, *SAN_FLAGS, "-I", str(d), str(harness), *sources, "-o", str(exe), "-lm"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    r = subprocess.run([str(exe), "20000"], capture_output=True, text=True, timeout=300, env=_env())
    report = r.stdout[-2000:] + r.stderr[-4000:]
    assert r.returncode == 0, report
    assert "runtime error" not in r.stderr and "Sanitizer" not in r.stderr, report
    for c in m["controllers"]:
        assert f"OK {c['name']}" in r.stdout, report
