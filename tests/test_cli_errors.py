"""Bad input across commands: one line on stderr, exit status 2, before any work (nothing built,
trained or written), and a parser that imports nothing heavy."""
import subprocess
import sys

import pytest

from annmpc.errors import ConfigError
from annmpc.physics.params import SystemParams
from conftest import ROOT, one_line_error, run_cli





def test_firmware_refuses_an_unphysical_sampling_period(tmp_path):
    out, cache = tmp_path / "fw", tmp_path / "cache"
    p = run_cli("firmware", "--Ts", "1e-12", "--out", out, "--cache", cache, check=False)
    one_line_error(p, "Ts = 1 ps", "[1 us, 1 ms]")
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
    one_line_error(p, "--workers", "0..64", "-3")
    assert not cache.exists() and not out.exists()


@pytest.mark.parametrize("content", [None, b"root:x:0:0:root:/root:/bin/bash\n", b"PK\x03\x04 not really a zip"])
def test_train_says_what_a_dataset_is(tmp_path, content):
    path = tmp_path / "data.npz"
    src = "/etc/passwd" if content is None else path
    if content is not None:
        path.write_bytes(content)
    out = tmp_path / "model.json"
    p = run_cli("train", "--dataset", src, "--out", out, check=False)
    one_line_error(p, "annmpc dataset")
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


@pytest.mark.parametrize("args", [("simulate", "--vref", "0"), ("simulate", "--load", "open", "--vref", "0"),
                                  ("simulate", "--case", "S1", "--vref", "0")])
def test_a_zero_reference_is_refused_with_its_range(args, tmp_path):
    p = run_cli(*args, "--save", tmp_path / "x.npz", check=False)
    one_line_error(p, "Vref = 0 V", "(0 V, 100 kV]")
    assert not list(tmp_path.iterdir())


def test_firmware_checks_the_reference_and_the_declared_ranges_before_any_work(tmp_path):
    out, cache = tmp_path / "fw", tmp_path / "cache"
    for args, needles in ((["--profile", "hardware", "--vref", "0"], ("Vref = 0 V",)),
                          (["--i-range", "-1"], ("argument --i-range", "> 0 A", "'-1'")),
                          (["--v-range", "0"], ("argument --v-range", "> 0 V", "'0'")),
                          (["--v-range", "nan"], ("argument --v-range",)),
                          (["--v-range", "20k"], ("|v| range 20000 V", "Q16", "--v-range")),
                          (["--v-range", "10"], ("|v| range 10 V is below the longest inverter vector",)),
                          (["--Vdc", "30k", "--vref", "200"], ("|v| range 30000 V", "Q16")),
                          (["--margin", "0.2"], ("argument --margin", "[0.5, 100]")),
                          (["--margin", "lots"], ("argument --margin", "cannot read 'lots'"))):
        p = run_cli("firmware", *args, "--out", out, "--cache", cache, check=False)
        one_line_error(p, *needles)
    assert not out.exists() and not cache.exists()          # no dataset, no model, no C


def test_an_explicit_declared_range_is_never_replaced():
    from annmpc.codegen import mpc_gen
    from annmpc.control.mpc import MPCOptions
    P = SystemParams()
    ctx = mpc_gen.fixed_context(P, MPCOptions(), "x", v_range=400.0, i_range=40.0)
    assert (ctx["v_range"], ctx["i_range"]) == (400.0, 40.0)
    assert mpc_gen.fixed_context(P, MPCOptions(), "x")["v_range"] == mpc_gen.default_ranges(P)[0]
    for kw in (dict(v_range=0.0), dict(i_range=-1.0), dict(i_range=float("inf"))):
        with pytest.raises(ValueError, match="declared"):
            mpc_gen.fixed_context(P, MPCOptions(), "x", **kw)
    # below the longest inverter vector the MPC's own candidates saturate (agreement 19 % in SIL)
    with pytest.raises(ValueError, match="below the longest inverter vector 2/3 Vdc = 333.333 V"):
        mpc_gen.fixed_context(P, MPCOptions(), "x", v_range=300.0)


@pytest.mark.parametrize("args, needles", [
    (("--R", "25x"), ("argument --R", "cannot read '25x'", "ohm")),
    (("--Ts", "1e-3x"), ("argument --Ts", "cannot read '1e-3x'", "unit s")),
    (("--C", "40mH"), ("argument --C", "cannot read '40mH'", "unit F")),
    (("--Ts", "-25u"), ("Ts = -25 us", "[1 us, 1 ms]")),
    (("--L", "-3mH"), ("L = -3 mH",)),
    (("--Ts", "-1e-3"), ("Ts = -1 ms",)),
    (("--controler", "ann"), ("annmpc simulate: error: unrecognized arguments: --controler",
                              "(see annmpc simulate --help)")),
])
def test_simulate_reads_values_strictly_and_names_the_option(args, needles, tmp_path):
    p = run_cli("simulate", *args, "--save", tmp_path / "x.npz", check=False)
    one_line_error(p, *needles)
    assert not list(tmp_path.iterdir())


def test_values_with_a_unit_or_a_minus_sign_reach_every_command():
    from annmpc.cli import build_parser
    a = build_parser("sil").parse_args(["sil", "--model-L", "-3m", "--adc-v-fs", "1kV", "--t-end", "20ms"])
    assert (a.model_L, a.adc_v_fs, a.t_end) == (-3e-3, 1e3, pytest.approx(20e-3))
    a = build_parser("simulate").parse_args(["simulate", "--R", "10meg", "--C", "40uF", "--Ts", "25us",
                                             "--R-f", "-0.1", "--lambda-u", "-1k"])
    assert (a.R, a.C, a.Ts, a.R_f, a.lambda_u) == (10e6, pytest.approx(40e-6), pytest.approx(25e-6), -0.1, -1e3)


def test_sil_reports_a_negative_model_l_with_its_range(tmp_path):
    p = run_cli("sil", "--firmware", tmp_path, "--model-L", "-3m", check=False)
    one_line_error(p, "annmpc sil: error: --model-L must be in [1e-06, 1] H (the plant's range), got -0.003")


def test_sweep_mismatch_needs_monte_carlo(tmp_path):
    cond = tmp_path / "c.toml"
    cond.write_text('[[conditions]]\nname = "r10"\nt_end = 0.11\nload = { kind = "resistive", R = 10 }\n')
    out = tmp_path / "rows.json"
    for args, needles in ((["--mismatch-L", "0.2"], ("--monte-carlo N",)),
                          (["--mismatch-C", "0.1"], ("--monte-carlo N",)),
                          (["--monte-carlo", "3"], ("--monte-carlo 3 draws", "--mismatch-L and/or --mismatch-C")),
                          (["--monte-carlo", "2", "--mismatch-L", "-0.2"], ("argument --mismatch-L", "in [0, 2]")),
                          (["--monte-carlo", "2", "--mismatch-L", "50"], ("argument --mismatch-L", "in [0, 2]")),
                          (["--seed", "-1"], ("argument --seed",))):
        p = run_cli("sweep", "--conditions", cond, *args, "--out", out, check=False)
        one_line_error(p, *needles)
    assert not out.exists()


@pytest.mark.parametrize("text, needles", [
    ('params = { Vref = 0 }', ("condition 1 (a)", "Vref = 0 V", "(0 V, 100 kV]")),
    ('params = { Ts = "25q" }', ("params.Ts", "cannot read '25q'", "unit s")),
])
def test_sweep_condition_file_errors(tmp_path, text, needles):
    cond = tmp_path / "c.toml"
    cond.write_text(f'[[conditions]]\nname = "a"\nt_end = 0.11\n{text}\nload = {{ kind = "open" }}\n')
    p = run_cli("sweep", "--conditions", cond, "--out", tmp_path / "rows.json", check=False)
    one_line_error(p, *needles)
    assert not (tmp_path / "rows.json").exists()


@pytest.mark.parametrize("flag", ["--matlab", "--mat"])
def test_import_says_a_directory_is_a_directory(tmp_path, flag):
    out = tmp_path / "model.json"
    p = run_cli("import", flag, tmp_path, "--out", out, check=False)
    one_line_error(p, "is a directory")
    assert not out.exists()


def test_bench_checks_its_arguments_before_running(tmp_path):
    """`make bench` runs for minutes: a bad --out or --only is refused first."""
    import subprocess
    import sys
    for args, needle in ((["--out", tmp_path], "is a directory"), (["--only", "bench_nothing"], "unknown benchmark")):
        p = subprocess.run([sys.executable, "-m", "annmpc.bench", *map(str, args)], capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 2 and needle in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert " ..." not in p.stderr              # no benchmark started


def test_an_unknown_option_is_named_before_a_missing_required_one():
    """argparse checks required options first: `verify-expert --bogus` said --paper-dataset was
    missing; the unknown option is the user's real mistake. Abbreviations still work."""
    p = run_cli("verify-expert", "--bogus", check=False)
    one_line_error(p, "annmpc verify-expert: error: unrecognized arguments: --bogus")
    p = run_cli("simulate", "--contr", "mpc", "--t-end", "0.11", "--json")
    assert p.returncode == 0


def test_a_closed_stdout_ends_a_command_quietly():
    # `annmpc budget | head`: the reader leaves; no traceback, SIGPIPE's status (128 + 13)
    script = ("import os, sys\n"
              "r, w = os.pipe(); os.close(r); os.dup2(w, 1)\n"
              "import annmpc.cli as c\n"
              "c._main = lambda argv: print('x' * 200000, flush=True) or 0\n"
              "sys.exit(c.main([]))\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert p.returncode == 141 and p.stderr == "", p.stderr


@pytest.mark.parametrize("args, needles", [
    (("firmware", "--load", "open"), ("--load: the generated controllers do not depend on the load",)),
    (("firmware", "--case", "S1", "--R", "5", "--R-nl", "40"), ("--R, --R-nl: the generated controllers",)),
    (("simulate", "--save", ""), ("argument --save: an empty value",)),
    (("train", "--paper-dataset", "{tmp}", "--epochs", "0"), ("--epochs: must be an integer in 1..",)),
    (("budget", "--target", "{readme}"), ("a cost model is a .toml file or the name of a shipped one (f28335)",)),
    (("budget", "--target", "f2833"), ("--target f2833: a cost model is a .toml file",)),
    (("sil", "--model-L", "1n"), ("--model-L must be in [1e-06, 1] H",)),
])
def test_options_that_would_be_ignored_or_misread_are_refused(tmp_path, args, needles):
    out = tmp_path / "out"
    where = {"tmp": tmp_path, "readme": ROOT / "README.md"}
    extra = ("--out", out) if args[0] in ("firmware", "budget") else ()
    p = run_cli(*(a.format(**where) for a in args), *extra, check=False)
    one_line_error(p, *needles)
    assert not out.exists()
    assert "--load" not in run_cli("firmware", "--help").stdout      # not offered where it does nothing


def test_a_corrupt_manifest_says_where_and_how_to_regenerate(tmp_path):
    (tmp_path / "manifest.json").write_text('{"schema": "annmpc.manifest/1", "bad')
    for cmd in (("budget", "--firmware", tmp_path, "--out", tmp_path / "b"), ("selftest", "--firmware", tmp_path)):
        p = run_cli(*cmd, check=False)
        one_line_error(p, f"{tmp_path / 'manifest.json'} is not valid JSON (line 1, column",
                        f"regenerate with `annmpc firmware --out {tmp_path}` (with the options")


@pytest.mark.parametrize("args", [("reproduce", "--out=", "--cases", "S1"), ("firmware", "--cache", ""),
                                  ("budget", "--out=")])
def test_an_empty_path_is_refused_not_read_as_the_current_folder(tmp_path, args):
    code = f"import sys; from annmpc.cli import main; sys.exit(main({list(args)!r}))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    one_line_error(p, "an empty value")
    assert not list(tmp_path.iterdir())                     # nothing written where it ran


def test_budget_default_target_works_beside_a_folder_of_its_name(tmp_path):
    from annmpc.report.budget import load_target, target_path
    (tmp_path / "f28335").mkdir()                          # e.g. a CCS project named after the board
    import os
    here = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert target_path("f28335").name == "f28335.toml" and load_target()["target"]["clock_hz"] == 150e6
    finally:
        os.chdir(here)


def test_python_dash_m_annmpc_is_the_console_script():
    """`python -m annmpc` (no console script on PATH, e.g. a PYTHONPATH checkout) runs the same
    command line: same output, same exit status, same one-line errors."""
    script = run_cli("--version")
    p = subprocess.run([sys.executable, "-m", "annmpc", "--version"], capture_output=True, text=True, cwd=ROOT)
    assert (p.returncode, p.stdout) == (script.returncode, script.stdout) and script.stdout.strip()
    bad = subprocess.run([sys.executable, "-m", "annmpc", "train", "--epochs", "0"], capture_output=True,
                         text=True, cwd=ROOT)
    one_line_error(bad, "--epochs")


# ------------------------------------------------------------------ found by a review of bad input (Dec 2026)
def test_an_output_that_is_a_commands_input_is_refused_and_the_input_kept(tmp_path):
    """dataset's summary beside --out, export's --onnx, budget's output files: writing one over
    the file the command reads would destroy the input."""
    conds = tmp_path / "c.json"
    conds.write_text('{"conditions": []}')
    p = run_cli("dataset", "--conditions", conds, "--out", tmp_path / "c.npz", check=False)
    one_line_error(p, "the summary", "is the file --conditions reads")
    assert conds.read_text() == '{"conditions": []}'
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    one_line_error(run_cli("export", "--onnx", model, "--model", model, check=False), "is the file --model reads")
    assert model.read_bytes() == b"x"
    out = tmp_path / "b"
    out.mkdir()
    (out / "budget.json").write_text("{}")
    p = run_cli("budget", "--out", out, "--measured", out / "budget.json", check=False)
    one_line_error(p, "budget.json is the file --measured reads")
    assert (out / "budget.json").read_text() == "{}"


@pytest.fixture(scope="module")
def small_firmware(tmp_path_factory):
    from gen_probe import porting_firmware
    return porting_firmware(tmp_path_factory.mktemp("fw") / "gen", steps=16)


@pytest.mark.parametrize("old, new, needles", [
    ("clock_hz = 150_000_000", "clock_hz = 1e-300", ("clock_hz", "from 1000 to 1e+11")),
    ("flash_fpu_speed_factor = 0.76", "flash_fpu_speed_factor = 1e-320", ("flash_fpu_speed_factor",)),
    ("[ops.f32_mac]\ncycles = [1, 2]", "[ops.f32_mac]\ncycles = [1e300, 1e308]", ("[ops.f32_mac] cycles", "<= 1e+06")),
    (None, None, ("not UTF-8",))])
def test_budget_refuses_a_cost_model_whose_estimates_would_overflow_and_keeps_its_outputs(
        small_firmware, tmp_path, old, new, needles):
    """Such numbers passed the check (positive, finite) and overflowed to inf in the estimates:
    budget.json was replaced, then the report crashed on it (a traceback, report.md stale)."""
    from annmpc.report.budget import target_path
    text = target_path("f28335").read_text(encoding="utf-8")
    target = tmp_path / "t.toml"
    if old is None:
        target.write_bytes(b"\xff\xfe" + text.encode("utf-16-le"))
    else:
        assert old in text
        target.write_text(text.replace(old, new, 1), encoding="utf-8")
    out = tmp_path / "b"
    out.mkdir()
    for name in ("budget.json", "report.md"):
        (out / name).write_text("previous")
    p = run_cli("budget", "--firmware", small_firmware, "--target", target, "--out", out, check=False)
    one_line_error(p, str(target), *needles)
    assert all((out / n).read_text() == "previous" for n in ("budget.json", "report.md"))


def _measured_rows(firmware):
    from annmpc.verify.cbuild import read_manifest
    return [{"controller": c["name"], "target": "f28335", "unit": "cycles", "steps": 16, "mismatches": 0,
             "per_step": {"min": 100, "mean": 150.0, "max": 200}} for c in read_manifest(firmware)["controllers"]]


@pytest.mark.parametrize("change, needles", [
    (lambda rows: rows[0]["per_step"].update(min=0, mean=0, max=0), ("per_step.max is 0 cycles",)),
    (lambda rows: rows[0]["per_step"].update(mean=250.0), ("per_step.mean 250", "outside [min, max]")),
    (lambda rows: rows.append(dict(rows[0])), ("again", "one row per controller and target"))])
def test_budget_measured_rows_are_checked_for_what_a_measurement_can_be(small_firmware, tmp_path, change, needles):
    import json
    rows = _measured_rows(small_firmware)
    change(rows)
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"schema": "annmpc.selftest/1", "results": rows}))
    p = run_cli("budget", "--firmware", small_firmware, "--measured", f, "--out", tmp_path / "b", check=False)
    one_line_error(p, *needles)
    assert not (tmp_path / "b").exists()


def test_budget_accepts_a_sane_measurement(small_firmware, tmp_path):
    import json
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"schema": "annmpc.selftest/1", "results": _measured_rows(small_firmware)}))
    run_cli("budget", "--firmware", small_firmware, "--measured", f, "--out", tmp_path / "b")
    assert {"budget.json", "report.md", "budget.png"} <= {q.name for q in (tmp_path / "b").iterdir()}


@pytest.mark.parametrize("edit, needles", [
    (lambda m: m.update(controllers="x"), ("'controllers'", "edited by hand?", "regenerate with")),
    (lambda m: m["controllers"][0].update(debug=[]), ("controllers[0].debug",)),
    (lambda m: m.update(files=[]), ("'files'",))])
def test_a_manifest_of_another_shape_is_one_line_for_every_reader(small_firmware, tmp_path, edit, needles):
    import json
    import shutil
    d = tmp_path / "fw"
    shutil.copytree(small_firmware, d)
    m = json.loads((d / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))
    for cmd in (("selftest", "--firmware", d), ("sil", "--firmware", d, "--cases", "RL", "--t-end", "0.01"),
                ("budget", "--firmware", d, "--out", tmp_path / "b")):
        one_line_error(run_cli(*cmd, check=False), *needles)


def _model_file(tmp_path, edit):
    import json
    from gen_probe import random_model
    path = tmp_path / "model.json"
    random_model().save(path)
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))
    return path


def _hardware(d):
    d.update(profile="hardware", computation_delay=True, expert={"kind": "fsmpc", "delay_comp": True},
             plant={"Ts": 3e-5, "L": 2e-3, "C": 4e-5, "Vdc": 500.0, "f": 50.0, "Vref": 200.0})


@pytest.mark.parametrize("edit, needles", [
    (lambda d: d.update(features=8), ("features must be a list",)),
    (lambda d: d["scaling"].update(y_min="abc"), ("scaling y_min",)),
    (lambda d: d["scaling"].update(y_min=-1e300, y_max=1e300), ("scaling y_min", "+-1e+06")),
    (lambda d: d.update(computation_delay="false"), ("computation_delay must be true or false",)),
    (lambda d: (_hardware(d), d.update(plant="x")), ("plant must be an object",)),
    (lambda d: (_hardware(d), d["plant"].pop("L")), ("plant L must be a positive number",)),
    (lambda d: (_hardware(d), d["plant"].update(Vref="abc")), ("plant Vref",)),
    (lambda d: (_hardware(d), d.update(expert="x")), ("expert must be an object",)),
    (lambda d: (_hardware(d), d.update(expert={"delay_comp": "yes"})), ("delay_comp must be true or false",)),
    (lambda d: (_hardware(d), d.update(plant=None)), ("a hardware network declares its plant",)),
    (lambda d: (_hardware(d), d.update(expert={"delay_comp": False})), ("a hardware network declares",)),
    (lambda d: d["scaling"].update(x_min=[-1.7e308] * 8, x_max=[1.7e308] * 8), ("overflows",)),
    (lambda d: d["weights"]["layers"][0].update(b=["1.0"] * len(d["weights"]["layers"][0]["b"])),
     ("b is not a numeric array",)),
    (lambda d: d["scaling"].update(x_min=[True] * 8), ("x_min is not a numeric array",))])
def test_a_model_file_with_fields_of_another_type_is_one_line(tmp_path, edit, needles):
    path = _model_file(tmp_path, edit)
    for cmd in (("simulate", "--controller", "ann", "--model", path, "--t-end", "0.001"),
                ("export", "--onnx", tmp_path / "m.onnx", "--model", path)):
        one_line_error(run_cli(*cmd, check=False), str(path), *needles)
    assert not (tmp_path / "m.onnx").exists()


def test_firmware_reads_a_model_files_free_form_metadata_before_replacing_the_folder(tmp_path):
    """Metadata annmpc did not write in its own shape (training: "x", rounds: "x") counts as
    absent: it used to crash after the output folder had been replaced."""
    path = _model_file(tmp_path, lambda d: d.update(training="x", hardware={"rounds": "x"}))
    out = tmp_path / "fw"
    p = run_cli("firmware", "--model", path, "--out", out, "--golden-steps", "10", check=False)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "test accuracy" not in p.stdout and (out / "manifest.json").is_file()


def test_firmware_says_a_network_without_a_hidden_layer_cannot_be_generated(tmp_path):
    def linear(d):
        d["architecture"].update(layers=[7], activations=["linear"])
        d["weights"]["layers"] = [d["weights"]["layers"][-1]]
        d["weights"]["layers"][0]["W"] = [[0.1] * 8 for _ in range(7)]
    path = _model_file(tmp_path, linear)
    out = tmp_path / "fw"
    one_line_error(run_cli("firmware", "--model", path, "--out", out, check=False), "no hidden layer")
    assert not out.exists()


@pytest.mark.parametrize("key, value, needles", [("num_layers", [[2.0, 2.0]], ("num_layers", "one whole number")),
                                                 ("num_layers", [[float("nan")]], ("num_layers",)),
                                                 ("x1_xrows", [[8.5]], ("x1_xrows", "1 to 1024"))])
def test_import_mat_counts_are_whole_numbers(tmp_path, key, value, needles):
    import numpy as np
    from matlab_writer import random_spec, write_mat
    src = tmp_path / "net.mat"
    write_mat(src, random_spec(), **{key: np.array(value)})
    out = tmp_path / "model.json"
    one_line_error(run_cli("import", "--mat", src, "--out", out, check=False), *needles)
    assert not out.exists()


def test_reproduce_refuses_figures_of_cases_it_does_not_run(tmp_path):
    p = run_cli("reproduce", "--figures", "S2", "--cases", "S1", "--out", tmp_path / "r", "--cache", tmp_path / "c",
                check=False)
    one_line_error(p, "--figures S2", "not among the cases run")
    assert not (tmp_path / "r").exists()


def test_export_says_a_directory_is_a_directory(tmp_path):
    one_line_error(run_cli("export", "--onnx", tmp_path / "m.onnx", "--model", tmp_path, check=False),
                    "is a directory", "model.json file")


@pytest.mark.parametrize("args, needles", [
    (("--horizon", "2"), ("--horizon:", "hardware network's own expert (horizon 1")),
    (("--lambda-u", "5", "--measured-io"), ("--measured-io, --lambda-u", "drop them")),
    (("--seed", "3"), ("--seed", "as trained"))])
def test_firmware_refuses_options_a_given_hardware_network_would_override(tmp_path, args, needles):
    """A hardware network's firmware FS-MPC is its own expert and the network is as trained: an
    FS-MPC option that contradicts the expert, or a training seed, used to be dropped silently."""
    path = _model_file(tmp_path, _hardware)
    out = tmp_path / "fw"
    one_line_error(run_cli("firmware", "--model", path, *args, "--out", out, check=False), *needles)
    assert not out.exists()


@pytest.mark.parametrize("cmd", [("sil",), ("selftest",), ("pil-host",), ("budget", "--out", "{tmp}/b"),
                                 ("simulate",), ("export", "--onnx", "{tmp}/m.onnx")])
def test_firmware_given_a_file_is_one_line(tmp_path, cmd):
    """Every command that reads a generated folder refuses a file in one line (selftest and
    pil-host raised NotADirectoryError; sil and budget told the user to generate into the file)."""
    f = tmp_path / "model.json"
    f.write_text("{}")
    p = run_cli(*(c.format(tmp=tmp_path) for c in cmd), "--firmware", f, check=False)
    one_line_error(p, f"{f} is a file: a generated firmware folder is wanted")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["model.json"]


@pytest.mark.parametrize("cmd", [("sil", "--baud", "9600"), ("sil", "--pil-timeout", "3"),
                                 ("selftest", "--targets", "host", "--baud", "9600")])
def test_link_options_without_a_pil_link_are_refused(cmd, tmp_path):
    # a folder that does not exist: were the option not refused first, the error would name it
    one_line_error(run_cli(*cmd, "--firmware", tmp_path / "none", check=False), "to a PIL link only")
