"""Bad input to ``annmpc dataset`` / ``train`` / ``verify-expert``: one-line errors, exit 2, nothing
written. A tiny synthetic copy of the published dataset's layout (70 x 5 columns) stands in for the
paper's files, so these run without them."""
import json

import numpy as np
import pytest

from annmpc.learn.dataset import Dataset
from annmpc.physics.conditions import training_conditions
from conftest import cli_in_process, one_line_error_rc

FEATURES8 = ("if_alpha", "if_beta", "vc_alpha", "vc_beta", "io_alpha", "io_beta", "vref_alpha", "vref_beta")


def _fake_paper_dataset(root, n=5, nan_at=None, target_nan_at=None):
    """The published layout: Input_8Features/Sample{i}.mat (Samples_8, 9 x n: 8 features, then t)
    and Targets-8inputs/TargetSample{i}.mat (Targets, 7 x n one-hot), i = 1..70."""
    from scipy.io import savemat
    (root / "Input_8Features").mkdir(parents=True)
    (root / "Targets-8inputs").mkdir()
    rng = np.random.default_rng(1)
    for i in range(1, 71):
        X = np.vstack([rng.normal(0, 100, (8, n)), np.arange(n) * 30e-6])
        Y = np.zeros((7, n))
        Y[rng.integers(0, 7, n), np.arange(n)] = 1.0
        if nan_at and nan_at[0] == i:
            X[nan_at[1], nan_at[2]] = np.nan
        if target_nan_at and target_nan_at[0] == i:
            Y[target_nan_at[1], target_nan_at[2]] = np.nan
        savemat(str(root / "Input_8Features" / f"Sample{i}.mat"), {"Samples_8": X})
        savemat(str(root / "Targets-8inputs" / f"TargetSample{i}.mat"), {"Targets": Y})
    return root


def test_a_clean_fake_paper_dataset_imports(tmp_path, capsys):
    """The control for the NaN tests: the same files without the NaN import and write."""
    d = _fake_paper_dataset(tmp_path / "paper")
    rc, out, err = cli_in_process(capsys, "dataset", "--paper-dataset", d, "--out", tmp_path / "p.npz", "--json")
    assert rc == 0, err
    assert json.loads(out)["samples"] == 350


@pytest.mark.parametrize("command", ["dataset", "train", "verify-expert"])
def test_a_nan_in_the_paper_files_is_one_line_naming_file_and_column(tmp_path, capsys, command):
    d = _fake_paper_dataset(tmp_path / "paper", nan_at=(8, 3, 2))
    args = {"dataset": ("--out", tmp_path / "p.npz"), "train": ("--out", tmp_path / "m.json", "--epochs", "2"),
            "verify-expert": ()}[command]
    rc, out, err = cli_in_process(capsys, command, "--paper-dataset", d, *args)
    one_line_error_rc(rc, err, "Sample8.mat", "column 2", "Samples_8(4, 3)", "non-finite")
    assert out == "" and sorted(p.name for p in tmp_path.iterdir()) == ["paper"]


def test_a_nan_in_the_targets_is_named_too(tmp_path, capsys):
    d = _fake_paper_dataset(tmp_path / "paper", target_nan_at=(70, 0, 4))
    rc, _, err = cli_in_process(capsys, "dataset", "--paper-dataset", d, "--out", tmp_path / "p.npz")
    one_line_error_rc(rc, err, "TargetSample70.mat", "column 4")
    assert not (tmp_path / "p.npz").exists()


def test_a_nan_in_a_copy_of_the_real_sample8_is_caught(paper_dataset, tmp_path):
    """The walkthrough's case: one NaN in a copy of the published Input_8Features/Sample8.mat."""
    import shutil

    from scipy.io import loadmat, savemat

    from annmpc.errors import ConfigError
    from annmpc.learn.paperdata import load_sample
    d = tmp_path / "paper"
    shutil.copytree(paper_dataset, d)
    X = loadmat(str(d / "Input_8Features" / "Sample8.mat"))["Samples_8"]
    X[5, 1234] = np.nan
    savemat(str(d / "Input_8Features" / "Sample8.mat"), {"Samples_8": X})
    load_sample(d, 7)
    with pytest.raises(ConfigError, match=r"Sample8\.mat.*column 1234 .*Samples_8\(6, 1235\)"):
        load_sample(d, 8)


@pytest.mark.parametrize("command", ["dataset", "train", "verify-expert"])
def test_a_missing_paper_dataset_does_not_exist(tmp_path, capsys, command):
    args = {"dataset": ("--out", tmp_path / "p.npz"), "train": ("--out", tmp_path / "m.json"),
            "verify-expert": ()}[command]
    rc, _, err = cli_in_process(capsys, command, "--paper-dataset", tmp_path / "nonexist", *args)
    one_line_error_rc(rc, err, "nonexist", "does not exist")
    assert "not the paper dataset" not in err and list(tmp_path.iterdir()) == []
    (tmp_path / "elsewhere").mkdir()            # a folder without the published layout
    rc, _, err = cli_in_process(capsys, command, "--paper-dataset", tmp_path / "elsewhere", *args)
    one_line_error_rc(rc, err, "is not the paper dataset", "Input_8Features")


def _tiny_dataset(path, n):
    conds = training_conditions(60)[:1]
    rng = np.random.default_rng(0)
    Dataset(rng.normal(size=(n, 8)), np.zeros(n, int), np.zeros(n, int), np.arange(n) * 30e-6, conds,
            FEATURES8, "annmpc").save(path)
    return path


@pytest.mark.parametrize("n", [3, 5])
def test_train_refuses_a_dataset_too_small_to_split(tmp_path, capsys, n):
    ds = _tiny_dataset(tmp_path / "d.npz", n)
    rc, out, err = cli_in_process(capsys, "train", "--dataset", ds, "--out", tmp_path / "m.json", "--epochs", "2")
    one_line_error_rc(rc, err, f"{n} samples", "need at least 6")
    assert out == "" and not (tmp_path / "m.json").exists()


def test_train_on_the_smallest_splittable_dataset_writes_valid_json(tmp_path, capsys):
    ds = _tiny_dataset(tmp_path / "d.npz", 6)
    rc, _, err = cli_in_process(capsys, "train", "--dataset", ds, "--out", tmp_path / "m.json", "--epochs", "2",
                       "--hidden", "3", "--json")
    assert rc == 0, err
    m = json.loads((tmp_path / "m.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in model.json"))
    assert m["training"]["metrics"]["split_counts"] == [4, 1, 1]


def test_train_refuses_to_overwrite_the_datasets_summary(tmp_path, capsys):
    conds = tmp_path / "one.json"
    conds.write_text(json.dumps([{"name": "x", "t_end": 0.0006, "load": {"kind": "open"}}]))
    rc, _, err = cli_in_process(capsys, "dataset", "--conditions", conds, "--out", tmp_path / "c.npz")
    assert rc == 0, err
    summary = (tmp_path / "c.json").read_text()
    for out in (tmp_path / "c.json", tmp_path / "." / "c.json"):
        rc, _, err = cli_in_process(capsys, "train", "--dataset", tmp_path / "c.npz", "--out", out, "--epochs", "2")
        one_line_error_rc(rc, err, "--out", "summary of --dataset")
        assert (tmp_path / "c.json").read_text() == summary
    (tmp_path / "c.json").unlink()          # the summary's path is refused even when the file is gone
    rc, _, err = cli_in_process(capsys, "train", "--dataset", tmp_path / "c.npz", "--out", tmp_path / "c.json")
    one_line_error_rc(rc, err, "summary of --dataset")
    assert not (tmp_path / "c.json").exists()
    rc, _, err = cli_in_process(capsys, "train", "--dataset", tmp_path / "c.npz", "--out", tmp_path / "model.json",
                       "--epochs", "2", "--hidden", "2")
    assert rc == 0, err
