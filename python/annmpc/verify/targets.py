"""Where the C controller of a SIL run executes: every target gives objects with the C controller
protocol of :mod:`lockstep` (reset / step / step_raw / debug / quantise / fixed / kind / entry /
name), made by a *backend* ``backend(built, name)`` from the controllers built for a folder
(:class:`cbuild.BuiltControllers`):

* ``host``: :class:`cbuild.CController` (cffi);
* ``cortex-m4``: :class:`M4Controller`, the same sources compiled by clang for the Cortex-M4F and
  executed as ARM code in unicorn (:mod:`cortex_m4`); the debug array is read from the state in
  emulated memory at the offset the compiler chose (a generated shim exports ``offsetof``);
* ``pil``: :class:`verify.pil.PILController`, the firmware on a target over a serial link.
"""
from __future__ import annotations

import shutil
import struct
from pathlib import Path

from .cbuild import CControllerBase
from .toolchain import MeasureError, arm_objects, scratch_dir

STATE_BASE = 0x2000_0000
IN_ADDR = 0x2003_0000


def _shim(m: dict) -> str:
    """C exporting each state's size and the offset of its debug field (read by Python)."""
    lines = ["#include <stddef.h>", "#include <stdint.h>"]
    lines += [f'#include "{c["header"]}"' for c in m["controllers"]]
    for c in m["controllers"]:
        n, st, f = c["name"], c["state_type"], c["debug"]["field"]
        lines.append(f"const uint32_t {n}_m4_size = (uint32_t)sizeof({st});")
        lines.append(f"const uint32_t {n}_m4_debug = (uint32_t)offsetof({st}, {f});")
    return "\n".join(lines) + "\n"


class M4Session:
    """The controllers of one folder, compiled for the Cortex-M4F and loaded in one emulator."""

    def __init__(self, directory: Path, manifest: dict):
        from .cortex_m4 import M4Machine, link_arm, require_unicorn
        require_unicorn()
        work = scratch_dir("annmpc-m4sil-")
        try:
            shim = work / "annmpc_m4_shim.c"
            shim.write_text(_shim(manifest))
            srcs = [Path(directory) / src for c in manifest["controllers"] for src in c["sources"]]
            self.machine = M4Machine(link_arm(arm_objects([*srcs, shim], directory, work)))
        finally:
            shutil.rmtree(work, ignore_errors=True)
        self.next_state = STATE_BASE

    def word(self, symbol: str) -> int:
        return struct.unpack("<I", self.machine.read(self.machine.symbol(symbol), 4))[0]

    def alloc(self, size: int) -> int:
        addr = self.next_state
        self.next_state += (size + 15) // 16 * 16
        if self.next_state > IN_ADDR:
            raise MeasureError("emulated RAM for controller states exhausted")
        return addr


class M4Controller(CControllerBase):
    """A controller executing as ARM code in the emulated Cortex-M4F (C controller protocol)."""

    def __init__(self, session: M4Session, entry: dict):
        super().__init__(entry)
        self.session = session
        self.state = session.alloc(session.word(f"{self.name}_m4_size"))
        self.dbg_addr = self.state + session.word(f"{self.name}_m4_debug")
        n = entry["debug"]["length"]
        self._dbg = struct.Struct(f"<{n}{'i' if self.fixed else 'f'}")
        self._in = struct.Struct("<8i" if self.fixed else "<8f")
        self.reset()

    def reset(self) -> None:
        self.session.machine.call(self.entry["init"], self.state)

    def step_raw(self, x) -> int:
        m = self.session.machine
        m.write(IN_ADDR, self._in.pack(*x))
        return m.call(self.entry["step"], self.state, IN_ADDR) & 0xFFFF

    def debug(self):
        return list(self._dbg.unpack(self.session.machine.read(self.dbg_addr, self._dbg.size)))


class M4Backend:
    """``backend(built, name)`` for the emulated Cortex-M4F: one emulator per folder."""

    target = "cortex-m4"

    def __init__(self):
        self.sessions: dict = {}

    def __call__(self, built, name: str) -> M4Controller:
        key = str(built.directory)
        if key not in self.sessions:
            self.sessions[key] = M4Session(Path(built.directory), built.manifest)
        return M4Controller(self.sessions[key], built.entry(name))
