"""The realtime loop's tick lateness histogram (common.lateness, issue 15): bins by
their upper edges, counters and back, quantile bounds, and the result's realtime block."""

from __future__ import annotations

import pytest

from common.lateness import (
    EDGES_US,
    LatenessHistogram,
    histogram_from_counters,
    quantile_upper_bound_us,
)
from launcher.evaluation import realtime_block


def test_each_tick_lands_in_the_bin_of_its_upper_edge() -> None:
    h = LatenessHistogram()
    for lag_s in (-0.0005, 0.0, 50e-6, 100e-6, 101e-6, 0.0009, 0.0011, 0.2):
        h.add(lag_s)
    c = h.counters()
    assert c["lateness_le_0_us"] == 2  # early and exactly on time
    assert c["lateness_le_100_us"] == 2  # 50 and 100 us (edges are inclusive)
    assert c["lateness_le_250_us"] == 1 and c["lateness_le_1000_us"] == 1
    assert c["lateness_le_2000_us"] == 1 and c[f"lateness_over_{EDGES_US[-1]}_us"] == 1
    assert sum(c.values()) == 8
    h.reset()
    assert sum(h.counters().values()) == 0


def test_quantile_bounds_come_back_from_the_heartbeat_counters() -> None:
    h = LatenessHistogram()
    for _ in range(90):
        h.add(50e-6)
    for _ in range(9):
        h.add(0.003)
    h.add(0.06)
    hist = histogram_from_counters({**h.counters(), "steps": 100})
    assert quantile_upper_bound_us(hist, 0.5) == 100.0
    assert quantile_upper_bound_us(hist, 0.95) == 5000.0
    assert quantile_upper_bound_us(hist, 1.0) == float("inf")
    assert histogram_from_counters({"steps": 100}) is None
    assert quantile_upper_bound_us(LatenessHistogram().counters(), 0.5) is None


def test_the_realtime_block_gives_the_distribution_in_realtime_only() -> None:
    h = LatenessHistogram()
    for _ in range(10):
        h.add(0.0004)
    sim = {"steps": 10, "ticks_fresh_torque": 10, "watchdog_holds": 0,
           "max_lateness_us": 400, "realtime_overruns": 0, **h.counters()}
    rt = realtime_block("realtime", sim)
    assert rt["lateness_histogram"]["lateness_le_500_us"] == 10
    assert rt["lateness_p50_ms"] == pytest.approx(0.5) and rt["lateness_p99_ms"] == 0.5
    lock = realtime_block("lockstep", sim)
    assert lock["lateness_histogram"] is None and lock["lateness_p95_ms"] is None


def test_the_loop_benchmark_sums_the_episodes_histograms() -> None:
    from bench.realtime import aggregate

    def episode(lags_s: list[float], held: bool, ratio: float) -> dict:
        h = LatenessHistogram()
        for lag in lags_s:
            h.add(lag)
        return {"lateness_histogram": h.counters(), "held": held,
                "fresh_torque_ratio": ratio, "watchdog_holds": 0 if held else 2,
                "success": held}

    agg = aggregate([episode([0.0] * 98 + [0.003] * 2, True, 0.998),
                     episode([0.0002] * 50 + [0.02] * 50, False, 0.6)])
    assert agg["episodes"] == 2 and agg["held"] == 1 and agg["successes"] == 1
    assert sum(agg["lateness_histogram"].values()) == 200
    assert agg["lateness_p50_ms"] == 0.25 and agg["lateness_p95_ms"] == 50.0
    assert agg["fresh_torque_ratio_worst"] == 0.6 and agg["watchdog_holds_total"] == 2
    assert aggregate([{"held": None}])["lateness_histogram"] is None
