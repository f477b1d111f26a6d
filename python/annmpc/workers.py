"""Process pools that stop at once on Ctrl-C: the one mechanism behind the dataset's rectifier
runs and the sweeps' tasks.

The workers ignore SIGINT (a terminal sends it to the whole process group: without this every
worker prints its own traceback) and leave it to the parent; when the parent leaves the ``with``
block on an exception (KeyboardInterrupt included) it terminates them instead of waiting for
their runs, which ``concurrent.futures`` would do.
"""
from __future__ import annotations


def _ignore_sigint() -> None:
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _indexed(job):
    fn, i, item = job
    return i, fn(item)


class Workers:
    """``with Workers(n, context) as w: for i, r in w.map_unordered(fn, items): ...``; ``fn`` a
    module-level function. Tasks start when submitted: the parent may work before collecting."""

    def __init__(self, n: int, context):
        self.pool = context.Pool(n, initializer=_ignore_sigint)

    def __enter__(self) -> "Workers":
        return self

    def map_unordered(self, fn, items):
        """(index, fn(item)) of every item, in the order they finish."""
        return self.pool.imap_unordered(_indexed, [(fn, i, it) for i, it in enumerate(items)])

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.pool.close()
        else:                       # Ctrl-C or a task's error: stop the others now
            self.pool.terminate()
        self.pool.join()
