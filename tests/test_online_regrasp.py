"""Re-selection of the grasp angle online (issue 12 part 3): a moved object whose grasp
pose at the old phi_g is out of reach is absorbed by the nearest reachable phi_g
instead of dropping the update; counted and recorded by the online loop."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.bus import MemoryNetwork
from common.recording import Recorder, verify_recording
from models import ik as closed_form
from models.grasp_object import PHI_G_RANGE, random_object_pose
from models.trajectory import Segment
from schemas import topics
from schemas.perception import ObjectPoseEstimate
from schemas.types import Pose
from services.planner.grasp import grasp_candidates, transform_hand_to_camera
from services.planner.messages import outcome_to_plan
from services.planner.online import OnlineConfig, OnlineUpdater
from services.planner.online.regrasp import hand_motion, plan_grasp
from services.planner.online_node import OnlineUpdateLoop
from tests.waiting import OnlineLoopProbe, wait_until

T_START = 2.0
#: [m] the object moved this far along x (away from the base): the grasp pose at the
#: plan's phi_g = 0 leaves the reach, a steeper one stays in it (measured on seed 0)
FAR = 0.10


@pytest.fixture(scope="module")
def plan0(planned):
    """Pose 0, its default plan as a message starting at ``T_START``, and the outcome."""
    H = random_object_pose(0)
    out = planned(0)
    assert out.success
    return H, outcome_to_plan(out, "t", 1, T_START), out


def _far(H: np.ndarray) -> np.ndarray:
    Hn = H.copy()
    Hn[0, 3] += FAR
    return Hn


def _end_hand(up: OnlineUpdater, segs=None) -> tuple[np.ndarray, np.ndarray]:
    a = (segs or up.segments)["approach"]
    q = a.sample(np.array([a.t_end]))[0][:, 0]
    return q, up.robot.fk(q, "hand")


def test_plan_grasp_recovers_phi_and_frame() -> None:
    H = random_object_pose(3)
    for phi in (0.0, 0.3, 1.2):
        for cand in grasp_candidates(H, phi, transform_hand_to_camera()):
            g = plan_grasp(H, cand.transform_hand_to_base)
            assert g is not None and g.flipped == cand.flipped
            assert g.phi_g == pytest.approx(phi, abs=1e-9)
            # same angle: the hand poses move with the object alone
            Hn = H.copy()
            Hn[:3, 3] += [0.01, -0.02, 0.005]
            assert np.allclose(hand_motion(Hn, phi, H, phi, cand.flipped),
                               Hn @ np.linalg.inv(H), atol=1e-12)
    off = np.eye(4)
    off[:3, 3] = [0.5, 0.0, 0.3]
    assert plan_grasp(H, off) is None


def test_out_of_reach_target_is_absorbed_by_reselection(plan0) -> None:
    H, plan, outcome = plan0
    up = OnlineUpdater()
    up.reset(plan, H)
    assert up.phi_approach == pytest.approx(outcome.phi_g, abs=1e-9)
    Hn = _far(H)
    q_end, hand = _end_hand(up)
    with pytest.raises(closed_form.Unreachable):  # the old phi_g: out of reach
        closed_form.solve(Hn @ np.linalg.inv(H) @ hand, "hand", q_end)
    out = up.update_approach(Hn, T_START + 1.0)
    assert out.ok and out.regrasped and out.failure == ""
    lo, hi = PHI_G_RANGE
    assert lo <= out.phi_g <= hi and out.phi_g != pytest.approx(outcome.phi_g)
    assert "out of reach" in out.ik_reason
    # the new approach ends in the grasp at the new phi_g of the moved object (4.10)
    g = plan_grasp(Hn, _end_hand(up, out.segments)[1], tol=1e-6)
    assert g is not None and g.phi_g == pytest.approx(out.phi_g, abs=1e-6)
    # the nearest: one step nearer the old phi_g, the grasp at T1 or the swing's end
    # (T1 + T2) is out of reach
    step = np.deg2rad(up.config.regrasp_step_deg)
    nearer = out.phi_g - np.sign(out.phi_g - outcome.phi_g) * step
    dH = hand_motion(Hn, nearer, H, outcome.phi_g, up.flipped)
    g2 = up.segments["grasp"]
    q_t2 = g2.sample(np.array([g2.t_end]))[0][:, 0]
    with pytest.raises(closed_form.Unreachable):
        for target, q_ref in ((dH @ hand, q_end), (dH @ up.robot.fk(q_t2, "hand"), q_t2)):
            closed_form.solve(target, "hand", q_ref, margin=up.config.ik_margin)
    up.commit(out)
    # segments 2, 3 are now due for the new grasp angle (their QP is a separate step;
    # after a re-selection of several degrees it is often infeasible: docs/benchmarks.md)
    assert up.grasp_pending and up.phi_approach == out.phi_g
    assert up.phi_grasp == pytest.approx(outcome.phi_g, abs=1e-9)


def test_without_reselection_the_update_fails(plan0) -> None:
    H, plan, _ = plan0
    up = OnlineUpdater(config=OnlineConfig(regrasp=False))
    up.reset(plan, H)
    out = up.update_approach(_far(H), T_START + 1.0)
    assert not out.ok and out.failure == "ik" and not out.regrasped


def _pose(H: np.ndarray) -> Pose:
    x, y, z, w = Rotation.from_matrix(H[:3, :3]).as_quat()
    return Pose(position=H[:3, 3].tolist(), quat_wxyz=[w, x, y, z])


@pytest.fixture(scope="module")
def plan_near_reach(planner_with):
    """Seed 4 planned with no stretch margin (grasps as near the reach as the joint
    margin allows): a 2 cm move along x leaves the reach at the plan's phi_g, and at the
    re-selected one (3 deg) segments 2, 3 can be updated too (measured)."""
    planner = planner_with(reach_stretch_m=0.0)
    H = random_object_pose(4)
    out = planner.plan(H)
    assert out.success
    return H, outcome_to_plan(out, "t", 1, T_START)


def _run_loop(H: np.ndarray, plan, H_moved: np.ndarray, recorder=None,
              expect_published: int = 1, sent: list | None = None) -> OnlineUpdateLoop:
    """One moved estimate through the online loop; returns it when it has settled. The
    updates it put on the bus are appended to ``sent``."""
    net = MemoryNetwork()
    rev = iter(range(2, 100))
    loop = OnlineUpdateLoop(net.bus("planner"), lambda: next(rev), recorder=recorder)
    pub = net.bus("estimator").publisher(topics.OBJECT_POSE)
    if sent is not None:
        net.bus("controller").subscribe(topics.UPDATE, lambda _env, m: sent.append(m))
    try:
        loop.start(plan, H)
        pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(H_moved),
                                   covariance=np.eye(6).ravel().tolist(),
                                   age_of_last_measurement=0.0), stamp=T_START + 1.0)
        c = loop.counters
        wait_until(lambda: (c["updates_published"] >= expect_published
                            or c["updates_failed_regrasp_swing"] or c["updates_failed_ik"]),
                   30.0, "the update published or failed", observe=lambda: dict(c))
    finally:
        loop.close()
    return loop


def test_loop_publishes_a_reselection_with_its_swing_and_records_it(plan_near_reach,
                                                                    tmp_path) -> None:
    """The re-selected approach goes out in ONE update with segments 2, 3 for the new
    grasp angle, so the controller takes or refuses them together and the reference it
    receives never steps at T1; counted and in the recording."""
    H, plan = plan_near_reach
    H_moved = H.copy()
    H_moved[0, 3] += 0.02
    rec = Recorder("planner", tmp_path, "regrasp-test")
    sent: list = []
    try:
        loop = _run_loop(H, plan, H_moved, rec, sent=sent)
        wait_until(lambda: len(sent) >= 1, 10.0, "the update on the bus")
    finally:
        rec.close()
    c = loop.counters
    assert c["updates_published"] == 1 and c["updates_regrasped"] == 1
    assert c["updates_failed_regrasp_swing"] == 0 and c["updates_failed_ik"] == 0
    (msg,) = sent
    segs = {s.name: Segment.from_message(s) for s in msg.segments}
    assert {"approach", "grasp", "retreat"} <= set(segs)
    for mine in (loop.updater.segments, segs):  # the planner's own and the one sent
        a, g = mine["approach"], mine["grasp"]
        q_a, qd_a, _ = a.sample(np.array([a.t_end]))
        q_g, qd_g, _ = g.sample(np.array([g.t_start]))
        np.testing.assert_allclose(q_a, q_g, atol=1e-6)  # no step of the reference at T1
        np.testing.assert_allclose(qd_a, qd_g, atol=1e-5)
    # it takes over where the old reference is (the approach's valid-from), not later
    old = {s.name: Segment.from_message(s) for s in plan.segments}["approach"]
    q_old, qd_old, _ = old.sample(np.array([msg.valid_from]))
    q_new, qd_new, _ = segs["approach"].sample(np.array([msg.valid_from]))
    np.testing.assert_allclose(q_new, q_old, atol=1e-4)
    np.testing.assert_allclose(qd_new, qd_old, atol=1e-3)
    assert verify_recording(tmp_path / "planner.rrd")


def test_loop_drops_a_reselection_whose_swing_fails(plan0) -> None:
    """10 cm away, the re-selected approach exists but segments 2, 3 cannot follow it:
    nothing is published (the old, consistent reference stays), and it is counted."""
    H, plan, _ = plan0
    loop = _run_loop(H, plan, _far(H))
    c = loop.counters
    assert c["updates_failed_regrasp_swing"] == 1
    assert c["updates_published"] == 0 and c["updates_regrasped"] == 0


def test_a_reordered_update_with_no_successor_goes_out_late_not_never(plan0) -> None:
    """``update_reorder`` holds an update back until the next one; when none follows
    (the last update of a plan, the swing's) it goes out ``REORDER_HOLD_S`` later
    instead of never, as a delayed message would: past its valid-from time, so a
    controller refuses it as past (and acks that, which lets the loop redo it)."""
    from common.faults import parse_fault
    from services.controller.reference import Reference, UpdateRejectedError
    from services.planner.online_wire import REORDER_HOLD_S

    H, plan, _ = plan0
    net = MemoryNetwork()
    rev = iter(range(2, 100))
    loop = OnlineUpdateLoop(net.bus("planner"), lambda: next(rev),
                            faults=[parse_fault("update_reorder@0")])
    pub = net.bus("estimator").publisher(topics.OBJECT_POSE)
    sent: list = []
    net.bus("controller").subscribe(topics.UPDATE, lambda _env, m: sent.append(m))
    H_moved = H.copy()
    H_moved[1, 3] += 0.002
    est = ObjectPoseEstimate(pose_obj_in_base=_pose(H_moved),
                             covariance=np.eye(6).ravel().tolist(), age_of_last_measurement=0.0)
    c = loop.counters
    probe = OnlineLoopProbe(loop)
    try:
        loop.start(plan, H)
        pub.put(est, stamp=T_START + 1.0)
        wait_until(lambda: probe.idle(1), 30.0, "the first estimate handled",
                   observe=lambda: dict(c))
        assert c["fault_reordered"] == 1 and c["updates_published"] == 1 and sent == []
        # the same pose again (no new update): before the hold time it stays held
        pub.put(est, stamp=T_START + 1.0 + 0.5 * REORDER_HOLD_S)
        wait_until(lambda: probe.idle(2), 10.0, "the second estimate handled",
                   observe=lambda: dict(c))
        assert sent == [] and c["fault_released_late"] == 0
        pub.put(est, stamp=T_START + 1.0 + 1.5 * REORDER_HOLD_S)  # after it: released
        wait_until(lambda: len(sent) == 1, 10.0, "the held update released",
                   observe=lambda: dict(c))
    finally:
        loop.close()
    assert c["fault_released_late"] == 1 and c["updates_published"] == 1
    assert sent[0].revision == 2
    t_release = T_START + 1.0 + 1.5 * REORDER_HOLD_S
    assert sent[0].valid_from < t_release  # late
    ref = Reference()
    ref.set_plan(plan)
    with pytest.raises(UpdateRejectedError, match="past"):
        ref.add_update(sent[0], now=t_release)
