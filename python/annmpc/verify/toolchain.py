"""The C toolchains the verification drives: the host compiler, clang cross builds for the
Cortex-M4F and the 16-bit-int MSP430, and the controllers' ABI encoding of input vectors.

* **Cortex-M4F.** clang ``--target=arm-none-eabi -mcpu=cortex-m4 -mfloat-abi=hard
  -mfpu=fpv4-sp-d16 -O2 -ffreestanding`` (run in unicorn by :mod:`annmpc.verify.cortex_m4`).
* **MSP430.** clang ``--target=msp430 -O2`` (a 16-bit-int data point; not a C28x).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

ARM_FLAGS = ("--target=arm-none-eabi", "-mcpu=cortex-m4", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16",
             "-O2", "-ffreestanding", "-std=c99")
MSP430_FLAGS = ("--target=msp430", "-O2", "-ffreestanding", "-std=c99")


class MeasureError(RuntimeError):
    """A build, a tool run or an object file the measurement needs failed (reported, not raised to
    the user as a traceback)."""


def host_cc() -> str | None:
    for cc in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def run_tool(cmd, **kw) -> subprocess.CompletedProcess:
    p = subprocess.run([str(c) for c in cmd], capture_output=True, **kw)
    if p.returncode != 0:
        err = p.stderr.decode(errors="replace") if isinstance(p.stderr, bytes) else p.stderr
        raise MeasureError(f"{Path(str(cmd[0])).name} failed: {err.strip().splitlines()[-1] if err.strip() else p.returncode}")
    return p


def encode_inputs(entry: dict, X: np.ndarray) -> bytes:
    """Physical inputs (steps x 8) in the controller's ABI encoding (manifest scales)."""
    X = np.asarray(X, dtype=np.float64)
    if entry["input_type"] == "float":
        return X.astype("<f4").tobytes()
    scale = np.array([i["scale"] for i in entry["inputs"]], dtype=np.float64)
    q = np.clip(np.rint(X * scale), -2**31, 2**31 - 1)
    return q.astype("<i4").tobytes()


def default_inputs(n: int = 48, seed: int = 6) -> np.ndarray:
    """Deterministic test inputs: zero first (every tanh in its interpolation range for a
    usual model), then small values, then random values over the plant's typical ranges."""
    rng = np.random.default_rng(seed)
    lim = np.array([60.0, 60.0, 350.0, 350.0, 60.0, 60.0, 250.0, 250.0])
    X = rng.uniform(-1.0, 1.0, (n, 8)) * lim
    X[0] = 0.0
    X[1:4] *= 0.01
    return X


def cross_object(fw_dir, entry: dict, work, flags) -> Path:
    if shutil.which("clang") is None:
        raise MeasureError("clang not installed")
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    tag = "arm" if "--target=arm-none-eabi" in flags else "msp430"
    obj = work / f"{entry['name']}.{tag}.o"
    run_tool(["clang", *flags, "-c", f"-I{fw_dir}", Path(fw_dir) / entry["sources"][0], "-o", obj])
    return obj


def arm_objects(sources, include_dir, work, defines=()) -> list:
    """Each source compiled by clang for the Cortex-M4F (``ARM_FLAGS``) into ``work``."""
    if shutil.which("clang") is None:
        raise MeasureError("clang not installed")
    objs = []
    for src in sources:
        o = Path(work) / (Path(src).stem + ".arm.o")
        run_tool(["clang", *ARM_FLAGS, *defines, "-c", f"-I{include_dir}", src, "-o", o])
        objs.append(o)
    return objs


def section_sizes(obj: Path) -> dict:
    """{section: bytes} of the allocated sections of an ELF object (any word size)."""
    from .elf import Elf
    elf = Elf(obj.read_bytes())
    return {s.name: s.size for s in elf.sections if s.flags & 2 and s.size}


def scratch_dir(prefix: str = "annmpc-budget-") -> Path:
    return Path(tempfile.mkdtemp(prefix=prefix))
