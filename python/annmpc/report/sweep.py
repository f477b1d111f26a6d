"""Sweep engine: run independent tasks through a process pool (annmpc.workers).

``workers=1`` runs in-process (easiest to debug); ``workers=N`` uses a process pool; a Dask
scheduler address runs the same tasks on a Dask distributed cluster (``pip install
'annmpc[dask]'``), for sweeps that outgrow one machine. Results come back in task order, so
every executor gives identical output for identical tasks.
"""
from __future__ import annotations

import multiprocessing as mp
from typing import Callable, Iterable

from ..errors import ConfigError
from ..workers import Workers

NO_DASK = "--dask-scheduler needs dask.distributed: pip install 'annmpc[dask]'"
SCHEDULER_TIMEOUT_S = 5.0        # check_scheduler's wait for the scheduler's answer


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text[:200] + " ..." if len(text) > 200 else text


async def _identity(address: str, timeout: float) -> dict:
    """The answer of the Dask server at ``address`` to "identity" (its type, its workers)."""
    from distributed.comm import connect
    from distributed.core import send_recv
    from distributed.security import Security
    comm = await connect(address, timeout=timeout, **Security().get_connection_args("client"))
    try:
        return await send_recv(comm, op="identity")
    finally:
        comm.abort()


def check_scheduler(address: str, timeout: float | None = None) -> None:
    """Check, before any work, that a Dask scheduler answers at ``address``: connect and ask it
    who it is, waiting ``timeout`` seconds (default :data:`SCHEDULER_TIMEOUT_S`) at most.
    A one-line ConfigError otherwise (no dask.distributed, a malformed address, nobody answering,
    a server that is not a scheduler), so that a run does not train and build for minutes and
    then fail at the scheduler."""
    import asyncio
    import importlib.util
    if importlib.util.find_spec("distributed") is None:
        raise ConfigError(NO_DASK)
    import threading

    from distributed.comm import registry
    from distributed.comm.addressing import parse_address, parse_host_port
    timeout = SCHEDULER_TIMEOUT_S if timeout is None else float(timeout)
    where = f"--dask-scheduler {address}"
    try:
        scheme, loc = parse_address(address)
        registry.get_backend(scheme)                # also the transports plugins add (entry points)
        if scheme in ("tcp", "tls", "ws", "wss"):
            host, port = parse_host_port(loc)       # host:port, the port a number
    except (ValueError, TypeError):
        raise ConfigError(f"{where}: not a Dask address (scheme://host:port, the scheme one of "
                          f"{', '.join(sorted(registry.backends))}; e.g. tcp://host:8786)") from None
    nobody = (f"{where}: no Dask scheduler answered within {timeout:g} s (is it running, and is "
              "the address right?")
    # The check runs in a daemon thread joined with the timeout: a host name lookup that hangs (a
    # slow DNS server) cannot hold the command longer than stated.
    out: dict = {}

    def ask():
        if scheme == "tcp":                         # nobody listening: say so at once (Dask retries
            import socket                           # a refused connection until its timeout)
            try:
                socket.create_connection((host, port), timeout=timeout).close()
            except ConnectionRefusedError:
                out["refused"] = True
                return
            except OSError:
                pass                                # unknown host, no route: the exchange reports it
        try:
            out["reply"] = asyncio.run(asyncio.wait_for(_identity(address, timeout), timeout))
        except BaseException as e:                  # reported by the caller's thread
            out["error"] = e
    t = threading.Thread(target=ask, name="annmpc-check-scheduler", daemon=True)
    t.start()
    t.join(timeout + 1.0)
    if t.is_alive():
        raise ConfigError(nobody + ")")
    if out.get("refused"):
        raise ConfigError(f"{where}: nothing listens there (connection refused): is the scheduler running, "
                          "and is the address right?")
    e = out.get("error")
    if isinstance(e, (OSError, asyncio.TimeoutError)):   # refused, no route, unknown host, no answer in time
        why = "" if isinstance(e, TimeoutError) or "timed out" in str(e).lower() else f"; {_one_line(e)}"
        raise ConfigError(nobody + why + ")")
    if e is not None:                               # something answered, but not as Dask does
        raise ConfigError(f"{where}: something answered, but not as a Dask scheduler does ({type(e).__name__}): "
                          "is it a Dask scheduler's address?")
    reply = out["reply"]
    kind = reply.get("type") if isinstance(reply, dict) else None
    if not (isinstance(kind, str) and "Scheduler" in kind):
        raise ConfigError(f"{where} answers as a Dask {kind or 'server'}, not a scheduler (the scheduler's "
                          "address is tcp://host:8786 by default)")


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
        with Workers(workers, mp.get_context("spawn")) as pool:
            for i, r in pool.map_unordered(fn, items):
                results[i] = r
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
        raise ConfigError(NO_DASK) from None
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
