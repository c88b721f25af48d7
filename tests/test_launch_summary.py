"""The one-screen summary of ``make run`` (launcher.summary): every field, the caveats of
the first line, the unsafe events, and "-" (never "None") for whatever is missing."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.evaluation import realism_block, realtime_block  # noqa: E402
from launcher.profile import PROFILES  # noqa: E402
from launcher.summary import (  # noqa: E402
    caveats,
    cpu_text,
    realism_text,
    realtime_text,
    summary,
    unsafe_events_text,
)
from tests.fixtures import launch_recorded  # noqa: E402

UNSAFE = {"total": 3, "counts": {"torque_saturation": 2, "support_collision": 1,
                                 "object_force": 0},
          "events": [{"kind": "torque_saturation", "t_sim": 5.123, "detail": "joint 2"},
                     {"kind": "torque_saturation", "t_sim": 5.4, "detail": "joint 2"},
                     {"kind": "support_collision", "t_sim": 7.8, "detail": "link 4"}]}


def recorded(**changes: object) -> dict:
    """The recorded run's result with ``changes`` (it ran in the world before issue 13:
    the ideal profile)."""
    r = launch_recorded.result()
    r.setdefault("realism", realism_block(PROFILES["ideal"], "ideal", r["seed"]))
    # it ran before the realtime block (issue 15): the block of its sim counters
    r.setdefault("realtime", realtime_block(r["mode"], r["service_counters"]["sim"]))
    # and before the plan lead was in the result: its plan started 3 s after its estimate
    r.setdefault("plan_lead_s", 3.0)
    r.update(changes)
    return r


def test_summary_of_the_recorded_run_prints_every_field() -> None:
    r = recorded(unsafe_events=UNSAFE)
    lines = summary(r, Path("runs/x/result.json")).splitlines()
    rerun = Path(sys.executable).with_name("rerun")
    assert lines == [
        "grasp SUCCEEDED (with 4 deadline misses, 3 unsafe events (torque_saturation, "
        "support_collision))",
        "  realism profile ideal (1 of 14 effects on: object.online_updates)",
        "  start (6.1a), seed 2, lockstep, camera scale 0.5",
        "  lifted 0.475 m, held between the fingers: yes",
        "  T1 / T2 / T3 = 4.00 / 0.50 / 4.00 s, offline plan 1.91 s wall, plan lead 3 s",
        "  |G - g| at finger closing 0.70 mm; estimate error 0.54 mm / 0.32 deg",
        "  186 Kalman updates, 49 trajectory updates (median 2.3 ms, p95 8.8 ms)",
        "  deadline misses 4, unsafe events 3 (torque_saturation 2 from 5.12 s, "
        "support_collision 1 from 7.80 s), restarts none, faults none",
        "  loop lockstep: 18507 ticks, fresh torque - (- without), 0 overruns, max lateness -,"
        " 0 watchdog holds",
        "  wall 50.0 s; CPU -",
        "result: runs/x/result.json",
        f"recording: run.rrd (verified: yes; open with {rerun} run.rrd)",
        "plots: plots/",
    ]


def test_summary_of_a_success_names_the_figures() -> None:
    r = {"success": True, "q0": "b", "seed": 7, "mode": "realtime", "camera_scale": 1.0,
         "lift_height_m": 0.475, "held_between_fingers": True, "T1": 4.0, "T2": 0.5,
         "T3": 4.0, "offline_plan_wall_s": 0.93, "grasp_point_error_mm": 0.09,
         "estimate_error_at_grasp": {"translation_mm": 0.19, "rotation_deg": 0.14},
         "n_kf_updates": 144, "n_traj_updates": 27,
         "online_update_wall_ms": {"median": 2.0, "p95": 6.5}, "deadline_misses": 0,
         "unsafe_events": {"total": 0, "counts": {}, "events": []},
         "restarts": {"sim": 0, "vision": 1}, "faults_injected": [
             {"fault": "kill:vision@4"}], "wall_s": 49.5, "rrd": "/x/run.rrd",
         "rrd_verified": False,
         "observation_moves": [{"reason": "planner: (4.44e)", "source": "pose"}],
         "realtime": realtime_block("realtime", {"steps": 12000, "ticks_fresh_torque": 11990,
                                                 "realtime_overruns": 0, "watchdog_holds": 0,
                                                 "max_lateness_us": 900})}
    text = summary(r, Path("/x/result.json"))
    # a success that needed a restart after an injected fault says so on its first line
    assert text.splitlines()[0] == ("grasp SUCCEEDED (with 1 restarts, 1 injected faults, "
                                    "1 observation move first)")
    for part in ("start (6.1b), seed 7, realtime, camera scale 1, "
                 "looked again (planner: (4.44e): pose view)",
                 "lifted 0.475 m", "4.00 / 0.50 / 4.00 s", "offline plan 0.93 s wall",
                 "|G - g| at finger closing 0.09 mm", "estimate error 0.19 mm / 0.14 deg",
                 "144 Kalman updates, 27 trajectory updates (median 2.0 ms, p95 6.5 ms)",
                 "deadline misses 0, unsafe events 0, restarts {'vision': 1}, "
                 "faults ['kill:vision@4']", "wall 49.5 s", "result: /x/result.json",
                 "recording: /x/run.rrd (verified: no;"):
        assert part in text, part
    assert len(text.splitlines()) <= 12  # one screen


def test_summary_of_an_early_failure_has_no_holes() -> None:
    text = summary({"success": False, "reason": "timed out waiting for heartbeats"},
                   Path("r.json"))
    assert text.startswith("grasp FAILED: timed out waiting for heartbeats\n")
    assert "lifted - m" not in text and "lifted -," in text
    assert "start -, seed -, -, camera scale -" in text
    assert "unsafe events -," in text
    assert "realism profile -\n" in text
    assert "None" not in text and "?" not in text


#: result field -> what the summary prints when it is missing
MISSING = {
    "q0": "start -,", "seed": "seed -,", "mode": "seed 2, -, camera", "camera_scale":
    "camera scale -\n", "lift_height_m": "lifted -,", "held_between_fingers": "fingers: -\n",
    "T1": "= - / 0.50", "T2": "4.00 / - / 4.00", "T3": "0.50 / - s",
    "offline_plan_wall_s": "offline plan - wall", "plan_lead_s": "plan lead -\n",
    "grasp_point_error_mm": "closing -;",
    "estimate_error_at_grasp": "estimate error - / -\n", "n_kf_updates": "  - Kalman",
    "n_traj_updates": ", - trajectory", "online_update_wall_ms": "(median -, p95 -)",
    "deadline_misses": "deadline misses -,", "unsafe_events": "unsafe events -,",
    "restarts": "restarts none,", "faults_injected": "faults none\n", "wall_s": "wall -;",
    "cpu_s": "CPU -\n",
    "rrd_verified": "(verified: -;", "realism": "realism profile -\n",
    "realtime": "  loop -\n",
}


@pytest.mark.parametrize("field", sorted(MISSING))
@pytest.mark.parametrize("how", ["absent", "None"])
def test_a_missing_field_prints_a_dash_never_none(field: str, how: str) -> None:
    r = recorded(unsafe_events=UNSAFE, cpu_s={"sim": 1.0, "total": 1.0})
    if how == "absent":
        del r[field]
    else:
        r[field] = None
    text = summary(r, Path("r.json"))
    assert "None" not in text
    assert MISSING[field] in text, text
    assert len(text.splitlines()) == 13  # no line goes missing with its field


@pytest.mark.parametrize("bad", ["12", 3.5, True, [1], {"a": 1}])
def test_a_count_of_the_wrong_type_prints_a_dash(bad: object) -> None:
    text = summary(recorded(n_kf_updates=bad, deadline_misses=bad, seed=bad), Path("r.json"))
    assert "  - Kalman updates" in text and "deadline misses -," in text
    assert "seed -," in text


def test_unsafe_events_by_kind_with_the_time_of_the_first() -> None:
    assert unsafe_events_text(UNSAFE) == ("3 (torque_saturation 2 from 5.12 s, "
                                          "support_collision 1 from 7.80 s)")
    # the events are capped (first ones only): a kind whose events were cut has no time
    capped = {"total": 5, "counts": {"torque_rate": 4, "object_knocked": 1},
              "events": [{"kind": "torque_rate", "t_sim": 1.0, "detail": ""}]}
    assert unsafe_events_text(capped) == "5 (torque_rate 4 from 1.00 s, object_knocked 1)"
    assert unsafe_events_text({"total": 0, "counts": {}, "events": []}) == "0"
    for missing in (None, {}, {"total": None}, "3", {"total": "3"}):
        assert unsafe_events_text(missing) == "-"


def test_caveats_name_the_unsafe_kinds_and_ignore_the_old_field() -> None:
    assert caveats({"unsafe_events": UNSAFE}) == [
        "3 unsafe events (torque_saturation, support_collision)"]
    assert caveats({"unsafe_events": {"total": 0, "counts": {"self_collision": 0},
                                      "events": []}}) == []
    assert caveats({"unsafe_events": {"total": 2}}) == ["2 unsafe events"]
    # unsafe_commands went away (it could never be non-zero): no longer a caveat
    assert caveats({"unsafe_commands": 5}) == []
    assert "unsafe commands" not in summary({"unsafe_commands": 5}, Path("r.json"))


def test_first_line_names_every_kind_of_trouble_of_a_success() -> None:
    """Deadline misses, unsafe events, restarts, saturation, failed and rejected updates,
    injected faults, an observation move: each makes the first line, none of them hides
    behind SUCCEEDED."""
    r = {"success": True, "deadline_misses": 4, "unsafe_events": UNSAFE,
         "restarts": {"sim": 0, "planner": 2, "vision": 1},
         "observation_moves": [{"reason": "a", "source": "search"}, {"reason": "b"}],
         "faults_injected": [{"fault": "kill:planner@3", "service": "planner"}],
         "service_counters": {"controller": {"torque_saturated": 3, "updates_rejected": 2},
                              "planner": {"updates_failed_ik": 1, "updates_failed_qp": 5,
                                          "updates_sent": 40},
                              "sim": {"realtime_overruns": 15035, "watchdog_holds": 6,
                                      "torque_stale": 33, "torque_rejected": 1,
                                      "torque_accepted": 5857}}}
    first = summary(r, Path("r.json")).splitlines()[0]
    assert first == ("grasp SUCCEEDED (with 4 deadline misses, 15035 realtime overruns, "
                     "6 watchdog holds, 34 stale or refused torque commands, 3 unsafe events "
                     "(torque_saturation, support_collision), 3 restarts, 3 saturated "
                     "torques, 6 failed online updates, 2 rejected online updates, "
                     "1 injected faults, 2 observation moves first)")
    clean = summary({"success": True, "deadline_misses": 0, "restarts": {"sim": 0}},
                    Path("r.json"))
    assert clean.splitlines()[0] == "grasp SUCCEEDED"
    failed = summary({"success": False, "reason": "planner failed", "deadline_misses": 1},
                     Path("r.json"))
    assert failed.splitlines()[0] == "grasp FAILED: planner failed (with 1 deadline misses)"


def test_the_realism_profile_is_named_with_what_is_on_or_off() -> None:
    every = len(PROFILES["realism"].switches())
    assert realism_text(realism_block(PROFILES["realism"], "realism", 0)) == (
        f"realism ({every} of {every} effects on)")
    custom = PROFILES["realism"].without("camera.noise", "object.online_updates")
    assert realism_text(realism_block(custom, "custom", 0)) == (
        f"custom ({every - 2} of {every} effects on; off: camera.noise, "
        "object.online_updates)")
    assert realism_text(None) == realism_text({}) == "-"
    text = summary(recorded(realism=realism_block(custom, "custom", 2)), Path("r.json"))
    assert text.splitlines()[1] == (f"  realism profile custom ({every - 2} of {every} "
                                    "effects on; off: camera.noise, object.online_updates)")


def test_cpu_per_service_largest_first_with_the_total() -> None:
    cpu = {"controller": 9.5, "sim": 58.04, "launch": 13.0, "vision": 3.2, "total": 83.74}
    assert cpu_text(cpu) == "83.7 s: sim 58.0, launch 13.0, controller 9.5, vision 3.2"
    assert cpu_text(None) == cpu_text({}) == "-"
    text = summary(recorded(cpu_s=cpu), Path("r.json"))
    assert "  wall 50.0 s; CPU 83.7 s: sim 58.0, launch 13.0," in text


#: the sim's counters of the issue's failed realtime run (seed 3 from (6.1a))
SIM_REALTIME_FAILED = {"steps": 15202, "ticks_fresh_torque": 3840, "realtime_overruns": 15178,
                       "max_lateness_us": 42017, "watchdog_holds": 16}


def test_realtime_block_from_the_sim_counters() -> None:
    rt = realtime_block("realtime", SIM_REALTIME_FAILED)
    assert rt == {"mode": "realtime", "ticks": 15202, "ticks_without_fresh_torque": 11362,
                  "fresh_torque_ratio": 3840 / 15202, "overruns": 15178,
                  "max_lateness_ms": 42.017, "watchdog_holds": 16, "held": False,
                  # a sim before the lateness histogram (common.lateness): not told
                  "lateness_histogram": None, "lateness_p50_ms": None,
                  "lateness_p95_ms": None, "lateness_p99_ms": None}
    good = {"steps": 10000, "ticks_fresh_torque": 9950, "realtime_overruns": 3,
            "max_lateness_us": 1500, "watchdog_holds": 0}
    assert realtime_block("realtime", good)["held"] is True
    assert realtime_block("realtime", {**good, "ticks_fresh_torque": 9949})["held"] is False
    assert realtime_block("realtime", {**good, "watchdog_holds": 1})["held"] is False
    assert realtime_block("realtime", {})["held"] is None  # nothing measured: unknown
    assert caveats({"mode": "realtime", "realtime": realtime_block("realtime", {})})[0] == (
        "real time not measured (no sim counters)")
    lock = realtime_block("lockstep", {**good, "max_lateness_us": 0})
    assert lock["held"] is None and lock["max_lateness_ms"] is None
    assert lock["ticks_without_fresh_torque"] == 50
    assert realtime_block(None, {"steps": True})["ticks"] is None  # a bool is no count


def test_a_run_that_did_not_hold_real_time_says_so_first_even_when_it_grasped() -> None:
    r = recorded(mode="realtime", realtime=realtime_block("realtime", SIM_REALTIME_FAILED))
    first = summary(r, Path("r.json")).splitlines()[0]
    assert first.startswith("grasp SUCCEEDED (with did NOT hold real time: fresh torque "
                            "25.26 %, max lateness 42.0 ms, ")
    assert caveats(r)[0].startswith("did NOT hold real time")
    assert realtime_text(r["realtime"]) == (
        "realtime: 15202 ticks, fresh torque 25.26 % (11362 without), 15178 overruns, "
        "max lateness 42.0 ms, 16 watchdog holds: did NOT hold real time")
    held = realtime_block("realtime", {"steps": 1000, "ticks_fresh_torque": 1000,
                                       "realtime_overruns": 0, "max_lateness_us": 800,
                                       "watchdog_holds": 0})
    r = recorded(mode="realtime", realtime=held, deadline_misses=0, unsafe_events=None)
    assert "real time" not in summary(r, Path("r.json")).splitlines()[0]
    assert realtime_text(held).endswith("0 watchdog holds: held real time")
    assert realtime_text(realtime_block("lockstep", {"steps": 5})).startswith(
        "lockstep: 5 ticks, fresh torque - (- without)")
