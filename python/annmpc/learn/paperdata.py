"""Reader for the paper's published dataset (MATLAB v5 files, see reference/README.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError

N_PAPER_SAMPLES = 70


def _mat(path: Path, var: str) -> np.ndarray:
    from scipy.io import loadmat
    if not path.is_file():
        raise ConfigError(f"missing file of the paper dataset: {path}")
    try:
        d = loadmat(str(path))
    except Exception as e:  # scipy raises several types for corrupt files
        raise ConfigError(f"cannot read {path}: {e}") from None
    if var not in d:
        raise ConfigError(f"{path} has no variable {var!r}")
    a = np.asarray(d[var])
    if a.dtype.kind not in "fiub":
        raise ConfigError(f"{path}: variable {var!r} is not numeric ({a.dtype})")
    return a


def _check_finite(path: Path, var: str, a: np.ndarray) -> None:
    """One-line error naming the file and the first column (a controller sample) with a NaN or an
    infinity: such a column would reach the dataset, the training and the expert's check."""
    bad = ~np.isfinite(a)
    if bad.any():
        cols = np.flatnonzero(bad.any(axis=0))
        j = int(cols[0])
        r = int(np.flatnonzero(bad[:, j])[0])
        more = f"; {len(cols)} such columns" if len(cols) > 1 else ""
        raise ConfigError(f"{path}: {var} holds a non-finite value ({a[r, j]}) in column {j} (counting from 0; "
                          f"MATLAB's {var}({r + 1}, {j + 1})){more}")


def check_dir(directory) -> Path:
    d = Path(directory)
    if not d.exists():
        raise ConfigError(f"paper dataset {d} does not exist")
    if not d.is_dir():
        raise ConfigError(f"paper dataset {d} is not a folder (expected the folder holding Input_8Features/ and "
                          "Targets-8inputs/)")
    if not (d / "Input_8Features").is_dir() or not (d / "Targets-8inputs").is_dir():
        raise ConfigError(f"{d} is not the paper dataset (expected Input_8Features/ and Targets-8inputs/)")
    return d


def load_sample(directory, i: int):
    """(features (8, N) float64, t (N,), labels (N,) int64) of published sample ``i`` (1..70)."""
    d = check_dir(directory)
    X = _mat(d / "Input_8Features" / f"Sample{i}.mat", "Samples_8")
    Y = _mat(d / "Targets-8inputs" / f"TargetSample{i}.mat", "Targets")
    if X.ndim != 2 or X.shape[0] != 9 or Y.shape != (7, X.shape[1]):
        raise ConfigError(f"sample {i}: unexpected shapes {X.shape} and {Y.shape}")
    _check_finite(d / "Input_8Features" / f"Sample{i}.mat", "Samples_8", X)
    _check_finite(d / "Targets-8inputs" / f"TargetSample{i}.mat", "Targets", Y)
    if not np.all(Y.sum(axis=0) == 1):
        raise ConfigError(f"sample {i}: targets are not one-hot")
    return X[:8].astype(float), X[8].astype(float), Y.argmax(axis=0).astype(np.int64)
