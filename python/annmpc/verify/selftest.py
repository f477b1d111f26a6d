"""Build and run the generated self-test (annmpc_selftest.c + the controllers) on a target and
report, per controller, the mismatches against the golden vectors and the cost of a step.

Targets:

* ``host``: gcc (or ``$CC``), -O2, ``ANNMPC_SELFTEST_MAIN`` and the POSIX clock hook: the
  program prints one JSON object per controller; the unit is nanoseconds.
* ``cortex-m4``: clang ``--target=arm-none-eabi -mcpu=cortex-m4`` hard float (the flags of
  :mod:`toolchain`, with the default ``-ffp-contract`` of clang), every source compiled to an
  object, linked by the minimal loader and run in unicorn with the DWT hook; the emulator answers
  DWT_CYCCNT with the instructions executed, so the unit is instructions. The float objects are
  disassembled (llvm-objdump) to count fused multiply-adds (VFMA/VFMS/VFNMA/VFNMS): clang 14
  emits none for -mcpu=cortex-m4 (an FMA would also be covered by the bound: it removes a
  rounding).
* ``pil``: the self-test run by the PIL target over a serial link (verify.pil): whatever the
  target's hook measures (CPU cycles on the F28335). Its rows are labelled ``pil:<name>``, the
  name the target reports in its handshake (``pil:host`` for `annmpc pil-host`, ``pil:f28335``
  for the SCI-A build), as `annmpc sil --pil` labels its rows: a ``host`` row is always this
  machine's own build, so ``--targets host,pil`` against `annmpc pil-host` stays two sets.

The JSON (schema ``annmpc.selftest/1``) is also what ``annmpc budget --measured`` reads.
"""
from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
from pathlib import Path

from ..codegen.porting import CYCLE_UNITS, RESULT_FIELDS
from ..errors import ConfigError
from ..fileio import regenerate_hint
from .cbuild import read_manifest
from .toolchain import ARM_FLAGS, MeasureError, arm_objects, host_cc, run_tool, scratch_dir

SCHEMA = "annmpc.selftest/1"
TARGETS = ("host", "cortex-m4", "pil")
HOST_BASE_FLAGS = ("-std=c99", "-O2", "-DANNMPC_CYCLES_HOST", "-D_POSIX_C_SOURCE=199309L")
HOST_FLAGS = (*HOST_BASE_FLAGS, "-DANNMPC_SELFTEST_MAIN")
M4_DEFINES = ("-DANNMPC_CYCLES_DWT",)
WORK_ADDR = 0x2000_0000
RESULT_ADDR = 0x2001_0000


def kit(directory) -> tuple:
    """(manifest, directory) of a firmware folder that has the porting kit (`make firmware`)."""
    d = Path(directory)
    m = read_manifest(d)
    if "porting_kit" not in m:
        raise ConfigError(f"{d} has no self-test (generated without the porting kit): run {regenerate_hint(d)}")
    return m, d


def _sources(m: dict, d: Path) -> list:
    return [d / s for c in m["controllers"] for s in c["sources"]] + [d / "annmpc_selftest.c"]


def row(m: dict, name: str, target: str, raw: dict, unit: str) -> dict:
    """One result row from the 7 fields of annmpc_selftest_result."""
    e = next(c for c in m["controllers"] if c["name"] == name)
    n = int(raw["steps"])
    first = int(raw["first_mismatch"])
    return {"controller": name, "kind": e["kind"], "arithmetic": e["arithmetic"], "target": target,
            "steps": n, "mismatches": int(raw["mismatches"]), "first_mismatch": None if first == 0xFFFFFFFF else first,
            "unit": unit, "per_step": {"min": int(raw["cycles_min"]), "max": int(raw["cycles_max"]),
                                       "mean": int(raw["cycles_total"]) / n if n else None},
            "golden": m["porting_kit"]["selftest"]["controllers"].get(name)}


def run_host(m: dict, d: Path, work: Path, cc: str | None = None) -> tuple:
    """(rows, target info) of the self-test compiled for and run on this machine."""
    cc = cc or host_cc()
    if cc is None:
        raise MeasureError("no host C compiler (gcc, cc or clang)")
    exe = work / "selftest_host"
    run_tool([cc, *HOST_FLAGS, f"-I{d}", *_sources(m, d), "-o", exe, "-lm"])
    p = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    rows = []
    for line in p.stdout.splitlines():
        raw = json.loads(line)
        rows.append(row(m, raw["controller"], "host", raw, CYCLE_UNITS.get(int(raw["unit"]), "?")))
    if len(rows) != len(m["controllers"]):
        raise MeasureError(f"the host self-test printed {len(rows)} results for {len(m['controllers'])} "
                           f"controllers (exit {p.returncode}): {p.stderr.strip()[-200:]}")
    return rows, {"cc": Path(cc).name, "flags": list(HOST_FLAGS), "exit_status": p.returncode}


def fused_multiply_adds(objects) -> int | None:
    """VFMA/VFMS/VFNMA/VFNMS instructions in the ARM objects (None without llvm-objdump)."""
    tool = shutil.which("llvm-objdump")
    if tool is None:
        return None
    n = 0
    for o in objects:
        text = subprocess.run([tool, "-d", str(o)], capture_output=True, text=True).stdout
        n += len(re.findall(r"\bvf(?:n)?m[as]\.f32\b", text))
    return n


def m4_objects(m: dict, d: Path, work: Path) -> list:
    return arm_objects(_sources(m, d), d, work, M4_DEFINES)


def run_m4(m: dict, d: Path, work: Path) -> tuple:
    """(rows, target info) of the self-test on the emulated Cortex-M4F."""
    from .cortex_m4 import M4Machine, link_arm, require_unicorn
    require_unicorn()
    objs = m4_objects(m, d, work)
    mach = M4Machine(link_arm(objs), counting=True)
    rows = []
    for i, e in enumerate(m["controllers"]):
        mach.write(RESULT_ADDR, bytes(28))
        mach.call("annmpc_selftest_controller", i, WORK_ADDR, RESULT_ADDR)
        raw = dict(zip(RESULT_FIELDS, struct.unpack("<7I", mach.read(RESULT_ADDR, 28))))
        rows.append(row(m, e["name"], "cortex-m4", raw, "instructions"))
    return rows, {"cc": "clang", "flags": [*ARM_FLAGS, *M4_DEFINES], "fused_multiply_adds": fused_multiply_adds(objs),
                  "note": "emulated (unicorn): DWT_CYCCNT reads count instructions, not cycles"}


def run_selftest(directory, targets=("host", "cortex-m4"), *, pil=None, work=None) -> dict:
    """The report of ``annmpc selftest``; ``pil``: an open verify.pil.PILLink for target "pil"."""
    m, d = kit(directory)
    own = work is None
    work = Path(work) if work is not None else scratch_dir("annmpc-selftest-")
    rows, info = [], {}
    try:
        for t in targets:
            try:
                if t == "host":
                    r, i = run_host(m, d, work)
                elif t == "cortex-m4":
                    r, i = run_m4(m, d, work)
                elif t == "pil":
                    if pil is None:
                        raise ConfigError("target pil needs a serial port (--port)")
                    r, i = pil.selftest(m)                  # rows labelled pil:<name> (verify.pil.pil_label)
                else:
                    raise ConfigError(f"unknown target {t!r} (have: {', '.join(TARGETS)})")
            except MeasureError as e:
                raise MeasureError(f"target {t}: {e}") from None
            rows += r
            info[t] = i
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)
    return {"schema": SCHEMA, "firmware": str(d), "firmware_sha256": m["firmware_sha256"], "targets": info,
            "results": rows, "mismatches": sum(r["mismatches"] for r in rows),
            "all_ran": all(r["steps"] > 0 for r in rows)}
