"""PIL over a pseudo-terminal pair: the host build of the generated annmpc_pil_target.c on one end,
pyserial on the other. Lockstep agreement, and every failure a one-line error in bounded time."""
import os
import select
import shutil
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
pytest.importorskip("serial")
from annmpc.codegen import pil_protocol as proto  # noqa: E402
from annmpc.codegen import porting as P  # noqa: E402
from annmpc.verify import cases, firmware, lockstep, pil, selftest  # noqa: E402
from annmpc.verify.cbuild import read_manifest  # noqa: E402
from conftest import run_cli  # noqa: E402
from gen_probe import porting_firmware, random_model  # noqa: E402

pytestmark = pytest.mark.skipif(not any(shutil.which(c) for c in ("gcc", "cc", "clang")), reason="no C compiler")
TIMEOUT = 0.5


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    d = tmp_path_factory.mktemp("pil")
    fw = porting_firmware(d / "gen", steps=60)
    exe = pil.build_host_target(fw, d / "pil_target")
    other = porting_firmware(d / "other", random_model(seed=7), steps=20)        # another firmware
    return fw, exe, pil.build_host_target(other, d / "pil_other")


class Pty:
    """A pty pair: pyserial opens ``port``; the target process (or a proxy) owns the master."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.procs = []

    def serve(self, exe):
        """The target on the master side (stdin and stdout)."""
        self.procs.append(subprocess.Popen([str(exe)], stdin=self.master, stdout=self.master))
        return self.procs[-1]

    def close(self):
        for p in self.procs:
            p.kill()
            p.wait()
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class Proxy(Pty):
    """The target behind pipes, bytes relayed through a thread that can corrupt one byte."""

    def __init__(self, exe):
        super().__init__()
        self.proc = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
        self.procs.append(self.proc)
        self.corrupt = {"to_target": False, "to_host": False}
        self.stop = False
        threading.Thread(target=self._run, daemon=True).start()

    def _flip(self, key, data):
        if self.corrupt[key] and len(data) > 10:
            self.corrupt[key] = False
            data = data[:10] + bytes([data[10] ^ 0x01]) + data[11:]
        return data

    def _run(self):
        out = self.proc.stdout.fileno()
        while not self.stop:
            r, _, _ = select.select([self.master, out], [], [], 0.05)
            try:
                if self.master in r:
                    self.proc.stdin.write(self._flip("to_target", os.read(self.master, 4096)))
                if out in r:
                    data = os.read(out, 4096)
                    if not data:
                        return
                    os.write(self.master, self._flip("to_host", data))
            except OSError:
                return

    def close(self):
        self.stop = True
        super().close()


@pytest.fixture
def pty_target(kit):
    t = Pty()
    t.serve(kit[1])
    yield t
    t.close()


def _open(kit, port):
    return pil.PILLink.open(port, read_manifest(kit[0]), timeout=TIMEOUT)


def test_pil_lockstep_fixed_point_100_percent(kit, pty_target):
    """>= 5,000 lockstep steps per fixed-point controller over the pty, every step bit-exact."""
    fw = firmware.Firmware(kit[0])
    link = _open(kit, pty_target.port)
    try:
        assert link.target == "host" and link.unit == "ns"
        backend = pil.PILBackend(link, fw)
        c = cases.get_case("RL")                          # the firmware's own plant: its own C
        for name in ("annmpc_mpc_q32", "annmpc_ann_q16"):
            params = firmware.case_params(fw, c, fw.entry(name)["kind"])
            pair = firmware.make_pair(fw, name, params, backend=backend)
            assert pair.c_source == "firmware"
            lr = lockstep.lockstep(params, c.load, pair.reference, pair.c, 0.15,
                                   float_reference=pair.float_reference)
            assert lr.stats["steps"] >= 5000
            assert lr.stats["bit_exact"] and lr.stats["agree_ref"] == 1.0, lr.disagreements[:2]
            meas = pair.c.measurements()
            assert meas["steps"] == lr.stats["steps"] and meas["unit"] == "ns" and meas["max"] > 0
    finally:
        link.close()


def test_pil_selftest_over_the_link(kit, pty_target):
    rep = run_cli("selftest", "--firmware", kit[0], "--targets", "pil", "--port", pty_target.port, "--json")
    import json
    r = json.loads(rep.stdout)
    assert r["mismatches"] == 0 and {x["target"] for x in r["results"]} == {"pil:host"}
    assert all(x["steps"] == 60 and x["unit"] == "ns" for x in r["results"])
    # the link-time estimate: one SELFTEST exchange, 7 bytes out, a count + 7 u32 per controller back
    line = rep.stderr.strip()
    n = len(r["results"])
    assert len(line.splitlines()) == 1 and line.startswith("selftest: PIL link: 1 exchange (")
    assert f"of 7 B out + {7 + 1 + 7 * 4 * n} B back at 115200 baud" in line and f"{60 * n} golden steps" in line


def test_cli_sil_pil(kit, pty_target):
    import json
    r = run_cli("sil", "--firmware", kit[0], "--pil", pty_target.port, "--cases", "RL", "--controllers",
                "mpc_f32,ann_q32", "--t-end", "0.11", "--json", "--no-progress")
    rep = json.loads(r.stdout)
    assert rep["target"] == "pil:host" and not rep["acceptance"]["hard_failure"]
    assert all(row["target_measurements"]["steps"] == row["steps"] for row in rep["rows"])
    # before the run, one line: a STEP exchange per lockstep step, 40 B out (SOF, LEN, SEQ, TYPE, index,
    # 8 x 4 bytes, CRC), 7 + 8 + 4 x the debug length back
    steps = rep["rows"][0]["steps"]
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1 and line.startswith(f"sil: PIL link: {2 * steps:,} exchanges ({steps:,} "
                                                           f"steps x 2 controllers) of 40 B out + 43 B back")
    assert f">= {pil.duration(2 * steps * 83 * 10 / 115200)} on the wire" in line and "shorten" not in line
    # the table shows the target's cycle counts; a slow baud gets the hint (the pty ignores the rate)
    r = run_cli("sil", "--firmware", kit[0], "--pil", pty_target.port, "--cases", "RL", "--controllers", "mpc_q32",
                "--t-end", "0.11", "--baud", "300", "--no-progress")
    assert "to shorten it: fewer --cases or --controllers, a shorter --t-end, a higher --baud" in r.stderr
    _, found, after = r.stdout.partition("step cost measured on the target (pil:host")
    cyc = after.splitlines()[1].split()
    assert found and cyc[:2] == ["mpc_q32", "max"] and cyc[3:5] == ["ns", "mean"] and cyc[-2:] == [f"({steps:,}",
                                                                                                   "steps)"]
    assert int(cyc[2].replace(",", "")) >= float(cyc[5].replace(",", "")) > 0
    # a case whose plant differs needs regenerated MPC C, which the target does not have
    r = run_cli("sil", "--firmware", kit[0], "--pil", pty_target.port, "--cases", "S1", "--controllers", "mpc_q32",
                "--t-end", "0.11", "--no-progress", check=False)
    assert r.returncode == 2 and "regenerate" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _one_line_error(fn, match: str, limit: float = 5.0):
    t0 = time.monotonic()
    with pytest.raises(pil.PILError, match=match) as e:
        fn()
    assert time.monotonic() - t0 < limit
    assert "\n" not in str(e.value)
    return str(e.value)


@pytest.mark.parametrize("direction,match", [
    ("to_target", "rejected step.*CRC mismatch.*corrupted"),
    ("to_host", "corrupted frame from the PIL target.*CRC"),
])
def test_corrupted_frames_are_errors(kit, direction, match):
    """One flipped bit in a step request (the target NAKs it) or in the reply (the host's CRC)."""
    px = Proxy(kit[1])
    try:
        link = _open(kit, px.port)
        link.reset(0)
        px.corrupt[direction] = True
        _one_line_error(lambda: link.step(0, [0.0] * 8), match)
        link.close()
    finally:
        px.close()


def test_silent_target_times_out(kit):
    t = Pty()                                    # nobody on the master side
    try:
        _one_line_error(lambda: _open(kit, t.port), f"no reply .* within {TIMEOUT:g} s \\(handshake")
    finally:
        t.close()


def test_wrong_firmware_hash_is_refused(kit):
    t = Pty()
    t.serve(kit[2])
    try:
        msg = _one_line_error(lambda: _open(kit, t.port), "runs firmware .* not the manifest's")
        assert read_manifest(kit[0])["firmware_sha256"][:16] in msg
    finally:
        t.close()


def test_closed_port_and_missing_port(kit):
    t = Pty()
    proc = t.serve(kit[1])
    try:
        link = _open(kit, t.port)
        link.step(3, [0.0] * 8)
        proc.kill()
        proc.wait()
        os.close(t.master)                       # the other end of the link is gone
        _one_line_error(lambda: link.step(3, [0.0] * 8), "failed during step|no reply")
        link.close()
    finally:
        t.close()
    msg = _one_line_error(lambda: _open(kit, "/dev/nonexistent-annmpc-port"), "cannot open serial port")
    assert msg.count("nonexistent-annmpc-port") == 1 and msg.endswith("No such file or directory"), msg
    r = run_cli("sil", "--firmware", kit[0], "--pil", "/dev/nonexistent-annmpc-port", "--cases", "RL",
                "--no-progress", check=False)
    assert r.returncode == 2 and "cannot open serial port" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_frame_and_crc_match_the_target():
    assert P.crc16(b"123456789") == 0x29B1                  # the CRC-16/CCITT-FALSE check value
    f = pil.frame(7, proto.PIL_HELLO)
    assert f[0] == proto.PIL_SOF and f[1:5] == bytes([0, 0, 7, proto.PIL_HELLO]) and len(f) == 7


# ---------------------------------------------------------------- the host's sequence check, over a fake port
def _reply_frame(seq: int, typ: int, payload: bytes = b"") -> bytes:
    """A frame built here from the protocol (SOF, length, seq, type, payload, CRC-16 of the four
    header bytes after SOF and the payload), not with pil.frame."""
    import struct
    body = struct.pack("<HBB", len(payload), seq & 0xFF, typ) + payload
    return bytes([proto.PIL_SOF]) + body + struct.pack("<H", P.crc16(body))


class FakeSerial:
    """What PILLink uses of a pyserial port. Each request written is answered by ``answer(seq, typ)``:
    the bytes queued for the host to read."""

    def __init__(self, answer):
        self.answer, self.rx, self.requests, self.timeout = answer, b"", [], None
        self.written = self.consumed = 0

    def write(self, data: bytes) -> int:
        assert data[0] == proto.PIL_SOF and len(data) == 7 + int.from_bytes(data[1:3], "little")
        seq, typ = data[3], data[4]
        self.requests.append((seq, typ, data[5:-2]))
        self.rx += self.answer(seq, typ)
        self.written += len(data)
        return len(data)

    def read(self, n: int) -> bytes:
        out, self.rx = self.rx[:n], self.rx[n:]
        self.consumed += len(out)
        return out

    def flush(self):
        pass

    def reset_input_buffer(self):
        self.rx = b""

    def close(self):
        pass


def _fake_link(answer):
    ser = FakeSerial(answer)
    return pil.PILLink(ser, "/dev/fake", {}, timeout=TIMEOUT), ser


def test_step_bytes_are_the_bytes_on_the_wire():
    """pil.step_bytes counts what a STEP exchange really writes and reads."""
    import struct
    reply = struct.pack("<BBIH", 0, 5, 1234, 7) + struct.pack("<7i", *range(7))
    link, ser = _fake_link(lambda seq, typ: _reply_frame(seq, typ | proto.PIL_REPLY, reply))
    link.controllers = [{"name": "annmpc_mpc_q32", "debug_length": 7, "float": False}]
    assert link.step(0, [0] * 8) == (5, 1234, list(range(7)))
    assert (ser.written, ser.consumed) == pil.step_bytes(7)


def test_reply_frame_is_pil_frame():
    typ = proto.PIL_STEP | proto.PIL_REPLY
    assert _reply_frame(9, typ, b"\x01\x02\x03") == pil.frame(9, typ, b"\x01\x02\x03")
    assert _reply_frame(300, typ) == pil.frame(300, typ)          # the number is one byte (300 & 0xFF)


@pytest.mark.parametrize("stale_seqs", [
    lambda s: [s - 1],                                   # one late answer to the previous request
    lambda s: [s - 1, s - 2, s + 7],                     # several, any earlier (or garbled) numbers
    lambda s: [s - 1 - i for i in range(pil.STALE_LIMIT)],   # the most that are skipped
])
def test_stale_replies_are_skipped(stale_seqs):
    """Frames of an earlier sequence number (their own payloads; one a NAK) are skipped: the reply
    with the request's number is the one returned."""
    def answer(seq, typ):
        stale = b"".join(_reply_frame(s, proto.PIL_NAK if i == 0 else typ | proto.PIL_REPLY, b"\x02" if i == 0 else b"stale")
                         for i, s in enumerate(stale_seqs(seq)))
        return stale + _reply_frame(seq, typ | proto.PIL_REPLY, b"fresh" + bytes([seq]))
    link, ser = _fake_link(answer)
    assert link.request(proto.PIL_RESET, b"\x00", what="reset") == b"fresh\x01"
    link.seq = 0xFF                                      # the number wraps: 0 follows 255
    assert link.request(proto.PIL_STEP, b"\x03" + bytes(32), what="step") == b"fresh\x00"
    assert [(s, t) for s, t, _ in ser.requests] == [(1, proto.PIL_RESET), (0, proto.PIL_STEP)]
    assert ser.rx == b""                                 # every queued frame was consumed


def test_too_many_stale_replies_are_an_error():
    """STALE_LIMIT + 1 frames out of sequence (even with the right one queued after them): a
    one-line PILError naming the request and its sequence number, at once."""
    def answer(seq, typ):
        stale = b"".join(_reply_frame(seq - 1 - i, typ | proto.PIL_REPLY, b"stale") for i in range(pil.STALE_LIMIT + 1))
        return stale + _reply_frame(seq, typ | proto.PIL_REPLY, b"fresh")
    link, _ser = _fake_link(answer)
    link.seq = 41
    msg = _one_line_error(lambda: link.request(proto.PIL_STEP, b"\x00", what="step"), "out of sequence", limit=TIMEOUT)
    assert "/dev/fake" in msg and "step, seq 42" in msg


def test_apply_python_needs_the_host_build():
    """--apply python writes the vector really applied into a controller's state: refused on any
    target but the host for a controller that keeps one, allowed for the others."""
    from types import SimpleNamespace

    from annmpc.errors import ConfigError
    from annmpc.verify.sil import check_apply
    entries = {"annmpc_ann_f32": {"applied_field": "applied"}, "annmpc_mpc_f32": {}}
    fw = SimpleNamespace(entry=entries.__getitem__)
    for target in ("PIL", "cortex-m4"):
        with pytest.raises(ConfigError, match=f"--apply python needs the host build: on the {target} target"):
            check_apply(fw, ["annmpc_mpc_f32", "annmpc_ann_f32"], "python", target)
        check_apply(fw, ["annmpc_mpc_f32"], "python", target)
        check_apply(fw, ["annmpc_ann_f32"], "c", target)
    check_apply(fw, ["annmpc_ann_f32"], "python", "host")


@pytest.mark.parametrize("args, needle", [
    (("--cases", "S1", "--controllers", "mpc_q32"), "run loads on the firmware's own plant with --loads"),
    (("--cases", "RL", "--controllers", "mpc_q32", "--model-L", "2.2m"), "--model-L/--model-C need the MPC C"),
    (("--cases", "RL", "--controllers", "mpc_f32", "--apply", "python"), "--apply python needs the host build"),
])
def test_pil_refusals_come_before_the_port_opens(kit, tmp_path, args, needle):
    """A run the target cannot do is refused before the port is opened (a missing port here, so
    the port's error would show if the refusal came later) and before the link-time line."""
    r = run_cli("sil", "--firmware", kit[0], "--pil", tmp_path / "no-such-port", *args, "--t-end", "0.11",
                "--no-progress", check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert needle in r.stderr and "no-such-port" not in r.stderr, r.stderr


def test_no_controllers_named_is_refused(kit):
    r = run_cli("sil", "--firmware", kit[0], "--controllers", ",", check=False)
    assert r.returncode == 2 and "no controllers named in ','" in r.stderr and "Traceback" not in r.stderr
