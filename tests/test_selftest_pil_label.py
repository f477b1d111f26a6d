"""`annmpc selftest --targets host,pil`: the PIL rows are labelled "pil:<name the target reports>"
(as `annmpc sil --pil` labels its rows), in the table and in the JSON, so they cannot be taken for
this machine's own host build; `annmpc pil-host` removes its build folder on SIGTERM as on Ctrl-C."""
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
pytest.importorskip("serial")
from conftest import ROOT, run_cli  # noqa: E402
from test_pil import kit, pty_target  # noqa: E402,F401  (the module's fixtures: firmware + pty target)
from test_pil import pytestmark  # noqa: E402,F401  (skipped without a C compiler)

from annmpc.report import budget, measured  # noqa: E402
from annmpc.verify.cbuild import read_manifest  # noqa: E402


def _controllers(fw) -> list:
    return [c["name"] for c in read_manifest(fw)["controllers"]]


def _table_rows(stdout: str) -> list:
    """(controller, target) of each row of selftest's table (between the rule and the totals)."""
    lines = stdout.splitlines()
    rule = next(i for i, ln in enumerate(lines) if set(ln.replace(" ", "")) == {"-"})
    rows = []
    for ln in lines[rule + 1:]:
        if ln.startswith(("cortex-m4:", "total mismatches")):
            break
        rows.append(tuple(ln.split()[:2]))
    return rows


def test_host_and_pil_rows_are_told_apart(kit, pty_target, tmp_path):  # noqa: F811
    fw, names = kit[0], _controllers(kit[0])
    out = tmp_path / "st.json"
    r = run_cli("selftest", "--firmware", fw, "--targets", "host,pil", "--port", pty_target.port, "--json",
                "--out", out)
    rep = json.loads(r.stdout)
    assert rep["mismatches"] == 0 and rep["all_ran"]
    got = [(x["controller"], x["target"]) for x in rep["results"]]
    assert got == [(n, "host") for n in names] + [(n, "pil:host") for n in names]
    assert rep["targets"]["pil"]["target"] == "host"           # the name the target reports, unchanged
    assert json.loads(out.read_text())["results"] == rep["results"]
    # budget --measured reads it: one row per controller and target (both sets labelled "host" were refused)
    loaded = measured.load_measured(out)
    assert [(x["controller"], x["target"]) for x in loaded["results"]] == got

    r = run_cli("selftest", "--firmware", fw, "--targets", "host,pil", "--port", pty_target.port)
    assert _table_rows(r.stdout) == got
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith(names[0]) and "pil:host" in ln)
    assert line.split()[1:4] == ["pil:host", "60", "0"]


def test_pil_only_rows(kit, pty_target):  # noqa: F811
    r = run_cli("selftest", "--firmware", kit[0], "--targets", "pil", "--port", pty_target.port, "--json")
    assert {x["target"] for x in json.loads(r.stdout)["results"]} == {"pil:host"}


def test_budget_compares_a_boards_pil_rows(kit):  # noqa: F811
    fw = kit[0]
    data = budget.collect(fw, measure=False, m4=False)
    rep = {"schema": "annmpc.selftest/1", "firmware_sha256": read_manifest(fw)["firmware_sha256"],
           "results": [{"controller": "annmpc_mpc_q32", "target": "pil:f28335", "unit": "cycles", "steps": 60,
                        "mismatches": 0, "per_step": {"min": 600, "mean": 650.0, "max": 700}}]}
    measured.merge_measured(data, rep, "board.json", rep["firmware_sha256"])
    assert data["measured"]["compared"] == ["annmpc_mpc_q32"], data["measured"]["not_compared"]


# ---------------------------------------------------------------- annmpc pil-host, stopped by a signal
def _default_sigint():
    """SIGINT as in a terminal, even when this test runs where it is ignored (a background job)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class PilHost:
    """`annmpc pil-host` as a user starts it, with its own TMPDIR (so its build folder is the only
    annmpc-pil-* there, whatever else runs on the machine)."""

    def __init__(self, fw, tmp: Path, env=None):
        self.tmp = tmp
        tmp.mkdir()
        exe = Path(sys.executable).with_name("annmpc")
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "annmpc"]
        self.proc = subprocess.Popen([*cmd, "pil-host", "--firmware", str(fw)], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, cwd=ROOT, env={**os.environ, "TMPDIR": str(tmp),
                                                                            **(env or {})},
                                     preexec_fn=_default_sigint)

    def folders(self) -> list:
        return sorted(self.tmp.glob("annmpc-pil-*"))

    def port(self, timeout: float = 120.0) -> str:
        """The pty's name, from the line pil-host prints once it serves."""
        deadline = time.monotonic() + timeout
        buf = b""
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            assert left > 0 and self.proc.poll() is None, (buf, self.proc.poll())
            if select.select([self.proc.stdout], [], [], left)[0]:
                chunk = os.read(self.proc.stdout.fileno(), 4096)
                assert chunk, f"pil-host closed stdout: {self.proc.stderr.read()}"
                buf += chunk
        line = buf.decode().splitlines()[0]
        assert " on /dev/" in line, line
        return line.split(" on ", 1)[1].split(";", 1)[0]

    def children(self) -> list:
        f = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
        return [int(x) for x in f.read_text().split()] if f.exists() else []

    def stop(self, sig, timeout: float = 20.0) -> int:
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for f in (self.proc.stdout, self.proc.stderr):
            f.close()


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"     # a zombie at most
    except (FileNotFoundError, ProcessLookupError):
        return True


@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGINT, 0)])
def test_pil_host_signal_removes_its_build_folder(kit, tmp_path, sig, status):  # noqa: F811
    """The user's reproduction (selftest --targets host,pil against pil-host), then SIGTERM (exit
    143) or Ctrl-C's SIGINT (exit 0, as before): the target process and the build folder are gone."""
    h = PilHost(kit[0], tmp_path / "tmp")
    try:
        port = h.port()
        (folder,) = h.folders()
        assert (folder / "annmpc_pil_target").is_file()
        if sig == signal.SIGTERM:
            r = run_cli("selftest", "--firmware", kit[0], "--targets", "host,pil", "--port", port)
            assert {t for _, t in _table_rows(r.stdout)} == {"host", "pil:host"}
        kids = h.children()
        assert h.stop(sig) == status, h.proc.stderr.read()
        assert not folder.exists() and h.folders() == []
        assert all(_gone(k) for k in kids), kids
        assert b"Traceback" not in h.proc.stderr.read()
    finally:
        h.close()


def test_pil_host_sigterm_during_the_build(kit, tmp_path):  # noqa: F811
    """SIGTERM while the target is being compiled (a slow $CC): exit 143, no build folder left."""
    from annmpc.verify.toolchain import host_cc
    cc = tmp_path / "slow-cc"
    # one process (sleep, then exec the compiler), so that the build's kill on SIGTERM leaves nothing running
    cc.write_text(f"#!{sys.executable}\nimport os, shutil, sys, time\ntime.sleep(10)\n"
                  f"cc = shutil.which({host_cc()!r})\nos.execv(cc, [cc, *sys.argv[1:]])\n")
    cc.chmod(0o755)
    h = PilHost(kit[0], tmp_path / "tmp", env={"CC": str(cc)})
    try:
        deadline = time.monotonic() + 30
        while not h.folders():                 # the folder exists before the compiler runs
            assert time.monotonic() < deadline and h.proc.poll() is None
            time.sleep(0.05)
        time.sleep(0.5)
        assert h.stop(signal.SIGTERM) == 143, h.proc.stderr.read()
        assert h.folders() == []
    finally:
        h.close()
