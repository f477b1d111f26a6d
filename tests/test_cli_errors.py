"""Bad input across commands: one line on stderr, exit status 2, before any work (nothing built,
trained or written), and a parser that imports nothing heavy."""
import subprocess
import sys

import pytest

from annmpc.errors import ConfigError
from annmpc.physics.params import SystemParams
from conftest import ROOT, run_cli


def _one_line_error(p, *needles):
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_firmware_refuses_an_unphysical_sampling_period(tmp_path):
    out, cache = tmp_path / "fw", tmp_path / "cache"
    p = run_cli("firmware", "--Ts", "1e-12", "--out", out, "--cache", cache, check=False)
    _one_line_error(p, "Ts = 1 ps", "[1 us, 1 ms]")
    assert not out.exists() and not cache.exists()          # no dataset, no model, no C


@pytest.mark.parametrize("kw,needle", [(dict(Ts=1e-12), "Ts"), (dict(Ts=5e-3), "Ts"), (dict(L=1e-9), "L"),
                                       (dict(L=3.0), "L"), (dict(C=1e-12), "C"), (dict(C=1.0), "C")])
def test_plant_ranges_name_the_range(kw, needle):
    with pytest.raises(ConfigError, match=rf"^{needle} = .* is outside the accepted range \["):
        SystemParams(**kw)


def test_plant_range_edges_are_accepted():
    SystemParams(Ts=1e-6, L=1e-6, C=1e-8, f=50.0)
    SystemParams(Ts=1e-3, L=1.0, C=0.1, f=50.0)


def test_reproduce_rejects_bad_workers_before_building_anything(tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out"
    p = run_cli("reproduce", "--cases", "S1", "--workers", "-3", "--cache", cache, "--out", out, check=False)
    _one_line_error(p, "--workers", "1..64", "-3")
    assert not cache.exists() and not out.exists()


@pytest.mark.parametrize("content", [None, b"root:x:0:0:root:/root:/bin/bash\n", b"PK\x03\x04 not really a zip"])
def test_train_says_what_a_dataset_is(tmp_path, content):
    path = tmp_path / "data.npz"
    src = "/etc/passwd" if content is None else path
    if content is not None:
        path.write_bytes(content)
    out = tmp_path / "model.json"
    p = run_cli("train", "--dataset", src, "--out", out, check=False)
    _one_line_error(p, "annmpc dataset")
    assert "pickle" not in p.stderr and not out.exists()


def test_building_the_parser_imports_no_numpy():
    code = ("import sys; from annmpc.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('numpy', 'scipy', 'torch', 'jinja2', 'cffi', 'matplotlib') if m in sys.modules))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert p.stdout.strip() == "[]", p.stdout


@pytest.mark.parametrize("cmd", ["dataset", "train", "firmware", "reproduce", "sweep", "sil", "budget"])
def test_every_command_has_help(cmd):
    p = run_cli(cmd, "--help")
    assert "usage:" in p.stdout and len(p.stdout) > 300


def test_the_command_map_matches_what_the_modules_register():
    """`main` builds only the module of the command on the line (start-up); the map it uses must
    name every command, each with the module that really registers it."""
    import importlib

    from annmpc import cli
    found = {}
    for mod in cli.COMMAND_MODULES:
        p = cli.Parser(prog="x")
        sub = p.add_subparsers(dest="command")
        importlib.import_module(f"annmpc.cli.{mod}").register(sub)
        found.update({name: mod for name in sub.choices})
    assert found == cli.COMMAND_MODULE
    full = cli.build_parser()._subparsers._group_actions[0].choices
    assert set(full) == set(found)
    for name, mod in found.items():        # the partial parser holds the command, with the same options
        part = cli.build_parser(name)._subparsers._group_actions[0].choices
        assert name in part and set(part) <= {n for n, m in found.items() if m == mod}
        assert part[name].format_help() == full[name].format_help()


@pytest.mark.parametrize("given, expect", [(None, "1"), ("3", "3")])
def test_commands_default_blas_to_one_thread(given, expect):
    """The commands set OPENBLAS_NUM_THREADS=1 before numpy loads (tiny matrices; a thread pool
    only oversubscribes the dataset's workers), unless the user set it."""
    import os
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    code = ("import os, sys\nfrom annmpc.cli import main\n"
            "try:\n    main(['--version'])\nexcept SystemExit:\n    pass\n"
            "print('numpy' in sys.modules, os.environ['OPENBLAS_NUM_THREADS'])\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, check=True)
    assert p.stdout.split()[-2:] == ["False", expect], p.stdout
