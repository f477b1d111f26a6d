"""Training data: the FS-MPC expert in closed loop over a list of operating conditions.

Layout (the paper's, transposed to one row per controller sample): ``X`` (N, F) float64 with the
network inputs at sample k, named by ``features`` (control.features): by default the 8 inputs in
the order of README.md, section Conventions (the *measured* io, as the ANN sees it), optionally
the same 8 at k-1 (zeros at k = 0: ``delay_features``) and the switch states of the vector
being applied (the expert's previous decision); ``y`` (N,) the expert's vector index 0..6;
``cond_id`` (N,) the index of the row's condition in ``conditions``; ``t`` (N,) = k Ts. Rows of
one condition are consecutive, k = 0..floor(t_end/Ts).

Generation has two paths that share the physics and the expert, so they cannot disagree:
  * linear loads (resistive, open circuit, RL) advance in lockstep as numpy arrays, one row per
    condition: the plant step uses the constants of :class:`plant.LinearPlant` and the decisions
    go through :func:`mpc.decide` on a :class:`BatchModel` whose constants are arrays (one row
    per condition); a test checks decision-for-decision and bit-for-bit agreement with
    :func:`simulate.run` + :class:`mpc.FSMPC`;
  * diode-bridge loads (a switched model, not vectorisable) run through :func:`simulate.run` in a
    process pool.

``Dataset.sha256`` hashes the content (arrays with dtype and shape, conditions, features, source,
options), not the .npz file's bytes, so the same data always has the same hash.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..control import features as feat
from ..control.ann import CLASSES, with_previous
from ..errors import ConfigError
from ..physics.conditions import Condition, condition_to_dict, parse_conditions, training_conditions
from ..physics.loads import RL, Rectifier
from ..physics.simulate import INPUT_NAMES, n_samples, reference
from ..physics.vectors import N_VECTORS, ZERO_VECTOR

SCHEMA = "annmpc.dataset/1"


# ----------------------------------------------------------------------------- the dataset
@dataclass
class Dataset:
    X: np.ndarray            # (N, F) float64
    y: np.ndarray            # (N,) int64, 0..6
    cond_id: np.ndarray      # (N,) int32, index into conditions
    t: np.ndarray            # (N,) float64, k Ts of the row's condition
    conditions: list         # [Condition]
    features: tuple
    source: str = "annmpc"   # "annmpc" (our expert) or "paper" (the published files)
    options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.X = np.ascontiguousarray(self.X, dtype=np.float64)
        self.y = np.ascontiguousarray(self.y, dtype=np.int64)
        self.cond_id = np.ascontiguousarray(self.cond_id, dtype=np.int32)
        self.t = np.ascontiguousarray(self.t, dtype=np.float64)
        self.features = tuple(self.features)
        n = len(self.y)
        if self.X.shape != (n, len(self.features)) or self.cond_id.shape != (n,) or self.t.shape != (n,):
            raise ConfigError(f"dataset arrays disagree: X {self.X.shape}, y {self.y.shape}, "
                              f"cond_id {self.cond_id.shape}, t {self.t.shape}, {len(self.features)} features")

    @property
    def feature_names(self) -> tuple:
        return self.features

    @property
    def n_samples(self) -> int:
        return len(self.y)

    @property
    def rotation(self) -> str:
        """The conditions' common reference rotation (a model inherits it)."""
        rots = {c.params.rotation for c in self.conditions}
        if len(rots) != 1:
            raise ConfigError(f"the dataset mixes reference rotations ({', '.join(sorted(rots))}); "
                              "a model has one")
        return rots.pop()

    def class_counts(self) -> list:
        return np.bincount(self.y, minlength=N_VECTORS).tolist()

    def class_shares(self) -> list:
        c = np.asarray(self.class_counts(), float)
        return (c / max(c.sum(), 1.0)).tolist()

    def _meta(self) -> dict:
        return {"schema": SCHEMA, "features": list(self.features), "classes": list(CLASSES),
                "source": self.source, "options": self.options,
                "conditions": [condition_to_dict(c) for c in self.conditions]}

    @property
    def sha256(self) -> str:
        h = hashlib.sha256()
        for name in ("X", "y", "cond_id", "t"):
            a = getattr(self, name)
            a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
            h.update(f"{name}:{a.dtype.str}:{a.shape}\n".encode())
            h.update(a.tobytes())
        h.update(json.dumps(self._meta(), sort_keys=True).encode())
        return h.hexdigest()

    def per_condition(self) -> list:
        counts = np.bincount(self.cond_id, minlength=len(self.conditions))
        return [{"name": c.name, "load": c.load.kind, "samples": int(n)} for c, n in zip(self.conditions, counts)]

    def summary(self) -> dict:
        return {"schema": "annmpc.dataset-summary/1", "samples": self.n_samples, "features": len(self.features),
                "feature_names": list(self.features), "conditions": len(self.conditions),
                "source": self.source, "options": self.options, "classes": list(CLASSES),
                "class_counts": self.class_counts(), "class_shares": self.class_shares(),
                "sha256": self.sha256, "annmpc_version": __version__, "per_condition": self.per_condition()}

    def save(self, path) -> None:
        """Write the .npz atomically (uncompressed: float noise does not compress, time does)."""
        from ..fileio import atomic_path
        meta = {**self._meta(), "sha256": self.sha256, "annmpc_version": __version__}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, X=self.X, y=self.y, cond_id=self.cond_id, t=self.t, meta=np.array(json.dumps(meta)))

    def select(self, features) -> "Dataset":
        """The same rows with only the named features (a subset of this dataset's, any order)."""
        features = tuple(features)
        missing = [f for f in features if f not in self.features]
        if missing:
            raise ConfigError(f"the dataset has no feature(s) {', '.join(missing)}")
        if features == self.features:
            return self
        idx = [self.features.index(f) for f in features]
        return Dataset(self.X[:, idx], self.y, self.cond_id, self.t, list(self.conditions), features, self.source,
                       dict(self.options))

    def subset(self, names) -> "Dataset":
        """The rows of the named conditions (in the dataset's order), renumbered."""
        names = list(names)
        idx = [i for i, c in enumerate(self.conditions) if c.name in names]
        missing = set(names) - {self.conditions[i].name for i in idx}
        if missing:
            raise ConfigError(f"conditions not in the dataset: {', '.join(sorted(missing))}")
        remap = np.full(len(self.conditions), -1, np.int32)
        remap[idx] = np.arange(len(idx))
        m = remap[self.cond_id] >= 0
        return Dataset(self.X[m], self.y[m], remap[self.cond_id[m]], self.t[m],
                       [self.conditions[i] for i in idx], self.features, self.source, dict(self.options))


def load_dataset(path) -> Dataset:
    """Read and validate a dataset written by :meth:`Dataset.save` (the sha256 is checked)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"dataset {path} not found")
    if not path.is_file():
        raise ConfigError(f"dataset {path} is not a file (expected the .npz that `annmpc dataset` writes)")
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as e:
        raise ConfigError(f"cannot read dataset {path}: {e.strerror}") from None
    if magic != b"PK\x03\x04":                  # an .npz is a zip archive
        raise ConfigError(f"{path} is not an annmpc dataset: expected the .npz that `annmpc dataset` writes "
                          "(for the paper's published .mat files use --paper-dataset DIR)")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = {"X", "y", "cond_id", "t", "meta"} - set(z.files)
            if missing:
                raise ConfigError(f"{path}: not an annmpc dataset (missing {', '.join(sorted(missing))})")
            X, y, cid, t, meta = z["X"], z["y"], z["cond_id"], z["t"], z["meta"]
    except ConfigError:
        raise
    except Exception as e:  # zipfile/numpy raise many types for a corrupt file
        raise ConfigError(f"cannot read dataset {path} ({str(e).splitlines()[0] if str(e) else type(e).__name__}): "
                          "expected the .npz that `annmpc dataset` writes") from None
    try:
        meta = json.loads(str(meta))
    except json.JSONDecodeError:
        raise ConfigError(f"{path}: corrupt metadata") from None
    if not isinstance(meta, dict) or meta.get("schema") != SCHEMA:
        raise ConfigError(f"{path}: schema {meta.get('schema') if isinstance(meta, dict) else None!r} is not {SCHEMA!r}")
    if meta.get("classes") != list(CLASSES):
        raise ConfigError(f"{path}: class order {meta.get('classes')} is not {list(CLASSES)}")
    feats = tuple(meta.get("features", ()))
    try:
        feats = feat.validate(feats)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    conds = parse_conditions(meta.get("conditions"), f"{path}")
    if X.dtype.kind != "f" or y.dtype.kind not in "iu" or cid.dtype.kind not in "iu":
        raise ConfigError(f"{path}: unexpected array types")
    ds = Dataset(X, y, cid, t, conds, feats, str(meta.get("source", "annmpc")), dict(meta.get("options", {})))
    if len(ds.y) and (ds.y.min() < 0 or ds.y.max() >= N_VECTORS):
        raise ConfigError(f"{path}: labels outside 0..{N_VECTORS - 1}")
    if len(ds.y) and (ds.cond_id.min() < 0 or ds.cond_id.max() >= len(conds)):
        raise ConfigError(f"{path}: condition ids outside 0..{len(conds) - 1}")
    if not np.all(np.isfinite(ds.X)):
        raise ConfigError(f"{path}: features hold non-finite values")
    if meta.get("sha256") != ds.sha256:
        raise ConfigError(f"{path}: content does not match its sha256 (corrupt or edited file)")
    return ds


with_delay = with_previous      # (N, 8) rows of one run -> (N, 16): the 8 at k, then at k-1


def _assemble(runs, conditions, *, features, source, options) -> Dataset:
    """runs: per condition (X8 (N, 8), y (N,), t (N,)); the features of a row come from its run
    (the previous sample; the vector being applied = the expert's previous decision)."""
    Xs, ys, ids, ts = [], [], [], []
    for i, (X8, y, t) in enumerate(runs):
        Xs.append(feat.build(features, X8, feat.applied_from_decisions(y)))
        ys.append(y)
        ids.append(np.full(len(y), i, np.int32))
        ts.append(t)
    return Dataset(np.concatenate(Xs), np.concatenate(ys), np.concatenate(ids), np.concatenate(ts),
                   list(conditions), tuple(features), source,
                   {"delay_features": tuple(features) == feat.WITH_PREV_16, **options})


# ----------------------------------------------------------------------------- the lockstep batch
class BatchModel:
    """:class:`mpc.MPCModel` with one row per condition: the constants are (B, 1) arrays so that
    :func:`mpc.costs` broadcasts them against the (B, 7) candidates of the first level;
    :meth:`at_depth` gives them as (B, 1, .., 1) for the (B, 7, .., 7) levels below (same values,
    so the same bits). ``c_over_ts`` is (B,) for :func:`mpc.io_estimate`. All rows share one DC
    link (the vector table is one tuple)."""

    CONSTANTS = ("a11", "a12", "a21", "a22", "b1", "b2", "d1", "d2", "rot")

    def __init__(self, models):
        for name in self.CONSTANTS:
            setattr(self, name, np.array([getattr(m, name) for m in models])[:, None])
        self.c_over_ts = np.array([m.c_over_ts for m in models])
        vecs = {m.vectors for m in models}
        if len(vecs) != 1:
            raise ValueError("a BatchModel needs one vector table (group the conditions by Vdc)")
        self.vectors = vecs.pop()
        self._depths = {1: self}

    def at_depth(self, level: int) -> "BatchModel":
        if level not in self._depths:
            d = object.__new__(BatchModel)
            for name in self.CONSTANTS:
                setattr(d, name, getattr(self, name).reshape((-1,) + (1,) * level))
            d.c_over_ts, d.vectors, d._depths = self.c_over_ts, self.vectors, self._depths
            self._depths[level] = d
        return self._depths[level]

    def predict(self, i_f, v_c, vi, io):
        from ..control.mpc import MPCModel
        return MPCModel.predict(self, i_f, v_c, vi, io)

    def predict_vc(self, i_f, v_c, vi, io):
        from ..control.mpc import MPCModel
        return MPCModel.predict_vc(self, i_f, v_c, vi, io)


def _run_linear_group(conds, options, tick=None):
    """Closed loop of linear-load conditions sharing Vdc and state size, all at once.

    Mirrors simulate.run + FSMPC step for step (see the module docstring)."""
    from ..control.mpc import MPCModel, decide, io_estimate
    from ..physics.plant import LinearPlant
    # The plant constants of simulate.run's default plant (last substep = one Ts), so the
    # arithmetic is the same as LinearPlant.advance's, bit for bit.
    plants = [LinearPlant(c.params, c.load) for c in conds]
    B, n = len(conds), plants[0].A.shape[0]
    P = np.stack([p._Phi[-1] for p in plants]).astype(complex)       # (B, n, n)
    G = np.stack([p._Gam[-1] for p in plants])                       # (B, n)
    io_row = np.stack([p._io_row for p in plants])                   # (B, n)
    model = BatchModel([MPCModel.from_params(c.params) for c in conds])
    V = np.asarray(model.vectors)
    Ns = np.array([n_samples(c.params, c.t_end) for c in conds])
    Nmax = int(Ns.max())
    vref = np.zeros((B, Nmax), complex)
    for b, c in enumerate(conds):
        vref[b, :Ns[b]] = reference(c.params, np.arange(Ns[b]) * c.params.Ts)
    inputs = np.empty((B, Nmax, 8))
    dec = np.empty((B, Nmax), np.int64)
    x = np.zeros((B, n), complex)
    if_prev = np.zeros(B, complex)
    vc_prev = np.zeros(B, complex)
    applied = np.full(B, ZERO_VECTOR, np.int64)      # FSMPC.applied: the vector of [k, k+1)
    pending = np.full(B, ZERO_VECTOR, np.int64)      # simulate.run's computation-delay buffer
    done = 0
    for k in range(Nmax):
        i_f, v_c = x[:, 0].copy(), x[:, 1].copy()
        i_o = (io_row * x).sum(axis=1)
        vr = vref[:, k]
        row = inputs[:, k]
        row[:, 0], row[:, 1], row[:, 2], row[:, 3] = i_f.real, i_f.imag, v_c.real, v_c.imag
        row[:, 4], row[:, 5], row[:, 6], row[:, 7] = i_o.real, i_o.imag, vr.real, vr.imag
        io = (i_o if options.measured_io else io_estimate(model, if_prev, vc_prev, v_c))
        u = decide(model, options, i_f, v_c, io, vr, applied)
        dec[:, k] = u
        if_prev, vc_prev, applied = i_f, v_c, u
        if options.delay_comp:
            u, pending = pending, u
        x = np.matmul(P, x[:, :, None])[:, :, 0] + G * V[u][:, None]
        if tick is not None and (k % 512 == 511 or k == Nmax - 1):
            now = int(np.minimum(Ns, k + 1).sum())
            tick(now - done)
            done = now
    return [(inputs[b, :Ns[b]].copy(), dec[b, :Ns[b]].copy(), np.arange(Ns[b]) * c.params.Ts)
            for b, c in enumerate(conds)]


def run_linear_batch(conds, options, tick=None) -> list:
    """(X8, y, t) of each linear-load condition, in order; grouped by (Vdc, state size)."""
    groups: dict = {}
    for i, c in enumerate(conds):
        key = (c.params.Vdc, 3 if isinstance(c.load, RL) else 2)
        groups.setdefault(key, []).append(i)
    out = [None] * len(conds)
    for idx in groups.values():
        for i, r in zip(idx, _run_linear_group([conds[i] for i in idx], options, tick)):
            out[i] = r
    return out


def run_sequential(cond: Condition, options):
    """(X8, y, t) of one condition through simulate.run + FSMPC (any load and load steps; used
    for rectifiers and stepped runs)."""
    from ..control.mpc import FSMPC
    from ..physics.simulate import run
    res = run(cond.params, cond.load, FSMPC(cond.params, options), cond.t_end,
              computation_delay=options.delay_comp, load_steps=cond.steps)
    return res.inputs, res.decisions, res.t


def _mp_context():
    """fork where there is one: spawn and forkserver re-import the caller's __main__, which breaks
    scripts without a main guard and piped code. The workers only run numpy/scipy (no OpenMP
    region of the parent's torch is entered in the child), which is safe after fork."""
    import multiprocessing
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


def _run_condition(job):
    return run_sequential(*job)


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return None, lambda n: None
    from ..progress import bar as progress_bar
    bar = progress_bar(total, desc, "sample", unit_scale=True)
    return bar, bar.update


def _features(features, delay_features: bool) -> tuple:
    if features is None:
        return feat.WITH_PREV_16 if delay_features else feat.PAPER_8
    if delay_features:
        raise ConfigError("give either delay_features or an explicit feature list")
    return feat.validate(features)


def build_dataset(conditions, *, delay_features: bool = False, features=None, delay_comp: bool | None = None,
                  options=None, workers: int = 2, progress: bool = True) -> Dataset:
    """Run the FS-MPC expert in closed loop over ``conditions`` (Condition objects or names).

    ``options`` (:class:`mpc.MPCOptions`: horizon, lambda_u, delay_comp, measured_io) is the
    expert; default the paper's. ``delay_comp=True`` is shorthand for
    ``options=MPCOptions(delay_comp=True)`` (given with ``options``, it must agree). A
    delay-compensated expert runs with the plant applying each decision one sample late
    (simulate.run(computation_delay=True)); labels are the expert's decisions. Linear loads go
    through the lockstep batch, rectifiers through a process pool of ``workers`` (<= 1: in this
    process)."""
    from ..control.mpc import MPCOptions
    from ..physics.conditions import get_condition
    if options is None:
        options = MPCOptions(delay_comp=bool(delay_comp))
    elif not isinstance(options, MPCOptions):
        raise ConfigError(f"options must be MPCOptions, got {type(options).__name__}")
    elif delay_comp is not None and bool(delay_comp) != options.delay_comp:
        raise ConfigError(f"delay_comp={bool(delay_comp)} contradicts options.delay_comp={options.delay_comp}")
    conds = [get_condition(c) if isinstance(c, str) else c for c in conditions]
    if not conds:
        raise ConfigError("no conditions to run")
    names = [c.name for c in conds]
    if len(set(names)) != len(names):
        raise ConfigError("condition names must be unique")
    if not isinstance(workers, int) or workers < 0 or workers > 64:
        raise ConfigError(f"workers must be 0..64, got {workers!r}")
    total = sum(n_samples(c.params, c.t_end) for c in conds)
    bar, tick = _progress(total, progress, "expert")
    lin = [i for i, c in enumerate(conds) if not isinstance(c.load, Rectifier) and not c.steps]
    rect = [i for i, c in enumerate(conds) if isinstance(c.load, Rectifier) or c.steps]
    runs = [None] * len(conds)
    try:
        if rect and workers > 1:
            from ..workers import Workers
            with Workers(min(workers, len(rect)), _mp_context()) as pool:
                done = pool.map_unordered(_run_condition, [(conds[i], options) for i in rect])
                # the batch runs here while the workers simulate the rectifiers
                for i, r in zip(lin, run_linear_batch([conds[i] for i in lin], options, tick) if lin else []):
                    runs[i] = r
                for k, r in done:
                    runs[rect[k]] = r
                    tick(len(r[1]))
        else:
            for i, r in zip(lin, run_linear_batch([conds[i] for i in lin], options, tick) if lin else []):
                runs[i] = r
            for i in rect:
                runs[i] = run_sequential(conds[i], options)
                tick(len(runs[i][1]))
    finally:
        if bar is not None:
            bar.close()
    return _assemble(runs, conds, features=_features(features, delay_features), source="annmpc",
                     options={"expert": options.to_dict(), "computation_delay": options.delay_comp})


def import_paper_dataset(directory, *, only: int = 70, delay_features: bool = False, features=None) -> Dataset:
    """The published .mat files (samples 1..only) in the same layout; conditions T1..T``only``."""
    from .paperdata import check_dir, load_sample
    d = check_dir(directory)
    conds = training_conditions(only)
    runs = []
    for i, c in enumerate(conds, start=1):
        X, t, y = load_sample(d, i)
        runs.append((X.T, y, t))
    return _assemble(runs, conds, features=_features(features, delay_features), source="paper",
                     options={"expert": "published labels"})


def compare_datasets(ours: Dataset, theirs: Dataset) -> dict:
    """How close two datasets over the same conditions are: per condition the column-wise label
    agreement and the RMS feature difference relative to the RMS of the feature; class shares."""
    if [c.name for c in ours.conditions] != [c.name for c in theirs.conditions]:
        raise ConfigError("the datasets cover different conditions")
    per = []
    for i, c in enumerate(ours.conditions):
        a, b = ours.X[ours.cond_id == i, :8], theirs.X[theirs.cond_id == i, :8]
        ya, yb = ours.y[ours.cond_id == i], theirs.y[theirs.cond_id == i]
        n = min(len(ya), len(yb))
        diff = a[:n] - b[:n]
        rms_b = np.sqrt(np.mean(b[:n] ** 2, axis=0))
        rel = np.sqrt(np.mean(diff ** 2, axis=0)) / np.where(rms_b > 0, rms_b, 1.0)
        first = np.flatnonzero(ya[:n] != yb[:n])
        per.append({"name": c.name, "load": c.load.kind, "samples": [int(len(ya)), int(len(yb))],
                    "label_agreement": float(np.mean(ya[:n] == yb[:n])),
                    "first_label_difference": int(first[0]) if len(first) else None,
                    "rel_rms_diff": dict(zip(INPUT_NAMES, map(float, rel)))})
    return {"label_agreement": float(np.mean([p["label_agreement"] for p in per])),
            "class_shares": {"ours": ours.class_shares(), "theirs": theirs.class_shares()},
            "per_condition": per}
