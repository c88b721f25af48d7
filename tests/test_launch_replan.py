"""The re-plan from rest in the plan lead (issue 17, ``launcher.replan``): the pure check
against an independent model of the motion, the deterministic lockstep's shell with
mocked peers (which estimates it decides, what it asks, what it keeps), the planner's
refusal of a late re-plan, and the summary's line."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from launcher import sync_episode
from launcher.replan import (
    REPLAN_MARGIN_S,
    REPLAN_SHIFT_M,
    SOLVE_FACTOR,
    check_time,
    note_replan,
    predicted_position,
    replan_block,
    replan_check,
    wants_replan_check,
)
from launcher.summary import summary
from schemas.planning import PlanRequest
from schemas.types import Pose
from services.planner.messages import failure_plan
from services.planner.node import START_MARGIN_S, late_for_replan
from tests.test_launch_summary import recorded

T_START = 5.0  # [s sim] the plan's start
T_GRASP = 7.5  # [s sim] its grasp segment's start


def _estimate(p, v=(0.03, 0.0, 0.0), turn=None, episode: int = 1, rough: bool = False):
    return SimpleNamespace(
        pose_obj_in_base=Pose(position=list(p), quat_wxyz=[1.0, 0.0, 0.0, 0.0]),
        linear_velocity=None if v is None else list(v), angular_velocity=[0.0, 0.0, 0.0],
        turn_rate=turn, episode=episode, rough=rough)


def _plan(revision: int = 1, t_start: float = T_START, t_grasp: float = T_GRASP):
    segs = [SimpleNamespace(name="approach", t_start=t_start, duration=t_grasp - t_start),
            SimpleNamespace(name="grasp", t_start=t_grasp, duration=0.5),
            SimpleNamespace(name="retreat", t_start=t_grasp + 0.5, duration=4.0)]
    return SimpleNamespace(ok=True, revision=revision, segments=segs, failure=None)


def test_the_predicted_position_is_the_motion_of_an_independent_model() -> None:
    """Constant velocity: p + v dt; constant turn: a point on the circle of radius
    |v| / omega about the centre left of v (closed form, not models.prediction's)."""
    p0, v = np.array([0.6, 0.1, 0.2]), np.array([0.03, 0.01, 0.0])
    assert predicted_position(_estimate(p0, v), 2.0, 4.5) == pytest.approx(p0 + 2.5 * v)
    assert predicted_position(_estimate(p0, v), 2.0, 1.0) == pytest.approx(p0)  # no past
    assert predicted_position(_estimate(p0, None), 2.0, 9.0) == pytest.approx(p0)
    w, dt = 0.3, 2.0
    r = np.hypot(*v[:2]) / w
    normal = np.array([-v[1], v[0], 0.0]) / np.hypot(*v[:2])  # left of v, turning ccw
    centre = p0 + r * normal
    c, s = math.cos(w * dt), math.sin(w * dt)
    rel = p0 - centre
    expected = centre + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], 0.0])
    got = predicted_position(_estimate(p0, v, turn=w), 1.0, 1.0 + dt)
    assert got == pytest.approx(expected, abs=1e-9)


def test_the_check_measures_the_aims_shift_at_the_plans_grasp_time() -> None:
    p0 = np.array([0.6, 0.0, 0.2])
    plan = _plan()
    same = replan_check(plan, _estimate(p0), 2.0, _estimate(p0 + [0.015, 0, 0]), 2.5)
    assert same.shift_m == pytest.approx(0.0, abs=1e-12) and not same.replan  # on its line
    dv = 0.006  # [m/s] a velocity 6 mm/s off: 6 mm/s x 5 s to the grasp = 30 mm
    off = replan_check(plan, _estimate(p0), 2.0, _estimate(p0 + [0.015, 0, 0],
                                                          (0.03, dv, 0.0)), 2.5)
    assert off.shift_m == pytest.approx(dv * (T_GRASP - 2.5)) and off.replan
    assert off.t_grasp == T_GRASP and off.record()["shift_mm"] == pytest.approx(30.0)
    small = replan_check(plan, _estimate(p0), 2.0, _estimate(p0 + [0.015, 0.009, 0]), 2.5)
    assert small.shift_m == pytest.approx(0.009) and not small.replan  # below 10 mm
    assert REPLAN_SHIFT_M == pytest.approx(0.010)


def test_the_check_time_leaves_room_for_a_solve_where_the_sim_runs_on() -> None:
    assert check_time(5.0, True, 2.0) == pytest.approx(5.0 - REPLAN_MARGIN_S)
    assert check_time(5.0, False, 2.0) == pytest.approx(5.0 - REPLAN_MARGIN_S
                                                        - SOLVE_FACTOR * 2.0)
    on = SimpleNamespace(replan="on")
    assert wants_replan_check(on, _estimate((0.6, 0, 0.2)))
    assert not wants_replan_check(on, _estimate((0.6, 0, 0.2), None))  # a still object
    assert not wants_replan_check(SimpleNamespace(replan="off"), _estimate((0.6, 0, 0.2)))


def test_a_refused_replan_is_counted_and_keeps_nothing() -> None:
    record = replan_block(4.8)
    check = replan_check(_plan(), _estimate((0.6, 0, 0.2)), 2.0,
                         _estimate((0.6, 0.05, 0.2)), 4.8)
    assert not note_replan(record, failure_plan("r", 3, "late", "too late"), check)
    assert record["asked"] == 1 and record["made"] == 0
    assert record["refused"] == "(late) too late"
    assert note_replan(record, _plan(revision=4), check)
    assert record["made"] == 1 and record["new_revision"] == 4


def test_the_planner_refuses_a_replan_that_would_start_late() -> None:
    assert late_for_replan(5.0, None, 100.0) is None  # not a re-plan: a late start is fine
    assert late_for_replan(5.0, 5.0, None) is None  # lockstep: the sim waited
    assert "after 5.000 s" in late_for_replan(5.2, 5.0, None)
    assert late_for_replan(5.0, 5.0, 5.0 - START_MARGIN_S - 0.01) is None
    assert "before the latest start" in late_for_replan(5.0, 5.0, 5.0 - START_MARGIN_S + 0.01)


class _Obs:
    """The observer as the lockstep shell uses it: estimates in order, joints, a log."""

    def __init__(self, estimates) -> None:
        self.estimates = list(estimates)
        self.logged: list[str] = []

    def next_estimate(self, timeout: float):
        return self.estimates.pop(0) if self.estimates else None

    def state_at(self, stamp: float):
        return SimpleNamespace(q=[0.1] * 7)

    def sim_time(self) -> float:
        return 0.0

    def log_replan(self, check, what: str) -> None:
        self.logged.append(what)


class _Bus:
    def __init__(self, reply) -> None:
        self.reply, self.asked = reply, []

    def query(self, key, request, stamp=None, timeout=None):
        self.asked.append((request, stamp))
        return None, self.reply


class _Progress:
    episode = 1

    def __init__(self) -> None:
        self.decided_on: list[float] = []

    def decided(self, stamp: float, final: bool = False) -> None:
        self.decided_on.append(stamp)


def _args():
    return SimpleNamespace(observe_timeout=1.0, plan_timeout=1.0, q0="a", plan_lead=3.0)


def _lead(shifted: bool, reply) -> tuple:
    """The lead of a plan asked at 2.0 s: estimates every 0.1 s up to the start, the
    later ones moving off the line (``shifted``) or along it."""
    p0 = np.array([0.6, 0.0, 0.2])
    est_plan = _estimate(p0)
    items = []
    for k in range(1, 30):
        s = 2.0 + 0.1 * k
        vy = 0.01 if shifted else 0.0  # 10 mm/s sideways: 50+ mm at the grasp
        items.append((s, True, _estimate(p0 + [0.03 * (s - 2.0), 0, 0], (0.03, vy, 0.0))))
    obs, bus, progress = _Obs(items), _Bus(reply), _Progress()
    result: dict = {}
    out = sync_episode._replan_in_lead(bus, obs, _args(), "run", result, lambda: None,
                                       progress, _plan(), np.eye(4), 2.0, est_plan)
    return out, result, bus, obs, progress


def test_the_lockstep_decides_the_lead_and_replans_once_at_the_check() -> None:
    new = _plan(revision=7)
    (plan, _H, s_last), result, bus, obs, progress = _lead(True, new)
    t_check = T_START - REPLAN_MARGIN_S
    assert s_last == pytest.approx(2.0 + 0.1 * round((t_check - 2.0) / 0.1))
    assert all(s < t_check for s in progress.decided_on)  # each one before the check
    assert len(progress.decided_on) == len([k for k in range(1, 30)
                                            if 2.0 + 0.1 * k < t_check - 1e-9])
    assert len(bus.asked) == 1
    request, stamp = bus.asked[0]
    assert isinstance(request, PlanRequest) and stamp == pytest.approx(s_last)
    assert request.t_start == T_START and request.options.latest_start_s == T_START
    assert request.pose_stamp == pytest.approx(s_last)
    assert plan.revision == 7 and result["replan"]["made"] == 1
    assert result["plan_estimate_stamp_s"] == pytest.approx(s_last)
    assert result["replan"]["checks"][0]["shift_mm"] > 1e3 * REPLAN_SHIFT_M
    assert obs.logged == ["re-planned"]


def test_the_lockstep_keeps_its_plan_when_the_aim_stays_or_the_replan_is_refused() -> None:
    (plan, _H, _), result, bus, obs, _ = _lead(False, _plan(revision=9))
    assert plan.revision == 1 and not bus.asked and result["replan"]["made"] == 0
    assert result["replan"]["checks"][0]["shift_mm"] < 1.0 and obs.logged == ["the plan kept"]
    refused = failure_plan("run-replan", 9, "4.30", "no IK")
    (plan, _H, _), result, bus, obs, _ = _lead(True, refused)
    assert plan.revision == 1 and len(bus.asked) == 1
    assert result["replan"]["refused"] == "(4.30) no IK"
    assert "plan_estimate_stamp_s" not in result  # the first plan's stamp stays the caller's
    assert obs.logged == ["the re-plan refused"]


def test_the_summary_says_a_replan_and_a_refusal() -> None:
    made = recorded(replan={**replan_block(4.8), "made": 1, "asked": 1,
                            "checks": [{"shift_mm": 42.0, "replan": True}]})
    line = summary(made, Path("r.json")).splitlines()[0]
    assert "re-planned in the plan lead (the aim moved 42.0 mm)" in line
    refused = recorded(replan={**replan_block(4.8), "asked": 1, "refused": "(late) x"})
    assert "a re-plan was refused ((late) x): the first plan ran" in summary(
        refused, Path("r.json")).splitlines()[0]


def test_bench_lead_shift_reads_the_aims_shift_from_a_recorded_run(tmp_path, monkeypatch
                                                                    ) -> None:
    """bench.lead_shift: the plan request's estimate against the later ones, in the lead
    (before the executed plan's start) and in segment 1, at that plan's grasp time."""
    import json

    from bench import lead_shift

    p0 = np.array([0.6, 0.0, 0.2])
    messages = [SimpleNamespace(key="estimator/object_pose", message=_estimate(p0),
                                envelope=SimpleNamespace(stamp=2.0, valid=True)),
                SimpleNamespace(key="planner/plan_request", message=None,
                                envelope=SimpleNamespace(stamp=2.0, valid=True))]
    for s, vy in ((3.0, 0.004), (4.5, 0.008), (6.0, 0.012)):  # [s], [m/s] sideways
        messages.append(SimpleNamespace(
            key="estimator/object_pose", message=_estimate(p0 + [0.03 * (s - 2.0), 0, 0],
                                                           (0.03, vy, 0.0)),
            envelope=SimpleNamespace(stamp=s, valid=True)))
    messages.append(SimpleNamespace(key="planner/plan", message=_plan(),
                                    envelope=SimpleNamespace(stamp=2.0, valid=True)))
    monkeypatch.setattr(lead_shift, "read_messages", lambda path: iter(messages))
    (tmp_path / "result.json").write_text(json.dumps({
        "grasp_point_error_mm": 3.0, "success": True, "replan": {"made": 0},
        "service_counters": {"planner": {"updates_published": 5, "updates_failed_qp": 1}}}))
    row = lead_shift.lead_shifts(tmp_path)
    assert row["start_s"] == T_START and row["grasp_s"] == T_GRASP
    assert row["lead_shift_max_mm"] == pytest.approx(1e3 * 0.008 * (T_GRASP - 4.5))
    assert row["lead_shift_end_mm"] == pytest.approx(1e3 * 0.008 * (T_GRASP - 4.5))
    assert row["segment1_shift_max_mm"] == pytest.approx(1e3 * 0.012 * (T_GRASP - 6.0))
    assert row["updates_failed_qp"] == 1 and row["replanned"] is False
