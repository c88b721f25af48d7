"""The realtime loop's tick lateness as a histogram (issue 15, ``bench.realtime``).

A tick's lateness is how far the sim's step began behind its wall-clock target [s]
(negative: early, the loop then sleeps). :class:`LatenessHistogram` counts the ticks in
fixed bins of upper edges :data:`EDGES_US` and gives them as heartbeat counters
``lateness_le_<edge>_us`` (the last bin ``lateness_over_<edge>_us``); from those
counters :func:`histogram_from_counters` and :func:`quantile_upper_bound_us` rebuild the
distribution without the raw samples.
"""

from __future__ import annotations

import bisect

__all__ = ["EDGES_US", "LatenessHistogram", "histogram_from_counters",
           "quantile_upper_bound_us"]

#: [us] upper edges of the bins: within 0.1, 0.25, 0.5 ms, one step (1 ms), 2 ... 50 ms
EDGES_US = (0, 100, 250, 500, 1000, 2000, 5000, 10000, 50000)


def _names() -> list[str]:
    return [f"lateness_le_{e}_us" for e in EDGES_US] + [f"lateness_over_{EDGES_US[-1]}_us"]


class LatenessHistogram:
    """Counts of ticks per lateness bin (the episode's; :meth:`reset` at a new one)."""

    def __init__(self) -> None:
        self.counts = [0] * (len(EDGES_US) + 1)

    def add(self, lateness_s: float) -> None:
        """One tick that began ``lateness_s`` [s] behind its target (<= 0: on time)."""
        self.counts[bisect.bisect_left(EDGES_US, lateness_s * 1e6)] += 1

    def reset(self) -> None:
        self.counts = [0] * len(self.counts)

    def counters(self) -> dict[str, int]:
        """The bins as heartbeat counters."""
        return dict(zip(_names(), self.counts, strict=True))


def histogram_from_counters(counters: dict) -> dict[str, int] | None:
    """The bins of a heartbeat's counters (None when it has none: lockstep or an old
    sim)."""
    names = _names()
    if not all(isinstance(counters.get(n), int) for n in names):
        return None
    return {n: int(counters[n]) for n in names}


def quantile_upper_bound_us(histogram: dict[str, int], q: float) -> float | None:
    """[us] an upper bound of the q-quantile of the lateness: the upper edge of the bin
    that holds it (inf in the last bin); None without ticks."""
    counts = [histogram[n] for n in _names()]
    total = sum(counts)
    if total == 0:
        return None
    rank, seen = q * total, 0
    for edge, n in zip((*EDGES_US, float("inf")), counts, strict=True):
        seen += n
        if seen >= rank:
            return float(edge)
    return float("inf")
