"""Op counts of a generated controller's step, as the generators tally them for the cost model."""
from __future__ import annotations


class OpCounts(dict):
    """Op counts accumulated as ``run(times, op=n, ...)``; ``result()`` drops the zero ones."""

    def run(self, times: int, **mix) -> None:
        for k, v in mix.items():
            self[k] = self.get(k, 0) + times * v

    def result(self) -> dict:
        return {k: v for k, v in self.items() if v}
