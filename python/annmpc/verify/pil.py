"""Processor in the loop: the host side of the serial link to ``annmpc_pil_target.c`` (the
protocol is documented in that file's header and in the README; its constants live in
codegen.porting). pyserial drives the port.

Every failure is a :class:`PILError` (a ConfigError: one line, exit status 2) raised within a
bounded time: no reply within the timeout, a frame whose CRC does not match, a NAK from the
target (it received a corrupted frame), a reply out of sequence, a handshake whose firmware
sha256 is not the manifest's, a port that cannot be opened or that closes.
"""
from __future__ import annotations

import math
import os
import struct
import time
from pathlib import Path

from ..codegen import pil_protocol as proto
from ..codegen import porting as P
from ..errors import ConfigError
from .cbuild import CControllerBase
from .toolchain import host_cc, run_tool

STALE_LIMIT = 4                 # stale frames (an earlier request's) skipped before giving up
GARBAGE_LIMIT = 4096            # bytes before a SOF skipped before giving up

# the frame: SOF | LEN (u16) SEQ TYPE | payload | CRC (u16); a STEP carries 4-byte values (float32 or int32)
HEAD = struct.Struct("<HBB")                # LEN, SEQ, TYPE (the CRC runs over them and the payload)
CRC = struct.Struct("<H")
STEP_REPLY = struct.Struct("<BBIH")         # index, decision, cycles, number of debug values
N_INPUTS = 8
VALUE_BYTES = 4
BITS_PER_BYTE = 10                          # 8N1 on the wire: start bit, 8 data bits, stop bit
LONG_LINK_S = 600.0                         # an estimate above this gets a hint how to shorten the run


class PILError(ConfigError):
    """A PIL link failure (reported as one line)."""


def pil_label(name) -> str:
    """The ``target`` of a row measured over a PIL link (sil --pil, selftest --targets pil):
    ``pil:`` + the name the target reports in its handshake (``pil:f28335``, ``pil:host``)."""
    return f"pil:{name}"


def frame(seq: int, typ: int, payload: bytes = b"") -> bytes:
    body = HEAD.pack(len(payload), seq & 0xFF, typ) + payload
    return bytes([proto.PIL_SOF]) + body + CRC.pack(P.crc16(body))


def frame_bytes(payload: int) -> int:
    """Bytes on the wire of a frame with ``payload`` bytes of payload."""
    return 1 + HEAD.size + payload + CRC.size


def step_bytes(debug_length: int) -> tuple:
    """(request, reply) bytes of one STEP: index + the inputs; the reply's head + the debug values."""
    return frame_bytes(1 + VALUE_BYTES * N_INPUTS), frame_bytes(STEP_REPLY.size + VALUE_BYTES * debug_length)


def selftest_bytes(n_controllers: int) -> tuple:
    """(request, reply) bytes of the SELFTEST exchange: a count and every annmpc_selftest_result."""
    return frame_bytes(0), frame_bytes(1 + _result_row().size * n_controllers)


def _result_row() -> struct.Struct:
    from .selftest import RESULT_FIELDS
    return struct.Struct(f"<{len(RESULT_FIELDS)}I")


def link_estimate(loads, baud: int) -> dict:
    """The wire time of ``loads`` [(exchanges, request bytes, reply bytes), ...] at ``baud`` 8N1:
    a lower bound of the link time (the target's turnaround per exchange comes on top)."""
    loads = [tuple(map(int, x)) for x in loads if x[0] > 0]
    nbytes = sum(n * (out + back) for n, out, back in loads)
    return {"exchanges": sum(n for n, _, _ in loads), "request_bytes": sorted({o for _, o, _ in loads}),
            "reply_bytes": sorted({b for _, _, b in loads}), "baud": int(baud), "bytes": nbytes,
            "seconds": nbytes * BITS_PER_BYTE / baud}


def duration(s: float) -> str:
    """'13 ms', '4.2 s', '17 min 25 s', '2 h 14 min', '3 d 5 h': rounded down (for a lower bound)."""
    if s < 1:
        return f"{math.floor(s * 1000)} ms"
    if s < 10:
        return f"{math.floor(s * 10) / 10:.1f} s"
    t = int(s)
    if t < 3600:
        return f"{t // 60} min {t % 60} s" if t >= 60 else f"{t} s"
    if t < 86400:
        return f"{t // 3600} h {t % 3600 // 60} min"
    return f"{t // 86400} d {t % 86400 // 3600} h"


def estimate_line(est: dict, detail: str, hint: str) -> str:
    """One line for stderr: the exchanges, their bytes, the baud and the wire time; ``hint`` (how to
    shorten the run) when it exceeds LONG_LINK_S."""
    span = lambda v: f"{v[0]}-{v[-1]}" if len(v) > 1 else str(v[0] if v else 0)
    n = est["exchanges"]
    line = (f"PIL link: {n:,} exchange{'s' if n != 1 else ''} ({detail}) of {span(est['request_bytes'])} B out "
            f"+ {span(est['reply_bytes'])} B back at {est['baud']} baud ({BITS_PER_BYTE} bits a byte, 8N1): "
            f">= {duration(est['seconds'])} on the wire of a UART at that rate (a pty ignores the baud), a lower "
            f"bound (the target's turnaround per exchange comes on top)")
    if est["seconds"] > LONG_LINK_S and hint:
        line += f"; to shorten it: {hint}"
    return line


class PILLink:
    """An open link to a PIL target whose firmware has been checked against a manifest."""

    def __init__(self, ser, port: str, manifest: dict, timeout: float):
        self.ser, self.port, self.timeout = ser, port, float(timeout)
        self.manifest = manifest
        self.seq = 0
        self.target = None
        self.unit = "none"
        self.controllers: list = []

    @classmethod
    def open(cls, port: str, manifest: dict, *, baud: int = proto.PIL_BAUD,
             timeout: float = proto.PIL_TIMEOUT_S) -> "PILLink":
        try:
            import serial
        except ImportError:
            raise PILError("PIL needs pyserial (pip install pyserial)") from None
        try:
            ser = serial.Serial(port, baud, timeout=timeout, write_timeout=timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            # pyserial repeats the port and errno in its message: the errno's text suffices
            why = os.strerror(e.errno) if isinstance(getattr(e, "errno", None), int) else _first_line(e)
            raise PILError(f"cannot open serial port {port}: {why}") from None
        link = cls(ser, port, manifest, timeout)
        try:
            link.resync()
            link.hello()
        except BaseException:
            link.close()
            raise
        return link

    def close(self) -> None:
        try:
            self.ser.close()
        except Exception:               # closing a port that already failed
            pass

    # ---- framing
    def _io(self, what: str, fn, *args):
        import serial
        try:
            return fn(*args)
        except (serial.SerialException, OSError) as e:
            raise PILError(f"serial port {self.port} failed during {what} (target gone or port closed): "
                           f"{_first_line(e)}") from None

    def resync(self) -> None:
        """Complete any frame a previous session left half-sent, then drop what the target answered."""
        self._io("resync", self.ser.write, bytes(proto.PIL_MAX_IN + 8))
        self._io("resync", self.ser.flush)
        time.sleep(0.05)
        self._io("resync", self.ser.reset_input_buffer)

    def _read(self, n: int, deadline: float, what: str) -> bytes:
        buf = b""
        while len(buf) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise PILError(f"no reply from the PIL target on {self.port} within {self.timeout:g} s ({what})")
            self.ser.timeout = left
            chunk = self._io(what, self.ser.read, n - len(buf))
            buf += chunk
        return buf

    def _receive(self, deadline: float, what: str) -> tuple:
        skipped = 0
        while self._read(1, deadline, what)[0] != proto.PIL_SOF:
            skipped += 1
            if skipped > GARBAGE_LIMIT:
                raise PILError(f"the PIL target on {self.port} sends no frames ({what}): {skipped} bytes without a "
                               f"start byte (wrong baud rate or not an annmpc PIL target?)")
        head = self._read(HEAD.size, deadline, what)
        n, seq, typ = HEAD.unpack(head)
        body = self._read(n + CRC.size, deadline, what)
        payload, (crc,) = body[:n], CRC.unpack(body[n:])
        if P.crc16(head + payload) != crc:
            raise PILError(f"corrupted frame from the PIL target on {self.port} ({what}): CRC mismatch")
        return seq, typ, payload

    def request(self, typ: int, payload: bytes = b"", what: str = "") -> bytes:
        self.seq = (self.seq + 1) & 0xFF
        seq = self.seq
        what = f"{what or hex(typ)}, seq {seq}"
        self._io(what, self.ser.write, frame(seq, typ, payload))
        deadline = time.monotonic() + self.timeout
        for _ in range(STALE_LIMIT + 1):
            rseq, rtyp, body = self._receive(deadline, what)
            if rseq != seq:
                continue                                     # an earlier request's late answer
            if rtyp == proto.PIL_NAK:
                code = body[0] if body else 0
                raise PILError(f"the PIL target on {self.port} rejected {what}: "
                               f"{proto.PIL_NAK_CODES.get(code, f'error {code}')}"
                               + (" (the frame was corrupted on the way to the target)" if code == 1 else ""))
            if rtyp != typ | proto.PIL_REPLY:
                raise PILError(f"unexpected reply type 0x{rtyp:02X} from the PIL target ({what})")
            return body
        raise PILError(f"replies out of sequence from the PIL target on {self.port} ({what})")

    # ---- messages
    def hello(self) -> None:
        b = self.request(proto.PIL_HELLO, what="handshake")
        try:
            version, sha, unit = b[0], b[1:33].hex(), b[33]
            name = b[34:34 + proto.PIL_TARGET_NAME_LEN].split(b"\0", 1)[0].decode("ascii")
            o = 34 + proto.PIL_TARGET_NAME_LEN
            n = b[o]
            o += 1
            ctls = []
            for _ in range(n):
                length, is_float, ln = struct.unpack_from("<HBB", b, o)
                o += 4
                ctls.append({"name": b[o:o + ln].decode("ascii"), "debug_length": length, "float": bool(is_float)})
                o += ln
        except (IndexError, struct.error, UnicodeDecodeError):
            raise PILError(f"malformed handshake from the PIL target on {self.port}") from None
        if version != proto.PIL_VERSION:
            raise PILError(f"the PIL target speaks protocol {version}, annmpc {proto.PIL_VERSION}: regenerate and reflash")
        want = self.manifest.get("firmware_sha256")
        if sha != want:
            raise PILError(f"the PIL target runs firmware {sha[:16]}..., not the manifest's {str(want)[:16]}... "
                           f"(flash the firmware generated with this manifest)")
        self.target, self.unit, self.controllers = name, P.CYCLE_UNITS.get(unit, "?"), ctls

    def index(self, name: str) -> int:
        for i, c in enumerate(self.controllers):
            if c["name"] == name:
                return i
        raise PILError(f"the PIL target has no controller {name!r}")

    def reset(self, index: int) -> None:
        self.request(proto.PIL_RESET, bytes([index]), what="reset")

    def step(self, index: int, raw) -> tuple:
        """(decision, cycles, debug values) of one step on the target."""
        c = self.controllers[index]
        t = "f" if c["float"] else "i"
        ins = struct.pack(f"<{N_INPUTS}{t}", *raw)
        b = self.request(proto.PIL_STEP, bytes([index]) + ins, what="step")
        try:
            _i, u, cycles, n = STEP_REPLY.unpack_from(b, 0)
            vals = list(struct.unpack_from(f"<{n}{t}", b, STEP_REPLY.size))
        except struct.error:
            raise PILError(f"malformed step reply from the PIL target on {self.port}") from None
        return u, cycles, vals

    def selftest(self, manifest: dict) -> tuple:
        """(rows, target info) of annmpc_selftest_run on the target (verify.selftest's format)."""
        from .selftest import RESULT_FIELDS, row
        old, self.timeout = self.timeout, max(self.timeout, 30.0)          # the whole self-test runs first
        try:
            b = self.request(proto.PIL_SELFTEST, what="self-test")
        finally:
            self.timeout = old
        n, res = b[0], _result_row()
        rows = []
        for i in range(n):
            raw = dict(zip(RESULT_FIELDS, res.unpack_from(b, 1 + res.size * i)))
            rows.append(row(manifest, self.controllers[i]["name"], pil_label(self.target), raw,
                            P.CYCLE_UNITS.get(raw["unit"], "?")))
        return rows, {"port": self.port, "target": self.target, "unit": self.unit}


def _first_line(e) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__


class PILController(CControllerBase):
    """A controller running on the PIL target (C controller protocol); ``measurements()`` gives
    the target's cycle counts of every step."""

    def __init__(self, link: PILLink, entry: dict):
        super().__init__(entry)
        self.link = link
        self.i = link.index(self.name)
        if link.controllers[self.i]["debug_length"] != entry["debug"]["length"]:
            raise PILError(f"{self.name}: the target's debug length differs from the manifest's")
        self.cycles: list = []
        self._debug: list = []
        self.reset()

    def reset(self) -> None:
        self.link.reset(self.i)
        self._debug = []

    def step_raw(self, x) -> int:
        u, cyc, self._debug = self.link.step(self.i, x)
        self.cycles.append(cyc)
        return u

    def debug(self):
        return list(self._debug)

    def measurements(self) -> dict:
        c = self.cycles
        return {"target": pil_label(self.link.target), "unit": self.link.unit, "steps": len(c),
                "min": min(c) if c else None, "max": max(c) if c else None,
                "mean": sum(c) / len(c) if c else None}


class PILBackend:
    """``backend(built, name)`` of the SIL for a PIL link: the firmware's own C only."""

    def __init__(self, link: PILLink, fw):
        self.link, self.fw = link, fw
        self.target = pil_label(link.target)

    def __call__(self, built, name: str) -> PILController:
        if Path(built.directory).resolve() != Path(self.fw.dir).resolve():
            raise PILError(_needs_regenerated(name))
        return PILController(self.link, built.entry(name))


def _needs_regenerated(what: str, mismatch: bool = False) -> str:
    if mismatch:
        return (f"{what}: --model-L/--model-C need the MPC C regenerated for the believed L/C, which the target "
                f"does not run: leave them out with --pil")
    return (f"{what}: this case's plant is not the firmware's, so its MPC C would be regenerated, which the target "
            f"does not run: run loads on the firmware's own plant with --loads (e.g. --loads \"rl=100,10m R=10\") "
            f"or generate a firmware for that plant")


def check_firmware_c(fw, cases, names, model_L=None, model_C=None) -> None:
    """Refuse before any run (and before the link opens) a case whose MPC C would be regenerated
    (another plant, or believed L/C), which the target does not run; nothing is built."""
    from .firmware import case_params
    mpc = [n for n in names if fw.entry(n)["kind"] == "fsmpc"]
    for case in cases if mpc else ():
        params = case_params(fw, case, "fsmpc")
        if not fw.uses_firmware_c(params, model_L, model_C):
            mismatch = fw.uses_firmware_c(params)
            raise PILError(_needs_regenerated(f"{mpc[0]} on case {case.name}", mismatch))


def build_host_target(directory, exe, cc: str | None = None) -> Path:
    """Compile the PIL target for this machine (byte I/O on stdin/stdout): the self-test's
    sources and host flags, with the PIL target's main instead of the self-test's."""
    from .selftest import HOST_BASE_FLAGS, _sources, kit
    m, d = kit(directory)
    cc = cc or host_cc()
    if cc is None:
        raise PILError("no host C compiler (gcc, cc or clang)")
    run_tool([cc, *HOST_BASE_FLAGS, "-DANNMPC_PIL_HOST", f"-I{d}", *_sources(m, d), d / "annmpc_pil_target.c",
              "-o", exe, "-lm"])
    return Path(exe)
