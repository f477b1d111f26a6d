"""Progress of long work, on stderr, the same for every command.

On a terminal: a tqdm bar (it redraws one line). Anywhere else (a pipe, ``make sil | tee log``, a
CI log): a plain line every LINE_INTERVAL_S seconds, ``sil: 1,200,000/4,700,000 steps (26 %),
40 s``, and nothing of tqdm's carriage-return redraws, which a log keeps as hundreds of lines.
Work shorter than the interval prints nothing. The commands decide whether progress is wanted
(``--json``, ``--no-progress``, quiet library calls); this module only decides how it looks.
"""
from __future__ import annotations

import sys
import time

LINE_INTERVAL_S = 20.0


def bar(total: int, desc: str, unit: str, *, unit_scale: bool = False, mininterval: float = 0.3):
    """A progress object with tqdm's ``update(n)``, ``n``, ``refresh()``, ``set_postfix(...)``
    and ``close()``: tqdm itself when stderr is a terminal, :class:`Lines` otherwise."""
    if sys.stderr.isatty():
        from tqdm import tqdm
        return tqdm(total=total, desc=desc, unit=unit, unit_scale=unit_scale, file=sys.stderr, leave=False,
                    mininterval=mininterval, dynamic_ncols=True)
    return Lines(total, desc, unit)


class Lines:
    """A line on stderr at most every ``interval`` seconds of work (for output that is not a
    terminal). ``clock`` and ``out`` are for tests."""

    def __init__(self, total: int, desc: str, unit: str, *, interval: float = LINE_INTERVAL_S,
                 clock=time.monotonic, out=None):
        self.total, self.desc, self.unit, self.interval = int(total or 0), desc, unit, float(interval)
        self.n = 0
        self._clock, self._out = clock, out
        self._t0 = self._last = clock()
        self._postfix = ""

    def update(self, k: int = 1) -> None:
        self.n += k
        now = self._clock()
        if now - self._last >= self.interval:
            self._last = now
            self._say(now)

    def refresh(self) -> None:
        self.update(0)

    def set_postfix(self, refresh: bool = True, **kw) -> None:
        self._postfix = ", ".join(f"{k} {v}" for k, v in kw.items())

    def close(self) -> None:
        pass

    def _say(self, now: float) -> None:
        done = f"{self.n:,}/{self.total:,}" if self.total else f"{self.n:,}"
        pct = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        extra = f", {self._postfix}" if self._postfix else ""
        print(f"{self.desc}: {done} {self.unit}s{pct}, {now - self._t0:.0f} s{extra}",
              file=self._out or sys.stderr, flush=True)
