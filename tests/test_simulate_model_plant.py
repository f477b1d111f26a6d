"""`annmpc simulate` with a network that declares its plant (the hardware profile): the plant and
the computation delay come from the model unless an option gives them, an option that contradicts
the network is refused in one line; `--firmware DIR` runs (and `export --firmware DIR` exports) the
network the folder carries; `--case` takes the case names `sil --cases` does (RL)."""
import hashlib
import json
import shutil

import pytest

from conftest import one_line_error, run_cli
from gen_probe import porting_firmware, random_model

# a plant unlike SystemParams()'s defaults (30 us, 2 mH, 40 uF, 500 V, 200 V): a value not taken
# from the model shows as the default
PLANT = {"Ts": 28e-6, "L": 3e-3, "C": 45e-6, "Vdc": 510.0, "Vref": 220.0, "f": 50.0}
SHORT = ("--t-end", "0.04", "--thd-start", "0")        # 2 cycles from t = 0: ~1,400 steps


def _hardware_model(seed=5):
    m = random_model(seed)
    m.rotation = "positive"
    m.profile, m.computation_delay, m.plant = "hardware", True, dict(PLANT)
    m.expert = {"kind": "fsmpc", "delay_comp": True, "horizon": 1}
    return m.check()


@pytest.fixture(scope="module")
def hw_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("hw") / "hw.json"
    _hardware_model().save(path)
    return path


@pytest.fixture(scope="module")
def hw_firmware(tmp_path_factory, hw_model):
    """A folder as `annmpc firmware --model hw.json` writes it: the network copied in as model.json."""
    from annmpc.physics.params import SystemParams
    from annmpc.verify.golden import generate_firmware
    from annmpc.control.ann import load_model
    d = tmp_path_factory.mktemp("fw") / "gen"
    generate_firmware(load_model(hw_model), SystemParams(**PLANT), d,
                      model_sha256=hashlib.sha256(hw_model.read_bytes()).hexdigest(), model_path=hw_model, steps=16)
    assert (d / "model.json").read_bytes() == hw_model.read_bytes()
    return d


def _sim(*args):
    p = run_cli("simulate", *args, "--json")
    assert p.stderr.strip() == "", p.stderr          # --json: no note on stderr either
    return json.loads(p.stdout)





# ---------------------------------------------------------------- the plant from the model
def test_a_hardware_network_gives_the_run_its_plant_and_delay(hw_model):
    out = _sim("--model", hw_model, *SHORT)            # no --controller ann: --model chooses it
    assert out["controller"]["name"] == "ann" and out["controller"]["profile"] == "hardware"
    for k, v in PLANT.items():
        assert out["params"][k] == pytest.approx(v, rel=1e-12), k
        assert out["from_model"][k] == pytest.approx(v, rel=1e-12), k
    assert out["computation_delay"] is True and out["from_model"]["computation_delay"] is True
    assert out["samples"] == round(0.04 / PLANT["Ts"])


def test_without_json_one_stderr_line_says_what_was_taken(hw_model):
    p = run_cli("simulate", "--model", hw_model, *SHORT)
    notes = [ln for ln in p.stderr.splitlines() if ln.startswith("simulate:")]
    assert len(notes) == 1, p.stderr
    for text in (str(hw_model), "Ts = 28 us", "L = 3 mH", "C = 45 uF", "Vdc = 510 V", "Vref = 220 V", "f = 50 Hz",
                 "--computation-delay"):
        assert text in notes[0], notes[0]
    assert "Ts = 28 us, L = 3 mH, C = 45 uF, Vdc = 510 V, Vref = 220 V" in p.stdout


def test_an_explicit_option_wins_where_the_network_allows_it(hw_model):
    out = _sim("--model", hw_model, "--vref", "150", "--Ts", "28u", "--computation-delay", *SHORT)
    assert out["params"]["Vref"] == 150.0 and out["params"]["Ts"] == pytest.approx(28e-6)
    assert "Vref" not in out["from_model"] and "Ts" not in out["from_model"]
    assert "computation_delay" not in out["from_model"] and out["computation_delay"] is True
    assert out["params"]["L"] == pytest.approx(3e-3)


@pytest.mark.parametrize("args, needles", [
    (("--Ts", "25u"), ("trained for Ts = 28 us, not 25 us",)),
    (("--L", "2m"), ("trained for L = 3 mH, not 2 mH",)),
    # names the option given, not a consequence of it (the rated 220 V above 2/3 x 250 V)
    (("--Vdc", "250"), ("trained for Vdc = 510 V, not 250 V",)),
    (("--vref", "300"), ("Vref = 300 V is above the rated 220 V",)),
    (("--case", "S1"), ("trained for Ts = 28 us, --case S1 is at 25 us", "--load resistive --R 10 instead of --case")),
    (("--case", "RL"), ("--case RL is at 30 us", "--load rl --R 100 --L-load 10m")),
])
def test_an_option_that_contradicts_the_network_is_refused(hw_model, tmp_path, args, needles):
    p = run_cli("simulate", "--model", hw_model, *args, *SHORT, "--save", tmp_path / "w.npz", check=False)
    one_line_error(p, str(hw_model), *needles)
    assert not list(tmp_path.iterdir())


def test_the_paper_network_runs_as_before(tmp_path):
    """No declared plant, trained for decisions applied at once: nothing is taken, the defaults
    are SystemParams()'s, --computation-delay stays the user's choice."""
    from annmpc.physics.params import SystemParams
    path = tmp_path / "paper.json"
    random_model(1).save(path)
    out = _sim("--controller", "ann", "--model", path, *SHORT)
    assert out["from_model"] == {} and out["computation_delay"] is False
    assert out["params"] == {**SystemParams().to_dict(), "rotation": "paper"}     # the network's rotation, as before
    assert _sim("--model", path, "--computation-delay", *SHORT)["computation_delay"] is True
    p = run_cli("simulate", "--model", path, *SHORT)
    assert "simulate:" not in p.stderr, p.stderr


# ---------------------------------------------------------------- --firmware DIR
def test_firmware_runs_the_network_the_folder_carries(hw_firmware, hw_model):
    out = _sim("--firmware", hw_firmware, *SHORT)
    ref = _sim("--model", hw_firmware / "model.json", *SHORT)
    assert out["controller"]["firmware"] == str(hw_firmware)
    assert out["controller"]["model"] == str(hw_firmware / "model.json")
    assert out["params"]["Ts"] == pytest.approx(PLANT["Ts"]) and out["computation_delay"] is True
    for k in ("params", "from_model", "thd_percent", "f_sw_avg_Hz", "samples"):
        assert out[k] == ref[k], k


def test_firmware_without_its_network_names_the_command_that_regenerates_it(tmp_path):
    """A folder generated before folders carried their network: the model its manifest names is
    used while it exists (as sil and budget do), and its absence is a one-line error."""
    old = porting_firmware(tmp_path / "old", steps=16)        # the manifest names a model outside the folder
    assert not (old / "model.json").exists()
    ok = run_cli("simulate", "--firmware", old, "--t-end", "0.04", "--thd-start", "0", "--json")
    assert json.loads(ok.stdout)["controller"]["model"] == str(old.with_suffix(".model.json"))
    old.with_suffix(".model.json").unlink()
    p = run_cli("simulate", "--firmware", old, "--save", tmp_path / "w.npz", check=False)
    one_line_error(p, "--firmware: the model", "is missing", f"`annmpc firmware --out {old}`")
    assert not (tmp_path / "w.npz").exists()


def test_firmware_whose_model_json_was_replaced_is_refused(tmp_path, hw_firmware):
    d = tmp_path / "gen"
    shutil.copytree(hw_firmware, d)
    random_model(9).save(d / "model.json")
    one_line_error(run_cli("simulate", "--firmware", d, check=False), "is not the model", "was generated from "
                    "(sha256 differs)", "restore it, pass the right --model, or generate a new folder")


@pytest.mark.parametrize("args, needles", [
    (("--firmware", "{fw}", "--model", "{fw}/model.json"), ("--model and --firmware exclude each other",)),
    (("--firmware", "{fw}", "--controller", "mpc"), ("--firmware applies to --controller ann only",)),
    (("--firmware", "{tmp}/none"), ("--firmware: no manifest.json in", "`annmpc firmware --out")),
    (("--firmware", "{fw}/model.json"), ("is a file: a generated firmware folder is wanted",)),
    (("--controller", "ann"), ("needs --model model.json", "or --firmware DIR")),
])
def test_firmware_bad_input(hw_firmware, tmp_path, args, needles):
    where = {"fw": hw_firmware, "tmp": tmp_path}
    p = run_cli("simulate", *(a.format(**where) for a in args), "--save", tmp_path / "w.npz", check=False)
    one_line_error(p, *needles)
    assert not list(tmp_path.iterdir())


def test_export_reads_the_firmware_network(hw_firmware, tmp_path):
    pytest.importorskip("onnx", reason="onnx not installed (pip install 'annmpc[onnx]')")
    a, b = tmp_path / "fw.onnx", tmp_path / "model.onnx"
    run_cli("export", "--onnx", a, "--firmware", hw_firmware)
    run_cli("export", "--onnx", b, "--model", hw_firmware / "model.json")
    assert a.read_bytes() == b.read_bytes() and a.stat().st_size > 1000


def test_export_takes_exactly_one_network(hw_firmware, tmp_path):
    out = tmp_path / "m.onnx"
    for args, needles in ((("--firmware", hw_firmware, "--model", hw_firmware / "model.json"), ("not both",)),
                          ((), ("--model model.json or --firmware DIR", "give one")),
                          (("--firmware", tmp_path / "none"), ("--firmware: no manifest.json in",)),
                          (("--model", hw_firmware), ("is a directory", "--firmware DIR"))):
        one_line_error(run_cli("export", "--onnx", out, *args, check=False), *needles)
    old = porting_firmware(tmp_path / "old", steps=16)
    old.with_suffix(".model.json").unlink()                # an old folder whose named model is gone
    one_line_error(run_cli("export", "--onnx", out, "--firmware", old, check=False), "is missing",
                    "`annmpc firmware --out")
    assert not out.exists()


# ---------------------------------------------------------------- --case: the names sil takes
@pytest.mark.parametrize("name", ["RL", "rl"])
def test_case_rl_is_the_rl_case_sil_runs(name):
    from annmpc.physics.loads import load_to_dict
    from annmpc.verify.cases import get_case
    out = _sim("--case", name, "--t-end", "0.11")
    assert out["case"] == "RL"
    assert out["load"] == load_to_dict(get_case("RL").load)
    assert out["load"]["R"] == 100.0 and out["load"]["L_load"] == pytest.approx(10e-3)
    assert abs(out["v1_peak_V"] - out["params"]["Vref"]) < 0.05 * out["params"]["Vref"]


def test_an_unknown_case_lists_every_name(tmp_path):
    p = run_cli("simulate", "--case", "RL2", "--save", tmp_path / "w.npz", check=False)
    one_line_error(p, "--case: unknown case 'RL2'", "S1..S50", "T1..T70", "RL")
    assert not list(tmp_path.iterdir())
    assert "RL (100 ohm + 10 mH" in run_cli("simulate", "--help").stdout


def test_a_partly_declared_plant_is_checked_once_with_the_options(tmp_path):
    """A network whose plant names no Vref (control.ann allows it), for Vdc = 250 V: the default
    Vref (200 V) alone would exceed 2/3 Vdc, the run with --vref 150 does not."""
    m = _hardware_model()
    m.plant = {k: v for k, v in {**PLANT, "Vdc": 250.0}.items() if k != "Vref"}
    path = tmp_path / "part.json"
    m.check().save(path)
    out = _sim("--model", path, "--vref", "150", *SHORT)
    assert out["params"]["Vdc"] == 250.0 and out["params"]["Vref"] == 150.0
    assert "Vref" not in out["from_model"] and out["from_model"]["Vdc"] == 250.0


def test_firmware_of_a_network_that_runs_anywhere_runs_on_the_folders_plant(tmp_path):
    """The paper profile's network declares no plant: --firmware DIR runs it on the plant the
    folder was generated for (as sil does), an option still wins."""
    from annmpc.physics.params import SystemParams
    d = porting_firmware(tmp_path / "paper", params=SystemParams(**PLANT), steps=16)
    out = _sim("--firmware", d, *SHORT)
    for k, v in PLANT.items():
        assert out["params"][k] == pytest.approx(v), k
    assert out["from_model"]["Ts"] == pytest.approx(PLANT["Ts"]) and "computation_delay" not in out["from_model"]
    out = _sim("--firmware", d, "--Ts", "25u", *SHORT)
    assert out["params"]["Ts"] == pytest.approx(25e-6) and "Ts" not in out["from_model"]
    p = run_cli("simulate", "--firmware", d, *SHORT)
    assert f"simulate: as the firmware {d} was generated: Ts = 28 us" in p.stderr and "(rated)" not in p.stderr


@pytest.mark.parametrize("args, needles", [
    (("--horizon", "3"), ("--horizon: FS-MPC option applies to --controller mpc only",)),
    (("--delay-comp", "--lambda-u", "10"), ("--delay-comp, --lambda-u: FS-MPC options apply",)),
    (("--t-end", "0.05"), ("shorter than the THD window",)),     # the 'as trained' note not printed first
])
def test_ann_run_refusals_are_one_line(hw_model, tmp_path, args, needles):
    p = run_cli("simulate", "--model", hw_model, *args, "--save", tmp_path / "w.npz", check=False)
    one_line_error(p, *needles)
    assert not list(tmp_path.iterdir())


def test_a_declared_filter_resistance_is_compared_too(tmp_path):
    """R_f (0 for annmpc's trained networks) is part of the plant a network declares: another
    --R-f is refused, a plant that does not declare it accepts any."""
    m = _hardware_model()
    m.plant = {**PLANT, "R_f": 0.0}
    path = tmp_path / "rf.json"
    m.check().save(path)
    one_line_error(run_cli("simulate", "--model", path, "--R-f", "0.1", *SHORT, check=False),
                   "trained for R_f = 0 ohm, not 100 mohm")
    assert _sim("--model", path, *SHORT)["params"]["R_f"] == 0.0
    m.plant = dict(PLANT)
    m.check().save(path)
    assert _sim("--model", path, "--R-f", "0.1", *SHORT)["params"]["R_f"] == pytest.approx(0.1)


def test_a_case_whose_load_is_replaced_says_so():
    out = _sim("--case", "RL", "--load", "resistive", "--t-end", "0.11")
    assert out["case"] == "RL" and out["case_load_replaced"] is True and out["load"]["kind"] == "resistive"
    p = run_cli("simulate", "--case", "RL", "--load", "resistive", "--t-end", "0.11")
    assert p.stdout.startswith("mpc: RL's plant, R = 100 ohm;"), p.stdout
    assert _sim("--case", "RL", "--t-end", "0.11")["case_load_replaced"] is False


def test_firmware_names_a_vref_below_the_rated_one():
    from types import SimpleNamespace

    from annmpc.cli.firmware import _rated
    m = _hardware_model()
    assert _rated(m, SimpleNamespace(Vref=220.0)) == " (rated)"
    assert _rated(m, SimpleNamespace(Vref=150.0)) == " (rated 220 V)"
    m.plant = {k: v for k, v in PLANT.items() if k != "Vref"}
    assert _rated(m, SimpleNamespace(Vref=150.0)) == ""
