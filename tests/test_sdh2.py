"""SDH2 velocity-controller emulation (Sec. 5.2, Table A.8): trapezoidal velocity
profiles, velocity clipping, the 20 ms set-point slot, parked joints, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models.params import HAND_CONTROL, LIMITS
from services.sim.sdh2 import (
    ACTIVE_JOINTS,
    N_FINGER_JOINTS,
    PARKED_JOINTS,
    SDH2Error,
    SDH2VelocityController,
)

DT = 1e-3  # [s] physics step
QD_MAX = np.asarray(LIMITS.qd_h_max)
QDD_MAX = np.asarray(LIMITS.qdd_h_max)
ACTIVE = list(ACTIVE_JOINTS)
PARKED = list(PARKED_JOINTS)
SLOT_STEPS = int(round(HAND_CONTROL.period / DT))  # 20


def _active_setpoint(fraction: float) -> np.ndarray:
    v = np.zeros(N_FINGER_JOINTS)
    v[ACTIVE] = fraction * QD_MAX[ACTIVE]
    return v


def _run(hand: SDH2VelocityController, n: int, dt: float = DT) -> np.ndarray:
    return np.asarray([hand.step(dt).copy() for _ in range(n)])


def test_constants_partition_the_joints() -> None:
    assert sorted(ACTIVE + PARKED) == list(range(N_FINGER_JOINTS))
    assert PARKED == [0, 3, 4]
    assert SLOT_STEPS == 20


def test_velocity_step_gives_trapezoid_and_reverse_step_ramps_back() -> None:
    hand = SDH2VelocityController()
    v_s = _active_setpoint(0.6)
    hand.command(v_s)
    n_up = 400  # proximal joints need 0.6 * 100 deg/s / 400 deg/s^2 = 150 ms
    up = _run(hand, n_up)
    k = np.arange(1, n_up + 1)[:, None]
    expected_up = np.minimum(k * QDD_MAX * DT, v_s)  # ramp at qdd_max, then flat
    np.testing.assert_allclose(up, expected_up, rtol=0, atol=1e-12)
    # every active joint ramps at exactly qdd_max, then sits on the set-point
    dv = np.diff(np.vstack([np.zeros(7), up]), axis=0)
    for j in ACTIVE:
        n_ramp = int(np.floor(v_s[j] / (QDD_MAX[j] * DT) + 1e-9))
        np.testing.assert_allclose(dv[:n_ramp, j], QDD_MAX[j] * DT, rtol=1e-12)
        assert up[-1, j] == pytest.approx(v_s[j], abs=1e-15)
        assert np.all(up[n_ramp + 1 :, j] == up[-1, j])
    assert np.all(up[:, PARKED] == 0.0)

    hand.command(-v_s)  # slot long free: taken at the next step
    down = _run(hand, 2 * n_up)
    k2 = np.arange(1, 2 * n_up + 1)[:, None]
    expected_down = np.maximum(v_s - k2 * QDD_MAX * DT, -v_s)
    np.testing.assert_allclose(down, expected_down, rtol=0, atol=1e-12)
    assert np.all(np.abs(np.diff(down, axis=0)) <= QDD_MAX * DT + 1e-12)
    np.testing.assert_allclose(down[-1], -v_s, atol=1e-12)
    assert hand.counters["accepted"] == 2
    assert hand.counters["clipped"] == 0


def test_velocity_limits_clip_and_are_counted() -> None:
    hand = SDH2VelocityController()
    v = _active_setpoint(2.0)
    v[ACTIVE[1]] *= -1.0
    hand.command(v)
    out = _run(hand, 600)  # long enough for the slowest ramp to 100 deg/s (250 ms)
    np.testing.assert_allclose(hand.setpoint[ACTIVE], np.clip(v, -QD_MAX, QD_MAX)[ACTIVE])
    np.testing.assert_allclose(np.abs(out[-1, ACTIVE]), QD_MAX[ACTIVE], rtol=1e-12)
    assert np.all(np.abs(out) <= QD_MAX + 1e-12)
    assert hand.counters["clipped"] == 1
    hand.command(_active_setpoint(0.5))  # inside the limits: not counted
    _run(hand, 1)
    assert hand.counters["clipped"] == 1


def test_setpoints_accepted_at_most_every_20_ms() -> None:
    hand = SDH2VelocityController()
    first, a, b, c = (_active_setpoint(f) for f in (0.1, 0.2, 0.3, 0.4))
    hand.command(first)
    _run(hand, 1)  # t = 0: accepted at once
    np.testing.assert_array_equal(hand.setpoint, first)
    burst = {5: a, 7: b, 12: c}  # within the 20 ms after the first acceptance
    for step in range(1, 40):
        if step in burst:
            hand.command(burst[step])
        hand.step(DT)
        if step < SLOT_STEPS:
            np.testing.assert_array_equal(hand.setpoint, first)  # burst waits
        else:
            np.testing.assert_array_equal(hand.setpoint, c)  # only the latest, at 20 ms
    assert hand.last_accept_time == pytest.approx(SLOT_STEPS * DT)
    assert hand.counters["accepted"] == 2
    assert hand.counters["overwritten"] == 2  # a and b were superseded by c
    assert hand.pending is None


def test_command_every_step_is_rate_limited() -> None:
    hand = SDH2VelocityController()
    accept_steps = []
    for step in range(100):
        hand.command(_active_setpoint(0.01 * (step + 1)))
        before = hand.counters["accepted"]
        hand.step(DT)
        if hand.counters["accepted"] > before:
            accept_steps.append(step)
            # the set-point taken is the one commanded in this very step
            np.testing.assert_allclose(hand.setpoint, _active_setpoint(0.01 * (step + 1)))
    assert accept_steps == [0, 20, 40, 60, 80]
    # 100 commands = 5 accepted + 1 still pending + 94 superseded ("overwritten")
    assert hand.counters["overwritten"] == 94
    assert hand.pending is not None


@pytest.mark.parametrize("dt", [3e-4, 7e-4, 2.5e-3])
def test_slot_spacing_for_other_step_sizes(dt: float) -> None:
    hand = SDH2VelocityController()
    times = []
    for _ in range(int(0.2 / dt)):
        hand.command(_active_setpoint(0.1))
        before = hand.counters["accepted"]
        t = hand.time
        hand.step(dt)
        if hand.counters["accepted"] > before:
            times.append(t)
    gaps = np.diff(times)
    assert len(gaps) >= 5
    assert np.all(gaps >= HAND_CONTROL.period - 1e-9)
    assert np.all(gaps < HAND_CONTROL.period + dt + 1e-9)


def test_parked_joints_ignore_setpoints() -> None:
    hand = SDH2VelocityController()
    v = _active_setpoint(0.5)
    v[PARKED] = (0.3, -0.2, 0.4)
    hand.command(v)
    out = _run(hand, 300)
    assert np.all(out[:, PARKED] == 0.0)
    np.testing.assert_allclose(out[-1, ACTIVE], v[ACTIVE], atol=1e-12)
    assert hand.counters["parked_ignored"] == 1
    hand.command(_active_setpoint(0.2))  # parked entries zero: not counted
    _run(hand, 1)
    assert hand.counters["parked_ignored"] == 1
    assert hand.counters["accepted"] == 2


@pytest.mark.parametrize(
    "bad",
    [
        np.full(7, np.nan),
        np.array([0, 0, np.inf, 0, 0, 0, 0.0]),
        np.zeros(6),
        np.zeros(8),
        np.zeros((7, 1)),
        [],
    ],
)
def test_bad_setpoints_raise(bad) -> None:
    hand = SDH2VelocityController()
    hand.command(_active_setpoint(0.1))
    with pytest.raises(SDH2Error):
        hand.command(bad)
    assert isinstance(SDH2Error("x"), ValueError)
    np.testing.assert_array_equal(hand.pending, _active_setpoint(0.1))  # kept
    assert hand.counters["overwritten"] == 0


def test_reset_zeroes_state() -> None:
    hand = SDH2VelocityController()
    hand.command(_active_setpoint(0.5))
    _run(hand, 50)
    hand.command(_active_setpoint(-0.5))  # pending at reset time
    hand.reset()
    assert np.all(hand.velocity == 0.0) and np.all(hand.setpoint == 0.0)
    assert hand.pending is None and hand.time == 0.0
    assert hand.last_accept_time == -np.inf
    assert np.all(hand.step(DT) == 0.0)  # the forgotten command never takes effect
    hand.command(_active_setpoint(0.1))  # and a new one is taken at once
    hand.step(DT)
    np.testing.assert_array_equal(hand.setpoint, _active_setpoint(0.1))


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    st.lists(
        st.tuples(
            st.integers(min_value=0, max_value=30),
            st.lists(st.floats(-4.0, 4.0), min_size=7, max_size=7),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_never_exceeds_velocity_or_acceleration_limits(schedule) -> None:
    hand = SDH2VelocityController()
    prev = hand.velocity.copy()
    for n_steps, v in schedule:
        hand.command(v)
        for _ in range(n_steps):
            out = hand.step(DT)
            assert np.all(np.abs(out) <= QD_MAX + 1e-12)
            assert np.all(np.abs(out - prev) <= QDD_MAX * DT + 1e-12)
            assert np.all(out[PARKED] == 0.0)
            prev = out.copy()
