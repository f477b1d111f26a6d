"""annmpc budget --measured: measurements in the self-test's format beside the cost model."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from annmpc.report import budget, measured  # noqa: E402
from annmpc.verify.cbuild import read_manifest  # noqa: E402
from conftest import run_cli  # noqa: E402
from gen_probe import porting_firmware  # noqa: E402


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    return porting_firmware(tmp_path_factory.mktemp("meas") / "gen", steps=20)


def _report(fw, rows):
    """A self-test report as `annmpc selftest --targets pil` writes it for a board (the cycle
    numbers are made-up measurements: the input of the test, not its expected output)."""
    return {"schema": "annmpc.selftest/1", "firmware_sha256": read_manifest(fw)["firmware_sha256"],
            "results": [{"controller": c, "target": t, "unit": u, "steps": 20, "mismatches": 0,
                         "per_step": {"min": v - 10, "mean": v - 5.0, "max": v}} for c, t, u, v in rows]}


def test_merge_puts_measurements_beside_estimates(fw):
    data = budget.collect(fw, measure=False, m4=False)
    rep = _report(fw, [("annmpc_mpc_q32", "f28335", "cycles", 700), ("annmpc_ann_f32", "host", "ns", 150),
                       ("annmpc_ann_q16", "f28335", "cycles", 1500)])
    measured.merge_measured(data, rep, "x.json", read_manifest(fw)["firmware_sha256"])
    rows = {r["name"]: r for r in data["controllers"] if r["variant"] == "default"}
    m = rows["annmpc_mpc_q32"]["measured"]
    step = rows["annmpc_mpc_q32"]["estimate"]["step"]
    assert m["cycles_max"] == 700 and m["error_percent"]["worst"] == pytest.approx(100 * (step["worst"] - 700) / 700)
    assert m["within_best_worst"] == (step["best"] <= 700 <= step["worst"])
    assert "measured" in rows["annmpc_ann_q16"] and "measured" not in rows["annmpc_ann_f32"]
    assert data["measured"]["same_firmware"] is True and data["measured"]["compared"] == ["annmpc_mpc_q32",
                                                                                          "annmpc_ann_q16"]
    (other,) = data["measured"]["not_compared"]
    assert other["controller"] == "annmpc_ann_f32" and "host" in other["reason"]
    md = measured.measured_markdown(data)
    assert "Measured on the target" in md and "| annmpc_mpc_q32 | 700 |" in md


def test_cli_budget_measured(fw, tmp_path):
    f = tmp_path / "m.json"
    f.write_text(json.dumps(_report(fw, [("annmpc_mpc_q32", "f28335", "cycles", 640)])))
    out = tmp_path / "b"
    r = run_cli("budget", "--firmware", fw, "--out", out, "--no-m4", "--no-measure", "--measured", f)
    assert "measured     640 cycles max on f28335" in r.stdout
    data = json.loads((out / "budget.json").read_text())
    assert data["measured"]["compared"] == ["annmpc_mpc_q32"]
    assert "Measured on the target" in (out / "report.md").read_text()


@pytest.mark.parametrize("content,msg", [
    ("{not json", "not valid JSON"),
    ('{"schema": "other"}', "not a self-test report"),
    ('{"schema": "annmpc.selftest/1", "results": []}', "has no results"),
    ('{"schema": "annmpc.selftest/1", "results": [{"controller": "a", "target": "f28335", "unit": "cycles", '
     '"steps": -1, "mismatches": 0, "per_step": {"min": 1, "mean": 1, "max": 1}}]}', "'steps' must be"),
    ('{"schema": "annmpc.selftest/1", "results": [{"controller": "a", "target": "f28335", "unit": "furlongs", '
     '"steps": 1, "mismatches": 0, "per_step": {"min": 1, "mean": 1, "max": 1}}]}', "unknown unit"),
    ('{"schema": "annmpc.selftest/1", "results": [{"controller": "a", "target": "f28335", "unit": "cycles", '
     '"steps": 1, "mismatches": 0, "per_step": {"min": 9, "mean": 1, "max": 1}}]}', "min > per_step.max"),
    ('{"schema": "annmpc.selftest/1", "results": [{"controller": "a", "target": "f28335", "unit": "cycles", '
     '"steps": 1, "mismatches": 0, "per_step": {"min": 1, "max": 1.5}}]}', "per_step.max must be"),
    ('[1, 2]', "not a self-test report"),
])
def test_cli_budget_rejects_malformed_files(fw, tmp_path, content, msg):
    f = tmp_path / "bad.json"
    f.write_text(content)
    r = run_cli("budget", "--firmware", fw, "--out", tmp_path / "b", "--no-m4", "--no-measure", "--measured", f,
                check=False)
    assert r.returncode == 2 and msg in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "b").exists()                     # nothing written


def test_missing_measured_file(fw, tmp_path):
    r = run_cli("budget", "--firmware", fw, "--out", tmp_path / "b", "--no-m4", "--no-measure", "--measured",
                tmp_path / "nope.json", check=False)
    assert r.returncode == 2 and "not found" in r.stderr


def test_one_device_under_both_labels_is_compared_once(fw, tmp_path):
    """'f28335' (files before 25 Dec 2026) and 'pil:f28335' (selftest's PIL label since) name one
    device: a file holding both for one controller compares the first and lists the second."""
    f = tmp_path / "m.json"
    f.write_text(json.dumps(_report(fw, [("annmpc_mpc_q32", "f28335", "cycles", 640),
                                         ("annmpc_mpc_q32", "pil:f28335", "cycles", 650)])))
    data = budget.collect(fw, measure=False, m4=False)
    measured.merge_measured(data, measured.load_measured(f))
    assert data["measured"]["compared"] == ["annmpc_mpc_q32"]
    (second,) = data["measured"]["not_compared"]
    assert second["target"] == "pil:f28335" and "second measurement" in second["reason"]
    row = next(r for r in data["controllers"] if r["name"] == "annmpc_mpc_q32" and r["variant"] == "default")
    assert row["measured"]["cycles_max"] == 640
    assert measured.device("PIL:F28335") == "f28335" == measured.device("f28335")
