"""Sweep engine: run independent tasks through a ``concurrent.futures`` executor.

``workers=1`` runs in-process (easiest to debug); ``workers=N`` uses a process pool; a Dask
scheduler address runs the same tasks on a Dask distributed cluster (``pip install
'annmpc[dask]'``), for sweeps that outgrow one machine. Results come back in task order, so
every executor gives identical output for identical tasks.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from typing import Callable, Iterable

from ..errors import ConfigError


def _bar(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from ..progress import bar
    return bar(total, desc, "task")


def run_tasks(fn: Callable, items: Iterable, *, workers: int = 2, scheduler: str | None = None,
              progress: bool = True, desc: str = "sweep") -> list:
    """``[fn(item) for item in items]``, in parallel. ``fn`` must be a module-level function."""
    items = list(items)
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    bar = _bar(len(items), progress and len(items) > 1, desc)
    try:
        if scheduler:
            return _run_dask(fn, items, scheduler, bar)
        if workers == 1 or len(items) <= 1:
            out = []
            for it in items:
                out.append(fn(it))
                if bar is not None:
                    bar.update(1)
            return out
        results = [None] * len(items)
        # 'spawn' keeps workers independent of the parent's threads (torch, BLAS) and is what a
        # user's cluster would do anyway; the per-task work dwarfs the start-up.
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            futs = {ex.submit(fn, it): i for i, it in enumerate(items)}
            for f in cf.as_completed(futs):
                results[futs[f]] = f.result()
                if bar is not None:
                    bar.update(1)
        return results
    finally:
        if bar is not None:
            bar.close()


def _run_dask(fn, items, address: str, bar) -> list:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ConfigError("--dask-scheduler needs dask.distributed: pip install 'annmpc[dask]'") from None
    try:
        client = Client(address, timeout="20s")
    except OSError as e:
        raise ConfigError(f"cannot reach the Dask scheduler at {address}: {e}") from None
    try:
        futs = client.map(fn, items, pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        results = [None] * len(items)
        for f in as_completed(futs):
            results[index[f.key]] = f.result()
            if bar is not None:
                bar.update(1)
        return results
    finally:
        client.close()
