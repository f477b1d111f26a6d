import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT.parent / "shared" / "reference"
PAPER_DATASET = REFERENCE / "ann-mpc-dataset"


@pytest.fixture
def paper_dataset():
    if not (PAPER_DATASET / "Input_8Features").is_dir():
        pytest.skip(f"paper dataset not found at {PAPER_DATASET}")
    return PAPER_DATASET


def run_cli(*args, check=True, timeout=600):
    """Run the installed console script as a user would."""
    exe = Path(sys.executable).with_name("annmpc")
    cmd = [str(exe) if exe.exists() else sys.executable, *([] if exe.exists() else ["-m", "annmpc"]), *map(str, args)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    if check and p.returncode != 0:
        raise AssertionError(f"{cmd} failed ({p.returncode}):\n{p.stderr}")
    return p


def one_line_error(p, *needles):
    """A finished run_cli that failed as bad input must: exit status 2, one stderr line, no
    traceback, naming each of ``needles``; returns the line."""
    return one_line_error_rc(p.returncode, p.stderr, *needles)


def cli_in_process(capsys, *args):
    """The CLI called in this process, as a user calls it: (exit status, stdout, stderr)."""
    from annmpc.cli import main
    try:
        rc = main([str(a) for a in args])
    except SystemExit as e:          # argparse errors
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def main_in_process(capsys, *args):
    """:func:`cli_in_process` for a call whose stdout does not matter: (exit status, stderr)."""
    rc, _out, err = cli_in_process(capsys, *args)
    return rc, err


def one_line_error_rc(rc, err, *needles):
    """:func:`one_line_error` for an in-process call's (exit status, stderr)."""
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]
