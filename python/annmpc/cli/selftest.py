"""``annmpc selftest``: the generated self-test (golden vectors) built and run on the host, on an
emulated Cortex-M4F and/or on a PIL target; ``annmpc pil-host``: the PIL target's host build
served on a new pseudo-terminal (what `annmpc sil --pil` and `selftest --targets pil` talk to
when there is no board). Exit status of selftest: 0 no mismatch, 1 mismatches, 2 usage."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import ConfigError
from .common import UsageError, add_firmware_arg, add_pil_link_args, check_pil_link_args, comma_list, print_json


def _targets(text: str) -> list:
    from ..verify.selftest import TARGETS
    out = comma_list(text)
    bad = [t for t in out if t not in TARGETS]
    if bad or not out:
        raise UsageError(f"--targets: unknown target {', '.join(bad) or '(none)'} (have: {', '.join(TARGETS)})")
    return list(dict.fromkeys(out))


def _print(rep: dict, out=sys.stdout) -> None:
    hdr = ("controller", "target", "steps", "mismatches", "per step min", "mean", "max", "unit")
    rows = []
    for r in rep["results"]:
        s = r["per_step"]
        rows.append((r["controller"], r["target"], str(r["steps"]), str(r["mismatches"]), str(s["min"]),
                     "-" if s["mean"] is None else f"{s['mean']:.1f}", str(s["max"]), r["unit"]))
    w = [max(len(h), *(len(t[i]) for t in rows)) for i, h in enumerate(hdr)]
    fmt = lambda cells: "  ".join(c.rjust(w[i]) if 2 <= i <= 6 else c.ljust(w[i]) for i, c in enumerate(cells))
    print(fmt(hdr), file=out)
    print("  ".join("-" * x for x in w), file=out)
    for t in rows:
        print(fmt(t), file=out)
    m4 = rep["targets"].get("cortex-m4")
    if m4:
        fma = m4.get("fused_multiply_adds")
        print(f"cortex-m4: clang {' '.join(m4['flags'])}; fused multiply-adds in the objects: "
              f"{'unknown (no llvm-objdump)' if fma is None else fma}; {m4['note']}", file=out)
    print(f"total mismatches: {rep['mismatches']} (fixed point: bit-exact decisions and debug arrays; float32: "
          f"decisions equal and values within their float32 rounding bounds)", file=out)


def _pil_estimate(m: dict, link, baud: int) -> str:
    """The stderr line of the link time of --targets pil: one SELFTEST exchange (the target runs
    the golden steps itself; its run comes on top)."""
    from ..verify import pil
    n = len(link.controllers)
    golden = sum((m["porting_kit"]["selftest"]["controllers"].get(c["name"]) or {}).get("steps", 0)
                 for c in link.controllers)
    est = pil.link_estimate([(1, *pil.selftest_bytes(n))], baud)
    return pil.estimate_line(est, f"SELFTEST: the target runs the {golden:,} golden steps of its {n} controllers "
                                  f"itself", "a higher --baud (the target's rate too)")


def cmd_selftest(a) -> int:
    from ..fileio import check_out_file, jsonable, write_json
    from ..verify import selftest
    from ..verify.toolchain import MeasureError
    targets = _targets(a.targets)
    if a.out:
        check_out_file(a.out, "--out", suffix=".json")
    if "pil" in targets and not a.port:
        raise UsageError("--targets pil needs --port PORT")
    if a.port and "pil" not in targets:
        raise UsageError("--port is for --targets pil")
    check_pil_link_args(a)                      # after: '--targets pil --baud 9600' lacks its --port
    link = None
    try:
        if a.port:
            from ..verify.pil import PILLink
            m = selftest.kit(a.firmware)[0]
            link = PILLink.open(a.port, m, baud=a.baud, timeout=a.pil_timeout)
            print(f"selftest: {_pil_estimate(m, link, a.baud)}", file=sys.stderr)
        rep = selftest.run_selftest(a.firmware, targets, pil=link)
    except MeasureError as e:
        raise ConfigError(str(e)) from None
    finally:
        if link is not None:
            link.close()
    if a.out:
        write_json(a.out, jsonable(rep))
    if a.json:
        print_json(rep)
    else:
        _print(rep)
    return 0 if rep["mismatches"] == 0 and rep["all_ran"] else 1


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the signal lands so that pil-host leaves as on Ctrl-C (the target
    process stopped, the pty closed, the build folder removed); exit status 143 (128 + SIGTERM)."""


EXIT_SIGTERM = 128 + 15


def _on_sigterm(signum, frame):
    import signal
    signal.signal(signal.SIGTERM, signal.SIG_IGN)        # one is enough: a second must not cut the cleanup short
    raise _Terminated()


def cmd_pil_host(a) -> int:
    """Build the host PIL target and serve it on a new pty until interrupted: Ctrl-C exits 0 once
    serving (130 during the build, as any command), SIGTERM 143 at any point; either way the
    target process is stopped and the annmpc-pil-* build folder removed."""
    import signal
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _serve_pil_host(a)
    except _Terminated:
        return EXIT_SIGTERM
    finally:
        signal.signal(signal.SIGTERM, old)


def _serve_pil_host(a) -> int:
    import os
    import subprocess
    import tempfile
    import tty

    from ..verify.pil import build_host_target
    with tempfile.TemporaryDirectory(prefix="annmpc-pil-") as tmp:
        exe = build_host_target(a.firmware, Path(tmp) / "annmpc_pil_target")
        master, slave = os.openpty()
        proc = None
        try:
            tty.setraw(slave)
            proc = subprocess.Popen([str(exe)], stdin=master, stdout=master)
            os.close(master)
            master = None
            print(f"PIL target (host build of {a.firmware}/annmpc_pil_target.c) on {os.ttyname(slave)}; "
                  f"Ctrl-C stops it", flush=True)
            proc.wait()
        except _Terminated:
            raise                                           # cmd_pil_host: exit 143, after the cleanup below
        except KeyboardInterrupt:
            pass                                            # Ctrl-C: exit 0
        finally:
            if master is not None:
                os.close(master)
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            os.close(slave)
    return 0


def register(sub) -> None:
    p = sub.add_parser("selftest", help="run the generated self-test (golden vectors) on host, emulated Cortex-M4F, PIL",
                       description="Build the generated self-test (annmpc_selftest.c, golden vectors from the Python "
                                   "references) with the controllers and run it: on the host (gcc), on an emulated "
                                   "Cortex-M4F (clang + unicorn; cost = instructions), or on a PIL target over a "
                                   "serial port (its cycle hook: CPU cycles on the F28335). Reports per controller and "
                                   "target the mismatches and the cost of a step. Exit 1 on any mismatch.")
    add_firmware_arg(p)
    p.add_argument("--targets", default="host,cortex-m4", help="comma-separated: host, cortex-m4, pil "
                                                              "(default host,cortex-m4)")
    p.add_argument("--port", help="serial port of the PIL target (with --targets pil)")
    add_pil_link_args(p)
    p.add_argument("--out", type=Path, metavar="FILE.json",
                   help="also write the JSON report (the format `annmpc budget --measured` reads)")
    p.add_argument("--json", action="store_true", help="print the JSON report")
    p.set_defaults(func=cmd_selftest)
    h = sub.add_parser("pil-host", help="serve the PIL target's host build on a new pseudo-terminal",
                       description="Compile annmpc_pil_target.c for this machine (byte I/O on stdin/stdout) and "
                                   "serve it on a new pty, whose name is printed: point `annmpc sil --pil` or "
                                   "`annmpc selftest --targets pil --port` at it. Ctrl-C (exit 0) or SIGTERM (exit "
                                   "143) stops it and removes its build folder.")
    add_firmware_arg(h)
    h.set_defaults(func=cmd_pil_host)

