"""Cached steps of the main flow: dataset -> model, keyed by content hash under a cache folder.

The cache key of a dataset is the annmpc version, the code that computes it and its conditions;
of a model, the dataset's sha256, the code and the training configuration. "The code" is a
fingerprint of the sources of the physics, control and learn subpackages (:func:`code_fingerprint`):
the version string alone did not change when the expert or the plant did, and a cache built
before such a change was reused as if it were current. A changed input or a changed computation
gives a new key, never a stale hit; the price is a rebuild (about 80 s for the default network)
after any edit of those sources.

An entry that does not load (a truncated or edited file) is reported on stderr and rebuilt, the
bad file replaced atomically (fileio.read_cached): never trusted, never a dead end.
"""
from __future__ import annotations

import functools
import hashlib
import json
import sys
import time
from pathlib import Path

from .. import __version__

# The subpackages whose code decides what a cached dataset or model holds (the plant, the expert,
# the features, the training); codegen, verify, report and cli only read them.
FINGERPRINTED = ("physics", "control", "learn")


@functools.cache
def code_fingerprint() -> str:
    """sha256 (16 hex digits) over the names and bytes of the FINGERPRINTED subpackages' sources."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in FINGERPRINTED:
        for src in sorted((root / pkg).glob("*.py")):
            if src.name.startswith("."):             # an editor's lock or backup file, not a module
                continue
            try:
                data = src.read_bytes()
            except OSError:                          # vanished or unreadable: not importable either
                continue
            h.update(f"{pkg}/{src.name}\n".encode())
            h.update(data)
    return h.hexdigest()[:16]


def _key(obj) -> str:
    obj = {**obj, "code": code_fingerprint()}
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def log(msg: str, quiet: bool = False) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _used(cache: Path, *paths, quiet: bool = False) -> None:
    """Mark the entries this step used and drop the least recently used others beyond the cache's
    size limit (ANNMPC_CACHE_MB, default 1000 MB)."""
    from ..fileio import prune_cache, touch
    for p in paths:
        touch(p)
    gone = prune_cache(cache, keep=paths)
    if gone:
        log(f"cache: removed {len(gone)} least recently used entries beyond the size limit (ANNMPC_CACHE_MB)", quiet)


def _dataset(cache: Path, only: int, quiet: bool, workers: int):
    """(dataset, path) from the cache or built; the caller marks what it used (:func:`_used`)."""
    from ..fileio import cache_limit_bytes, read_cached
    from ..physics.conditions import training_conditions
    from .dataset import build_dataset, load_dataset
    cache_limit_bytes()                          # a bad ANNMPC_CACHE_MB fails before any work
    conds = training_conditions(only)
    key = _key({"v": __version__, "conditions": [c.name for c in conds], "kind": "dataset"})
    path = Path(cache) / f"dataset{only}-{key}.npz"
    ds = read_cached(path, load_dataset)
    if ds is not None:
        log(f"dataset: cached {path} ({len(ds.y)} samples)", quiet)
        return ds, path
    log(f"dataset: running the FS-MPC expert over {len(conds)} training conditions ...", quiet)
    t0 = time.perf_counter()
    ds = build_dataset(conds, progress=not quiet, workers=workers)
    ds.save(path)
    log(f"dataset: {len(ds.y)} samples in {time.perf_counter() - t0:.1f} s -> {path}", quiet)
    return ds, path


def ensure_dataset(cache: Path, only: int = 70, *, quiet: bool = False, workers: int = 2):
    """annmpc's own dataset over training conditions T1..T<only> (60 or 70)."""
    ds, path = _dataset(cache, only, quiet, workers)
    _used(cache, path, quiet=quiet)
    return ds, path


def ensure_model(cache: Path, only: int = 70, *, hidden: int = 15, seed: int = 0, quiet: bool = False,
                 workers: int = 2):
    """The paper's MLP trained with SCG on :func:`ensure_dataset`; returns (model path, dataset)."""
    from ..control.ann import load_model
    from ..fileio import read_cached
    from .train import TrainConfig, train
    ds, dpath = _dataset(cache, only, quiet, workers)     # pruned once below, with the model kept
    cfg = TrainConfig(hidden=hidden, seed=seed)
    key = _key({"dataset": ds.sha256, "cfg": cfg.optimizer_settings(), "hidden": hidden, "seed": seed,
                "v": __version__})
    path = Path(cache) / f"model{only}-{key}.json"
    if read_cached(path, load_model) is not None:
        log(f"model: cached {path}", quiet)
        _used(cache, dpath, path, quiet=quiet)
        return path, ds
    log(f"train: {hidden} hidden units, SCG, seed {seed}, {len(ds.y)} samples ...", quiet)
    t0 = time.perf_counter()
    res = train(ds, cfg, progress=not quiet)
    res.model.save(path)
    log(f"train: test accuracy {res.metrics['test_accuracy']:.4f} in {time.perf_counter() - t0:.1f} s -> {path}", quiet)
    _used(cache, dpath, path, quiet=quiet)
    return path, ds


def hardware_keys(spec) -> tuple:
    """(dataset key, model key) of a hardware spec: the dataset's depends on the plant, the
    expert and the envelope; the model's on those and the network, seed and DAgger rounds."""
    d = {"v": __version__, "kind": "hardware-dataset", **spec.dataset_key()}
    m = {"v": __version__, "kind": "hardware-model", **spec.to_dict()}
    return _key(d), _key(m)


def _hardware_paths(cache: Path, spec) -> tuple:
    """(model path, dataset path) of a hardware spec in the cache."""
    dkey, mkey = hardware_keys(spec)
    return (Path(cache) / f"hardware-h{spec.horizon}-{mkey}.json",
            Path(cache) / f"hardware-h{spec.horizon}-dataset-{dkey}.npz")


def cached_hardware_inputs(cache: Path, spec):
    """The network inputs (N, n_inputs) of the expert's trajectories ``spec``'s network was
    trained on (its cached dataset, DAgger rows not included), or None when the cache no longer
    holds that dataset."""
    from ..fileio import read_cached
    from .dataset import load_dataset
    ds = read_cached(_hardware_paths(cache, spec)[1], load_dataset)
    return None if ds is None else ds.select(spec.feature_names).X


def ensure_hardware_model(cache: Path, spec, *, quiet: bool = False, workers: int = 2):
    """The hardware profile's network for ``spec`` (learn.hardware): expert data and model cached
    by content key; returns (model path, report): the training report, or {"cached": True} (the
    model's meta holds its rounds)."""
    from ..control.ann import load_model
    from ..fileio import cache_limit_bytes, read_cached
    from .dataset import load_dataset
    from .hardware import envelope, expert_dataset, train_hardware
    cache_limit_bytes()                          # a bad ANNMPC_CACHE_MB fails before any work
    cache = Path(cache)
    mpath, dpath = _hardware_paths(cache, spec)
    if read_cached(mpath, load_model) is not None:
        log(f"model: cached {mpath}", quiet)
        _used(cache, mpath, quiet=quiet)
        return mpath, {"cached": True}
    t0 = time.perf_counter()
    ds = read_cached(dpath, load_dataset)
    if ds is not None:
        log(f"dataset: cached {dpath} ({len(ds.y)} samples)", quiet)
    else:
        log(f"dataset: the delay-compensated FS-MPC (horizon {spec.horizon}) over {len(envelope(spec))} runs of "
            f"the plant's envelope ...", quiet)
        ds = expert_dataset(spec, workers=workers, progress=not quiet)
        ds.save(dpath)
        log(f"dataset: {len(ds.y)} samples in {time.perf_counter() - t0:.1f} s -> {dpath}", quiet)
    model, report = train_hardware(spec, workers=workers, progress=not quiet,
                                   log=lambda m: log(m, quiet), dataset=ds, dataset_s=time.perf_counter() - t0)
    model.meta["dataset"] = {"sha256": ds.sha256, "path": str(dpath), "samples": int(ds.n_samples)}
    model.save(mpath)
    log(f"model: {model.shape_text}, test accuracy {report['test_accuracy']:.4f} -> {mpath}", quiet)
    _used(cache, dpath, mpath, quiet=quiet)
    return mpath, {**report, "cached": False}
