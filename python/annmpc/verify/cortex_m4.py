"""The Cortex-M4F in unicorn: relocatable objects placed at fixed addresses by a minimal loader
(no linker needed), functions called in the emulator (:class:`M4Machine`), which counts the
instructions executed (per step, or read through the DWT cycle counter) and the stack touched."""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .elf import Elf
from .toolchain import ARM_FLAGS, MeasureError, cross_object, encode_inputs

CODE_BASE = 0x0001_0000
RAM_BASE = 0x2000_0000
RAM_SIZE = 0x0004_0000
STATE_ADDR = RAM_BASE
IN_ADDR = RAM_BASE + 0x0000_8000
STACK_TOP = RAM_BASE + RAM_SIZE
RETURN_ADDR = 0x0000_F000                # bx lr lands here; emulation stops before executing it


def _thumb_movw_imm(hw1: int, hw2: int) -> int:
    return ((hw1 & 0xF) << 12) | (((hw1 >> 10) & 1) << 11) | (((hw2 >> 12) & 7) << 8) | (hw2 & 0xFF)


def _thumb_movw_set(hw1: int, hw2: int, imm: int) -> tuple:
    hw1 = (hw1 & ~0x040F) | ((imm >> 12) & 0xF) | (((imm >> 11) & 1) << 10)
    hw2 = (hw2 & ~0x70FF) | (((imm >> 8) & 7) << 12) | (imm & 0xFF)
    return hw1, hw2


def _thumb_branch_off(hw1: int, hw2: int) -> int:
    s = (hw1 >> 10) & 1
    i1 = 1 - (((hw2 >> 13) & 1) ^ s)
    i2 = 1 - (((hw2 >> 11) & 1) ^ s)
    off = (s << 24) | (i1 << 23) | (i2 << 22) | ((hw1 & 0x3FF) << 12) | ((hw2 & 0x7FF) << 1)
    return off - (1 << 25) if s else off


def _thumb_branch_set(hw1: int, hw2: int, off: int) -> tuple:
    if not -(1 << 24) <= off < (1 << 24):
        raise MeasureError("Thumb branch out of range")
    off &= (1 << 25) - 1
    s = (off >> 24) & 1
    i1, i2 = (off >> 23) & 1, (off >> 22) & 1
    j1, j2 = (1 - i1) ^ s, (1 - i2) ^ s
    hw1 = (hw1 & 0xF800) | (s << 10) | ((off >> 12) & 0x3FF)
    hw2 = (hw2 & 0xD000) | (j1 << 13) | (j2 << 11) | ((off >> 1) & 0x7FF)
    return hw1, hw2


@dataclass
class ArmImage:
    """A relocatable Cortex-M object placed at fixed addresses (the linker's job, done minimally)."""
    memory: bytes
    symbols: dict                       # global function/object name -> address (thumb bit clear)
    text_size: int
    rodata_size: int
    data_size: int
    undefined: list = field(default_factory=list)


def link_arm(objs) -> ArmImage:
    """Place one relocatable object, or several (their global symbols resolve each other), at
    fixed addresses: the SHF_ALLOC sections back to back from CODE_BASE, then every REL
    relocation applied (the linker's job, done minimally for the types clang emits here)."""
    paths = [objs] if isinstance(objs, (str, Path)) else list(objs)
    elfs = [Elf(Path(o).read_bytes()) for o in paths]
    syms = [e.symbols() for e in elfs]
    place, addr = {}, CODE_BASE
    loaded = [[s for s in e.sections if s.flags & 2 and s.size and not s.name.startswith(".ARM.exidx")] for e in elfs]
    for i, secs in enumerate(loaded):
        for s in secs:
            align = max(s.align, 4)
            addr = (addr + align - 1) // align * align
            place[(i, s.index)] = addr
            addr += s.size
    mem = bytearray(addr - CODE_BASE)
    for i, secs in enumerate(loaded):
        for s in secs:
            o = place[(i, s.index)] - CODE_BASE
            mem[o:o + s.size] = elfs[i].content(s)
    defined = {}                                     # global name -> (address, thumb bit)
    for i, table in enumerate(syms):
        for sy in table:
            if sy.name and (i, sy.shndx) in place and sy.info >> 4 in (1, 2):       # GLOBAL, WEAK
                if sy.name in defined and sy.info >> 4 == 1:
                    raise MeasureError(f"symbol {sy.name!r} defined twice")
                defined[sy.name] = (place[(i, sy.shndx)] + sy.value,
                                    1 if sy.is_func and sy.value & 1 == 0 else 0)
    undefined = sorted({sy.name for table in syms for sy in table
                        if sy.shndx == 0 and sy.name and sy.name not in defined})

    def resolve(i: int, si: int) -> tuple:
        """(address, thumb bit to add for a function) of symbol si of object i."""
        sy = syms[i][si]
        if sy.shndx == 0:
            if sy.name not in defined:
                raise MeasureError(f"unresolved symbol {sy.name!r} (freestanding build)")
            return defined[sy.name]
        if (i, sy.shndx) not in place:
            raise MeasureError(f"symbol {sy.name!r} in a section that is not loaded")
        return place[(i, sy.shndx)] + sy.value, 1 if sy.is_func and sy.value & 1 == 0 else 0

    for i, secs in enumerate(loaded):
        for s in secs:
            for off, typ, si in elfs[i].rels(s):
                p = place[(i, s.index)] + off
                o = p - CODE_BASE
                if typ == 0:                                             # R_ARM_NONE
                    continue
                target, thumb = resolve(i, si)
                if typ == 2:                                             # R_ARM_ABS32
                    a, = struct.unpack_from("<I", mem, o)
                    struct.pack_into("<I", mem, o, (target + a + thumb) & 0xFFFFFFFF)
                elif typ == 3:                                           # R_ARM_REL32
                    a, = struct.unpack_from("<I", mem, o)
                    struct.pack_into("<I", mem, o, (target + a - p) & 0xFFFFFFFF)
                elif typ in (47, 48):                                    # R_ARM_THM_MOVW_ABS_NC / MOVT_ABS
                    hw1, hw2 = struct.unpack_from("<HH", mem, o)
                    a = _thumb_movw_imm(hw1, hw2)
                    a = a - 0x10000 if a & 0x8000 else a
                    v = (target + a + (thumb if typ == 47 else 0)) & 0xFFFFFFFF
                    hw1, hw2 = _thumb_movw_set(hw1, hw2, v & 0xFFFF if typ == 47 else v >> 16)
                    struct.pack_into("<HH", mem, o, hw1, hw2)
                elif typ in (10, 30):                                    # R_ARM_THM_CALL / THM_JUMP24
                    hw1, hw2 = struct.unpack_from("<HH", mem, o)
                    a = _thumb_branch_off(hw1, hw2)
                    hw1, hw2 = _thumb_branch_set(hw1, hw2, target + a - p)
                    if typ == 10:
                        hw2 |= 0x1000                                    # BL (stay in Thumb state)
                    struct.pack_into("<HH", mem, o, hw1, hw2)
                else:
                    raise MeasureError(f"relocation type {typ} not supported by the minimal loader")
    names = {name: a & ~1 for name, (a, _t) in defined.items()}
    size = {k: sum(s.size for secs in loaded for s in secs if s.name.startswith(k)) for k in (".text", ".rodata", ".data")}
    size[".data"] += sum(s.size for secs in loaded for s in secs if s.name.startswith(".bss"))
    return ArmImage(bytes(mem), names, size[".text"], size[".rodata"], size[".data"], undefined)


@dataclass
class M4Run:
    instructions: list                  # per step
    decisions: list
    init_instructions: int
    stack_bytes: int
    text_bytes: int
    rodata_bytes: int

    def to_dict(self) -> dict:
        a = np.asarray(self.instructions)
        return {"steps": len(a), "instructions_min": int(a.min()), "instructions_max": int(a.max()),
                "instructions_mean": float(a.mean()), "init_instructions": self.init_instructions,
                "stack_bytes": self.stack_bytes, "text_bytes": self.text_bytes, "rodata_bytes": self.rodata_bytes}


def unicorn_available() -> bool:
    try:
        import unicorn  # noqa: F401
    except ImportError:
        return False
    return True


def require_unicorn() -> None:
    if not unicorn_available():
        raise MeasureError("the unicorn engine is not installed (pip install unicorn)")


DWT_BASE = 0xE0001000                   # DWT_CTRL, DWT_CYCCNT (+4)
SCS_BASE = 0xE000E000                   # system control space (DEMCR at +0xDFC)


class M4Machine:
    """One emulated Cortex-M4F with an image loaded. ``call(fn, *args)`` runs a function (AAPCS,
    up to 4 word arguments) and returns r0.

    ``counting=True``: a per-instruction hook counts the instructions executed (``count``; an
    IT-block instruction whose condition fails is skipped by the emulator and not counted, as in
    the budget's counts), and a read of DWT_CYCCNT (0xE0001004) returns the instructions executed
    before the reading one, so the self-test's ANNMPC_CYCLES_DWT hook measures instructions on
    the emulator. ``stack=True`` also records the lowest stack address written."""

    def __init__(self, image: ArmImage, *, counting: bool = False, stack: bool = False):
        from unicorn import UC_ARCH_ARM, UC_HOOK_CODE, UC_HOOK_MEM_WRITE, UC_MODE_MCLASS, UC_MODE_THUMB, Uc
        from unicorn import arm_const as A
        if image.undefined:
            raise MeasureError(f"needs {', '.join(image.undefined)} (not available freestanding)")
        self.A, self.image = A, image
        uc = self.uc = Uc(UC_ARCH_ARM, UC_MODE_THUMB | UC_MODE_MCLASS)
        if hasattr(A, "UC_CPU_ARM_CORTEX_M4"):
            uc.ctl_set_cpu_model(A.UC_CPU_ARM_CORTEX_M4)
        size = (len(image.memory) + 0xFFF) // 0x1000 * 0x1000
        uc.mem_map(CODE_BASE, size)
        uc.mem_write(CODE_BASE, image.memory)
        uc.mem_map(RETURN_ADDR & ~0xFFF, 0x1000)
        uc.mem_map(RAM_BASE, RAM_SIZE)
        self.count = 0
        self.low = STACK_TOP
        self._dwt = {"ctrl": 0, "base": 0}
        if counting or stack:
            def on_code(_uc, _addr, _size, _d):
                self.count += 1
            uc.hook_add(UC_HOOK_CODE, on_code)
            uc.mmio_map(DWT_BASE, 0x1000, self._dwt_read, None, self._dwt_write, None)
            uc.mmio_map(SCS_BASE, 0x1000, lambda *_a: 0, None, lambda *_a: None, None)
        if stack:
            def on_write(_uc, _access, addr, _size, _value, _d):
                if addr < self.low:
                    self.low = addr
            uc.hook_add(UC_HOOK_MEM_WRITE, on_write, begin=STACK_TOP - 0x8000, end=STACK_TOP - 1)

    def _now(self) -> int:
        return self.count - 1            # the hook has counted the reading instruction already

    def _dwt_read(self, _uc, offset, _size, _d):
        if offset == 4:
            return (self._now() - self._dwt["base"]) & 0xFFFFFFFF
        return self._dwt["ctrl"] if offset == 0 else 0

    def _dwt_write(self, _uc, offset, _size, value, _d):
        if offset == 4:
            self._dwt["base"] = self._now() - value
        elif offset == 0:
            self._dwt["ctrl"] = value

    def symbol(self, name: str) -> int:
        if name not in self.image.symbols:
            raise MeasureError(f"{name} not found in the Cortex-M4 image")
        return self.image.symbols[name]

    def call(self, fn: str, *args, limit: int = 0) -> int:
        A = self.A
        for r, v in zip((A.UC_ARM_REG_R0, A.UC_ARM_REG_R1, A.UC_ARM_REG_R2, A.UC_ARM_REG_R3), args):
            self.uc.reg_write(r, v & 0xFFFFFFFF)
        self.uc.reg_write(A.UC_ARM_REG_SP, STACK_TOP)
        self.uc.reg_write(A.UC_ARM_REG_LR, RETURN_ADDR | 1)
        self.uc.emu_start(self.symbol(fn) | 1, RETURN_ADDR, count=limit)
        return self.uc.reg_read(A.UC_ARM_REG_R0)

    def write(self, addr: int, data: bytes) -> None:
        self.uc.mem_write(addr, bytes(data))

    def read(self, addr: int, n: int) -> bytes:
        return bytes(self.uc.mem_read(addr, n))


def run_m4(image: ArmImage, entry: dict, X: np.ndarray) -> M4Run:
    """Run init once and step on every input vector; count executed instructions per call."""
    m = M4Machine(image, counting=True, stack=True)

    def call(fn: str, *args) -> int:
        m.count = 0
        return m.call(fn, *args, limit=10_000_000)

    call(entry["init"], STATE_ADDR)
    init_n = m.count
    data = encode_inputs(entry, X)
    n_steps = len(data) // 32
    instr, dec = [], []
    for k in range(n_steps):
        m.write(IN_ADDR, data[32 * k:32 * (k + 1)])
        dec.append(call(entry["step"], STATE_ADDR, IN_ADDR) & 0xFFFF)
        instr.append(m.count)
    return M4Run(instr, dec, init_n, STACK_TOP - m.low if m.low < STACK_TOP else 0,
                 image.text_size, image.rodata_size)


def measure_m4(fw_dir, entry: dict, X: np.ndarray, work) -> M4Run:
    obj = cross_object(fw_dir, entry, work, ARM_FLAGS)
    return run_m4(link_arm(obj), entry, X)
