"""Judging an episode (launcher.evaluation) on the logged streams of a recorded run: the
success rule, the errors at the finger closing from the nearest samples, the counts
during T1 with copies of an update counted once, the update times, the fault reason."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.convert import matrix_from_pose  # noqa: E402
from launcher.evaluation import (  # noqa: E402
    LIFT_SUCCESS,
    estimate_error,
    evaluate,
    grasp_errors,
    judge_episode,
    plan_durations,
    t1_counts,
    update_wall_stats,
)
from models.robot import Robot  # noqa: E402
from models.robot_description import FINGERTIP_LINKS  # noqa: E402
from models.rotations import rot_z  # noqa: E402
from tests.fixtures import launch_recorded  # noqa: E402

T_GRASP = 7.222000064  # [s sim] start of the recorded plan's grasp segment


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def with_final_truth(obs, *, dz: float | None = None, links: tuple[str, ...] | None = None):
    """``obs`` whose newest truth has the object at ``dz`` [m] above its first pose and/or
    only the contacts of ``links``."""
    stamp, truth = obs.truth
    update = {}
    if dz is not None:
        p = list(obs.first_truth.pose_obj_in_base.position)
        p[2] += dz
        update["pose_obj_in_base"] = truth.pose_obj_in_base.model_copy(update={"position": p})
    if links is not None:
        update["contacts"] = [c for c in truth.contacts if c.link in links]
    obs.truth = (stamp, truth.model_copy(update=update))
    return obs


def test_the_recorded_run_is_judged_as_it_was(robot: Robot) -> None:
    """The trimmed logs give the figures the run wrote into its result."""
    rec = launch_recorded.result()
    out = judge_episode(launch_recorded.observer(), robot, launch_recorded.plan(),
                        launch_recorded.H_est(), [])
    assert out["success"] is True and "reason" not in out
    assert out["held_between_fingers"] is True
    assert out["contact_links"] == sorted(FINGERTIP_LINKS) == rec["contact_links"]
    for key in ("lift_height_m", "grasp_point_error_mm"):
        assert out[key] == pytest.approx(rec[key], abs=1e-5), key
    for key in ("estimate_error_at_plan", "estimate_error_at_grasp"):
        for k, v in rec[key].items():
            assert out[key][k] == pytest.approx(v, abs=1e-5), (key, k)
    assert out["object_pose"]["position"] == pytest.approx(rec["object_pose"]["position"],
                                                           abs=1e-6)
    assert (out["n_measurements_T1"], out["n_traj_updates_T1"]) == (40, 49)
    assert (rec["n_measurements_T1"], rec["n_traj_updates_T1"]) == (40, 49)
    # once the fingers closed (T1 + T2): the same error, at the swing's end
    swing = next(s for s in launch_recorded.plan().segments if s.name == "grasp")
    at_end = grasp_errors(launch_recorded.observer(), robot, swing.t_start + swing.duration)
    assert out["grasp_point_error_closed_mm"] == at_end["grasp_point_error_mm"]
    assert out["grasp_point_error_closed_mm"] != pytest.approx(out["grasp_point_error_mm"])


@pytest.mark.parametrize("links", [(FINGERTIP_LINKS[0],), (FINGERTIP_LINKS[1],), ()])
def test_no_success_without_both_fingertip_contacts(links: tuple[str, ...]) -> None:
    out = evaluate(with_final_truth(launch_recorded.observer(), links=links))
    assert out["held_between_fingers"] is False and out["success"] is False
    assert out["lift_height_m"] > 0.4  # lifted all the same
    assert out["contact_links"] == sorted(links)


def test_no_success_below_the_lift_threshold() -> None:
    assert LIFT_SUCCESS == 0.05
    low = evaluate(with_final_truth(launch_recorded.observer(), dz=0.049))
    assert low["held_between_fingers"] is True and low["success"] is False
    assert low["lift_height_m"] == pytest.approx(0.049)
    enough = evaluate(with_final_truth(launch_recorded.observer(), dz=0.0501))
    assert enough["success"] is True
    dropped = evaluate(with_final_truth(launch_recorded.observer(), dz=-0.02))
    assert dropped["success"] is False and dropped["lift_height_m"] == pytest.approx(-0.02)


def test_without_truth_there_is_no_success() -> None:
    obs = launch_recorded.observer()
    obs.truth = None
    assert evaluate(obs) == {"success": False, "reason": "no truth received"}
    obs = launch_recorded.observer()
    obs.first_truth = None
    assert evaluate(obs) == {"success": False, "reason": "no truth received"}


def test_grasp_errors_take_the_samples_nearest_to_the_closing(robot: Robot) -> None:
    """Estimates offset from the (one) truth by a known translation: the error names the
    sample that was taken, on either side of the grasp time."""
    obs = launch_recorded.observer()
    H_true = obs.truth_log[5][1]
    obs.truth_log = [(T_GRASP, H_true)]

    def offset(mm: float) -> np.ndarray:
        H = H_true.copy()
        H[0, 3] += mm * 1e-3
        return H

    obs.estimate_log = [(T_GRASP + dt, offset(mm)) for dt, mm in
                        ((-0.30, 30.0), (-0.04, 4.0), (0.05, 5.0), (0.50, 50.0))]
    err = grasp_errors(obs, robot, T_GRASP)["estimate_error_at_grasp"]
    assert err["translation_mm"] == pytest.approx(4.0)
    assert err["rotation_deg"] == pytest.approx(0.0, abs=1e-6)
    later = grasp_errors(obs, robot, T_GRASP + 0.02)["estimate_error_at_grasp"]
    assert later["translation_mm"] == pytest.approx(5.0)


def test_grasp_point_error_uses_the_nearest_joint_state(robot: Robot) -> None:
    """|G - g| from the joint state nearest to the closing; a state of half a second
    earlier (the hand still approaching) gives another figure."""
    obs = launch_recorded.observer()
    near = min(obs.state_log, key=lambda e: abs(e[0] - T_GRASP))
    far = obs.state_log[0]
    recorded = launch_recorded.result()["grasp_point_error_mm"]
    obs.state_log = [(T_GRASP - 0.3, far[1], far[2]), (T_GRASP + 0.02, near[1], near[2])]
    assert grasp_errors(obs, robot, T_GRASP)["grasp_point_error_mm"] == pytest.approx(
        recorded, abs=1e-5)
    obs.state_log = [(T_GRASP - 0.02, far[1], far[2]), (T_GRASP + 0.3, near[1], near[2])]
    assert abs(grasp_errors(obs, robot, T_GRASP)["grasp_point_error_mm"] - recorded) > 1.0


def test_grasp_errors_without_logs_are_left_out(robot: Robot) -> None:
    obs = launch_recorded.observer()
    obs.truth_log = []
    assert grasp_errors(obs, robot, T_GRASP) == {}
    obs = launch_recorded.observer()
    obs.estimate_log = []
    assert set(grasp_errors(obs, robot, T_GRASP)) == {"grasp_point_error_mm"}
    obs = launch_recorded.observer()
    obs.state_log = []
    assert set(grasp_errors(obs, robot, T_GRASP)) == {"estimate_error_at_grasp"}


def test_t1_counts_count_each_revision_once() -> None:
    """Injected update faults send copies of the same revisions: they count once."""
    obs = launch_recorded.observer()
    plan = launch_recorded.plan()
    assert t1_counts(obs, plan) == {"n_measurements_T1": 40, "n_traj_updates_T1": 49,
                                    "n_traj_updates_T2": 0}  # a still object
    obs.traj_updates = obs.traj_updates + obs.traj_updates[:10] + obs.traj_updates[-3:]
    assert t1_counts(obs, plan)["n_traj_updates_T1"] == 49


def test_t1_counts_only_inside_the_approach_segment() -> None:
    obs = launch_recorded.observer()
    plan = launch_recorded.plan()
    t1 = next(s for s in plan.segments if s.name == "approach")
    a, b = t1.t_start, t1.t_start + t1.duration
    stamp, update = obs.traj_updates[0]
    obs.traj_updates = [(stamp, update.model_copy(update={"revision": r, "valid_from": t}))
                        for r, t in ((1, a - 1e-3), (2, a), (3, b), (4, b + 1e-3), (5, 9.0))]
    obs.measurements = [a - 1e-3, a, (a + b) / 2, b, b + 1e-3]
    t2 = next(s for s in plan.segments if s.name == "grasp")
    assert 9.0 > t2.t_start + t2.duration  # revision 5 is after the swing
    assert t1_counts(obs, plan) == {"n_measurements_T1": 3, "n_traj_updates_T1": 2,
                                    "n_traj_updates_T2": 1}  # revision 4, in the swing
    no_approach = plan.model_copy(update={"segments": [s for s in plan.segments
                                                       if s.name != "approach"]})
    assert t1_counts(obs, no_approach) == {}


def test_update_wall_stats_of_the_recorded_run() -> None:
    obs = launch_recorded.observer()
    rec = launch_recorded.result()["online_update_wall_ms"]
    stats = update_wall_stats(obs)
    assert stats["n"] == rec["n"] == 49
    assert stats["median"] == pytest.approx(rec["median"], abs=1e-5)
    assert stats["p95"] == pytest.approx(rec["p95"], abs=1e-5)
    walls = [u.compute_wall_ms for _, u in obs.traj_updates]
    assert stats["median"] == pytest.approx(np.median(walls))


def test_update_wall_stats_count_revisions_once_and_skip_missing_times() -> None:
    obs = launch_recorded.observer()
    before = update_wall_stats(obs)
    obs.traj_updates = obs.traj_updates + obs.traj_updates[:20]  # copies of 20 revisions
    assert update_wall_stats(obs) == before
    obs.traj_updates = [(s, u.model_copy(update={"compute_wall_ms": None}))
                        for s, u in obs.traj_updates[:5]] + obs.traj_updates[5:49]
    assert update_wall_stats(obs)["n"] == 44
    obs.traj_updates = obs.traj_updates[:5]
    assert update_wall_stats(obs) == {"n": 0, "median": None, "p95": None}


def test_estimate_error_against_the_initial_true_pose() -> None:
    first = launch_recorded.observer().first_truth
    H_true = matrix_from_pose(first.pose_obj_in_base)
    assert estimate_error(H_true, first) == pytest.approx(
        {"translation_mm": 0.0, "rotation_deg": 0.0}, abs=1e-6)
    assert estimate_error(launch_recorded.H_est(), first) == pytest.approx(
        launch_recorded.result()["estimate_error_at_plan"], abs=1e-5)
    H = H_true.copy()
    H[:3, 3] += [3e-3, -4e-3, 0.0]
    assert estimate_error(H, first)["translation_mm"] == pytest.approx(5.0, abs=0.1)
    H = H_true.copy()
    H[:3, :3] = rot_z(np.deg2rad(10.0)) @ H_true[:3, :3]
    err = estimate_error(H, first)
    assert err["rotation_deg"] == pytest.approx(10.0, abs=0.1)


def test_plan_durations_of_the_recorded_plan() -> None:
    plan = launch_recorded.plan()
    d = plan_durations(plan)
    assert d == pytest.approx({"T1": 4.0, "T2": 0.5, "T3": 4.0}, abs=1e-6)
    short = plan.model_copy(update={"segments": [s for s in plan.segments
                                                 if s.name != "retreat"]})
    assert plan_durations(short)["T3"] is None


def test_a_failure_after_injected_faults_names_them(robot: Robot) -> None:
    plan, H_est = launch_recorded.plan(), launch_recorded.H_est()
    vision = {"fault": "kill:vision@4", "service": "vision"}
    controller = {"fault": "kill:controller@5", "service": "controller"}

    def judged(faults: list[dict], links=()):
        obs = with_final_truth(launch_recorded.observer(), links=links)
        return judge_episode(obs, robot, plan, H_est, faults)

    out = judged([vision])
    assert out["success"] is False
    assert out["reason"] == "grasp failed after the injected fault(s) kill:vision@4"
    out = judged([vision, controller])
    assert out["reason"] == ("grasp failed after the injected fault(s) kill:vision@4, "
                             "kill:controller@5 (the restarted controller could not "
                             "resume the plan: the arm is held)")
    assert "reason" not in judged([])  # a plain failure: the figures say why
    held = judged([vision], links=FINGERTIP_LINKS)  # a success despite the fault
    assert held["success"] is True and "reason" not in held


def test_no_truth_stays_the_reason_with_faults_and_a_plan_without_grasp(robot: Robot) -> None:
    """Without any truth the reason says so even after injected faults (the fault did not
    make the grasp fail: nothing can be judged); a plan without a grasp segment is judged
    without the grasp-time errors instead of raising."""
    from launcher.observer import Observer

    plan, H_est = launch_recorded.plan(), launch_recorded.H_est()
    out = judge_episode(Observer(), robot, plan, H_est,
                        [{"fault": "kill:vision@4", "service": "vision"}])
    assert out["reason"] == "no truth received"
    no_grasp = plan.model_copy(update={"segments": [s for s in plan.segments
                                                    if s.name != "grasp"]})
    out = judge_episode(launch_recorded.observer(), robot, no_grasp, H_est, [])
    assert "grasp_point_error_mm" not in out and "estimate_error_at_plan" in out
